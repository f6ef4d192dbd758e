"""The yaw symmetry about the robot base agrees with ManiSkill: layout, turned states, turned dynamics."""
from __future__ import annotations

import gymnasium as gym
import mani_skill.envs  # noqa: F401  (registers the tasks)
import numpy as np
import pytest
import torch
from mani_skill.utils.structs.pose import Pose

from forge_tree.data.symmetry import STATE_KEYS, BaseYawSymmetry, StateLayout

THETA = torch.tensor(0.3)


def _make(env_id: str, obs_mode: str = "state"):
    return gym.make(env_id, obs_mode=obs_mode, control_mode="pd_ee_delta_pos", sim_backend="cpu")


def _leaves(tree, out):
    for key, value in tree.items():
        if isinstance(value, dict):
            _leaves(value, out)
        else:
            out.append((key, int(np.prod(value.shape[1:]))))
    return out


@pytest.mark.parametrize("env_id", sorted(STATE_KEYS))
def test_state_keys_are_maniskills_flat_state(env_id):
    env = _make(env_id, obs_mode="state_dict")
    try:
        obs, _ = env.reset(seed=0)
        assert tuple(_leaves(obs, [])) == STATE_KEYS[env_id]
        flat = _make(env_id)
        try:
            assert flat.reset(seed=0)[0].shape[-1] == StateLayout.for_task(env_id).dim
        finally:
            flat.close()
    finally:
        env.close()


def _turn_scene(env, sym: BaseYawSymmetry, actors) -> None:
    """Turns the arm's first joint and every actor about the base, as the symmetry says."""
    u = env.unwrapped
    qpos = u.agent.robot.get_qpos().clone()
    qpos[..., 0] += THETA
    u.agent.robot.set_qpos(qpos)
    u.agent.controller.reset()
    for actor in actors:
        p, q = actor.pose.p[0], actor.pose.q[0]
        turned = sym.point(p, THETA)
        actor.set_pose(Pose.create_from_pq(turned[None], sym.quaternion(q, THETA)[None]))


@pytest.fixture
def stack_symmetry():
    layout = StateLayout.for_task("StackCube-v1")
    return BaseYawSymmetry(layout=layout, control_mode="pd_ee_delta_pos")


def test_turned_observation_is_the_simulators(stack_symmetry):
    env = _make("StackCube-v1")
    try:
        obs, _ = env.reset(seed=3)
        for _ in range(5):  # moving, so the joint velocities are not zero
            obs, *_ = env.step(np.array([0.3, -0.2, -0.1, 1.0], dtype=np.float32))
        u = env.unwrapped
        expected = stack_symmetry.observation(torch.as_tensor(obs).float().reshape(-1), THETA)
        _turn_scene(env, stack_symmetry, (u.cubeA, u.cubeB))
        got = u.get_obs().reshape(-1).float()
        assert (got[9:18].abs() > 1e-3).any()
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
    finally:
        env.close()


def test_turned_actions_drive_the_turned_scene_alike(stack_symmetry):
    """Thirty steps of random displacements in the scene and their turned copies in the turned scene."""
    plain, turned = _make("StackCube-v1"), _make("StackCube-v1")
    try:
        plain.reset(seed=3)
        turned.reset(seed=3)
        u = turned.unwrapped
        _turn_scene(turned, stack_symmetry, (u.cubeA, u.cubeB))
        rng = np.random.default_rng(0)
        for k in range(30):
            action = np.concatenate([rng.uniform(-0.5, 0.5, 3), [1.0 if k < 15 else -1.0]]).astype(np.float32)
            o1, *_ = plain.step(action)
            o2, *_ = turned.step(stack_symmetry.action(torch.as_tensor(action), THETA).numpy())
        expected = stack_symmetry.observation(torch.as_tensor(o1).float().reshape(-1), THETA)
        got = torch.as_tensor(o2).float().reshape(-1)
        assert (expected[:9] - torch.as_tensor(o1).float().reshape(-1)[:9]).abs().max() > 0.2  # the arm moved
        torch.testing.assert_close(got[:9], expected[:9], atol=1e-4, rtol=0)  # joints
        torch.testing.assert_close(got[18:], expected[18:], atol=1e-4, rtol=0)  # poses and relative vectors
        torch.testing.assert_close(got[9:18], expected[9:18], atol=5e-3, rtol=0)  # velocities (finger contact)
    finally:
        plain.close()
        turned.close()
