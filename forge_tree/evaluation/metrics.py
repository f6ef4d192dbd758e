"""Summary statistics of evaluation episodes."""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["wilson_interval", "summarize_episodes", "LIFTED_HEIGHT_M", "ENTERED_DEPTH_M"]

LIFTED_HEIGHT_M = 0.02
"""An episode lifted its object where the object's bottom rose this high (m) above the table."""

ENTERED_DEPTH_M = 0.01
"""An insertion episode entered the hole where the bar's end went this far (m) past the hole's face."""


def wilson_interval(successes: int, n: int, *, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default).

    Examples:
        >>> lo, hi = wilson_interval(8, 10)
        >>> round(lo, 3), round(hi, 3)
        (0.49, 0.943)
    """
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, n={n}], got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # rounding can put a bound a hair past p at 0 or n successes (0/100 gave a low of 1e-17)
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


def _nanmean(values: Sequence[float]) -> float:
    arr = np.asarray(values, dtype=float)
    return float(arr[np.isfinite(arr)].mean()) if np.isfinite(arr).any() else float("nan")


def _share_at_least(values: Sequence[float], threshold: float) -> float:
    arr = np.asarray(values, dtype=float)
    known = arr[np.isfinite(arr)]
    return float((known >= threshold).mean()) if known.size else float("nan")


def summarize_episodes(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Aggregate per-episode records into the metrics of one (task, variant) run.

    Each record holds ``success_any`` and ``success_end`` (bools), ``steps``, ``plan_times`` (seconds
    per replan), ``nfe`` (batched network calls), optionally ``plan_nfe`` (network evaluations counted per
    plan, the compute best-of-N is matched on) and ``actions``, ``collisions``, ``terminal_error`` (final
    distance of the manipulated object to its target, NaN without one) and ``relation_sat`` (final mean
    relation satisfaction); optionally the partial progress ``best_terminal_error`` (smallest over the
    episode), ``max_lift_height`` (m) and ``max_insertion_depth`` (m, insertion tasks). ``lifted`` is
    the share of episodes whose object rose :data:`LIFTED_HEIGHT_M` or more above the table, among
    those that report a height; ``entered`` the share whose bar went :data:`ENTERED_DEPTH_M` or more
    past the hole's face, among those that report a depth (NaN for other tasks). Where records hold
    ``relations_end`` / ``relations_any`` (``{relation name: bool}``), the summary's entries of those
    names give each relation's share of the episodes that report it, and ``relations_episodes`` how
    many episodes report relations (a resumed log's older episodes do not).
    """
    n = len(episodes)
    if n == 0:
        raise ValueError("no episodes to summarize")
    any_ok = sum(bool(e["success_any"]) for e in episodes)
    end_ok = sum(bool(e["success_end"]) for e in episodes)
    lo, hi = wilson_interval(any_ok, n)
    times = np.concatenate([np.asarray(e["plan_times"], dtype=float) for e in episodes]) if n else np.zeros(0)
    times = times if times.size else np.zeros(1)
    actions = sum(int(e["actions"]) for e in episodes)
    nfe = sum(int(e["nfe"]) for e in episodes)
    plan_nfe = sum(int(e.get("plan_nfe", 0)) for e in episodes)
    summary = {
        "episodes": n,
        "success": any_ok / n,
        "success_ci_low": lo,
        "success_ci_high": hi,
        "success_end": end_ok / n,
        "plan_time_mean_s": float(times.mean()),
        "plan_time_p95_s": float(np.percentile(times, 95)),
        "nfe_per_action": nfe / max(actions, 1),
        "plan_nfe_per_action": plan_nfe / max(actions, 1) if plan_nfe else math.nan,
        "collisions_per_episode": float(np.mean([e["collisions"] for e in episodes])),
        "terminal_error_m": _nanmean([e["terminal_error"] for e in episodes]),
        "relation_satisfaction": _nanmean([e["relation_sat"] for e in episodes]),
        "best_terminal_error_m": _nanmean([e.get("best_terminal_error", math.nan) for e in episodes]),
        "lifted": _share_at_least([e.get("max_lift_height", math.nan) for e in episodes], LIFTED_HEIGHT_M),
        "max_insertion_depth_m": _nanmean([e.get("max_insertion_depth", math.nan) for e in episodes]),
        "entered": _share_at_least([e.get("max_insertion_depth", math.nan) for e in episodes], ENTERED_DEPTH_M),
        "steps_mean": float(np.mean([e["steps"] for e in episodes])),
    }
    for key in ("relations_end", "relations_any"):
        shares = _relation_shares([e[key] for e in episodes if key in e])
        if shares:
            summary[key] = shares
    if "relations_end" in summary:
        summary["relations_episodes"] = sum("relations_end" in e for e in episodes)
    return summary


def _relation_shares(flags: Sequence[Mapping[str, bool]]) -> dict[str, float]:
    names = list(dict.fromkeys(name for f in flags for name in f))
    return {name: float(np.mean([bool(f[name]) for f in flags if name in f])) for name in names}
