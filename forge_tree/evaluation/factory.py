"""Build evaluation policies from trained checkpoints, validating everything before an episode runs."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal, Mapping, NamedTuple, Sequence

from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase

from forge_tree.envs.control_modes import ACTION_DIMS
from forge_tree.envs.scenes import scene_graph_for
from forge_tree.envs.task_specs import get_task_spec
from forge_tree.evaluation.settings import (
    CONFIG_DIR,
    evaluation_settings,
    make_scorers,
    policy_options,
    ranker_for,
    ranking_value,
    rule_options,
)
from forge_tree.modules.diffusion.encoders import StateEncoder
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.policy.options import ExecutionOptions, SamplingOptions, SearchOptions, options_from
from forge_tree.modules.policy.policy import ForgeTreePolicy, SceneBuilder
from forge_tree.modules.policy.rules import RULES, CommitToGoal, ExecutionRule, HoldWhenSatisfied
from forge_tree.modules.robot.action_frames import ACTION_FRAMES
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.scene.scorer import PlanScorer
from forge_tree.modules.planning.plan_value import PlanValue
from forge_tree.training.checkpoint import load_diffusion_head
from forge_tree.training.plan_value import load_plan_value

__all__ = [
    "EVALUATION_VARIANTS",
    "EvaluationVariant",
    "HEAD_FOR_VARIANT",
    "HEAD_SETTINGS",
    "from_checkpoint",
    "head_settings",
    "load_head",
    "load_ranker_value",
    "make_policy",
    "make_rules",
    "ranks_candidates",
]


class EvaluationVariant(NamedTuple):
    """What an evaluation variant plans with: a planner, a trained head, and whether a scorer guides it."""

    planner: str
    head: str
    scored: bool


EVALUATION_VARIANTS: dict[str, EvaluationVariant] = {
    "diffusion_policy": EvaluationVariant("diffusion_policy", "full_sequence", False),
    "df": EvaluationVariant("df", "stage", True),  # the scorer guides it where sampling.guidance != 0
    "mctd": EvaluationVariant("mctd", "stage", True),
    "mctd_no_scene_graph": EvaluationVariant("mctd", "stage", False),
    "mctd_no_stage": EvaluationVariant("mctd", "random_all", True),
    # MCTD's equal-compute baselines, on the head MCTD searches with: N fresh samples, the scorer's
    # (or the ranker's) return keeps one / one kept at random; N matches one MCTD decision's plan
    # evaluations unless search.candidates gives it (forge_tree.modules.policy.planners.matched_candidates)
    "best_of_n": EvaluationVariant("best_of_n", "stage", True),
    "random_of_n": EvaluationVariant("random_of_n", "stage", False),
}
HEAD_FOR_VARIANT = {name: variant.head for name, variant in EVALUATION_VARIANTS.items()}


def ranks_candidates(variant: str) -> bool:
    """``variant`` ranks candidates by a return (MCTD's and best-of-N's): what a ranker acts on.

    A learned :class:`~forge_tree.modules.planning.plan_value.PlanValue` ranks any of them; a scorer
    (``ranking``'s scene-graph options) only those that read the scene, so ``"mctd_no_scene_graph"``
    ranks by a value or by its own scene-free return.

    Examples:
        >>> ranks_candidates("best_of_n"), ranks_candidates("mctd_no_scene_graph"), ranks_candidates("df")
        (True, True, False)
    """
    return EVALUATION_VARIANTS[variant].planner in ("mctd", "best_of_n")


class CheckpointError(ValueError):
    """A checkpoint is missing or does not fit the task / variant."""


HEAD_SETTINGS = ("observation_history", "horizon", "action_frame", "control_mode")
"""What a policy's settings may require of a head: its observation history, window length, action
frame and control mode."""


def head_settings(head: Any, ckpt: Mapping[str, Any]) -> dict[str, Any]:
    """A checkpoint's :data:`HEAD_SETTINGS`, as it was trained."""
    return {
        "observation_history": int(ckpt.get("encoder", {}).get("history", 1)),
        "horizon": int(head.config.horizon),
        "action_frame": str(ckpt.get("action_frame", "absolute")),
        "control_mode": str(ckpt.get("control_mode", "pd_joint_pos")),
    }


def load_head(
    path: str | os.PathLike,
    *,
    env_id: str,
    observation_dim: int,
    expect: Mapping[str, Any] | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Load a trained head and check it was trained for ``env_id`` with this action/observation space.

    ``expect`` holds what the policy's settings require of the head (any of :data:`HEAD_SETTINGS`;
    ``None`` values are not checked): a head trained otherwise is refused, naming both.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(
            f"checkpoint not found: {path} (train one with recipes/df_train.py, see docs/results.md)"
        )
    head, ckpt = load_diffusion_head(path)
    trained_on = ckpt.get("config", {}).get("task", {}).get("name")
    if trained_on is not None and trained_on != env_id:
        raise CheckpointError(f"{path} was trained on {trained_on}, not {env_id}")
    action = ckpt["normalization"]["action"]
    control_mode = ckpt.get("control_mode", "pd_joint_pos")
    if control_mode not in ACTION_DIMS:
        raise CheckpointError(f"{path} drives control_mode {control_mode!r}; expected one of {list(ACTION_DIMS)}")
    dim = ACTION_DIMS[control_mode]
    if action["mean"].numel() != dim or head.config.action_dim != dim:
        raise CheckpointError(
            f"{path} has {action['mean'].numel()}-D actions; its control mode {control_mode} has {dim}-D actions"
        )
    frame = ckpt.get("action_frame", "absolute")
    if frame not in ACTION_FRAMES:
        raise CheckpointError(f"{path} has action_frame {frame!r}; expected one of {list(ACTION_FRAMES)}")
    obs_dim = ckpt["normalization"]["observation"]["mean"].numel()
    if obs_dim != observation_dim:
        raise CheckpointError(f"{path} expects {obs_dim}-D observations, {env_id} gives {observation_dim}")
    expect = {k: v for k, v in (expect or {}).items() if v is not None}
    unknown = sorted(set(expect) - set(HEAD_SETTINGS))
    if unknown:
        raise ValueError(f"unknown head setting(s) {unknown}; the settings are {list(HEAD_SETTINGS)}")
    trained = head_settings(head, ckpt)
    differ = [k for k in HEAD_SETTINGS if k in expect and expect[k] != trained[k]]
    if differ:
        hint = (
            f" (an env stacks {trained['observation_history']} observations with "
            f"TransformedEnv(env, forge_tree.envs.observation_history({trained['observation_history']})))"
            if "observation_history" in differ else ""
        )
        raise CheckpointError(
            f"{path} was trained with " + ", ".join(f"{k}={trained[k]!r}" for k in differ)
            + "; the policy's settings ask for " + ", ".join(f"{k}={expect[k]!r}" for k in differ) + hint
        )
    return head, ckpt


def make_rules(options: Mapping[str, Mapping[str, Any] | None], *, scorer: PlanScorer) -> list[ExecutionRule]:
    """Execution rules from ``{name: options or None (off)}`` (names of
    :data:`~forge_tree.modules.policy.rules.RULES`), in that order.

    The rules that judge the scene judge it as the planner does: ``commit_to_goal`` with ``scorer``
    (its tolerances and rollout dynamics), ``hold_when_satisfied`` with its tolerances, unless their
    options say otherwise.

    Examples:
        >>> make_rules({"commit_through_release": {"extra": 2}, "commit_to_goal": None}, scorer=PlanScorer())
        [CommitThroughRelease(extra=2)]
    """
    rules = []
    for name, values in options.items():
        if values is None:
            continue
        if name not in RULES:
            raise ValueError(f"unknown execution rule {name!r}; the rules are {sorted(RULES)}")
        values = dict(values)
        if RULES[name] is CommitToGoal:
            values.setdefault("scorer", scorer)
        if RULES[name] is HoldWhenSatisfied:
            values.setdefault("tolerances", scorer.tolerances)
        try:
            rules.append(RULES[name](**values))
        except TypeError as err:
            raise ValueError(f"rules.{name}: {err}") from None
    return rules


def make_policy(
    variant: str,
    checkpoint: str | os.PathLike,
    *,
    env_id: str,
    observation_dim: int,
    scene_builder: SceneBuilder | None = None,
    scorer: PlanScorer | None = None,
    ranker: PlanScorer | PlanValue | str | os.PathLike | None = None,
    rules: Sequence[ExecutionRule] = (),
    execution: ExecutionOptions | Mapping[str, Any] | None = None,
    sampling: SamplingOptions | Mapping[str, Any] | None = None,
    search: SearchOptions | Mapping[str, Any] | None = None,
    seed: int | None = 0,
    kinematics: PandaKinematics | None = None,
    expect: Mapping[str, Any] | None = None,
    episode_resets: Literal["auto", "manual"] = "manual",
) -> ForgeTreePolicy:
    """A :class:`ForgeTreePolicy` for an evaluation ``variant`` (see :data:`EVALUATION_VARIANTS`).

    The head and its statistics come from ``checkpoint`` (the encoder stacks as many observations as
    the head was trained on). ``scorer`` guides and ranks the variants that plan with one (``"mctd"``,
    ``"mctd_no_stage"``, ``"best_of_n"``, and ``"df"`` where ``sampling.guidance != 0``), ``ranker``
    ranks instead where they rank candidates (MCTD's, best-of-N's): another scorer, or a learned
    :class:`~forge_tree.modules.planning.plan_value.PlanValue` (or the path of one, loaded by
    :func:`load_ranker_value` for this task and head; best-of-N ranked by it gets no scorer, as it
    neither guides nor reads the scene). ``"mctd_no_scene_graph"`` gets no scorer: MCTD with every
    guidance weight 0, ranked by a ``PlanValue`` ranker where one is given (a scorer ranker is
    dropped, being a scene graph), else by a scene-free return; ``"random_of_n"`` gets neither
    (best-of-N's samples, one kept at random). ``"best_of_n"`` and ``"random_of_n"``
    sample ``search.candidates`` windows per replan, by default as many as spend the plan evaluations
    of one MCTD decision of ``search``'s grid (:func:`~forge_tree.modules.policy.planners.matched_candidates`). Every variant gets the same ``rules`` and, where the scorer or a rule
    reads the scene, ``scene_builder``. A checkpoint whose head differs from ``expect`` (see
    :func:`load_head`) or from ``execution.horizon`` is refused before the policy is built.

    ``episode_resets`` defaults to ``"manual"``: the harnesses that build their policies here
    (:func:`~forge_tree.evaluation.runner.run_episodes`, ``benchmarks/``) call ``policy.reset()``
    between the episodes they drive. For TorchRL's collectors and rollouts, which do not, build the
    policy with :func:`from_checkpoint` (``"auto"``: episodes start at the input's ``is_init``).
    """
    if variant not in EVALUATION_VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {sorted(EVALUATION_VARIANTS)}")
    get_task_spec(env_id)
    planner, _, scored = EVALUATION_VARIANTS[variant]
    sampling = options_from(SamplingOptions, sampling)
    if planner == "df":
        scored = sampling.guidance != 0
    if scored and scorer is None:
        raise ValueError(
            f"variant {variant!r} plans with a scorer: give scorer= and scene_builder= "
            "('mctd_no_scene_graph' searches without one)."
        )
    execution = options_from(ExecutionOptions, execution)
    expect = {"horizon": execution.horizon, **(expect or {})}
    head, ckpt = load_head(checkpoint, env_id=env_id, observation_dim=observation_dim, expect=expect)
    norm = ckpt["normalization"]
    ranks = ranks_candidates(variant)
    if ranks and isinstance(ranker, (str, os.PathLike)):
        ranker = load_ranker_value(ranker, env_id=env_id, head=head, horizon=execution.horizon)
    if ranks and planner == "best_of_n" and isinstance(ranker, PlanValue):
        scored = False  # the value ranks; nothing guides best-of-N's samples
    if not (ranks and (scored or isinstance(ranker, PlanValue))):
        ranker = None  # a scene-free search is ranked by a learned value only, never by a scene-graph scorer
    reads_scene = scored or any(rule.needs_scene for rule in rules)
    return ForgeTreePolicy(
        head,
        StateEncoder.from_config(ckpt.get("encoder", {}), observation_dim=observation_dim),
        Normalizer.from_state_dict(norm["action"]),
        planner=planner,
        scene_builder=scene_builder if reads_scene else None,
        scorer=scorer if scored else None,
        ranker=ranker,
        rules=rules,
        execution=execution,
        sampling=sampling,
        search=search,
        observation_normalizer=Normalizer.from_state_dict(norm["observation"]),
        action_frame=str(ckpt.get("action_frame", "absolute")),
        control_mode=str(ckpt.get("control_mode", "pd_joint_pos")),
        kinematics=kinematics,
        seed=seed,
        episode_resets=episode_resets,
    )


def load_ranker_value(
    path: str | os.PathLike, *, env_id: str, head: Any, horizon: int | None = None
) -> PlanValue:
    """The :class:`~forge_tree.modules.planning.plan_value.PlanValue` at ``path``, fitted for ``env_id`` and ``head``.

    Its context width and token width must be ``head``'s, its plan length ``horizon`` (the policy's
    window; ``None``: the head's).

    Raises:
        CheckpointError: no file at ``path``.
        PlanValueMismatch: the value was fitted for another task or shape (both named).
    """
    if not Path(path).is_file():
        raise CheckpointError(
            f"plan value not found: {path} (fit one with benchmarks/plan_value_ranking.py train)"
        )
    config = head.config
    return load_plan_value(
        path, env_id=env_id, context_dim=int(config.context_dim),
        horizon=int(horizon if horizon is not None else config.horizon), action_dim=int(config.action_dim),
    )


_OPTION_GROUPS = ("execution", "sampling", "search")


def from_checkpoint(
    path: str | os.PathLike,
    *,
    env: EnvBase,
    variant: str = "diffusion_policy",
    env_id: str | None = None,
    task: str | None = None,
    config_dir: str | os.PathLike = CONFIG_DIR,
    episode_resets: Literal["auto", "manual"] = "auto",
    **options: Any,
) -> ForgeTreePolicy:
    """A :class:`ForgeTreePolicy` of ``variant`` for ``env``, from a trained head, with the evaluation's settings.

    The observation size comes from ``env.observation_spec["observation"]`` (its last dim; a
    ``CatFrames`` history ``[H, d_obs]`` must stack as many observations as the head was trained
    on), the task from the env's ``env_id`` (a :class:`~forge_tree.envs.ManiSkillEnv`, or a
    ``TransformedEnv`` of one; give ``env_id=`` for others, e.g. a ``ParallelEnv``) and, where the env
    has one, its ``control_mode`` must be the head's. The options are those of
    ``recipes/evaluate.py task=<task>`` for that variant (:func:`~forge_tree.evaluation.settings.evaluation_settings`:
    the library's defaults, ``evaluate.yaml``, the task file's ``evaluate:`` block; ``task`` names the
    file, else the one whose ``name`` is the env id): its ``policy`` groups (with ``variant_policy``),
    its ``rules``, its scorer and ranker (the task's scene adapter with ``predicates``, ``dynamics``,
    ``weights`` and ``ranking``, or ``ranking.value``'s plan value), its seed. MCTD's budget is ``search.num_simulations`` (evaluate.py
    runs one per entry of ``budgets``): give ``search={"num_simulations": 16}``.

    Args:
        path: the checkpoint (``recipes/df_train.py``'s output, e.g. ``checkpoints/StackCube-v1/dp_full_sequence.pt``).

    Keyword Args:
        env: the env the policy will drive.
        variant: one of :data:`EVALUATION_VARIANTS`. Defaults to ``"diffusion_policy"``.
        env_id: the task, where the env does not say. Defaults to the env's ``env_id``.
        task: the task file (``recipes/config/task/<task>.yaml``) whose settings to take. Defaults to
            the one whose ``name`` is the env id (none: the library's defaults and evaluate.yaml).
        config_dir: where ``evaluate.yaml`` and ``task/`` are. Defaults to the repository's ``recipes/config``.
        episode_resets: the policy's (see :class:`ForgeTreePolicy`). Defaults to ``"auto"``: episodes
            start where the input's ``is_init`` says (wrap the env in TorchRL's ``InitTracker``).
        **options: :func:`make_policy`'s keywords over the settings: ``execution``, ``sampling`` and
            ``search`` as mappings change those fields only (as option dataclasses, replace the group);
            ``rules``, ``scorer``, ``ranker``, ``scene_builder``, ``seed``, ``kinematics``, ``expect`` replace.

    Raises:
        CheckpointError: the checkpoint is missing, or was trained for another task, observation size,
            observation history or control mode than the env's.

    Examples:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> from forge_tree import ManiSkillEnv
        >>> env = TransformedEnv(ManiSkillEnv("StackCube-v1"), InitTracker())  # doctest: +SKIP
        >>> policy = from_checkpoint("checkpoints/StackCube-v1/dp_full_sequence.pt", env=env)  # doctest: +SKIP
        >>> env.rollout(4, policy)["action"].shape  # doctest: +SKIP
        torch.Size([1, 4, 8])
    """
    observation_dim, history = _observation_size(env)
    found = _env_attribute(env, "env_id")
    if env_id is None:
        env_id = found
    if env_id is None:
        raise ValueError(f"cannot read the task from a {type(env).__name__}: give env_id=")
    if found is not None and found != env_id:
        raise ValueError(f"env_id={env_id!r}, but the env runs {found!r}")
    unknown = sorted(set(options) - set(_FROM_CHECKPOINT_OPTIONS))
    if unknown:
        raise TypeError(f"from_checkpoint() got unknown option(s) {unknown}; it takes {sorted(_FROM_CHECKPOINT_OPTIONS)}")
    if variant not in EVALUATION_VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {sorted(EVALUATION_VARIANTS)}")
    # what the env asks of the head, checked by load_head (in make_policy) with the settings' own
    options["expect"] = {
        "observation_history": history,
        "control_mode": _env_attribute(env, "control_mode"),
        **(options.get("expect") or {}),
    }
    settings = evaluation_settings(task, env_id=env_id, config_dir=config_dir)
    defaults = policy_options(settings, variant)
    for group in _OPTION_GROUPS:
        given = options.get(group)
        if given is None:
            options[group] = defaults[group]
        elif isinstance(given, Mapping):
            options[group] = {**defaults[group], **given}
    options.setdefault("seed", defaults["seed"])
    if not {"scorer", "ranker", "rules", "scene_builder"} <= set(options):
        adapter = scene_graph_for(env_id)
        scorer, _ = make_scorers(settings, adapter)
        options.setdefault("scorer", scorer)
        judge = options["scorer"] if options["scorer"] is not None else scorer
        value = ranking_value(settings)  # a learned plan value, or the planner's scorer with ranking's overrides
        options.setdefault("ranker", value if value is not None else ranker_for(settings, judge))
        options.setdefault("rules", make_rules(rule_options(settings), scorer=judge))  # they judge as the planner
        options.setdefault("scene_builder", adapter)
    return make_policy(
        variant, path, env_id=env_id, observation_dim=observation_dim, episode_resets=episode_resets, **options
    )


_FROM_CHECKPOINT_OPTIONS = (
    "scene_builder", "scorer", "ranker", "rules", "execution", "sampling", "search", "seed", "kinematics", "expect",
)


def _observation_size(env: Any) -> tuple[int, int]:
    """``(d_obs, H)`` of the env's ``observation`` entry: ``[*B, d_obs]`` (``H = 1``) or ``[*B, H, d_obs]``."""
    try:
        spec = env.observation_spec["observation"]
    except (AttributeError, KeyError):
        raise ValueError(f"the {type(env).__name__} has no observation_spec['observation'] to read the size from") from None
    per_env = tuple(spec.shape[len(getattr(env, "batch_size", ())):])
    if len(per_env) not in (1, 2):
        raise ValueError(
            f"the env's observations have per-env shape {per_env}; expected [d_obs] or a history [H, d_obs]"
        )
    return int(per_env[-1]), int(per_env[0]) if len(per_env) == 2 else 1


def _env_attribute(env: Any, name: str) -> str | None:
    """``env``'s (or its base env's, through transforms) string attribute ``name``; ``None`` where it
    has none or is a batched env (whose attributes live in its workers)."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    if isinstance(env, BatchedEnvBase):
        return None
    value = getattr(env, name, None)
    return value if isinstance(value, str) else None
