"""Stage-labelled demonstrations from ManiSkill's motion-planning solutions.

ManiSkill ships scripted solutions (``mani_skill.examples.motionplanning.panda.solutions``) that drive
the arm primitive by primitive: screw or RRT motions, gripper closes and opens. While a solution runs,
:class:`_Recorder` logs every env step and which primitive issued it; the primitives then become stage
labels (reach, grasp, lift, align, place, insert, move, release) from the primitive's kind and whether an
object is held. Episodes are written in shards of a few seeds each, atomically, so an interrupted
generation resumes at the first unfinished shard.
"""
from __future__ import annotations

import contextlib
import io
import logging
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from forge_tree.data.episode import PHASES, Episode
from forge_tree.data.trajectories import write_trajectories
from forge_tree.envs.control_modes import check_control_mode, replay_as_ee_delta
from forge_tree.envs.demo_manifest import ShardLayout, check_shard_layout
from forge_tree.envs.maniskill import scene_state
from forge_tree.envs.task_specs import get_task_spec

__all__ = [
    "DemoConfig",
    "generate_demos",
    "label_primitives",
    "record_episode",
    "replay_episode",
    "SOLVABLE_TASKS",
]

logger = logging.getLogger(__name__)

# The task whose last held motion ends the task, and what that motion is called.
_FINAL_HELD_MOTION = {
    "PickCube-v1": "move",
    "StackCube-v1": "place",
    "StackPyramid-v1": "place",
    "PegInsertionSide-v1": "insert",
    "PlugCharger-v1": "insert",
}
SOLVABLE_TASKS: tuple[str, ...] = tuple(sorted(_FINAL_HELD_MOTION))
_NO_STEP_LIMIT = 10_000


def _import_solutions() -> dict[str, Callable]:
    # mplib must load before SAPIEN's libraries in this process (see shared/ENVIRONMENT.md); the
    # numpy<2 pin is what stops mplib.Planner from segfaulting, this order only keeps it harmless.
    import mplib  # noqa: F401
    from mani_skill.examples.motionplanning.panda import solutions

    return {
        "PickCube-v1": solutions.solvePickCube,
        "StackCube-v1": solutions.solveStackCube,
        "StackPyramid-v1": solutions.solveStackPyramid,
        "PegInsertionSide-v1": solutions.solvePegInsertionSide,
        "PlugCharger-v1": solutions.solvePlugCharger,
    }


@dataclass
class _Primitive:
    kind: str  # "move", "close" or "open"
    steps: list[int]


class _Recorder:
    """Wraps a ManiSkill gym env: logs each step and the motion-planner primitive that issued it."""

    def __init__(self, env: Any, env_id: str) -> None:
        self.env = env
        self.spec = get_task_spec(env_id)
        self.current: str = "move"
        self.primitives: list[_Primitive] = []
        self.reset_buffers()

    def reset_buffers(self) -> None:
        self.obs: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.success: list[bool] = []
        self.holding: list[bool] = []
        self.tcp: list[np.ndarray] = []
        self.scene: list[dict] = []
        self.states: list[dict] = []
        self.primitives = []

    def _log_state(self, obs: Any) -> None:
        u = self.env.unwrapped
        self.obs.append(np.asarray(obs.cpu()).reshape(-1).astype(np.float32))
        pose = u.agent.tcp.pose
        self.tcp.append(np.concatenate([pose.p[0].cpu().numpy(), pose.q[0].cpu().numpy()]))
        self.scene.append(_to_numpy(scene_state(u, self.spec)))
        self.states.append(_to_numpy(u.get_state_dict()))
        objects = [getattr(u, name, None) for name in _held_candidates(self.spec)]
        self.holding.append(any(bool(u.agent.is_grasping(o)[0]) for o in objects if o is not None))

    # gym API used by the solutions
    def reset(self, **kwargs):
        self.reset_buffers()
        obs, info = self.env.reset(**kwargs)
        self._log_state(obs)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
        self.success.append(bool(np.asarray(info["success"]).reshape(-1)[0]))
        if not self.primitives or self.primitives[-1].kind != self.current or self._new_call:
            self.primitives.append(_Primitive(self.current, []))
            self._new_call = False
        self.primitives[-1].steps.append(len(self.actions) - 1)
        self._log_state(obs)
        return obs, reward, terminated, truncated, info

    _new_call = False

    def begin(self, kind: str) -> None:
        self.current = kind
        self._new_call = True

    @property
    def unwrapped(self):
        return self.env.unwrapped

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)


