"""Build evaluation policies from trained checkpoints, validating everything before an episode runs."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

from forge_tree.modules.robot.action_frames import ACTION_FRAMES
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.envs.task_specs import get_task_spec
from forge_tree.modules.diffusion.encoders import StateEncoder
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.policy.policy import ForgeTreePolicy
from forge_tree.training.checkpoint import load_diffusion_head

__all__ = ["EVALUATION_VARIANTS", "HEAD_FOR_VARIANT", "load_head", "make_policy"]

# evaluation variant -> (ForgeTreePolicy variant, which trained head it uses)
EVALUATION_VARIANTS: dict[str, tuple[str, str]] = {
    "diffusion_policy": ("diffusion_policy", "full_sequence"),
    "df": ("df", "stage"),
    "mctd": ("mctd", "stage"),
    "mctd_no_scene_graph": ("mctd_no_scene_graph", "stage"),
    "mctd_no_stage": ("mctd", "random_all"),
}
HEAD_FOR_VARIANT = {name: head for name, (_, head) in EVALUATION_VARIANTS.items()}
_ACTION_DIM = 8


class CheckpointError(ValueError):
    """A checkpoint is missing or does not fit the task / variant."""


def load_head(path: str | os.PathLike, *, env_id: str, observation_dim: int) -> tuple[Any, dict[str, Any]]:
    """Load a trained head and check it was trained for ``env_id`` with this action/observation space."""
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
    if action["mean"].numel() != _ACTION_DIM or head.config.action_dim != _ACTION_DIM:
        raise CheckpointError(
            f"{path} has {action['mean'].numel()}-D actions; evaluation drives pd_joint_pos (7 joints + gripper)"
        )
    frame = ckpt.get("action_frame", "absolute")
    if frame not in ACTION_FRAMES:
        raise CheckpointError(f"{path} has action_frame {frame!r}; expected one of {list(ACTION_FRAMES)}")
    obs_dim = ckpt["normalization"]["observation"]["mean"].numel()
    if obs_dim != observation_dim:
        raise CheckpointError(f"{path} expects {obs_dim}-D observations, {env_id} gives {observation_dim}")
    return head, ckpt


def _without_guidance(options: dict[str, Any]) -> dict[str, Any]:
    # The ablation's definition: no potential to guide with. Zeroing the weights (rather than
    # dropping them) keeps as many children per expansion as the full variant has.
    grid = options.get("meta_actions")
    if isinstance(grid, Mapping) and any(float(w) != 0 for w in grid.get("guidance", ())):
        options["meta_actions"] = {**grid, "guidance": [0.0] * len(grid["guidance"])}
    return options


def make_policy(
    variant: str,
    checkpoint: str | os.PathLike,
    *,
    env_id: str,
    observation_dim: int,
    scene_graph_fn: Any = None,
    hold_scene_graph_fn: Any = None,
    ranking_scene_graph_fn: Any = None,
    kinematics: PandaKinematics | None = None,
    options: Mapping[str, Any] | None = None,
) -> ForgeTreePolicy:
    """A :class:`ForgeTreePolicy` for an evaluation ``variant`` (see :data:`EVALUATION_VARIANTS`).

    For ``"mctd_no_scene_graph"`` the guidance weights of a ``meta_actions`` grid are set to 0 (as
    many children as ``"mctd"`` gets from the same options, none guided). With the option
    ``hold_when_satisfied`` or ``commit_to_goal`` every variant gets ``scene_graph_fn`` (they judge
    the goal relations only); ``hold_scene_graph_fn``, where given, is the graph the hold judges with;
    ``ranking_scene_graph_fn``, where given, ranks the candidates of the variants that search with a
    scene graph (``"mctd"``, ``"mctd_no_stage"``) and is ignored by the others.
    """
    if variant not in EVALUATION_VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {sorted(EVALUATION_VARIANTS)}")
    get_task_spec(env_id)
    policy_variant, _ = EVALUATION_VARIANTS[variant]
    head, ckpt = load_head(checkpoint, env_id=env_id, observation_dim=observation_dim)
    norm = ckpt["normalization"]
    options = dict(options or {})
    if policy_variant == "mctd_no_scene_graph":
        options = _without_guidance(options)
    # the hold is an execution rule every variant gets alike; it reads the scene graph, not the planner
    reads_scene = (
        policy_variant in ("mctd", "df")
        or bool(options.get("hold_when_satisfied"))
        or options.get("commit_to_goal") is not None
    )
    return ForgeTreePolicy(
        head,
        StateEncoder(observation_dim),
        Normalizer.from_state_dict(norm["action"]),
        observation_normalizer=Normalizer.from_state_dict(norm["observation"]),
        action_frame=str(ckpt.get("action_frame", "absolute")),
        variant=policy_variant,
        scene_graph_fn=scene_graph_fn if reads_scene else None,
        hold_scene_graph_fn=hold_scene_graph_fn,
        ranking_scene_graph_fn=ranking_scene_graph_fn if policy_variant == "mctd" else None,
        kinematics=kinematics,
        **options,
    )
