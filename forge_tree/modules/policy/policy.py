"""ForgeTreePolicy: observation -> context -> receding-horizon plan -> joint-target action."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Literal, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded

from forge_tree.modules.diffusion.encoders import FrozenEncoder
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.keys import KeyedModule
from forge_tree.modules.planning.objectives import (
    PlanObjectives,
    plan_value_return,
    scene_graph_objectives,
    smoothness_objectives,
)
from forge_tree.modules.planning.plan_value import PlanValue
from forge_tree.modules.planning.plan_window import (
    PlanWindow,
    fresh_window,
    offset_window,
    predicted_boundaries,
    shift_window,
)
from forge_tree.modules.planning.replanners import BestOfNReplanner, ReplanProblem, SearchReplanner
from forge_tree.modules.policy.options import ExecutionOptions, SamplingOptions, SearchOptions, options_from
from forge_tree.modules.policy.planners import Replanner, make_replanner
from forge_tree.modules.policy.rules import ExecutionRule, NewPlan, Observed, clean_limit, commit_length
from forge_tree.modules.policy.stats import EpisodeStats
from forge_tree.modules.robot.action_frames import ACTION_FRAMES, action_reference
from forge_tree.modules.robot.action_spaces import action_space
from forge_tree.modules.robot.kinematics import PandaKinematics

if TYPE_CHECKING:
    from forge_tree.modules.scene.graph import SceneGraph
    from forge_tree.modules.scene.scorer import PlanScorer

__all__ = ["EPISODE_RESETS", "ForgeTreePolicy", "SceneBuilder", "env_seed"]

logger = logging.getLogger(__name__)

_GRIPPER_CLOSED_BELOW = 0.0  # de-normalized gripper commands below this are closed

SceneBuilder = Callable[[TensorDictBase, str], "SceneGraph"]

EPISODE_RESETS = ("auto", "manual")
"""How a :class:`ForgeTreePolicy` learns that an episode starts: ``"auto"``, from the input's
``is_init`` / ``step_count`` (an input with neither is refused); ``"manual"``, from the caller's
:meth:`ForgeTreePolicy.reset` (and the keys where an input has them)."""

_ENV_SEED_STRIDE = 0x9E3779B97F4A7C15  # 2**64 / golden ratio: far-apart seeds for neighbouring envs


def env_seed(seed: int, env: int) -> int:
    """The seed of env ``env``'s generator in a policy seeded with ``seed`` (env 0: ``seed`` itself).

    Examples:
        >>> env_seed(7, 0), env_seed(7, 1) == (7 + 0x9E3779B97F4A7C15) % 2**64
        (7, True)
    """
    return (int(seed) + int(env) * _ENV_SEED_STRIDE) % 2**64


@dataclass
class _EnvState:
    window: PlanWindow | None
    episode: EpisodeStats
    step_count: int | None = None
    reference: torch.Tensor | None = None  # raw offset of relative tokens, set at each replan
    n_commit: int = 0  # tokens of the current window to execute before the next replan
    last_action: torch.Tensor | None = None  # the joint targets sent last
    hold_action: torch.Tensor | None = None  # what the current hold sends (None: not holding)


class ForgeTreePolicy(KeyedModule):
    """FORGE-Tree as a TorchRL policy: a planner, a scorer and execution rules over a diffusion head.

    Every env (the leading batch dims of the input flattened, e.g. ``[B]`` or ``[B, 1]`` from a
    ``ParallelEnv`` of batch-``[1]`` envs) keeps a plan window of ``L`` normalized tokens whose
    token 0 is the step at which it was planned. Each call returns the env's next committed
    token, de-normalized and clipped into the Panda's joint limits (gripper into ``[-1, 1]``).
    After ``n_exec`` tokens (or later, where a rule says so) the env replans: its current observation
    is encoded to a context, the window is shifted past the executed tokens (the rest warm-started at
    ``warm_start_level`` from their clean estimate, the tail fresh ``N(0, I)`` at ``T``; see
    :func:`~forge_tree.modules.planning.plan_window.shift_window`) and planned until its first
    ``n_exec`` tokens are clean. At an episode start every token is ``N(0, I)`` at ``T``. Committed
    tokens never change between replans.

    The parts:

    - the **planner** (:data:`~forge_tree.modules.policy.planners.PLANNERS`, or a replanner object):
      ``"diffusion_policy"`` (a fresh window each replan, plain DDIM from ``T`` to 0, no search),
      ``"df"`` (stage-aware partial denoising along predicted stage boundaries, greedy), ``"mctd"``
      (DF + MCTD over segment edits), or its equal-compute baselines ``"best_of_n"`` (``N`` fresh
      Diffusion Policy samples, the highest return kept) and ``"random_of_n"`` (one of them at
      random). Predicted stage boundaries are gripper switches of the decoded plan ``x0_hat``;
    - the **scorer** (:class:`~forge_tree.modules.scene.scorer.PlanScorer`): its potential guides and
      refines the plans, its return ranks MCTD's and best-of-N's candidates, against the scene graph
      that ``scene_builder`` makes of the ``scene`` entry once per step and env. The ``ranker`` may
      rank instead: a second scorer, or a :class:`~forge_tree.modules.planning.plan_value.PlanValue`
      fitted on the policy's own play-outs, ``Q(context, plan)`` under the replan's context.
      ``"mctd"`` without a scorer is the "no scene graph" ablation (a uniform prior, a smoothness /
      likelihood return, no guidance);
    - the **rules** (:mod:`~forge_tree.modules.policy.rules`), in the order listed: how long a plan
      runs (``CommitThroughRelease``, ``CommitToGoal``) and when to hold instead (``HoldWhenSatisfied``).

    Observations are ``[*B, d_obs]`` or a stacked history ``[*B, H, d_obs]`` (TorchRL's
    ``CatFrames``, oldest first); the encoder sees them as given, and the current state (the relative
    frame's joint reference, the joints a hold freezes) is the last frame.

    With ``action_frame="relative"`` (heads trained on windows with that frame) a token is a joint
    target minus the joint positions observed at the replan step
    (:func:`~forge_tree.modules.robot.action_frames.action_reference`); the policy adds them back,
    and when it replans it moves the kept tokens to the new reference before warm-starting them.

    Episode resets: per env, when the input carries ``is_init`` True (TorchRL's ``InitTracker``) or a
    ``step_count`` (``StepCounter``) smaller than the one seen on the previous call, and on
    :meth:`reset` (all envs or some). An input with neither key is refused (``KeyError``): the policy
    could not tell a new episode from the last one and would run the old plan on; wrap the env in
    ``TransformedEnv(env, InitTracker())``, or build the policy with ``episode_resets="manual"`` and
    call :meth:`reset` between episodes yourself (``env.rollout`` and collectors do not). A change in
    the number of envs resets all. Resetting does not reseed the generator (:meth:`manual_seed` does).

    Randomness: each env draws from a generator of its own, env 0 from the policy's (``seed`` or
    ``generator``), env ``i > 0`` from one seeded with ``(s + i * 0x9E3779B97F4A7C15) mod 2**64``, ``s``
    the policy's seed (or ``generator.initial_seed()``). The envs that replan on the same call are
    planned together (:meth:`~forge_tree.modules.planning.replanners.FullSequenceReplanner.replan_batch`:
    one network call per denoising step for all their candidates), yet each env's plan is the one a
    policy of that env alone would make with that env's generator (up to the last bits of a head
    that is not batch-invariant).

    Statistics per episode and env (:meth:`stats`, :meth:`pop_stats`): NFE (batched network calls),
    plan NFE (network evaluations counted per plan, the compute best-of-N is matched on) and wall
    time of every replan (the planning of the call, shared by the envs planned together, not the
    batched encoder call), decisions, fallbacks, held steps, NFE per action and, with
    ``trace=True``, a decision trace per replan. Each call also writes the NFE it spent per env
    under ``planner_nfe``.

    Args:
        head (callable): eps-model ``head(x_t [B, L, D], t [B, L], context [B, d_c]) -> eps``, e.g. a
            :class:`~forge_tree.modules.diffusion.transformer.DiffusionHead` (its ``config`` gives
            ``horizon`` and ``context_dim``).
        encoder (callable): context encoder ``encoder(observation [B, ...], instruction) -> [B, d_c]``
            (frozen by wrapping in :class:`~forge_tree.modules.diffusion.encoders.FrozenEncoder`).
        action_normalizer (Normalizer): the action token statistics.

    Keyword Args:
        planner (str or replanner, optional): one of :data:`~forge_tree.modules.policy.planners.PLANNERS`,
            built from ``sampling`` and ``search``, or a replanner object (``replan(...)``,
            ``warm_start``, ``uses_scene``) such as a
            :class:`~forge_tree.modules.planning.replanners.SearchReplanner` built by hand. Defaults
            to ``"mctd"``.
        scene_builder (callable, optional): ``scene_builder(scene, instruction) -> SceneGraph`` for one
            env's ``scene`` TensorDict (batch ``[]``), e.g. :func:`~forge_tree.envs.scenes.scene_graph_for`;
            needed by a scorer and by the rules that read the scene.
        scorer (PlanScorer, optional): guides, refines and ranks the plans of ``"mctd"`` and of guided
            ``"df"``. Defaults to ``None`` (scene-free planning).
        ranker (PlanScorer or PlanValue, optional): ``"mctd"`` and ``"best_of_n"`` only: ranks the
            candidates (the search's values and the plan it keeps) instead of ``scorer``'s return,
            whose potential still guides and refines them. A ``PlanScorer`` ranks by its return
            against the same scene graph; a ``PlanValue`` (of this head's context width, window and
            token width) by ``Q(context, plan)``
            (:func:`~forge_tree.modules.planning.objectives.plan_value_return`), so best-of-N ranked by
            it needs no scorer and reads no scene. Defaults to ``None``.
        rules (sequence of ExecutionRule, optional): execution rules. Defaults to ``()``.
        execution (ExecutionOptions or mapping, optional): the receding horizon.
        sampling (SamplingOptions or mapping, optional): the denoiser.
        search (SearchOptions or mapping, optional): MCTD's budget, grid and heuristics.
        action_frame (str, optional): ``"absolute"`` or ``"relative"`` tokens, as the head was
            trained. Defaults to ``"absolute"``.
        control_mode (str, optional): the env's action space, as the head was trained:
            ``"pd_joint_pos"``, ``"pd_ee_delta_pos"`` (TCP displacements, which the scorer and the
            rules see as the joint targets inverse kinematics gives,
            :class:`~forge_tree.modules.robot.action_spaces.EEDisplacements`) or ``"pd_ee_delta_pose"``
            (displacements and turns, :class:`~forge_tree.modules.robot.action_spaces.EEPoseDisplacements`). Defaults to
            ``"pd_joint_pos"``.
        observation_normalizer (Normalizer, optional): applied to observations before the encoder.
        use_instruction (bool, optional): pass instructions to the encoder. Defaults to ``False``.
        schedule (CosineSchedule, optional): noise schedule. Defaults to ``CosineSchedule()``.
        kinematics (PandaKinematics, optional): joint limits for clipping. Defaults to a new one.
        seed (int, optional): seeds a private generator per env (same seed, same actions).
        generator (torch.Generator, optional): env 0's generator, instead of ``seed``.
        trace (bool, optional): keep a decision trace per replan. Defaults to ``False``.
        episode_resets (str, optional): ``"auto"``: episodes start where the input's ``is_init`` or
            ``step_count`` says, and an input with neither is refused; ``"manual"``: the caller calls
            :meth:`reset` between episodes, and an input needs neither key (one it has still starts
            episodes). Defaults to ``"auto"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from forge_tree.modules.diffusion.normalizer import Normalizer
        >>> from forge_tree.modules.diffusion.transformer import DiffusionHead
        >>> from forge_tree.modules.diffusion.encoders import StateEncoder
        >>> from forge_tree.modules.policy import CommitThroughRelease, ExecutionOptions, ForgeTreePolicy, SamplingOptions
        >>> head = DiffusionHead(context_dim=6, horizon=16, width=32, depth=1, num_heads=2)
        >>> policy = ForgeTreePolicy(
        ...     head, StateEncoder(6), Normalizer(torch.zeros(8), torch.full((8,), 0.1)),
        ...     planner="diffusion_policy", rules=[CommitThroughRelease(extra=4)],
        ...     execution=ExecutionOptions(n_exec=4), sampling=SamplingOptions(num_inference_steps=8, stride=1),
        ...     seed=0,
        ... )
        >>> td = TensorDict(observation=torch.zeros(2, 1, 6), is_init=torch.ones(2, 1, 1, dtype=torch.bool),
        ...                 batch_size=[2, 1])  # is_init: what TorchRL's InitTracker writes
        >>> td = policy(td)
        >>> td["action"].shape, td["planner_nfe"].flatten().tolist(), policy.stats()[0]["replan_nfe"]
        (torch.Size([2, 1, 8]), [8, 8], [8])
        >>> policy(TensorDict(observation=torch.zeros(2, 1, 6), batch_size=[2, 1]))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        KeyError: "the input has neither 'is_init' nor 'step_count'...InitTracker()...reset() between episodes."
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            observation (NestedKey): encoder input. Defaults to ``"observation"``.
            instruction (NestedKey): language instruction. Defaults to ``"instruction"``.
            scene (NestedKey): privileged scene state. Defaults to ``"scene"``.
            is_init (NestedKey): episode-start flag (``InitTracker``). Defaults to ``"is_init"``.
            step_count (NestedKey): step counter (``StepCounter``). Defaults to ``"step_count"``.
            action (NestedKey): output joint targets. Defaults to ``"action"``.
            nfe (NestedKey): output NFE spent in the call per env. Defaults to ``"planner_nfe"``.
        """

        observation: NestedKey = "observation"
        instruction: NestedKey = "instruction"
        scene: NestedKey = "scene"
        is_init: NestedKey = "is_init"
        step_count: NestedKey = "step_count"
        action: NestedKey = "action"
        nfe: NestedKey = "planner_nfe"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        head: nn.Module | Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
        encoder: nn.Module | Callable[..., torch.Tensor],
        action_normalizer: Normalizer,
        *,
        planner: str | Replanner = "mctd",
        scene_builder: SceneBuilder | None = None,
        scorer: PlanScorer | None = None,
        ranker: PlanScorer | PlanValue | None = None,
        rules: Sequence[ExecutionRule] = (),
        execution: ExecutionOptions | dict[str, Any] | None = None,
        sampling: SamplingOptions | dict[str, Any] | None = None,
        search: SearchOptions | dict[str, Any] | None = None,
        action_frame: str = "absolute",
        control_mode: str = "pd_joint_pos",
        observation_normalizer: Normalizer | None = None,
        use_instruction: bool = False,
        schedule: CosineSchedule | None = None,
        kinematics: PandaKinematics | None = None,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        trace: bool = False,
        episode_resets: Literal["auto", "manual"] = "auto",
    ) -> None:
        super().__init__()
        if episode_resets not in EPISODE_RESETS:
            raise ValueError(f"unknown episode_resets {episode_resets!r}; choose one of {list(EPISODE_RESETS)}.")
        self.episode_resets = episode_resets
        if action_frame not in ACTION_FRAMES:
            raise ValueError(f"unknown action_frame {action_frame!r}; choose one of {list(ACTION_FRAMES)}.")
        if seed is not None and generator is not None:
            raise ValueError("give either seed or generator, not both.")
        self.execution = options_from(ExecutionOptions, execution)
        self.sampling = options_from(SamplingOptions, sampling)
        self.search = options_from(SearchOptions, search)
        config = getattr(head, "config", None)
        horizon = self.execution.horizon
        self.horizon = int(horizon if horizon is not None else getattr(config, "horizon", 64))
        self.n_exec = int(self.execution.n_exec)
        if not 1 <= self.n_exec <= self.horizon:
            raise ValueError(f"n_exec must lie in [1, horizon={self.horizon}], got {self.n_exec}.")
        self.schedule = schedule if schedule is not None else CosineSchedule()
        self.warm_start_level = int(self.execution.warm_start_level)
        if not 0 <= self.warm_start_level <= self.schedule.num_timesteps:
            raise ValueError(
                f"warm_start_level must lie in [0, {self.schedule.num_timesteps}], got {self.warm_start_level}."
            )
        self.context_dim = getattr(config, "context_dim", getattr(head, "context_dim", None))
        encoder_width = getattr(encoder, "context_dim", None)
        if self.context_dim is not None and encoder_width is not None and int(encoder_width) != self.context_dim:
            raise ValueError(
                f"the encoder gives a context of width {encoder_width}, but the head expects "
                f"context_dim={self.context_dim}."
            )
        self.rules = tuple(rules)
        for rule in self.rules:
            if not isinstance(rule, ExecutionRule):
                raise TypeError(f"rules are ExecutionRule instances, got {type(rule).__name__}.")

        self.action_frame = action_frame
        self.head = head
        if isinstance(encoder, nn.Module) and not isinstance(encoder, FrozenEncoder):
            encoder = FrozenEncoder(encoder)
        self.encoder = encoder
        self.action_normalizer = action_normalizer
        self.observation_normalizer = observation_normalizer
        self.use_instruction = use_instruction
        self.action_dim = action_normalizer.dim
        self.trace = trace
        self._seed = seed
        self._generator = generator
        self._env_generators: dict[int, torch.Generator] = {}

        kinematics = kinematics if kinematics is not None else PandaKinematics()
        self.action_space = action_space(control_mode, kinematics)
        self.control_mode = control_mode
        low, high = self.action_space.bounds()
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        if self.action_space.dim != self.action_dim:
            raise ValueError(
                f"action tokens have {self.action_dim} entries; {control_mode} actions have {self.action_space.dim}."
            )
        if action_frame == "relative" and control_mode != "pd_joint_pos":
            raise ValueError(f"relative tokens are joint targets; {control_mode} heads plan absolute tokens.")

        if isinstance(ranker, PlanValue):
            self._check_plan_value(ranker)
        if isinstance(planner, str):
            planner = make_replanner(
                planner, head, self.schedule, sampling=self.sampling, search=self.search,
                context_dim=self.context_dim, scored=scorer is not None, horizon=self.horizon,
                ranked=isinstance(ranker, PlanValue),
            )
        self.replanner = planner
        self.scorer, self.ranker, self.scene_builder = scorer, ranker, scene_builder
        self._plans_with_scene = bool(getattr(planner, "uses_scene", False)) and scorer is not None
        if scorer is not None and not self._plans_with_scene:
            raise ValueError(
                f"the planner {type(planner).__name__} with these options never reads a scorer (the Diffusion "
                "Policy plans without one, 'df' only with guidance != 0); give the rules their own."
            )
        if scorer is not None and isinstance(ranker, PlanValue) and isinstance(planner, BestOfNReplanner):
            raise ValueError(
                "best-of-N ranked by a PlanValue never reads a scorer (it does not guide its samples): give scorer=None."
            )
        ranks = isinstance(planner, SearchReplanner) or (
            isinstance(planner, BestOfNReplanner) and planner.select == "best"
        )
        if ranker is not None and not (ranks and (self._plans_with_scene or isinstance(ranker, PlanValue))):
            raise ValueError(
                "a ranker ranks MCTD's candidates or best-of-N's: it needs planner 'mctd' or 'best_of_n', and a "
                "scorer unless it is a PlanValue."
            )
        self._reads_scene = self._plans_with_scene or any(rule.needs_scene for rule in self.rules)
        if self._reads_scene and scene_builder is None:
            needs = ["the scorer"] if self._plans_with_scene else []
            needs += [type(r).__name__ for r in self.rules if r.needs_scene]
            raise ValueError(f"{', '.join(needs)} judge(s) the scene graph: give a scene_builder.")
        self._envs: list[_EnvState] = []
        self._finished: list[dict[str, Any]] = []
        self.tensor_keys = self._AcceptedKeys()
        self._sync_keys()

    # ------------------------------------------------------------------------------------ keys
    def _sync_keys(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.observation]
        if self.use_instruction or self._reads_scene:
            self.in_keys.append(keys.instruction)
        if self._reads_scene:
            self.in_keys.append(keys.scene)
        self.out_keys = [keys.action, keys.nfe]

    @property
    def spec(self) -> Composite:
        """Output spec: the clipped action box and the per-call NFE (lets collectors skip a dry run)."""
        keys = self.tensor_keys
        return Composite(
            {
                keys.action: Bounded(
                    low=self.action_low, high=self.action_high, shape=(self.action_dim,),
                    device=self.action_low.device,
                ),
                keys.nfe: Unbounded(shape=(1,), dtype=torch.int64, device=self.action_low.device),
            }
        )

    @property
    def observation_history(self) -> int:
        """How many observations the encoder reads (``H``): wrap the env in
        :func:`forge_tree.envs.observation_history` of it where ``H > 1``."""
        return int(getattr(self.encoder, "history", 1))

    # ---------------------------------------------------------------------------------- state
    @property
    def device(self) -> torch.device:
        """Where plans live: the head's device."""
        if isinstance(self.head, nn.Module):
            for tensor in self.head.parameters():
                return tensor.device
            for tensor in self.head.buffers():
                return tensor.device
        return self.action_low.device

    def _rng(self, env: int = 0) -> torch.Generator | None:
        """Env ``env``'s generator (see the class docstring), made on first use on the head's device."""
        device = self.device
        if self._seed is not None and (self._generator is None or self._generator.device != device):
            self._generator = torch.Generator(device=device).manual_seed(self._seed)
            self._env_generators = {}
        if env == 0 or self._generator is None:
            return self._generator
        generator = self._env_generators.get(env)
        if generator is None or generator.device != device:
            base = self._seed if self._seed is not None else self._generator.initial_seed()
            generator = torch.Generator(device=device).manual_seed(env_seed(base, env))
            self._env_generators[env] = generator
        return generator

    def manual_seed(self, seed: int) -> ForgeTreePolicy:
        """Reseeds every env's generator (plans already made are kept; see :meth:`reset`)."""
        self._seed, self._generator, self._env_generators = int(seed), None, {}
        return self

    def reset(self, env_ids: int | Sequence[int] | torch.Tensor | None = None) -> None:
        """Starts a new episode for ``env_ids`` (flattened env indices, or a bool mask); all if ``None``.

        Their plans are dropped (the next call plans from ``N(0, I)`` at ``T``) and their episode
        statistics are closed (kept for :meth:`pop_stats`). Before the first call it does nothing.
        With ``episode_resets="manual"`` this is how episodes start; with ``"auto"`` the input's
        ``is_init`` / ``step_count`` start them too.
        """
        if not self._envs:
            return
        if env_ids is None:
            ids = range(len(self._envs))
        else:
            ids = torch.as_tensor(env_ids).reshape(-1)
            ids = ids.nonzero().flatten().tolist() if ids.dtype == torch.bool else ids.tolist()
        for i in ids:
            if not 0 <= i < len(self._envs):
                raise IndexError(f"env id {i} out of range for {len(self._envs)} envs.")
            self._reset_env(i)

    def _reset_env(self, i: int) -> None:
        state = self._envs[i]
        if state.episode.actions:
            self._finished.append(state.episode.as_dict())
        self._envs[i] = _EnvState(window=None, episode=EpisodeStats(i))

    def _sync_envs(self, n: int) -> None:
        if len(self._envs) == n:
            return
        if self._envs:
            logger.info(
                "ForgeTreePolicy: the batch changed from %d to %d envs; resetting every plan.", len(self._envs), n
            )
            self.reset()
        self._envs = [_EnvState(window=None, episode=EpisodeStats(i)) for i in range(n)]

    def _check_episode_keys(self, tensordict: TensorDictBase) -> None:
        """Refuses an input that cannot say where episodes start, unless the caller resets by hand."""
        keys = self.tensor_keys
        if self.episode_resets == "manual":
            return
        if tensordict.get(keys.is_init, None) is None and tensordict.get(keys.step_count, None) is None:
            raise KeyError(
                f"the input has neither {keys.is_init!r} nor {keys.step_count!r}, so ForgeTreePolicy cannot tell "
                "when an episode starts and would run on the previous episode's plan. Mark episode starts with "
                "TorchRL's InitTracker: env = TransformedEnv(env, InitTracker()) (or a StepCounter); or build the "
                "policy with episode_resets='manual' and call policy.reset() between episodes."
            )

    def _detect_resets(self, tensordict: TensorDictBase, n: int) -> None:
        keys = self.tensor_keys
        is_init = tensordict.get(keys.is_init, None)
        step_count = tensordict.get(keys.step_count, None)
        if is_init is not None:
            for i in is_init.reshape(n, -1).any(-1).nonzero().flatten().tolist():
                self._reset_env(i)
        if step_count is not None:
            for i, count in enumerate(step_count.reshape(n, -1)[:, 0].tolist()):
                previous = self._envs[i].step_count
                if previous is not None and count < previous:
                    self._reset_env(i)
                self._envs[i].step_count = int(count)

    def plan_window(self, env: int = 0) -> PlanWindow | None:
        """A copy of env ``env``'s current plan window (``None`` before its first plan)."""
        window = self._envs[env].window if env < len(self._envs) else None
        if window is None:
            return None
        x0_hat = None if window.x0_hat is None else window.x0_hat.clone()
        return PlanWindow(window.x.clone(), window.t.clone(), x0_hat, window.pointer)

    def stats(self) -> list[dict[str, Any]]:
        """The current episode's statistics of every env (see the class docstring)."""
        return [state.episode.as_dict() for state in self._envs]

    def pop_stats(self) -> list[dict[str, Any]]:
        """Statistics of the finished episodes and the current ones (with at least one action), cleared."""
        out = self._finished + [state.episode.as_dict() for state in self._envs if state.episode.actions]
        self._finished = []
        for i, state in enumerate(self._envs):
            state.episode = EpisodeStats(i)
        return out

    # -------------------------------------------------------------------------------- planning
    def boundaries(self, x0_hat: torch.Tensor) -> list[int]:
        """Predicted stage boundaries of a decoded plan ``x0_hat [L, D]`` (normalized)."""
        gripper = self.action_normalizer.denormalize(x0_hat)[..., self.action_dim - 1]
        return predicted_boundaries(gripper, threshold=_GRIPPER_CLOSED_BELOW)

    def _encode(self, observation: torch.Tensor, instructions: list[str] | None) -> torch.Tensor:
        if self.observation_normalizer is not None:
            observation = self.observation_normalizer.normalize(observation)
        with torch.no_grad():
            context = self.encoder(observation, instructions)
        expected = self.context_dim
        if context.dim() != 2 or context.shape[0] != observation.shape[0] or (
            expected is not None and context.shape[-1] != expected
        ):
            raise ValueError(
                f"the encoder returned a context of shape {tuple(context.shape)}; the head expects "
                f"[{observation.shape[0]}, {expected if expected is not None else 'd_c'}]."
            )
        return context

    def denormalize(self, tokens: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        """Joint targets of normalized ``tokens [..., D]`` (plus ``reference`` for relative tokens)."""
        targets = self.action_normalizer.denormalize(tokens)
        return targets if reference is None else targets + reference.to(targets)

    def _reference(self, current: torch.Tensor) -> torch.Tensor | None:
        if self.action_frame == "absolute":
            return None
        return action_reference(current.float(), self.action_dim).to(self.device)

    def _joint_targets(
        self, reference: torch.Tensor | None, current: torch.Tensor | None
    ) -> Callable[[torch.Tensor], torch.Tensor]:
        """``tokens -> joint targets [..., L, 8]`` of a plan made at the observation ``current``
        (which only plans of displacements need)."""
        if self.control_mode == "pd_joint_pos":
            return lambda tokens: self.denormalize(tokens, reference)
        if current is None:
            raise ValueError(f"{self.control_mode} plans become joint targets from the observed joints: give current.")
        start = current.float().to(self.device)
        return lambda tokens: self.action_space.joint_targets(self.denormalize(tokens, reference), start)

    def _check_plan_value(self, value: PlanValue) -> None:
        """Refuse a plan value fitted on other plans or contexts than this policy's, naming both."""
        wanted = {"horizon": self.horizon, "action_dim": self.action_dim, "context_dim": self.context_dim}
        differ = [
            f"{name} {getattr(value, name)} (the policy's: {want})"
            for name, want in wanted.items() if want is not None and getattr(value, name) != int(want)
        ]
        if differ:
            raise ValueError(f"the ranker PlanValue was fitted for {', '.join(differ)}.")

    def _objectives(
        self,
        graph: SceneGraph | None,
        reference: torch.Tensor | None,
        current: torch.Tensor,
        context: torch.Tensor,
    ) -> PlanObjectives | None:
        """What the replan of one env optimizes; ``context [d_c]`` is what its head is conditioned on."""
        denormalize = self._joint_targets(reference, current)
        value = self.ranker if isinstance(self.ranker, PlanValue) else None
        objectives = None
        if self._plans_with_scene:
            objectives = scene_graph_objectives(
                graph, self.scorer, denormalize, self.boundaries, weights=self.search.heuristics,
                breakdown=self.trace and isinstance(self.replanner, SearchReplanner) and value is None,
                ranker=None if value is not None else self.ranker,
            )
        elif isinstance(self.replanner, SearchReplanner):
            objectives = smoothness_objectives(denormalize, weights=self.search.heuristics)
        if value is None:
            return objectives
        reward_fn = plan_value_return(value, context)
        return PlanObjectives(reward_fn=reward_fn) if objectives is None else objectives._replace(reward_fn=reward_fn)

    def _next_window(
        self, state: _EnvState, reference: torch.Tensor | None, generator: torch.Generator | None
    ) -> PlanWindow:
        window = state.window
        if window is None or not self.replanner.warm_start:
            return fresh_window(
                self.horizon, self.action_dim, self.schedule.num_timesteps, generator=generator, device=self.device
            )
        if reference is not None and state.reference is not None:
            offset = (state.reference - reference) / self.action_normalizer.std.to(reference)
            window = offset_window(window, offset, self.schedule)
        return shift_window(window, state.n_commit, self.schedule, level=self.warm_start_level, generator=generator)

    def _commit_length(
        self,
        window: PlanWindow,
        graph: SceneGraph | None = None,
        reference: torch.Tensor | None = None,
        current: torch.Tensor | None = None,
    ) -> int:
        """How many tokens of a new plan to execute: ``n_exec``, or the latest end a rule asks for."""
        plan = NewPlan(
            window, n_exec=self.n_exec, limit=clean_limit(window, self.horizon), graph=graph,
            denormalize=self._joint_targets(reference, current),
            denormalize_absolute=self.action_normalizer.denormalize, gripper_threshold=_GRIPPER_CLOSED_BELOW,
        )
        return commit_length(self.rules, plan)

    def _replan(
        self,
        due: list[int],
        observation: torch.Tensor,
        current: torch.Tensor,
        instructions: list[str],
        graph: Callable[[int], SceneGraph | None],
        nfe: torch.Tensor,
    ) -> None:
        context = self._encode(
            observation[due].to(self.device), [instructions[i] for i in due] if self.use_instruction else None
        )
        start = time.perf_counter()
        problems, references = [], []
        for row, i in enumerate(due):
            reference = self._reference(current[i])
            generator = self._rng(i)
            window = self._next_window(self._envs[i], reference, generator)
            objectives = self._objectives(graph(i), reference, current[i], context[row])
            problems.append(ReplanProblem(window, context[row], objectives, self.boundaries, generator))
            references.append(reference)
        if hasattr(self.replanner, "replan_batch"):
            results = self.replanner.replan_batch(problems, n_exec=self.n_exec, trace=self.trace)
        else:  # a replanner of one's own that plans one env at a time
            results = [
                self.replanner.replan(*p[:4], n_exec=self.n_exec, generator=p.generator, trace=self.trace)
                for p in problems
            ]
        for i, reference, result in zip(due, references, results):
            state = self._envs[i]
            if result.fallback:
                logger.warning("ForgeTreePolicy: env %d kept its current plan (the planner found no candidate).", i)
            state.window = result.window
            state.window.pointer = 0
            state.reference = reference
            state.n_commit = self._commit_length(state.window, graph(i), reference, current[i])
            nfe[i] = result.nfe
        seconds = time.perf_counter() - start
        for i, result in zip(due, results):
            self._envs[i].episode.record(result, seconds, trace=self.trace)

    def _graphs(self, tensordict: TensorDictBase, n: int, instructions: list[str]) -> Callable[[int], SceneGraph | None]:
        """``graph(i)``: env ``i``'s scene graph of this step, built on first use (``None`` where no part reads it)."""
        if not self._reads_scene:
            return lambda i: None
        keys = self.tensor_keys
        if keys.scene not in tensordict.keys(include_nested=True):
            readers = ["the scorer"] if self._plans_with_scene else []
            readers += [type(r).__name__ for r in self.rules if r.needs_scene]
            raise KeyError(
                f"{', '.join(readers)} judge(s) the scene graph but the input has no {keys.scene!r} entry."
            )
        scenes = tensordict.get(keys.scene).reshape(n)
        built: dict[int, SceneGraph] = {}

        def graph(i: int) -> SceneGraph:
            if i not in built:
                built[i] = self.scene_builder(scenes[i], instructions[i])
            return built[i]

        return graph

    def _hold(self, i: int, state: _EnvState, current: torch.Tensor, graph: Callable[[int], SceneGraph | None]) -> torch.Tensor | None:
        """What env ``i`` sends instead of its plan this step (the first rule that holds), or ``None``."""
        if state.last_action is None:
            return None
        for rule in self.rules:
            if type(rule).hold is ExecutionRule.hold:
                continue
            observed = Observed(
                graph(i) if rule.needs_scene else None,
                self.action_space.still(current[i].float()),
                state.last_action,
                state.hold_action,
                float(self.action_high[-1]),
            )
            action = rule.hold(observed)
            if action is not None:
                return action
        return None

    # --------------------------------------------------------------------------------- forward
    def clip(self, action: torch.Tensor) -> torch.Tensor:
        """Clamps actions into the action space: joint targets into the joint limits, displacements into
        ``[-1, 1]``, the gripper into ``[-1, 1]``."""
        return torch.maximum(torch.minimum(action, self.action_high.to(action)), self.action_low.to(action))

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        self._check_episode_keys(tensordict)
        batch = tensordict.batch_size
        raw = tensordict.get(keys.observation)
        n = batch.numel()
        observation = raw.reshape(n, *raw.shape[len(batch):])
        if not torch.isfinite(observation).all():
            raise ValueError(f"the input entry {keys.observation!r} contains NaN or inf.")
        if observation.dim() not in (2, 3):
            raise ValueError(
                f"the input entry {keys.observation!r} has per-env shape {tuple(observation.shape[1:])}; "
                "expected [d_obs] or a history [H, d_obs]."
            )
        current = observation if observation.dim() == 2 else observation[:, -1, :]  # the last frame
        self._sync_envs(n)
        self._detect_resets(tensordict, n)
        reads_text = self.use_instruction or self._reads_scene
        if self.use_instruction and keys.instruction not in tensordict.keys(include_nested=True):
            raise KeyError(f"this policy encodes instructions but the input has no {keys.instruction!r} entry.")
        instructions = _instruction_list(tensordict.get(keys.instruction, None), n) if reads_text else [""] * n
        graph = self._graphs(tensordict, n, instructions)
        holds = [self._hold(i, state, current, graph) for i, state in enumerate(self._envs)]
        due = [
            i for i, s in enumerate(self._envs)
            if holds[i] is None and (s.window is None or s.window.pointer >= s.n_commit)
        ]
        nfe = torch.zeros(n, dtype=torch.int64)
        if due:
            self._replan(due, observation, current, instructions, graph, nfe)
        targets = []
        for state, hold in zip(self._envs, holds):
            if hold is not None:
                state.window = None  # plan afresh once no rule holds
                state.episode.held_steps += 1
                state.hold_action = hold
                targets.append(hold)
            else:
                state.hold_action = None
                targets.append(self.denormalize(state.window.x[state.window.pointer], state.reference))
                state.window.pointer += 1
            state.episode.actions += 1
        action = self.clip(torch.stack(targets))
        for state, target in zip(self._envs, action):
            state.last_action = target
        tensordict.set(keys.action, action.reshape(*batch, self.action_dim).to(raw.device))
        tensordict.set(keys.nfe, nfe.reshape(*batch, 1).to(raw.device))
        return tensordict


def _instruction_list(value: Any, n: int) -> list[str]:
    """One string per flattened env from a str, a NonTensorData/NonTensorStack or nested lists."""
    if value is None:
        return [""] * n
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, str):
        return [value] * n
    flat, stack = [], [value]
    while stack:
        item = stack.pop()
        if isinstance(item, (list, tuple)):
            stack.extend(reversed(item))
        else:
            flat.append(str(item))
    if len(flat) == 1:
        return flat * n
    if len(flat) != n:
        raise ValueError(f"expected one instruction per env ({n}), got {len(flat)}.")
    return flat

