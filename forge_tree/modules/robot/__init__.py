"""The robot model: Panda kinematics (pytorch-kinematics), rotations, action frames."""

from forge_tree.modules.robot.action_frames import ACTION_FRAMES, action_reference
from forge_tree.modules.robot.kinematics import ArmGeometry, PandaKinematics, panda_urdf_path
from forge_tree.modules.robot.rotations import quaternion_multiply, quaternion_to_matrix

__all__ = [
    "ACTION_FRAMES",
    "ArmGeometry",
    "PandaKinematics",
    "action_reference",
    "panda_urdf_path",
    "quaternion_multiply",
    "quaternion_to_matrix",
]
