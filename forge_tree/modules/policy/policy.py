"""ForgeTreePolicy: observation -> context -> receding-horizon plan -> joint-target action."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded

from forge_tree.modules.robot.action_frames import ACTION_FRAMES, action_reference
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.encoders import FrozenEncoder
from forge_tree.modules.keys import KeyedModule
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.planning.mctd import MCTDPlanner
from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionSpace
from forge_tree.modules.planning.objectives import (
    ObjectiveWeights,
    PlanObjectives,
    plan_typicality,
    scene_graph_objectives,
    smoothness_objectives,
    with_typicality,
)
from forge_tree.modules.scene.scoring import token_violations
from forge_tree.modules.planning.plan_window import (
    PlanWindow,
    fresh_window,
    offset_window,
    predicted_boundaries,
    shift_window,
)
from forge_tree.modules.planning.replanners import (
    FullSequenceReplanner,
    ReplanResult,
    SearchReplanner,
    StageReplanner,
)
from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.planning.partial_denoise import PartialDenoise

if TYPE_CHECKING:
    from forge_tree.modules.scene.graph import SceneGraph

__all__ = ["ForgeTreePolicy", "VARIANTS"]

logger = logging.getLogger(__name__)

VARIANTS = ("diffusion_policy", "df", "mctd", "mctd_no_scene_graph")
HOLD_TARGETS = ("observed", "last_action")
_GRIPPER_RANGE = (-1.0, 1.0)  # the env's pd_joint_pos gripper action: -1 closed, 1 open

SceneGraphFn = Callable[[TensorDictBase, str], "SceneGraph"]


@dataclass
class _Episode:
    """Statistics of one env's current episode."""

    env: int
    actions: int = 0
    replan_nfe: list[int] = field(default_factory=list)
    replan_time_s: list[float] = field(default_factory=list)
    replan_decisions: list[int] = field(default_factory=list)
    fallbacks: int = 0
    held_steps: int = 0
    traces: list[dict] = field(default_factory=list)

    def record(self, result: ReplanResult, seconds: float, *, trace: bool) -> None:
        self.replan_nfe.append(result.nfe)
        self.replan_time_s.append(seconds)
        self.replan_decisions.append(result.decisions)
        self.fallbacks += int(result.fallback)
        if trace:
            self.traces.append({"step": self.actions, "nfe": result.nfe, "decisions": result.trace})

    def as_dict(self) -> dict[str, Any]:
        total = sum(self.replan_nfe)
        return {
            "env": self.env,
            "actions": self.actions,
            "replans": len(self.replan_nfe),
            "replan_nfe": list(self.replan_nfe),
            "replan_time_s": list(self.replan_time_s),
            "replan_decisions": list(self.replan_decisions),
            "fallbacks": self.fallbacks,
            "held_steps": self.held_steps,
            "nfe": total,
            "nfe_per_action": total / self.actions if self.actions else 0.0,
            "time_per_action_s": sum(self.replan_time_s) / self.actions if self.actions else 0.0,
            "traces": list(self.traces),
        }


@dataclass
class _EnvState:
    window: PlanWindow | None
    episode: _Episode
    step_count: int | None = None
    reference: torch.Tensor | None = None  # raw offset of relative tokens, set at each replan
    n_commit: int = 0  # tokens of the current window to execute before the next replan
    last_action: torch.Tensor | None = None  # the joint targets sent last
    hold_action: torch.Tensor | None = None  # what the current hold sends (None: not holding)


def _module_device(module: Any, fallback: torch.device) -> torch.device:
    if isinstance(module, nn.Module):
        for tensor in module.parameters():
            return tensor.device
        for tensor in module.buffers():
            return tensor.device
    return fallback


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


