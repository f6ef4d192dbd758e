"""Feature selection by name, and the named entries against ManiSkill's own state observations."""
import gymnasium as gym
import mani_skill.envs  # noqa: F401
import numpy as np
import pytest

from forge_tree.envs.state_entries import (
    PLACEMENT_INVARIANT,
    STATE_ENTRIES,
    select_state_features,
    state_features,
)


def test_selectors_pick_entries_components_and_slices_in_their_order():
    # StackCube: qpos 0-8, qvel 9-17, tcp_pose 18-24, cubeA_pose 25-31, cubeB_pose 32-38, then 39-41, 42-44, 45-47
    assert select_state_features("StackCube-v1", ["cubeA_to_cubeB_pos", "qpos[7:]", "tcp_pose[-1]"]) == (
        45, 46, 47, 7, 8, 24)
    assert select_state_features("StackCube-v1", ["qvel[:2]", "cubeB_pose[3:5]"]) == (9, 10, 35, 36)
    assert select_state_features("PickCube-v1", ["is_grasped", "goal_pos"]) == (18, 26, 27, 28)
    assert state_features("StackCube-v1", None) is None
    assert state_features("StackCube-v1", "placement_invariant") == (
        7, 8, 16, 17, 20, 27, 39, 40, 41, 42, 43, 44, 45, 46, 47)


@pytest.mark.parametrize(
    "env_id, spec, message",
    [
        ("StackCube-v1", ["cubeC_pose"], r"unknown state feature 'cubeC_pose' for StackCube-v1: name one of \['qpos'"),
        ("StackCube-v1", ["tcp_pose[7]"], "tcp_pose has 7 components"),
        ("StackCube-v1", ["qpos[4:2]"], "selects nothing"),
        ("StackCube-v1", ["qpos", "qpos[8]"], r"name the indices \[8\] more than once"),
        ("StackCube-v1", "invariant", r"unknown feature set 'invariant': name one of \['placement_invariant'\]"),
        ("PickCube-v1", "placement_invariant", "defined for \\['StackCube-v1'\\], not 'PickCube-v1'"),
        ("PegInsertionSide-v1", ["qpos"], "no state layout for 'PegInsertionSide-v1'"),
    ],
)
def test_bad_selectors_are_refused_naming_what_is_known(env_id, spec, message):
    with pytest.raises(ValueError, match=message):
        state_features(env_id, spec)


def _entries(obs: np.ndarray, env_id: str) -> dict[str, np.ndarray]:
    out, at = {}, 0
    for name, size in STATE_ENTRIES[env_id]:
        out[name] = obs[at: at + size]
        at += size
    assert at == obs.shape[-1]
    return out


def _p(pose) -> np.ndarray:
    return np.concatenate([pose.p.cpu().numpy()[0], pose.q.cpu().numpy()[0]])


@pytest.mark.parametrize("env_id", sorted(STATE_ENTRIES))
def test_the_entries_are_where_maniskill_writes_them(env_id):
    env = gym.make(env_id, obs_mode="state", control_mode="pd_ee_delta_pos", sim_backend="cpu")
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    u = env.unwrapped
    got = _entries(np.asarray(obs, dtype=np.float64).reshape(-1), env_id)
    tcp = _p(u.agent.tcp.pose)
    np.testing.assert_allclose(got["qpos"], u.agent.robot.get_qpos().cpu().numpy()[0], atol=1e-5)
    np.testing.assert_allclose(got["qvel"], u.agent.robot.get_qvel().cpu().numpy()[0], atol=1e-4)
    np.testing.assert_allclose(got["tcp_pose"], tcp, atol=1e-5)
    if env_id == "StackCube-v1":
        a, b = _p(u.cubeA.pose), _p(u.cubeB.pose)
        np.testing.assert_allclose(got["cubeA_pose"], a, atol=1e-5)
        np.testing.assert_allclose(got["cubeB_pose"], b, atol=1e-5)
        np.testing.assert_allclose(got["tcp_to_cubeA_pos"], a[:3] - tcp[:3], atol=1e-5)
        np.testing.assert_allclose(got["tcp_to_cubeB_pos"], b[:3] - tcp[:3], atol=1e-5)
        np.testing.assert_allclose(got["cubeA_to_cubeB_pos"], b[:3] - a[:3], atol=1e-5)
    else:
        cube, goal = _p(u.cube.pose), u.goal_site.pose.p.cpu().numpy()[0]
        np.testing.assert_allclose(got["obj_pose"], cube, atol=1e-5)
        np.testing.assert_allclose(got["goal_pos"], goal, atol=1e-5)
        np.testing.assert_allclose(got["tcp_to_obj_pos"], cube[:3] - tcp[:3], atol=1e-5)
        np.testing.assert_allclose(got["obj_to_goal_pos"], goal - cube[:3], atol=1e-5)
    env.close()


def test_placement_invariant_features_do_not_change_when_the_scene_moves_or_the_cubes_turn():
    """The same StackCube scene, moved on the table (the robot with it) and with both cubes turned about the
    vertical: the placement-invariant features agree, the absolute ones do not."""
    import torch
    from mani_skill.utils.structs.pose import Pose

    env = gym.make("StackCube-v1", obs_mode="state", control_mode="pd_ee_delta_pos", sim_backend="cpu")
    u = env.unwrapped
    shift = torch.tensor([[0.05, -0.04, 0.0]])
    turn = torch.tensor([[np.cos(0.3), 0.0, 0.0, np.sin(0.3)]], dtype=torch.float32)  # 0.6 rad about z
    rows = []
    for moved in (False, True):
        env.reset(seed=0)
        if moved:
            robot = u.agent.robot
            robot.set_pose(Pose.create_from_pq(robot.pose.p + shift, robot.pose.q))
            for cube in (u.cubeA, u.cubeB):
                cube.set_pose(Pose.create_from_pq(cube.pose.p + shift, turn))
        rows.append(np.asarray(u.get_obs(), dtype=np.float64).reshape(-1))
    env.close()
    change = np.abs(rows[1] - rows[0])
    index = list(state_features("StackCube-v1", "placement_invariant"))
    assert change[index].max() < 1e-5
    assert change[[18, 19, 25, 26, 32, 33]].min() > 0.03  # the TCP's and the cubes' x, y
    assert change[[28, 31, 35, 38]].min() > 0.01  # the cubes' orientations
