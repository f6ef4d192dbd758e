"""Read and write demonstrations in ManiSkill's trajectory format (.h5 + .json), plus stage labels.

A file pair ``NAME.h5`` / ``NAME.json`` holds episodes as ManiSkill writes them (``traj_{i}`` groups with
``actions [T, A]``, ``obs [T+1, D]``, ``success``, ``terminated``, ``truncated``, ``env_states``; the
JSON lists ``env_info`` and ``episodes``). forge-tree adds, per episode, ``stage_id [T]`` (index of the
stage each action belongs to), ``phase [T]`` (index into the file's ``phase_vocabulary``),
``tcp_pose [T+1, 7]`` and the privileged ``scene`` state, and in the JSON a ``stages`` list per episode.
Official ManiSkill demonstrations (replayed with ``obs_mode=state``) load through the same reader;
without stage labels they need :func:`forge_tree.data.stages.label_stages`.

Writes are atomic: both files go to temporaries first and are moved into place, the JSON last, so a
killed writer never leaves a pair that looks complete.
"""
from __future__ import annotations

import json
import logging
import os
import shlex
from pathlib import Path
from typing import Any, Iterable, Mapping

import h5py
import numpy as np

from forge_tree.data.episode import PHASES, Episode
from forge_tree.data.stages import label_stages

__all__ = [
    "MissingObservationsError",
    "MissingStageLabelsError",
    "TaskMismatchError",
    "TrajectoryFileError",
    "read_trajectories",
    "write_trajectories",
    "trajectory_files",
]

logger = logging.getLogger(__name__)


class TrajectoryFileError(ValueError):
    """A trajectory file is missing, truncated or not in ManiSkill's format."""


class MissingStageLabelsError(TrajectoryFileError):
    """A trajectory carries no stage labels."""


class MissingObservationsError(TrajectoryFileError):
    """A trajectory holds no flat state observations (ManiSkill's motion planner saves none)."""


class TaskMismatchError(TrajectoryFileError):
    """A trajectory file holds demonstrations of another task than the one asked for."""

    def __init__(self, path: Path, found: str, expected: str, *, message: str | None = None) -> None:
        super().__init__(message or f"{path} holds {found} demonstrations, expected {expected}")
        self.path, self.found, self.expected = path, found, expected


_REPLAY = "python -m mani_skill.trajectory.replay_trajectory --traj-path {path} -o state --save-traj"


def _no_state_observations(h5_path: Path, key: str, obs: Any, meta: Mapping[str, Any]) -> MissingObservationsError:
    obs_mode = meta.get("env_info", {}).get("env_kwargs", {}).get("obs_mode")
    saved = f" (saved with obs_mode={obs_mode!r})" if obs_mode else ""
    if obs is None:
        what = "no obs entry"
    elif isinstance(obs, h5py.Group) and not len(obs):
        what = "an empty obs group"
    else:
        what = f"obs as a group of {sorted(obs.keys())}, not a flat state vector"
    stem = h5_path.name.split(".")[0]
    return MissingObservationsError(
        f"{h5_path}:{key} holds {what}{saved}; ManiSkill's motion planner saves no observations by "
        f"default. Replay it with state observations: {_REPLAY.format(path=shlex.quote(str(h5_path)))} "
        f"and read the {stem}.state.*.h5 file it writes beside it."
    )


def _write_nested(group: h5py.Group, name: str, value: Any) -> None:
    if isinstance(value, Mapping):
        sub = group.create_group(name)
        for k, v in value.items():
            _write_nested(sub, k, v)
    else:
        group.create_dataset(name, data=np.asarray(value))


def _read_nested(node: h5py.Group | h5py.Dataset) -> Any:
    if isinstance(node, h5py.Dataset):
        return node[()]
    return {k: _read_nested(node[k]) for k in node.keys()}


