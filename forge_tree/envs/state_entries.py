"""The named entries of ManiSkill's flat state observations, and features chosen from them by name.

ManiSkill's ``obs_mode="state"`` flattens the agent's joints and the task's extras into one vector,
in a fixed order per task. :data:`STATE_ENTRIES` records that order, so a head can be told which
features to see by name (``"tcp_to_cubeA_pos"``, ``"qpos[7:9]"``) instead of by opaque indices:
:func:`select_state_features` turns the names into indices for
:class:`~forge_tree.modules.diffusion.encoders.StateEncoder`.

The placement-invariant features (:data:`PLACEMENT_INVARIANT`) are the ones that do not change when the
scene is moved or the cubes are turned on the table: on StackCube the fingers, the heights of the TCP and
cubeA, and the three relative vectors; on PickCube the fingers, the grasp flag, the heights of the TCP and
the cube, and the vectors from the TCP to the cube and from the cube to the goal; on StackPyramid the
fingers, the heights of the TCP and the three cubes, and the six relative vectors. Everything the ``pd_ee_delta_pos`` task needs is in them; what
they leave out (the arm's joints, the absolute positions, the orientations) tells demonstrations apart
without telling the policy what to do.
"""
from __future__ import annotations

import re
from typing import Sequence

__all__ = ["FEATURE_SETS", "PLACEMENT_INVARIANT", "STATE_ENTRIES", "select_state_features", "state_entries", "state_features"]

STATE_ENTRIES: dict[str, tuple[tuple[str, int], ...]] = {
    "StackCube-v1": (
        ("qpos", 9), ("qvel", 9), ("tcp_pose", 7), ("cubeA_pose", 7), ("cubeB_pose", 7),
        ("tcp_to_cubeA_pos", 3), ("tcp_to_cubeB_pos", 3), ("cubeA_to_cubeB_pos", 3),
    ),
    "PickCube-v1": (
        ("qpos", 9), ("qvel", 9), ("is_grasped", 1), ("tcp_pose", 7), ("goal_pos", 3), ("obj_pose", 7),
        ("tcp_to_obj_pos", 3), ("obj_to_goal_pos", 3),
    ),
    "StackPyramid-v1": (
        ("qpos", 9), ("qvel", 9), ("tcp_pose", 7), ("cubeA_pose", 7), ("cubeB_pose", 7), ("cubeC_pose", 7),
        ("tcp_to_cubeA_pos", 3), ("tcp_to_cubeB_pos", 3), ("tcp_to_cubeC_pos", 3),
        ("cubeA_to_cubeB_pos", 3), ("cubeB_to_cubeC_pos", 3), ("cubeA_to_cubeC_pos", 3),
    ),
}
"""Each task's state entries in ManiSkill's order, with their sizes (a pose is a position and a wxyz
quaternion; the Panda's ``qpos`` and ``qvel`` are 7 arm joints and 2 fingers)."""

PLACEMENT_INVARIANT: dict[str, tuple[str, ...]] = {
    "StackCube-v1": (
        "qpos[7:9]", "qvel[7:9]", "tcp_pose[2]", "cubeA_pose[2]",
        "tcp_to_cubeA_pos", "tcp_to_cubeB_pos", "cubeA_to_cubeB_pos",
    ),
    "PickCube-v1": (
        "qpos[7:9]", "qvel[7:9]", "is_grasped", "tcp_pose[2]", "obj_pose[2]", "tcp_to_obj_pos", "obj_to_goal_pos",
    ),
    "StackPyramid-v1": (
        "qpos[7:9]", "qvel[7:9]", "tcp_pose[2]", "cubeA_pose[2]", "cubeB_pose[2]", "cubeC_pose[2]",
        "tcp_to_cubeA_pos", "tcp_to_cubeB_pos", "tcp_to_cubeC_pos",
        "cubeA_to_cubeB_pos", "cubeB_to_cubeC_pos", "cubeA_to_cubeC_pos",
    ),
}
"""Per task, the features that stay the same when the scene is moved or the objects turned on the table."""

