"""Stage-annotated windows of demonstrations for Diffusion Forcing, served by a TorchRL replay buffer.

A window starts at step ``s`` of an episode and holds the next ``L`` action tokens, the observation at
``s`` as conditioning, and for every token its stage, whether it ends its stage, and the TCP position at
the end of its stage. Tokens past the episode end hold still with the last gripper command: joint
targets repeat the last one, end-effector displacements (and turns) are zero (as ManiSkill pads them). With
``padding="masked"`` they are padding (``valid`` False: no loss, zeroed at the head's input); with
``padding="hold"`` they are trained like demonstrated tokens (``valid`` True), as ManiSkill's Diffusion
Policy baseline trains them, so the head learns what follows the end of a task and never sees a
padding mask it will not see when it plans.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler

from forge_tree.modules.robot.action_frames import ACTION_FRAMES, action_reference
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.data.episode import Episode, episode_tcp_positions
from forge_tree.data.trajectories import read_trajectories, trajectory_files

__all__ = ["PADDING_MODES", "WindowDataset", "load_or_compute_normalizers"]

PADDING_MODES = ("masked", "hold")

_STATS_FILE = "normalization.pt"


def _fingerprint(files: Sequence[Path]) -> str:
    h = hashlib.sha256()
    for f in files:
        st = f.stat()
        h.update(f"{f.name}:{st.st_size}".encode())
    return h.hexdigest()[:16]


def load_or_compute_normalizers(
    episodes: Sequence[Episode], *, cache_dir: str | os.PathLike | None = None, clip_sigma: float = 3.0
) -> tuple[Normalizer, Normalizer]:
    """Action and observation normalizers, computed once and stored beside the dataset.

    With ``cache_dir`` (a demo directory), the statistics are written there (atomically) together with
    a fingerprint of its trajectory files and reused while those files are unchanged.
    """
    path = fingerprint = None
    if cache_dir is not None and Path(cache_dir).is_dir():
        path = Path(cache_dir) / _STATS_FILE
        fingerprint = _fingerprint(trajectory_files(cache_dir))
        if path.is_file():
            state = torch.load(path, weights_only=True)
            if state.get("fingerprint") == fingerprint:
                return (
                    Normalizer.from_state_dict(state["action"]),
                    Normalizer.from_state_dict(state["observation"]),
                )
    actions = torch.as_tensor(np.concatenate([e.actions for e in episodes]))
    observations = torch.as_tensor(np.concatenate([e.observations for e in episodes]))
    action_norm = Normalizer.from_data(actions, clip_sigma=clip_sigma)
    obs_norm = Normalizer.from_data(observations, clip_sigma=clip_sigma)
    if path is not None:
        tmp = path.with_name(path.name + ".tmp")
        torch.save(
            {"fingerprint": fingerprint, "action": action_norm.state_dict(), "observation": obs_norm.state_dict()},
            tmp,
        )
        os.replace(tmp, path)
    return action_norm, obs_norm


def _episode_windows(
    ep: Episode, tcp: np.ndarray, *, horizon: int, min_valid: int, stride: int, history: int, padding: str
) -> dict[str, np.ndarray]:
    if ep.stage_id is None:
        raise ValueError(
            f"episode {ep.episode_id} of {ep.source or 'the dataset'} has no stage labels; "
            "read it with read_trajectories(..., label_missing=True) to run the stage parser"
        )
    T = len(ep)
    starts = np.arange(0, T - min_valid + 1, stride)
    offs = np.arange(horizon)
    idx = starts[:, None] + offs[None, :]  # [W, L]
    real = idx < T
    idx_c = np.minimum(idx, T - 1)
    stage = ep.stage_id
    is_end = np.concatenate([stage[1:] != stage[:-1], [True]])  # last step of each stage
    end_of_stage = np.zeros(T, dtype=np.int64)  # index of the last step of each step's stage
    last = T - 1
    for t in range(T - 1, -1, -1):
        if is_end[t]:
            last = t
        end_of_stage[t] = last
    final_idx = np.minimum(starts + horizon, T)  # state after the last valid action
    phase = ep.phase if ep.phase is not None else np.zeros(T, dtype=np.int64)
    # the observations a policy has seen when it plans at `start`: the episode's first one repeats
    # before the start (TorchRL's CatFrames pads the same way at a reset)
    past = np.maximum(starts[:, None] + np.arange(1 - history, 1)[None, :], 0)
    observation = ep.observations[past] if history > 1 else ep.observations[starts]
    return {
        "observation": observation,
        "action_reference": (
            action_reference(torch.as_tensor(ep.observations[starts]), ep.actions.shape[-1]).numpy()
            if ep.control_mode == "pd_joint_pos"
            else np.zeros((len(starts), ep.actions.shape[-1]), dtype=np.float32)
        ),
        "action": _held_past_the_end(ep.actions[idx_c], real, ep.control_mode),
        "stage_id": stage[idx_c] - stage[starts][:, None],
        "phase": phase[idx_c],
        "stage_end": is_end[idx_c] & real,
        "stage_goal": tcp[end_of_stage[idx_c] + 1],
        "final_goal": tcp[final_idx],
        "valid": real if padding == "masked" else np.ones_like(real),
    }


def _held_past_the_end(action: np.ndarray, real: np.ndarray, control_mode: str) -> np.ndarray:
    """Tokens ``[W, L, D]`` past the end (``real`` False) repeat the last action; a displacement
    controller holds still with a zero displacement and the last gripper command instead."""
    if control_mode == "pd_joint_pos":
        return action
    still = action.copy()
    still[..., :-1] = 0.0
    return np.where(real[..., None], action, still)


class WindowDataset:
    """All windows of a set of demonstrations, normalized, as one TensorDict.

    Keys of each window (see ``docs/interfaces.md``): ``observation [d_obs]`` (normalized; ``[H, d_obs]``
    with an ``observation_history`` of ``H > 1``, oldest first),
    ``action [L, 8]`` (normalized), ``action_reference [8]`` (raw; what a ``"relative"`` token is
    relative to, see :func:`action_reference`), ``stage_id [L]`` (stage index relative to the window's first
    token), ``phase [L]``, ``stage_end [L]``, ``stage_goal [L, 3]``, ``final_goal [3]``, ``valid [L]``.

    Args:
        episodes: stage-labelled episodes.

    Keyword Args:
        horizon: tokens per window (L).
        min_valid: the fewest real (non-padding) tokens a window may have.
        stride: step between window starts.
        action_normalizer, observation_normalizer: statistics to use (computed from ``episodes`` when
            omitted; relative action statistics come from the window tokens).
        action_frame: ``"absolute"`` (tokens are the recorded joint targets) or ``"relative"``
            (joint targets minus the joint positions at the window's first step, so a plan only
            has to say where to move from where the arm is; the gripper stays absolute).
        observation_history: how many observations, up to the window's first step, each window
            carries (``H``; the episode's first observation repeats before its start).
        padding: what tokens past an episode's end are: ``"masked"`` (``valid`` False, outside the
            loss) or ``"hold"`` (the last action held, trained as real tokens; ``stage_end`` stays on
            the episode's last real token).

    Examples:
        >>> ds = WindowDataset.from_path("data/demos/StackCube-v1", horizon=64)  # doctest: +SKIP
        >>> batch = ds.sample(32, generator=torch.Generator().manual_seed(0))  # doctest: +SKIP
        >>> batch["action"].shape  # doctest: +SKIP
        torch.Size([32, 64, 8])
        >>> rb = ds.replay_buffer(batch_size=32)  # a TorchRL TensorDictReplayBuffer  # doctest: +SKIP
    """

    def __init__(
        self,
        episodes: Sequence[Episode],
        *,
        horizon: int = 64,
        min_valid: int | None = None,
        stride: int = 1,
        action_normalizer: Normalizer | None = None,
        observation_normalizer: Normalizer | None = None,
        action_frame: str = "absolute",
        observation_history: int = 1,
        padding: str = "masked",
    ) -> None:
        if padding not in PADDING_MODES:
            raise ValueError(f"padding must be one of {list(PADDING_MODES)}, got {padding!r}")
        if observation_history < 1:
            raise ValueError(f"observation_history must be >= 1, got {observation_history}")
        if action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame must be one of {list(ACTION_FRAMES)}, got {action_frame!r}")
        if not episodes:
            raise ValueError("WindowDataset needs at least one episode")
        modes = sorted({e.control_mode for e in episodes})
        if len(modes) > 1:
            raise ValueError(f"the episodes drive several control modes {modes}; train on one")
        if action_frame == "relative" and modes[0] != "pd_joint_pos":
            raise ValueError(
                f"action_frame='relative' offsets joint targets by the current joints; these episodes are "
                f"{modes[0]} actions: train them with action_frame='absolute'"
            )
        if horizon < 2:
            raise ValueError(f"horizon must be >= 2, got {horizon}")
        min_valid = max(1, horizon // 4) if min_valid is None else min_valid
        longest = max(len(e) for e in episodes)
        if longest < min_valid:
            raise ValueError(
                f"dataset too short for windows of L={horizon}: the longest episode has {longest} "
                f"steps, a window needs at least min_valid={min_valid} real tokens (episodes must have "
                f">= {min_valid} steps; lower min_valid or horizon)"
            )
        if action_normalizer is None or observation_normalizer is None:
            a, o = load_or_compute_normalizers(episodes)
            action_normalizer = action_normalizer or (a if action_frame == "absolute" else None)
            observation_normalizer = observation_normalizer or o
        parts = [
            _episode_windows(
                e, episode_tcp_positions(e), horizon=horizon, min_valid=min_valid, stride=stride,
                history=observation_history, padding=padding,
            )
            for e in episodes
            if len(e) >= min_valid
        ]
        cat = {k: torch.as_tensor(np.concatenate([p[k] for p in parts])) for k in parts[0]}
        cat["action_reference"] = cat["action_reference"].float()
        if action_frame == "relative":
            cat["action"] = cat["action"].float() - cat["action_reference"].unsqueeze(1)
            if action_normalizer is None:
                action_normalizer = Normalizer.from_data(cat["action"][cat["valid"]])
        self.horizon = horizon
        self.observation_history = observation_history
        self.padding = padding
        self.action_frame = action_frame
        self.action_normalizer = action_normalizer
        self.observation_normalizer = observation_normalizer
        self.env_id = episodes[0].env_id
        self.control_mode = modes[0]
        with torch.no_grad():
            cat["observation"] = observation_normalizer.normalize(cat["observation"].float())
            cat["action"] = action_normalizer.normalize(cat["action"].float())
        for key in ("stage_goal", "final_goal"):
            cat[key] = cat[key].float()
        cat["stage_id"] = cat["stage_id"].long()
        cat["phase"] = cat["phase"].long()
        self.windows = TensorDict(cat, batch_size=[cat["action"].shape[0]])
        self.num_episodes = len(parts)

    @classmethod
    def from_path(
        cls,
        path: str | os.PathLike,
        *,
        horizon: int = 64,
        label_missing: bool = False,
        max_episodes: int | None = None,
        env_id: str | None = None,
        **kwargs,
    ) -> "WindowDataset":
        """Windows of the trajectories at ``path`` with normalization stats stored beside them.

        ``max_episodes`` keeps the episodes of the lowest seeds only (their own statistics, not the
        stored ones), so a smaller dataset is a prefix of a larger one from the same command.
        ``env_id`` refuses files of another task (:class:`~forge_tree.data.trajectories.TaskMismatchError`).
        """
        episodes = read_trajectories(path, label_missing=label_missing, env_id=env_id)
        if not episodes:
            raise ValueError(f"{path} holds no episodes")
        cache_dir = path if Path(path).is_dir() else None
        if max_episodes is not None:
            if max_episodes < 1 or max_episodes > len(episodes):
                raise ValueError(f"max_episodes={max_episodes}, but {path} holds {len(episodes)} episodes")
            episodes = sorted(episodes, key=lambda e: (e.seed is None, e.seed))[:max_episodes]
            cache_dir = None
        a, o = load_or_compute_normalizers(episodes, cache_dir=cache_dir)
        if kwargs.get("action_frame", "absolute") != "absolute":
            a = None  # relative statistics depend on the horizon: computed from the windows
        return cls(episodes, horizon=horizon, action_normalizer=a, observation_normalizer=o, **kwargs)

    def __len__(self) -> int:
        return self.windows.batch_size[0]

    @property
    def observation_dim(self) -> int:
        return int(self.windows["observation"].shape[-1])

    def sample(self, batch_size: int, *, generator: torch.Generator | None = None) -> TensorDict:
        """A batch of windows drawn uniformly with replacement (reproducible with ``generator``)."""
        idx = torch.randint(len(self), (batch_size,), generator=generator)
        return self.windows[idx]

    def replay_buffer(self, *, batch_size: int, device: torch.device | str = "cpu") -> TensorDictReplayBuffer:
        """The windows in a TorchRL :class:`~torchrl.data.TensorDictReplayBuffer` (uniform sampling)."""
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(len(self), device=device),
            sampler=RandomSampler(),
            batch_size=batch_size,
        )
        rb.extend(self.windows)
        return rb
