"""Evaluation: the policy factory (and its settings), the episode runner (in one process, or on Ray actors),
metrics, episode logs and reports."""

from forge_tree.evaluation.distributed import run_episodes_on_ray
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
    "run_episodes_on_ray",
    "summarize_episodes",
    "wilson_interval",
]
