"""Test-time planning: plan windows, partial denoising, meta-actions, the search tree, MCTD, replanners."""

from forge_tree.modules.planning.lockstep import Denoise, Predict, run_lockstep, run_one
from forge_tree.modules.planning.mctd import MCTDPlanner, PlanOutput, PlanState
from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionBatch, MetaActionSpace
from forge_tree.modules.planning.objectives import (
    ObjectiveWeights,
    PlanObjectives,
    plan_value_return,
    scene_graph_objectives,
    smoothness_objectives,
)
from forge_tree.modules.planning.partial_denoise import DenoiseRequest, PartialDenoise, PartialDenoiseOutput
from forge_tree.modules.planning.plan_value import PlanValue
from forge_tree.modules.planning.plan_window import PlanWindow, fresh_window, shift_window
from forge_tree.modules.planning.replanners import (
    BestOfNReplanner,
    FullSequenceReplanner,
    ReplanProblem,
    ReplanResult,
    SearchReplanner,
    StageReplanner,
)
from forge_tree.modules.planning.search_tree import SearchNode

__all__ = [
    "BestOfNReplanner",
    "Denoise",
    "DenoiseRequest",
    "FullSequenceReplanner",
    "MCTDPlanner",
    "MetaAction",
    "MetaActionBatch",
    "MetaActionSpace",
    "ObjectiveWeights",
    "PartialDenoise",
    "PartialDenoiseOutput",
    "PlanObjectives",
    "PlanOutput",
    "PlanState",
    "PlanValue",
    "PlanWindow",
    "Predict",
    "ReplanProblem",
    "ReplanResult",
    "SearchNode",
    "SearchReplanner",
    "StageReplanner",
    "fresh_window",
    "plan_value_return",
    "run_lockstep",
    "run_one",
    "scene_graph_objectives",
    "shift_window",
    "smoothness_objectives",
]