FEATURE_SETS: dict[str, dict[str, tuple[str, ...]]] = {"placement_invariant": PLACEMENT_INVARIANT}
"""Named feature sets, per task: ``task.observation_features=placement_invariant``."""

_SELECTOR = re.compile(r"^(?P<name>\w+)(?:\[(?P<start>-?\d*)(?P<colon>:)?(?P<stop>-?\d*)\])?$")


def state_entries(env_id: str) -> tuple[tuple[str, int], ...]:
    """``env_id``'s state entries, or a ValueError naming the tasks whose layout is known."""
    if env_id not in STATE_ENTRIES:
        raise ValueError(f"no state layout for {env_id!r}; the layouts known are {sorted(STATE_ENTRIES)}")
    return STATE_ENTRIES[env_id]


def select_state_features(env_id: str, selectors: Sequence[str]) -> tuple[int, ...]:
    """Indices into ``env_id``'s flat state of the features ``selectors`` name, in their order.

    A selector is an entry's name (all of it) or the name with a Python index or slice into the entry:
    ``"tcp_pose[2]"`` is the TCP's height, ``"qpos[7:9]"`` the fingers. A feature named twice is refused.

    Examples:
        >>> from forge_tree.envs.state_entries import select_state_features
        >>> select_state_features("StackCube-v1", ["qpos[7:9]", "tcp_pose[2]", "cubeA_to_cubeB_pos"])
        (7, 8, 20, 45, 46, 47)
    """
    entries = state_entries(env_id)
    starts, at = {}, 0
    for name, size in entries:
        starts[name] = (at, size)
        at += size
    if isinstance(selectors, str):
        raise TypeError(f"selectors must be a list of names, got the string {selectors!r}")
    chosen: list[int] = []
    for selector in selectors:
        match = _SELECTOR.match(str(selector).replace(" ", ""))
        if match is None or match["name"] not in starts:
            raise ValueError(
                f"unknown state feature {selector!r} for {env_id}: name one of {[n for n, _ in entries]}, "
                "optionally with an index or slice, e.g. 'tcp_pose[2]' or 'qpos[7:9]'"
            )
        first, size = starts[match["name"]]
        positions = list(range(size))
        if match["colon"]:
            start = int(match["start"]) if match["start"] else None
            stop = int(match["stop"]) if match["stop"] else None
            picked = positions[start:stop]
        elif match["start"]:
            index = int(match["start"])
            if not -size <= index < size:
                raise ValueError(f"state feature {selector!r}: {match['name']} has {size} components")
            picked = [positions[index]]
        else:
            picked = positions
        if not picked:
            raise ValueError(f"state feature {selector!r} selects nothing ({match['name']} has {size} components)")
        chosen.extend(first + i for i in picked)
    repeated = sorted({i for i in chosen if chosen.count(i) > 1})
    if repeated:
        raise ValueError(f"the state features {list(selectors)} name the indices {repeated} more than once")
    return tuple(chosen)


def state_features(env_id: str, spec: str | Sequence[str] | None) -> tuple[int, ...] | None:
    """The indices ``spec`` names: ``None`` (the whole state: returns None), the name of one of
    :data:`FEATURE_SETS`, or a list of selectors (:func:`select_state_features`).

    Examples:
        >>> from forge_tree.envs.state_entries import state_features
        >>> len(state_features("StackCube-v1", "placement_invariant"))
        15
    """
    if spec is None:
        return None
    if isinstance(spec, str):
        if spec not in FEATURE_SETS:
            raise ValueError(
                f"unknown feature set {spec!r}: name one of {sorted(FEATURE_SETS)} or give a list of state entries"
            )
        sets = FEATURE_SETS[spec]
        if env_id not in sets:
            raise ValueError(f"the feature set {spec!r} is defined for {sorted(sets)}, not {env_id!r}")
        return select_state_features(env_id, sets[env_id])
    return select_state_features(env_id, list(spec))
