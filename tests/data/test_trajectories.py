import h5py
import numpy as np
import pytest

from forge_tree.data.trajectories import (
    MissingStageLabelsError,
    TrajectoryFileError,
    read_trajectories,
    write_trajectories,
)


def test_round_trip_keeps_labels(stackcube_episodes, tmp_path):
    path = write_trajectories(tmp_path / "x.h5", stackcube_episodes, env_id="StackCube-v1")
    again = read_trajectories(path)
    assert len(again) == len(stackcube_episodes)
    for a, b in zip(again, stackcube_episodes):
        assert np.array_equal(a.actions, b.actions)
        assert np.array_equal(a.stage_id, b.stage_id)
        assert a.stages == b.stages
        assert a.seed == b.seed
    assert not list(tmp_path.glob("*.tmp"))


def test_missing_file_is_named(tmp_path):
    with pytest.raises(TrajectoryFileError, match="nothere.h5"):
        read_trajectories(tmp_path / "nothere.h5")


def test_corrupt_file_is_named(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not an hdf5 file at all")
    bad.with_suffix(".json").write_text("{}")
    with pytest.raises(TrajectoryFileError, match="bad.h5"):
        read_trajectories(bad)


def test_official_format_without_labels_points_to_parser(stackcube_episodes, tmp_path):
    # a file as ManiSkill's own tools write it: actions + obs, no stage labels
    path = tmp_path / "official.h5"
    with h5py.File(path, "w") as f:
        for i, ep in enumerate(stackcube_episodes):
            g = f.create_group(f"traj_{i}")
            g["actions"] = ep.actions
            g["obs"] = ep.observations
            g["success"] = ep.success
    path.with_suffix(".json").write_text('{"env_info": {"env_id": "StackCube-v1"}, "episodes": []}')
    with pytest.raises(MissingStageLabelsError, match="label_stages"):
        read_trajectories(path)
    labelled = read_trajectories(path, label_missing=True)
    assert [s["name"] for s in labelled[0].stages][0] == "reach"
    assert labelled[0].tcp_pose is None  # positions come from FK of the observed joints


def test_wrong_task_refused(stackcube_episodes, tmp_path):
    path = write_trajectories(tmp_path / "x.h5", stackcube_episodes, env_id="StackCube-v1")
    with pytest.raises(TrajectoryFileError, match="expected PickCube-v1"):
        read_trajectories(path, env_id="PickCube-v1")


def _motion_planner_file(path, *, obs=None):
    """A file laid out as ManiSkill's motion planner saves it with its default ``obs_mode=none``."""
    import json

    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        g = f.create_group("traj_0", track_order=True)
        obs_group = g.create_group("obs", track_order=True)  # RecordEpisode writes the empty obs dict
        for name, value in (obs or {}).items():
            obs_group.create_dataset(name, data=value)
        g.create_dataset("actions", data=rng.normal(size=(6, 8)).astype(np.float32))
        g.create_dataset("terminated", data=np.zeros(6, bool))
        g.create_dataset("truncated", data=np.zeros(6, bool))
        g.create_dataset("success", data=np.arange(6) == 5)
        states = g.create_group("env_states").create_group("actors")
        states.create_dataset("cube", data=np.zeros((7, 13), np.float32))
    env_kwargs = {"obs_mode": "state_dict" if obs else "none", "control_mode": "pd_joint_pos", "sim_backend": "cpu"}
    meta = {
        "env_info": {"env_id": "PickCube-v1", "env_kwargs": env_kwargs, "max_episode_steps": 50},
        "episodes": [{"episode_id": 0, "episode_seed": 0, "control_mode": "pd_joint_pos", "elapsed_steps": 6,
                      "reset_kwargs": {"options": None, "seed": 0}, "success": True}],
        "source_type": "motionplanning",
    }
    path.with_suffix(".json").write_text(json.dumps(meta))
    return path


def test_motion_planner_files_without_observations_name_the_replay_command(tmp_path):
    from forge_tree.data.trajectories import MissingObservationsError

    path = _motion_planner_file(tmp_path / "20250101_120000.h5")
    command = f"python -m mani_skill.trajectory.replay_trajectory --traj-path {path} -o state --save-traj"
    with pytest.raises(MissingObservationsError) as err:
        read_trajectories(path, label_missing=True)
    message = str(err.value)
    assert message.startswith(f"{path}:traj_0 holds an empty obs group (saved with obs_mode='none')")
    assert command in message and "20250101_120000.state.*.h5" in message
    nested = _motion_planner_file(tmp_path / "nested.h5", obs={"agent": np.zeros((7, 9), np.float32)})
    with pytest.raises(MissingObservationsError, match=r"obs as a group of \['agent'\].*obs_mode='state_dict'"):
        read_trajectories(nested)


def test_a_directory_reads_the_replay_beside_a_file_without_observations(tmp_path):
    from forge_tree.data.episode import Episode

    _motion_planner_file(tmp_path / "mp.h5")
    replay = Episode(
        actions=np.zeros((6, 8), np.float32), observations=np.zeros((7, 42), np.float32),
        success=np.arange(6) == 5, stage_id=np.zeros(6, np.int64), env_id="PickCube-v1", seed=0,
    )
    write_trajectories(tmp_path / "mp.state.pd_joint_pos.physx_cpu.h5", [replay], env_id="PickCube-v1")
    episodes = read_trajectories(tmp_path)
    assert len(episodes) == 1 and episodes[0].source.endswith("mp.state.pd_joint_pos.physx_cpu.h5")


def _ee_episode(seed: int, control_mode: str = "pd_ee_delta_pos"):
    from forge_tree.data.episode import Episode

    dim = 4 if control_mode == "pd_ee_delta_pos" else 8
    return Episode(actions=np.zeros((3, dim), np.float32), observations=np.zeros((4, 9), np.float32),
                   success=np.zeros(3, bool), env_id="StackCube-v1", control_mode=control_mode, seed=seed)


def test_the_control_mode_round_trips_and_one_file_holds_one(tmp_path):
    import json

    path = write_trajectories(tmp_path / "ee.h5", [_ee_episode(0), _ee_episode(1)], env_id="StackCube-v1")
    assert json.loads(path.with_suffix(".json").read_text())["env_info"]["env_kwargs"]["control_mode"] == "pd_ee_delta_pos"
    assert {e.control_mode for e in read_trajectories(path, require_stages=False)} == {"pd_ee_delta_pos"}
    with pytest.raises(ValueError, match=r"one file holds one control mode; the episodes have \['pd_ee_delta_pos', 'pd_joint_pos'\]"):
        write_trajectories(tmp_path / "mixed.h5", [_ee_episode(0), _ee_episode(1, "pd_joint_pos")], env_id="StackCube-v1")
    with pytest.raises(ValueError, match="env_kwargs says 'pd_joint_pos'"):
        write_trajectories(tmp_path / "said.h5", [_ee_episode(0)], env_id="StackCube-v1",
                           env_kwargs={"control_mode": "pd_joint_pos"})
    assert not list(tmp_path.glob("mixed*")) and not list(tmp_path.glob("said*"))
