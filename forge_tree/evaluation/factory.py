"""Build evaluation policies from trained checkpoints, validating everything before an episode runs."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

from forge_tree.envs.control_modes import ACTION_DIMS
from forge_tree.envs.task_specs import get_task_spec
from forge_tree.modules.diffusion.encoders import StateEncoder
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.policy.options import ExecutionOptions, SamplingOptions, SearchOptions, options_from
from forge_tree.modules.policy.policy import ForgeTreePolicy, SceneBuilder
from forge_tree.modules.policy.rules import RULES, CommitToGoal, ExecutionRule, HoldWhenSatisfied
from forge_tree.modules.robot.action_frames import ACTION_FRAMES
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.scene.scorer import PlanScorer
from forge_tree.training.checkpoint import load_diffusion_head

__all__ = [
    "EVALUATION_VARIANTS",
    "EvaluationVariant",
    "HEAD_FOR_VARIANT",
    "HEAD_SETTINGS",
    "head_settings",
    "load_head",
    "make_policy",
    "make_rules",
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
        raise CheckpointError(
            f"{path} was trained with " + ", ".join(f"{k}={trained[k]!r}" for k in differ)
            + "; the policy's settings ask for " + ", ".join(f"{k}={expect[k]!r}" for k in differ)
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
    ranker: PlanScorer | None = None,
    rules: Sequence[ExecutionRule] = (),
    execution: ExecutionOptions | Mapping[str, Any] | None = None,
    sampling: SamplingOptions | Mapping[str, Any] | None = None,
    search: SearchOptions | Mapping[str, Any] | None = None,
    seed: int | None = 0,
    kinematics: PandaKinematics | None = None,
    expect: Mapping[str, Any] | None = None,
) -> ForgeTreePolicy:
    """A :class:`ForgeTreePolicy` for an evaluation ``variant`` (see :data:`EVALUATION_VARIANTS`).

    The head and its statistics come from ``checkpoint`` (the encoder stacks as many observations as
    the head was trained on). ``scorer`` guides and ranks the variants that plan with one (``"mctd"``,
    ``"mctd_no_stage"``, ``"best_of_n"``, and ``"df"`` where ``sampling.guidance != 0``), ``ranker``
    ranks instead where they rank candidates (MCTD's, best-of-N's); the others get neither
    (``"mctd_no_scene_graph"``: MCTD with every guidance weight 0 and a scene-free return;
    ``"random_of_n"``: best-of-N's samples, one kept at random). ``"best_of_n"`` and ``"random_of_n"``
    sample ``search.candidates`` windows per replan, by default as many as spend the plan evaluations
    of one MCTD decision of ``search``'s grid (:func:`~forge_tree.modules.policy.planners.matched_candidates`). Every variant gets the same ``rules`` and, where the scorer or a rule
    reads the scene, ``scene_builder``. A checkpoint whose head differs from ``expect`` (see
    :func:`load_head`) or from ``execution.horizon`` is refused before the policy is built.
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
    history = int(ckpt.get("encoder", {}).get("history", 1))
    reads_scene = scored or any(rule.needs_scene for rule in rules)
    return ForgeTreePolicy(
        head,
        StateEncoder(observation_dim, history=history),
        Normalizer.from_state_dict(norm["action"]),
        planner=planner,
        scene_builder=scene_builder if reads_scene else None,
        scorer=scorer if scored else None,
        ranker=ranker if scored and planner in ("mctd", "best_of_n") else None,
        rules=rules,
        execution=execution,
        sampling=sampling,
        search=search,
        observation_normalizer=Normalizer.from_state_dict(norm["observation"]),
        action_frame=str(ckpt.get("action_frame", "absolute")),
        control_mode=str(ckpt.get("control_mode", "pd_joint_pos")),
        kinematics=kinematics,
        seed=seed,
    )
