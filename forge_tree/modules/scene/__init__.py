"""The scene graph (objects and goal relations), differentiable predicates, collisions, what a plan does
to the scene (controller lag, attach model), and the weighted terms that score plans against it."""

from forge_tree.modules.scene.graph import GOAL, GRIPPER, RELATION_KINDS, TABLE, Relation, SceneGraph, SceneState
from forge_tree.modules.scene.options import CollisionOptions, PredicateOptions, RolloutDynamics
from forge_tree.modules.scene.attach import AttachRollout, attach_rollout
from forge_tree.modules.scene.rollout import KinematicsLike, PlanRollout
from forge_tree.modules.scene.terms import (
    TERMS,
    Approach,
    Collision,
    PlanEvaluation,
    Reach,
    RelationViolation,
    Roughness,
    Satisfaction,
    ScoreTerm,
    StageAnchor,
    TerminalAnchor,
)
from forge_tree.modules.scene.scorer import DEFAULT_WEIGHTS, PlanScorer, WeightedTerm

__all__ = [
    "Approach",
    "AttachRollout",
    "Collision",
    "CollisionOptions",
    "DEFAULT_WEIGHTS",
    "GOAL",
    "GRIPPER",
    "KinematicsLike",
    "PlanEvaluation",
    "PlanRollout",
    "PlanScorer",
    "PredicateOptions",
    "RELATION_KINDS",
    "Reach",
    "Relation",
    "RelationViolation",
    "RolloutDynamics",
    "Roughness",
    "Satisfaction",
    "SceneGraph",
    "SceneState",
    "ScoreTerm",
    "StageAnchor",
    "TABLE",
    "TERMS",
    "TerminalAnchor",
    "WeightedTerm",
    "attach_rollout",
]
