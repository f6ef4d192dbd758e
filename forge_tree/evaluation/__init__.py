"""Evaluation: the policy factory (and its settings), the episode runner, metrics, episode logs and reports."""

from forge_tree.evaluation.factory import EVALUATION_VARIANTS, from_checkpoint, load_head, make_policy, make_rules
from forge_tree.evaluation.metrics import summarize_episodes, wilson_interval
from forge_tree.evaluation.runner import run_episodes

__all__ = [
    "EVALUATION_VARIANTS",
    "from_checkpoint",
    "load_head",
    "make_policy",
    "make_rules",
    "run_episodes",
    "summarize_episodes",
    "wilson_interval",
]
