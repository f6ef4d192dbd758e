import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from forge_tree.data.episode import PHASES
from forge_tree.data.trajectories import read_trajectories
from forge_tree.envs.demos import DemoConfig, generate_demos


def test_two_episodes_are_successful_and_labelled(stackcube_episodes):
    assert len(stackcube_episodes) == 2
    for ep in stackcube_episodes:
        assert ep.success[-1]
        assert ep.actions.shape[1] == 8 and ep.observations.shape[0] == len(ep) + 1
        names = [s["name"] for s in ep.stages]
        assert names == ["reach", "grasp", "lift", "place", "release"]
        # the gripper command closes during the grasp and opens at the release
        grasp = ep.stages[1]
        release = ep.stages[-1]
        assert (ep.actions[grasp["start"] : grasp["end"] + 1, -1] < 0).any()
        assert (ep.actions[release["start"] :, -1] > 0).all()
        assert set(np.unique(ep.phase)) <= set(range(len(PHASES)))
        assert ep.scene["cubeA"]["position"].shape == (len(ep) + 1, 3)


_GENERATE = textwrap.dedent(
    """
    import sys
    from forge_tree.envs.demos import DemoConfig, generate_demos
    generate_demos(DemoConfig("PickCube-v1", sys.argv[1], num_episodes=int(sys.argv[2]), episodes_per_shard=1))
    """
)


def test_resume_after_kill(tmp_path):
    out = tmp_path / "PickCube-v1"
    proc = subprocess.Popen([sys.executable, "-c", _GENERATE, str(out), "50"])
    try:
        deadline = time.time() + 120
        while time.time() < deadline and len(list(out.glob("shard_*.json"))) < 1:
            time.sleep(0.2)
        assert list(out.glob("shard_*.json")), "no shard finished in time"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finished = {p.name: p.stat().st_mtime_ns for p in out.glob("shard_*.h5") if p.with_suffix(".json").exists()}
    # every pair that looks complete reads back
    for name in finished:
        read_trajectories(out / name)
    stats = generate_demos(DemoConfig("PickCube-v1", str(out), num_episodes=len(finished) + 1, episodes_per_shard=1))
    assert stats["episodes"] >= len(finished) + 1
    for name, mtime in finished.items():  # kept, not redone
        assert (out / name).stat().st_mtime_ns == mtime
    assert not list(out.glob("*.tmp"))
    assert len(read_trajectories(out)) == stats["episodes"]
    assert '"episodes_per_shard": 1' in (out / "manifest.json").read_text()  # the layout both runs share


@pytest.mark.parametrize("first", ["mplib", "mani_skill"])
def test_motion_planner_constructs_in_either_import_order(first):
    # mplib 0.1.1 segfaults in Planner() under numpy 2; the numpy<2 pin is the fix this guards.
    code = textwrap.dedent(
        f"""
        import {first}
        import mplib, mani_skill
        from forge_tree.modules.robot.kinematics import panda_urdf_path
        urdf = str(panda_urdf_path())
        mplib.Planner(urdf=urdf, srdf=urdf.replace(".urdf", ".srdf"), move_group="panda_hand_tcp")
        """
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, (result.returncode, result.stderr[-2000:])


def test_an_unknown_control_mode_is_refused_before_any_episode(tmp_path):
    with pytest.raises(ValueError, match="unsupported control_mode 'pd_joint_vel'"):
        generate_demos(DemoConfig("PickCube-v1", str(tmp_path), num_episodes=1, control_mode="pd_joint_vel"))
    assert not list(tmp_path.iterdir())


def test_unsolvable_task_is_refused(tmp_path):
    with pytest.raises(ValueError, match="Supported tasks"):
        generate_demos(DemoConfig("NoSuchTask-v1", str(tmp_path), num_episodes=1))


def _episode_with_seed(seed):
    from forge_tree.data.episode import Episode

    return Episode(
        actions=np.zeros((3, 8), np.float32), observations=np.zeros((4, 9), np.float32),
        success=np.ones(3, bool), stage_id=np.zeros(3, np.int64), env_id="PickCube-v1", seed=seed,
    )


def test_a_rerun_with_other_shard_settings_is_refused_naming_both(tmp_path):
    import re

    from forge_tree.envs.demo_manifest import ShardLayout, ShardLayoutError, check_shard_layout

    out = tmp_path / "PickCube-v1"
    check_shard_layout(out, ShardLayout("PickCube-v1", start_seed=0, episodes_per_shard=4))  # what a first run records
    stored = "env_id=PickCube-v1, start_seed=0, episodes_per_shard=4, control_mode=pd_joint_pos"
    for change, differs in ((dict(episodes_per_shard=2), "episodes_per_shard"), (dict(start_seed=7), "start_seed"),
                            (dict(env_id="StackCube-v1"), "env_id"), (dict(control_mode="pd_ee_delta_pos"), "control_mode")):
        config = DemoConfig(**{"env_id": "PickCube-v1", "out_dir": str(out), "num_episodes": 1, **change})
        requested = (
            f"env_id={config.env_id}, start_seed={config.start_seed}, episodes_per_shard={config.episodes_per_shard}, "
            f"control_mode={config.control_mode}"
        )
        message = (
            f"{out} was generated with {stored} (its manifest.json); this run asks for {requested} (differs in {differs})"
        )
        with pytest.raises(ShardLayoutError, match=re.escape(message)):
            generate_demos(config)
    check_shard_layout(out, ShardLayout("PickCube-v1", start_seed=0, episodes_per_shard=4))  # the same settings resume


def test_shards_from_before_the_manifest_are_checked_by_their_seeds(tmp_path):
    import json

    from forge_tree.data.trajectories import write_trajectories
    from forge_tree.envs.demo_manifest import ShardLayout, ShardLayoutError, check_shard_layout

    episodes = [_episode_with_seed(4), _episode_with_seed(6)]  # shard 1 of episodes_per_shard=4
    write_trajectories(tmp_path / "shard_00001.h5", episodes, env_id="PickCube-v1")
    with pytest.raises(ShardLayoutError, match=r"shard_00001.json holds seeds \[4, 6\].*seeds \[2, 4\) in that shard"):
        generate_demos(DemoConfig("PickCube-v1", str(tmp_path), num_episodes=1, episodes_per_shard=2))
    with pytest.raises(ShardLayoutError, match=r"env_id=PickCube-v1 \(shard_00000.json\).*differs in env_id"):
        write_trajectories(tmp_path / "shard_00000.h5", [_episode_with_seed(0)], env_id="PickCube-v1")
        check_shard_layout(tmp_path, ShardLayout("StackCube-v1", episodes_per_shard=4))
    assert not (tmp_path / "manifest.json").exists()
    check_shard_layout(tmp_path, ShardLayout("PickCube-v1", episodes_per_shard=4))  # the layout they were made with
    assert json.loads((tmp_path / "manifest.json").read_text()) == {
        "env_id": "PickCube-v1", "start_seed": 0, "episodes_per_shard": 4, "control_mode": "pd_joint_pos",
    }
    with pytest.raises(ShardLayoutError, match=r"control_mode=pd_joint_pos \(shard_00000.json\).*differs in control_mode"):
        (tmp_path / "manifest.json").unlink()
        check_shard_layout(tmp_path, ShardLayout("PickCube-v1", episodes_per_shard=4, control_mode="pd_ee_delta_pos"))
