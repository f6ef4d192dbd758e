"""The end-effector action spaces (pd_ee_delta_pos, pd_ee_delta_pose) against ManiSkill: its own converter and its
own controller."""
import gymnasium as gym
import mani_skill.envs  # noqa: F401
import numpy as np
import pytest
import torch

from forge_tree.envs.control_modes import replay_as_ee_delta
from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.modules.robot.action_spaces import EEDisplacements, EEPoseDisplacements
from forge_tree.modules.robot.kinematics import PandaKinematics


def _env(control_mode):
    return gym.make("StackCube-v1", obs_mode="state", control_mode=control_mode, sim_backend="cpu")


@pytest.mark.parametrize("control_mode", ["pd_ee_delta_pos", "pd_ee_delta_pose"])
def test_the_replay_equals_maniskills_own_conversion(stackcube_episodes, control_mode):
    from mani_skill.trajectory.utils.actions.conversion import from_pd_joint_pos_to_ee

    episode = stackcube_episodes[0]
    joint_actions = episode.actions[:40]

    class Logged(gym.Wrapper):
        def step(self, action):
            self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
            return self.env.step(action)

    ours = Logged(_env(control_mode))
    ours.actions = []
    source = replay_as_ee_delta(ours, list(joint_actions), seed=int(episode.seed))
    ori, theirs = _env("pd_joint_pos"), Logged(_env(control_mode))
    theirs.actions = []
    ori.reset(seed=int(episode.seed))
    theirs.reset(seed=int(episode.seed))
    from_pd_joint_pos_to_ee(control_mode, joint_actions, ori, theirs)
    assert len(ours.actions) == len(theirs.actions) == len(source)
    assert np.abs(np.stack(ours.actions) - np.stack(theirs.actions)).max() < 1e-6
    assert source == sorted(source) and set(source) == set(range(len(joint_actions)))
    for env in (ours, ori, theirs):
        env.close()


@pytest.mark.parametrize("control_mode, dim", [("pd_ee_delta_pos", 4), ("pd_ee_delta_pose", 7)])
def test_a_replayed_demo_is_labelled_and_successful(stackcube_episodes, control_mode, dim):
    from forge_tree.envs.demos import replay_episode

    env = _env(control_mode)
    episode = replay_episode(stackcube_episodes[0], env)
    env.close()
    assert episode is not None and episode.control_mode == control_mode
    assert episode.actions.shape[1] == dim and episode.success.any()
    assert np.abs(episode.actions[:, :3]).max() <= 1.0
    assert np.linalg.norm(episode.actions[:, 3:-1], axis=-1).max(initial=0.0) <= 1.0 + 1e-6
    assert [s["name"] for s in episode.stages] == [s["name"] for s in stackcube_episodes[0].stages]
    assert len(episode.observations) == len(episode) + 1


def _ours_and_aimed(space, action: torch.Tensor):
    """Our joint targets for one ``action`` from a StackCube reset, the ones ManiSkill's controller aims at
    for it, and the joints it started from."""
    env = ManiSkillEnv("StackCube-v1", control_mode=space.control_mode)
    td = env.reset()
    start = td["observation"][0].clone()
    ours = space.joint_targets(action, start)[0]
    td["action"] = action
    env.step(td)
    aimed = env.unwrapped.agent.controller.controllers["arm"]._target_qpos[0].float()
    env.close()
    return ours, aimed, start[:7]


def test_the_ik_of_a_plan_lands_where_maniskills_controller_aims():
    space = EEDisplacements(PandaKinematics())
    ours, aimed, _ = _ours_and_aimed(space, torch.tensor([[0.3, -0.2, -0.25, 1.0]]))
    kinematics = space.kinematics
    assert torch.allclose(kinematics.tcp_position(ours), kinematics.tcp_position(aimed), atol=1e-3)


def test_the_ik_of_a_turning_plan_lands_where_maniskills_pose_controller_aims():
    """A displacement and a turn of the TCP: our joint targets put the TCP where the controller's own IK
    target does, in position and orientation."""
    space = EEPoseDisplacements(PandaKinematics())
    ours, aimed, start = _ours_and_aimed(space, torch.tensor([[0.3, -0.2, -0.25, 0.4, -0.3, 0.6, 1.0]]))
    kinematics = space.kinematics
    assert torch.allclose(kinematics.tcp_position(ours), kinematics.tcp_position(aimed), atol=1e-3)
    ours_r, _ = kinematics.frames(ours[:7], ["panda_hand_tcp"])
    aimed_r, _ = kinematics.frames(aimed, ["panda_hand_tcp"])
    assert (ours_r - aimed_r).abs().max() < 5e-3
    start_r, _ = kinematics.frames(start, ["panda_hand_tcp"])
    assert (aimed_r - start_r).abs().max() > 0.05  # the turn is large enough to tell a kept orientation apart


def test_the_env_takes_the_control_mode_and_names_a_wrong_action():
    env = ManiSkillEnv("StackCube-v1", control_mode="pd_ee_delta_pos")
    assert env.action_spec.shape == (1, 4)
    assert env.action_spec.space.low.tolist() == [[-1.0] * 4]
    td = env.reset()
    td["action"] = torch.zeros(1, 8)
    with pytest.raises(ValueError, match=r"3 TCP displacements \+ 1 gripper\] for pd_ee_delta_pos"):
        env.step(td)
    env.close()
    with pytest.raises(ValueError, match="unsupported control_mode 'pd_ee_pose'"):
        ManiSkillEnv("StackCube-v1", control_mode="pd_ee_pose")


def test_the_replay_steers_the_agent_of_a_task_that_rebuilds_its_scene_on_reset():
    """PegInsertionSide builds a new scene (and agent) on every seeded reset: the replay must read the TCP of
    the new agent, so a slow turn of the base joint replays one ee step per joint target."""
    env = gym.make("PegInsertionSide-v1", obs_mode="state", control_mode="pd_ee_delta_pose", sim_backend="cpu")
    env.reset(seed=3)
    start = env.unwrapped.agent.robot.get_qpos()[0, :7].numpy()
    joint_actions = [np.r_[start + [0.01 * (t + 1), 0, 0, 0, 0, 0, 0], 1.0] for t in range(20)]
    source = replay_as_ee_delta(env, joint_actions, seed=3)
    reached = env.unwrapped.agent.robot.get_qpos()[0, :7].numpy()
    env.close()
    assert source == list(range(20))  # a stale TCP would leave the new targets out of reach: repeated, clipped steps
    assert reached[0] - start[0] > 0.1  # the base turns after the targets (0.2 rad), lagging as PD control does
