"""The scene graph: objects and goal relations, differentiable predicates, collisions, the attach
model of what a plan moves, and the scores of plans against the graph."""

from forge_tree.modules.scene.graph import GOAL, GRIPPER, KinematicsLike, RELATION_KINDS, Relation, SceneGraph, SceneState, TABLE
from forge_tree.modules.scene.options import CollisionOptions, PredicateOptions, ScoreWeights
from forge_tree.modules.scene.attach import AttachRollout, attach_rollout
from forge_tree.modules.scene.scoring import PlanRollout, plan_return, potential, rollout, score_terms, token_violations

__all__ = [
    "AttachRollout",
    "CollisionOptions",
    "GOAL",
    "GRIPPER",
    "KinematicsLike",
    "PlanRollout",
    "PredicateOptions",
    "RELATION_KINDS",
    "Relation",
    "SceneGraph",
    "SceneState",
    "ScoreWeights",
    "TABLE",
    "attach_rollout",
    "plan_return",
    "potential",
    "rollout",
    "score_terms",
    "token_violations",
]
