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
    # PickCube: qpos 0-8, qvel 9-17, is_grasped 18, tcp_pose 19-25, goal_pos 26-28, obj_pose 29-35, then 36-38, 39-41
    assert state_features("PickCube-v1", "placement_invariant") == (
        7, 8, 16, 17, 18, 21, 31, 36, 37, 38, 39, 40, 41)
    # StackPyramid: tcp_pose 18-24, cubeA/B/C_pose 25-31, 32-38, 39-45, then six vectors 46-63
    assert state_features("StackPyramid-v1", "placement_invariant") == (
        7, 8, 16, 17, 20, 27, 34, 41, *range(46, 64))


@pytest.mark.parametrize(
    "env_id, spec, message",
    [
        ("StackCube-v1", ["cubeC_pose"], r"unknown state feature 'cubeC_pose' for StackCube-v1: name one of \['qpos'"),
        ("StackCube-v1", ["tcp_pose[7]"], "tcp_pose has 7 components"),
        ("StackCube-v1", ["qpos[4:2]"], "selects nothing"),
        ("StackCube-v1", ["qpos", "qpos[8]"], r"name the indices \[8\] more than once"),
        ("StackCube-v1", "invariant", r"unknown feature set 'invariant': name one of \['placement_invariant'\]"),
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
    elif env_id == "StackPyramid-v1":
        a, b, c = _p(u.cubeA.pose), _p(u.cubeB.pose), _p(u.cubeC.pose)
        for name, pose in (("cubeA_pose", a), ("cubeB_pose", b), ("cubeC_pose", c)):
            np.testing.assert_allclose(got[name], pose, atol=1e-5)
        for name, (start, end) in {
            "tcp_to_cubeA_pos": (tcp, a), "tcp_to_cubeB_pos": (tcp, b), "tcp_to_cubeC_pos": (tcp, c),
            "cubeA_to_cubeB_pos": (a, b), "cubeB_to_cubeC_pos": (b, c), "cubeA_to_cubeC_pos": (a, c),
        }.items():
            np.testing.assert_allclose(got[name], end[:3] - start[:3], atol=1e-5)
    else:
        cube, goal = _p(u.cube.pose), u.goal_site.pose.p.cpu().numpy()[0]
        np.testing.assert_allclose(got["obj_pose"], cube, atol=1e-5)
        np.testing.assert_allclose(got["goal_pos"], goal, atol=1e-5)
        np.testing.assert_allclose(got["tcp_to_obj_pos"], cube[:3] - tcp[:3], atol=1e-5)
        np.testing.assert_allclose(got["obj_to_goal_pos"], goal - cube[:3], atol=1e-5)
    env.close()


_MOVED = {  # per task: the actors moved and turned with the robot, and the flat indices of their x, y and quaternions
    "StackCube-v1": (("cubeA", "cubeB"), [18, 19, 25, 26, 32, 33], [28, 31, 35, 38]),
    "PickCube-v1": (("cube",), [19, 20, 26, 27, 29, 30], [32, 35]),
    "StackPyramid-v1": (("cubeA", "cubeB", "cubeC"), [18, 19, 25, 26, 32, 33, 39, 40], [28, 31, 35, 38, 42, 45]),
}


@pytest.mark.parametrize("env_id", sorted(_MOVED))
def test_placement_invariant_features_do_not_change_when_the_scene_moves_or_the_cubes_turn(env_id):
    """The same scene, moved on the table (the robot, the goal and the objects with it) and with the cubes turned
    about the vertical: the placement-invariant features agree, the absolute ones do not."""
    import torch
    from mani_skill.utils.structs.pose import Pose

    actors, positions, orientations = _MOVED[env_id]
    env = gym.make(env_id, obs_mode="state", control_mode="pd_ee_delta_pos", sim_backend="cpu")
    u = env.unwrapped
    shift = torch.tensor([[0.05, -0.04, 0.0]])
    turn = torch.tensor([[np.cos(0.3), 0.0, 0.0, np.sin(0.3)]], dtype=torch.float32)  # 0.6 rad about z
    rows = []
    for moved in (False, True):
        env.reset(seed=0)
        if moved:
            robot = u.agent.robot
            robot.set_pose(Pose.create_from_pq(robot.pose.p + shift, robot.pose.q))
            for name in actors:
                actor = getattr(u, name)
                actor.set_pose(Pose.create_from_pq(actor.pose.p + shift, turn))
            if hasattr(u, "goal_site"):
                u.goal_site.set_pose(Pose.create_from_pq(u.goal_site.pose.p + shift, u.goal_site.pose.q))
        rows.append(np.asarray(u.get_obs(), dtype=np.float64).reshape(-1))
    env.close()
    change = np.abs(rows[1] - rows[0])
    index = list(state_features(env_id, "placement_invariant"))
    assert change[index].max() < 1e-5
    assert change[positions].min() > 0.03  # the TCP's, the goal's and the objects' x, y
    assert change[orientations].min() > 0.01  # the cubes' orientations