def _held_candidates(spec) -> list[str]:
    return [o.name for o in spec.objects if o.name not in ("hole", "receptacle", "goal")]


def _to_numpy(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {k: _to_numpy(v) for k, v in tree.items()}
    arr = tree.cpu().numpy() if hasattr(tree, "cpu") else np.asarray(tree)
    return arr[0] if arr.ndim >= 1 and arr.shape[0] == 1 else arr


def _stack(trees: list[Any]) -> Any:
    if isinstance(trees[0], dict):
        return {k: _stack([t[k] for t in trees]) for k in trees[0]}
    return np.stack(trees)


@contextlib.contextmanager
def _track_primitives(recorder: _Recorder) -> Iterator[None]:
    from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver as S

    patched = {}
    kinds = {
        "move_to_pose_with_screw": "move",
        "move_to_pose_with_RRTConnect": "move",
        "move_to_pose_with_RRTStar": "move",
        "close_gripper": "close",
        "open_gripper": "open",
    }
    for name, kind in kinds.items():
        original = getattr(S, name)
        patched[name] = original

        def wrapper(self, *args, _original=original, _kind=kind, **kwargs):
            recorder.begin(_kind)
            return _original(self, *args, **kwargs)

        setattr(S, name, wrapper)
    try:
        yield
    finally:
        for name, original in patched.items():
            setattr(S, name, original)


def label_primitives(
    primitives: list[_Primitive],
    holding: np.ndarray,
    tcp_z: np.ndarray,
    *,
    final_motion: str,
    object_positions: np.ndarray | None = None,
    push_threshold: float = 0.01,
) -> np.ndarray:
    """Phase index per step from the primitive sequence.

    ``holding[t]`` and ``tcp_z[t]`` are per state (``T+1`` entries; state ``t+1`` follows action ``t``).
    A close that ends holding an object, and the motion just before it, are ``grasp``; an open that
    lets go is ``release``; motions with nothing held are ``reach``; among the motions of one holding
    run, the last is ``final_motion``, a first one that mostly rises is ``lift``, the rest ``align``.
    A motion with nothing held that displaces an object (``object_positions [T+1, K, 3]``) by more than
    ``push_threshold`` is a push, labelled ``move``.
    """
    n_steps = sum(len(p.steps) for p in primitives)
    labels = np.full(n_steps, PHASES.index("reach"), dtype=np.int64)
    names: list[str] = []
    for i, p in enumerate(primitives):
        start, end = p.steps[0], p.steps[-1]
        held_before, held_after = bool(holding[start]), bool(holding[end + 1])
        if p.kind == "close":
            names.append("grasp" if held_after else "reach")
        elif p.kind == "open":
            names.append("release" if held_before else "reach")
        elif not held_before:
            nxt = primitives[i + 1] if i + 1 < len(primitives) else None
            grasping_next = nxt is not None and nxt.kind == "close" and bool(holding[nxt.steps[-1] + 1])
            pushed = object_positions is not None and bool(
                (np.linalg.norm(object_positions[end + 1] - object_positions[start], axis=-1) > push_threshold).any()
            )
            names.append("grasp" if grasping_next else "move" if pushed else "reach")
        else:
            names.append("held")
    # name the motions of each holding run
    i = 0
    while i < len(primitives):
        if names[i] != "held":
            i += 1
            continue
        j = i
        while j < len(primitives) and names[j] == "held":
            j += 1
        run = list(range(i, j))
        ends_task = j >= len(primitives) or names[j] == "release"
        for r, k in enumerate(run):
            p = primitives[k]
            dz = tcp_z[p.steps[-1] + 1] - tcp_z[p.steps[0]]
            if r == len(run) - 1 and ends_task:
                names[k] = final_motion
            elif r == 0 and dz > 0.03:
                names[k] = "lift"
            else:
                names[k] = "align" if final_motion != "move" else "move"
        i = j
    for p, name in zip(primitives, names):
        labels[p.steps] = PHASES.index(name)
    return labels


def _stage_ids(phase: np.ndarray) -> np.ndarray:
    change = np.concatenate([[0], (np.diff(phase) != 0).astype(np.int64)])
    return np.cumsum(change)


def record_episode(env_id: str, seed: int, *, env: Any | None = None) -> Episode | None:
    """Run ManiSkill's motion-planning solution of ``env_id`` on ``seed`` and record it.

    Returns the stage-labelled :class:`Episode`, or ``None`` when the planner fails or the episode does
    not end in success.
    """
    solutions = _import_solutions()
    if env_id not in solutions:
        raise ValueError(f"No motion-planning solution for {env_id!r}; solvable: {', '.join(SOLVABLE_TASKS)}")
    own_env = env is None
    if own_env:
        env = _make_gym_env(env_id)
    recorder = _Recorder(env, env_id)
    try:
        with _track_primitives(recorder), contextlib.redirect_stdout(io.StringIO()):
            result = solutions[env_id](recorder, seed=seed)
    except Exception as err:  # a planner failure is a failed episode, not a failed generation
        logger.debug("%s seed %d: planner raised %r", env_id, seed, err)
        return None
    finally:
        if own_env:
            env.close()
    if result == -1 or not recorder.actions or not recorder.success[-1]:
        return None
    tcp = np.stack(recorder.tcp)
    phase = label_primitives(
        recorder.primitives,
        np.asarray(recorder.holding),
        tcp[:, 2],
        final_motion=_FINAL_HELD_MOTION[env_id],
        object_positions=np.stack(
            [np.stack([sc[name]["position"] for name in _held_candidates(recorder.spec)]) for sc in recorder.scene]
        ),
    )
    return Episode(
        actions=np.stack(recorder.actions),
        observations=np.stack(recorder.obs),
        success=np.asarray(recorder.success),
        stage_id=_stage_ids(phase),
        phase=phase,
        tcp_pose=tcp.astype(np.float32),
        scene=_stack(recorder.scene),
        env_states=_stack(recorder.states),
        env_id=env_id,
        seed=seed,
    )


def replay_episode(episode: Episode, env: Any) -> Episode | None:
    """``episode`` (``pd_joint_pos``) replayed in ``env``, a ``pd_ee_delta_pos`` or ``pd_ee_delta_pose`` env
    of its task.

    The actions become TCP displacements, and turns in ``pd_ee_delta_pose``
    (:func:`~forge_tree.envs.control_modes.replay_as_ee_delta`);
    the observations, scene and TCP path are recorded anew and every step keeps the stage of the joint
    target it moved toward. Every joint target is replayed, so the episode may go on past its first
    success (the ee controller often gets there a few steps earlier), as ManiSkill's converted
    trajectories do. Returns ``None`` when the replay never succeeds (ManiSkill's converter loses about
    1 StackCube demo in 100 the same way).
    """
    recorder = _Recorder(env, episode.env_id)
    source = np.asarray(replay_as_ee_delta(recorder, list(episode.actions), seed=int(episode.seed)))
    success = np.asarray(recorder.success)
    if not success.any():
        return None
    phase = episode.phase[source] if episode.phase is not None else None
    return Episode(
        actions=np.stack(recorder.actions),
        observations=np.stack(recorder.obs),
        success=success,
        stage_id=_stage_ids(phase) if phase is not None else None,
        phase=phase,
        tcp_pose=np.stack(recorder.tcp).astype(np.float32),
        scene=_stack(recorder.scene),
        env_states=_stack(recorder.states),
        env_id=episode.env_id,
        control_mode=str(env.unwrapped.control_mode),
        seed=episode.seed,
    )


def _make_gym_env(env_id: str, control_mode: str = "pd_joint_pos") -> Any:
    _import_solutions()
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401

    return gym.make(
        env_id,
        obs_mode="state",
        control_mode=control_mode,
        render_mode=None,
        sim_backend="cpu",
        max_episode_steps=_NO_STEP_LIMIT,
    )


@dataclass(frozen=True)
class DemoConfig:
    """What :func:`generate_demos` makes: ``num_episodes`` successful demos of ``env_id``."""

    env_id: str
    out_dir: str
    num_episodes: int
    start_seed: int = 0
    episodes_per_shard: int = 4
    num_procs: int = 1
    max_attempts: int | None = None
    control_mode: str = "pd_joint_pos"


def _shard_path(out_dir: Path, index: int) -> Path:
    return out_dir / f"shard_{index:05d}.h5"


def _run_shard(args: tuple[str, str, int, int, int, str]) -> tuple[int, int, int]:
    env_id, out_dir, index, first_seed, count, control_mode = args
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    env = _make_gym_env(env_id)
    replay_env = _make_gym_env(env_id, control_mode) if control_mode != "pd_joint_pos" else None
    episodes = []
    try:
        for seed in range(first_seed, first_seed + count):
            ep = record_episode(env_id, seed, env=env)
            if ep is not None and replay_env is not None:
                ep = replay_episode(ep, replay_env)
            if ep is not None:
                episodes.append(ep)
    finally:
        env.close()
        if replay_env is not None:
            replay_env.close()
    write_trajectories(
        _shard_path(Path(out_dir), index),
        episodes,
        env_id=env_id,
        env_kwargs={"obs_mode": "state", "control_mode": control_mode, "sim_backend": "cpu"},
        max_episode_steps=get_task_spec(env_id).max_episode_steps,
        source_desc="ManiSkill motion-planning solution, stage-labelled by forge-tree",
    )
    return index, len(episodes), count


def _finished_shards(out_dir: Path) -> dict[int, int]:
    import json

    done = {}
    for js in sorted(out_dir.glob("shard_*.json")):
        if js.with_suffix(".h5").is_file():
            meta = json.loads(js.read_text())
            done[int(js.stem.split("_")[1])] = len(meta.get("episodes", []))
    return done


def generate_demos(config: DemoConfig, *, progress: Callable[[int, int], None] | None = None) -> dict[str, int]:
    """Generate successful demonstrations into ``config.out_dir``, resuming where a run stopped.

    Shard ``i`` holds the successful episodes of seeds ``[start_seed + i * S, start_seed + (i+1) * S)``
    with ``S = episodes_per_shard``. Finished shards are kept; the run goes on with the next shards
    until ``num_episodes`` successes are stored or ``max_attempts`` seeds were tried. A rerun into a
    directory made with another task, ``start_seed`` or ``episodes_per_shard`` raises
    :class:`~forge_tree.envs.demo_manifest.ShardLayoutError` (the layout is kept in ``manifest.json``).

    Args:
        config: what to generate.
        progress: called with ``(successes, attempts)`` after each shard (e.g. a tqdm update).

    Returns:
        ``{"episodes": successes, "attempts": seeds tried, "shards": shard files}``.

    Examples:
        >>> cfg = DemoConfig("PickCube-v1", "/tmp/demos/PickCube-v1", num_episodes=2)  # doctest: +SKIP
        >>> generate_demos(cfg)["episodes"] >= 2  # doctest: +SKIP
        True
    """
    get_task_spec(config.env_id)
    check_control_mode(config.control_mode)
    if config.env_id not in _FINAL_HELD_MOTION:
        raise ValueError(
            f"No motion-planning solution for {config.env_id!r}; solvable: {', '.join(SOLVABLE_TASKS)}"
        )
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob("*.tmp"):
        stale.unlink()
    per = config.episodes_per_shard
    layout = ShardLayout(
        config.env_id, start_seed=config.start_seed, episodes_per_shard=per, control_mode=config.control_mode
    )
    check_shard_layout(out_dir, layout)
    max_attempts = config.max_attempts or max(4 * config.num_episodes, 8)
    done = _finished_shards(out_dir)
    successes, attempts = sum(done.values()), len(done) * per
    if progress:
        progress(successes, attempts)
    next_index = 0
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(config.num_procs) if config.num_procs > 1 else None
    try:
        while successes < config.num_episodes and attempts < max_attempts:
            batch = []
            while len(batch) < max(config.num_procs, 1):
                if next_index not in done:
                    batch.append(next_index)
                next_index += 1
            jobs = [
                (config.env_id, str(out_dir), i, config.start_seed + i * per, per, config.control_mode)
                for i in batch
            ]
            results = pool.imap_unordered(_run_shard, jobs) if pool else map(_run_shard, jobs)
            for index, n_ok, n_try in results:
                done[index] = n_ok
                successes += n_ok
                attempts += n_try
                if progress:
                    progress(successes, attempts)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return {"episodes": successes, "attempts": attempts, "shards": len(done)}