class ForgeTreePolicy(KeyedModule):
    """FORGE-Tree as a TorchRL policy: encoder -> planner -> action, with receding-horizon control.

    Every env (the leading batch dims of the input flattened, e.g. ``[B]`` or ``[B, 1]`` from a
    ``ParallelEnv`` of batch-``[1]`` envs) keeps a plan window of ``L`` normalized tokens whose
    token 0 is the step at which it was planned. Each call returns the env's next committed
    token, de-normalized and clipped into the Panda's joint limits (gripper into ``[-1, 1]``).
    After ``n_exec`` tokens the env replans: its new observation is encoded to a context, the
    window is shifted by ``n_exec`` (remaining tokens warm-started at ``warm_start_level`` from
    their clean estimate, the tail fresh ``N(0, I)`` at ``T``; see
    :func:`~forge_tree.modules.planning.plan_window.shift_window`) and planned until its first ``n_exec``
    tokens are clean. At an episode start every token is ``N(0, I)`` at ``T``. Committed tokens
    never change between replans.

    With ``action_frame="relative"`` (heads trained on windows with that frame, see
    :class:`~forge_tree.data.windows.WindowDataset`) a token is a joint target minus the joint
    positions observed at the replan step (:func:`~forge_tree.modules.robot.action_frames.action_reference`).
    The policy adds them back, and when it replans it moves the kept tokens to the new reference
    (:func:`~forge_tree.modules.planning.plan_window.offset_window`) before warm-starting them.

    Variants (same head and encoder): ``"diffusion_policy"`` (fresh window each replan, plain
    DDIM from ``T`` to 0 over the whole window, ``ceil(num_inference_steps / stride)`` NFE, no
    search, no guidance), ``"df"`` (stage-aware partial denoising along predicted stage
    boundaries, greedy, optional ``guidance``), ``"mctd"`` (DF + MCTD with the scene graph's
    return, prior, fast reward and guidance; needs ``scene_graph_fn``) and
    ``"mctd_no_scene_graph"`` (MCTD with a uniform prior and a smoothness/likelihood return).
    Predicted stage boundaries are gripper switches (sign changes after de-normalization) of the
    decoded plan ``x0_hat``.

    Episode resets: :meth:`reset` (all envs or some), and automatically, per env, when the input
    carries ``is_init`` True (TorchRL's ``InitTracker``) or a ``step_count`` (``StepCounter``)
    smaller than the one seen on the previous call. Without either key, call :meth:`reset`
    between episodes (``env.rollout`` does not). A change in the number of envs resets all.
    Resetting does not reseed the generator (:meth:`manual_seed` does).

    Statistics per episode and env (:meth:`stats`, :meth:`pop_stats`): NFE and wall time of every
    replan (the planning, not the batched encoder call), decisions, fallbacks, held steps (see
    ``hold_when_satisfied``), NFE per action and,
    with ``trace=True``, a decision trace per replan. Each call also writes the NFE it spent per
    env under ``planner_nfe``.

    Args:
        head (callable): eps-model ``head(x_t [B, L, D], t [B, L], context [B, d_c]) -> eps``, e.g. a
            :class:`~forge_tree.modules.diffusion.transformer.DiffusionHead` (its ``config`` gives
            ``horizon`` and ``context_dim``).
        encoder (callable): context encoder ``encoder(observation [B, ...], instruction) -> [B, d_c]``
            (frozen by wrapping in :class:`~forge_tree.modules.diffusion.encoders.FrozenEncoder`).
        action_normalizer (Normalizer): the action token statistics.

    Keyword Args:
        variant (str, optional): one of :data:`VARIANTS`. Defaults to ``"mctd"``.
        action_frame (str, optional): ``"absolute"`` or ``"relative"`` tokens, as the head was
            trained. Defaults to ``"absolute"``.
        observation_normalizer (Normalizer, optional): applied to observations before the encoder.
        scene_graph_fn (callable, optional): ``scene_graph_fn(scene, instruction) -> SceneGraph``
            for one env's ``scene`` TensorDict (batch ``[]``); needed by ``"mctd"`` and guided ``"df"``.
        ranking_scene_graph_fn (callable, optional): ``"mctd"`` only: the graph whose plan return
            ranks the candidates (the search's values and the plan it keeps), called as
            ``scene_graph_fn``, e.g. the same scene with another tracking model or tolerance, while
            ``scene_graph_fn``'s potential still guides and refines them. ``None``:
            ``scene_graph_fn`` does both. Defaults to ``None``.
        use_instruction (bool, optional): pass instructions to the encoder. Defaults to ``False``.
        schedule (CosineSchedule, optional): noise schedule. Defaults to ``CosineSchedule()``.
        kinematics (PandaKinematics, optional): joint limits for clipping. Defaults to a new one.
        horizon (int, optional): window length ``L``. Defaults to the head's ``horizon``.
        n_exec (int, optional): tokens executed between replans. Defaults to ``8``.
        commit_to_release (int, optional): when the gripper is closed at a replan and the plan opens
            it at token ``k >= n_exec``, execute this window through token ``k + commit_to_release``
            (capped at the horizon and at its clean prefix) before replanning. Without it a head that
            always places its release more than ``n_exec`` tokens ahead never releases: every replan
            pushes the release back (measured on StackCube, docs/results.md). ``None``: always
            ``n_exec``. Defaults to ``None``.
        commit_to_goal (int, optional): at a replan, judge the goal relations of the env's scene
            graph at every token of the new plan (:func:`~forge_tree.modules.scene.scoring.token_violations`,
            summed over relations); when they are least at token ``k >= n_exec``, by at least
            ``goal_progress`` below their value at token ``n_exec - 1``, execute through token
            ``k + commit_to_goal`` (capped as ``commit_to_release``). A head that plans the
            decisive motion in the second half of its window (PegInsertionSide: the push into the
            hole, docs/results.md) otherwise replans before it every time. Needs
            ``scene_graph_fn``. ``None``: off. Defaults to ``None``.
        goal_progress (float, optional): the least drop of the summed violation (metres for
            positional relations) that ``commit_to_goal`` acts on. Defaults to ``0.01``.
        hold_when_satisfied (bool, optional): while every goal relation of the env's scene graph
            holds in the observed scene (each ``phi_r`` is 0), hold the arm (``hold_target``)
            instead of executing the plan, and plan afresh once a relation breaks. Where the goal asks for
            a ``released`` object the held gripper command is open: a gripper closed on a cube
            turned between its fingers measures wider than the cube, which ``released`` reads as
            let go. A head trained on demos that end at the goal keeps moving after it and can undo
            the success (StackCube: it re-grasps the stacked cube, docs/results.md). Needs
            ``scene_graph_fn`` (or ``hold_scene_graph_fn``), for any variant. Defaults to ``False``.
        hold_scene_graph_fn (callable, optional): the graph ``hold_when_satisfied`` judges the goal
            relations with, called as ``scene_graph_fn``; e.g. the task's success tolerances
            (:meth:`~forge_tree.envs.scenes.SceneAdapter.success_graph`) while the planner aims
            with tighter ones. ``None``: ``scene_graph_fn``. Defaults to ``None``.
        hold_target (str, optional): the arm joint targets a hold sends. ``"observed"``: the arm's
            joint positions observed at the hold's first step (the first 7 observation entries, as
            for relative tokens), so the arm stops where it is; ``"last_action"``: the last targets
            sent, which the arm may not have reached: a hand pressed against the placed cube keeps
            pressing and the cube jitters, never static (StackCube, docs/results.md).
            Defaults to ``"observed"``.
        warm_start_level (int, optional): level of warm-started tokens. Defaults to ``600``.
        num_inference_steps (int, optional): base denoising grid size. Defaults to ``32``.
        stride (int, optional): grid jump of ``"diffusion_policy"``, ``"df"`` and of the greedy
            completion after a search. Defaults to ``2``.
        eta (float, optional): DDIM stochasticity of ``"df"`` and MCTD. Defaults to ``1.0``.
        diffusion_policy_eta (float, optional): DDIM stochasticity of ``"diffusion_policy"``.
            Defaults to ``0.0`` (deterministic DDIM).
        guidance (float, optional): guidance weight of ``"df"``. Defaults to ``0.0``.
        refine_steps (int, optional): smoothed gradient steps on each guided plan segment after
            its last denoising step (``"df"`` and MCTD; :class:`PartialDenoise`). Defaults to ``0``.
        refine_rate (float, optional): their step size, times the guidance weight. Defaults to ``0.1``.
        refine_max_step (float, optional): the most one of those steps may move any token entry
            (standardized units; :class:`PartialDenoise`). ``None``: unbounded. Defaults to ``None``.
        refine_mode (str, optional): ``"smoothed"`` steps (above) or ``"normalized"`` ones, whose
            largest entry moves by ``refine_rate`` (:class:`PartialDenoise`). Defaults to ``"smoothed"``.
        temperature (float, optional): noise temperature of ``"df"``. Defaults to ``1.0``.
        segment_lengths (tuple of int, optional): ``(min, max)`` ``"df"`` segment. Defaults to ``(8, 16)``.
        num_simulations (int, optional): MCTD budget per decision, ``>= 1``. Defaults to ``16``.
        meta_actions (MetaActionSpace, mapping or sequence of MetaAction, optional): MCTD grid; a
            mapping holds :class:`MetaActionSpace` keyword arguments (what a hydra config gives),
            e.g. ``{"lengths": [64], "start_window": 0}`` for whole-window edits from the frontier.
            Defaults to ``MetaActionSpace()`` (without guidance for ``"mctd_no_scene_graph"``).
        max_children (int, optional): children kept per expansion (by ``r_fast``). Defaults to ``8``.
        c_puct (float, optional): P-UCT exploration constant. Defaults to ``1.0``.
        max_time_s (float, optional): wall-clock cap per search. Defaults to ``None``.
        max_decisions (int, optional): searches per replan. Defaults to ``None`` (until clean).
        planner_options (mapping, optional): further :class:`~forge_tree.modules.planning.mctd.MCTDPlanner`
            keyword arguments (``backup``, ``rollout_depth``, ...).
        objective_weights (ObjectiveWeights or mapping, optional): prior, fast reward and scene-free
            return weights, and the weight of the plans' typicality under the head in the return
            (:func:`~forge_tree.modules.planning.objectives.plan_typicality`, off by default).
        gripper_threshold (float, optional): de-normalized gripper below this is closed. Defaults to ``0.0``.
        seed (int, optional): seeds a private generator (same seed, same actions).
        generator (torch.Generator, optional): the generator to use instead of ``seed``.
        trace (bool, optional): keep a decision trace per replan. Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from forge_tree.modules.diffusion.normalizer import Normalizer
        >>> from forge_tree.modules.diffusion.transformer import DiffusionHead
        >>> from forge_tree.modules.diffusion.encoders import StateEncoder
        >>> from forge_tree.modules.policy.policy import ForgeTreePolicy
        >>> head = DiffusionHead(context_dim=6, horizon=16, width=32, depth=1, num_heads=2)
        >>> policy = ForgeTreePolicy(
        ...     head, StateEncoder(6), Normalizer(torch.zeros(8), torch.full((8,), 0.1)),
        ...     variant="diffusion_policy", n_exec=4, num_inference_steps=8, stride=1, seed=0,
        ... )
        >>> td = policy(TensorDict(observation=torch.zeros(2, 1, 6), batch_size=[2, 1]))
        >>> td["action"].shape, td["planner_nfe"].flatten().tolist(), policy.stats()[0]["replan_nfe"]
        (torch.Size([2, 1, 8]), [8, 8], [8])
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
        variant: str = "mctd",
        action_frame: str = "absolute",
        observation_normalizer: Normalizer | None = None,
        scene_graph_fn: SceneGraphFn | None = None,
        ranking_scene_graph_fn: SceneGraphFn | None = None,
        use_instruction: bool = False,
        schedule: CosineSchedule | None = None,
        kinematics: PandaKinematics | None = None,
        horizon: int | None = None,
        n_exec: int = 8,
        commit_to_release: int | None = None,
        commit_to_goal: int | None = None,
        goal_progress: float = 0.01,
        hold_when_satisfied: bool = False,
        hold_target: str = "observed",
        hold_scene_graph_fn: SceneGraphFn | None = None,
        warm_start_level: int = 600,
        num_inference_steps: int = 32,
        stride: int = 2,
        eta: float = 1.0,
        diffusion_policy_eta: float = 0.0,
        guidance: float = 0.0,
        refine_steps: int = 0,
        refine_rate: float = 0.1,
        refine_max_step: float | None = None,
        refine_mode: str = "smoothed",
        temperature: float = 1.0,
        segment_lengths: tuple[int, int] = (8, 16),
        num_simulations: int = 16,
        meta_actions: MetaActionSpace | Mapping[str, Any] | Sequence[MetaAction] | None = None,
        max_children: int | None = 8,
        c_puct: float = 1.0,
        max_time_s: float | None = None,
        max_decisions: int | None = None,
        planner_options: Mapping[str, Any] | None = None,
        objective_weights: ObjectiveWeights | Mapping[str, float] | None = None,
        gripper_threshold: float = 0.0,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose one of {list(VARIANTS)}.")
        if action_frame not in ACTION_FRAMES:
            raise ValueError(f"unknown action_frame {action_frame!r}; choose one of {list(ACTION_FRAMES)}.")
        if num_simulations < 1:
            raise ValueError(f"num_simulations (the search budget) must be >= 1, got {num_simulations}.")
        if variant == "mctd" and scene_graph_fn is None:
            raise ValueError("variant 'mctd' needs a scene_graph_fn; use 'mctd_no_scene_graph' without a scene.")
        if variant == "df" and guidance != 0 and scene_graph_fn is None:
            raise ValueError("variant 'df' with guidance != 0 needs a scene_graph_fn for the potential.")
        if ranking_scene_graph_fn is not None and variant != "mctd":
            raise ValueError(
                f"ranking_scene_graph_fn ranks MCTD's candidates by their scene-graph return; variant {variant!r} "
                "ranks none (use variant 'mctd')."
            )
        if commit_to_goal is not None and scene_graph_fn is None:
            raise ValueError("commit_to_goal needs a scene_graph_fn to judge the plan's goal relations with.")
        if hold_when_satisfied and scene_graph_fn is None and hold_scene_graph_fn is None:
            raise ValueError("hold_when_satisfied needs a scene_graph_fn to judge the goal relations with.")
        if hold_target not in HOLD_TARGETS:
            raise ValueError(f"unknown hold_target {hold_target!r}; choose one of {list(HOLD_TARGETS)}.")
        if seed is not None and generator is not None:
            raise ValueError("give either seed or generator, not both.")
        config = getattr(head, "config", None)
        self.horizon = int(horizon if horizon is not None else getattr(config, "horizon", 64))
        if not 1 <= n_exec <= self.horizon:
            raise ValueError(f"n_exec must lie in [1, horizon={self.horizon}], got {n_exec}.")
        self.schedule = schedule if schedule is not None else CosineSchedule()
        if not 0 <= warm_start_level <= self.schedule.num_timesteps:
            raise ValueError(
                f"warm_start_level must lie in [0, {self.schedule.num_timesteps}], got {warm_start_level}."
            )
        self.context_dim = getattr(config, "context_dim", getattr(head, "context_dim", None))
        encoder_width = getattr(encoder, "context_dim", None)
        if self.context_dim is not None and encoder_width is not None and int(encoder_width) != self.context_dim:
            raise ValueError(
                f"the encoder gives a context of width {encoder_width}, but the head expects "
                f"context_dim={self.context_dim}."
            )

        self.variant = variant
        self.action_frame = action_frame
        self.head = head
        if isinstance(encoder, nn.Module) and not isinstance(encoder, FrozenEncoder):
            encoder = FrozenEncoder(encoder)
        self.encoder = encoder
        self.action_normalizer = action_normalizer
        self.observation_normalizer = observation_normalizer
        self.scene_graph_fn = scene_graph_fn
        self.ranking_scene_graph_fn = ranking_scene_graph_fn
        self.use_instruction = use_instruction
        self.action_dim = action_normalizer.dim
        self.n_exec = int(n_exec)
        if commit_to_release is not None and commit_to_release < 0:
            raise ValueError(f"commit_to_release must be >= 0 tokens (or None), got {commit_to_release}.")
        self.commit_to_release = None if commit_to_release is None else int(commit_to_release)
        if commit_to_goal is not None and commit_to_goal < 0:
            raise ValueError(f"commit_to_goal must be >= 0 tokens (or None), got {commit_to_goal}.")
        if goal_progress < 0:
            raise ValueError(f"goal_progress must be >= 0, got {goal_progress}.")
        self.commit_to_goal = None if commit_to_goal is None else int(commit_to_goal)
        self.goal_progress = float(goal_progress)
        self.hold_when_satisfied = bool(hold_when_satisfied)
        self.hold_target = hold_target
        self.hold_scene_graph_fn = hold_scene_graph_fn
        self.warm_start_level = int(warm_start_level)
        self.gripper_threshold = float(gripper_threshold)
        if isinstance(objective_weights, Mapping):
            try:
                objective_weights = ObjectiveWeights(**objective_weights)
            except TypeError as err:
                raise ValueError(
                    f"objective_weights {dict(objective_weights)} are not ObjectiveWeights fields: {err}"
                ) from None
        self.objective_weights = objective_weights or ObjectiveWeights()
        self.trace = trace
        self._seed = seed
        self._generator = generator

        kinematics = kinematics if kinematics is not None else PandaKinematics()
        low, high = kinematics.joint_limits
        self.register_buffer("action_low", torch.cat([low.float(), torch.tensor(_GRIPPER_RANGE[:1])]))
        self.register_buffer("action_high", torch.cat([high.float(), torch.tensor(_GRIPPER_RANGE[1:])]))
        if self.action_low.numel() != self.action_dim:
            raise ValueError(f"action tokens have {self.action_dim} entries, expected 7 joints + gripper.")

        self.replanner = self._make_replanner(
            num_inference_steps=num_inference_steps, stride=stride, eta=eta,
            diffusion_policy_eta=diffusion_policy_eta, guidance=guidance, temperature=temperature,
            refine_steps=refine_steps, refine_rate=refine_rate, refine_max_step=refine_max_step,
            refine_mode=refine_mode, segment_lengths=segment_lengths, num_simulations=num_simulations,
            meta_actions=meta_actions, max_children=max_children, c_puct=c_puct, max_time_s=max_time_s,
            max_decisions=max_decisions, planner_options=dict(planner_options or {}),
        )
        self._envs: list[_EnvState] = []
        self._finished: list[dict[str, Any]] = []
        self.tensor_keys = self._AcceptedKeys()
        self._sync_keys()

    def _make_replanner(
        self,
        *,
        num_inference_steps: int,
        stride: int,
        eta: float,
        diffusion_policy_eta: float,
        guidance: float,
        temperature: float,
        refine_steps: int,
        refine_rate: float,
        refine_max_step: float | None,
        refine_mode: str,
        segment_lengths: tuple[int, int],
        num_simulations: int,
        meta_actions: MetaActionSpace | Mapping[str, Any] | Sequence[MetaAction] | None,
        max_children: int | None,
        c_puct: float,
        max_time_s: float | None,
        max_decisions: int | None,
        planner_options: dict[str, Any],
    ) -> FullSequenceReplanner | StageReplanner | SearchReplanner:
        def denoiser(eta_value: float, **refine: Any) -> PartialDenoise:
            return PartialDenoise(
                self.head, self.schedule, num_inference_steps=num_inference_steps, eta=eta_value,
                context_dim=self.context_dim, **refine,
            )

        if self.variant == "diffusion_policy":
            return FullSequenceReplanner(denoiser(diffusion_policy_eta), stride=stride)
        sampler = denoiser(
            eta, refine_steps=refine_steps, refine_rate=refine_rate, refine_max_step=refine_max_step,
            refine_mode=refine_mode,
        )
        if self.variant == "df":
            return StageReplanner(
                sampler, stride=stride, guidance=guidance, temperature=temperature, segment_lengths=segment_lengths
            )
        if isinstance(meta_actions, Mapping):
            grid = dict(meta_actions)
            if self.variant == "mctd_no_scene_graph" and any(float(w) != 0 for w in grid.get("guidance", ())):
                raise ValueError("variant 'mctd_no_scene_graph' has no potential to guide with; use guidance=[0.0].")
            if self.variant == "mctd_no_scene_graph":
                grid.setdefault("guidance", (0.0,))
            try:
                meta_actions = MetaActionSpace(**grid)
            except TypeError as err:
                raise ValueError(f"meta_actions {grid} are not MetaActionSpace options: {err}") from None
        if meta_actions is None:
            meta_actions = MetaActionSpace() if self.variant == "mctd" else MetaActionSpace(guidance=(0.0,))
        planner = MCTDPlanner(
            sampler, meta_actions=meta_actions, num_simulations=num_simulations, max_children=max_children,
            c_puct=c_puct, max_time_s=max_time_s, **planner_options,
        )
        completion = StageReplanner(sampler, stride=stride, temperature=temperature, segment_lengths=segment_lengths)
        return SearchReplanner(
            planner, completion, max_decisions=max_decisions, uses_scene=self.variant == "mctd"
        )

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
    def _uses_scene(self) -> bool:
        return bool(self.replanner.uses_scene)

    @property
    def _reads_scene(self) -> bool:
        return self._uses_scene or self.hold_when_satisfied or self.commit_to_goal is not None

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

    # ---------------------------------------------------------------------------------- state
    @property
    def device(self) -> torch.device:
        """Where plans live: the head's device."""
        return _module_device(self.head, self.action_low.device)

    def _rng(self) -> torch.Generator | None:
        device = self.device
        if self._seed is not None and (self._generator is None or self._generator.device != device):
            self._generator = torch.Generator(device=device).manual_seed(self._seed)
        return self._generator

    def manual_seed(self, seed: int) -> ForgeTreePolicy:
        """Reseeds the policy's generator (plans already made are kept; see :meth:`reset`)."""
        self._seed, self._generator = int(seed), None
        return self

    def reset(self, env_ids: int | Sequence[int] | torch.Tensor | None = None) -> None:
        """Starts a new episode for ``env_ids`` (flattened env indices, or a bool mask); all if ``None``.

        Their plans are dropped (the next call plans from ``N(0, I)`` at ``T``) and their episode
        statistics are closed (kept for :meth:`pop_stats`). Before the first call it does nothing.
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
        self._envs[i] = _EnvState(window=None, episode=_Episode(i))

    def _sync_envs(self, n: int) -> None:
        if len(self._envs) == n:
            return
        if self._envs:
            logger.info(
                "ForgeTreePolicy: the batch changed from %d to %d envs; resetting every plan.", len(self._envs), n
            )
            self.reset()
        self._envs = [_EnvState(window=None, episode=_Episode(i)) for i in range(n)]

    def _detect_resets(self, tensordict: TensorDictBase, n: int) -> None:
        keys = self.tensor_keys
        is_init = tensordict.get(keys.is_init, None)
        if is_init is not None:
            for i in is_init.reshape(n, -1).any(-1).nonzero().flatten().tolist():
                self._reset_env(i)
        step_count = tensordict.get(keys.step_count, None)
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
            state.episode = _Episode(i)
        return out

    # -------------------------------------------------------------------------------- planning
    def boundaries(self, x0_hat: torch.Tensor) -> list[int]:
        """Predicted stage boundaries of a decoded plan ``x0_hat [L, D]`` (normalized)."""
        gripper = self.action_normalizer.denormalize(x0_hat)[..., self.action_dim - 1]
        return predicted_boundaries(gripper, threshold=self.gripper_threshold)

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

    def _reference(self, observation: torch.Tensor) -> torch.Tensor | None:
        if self.action_frame == "absolute":
            return None
        return action_reference(observation.float(), self.action_dim).to(self.device)

    def _objectives(
        self,
        graph: SceneGraph | None,
        reference: torch.Tensor | None,
        context: torch.Tensor | None = None,
        ranking_graph: SceneGraph | None = None,
    ) -> PlanObjectives | None:
        def denormalize(tokens: torch.Tensor) -> torch.Tensor:
            return self.denormalize(tokens, reference)

        if self.variant == "mctd_no_scene_graph":
            objectives = smoothness_objectives(denormalize, weights=self.objective_weights)
        elif not self._uses_scene:
            return None
        else:
            objectives = scene_graph_objectives(
                graph, denormalize, self.boundaries, weights=self.objective_weights, breakdown=self.trace,
                ranking_graph=ranking_graph,
            )
        weight = self.objective_weights.typicality
        if weight != 0 and context is not None:
            objectives = with_typicality(
                objectives, lambda x0: plan_typicality(self.head, self.schedule, context, x0), weight
            )
        return objectives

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
        self, window: PlanWindow, graph: SceneGraph | None = None, reference: torch.Tensor | None = None
    ) -> int:
        """How many tokens of a new plan to execute: ``n_exec``, or through a planned release or
        the plan's nearest approach to the goal, whichever is later."""
        noisy = (window.t > 0).nonzero().flatten()
        limit = min(self.horizon, int(noisy[0]) if noisy.numel() else self.horizon)
        ends = [self.n_exec]
        release = self._release_token(window)
        if release is not None:
            ends.append(min(release + self.commit_to_release + 1, limit))
        if self.commit_to_goal is not None and graph is not None:
            goal = self._goal_token(window, graph, reference, limit)
            if goal is not None:
                ends.append(min(goal + self.commit_to_goal + 1, limit))
        return max(ends)

    def _release_token(self, window: PlanWindow) -> int | None:
        """Token ``k >= n_exec`` at which a plan that holds at token 0 opens the gripper, else ``None``."""
        if self.commit_to_release is None:
            return None
        gripper = self.action_normalizer.denormalize(window.x)[:, self.action_dim - 1]  # never relative
        switches = predicted_boundaries(gripper, threshold=self.gripper_threshold)
        if not bool(gripper[0] < self.gripper_threshold) or not switches:
            return None  # open at the replan (a grasp ahead, not a release), or no switch
        release = switches[0] + 1  # closed at token 0: the first switch opens the gripper
        return release if release >= self.n_exec else None

    def _goal_token(
        self, window: PlanWindow, graph: SceneGraph, reference: torch.Tensor | None, limit: int
    ) -> int | None:
        """Token ``k >= n_exec`` (before ``limit``) where the plan's summed goal violation is least,
        if that is ``goal_progress`` below its value at ``n_exec - 1``, else ``None``."""
        joints = self.denormalize(window.x[:limit], reference)
        violation = token_violations(graph, joints).sum(-1)
        if violation.numel() <= self.n_exec:
            return None
        best = int(violation.argmin())
        if best < self.n_exec or float(violation[self.n_exec - 1] - violation[best]) < self.goal_progress:
            return None
        return best

    def _replan(
        self, due: list[int], observation: torch.Tensor, tensordict: TensorDictBase, nfe: torch.Tensor
    ) -> None:
        keys = self.tensor_keys
        n = observation.shape[0]
        judges_goal = self.commit_to_goal is not None
        needs_text = self.use_instruction or self._uses_scene or judges_goal
        instructions = _instruction_list(tensordict.get(keys.instruction, None), n) if needs_text else [""] * n
        if self.use_instruction and keys.instruction not in tensordict.keys(include_nested=True):
            raise KeyError(f"this policy encodes instructions but the input has no {keys.instruction!r} entry.")
        scenes = None
        if self._uses_scene or judges_goal:
            if keys.scene not in tensordict.keys(include_nested=True):
                raise KeyError(
                    f"variant {self.variant!r} builds a scene graph but the input has no {keys.scene!r} entry."
                )
            scenes = tensordict.get(keys.scene).reshape(n)
        context = self._encode(
            observation[due].to(self.device), [instructions[i] for i in due] if self.use_instruction else None
        )
        generator = self._rng()
        for row, i in enumerate(due):
            state = self._envs[i]
            start = time.perf_counter()
            reference = self._reference(observation[i])
            window = self._next_window(state, reference, generator)
            # one graph per replan serves the planner's objectives and the goal commit
            graph = None if scenes is None else self.scene_graph_fn(scenes[i], instructions[i])
            ranking_graph = None
            if self.ranking_scene_graph_fn is not None and scenes is not None:
                ranking_graph = self.ranking_scene_graph_fn(scenes[i], instructions[i])
            objectives = self._objectives(graph, reference, context[row], ranking_graph)
            result = self.replanner.replan(
                window, context[row], objectives, self.boundaries,
                n_exec=self.n_exec, generator=generator, trace=self.trace,
            )
            if result.fallback:
                logger.warning("ForgeTreePolicy: env %d kept its current plan (the planner found no candidate).", i)
            state.window = result.window
            state.window.pointer = 0
            state.reference = reference
            state.n_commit = self._commit_length(state.window, graph, reference)
            state.episode.record(result, time.perf_counter() - start, trace=self.trace)
            nfe[i] = result.nfe

    def _satisfied(self, tensordict: TensorDictBase, n: int) -> list[bool | str]:
        """Per env: every goal relation holds in the observed scene and an action was sent before
        (``"open"`` where a relation asks for a release, else ``True``), or ``False``."""
        keys = self.tensor_keys
        if keys.scene not in tensordict.keys(include_nested=True):
            raise KeyError(f"hold_when_satisfied judges the scene graph but the input has no {keys.scene!r} entry.")
        scenes = tensordict.get(keys.scene).reshape(n)
        instructions = _instruction_list(tensordict.get(keys.instruction, None), n)
        out = []
        for i, state in enumerate(self._envs):
            if state.last_action is None:
                out.append(False)
                continue
            graph = (self.hold_scene_graph_fn or self.scene_graph_fn)(scenes[i], instructions[i])
            violations = graph.violations()
            if not (violations.numel() and bool((violations <= 0).all())):
                out.append(False)
            else:
                out.append("open" if any(r.kind == "released" for r in graph.relations) else True)
        return out

    def _hold_action(self, last_action: torch.Tensor, observation: torch.Tensor, *, open_gripper: bool) -> torch.Tensor:
        """The joint targets of a hold that starts now (see ``hold_target``)."""
        target = last_action.clone()
        if self.hold_target == "observed":
            joints = action_reference(observation.float(), self.action_dim).to(target)
            target[:-1] = joints[:-1]  # the arm; the gripper command stays
        if open_gripper:
            target[-1] = self.action_high[-1]
        return target

    # --------------------------------------------------------------------------------- forward
    def clip(self, action: torch.Tensor) -> torch.Tensor:
        """Clamps joint targets ``[..., 8]`` into the joint limits and the gripper into ``[-1, 1]``."""
        return torch.maximum(torch.minimum(action, self.action_high.to(action)), self.action_low.to(action))

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        batch = tensordict.batch_size
        raw = tensordict.get(keys.observation)
        n = batch.numel()
        observation = raw.reshape(n, *raw.shape[len(batch):])
        if not torch.isfinite(observation).all():
            raise ValueError(f"the input entry {keys.observation!r} contains NaN or inf.")
        self._sync_envs(n)
        self._detect_resets(tensordict, n)
        holding = self._satisfied(tensordict, n) if self.hold_when_satisfied else [False] * n
        due = [
            i for i, s in enumerate(self._envs)
            if not holding[i] and (s.window is None or s.window.pointer >= s.n_commit)
        ]
        nfe = torch.zeros(n, dtype=torch.int64)
        if due:
            self._replan(due, observation, tensordict, nfe)
        targets = []
        for i, (state, hold) in enumerate(zip(self._envs, holding)):
            if hold:
                state.window = None  # plan afresh once a relation breaks
                state.episode.held_steps += 1
                if state.hold_action is None:
                    state.hold_action = self._hold_action(state.last_action, observation[i], open_gripper=hold == "open")
                targets.append(state.hold_action)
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
