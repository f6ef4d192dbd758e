"""Run a policy for whole episodes on ManiSkill envs and record per-episode metrics."""
from __future__ import annotations

import logging
import math
import time
from typing import Any, Callable, Protocol, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ParallelEnv

__all__ = ["EvaluationPolicy", "run_episode", "run_episodes"]

logger = logging.getLogger(__name__)

# metrics_fn(tensordict of one step's "next" state, flattened to [N]) -> per env dict of
# {"collision": bool, "relation_sat": float, "terminal_error": float, "lift_height": float,
#  "insertion_depth": float (NaN or absent without an insertion),
#  "held_<relation name>": bool, one per goal relation (optional)}
MetricsFn = Callable[[TensorDictBase], Sequence[dict[str, float]]]
_HELD = "held_"


class EvaluationPolicy(Protocol):
    """What :func:`run_episodes` needs of a policy."""

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase: ...

    def reset(self, env_ids: Sequence[int] | None = None) -> None: ...


def _pop_stats(policy: Any, n: int) -> list[dict[str, Any]]:
    """Per env ``{"replan_time_s": [...], "nfe": int}`` from a policy that keeps them, else empty."""
    pop = getattr(policy, "pop_stats", None)
    stats = pop() if callable(pop) else None
    if stats is None:
        return [{"replan_time_s": [], "nfe": 0} for _ in range(n)]
    stats = [stats] if isinstance(stats, dict) else list(stats)
    return stats + [{"replan_time_s": [], "nfe": 0}] * (n - len(stats))


