"""What a :class:`~forge_tree.modules.policy.policy.ForgeTreePolicy` records of each env's episode."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from forge_tree.modules.planning.replanners import ReplanResult

__all__ = ["EpisodeStats"]


@dataclass
class EpisodeStats:
    """Statistics of one env's current episode: its actions, replans, fallbacks and held steps.

    Examples:
        >>> stats = EpisodeStats(env=0, actions=4, held_steps=1)
        >>> stats.as_dict()["nfe_per_action"], stats.as_dict()["held_steps"]
        (0.0, 1)
    """

    env: int
    actions: int = 0
    replan_nfe: list[int] = field(default_factory=list)
    replan_plan_nfe: list[int] = field(default_factory=list)
    replan_time_s: list[float] = field(default_factory=list)
    replan_decisions: list[int] = field(default_factory=list)
    fallbacks: int = 0
    held_steps: int = 0
    traces: list[dict] = field(default_factory=list)

    def record(self, result: ReplanResult, seconds: float, *, trace: bool) -> None:
        """Adds one replan: its NFE (batched calls and per plan), planning time, decisions, fallback and
        (with ``trace``) its decisions."""
        self.replan_nfe.append(result.nfe)
        self.replan_plan_nfe.append(int(getattr(result, "plan_nfe", 0)))
        self.replan_time_s.append(seconds)
        self.replan_decisions.append(result.decisions)
        self.fallbacks += int(result.fallback)
        if trace:
            self.traces.append({"step": self.actions, "nfe": result.nfe, "decisions": result.trace})

    def as_dict(self) -> dict[str, Any]:
        """The statistics as plain values (what :meth:`ForgeTreePolicy.stats` returns per env)."""
        total, per_plan = sum(self.replan_nfe), sum(self.replan_plan_nfe)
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
            "replan_plan_nfe": list(self.replan_plan_nfe),
            "plan_nfe": per_plan,
            "plan_nfe_per_action": per_plan / self.actions if self.actions else 0.0,
            "time_per_action_s": sum(self.replan_time_s) / self.actions if self.actions else 0.0,
            "traces": list(self.traces),
        }