def write_trajectories(
    path: str | os.PathLike,
    episodes: Iterable[Episode],
    *,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    max_episode_steps: int | None = None,
    source_type: str = "motionplanning",
    source_desc: str = "",
) -> Path:
    """Write ``episodes`` to ``path`` (.h5) and its .json sidecar, atomically. Returns the .h5 path."""
    h5_path = Path(path).with_suffix(".h5")
    json_path = h5_path.with_suffix(".json")
    episodes = list(episodes)
    modes = {ep.control_mode for ep in episodes}
    stated = (env_kwargs or {}).get("control_mode")
    if len(modes) > 1 or (stated is not None and modes and modes != {stated}):
        raise ValueError(
            f"{h5_path}: one file holds one control mode; the episodes have {sorted(modes)}"
            + (f" and env_kwargs says {stated!r}" if stated is not None else "")
        )
    h5_path.parent.mkdir(parents=True, exist_ok=True)
    tmp_h5 = h5_path.with_name(h5_path.name + ".tmp")
    tmp_json = json_path.with_name(json_path.name + ".tmp")
    records = []
    with h5py.File(tmp_h5, "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"traj_{i}")
            g.create_dataset("actions", data=ep.actions.astype(np.float32))
            g.create_dataset("obs", data=ep.observations.astype(np.float32))
            g.create_dataset("success", data=ep.success.astype(bool))
            g.create_dataset("terminated", data=ep.success.astype(bool))
            truncated = np.zeros(len(ep), dtype=bool)
            g.create_dataset("truncated", data=truncated)
            if ep.env_states is not None:
                _write_nested(g, "env_states", ep.env_states)
            if ep.stage_id is not None:
                g.create_dataset("stage_id", data=ep.stage_id.astype(np.int64))
            if ep.phase is not None:
                g.create_dataset("phase", data=ep.phase.astype(np.int64))
            if ep.tcp_pose is not None:
                g.create_dataset("tcp_pose", data=ep.tcp_pose.astype(np.float32))
            if ep.scene is not None:
                _write_nested(g, "scene", ep.scene)
            records.append(
                {
                    "episode_id": i,
                    "episode_seed": ep.seed,
                    "reset_kwargs": {"seed": ep.seed},
                    "control_mode": ep.control_mode,
                    "elapsed_steps": len(ep),
                    "success": bool(ep.success[-1]) if len(ep) else False,
                    "info": {},
                    "stages": ep.stages,
                }
            )
    meta = {
        "env_info": {
            "env_id": env_id,
            "env_kwargs": {"control_mode": next(iter(modes), "pd_joint_pos"), **dict(env_kwargs or {})},
            "max_episode_steps": max_episode_steps,
        },
        "source_type": source_type,
        "source_desc": source_desc,
        "phase_vocabulary": list(PHASES),
        "episodes": records,
    }
    tmp_json.write_text(json.dumps(meta, indent=1))
    os.replace(tmp_h5, h5_path)
    os.replace(tmp_json, json_path)
    return h5_path


def trajectory_files(path: str | os.PathLike) -> list[Path]:
    """The .h5 files of ``path``: the file itself, or every complete pair in a directory (sorted)."""
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.glob("*.h5") if f.with_suffix(".json").is_file())
        if not files:
            raise TrajectoryFileError(f"No trajectory files (.h5 with a .json beside it) in {p}")
        return files
    h5 = p.with_suffix(".h5")
    if not h5.is_file():
        raise TrajectoryFileError(f"Trajectory file not found: {h5}")
    return [h5]