def run_episodes(
    make_env: Callable[[], EnvBase],
    policy: EvaluationPolicy,
    *,
    num_episodes: int,
    seed: int,
    max_steps: int,
    num_workers: int = 1,
    metrics_fn: MetricsFn | None = None,
    success_hold_steps: int = 10,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    record_frames: bool = False,
    policy_seed: int | None = None,
) -> list[dict[str, Any]]:
    """Run ``num_episodes`` episodes and return one record per episode.

    Episodes run on ``num_workers`` envs at a time (one env, or a TorchRL :class:`ParallelEnv` of
    them). An episode ends after ``max_steps`` actions, or once ``success`` has held for
    ``success_hold_steps`` consecutive steps (``success_end`` is then the success flag at that step).

    With one worker, episode ``i`` is reset with seed ``seed + i``; with several, round ``r`` calls
    ``ParallelEnv.set_seed(seed + r * num_workers)`` and TorchRL derives the workers' seeds.
    With ``policy_seed`` set, a policy with ``manual_seed`` is reseeded at every round with
    ``round seed + policy_seed``: an episode's outcome then depends on its own seed only, not on
    how many random draws the episodes before it took, so two runs that differ in one option are
    paired episode by episode, and a run split over seed ranges equals the unsplit run. ``None``
    keeps one generator stream over all episodes.

    Each record holds ``seed``, ``success_any``, ``success_end``, ``first_success_step``, ``steps``,
    ``actions``, ``nfe``, ``plan_times`` (s per replan), ``collisions`` (steps flagged by
    ``metrics_fn``), ``terminal_error`` and ``relation_sat`` (at the last step), the partial progress
    over the episode (``best_terminal_error``, the smallest terminal error at any step, and
    ``max_lift_height``, how high the manipulated object's bottom rose above the table, and
    ``max_insertion_depth``, how far a bar's end went past its hole's face; NaN where not reported), ``wall_s``,
    where ``metrics_fn`` reports ``held_<relation name>`` flags, ``relations_end`` and ``relations_any``
    (``{relation name: bool}``: the relation held at the last step, at some step) and, with
    ``record_frames``, ``frames``.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    env = make_env() if num_workers == 1 else ParallelEnv(num_workers, make_env, mp_start_method="spawn")
    records: list[dict[str, Any]] = []
    try:
        done_episodes = 0
        while done_episodes < num_episodes:
            n = min(num_workers, num_episodes - done_episodes)
            round_seed = seed + done_episodes
            records += _run_round(
                env, policy, round_seed=round_seed, n_active=n, max_steps=max_steps,
                metrics_fn=metrics_fn, success_hold_steps=success_hold_steps,
                record_frames=record_frames and num_workers == 1, single=num_workers == 1,
                policy_seed=None if policy_seed is None else round_seed + policy_seed,
            )
            for rec in records[done_episodes:]:
                if on_episode is not None:
                    on_episode(rec)
            done_episodes = len(records)
    finally:
        env.close()
    return records[:num_episodes]


def run_episode(
    env: EnvBase,
    policy: EvaluationPolicy,
    *,
    seed: int,
    max_steps: int,
    metrics_fn: MetricsFn | None = None,
    success_hold_steps: int = 10,
    record_frames: bool = False,
    policy_seed: int | None = None,
) -> dict[str, Any]:
    """Run one episode on an open env of one sub-env and return its record (the env stays open).

    The episode is the one :func:`run_episodes` runs with one worker for this seed: the env is reset
    with ``seed``, the policy reset and, with ``policy_seed`` set, reseeded with ``seed + policy_seed``.
    With ``policy_seed`` the record depends on ``seed`` alone, not on the episodes ``env`` and
    ``policy`` ran before (where the env rebuilds its scene at each reset: ``reconfigure_on_reset``),
    so episodes can run on any number of env / policy pairs, in any order
    (:func:`~forge_tree.evaluation.distributed.run_episodes_on_ray`). The record's keys are those of
    :func:`run_episodes`.
    """
    return _run_round(
        env, policy, round_seed=seed, n_active=1, max_steps=max_steps, metrics_fn=metrics_fn,
        success_hold_steps=success_hold_steps, record_frames=record_frames, single=True,
        policy_seed=None if policy_seed is None else seed + policy_seed,
    )[0]


def _run_round(
    env: EnvBase,
    policy: EvaluationPolicy,
    *,
    round_seed: int,
    n_active: int,
    max_steps: int,
    metrics_fn: MetricsFn | None,
    success_hold_steps: int,
    record_frames: bool,
    single: bool,
    policy_seed: int | None = None,
) -> list[dict[str, Any]]:
    env.set_seed(round_seed)
    td = env.reset()
    policy.reset()
    if policy_seed is not None and hasattr(policy, "manual_seed"):
        policy.manual_seed(policy_seed)
    n = td.batch_size.numel()
    shape = td.batch_size
    start = time.perf_counter()
    success_any = np.zeros(n, bool)
    success_now = np.zeros(n, bool)
    first_success = np.full(n, -1)
    hold = np.zeros(n, int)
    finished = np.zeros(n, bool)
    steps = np.zeros(n, int)
    collisions = np.zeros(n, int)
    last_metrics: list[dict[str, float]] = [{} for _ in range(n)]
    best_error = np.full(n, np.inf)
    max_lift = np.full(n, -np.inf)
    max_depth = np.full(n, -np.inf)
    relations_any: list[dict[str, bool]] = [{} for _ in range(n)]
    frames: list[np.ndarray] = []
    for step in range(max_steps):
        with torch.no_grad():
            td = policy(td)
        td = env.step(td)
        nxt = td.get("next")
        success = nxt.get("success").reshape(n).cpu().numpy().astype(bool)
        active = ~finished
        steps[active] += 1
        success_now[active] = success[active]
        newly = active & success & ~success_any
        first_success[newly] = step + 1
        success_any |= active & success
        hold = np.where(active & success, hold + 1, np.where(active, 0, hold))
        if metrics_fn is not None:
            flat = nxt.reshape(-1)
            for i, m in enumerate(metrics_fn(flat)):
                if active[i]:
                    collisions[i] += int(bool(m.get("collision", False)))
                    last_metrics[i] = m
                    best_error[i] = min(best_error[i], m.get("terminal_error", np.inf))
                    max_lift[i] = max(max_lift[i], m.get("lift_height", -np.inf))
                    depth = m.get("insertion_depth", math.nan)
                    if math.isfinite(depth):
                        max_depth[i] = max(max_depth[i], depth)
                    for name, held in _held_relations(m).items():
                        relations_any[i][name] = relations_any[i].get(name, False) or held
        if record_frames:
            frames.append(_frame(env))
        finished |= hold >= success_hold_steps
        if finished[:n_active].all():
            break
        td = nxt.clone()
        td.batch_size = shape
    wall = time.perf_counter() - start
    stats = _pop_stats(policy, n)
    out = []
    for i in range(n_active):
        rec = {
            "seed": round_seed + i if single else f"{round_seed}/worker{i}",
            "success_any": bool(success_any[i]),
            "success_end": bool(success_now[i]),
            "first_success_step": int(first_success[i]),
            "steps": int(steps[i]),
            "actions": int(steps[i]),
            "nfe": int(stats[i].get("nfe", 0)),
            "plan_nfe": int(stats[i].get("plan_nfe", 0)),
            "held_steps": int(stats[i].get("held_steps", 0)),
            "plan_times": [float(x) for x in stats[i].get("replan_time_s", stats[i].get("plan_times", []))],
            "collisions": int(collisions[i]),
            "terminal_error": float(last_metrics[i].get("terminal_error", math.nan)),
            "relation_sat": float(last_metrics[i].get("relation_sat", math.nan)),
            "best_terminal_error": float(best_error[i]) if np.isfinite(best_error[i]) else math.nan,
            "max_lift_height": float(max_lift[i]) if np.isfinite(max_lift[i]) else math.nan,
            "max_insertion_depth": float(max_depth[i]) if np.isfinite(max_depth[i]) else math.nan,
            "wall_s": wall,
        }
        if relations_any[i]:
            rec["relations_end"] = _held_relations(last_metrics[i])
            rec["relations_any"] = dict(relations_any[i])
        if record_frames:
            rec["frames"] = frames
        out.append(rec)
    return out


def _held_relations(metrics: dict[str, Any]) -> dict[str, bool]:
    return {key[len(_HELD):]: bool(value) for key, value in metrics.items() if key.startswith(_HELD)}


def _frame(env: EnvBase) -> np.ndarray:
    image = env.render()
    image = image.cpu().numpy() if hasattr(image, "cpu") else np.asarray(image)
    return image.reshape(-1, *image.shape[-3:])[0]
