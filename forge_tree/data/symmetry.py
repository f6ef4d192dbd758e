"""The tabletop tasks' yaw symmetry about the robot base, as training-window augmentation.

Turning the Panda's first joint by ``theta`` swings every link about the vertical axis through the
robot's base. Turning the objects on the table about the same axis by the same angle gives a scene
that physics treats exactly like the original one (gravity is vertical; the table is wider than the
reach), so a demonstration turned this way is another valid demonstration: the joints are the same
except the first (``+theta``), every world position and orientation is turned, every relative vector
is turned, velocities of the joints are unchanged, and a TCP displacement in the base frame is turned.

:class:`BaseYawSymmetry` applies that map to a task's flat ``obs_mode="state"`` observation (laid out
by :class:`StateLayout`) and to its actions; :class:`YawAugmentation` is a TorchRL
:class:`~torchrl.envs.Transform` that turns each sampled window by its own random angle, for a replay
buffer of :class:`~forge_tree.data.windows.WindowDataset` windows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from forge_tree.modules.diffusion.normalizer import Normalizer

__all__ = ["BASE_POSITION", "STATE_KEYS", "BaseYawSymmetry", "StateLayout", "YawAugmentation", "turned_normalizers"]

BASE_POSITION: tuple[float, float, float] = (-0.615, 0.0, 0.0)
"""Where ManiSkill's tabletop scenes put the Panda's base (world frame, m)."""

STATE_KEYS: dict[str, tuple[tuple[str, int], ...]] = {
    "StackCube-v1": (
        ("qpos", 9), ("qvel", 9), ("tcp_pose", 7), ("cubeA_pose", 7), ("cubeB_pose", 7),
        ("tcp_to_cubeA_pos", 3), ("tcp_to_cubeB_pos", 3), ("cubeA_to_cubeB_pos", 3),
    ),
    "PickCube-v1": (
        ("qpos", 9), ("qvel", 9), ("is_grasped", 1), ("tcp_pose", 7), ("goal_pos", 3), ("obj_pose", 7),
        ("tcp_to_obj_pos", 3), ("obj_to_goal_pos", 3),
    ),
}
"""The entries of each task's flat state observation, in ManiSkill's order, with their sizes."""


@dataclass(frozen=True)
class StateLayout:
    """Where a flat state observation holds what a yaw about the base moves (start indices).

    Attributes:
        dim: size of the observation.
        joint: the first arm joint's position.
        points: world positions ``[x, y, z]`` (turned about the base).
        vectors: relative vectors ``[x, y, z]`` (turned).
        quaternions: world orientations ``[w, x, y, z]`` (turned).

    Examples:
        >>> layout = StateLayout.from_keys([("qpos", 9), ("qvel", 9), ("tcp_pose", 7), ("tcp_to_goal_pos", 3)])
        >>> layout.points, layout.quaternions, layout.vectors
        ((18,), (21,), (25,))
    """

    dim: int
    joint: int
    points: tuple[int, ...] = ()
    vectors: tuple[int, ...] = ()
    quaternions: tuple[int, ...] = ()

    @classmethod
    def from_keys(cls, keys: Sequence[tuple[str, int]]) -> StateLayout:
        """The layout of ManiSkill's state entries by their names.

        ``qpos`` holds the joints (the first one turns), ``qvel`` and ``is_grasped`` do not change,
        ``*_pose`` is a position and a quaternion, ``*_to_*_pos`` a relative vector and any other
        ``*_pos`` a position. Any other name is refused, so a new entry is never silently left unturned.
        """
        joint, points, vectors, quaternions, at = None, [], [], [], 0
        for name, size in keys:
            if name == "qpos":
                joint = at
            elif name in ("qvel", "is_grasped"):
                pass
            elif name.endswith("_pose") and size == 7:
                points.append(at)
                quaternions.append(at + 3)
            elif name.endswith("_pos") and size == 3:
                (vectors if "_to_" in name else points).append(at)
            else:
                raise ValueError(
                    f"state entry {name!r} (size {size}) has no known behaviour under a yaw about the base; "
                    "name it qpos, qvel, is_grasped, *_pose (7), *_to_*_pos (3) or *_pos (3)"
                )
            at += size
        if joint is None:
            raise ValueError("the state entries hold no qpos: the first arm joint cannot be turned")
        return cls(dim=at, joint=joint, points=tuple(points), vectors=tuple(vectors), quaternions=tuple(quaternions))

    @classmethod
    def for_task(cls, env_id: str) -> StateLayout:
        """The layout of a task of :data:`STATE_KEYS`, or a ValueError naming the tasks it knows."""
        if env_id not in STATE_KEYS:
            raise ValueError(f"no state layout for {env_id!r}; the yaw symmetry knows {sorted(STATE_KEYS)}")
        return cls.from_keys(STATE_KEYS[env_id])


def _turn_xy(xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


class BaseYawSymmetry:
    """Turns states, actions and points by an angle about the robot base's vertical axis.

    Keyword Args:
        layout (StateLayout): where the observation holds what turns.
        control_mode (str): the actions' space: ``"pd_ee_delta_pos"`` (the TCP displacement turns) or
            ``"pd_joint_pos"`` (the first joint target turns, unless ``action_frame="relative"``).
        action_frame (str, optional): ``"absolute"`` or ``"relative"`` joint targets. Defaults to
            ``"absolute"``.
        base_position (sequence of float, optional): the base in the world frame. Defaults to
            :data:`BASE_POSITION`.

    Every method takes ``angle`` broadcastable to the batch shape of its input (its shape without the
    last dimension).

    Examples:
        >>> import math, torch
        >>> from forge_tree.data.symmetry import BaseYawSymmetry, StateLayout
        >>> sym = BaseYawSymmetry(layout=StateLayout.for_task("StackCube-v1"), control_mode="pd_ee_delta_pos")
        >>> sym.point(torch.tensor([0.385, 0.0, 0.02]), torch.tensor(math.pi / 2)).round(decimals=3)
        tensor([-0.6150,  1.0000,  0.0200])
        >>> sym.action(torch.tensor([0.5, 0.0, 0.1, -1.0]), torch.tensor(math.pi / 2)).round(decimals=3)
        tensor([ 0.0000,  0.5000,  0.1000, -1.0000])
    """

    def __init__(
        self,
        *,
        layout: StateLayout,
        control_mode: str,
        action_frame: str = "absolute",
        base_position: Sequence[float] = BASE_POSITION,
    ) -> None:
        if control_mode not in ("pd_ee_delta_pos", "pd_joint_pos"):
            raise ValueError(f"control_mode must be pd_ee_delta_pos or pd_joint_pos, got {control_mode!r}")
        self.layout = layout
        self.control_mode = control_mode
        self.action_frame = action_frame
        self.base_xy = torch.tensor(list(base_position)[:2], dtype=torch.float32)

    def point(self, p: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
        """World positions ``[..., 3]`` turned about the base."""
        angle = torch.as_tensor(angle, dtype=p.dtype)
        base = self.base_xy.to(p)
        xy = _turn_xy(p[..., :2] - base, angle.cos(), angle.sin()) + base
        return torch.cat([xy, p[..., 2:]], dim=-1)

    def quaternion(self, q: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
        """World orientations ``[..., 4]`` (wxyz) turned: ``(cos a/2, 0, 0, sin a/2) * q`` (Hamilton)."""
        angle = torch.as_tensor(angle, dtype=q.dtype)
        c, s = (angle / 2).cos(), (angle / 2).sin()
        w, x, y, z = q.unbind(-1)
        return torch.stack([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w], dim=-1)

    def observation(self, obs: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
        """Flat state observations ``[..., dim]`` of the turned scene."""
        lay = self.layout
        if obs.shape[-1] != lay.dim:
            raise ValueError(f"expected state observations of size {lay.dim}, got shape {tuple(obs.shape)}")
        angle = torch.as_tensor(angle, dtype=obs.dtype).expand(obs.shape[:-1])
        cos, sin = angle.cos(), angle.sin()
        out = obs.clone()
        out[..., lay.joint] = obs[..., lay.joint] + angle
        base = self.base_xy.to(obs)
        for i in lay.points:
            out[..., i:i + 2] = _turn_xy(obs[..., i:i + 2] - base, cos, sin) + base
        for i in lay.vectors:
            out[..., i:i + 2] = _turn_xy(obs[..., i:i + 2], cos, sin)
        for i in lay.quaternions:
            out[..., i:i + 4] = self.quaternion(obs[..., i:i + 4], angle)
        return out

    def action(self, action: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
        """Actions ``[..., D]`` of the turned scene (the gripper command never changes)."""
        angle = torch.as_tensor(angle, dtype=action.dtype)
        out = action.clone()
        if self.control_mode == "pd_ee_delta_pos":
            out[..., :2] = _turn_xy(action[..., :2], angle.cos(), angle.sin())
        elif self.action_frame == "absolute":
            out[..., 0] = action[..., 0] + angle
        return out

    def joint_reference(self, reference: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
        """Joint positions ``[..., D]`` (a relative frame's reference) of the turned arm."""
        out = reference.clone()
        if self.control_mode == "pd_joint_pos":
            out[..., 0] = reference[..., 0] + torch.as_tensor(angle, dtype=reference.dtype)
        return out


class YawAugmentation(Transform):
    """Turns each window of a batch by its own angle, uniform in ``[-max_angle, max_angle]``.

    Meant for the replay buffer of :class:`~forge_tree.data.windows.WindowDataset` (its
    ``replay_buffer(augmentation=...)``): on every sample the normalized ``observation`` and
    ``action`` are read back to raw values, turned by :class:`BaseYawSymmetry` and normalized again;
    ``action_reference``, ``stage_goal`` and ``final_goal`` (raw) are turned too. Angles come from
    torch's global generator, so a seeded sampler stays reproducible.

    Keyword Args:
        symmetry (BaseYawSymmetry): the map.
        max_angle (float): the largest turn (radians), ``> 0``.
        observation_normalizer, action_normalizer (Normalizer): the windows' statistics.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from forge_tree.data.symmetry import BaseYawSymmetry, StateLayout, YawAugmentation
        >>> from forge_tree.modules.diffusion.normalizer import Normalizer
        >>> layout = StateLayout.for_task("StackCube-v1")
        >>> sym = BaseYawSymmetry(layout=layout, control_mode="pd_ee_delta_pos")
        >>> aug = YawAugmentation(symmetry=sym, max_angle=0.25,
        ...     observation_normalizer=Normalizer(torch.zeros(48), torch.ones(48), clip_sigma=None),
        ...     action_normalizer=Normalizer(torch.zeros(4), torch.ones(4), clip_sigma=None))
        >>> batch = TensorDict({"observation": torch.randn(5, 2, 48), "action": torch.randn(5, 16, 4)}, [5])
        >>> aug(batch.clone())["action"][..., 2:].equal(batch["action"][..., 2:])  # height and gripper stay
        True
    """

    def __init__(
        self,
        *,
        symmetry: BaseYawSymmetry,
        max_angle: float,
        observation_normalizer: Normalizer,
        action_normalizer: Normalizer,
    ) -> None:
        if not (max_angle > 0 and math.isfinite(max_angle)):
            raise ValueError(f"max_angle must be a positive number of radians, got {max_angle}")
        super().__init__(in_keys=[], out_keys=[])
        self.symmetry = symmetry
        self.max_angle = float(max_angle)
        self.observation_normalizer = observation_normalizer
        self.action_normalizer = action_normalizer

    def sample_angles(self, batch_size: int, *, device: torch.device | str = "cpu") -> torch.Tensor:
        """``batch_size`` angles, uniform in ``[-max_angle, max_angle]``."""
        return (2 * torch.rand(batch_size, device=device) - 1) * self.max_angle

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size[0]
        angle = self.sample_angles(batch, device=tensordict.device or "cpu")
        sym = self.symmetry
        obs = tensordict["observation"]
        per_obs = angle.reshape(batch, *([1] * (obs.dim() - 2)))
        raw = self.observation_normalizer.denormalize(obs)
        tensordict.set("observation", self.observation_normalizer.normalize(sym.observation(raw, per_obs)))
        act = tensordict["action"]
        raw = self.action_normalizer.denormalize(act)
        per_token = angle.reshape(batch, *([1] * (act.dim() - 2)))
        tensordict.set("action", self.action_normalizer.normalize(sym.action(raw, per_token)))
        if "action_reference" in tensordict.keys():
            tensordict.set("action_reference", sym.joint_reference(tensordict["action_reference"], angle[:, None]))
        for key in ("stage_goal", "final_goal"):
            if key in tensordict.keys():
                value = tensordict[key]
                tensordict.set(key, sym.point(value, angle.reshape(batch, *([1] * (value.dim() - 2)))))
        return tensordict

    _call = forward


def turned_normalizers(
    observations: torch.Tensor,
    actions: torch.Tensor,
    *,
    symmetry: BaseYawSymmetry,
    max_angle: float,
    copies: int = 8,
    clip_sigma: float | None = 3.0,
    seed: int = 0,
) -> tuple[Normalizer, Normalizer]:
    """Action and observation statistics of the data together with ``copies`` turned copies of it.

    A turned window must not be clipped by statistics of the unturned ones: the TCP's orientation, for
    one, barely varies in the demonstrations and varies by the whole turn after it. So the statistics
    of augmented training cover every row turned by ``copies`` angles uniform in ``[-max_angle,
    max_angle]`` (from a generator seeded with ``seed``), besides the row itself.

    Returns:
        ``(action_normalizer, observation_normalizer)``.
    """
    gen = torch.Generator().manual_seed(seed)
    obs_rows, act_rows = [observations.float()], [actions.float()]
    for _ in range(copies):
        a_obs = (2 * torch.rand(observations.shape[0], generator=gen) - 1) * max_angle
        a_act = (2 * torch.rand(actions.shape[0], generator=gen) - 1) * max_angle
        obs_rows.append(symmetry.observation(observations.float(), a_obs))
        act_rows.append(symmetry.action(actions.float(), a_act))
    return (
        Normalizer.from_data(torch.cat(act_rows), clip_sigma=clip_sigma),
        Normalizer.from_data(torch.cat(obs_rows), clip_sigma=clip_sigma),
    )
