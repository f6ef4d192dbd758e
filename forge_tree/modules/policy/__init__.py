"""ForgeTreePolicy, the TorchRL policy that encodes, plans and executes: a planner, a scorer and a list
of execution rules, configured by a few option groups."""

from forge_tree.modules.policy.options import ExecutionOptions, SamplingOptions, SearchOptions, WHOLE_WINDOW_GRID
from forge_tree.modules.policy.planners import PLANNERS, make_replanner, matched_candidates
from forge_tree.modules.policy.policy import EPISODE_RESETS, ForgeTreePolicy, SceneBuilder, env_seed
from forge_tree.modules.policy.rules import (
    CommitThroughRelease,
    CommitToGoal,
    ExecutionRule,
    HoldWhenSatisfied,
    NewPlan,
    Observed,
    RULES,
)
from forge_tree.modules.policy.stats import EpisodeStats

__all__ = [
    "CommitThroughRelease",
    "CommitToGoal",
    "EPISODE_RESETS",
    "EpisodeStats",
    "ExecutionOptions",
    "ExecutionRule",
    "ForgeTreePolicy",
    "HoldWhenSatisfied",
    "NewPlan",
    "Observed",
    "PLANNERS",
    "RULES",
    "SamplingOptions",
    "SceneBuilder",
    "SearchOptions",
    "WHOLE_WINDOW_GRID",
    "env_seed",
    "make_replanner",
    "matched_candidates",
]
