"""Stage labels for trajectories that carry none, from gripper switches and TCP speed minima.

A scripted or teleoperated manipulation episode moves in strokes: the arm accelerates, travels and comes
to rest, and the gripper opens or closes while the arm is still. A stage therefore ends

- where the arm, after a rest, starts moving again (the last step of each interior rest), and
- just before the gripper opens (the release begins).

Closing the gripper does not end a stage by itself: it ends the grasp, whose stage closes when the arm
starts the next stroke. Stages are then named from the gripper state (reach, grasp, lift, align, place,
release) in the vocabulary of :data:`forge_tree.data.episode.PHASES`.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from forge_tree.data.episode import PHASES, Episode, episode_tcp_positions
from forge_tree.modules.robot.kinematics import PandaKinematics

__all__ = ["parse_stage_ends", "label_stages", "stage_end_agreement", "commanded_tcp_positions"]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive ``(start, end)`` of each run of True."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(padded)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1))


def parse_stage_ends(
    tcp_positions: np.ndarray,
    gripper: np.ndarray,
    *,
    rest_fraction: float = 0.08,
    min_stage_length: int = 10,
) -> np.ndarray:
    """Indices of the last action of each stage but the final one.

    Args:
        tcp_positions: ``[T+1, 3]`` TCP positions (state ``t+1`` follows action ``t``).
        gripper: ``[T]`` gripper command of each action (> 0 open, < 0 closed).

    Keyword Args:
        rest_fraction: the arm is at rest where its TCP speed is below this fraction of the episode's
            90th-percentile speed.
        min_stage_length: boundaries closer than this to the previous one are dropped.
    """
    tcp = np.asarray(tcp_positions, dtype=np.float64)
    g = np.asarray(gripper, dtype=np.float64)
    T = g.shape[0]
    if tcp.shape[0] != T + 1:
        raise ValueError(f"tcp_positions needs T+1={T + 1} rows for {T} actions, got {tcp.shape[0]}")
    speed = np.linalg.norm(np.diff(tcp, axis=0), axis=-1)  # [T], motion caused by action t
    scale = np.percentile(speed, 90) if T else 0.0
    rest = speed <= rest_fraction * max(scale, 1e-9)
    ends: set[int] = set()
    for a, b in _runs(rest):
        if a > 0 and b < T - 1:  # interior rests only: the episode's first and last rests are not stages
            ends.add(int(b))
    opens = np.flatnonzero((g[1:] > 0) & (g[:-1] <= 0)) + 1
    ends.update(int(o) - 1 for o in opens)
    kept: list[int] = []
    for e in sorted(ends):
        if e < min_stage_length - 1 or e > T - 1 - 1:
            continue
        if kept and e - kept[-1] < min_stage_length:
            kept[-1] = e  # a later end of a tight cluster wins: it is where motion resumes
            continue
        kept.append(e)
    return np.asarray(kept, dtype=np.int64)


def commanded_tcp_positions(episode: Episode, kinematics=None) -> np.ndarray:
    """``[T+1, 3]``: the TCP at the start, then where each action's joint targets put it (FK).

    Commands, not measured states, mark where a stroke ends: the measured TCP trails its target by a
    few control steps under PD control.
    """
    if kinematics is None:
        kinematics = PandaKinematics()
    with torch.no_grad():
        cmd = kinematics.tcp_position(torch.as_tensor(episode.actions[:, :7])).numpy()
    start = episode_tcp_positions(episode, kinematics)[:1]
    return np.concatenate([start, cmd]).astype(np.float64)


def _name_stages(stage_id: np.ndarray, gripper: np.ndarray, tcp_z: np.ndarray) -> np.ndarray:
    names: list[str] = []
    n = int(stage_id.max()) + 1
    spans = [np.flatnonzero(stage_id == s) for s in range(n)]
    for span in spans:
        g = gripper[span]
        closes_inside = bool(((g[1:] < 0) & (g[:-1] >= 0)).any()) or (g[0] < 0 <= gripper[max(span[0] - 1, 0)])
        opens_here = g[0] > 0 and span[0] > 0 and gripper[span[0] - 1] < 0
        if closes_inside:
            names.append("grasp")
        elif opens_here:
            names.append("release")
        elif g.mean() < 0:
            names.append("held")
        else:
            names.append("reach")
    held = [i for i, nm in enumerate(names) if nm == "held"]
    for r, i in enumerate(held):
        span = spans[i]
        rise = tcp_z[span[-1] + 1] - tcp_z[span[0]]
        names[i] = "place" if r == len(held) - 1 else ("lift" if r == 0 and rise > 0.03 else "align")
    return np.asarray([PHASES.index(names[s]) for s in stage_id], dtype=np.int64)


def label_stages(episode: Episode, *, inplace: bool = False, kinematics=None, **kwargs) -> Episode:
    """Give ``episode`` parsed ``stage_id`` and ``phase`` labels (see :func:`parse_stage_ends`).

    Examples:
        >>> ep = label_stages(episode)  # doctest: +SKIP
        >>> [s["name"] for s in ep.stages]  # doctest: +SKIP
        ['reach', 'grasp', 'lift', 'place', 'release']
    """
    tcp = episode_tcp_positions(episode, kinematics)
    gripper = episode.actions[:, -1]
    ends = parse_stage_ends(commanded_tcp_positions(episode, kinematics), gripper, **kwargs)
    stage_id = np.zeros(len(episode), dtype=np.int64)
    for e in ends:
        stage_id[e + 1 :] += 1
    phase = _name_stages(stage_id, gripper, tcp[:, 2])
    target = episode if inplace else Episode(**{**episode.__dict__})
    target.stage_id = stage_id
    target.phase = phase
    return target


def stage_end_agreement(
    reference: Sequence[int], parsed: Sequence[int], *, tolerance: int = 3
) -> tuple[int, int, int]:
    """``(matched, n_reference, n_parsed)``: reference ends with a parsed end within ``tolerance``.

    Matching is one-to-one and greedy by distance.
    """
    ref = list(reference)
    par = list(parsed)
    pairs = sorted((abs(r - p), i, j) for i, r in enumerate(ref) for j, p in enumerate(par))
    used_r, used_p, matched = set(), set(), 0
    for d, i, j in pairs:
        if d > tolerance:
            break
        if i in used_r or j in used_p:
            continue
        used_r.add(i)
        used_p.add(j)
        matched += 1
    return matched, len(ref), len(par)
