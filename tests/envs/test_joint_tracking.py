"""The plan rollout's controller model against ManiSkill's Panda under ``pd_joint_pos``."""
from __future__ import annotations

import logging

import pytest
import torch

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for

RAMP = torch.tensor([0.02, -0.01, 0.0, 0.01, 0.0, -0.01, 0.02])  # rad per step, away from the table


@pytest.fixture(scope="module")
def ramp_episode():
    """Targets that ramp for 25 steps and then stay, and the joints the simulated arm reached."""
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    env = ManiSkillEnv("StackCube-v1", max_episode_steps=100, terminate_on_success=False, reward_mode="sparse")
    env.set_seed(0)
    td = env.reset()
    scene = td["scene"][0].clone()
    start = td["observation"][0, :7].clone()
    targets, reached = [], []
    for t in range(40):
        target = start + RAMP * min(t + 1, 25)
        td["action"] = torch.cat([target, torch.tensor([1.0])]).unsqueeze(0)
        td = env.step(td)["next"]
        targets.append(torch.cat([target, torch.tensor([1.0])]))
        reached.append(td["observation"][0, :7].clone())
    env.close()
    return scene, start, torch.stack(targets), torch.stack(reached)


def test_the_scene_carries_the_observed_arm_joints(ramp_episode):
    scene, start, _, _ = ramp_episode
    torch.testing.assert_close(scene["arm_joints"], start)  # the state observation starts with qpos


def test_a_gain_of_0_4_follows_the_simulated_arm_and_reaching_every_target_does_not(ramp_episode):
    scene, _, targets, reached = ramp_episode
    errors = {}
    for gain in (0.4, 1.0):
        adapter = scene_graph_for("StackCube-v1")
        graph = adapter(scene)
        predicted = adapter.scorer(dynamics={"tracking_gain": gain}).tracked_joints(
            graph, targets.to(graph.objects["position"].dtype)
        )
        errors[gain] = (predicted[:, :7] - reached.to(predicted)).norm(dim=-1)
    # benchmarks/joint_tracking.py: 2.6 mrad mean with the model, 32 without (~1.5 steps behind)
    assert errors[0.4].mean() < 0.004
    assert errors[1.0].mean() > 0.015
    assert errors[0.4][:25].max() < 0.4 * errors[1.0][:25].max()  # during the ramp, where the lag is