def _read_file(h5_path: Path, *, require_stages: bool) -> list[Episode]:
    json_path = h5_path.with_suffix(".json")
    try:
        meta = json.loads(json_path.read_text()) if json_path.is_file() else {}
    except json.JSONDecodeError as err:
        raise TrajectoryFileError(f"Corrupt trajectory metadata {json_path}: {err}") from err
    env_id = meta.get("env_info", {}).get("env_id", "")
    control_mode = meta.get("env_info", {}).get("env_kwargs", {}).get("control_mode", "pd_joint_pos")
    vocab = meta.get("phase_vocabulary", list(PHASES))
    records = {r["episode_id"]: r for r in meta.get("episodes", [])}
    try:
        f = h5py.File(h5_path, "r")
    except OSError as err:
        raise TrajectoryFileError(f"Cannot read trajectory file {h5_path} (corrupt or truncated?): {err}") from err
    episodes = []
    with f:
        keys = sorted((k for k in f.keys() if k.startswith("traj_")), key=lambda k: int(k.split("_")[1]))
        for key in keys:
            g = f[key]
            if not isinstance(g.get("obs"), h5py.Dataset):
                raise _no_state_observations(h5_path, key, g.get("obs"), meta)
            if require_stages and "stage_id" not in g:
                raise MissingStageLabelsError(
                    f"{h5_path}:{key} carries no stage labels. Label it with "
                    "forge_tree.data.stages.label_stages (read_trajectories(..., label_missing=True) does "
                    "this for you)."
                )
            ep_id = int(key.split("_")[1])
            rec = records.get(ep_id, {})
            phase = g["phase"][()].astype(np.int64) if "phase" in g else None
            if phase is not None and list(vocab) != list(PHASES):
                remap = np.array([PHASES.index(n) for n in vocab])
                phase = remap[phase]
            episodes.append(
                Episode(
                    actions=g["actions"][()].astype(np.float32),
                    observations=np.asarray(g["obs"][()], dtype=np.float32),
                    success=g["success"][()].astype(bool) if "success" in g else np.zeros(0, bool),
                    stage_id=g["stage_id"][()].astype(np.int64) if "stage_id" in g else None,
                    phase=phase,
                    tcp_pose=g["tcp_pose"][()] if "tcp_pose" in g else None,
                    scene=_read_nested(g["scene"]) if "scene" in g else None,
                    env_id=env_id,
                    control_mode=str(rec.get("control_mode", control_mode)),
                    seed=rec.get("episode_seed"),
                    episode_id=ep_id,
                    source=str(h5_path),
                )
            )
    return episodes


def read_trajectories(
    path: str | os.PathLike,
    *,
    require_stages: bool = True,
    label_missing: bool = False,
    env_id: str | None = None,
) -> list[Episode]:
    """Read every episode of a trajectory file or of a directory of them.

    Args:
        path: an .h5 file (its .json beside it) or a directory of such pairs.

    Keyword Args:
        require_stages: raise :class:`MissingStageLabelsError` for an episode without stage labels.
        label_missing: label episodes without stage labels with
            :func:`forge_tree.data.stages.label_stages` instead of raising.
        env_id: if given, refuse files recorded on another task (:class:`TaskMismatchError`).

    A ManiSkill file without flat state observations (the motion planner's ``obs_mode=none``) raises
    :class:`MissingObservationsError` with the ``replay_trajectory`` command that adds them; in a
    directory, such a file is skipped where its replay (``NAME.state.*.h5``) lies beside it.

    Examples:
        >>> episodes = read_trajectories("data/demos/StackCube-v1")  # doctest: +SKIP
        >>> episodes[0].actions.shape  # doctest: +SKIP
        (98, 8)
    """
    episodes: list[Episode] = []
    files = trajectory_files(path)
    for h5 in files:
        try:
            eps = _read_file(h5, require_stages=require_stages and not label_missing)
        except MissingObservationsError:
            prefix = h5.name.split(".")[0] + ".state."
            replayed = [f for f in files if f != h5 and f.name.startswith(prefix)]
            if not replayed:
                raise
            logger.info("%s: no state observations, reading its replay %s instead", h5, replayed[0].name)
            continue
        if env_id is not None and eps and eps[0].env_id and eps[0].env_id != env_id:
            raise TaskMismatchError(h5, eps[0].env_id, env_id)
        episodes.extend(eps)
    if label_missing:
        for ep in episodes:
            if ep.stage_id is None:
                label_stages(ep, inplace=True)
    return episodes
