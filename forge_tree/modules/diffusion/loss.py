"""Diffusion Forcing loss: per-token noise levels, with stage and end-of-trajectory anchoring."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from forge_tree.modules.diffusion.transformer import DiffusionHead, DiffusionHeadModule
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.diffusion.schedules import CosineSchedule

__all__ = ["DiffusionForcingLoss", "TIMESTEP_MODES"]

TimestepMode = Literal["stage", "random_all", "full_sequence", "mixed"]
TIMESTEP_MODES: tuple[str, ...] = ("stage", "random_all", "full_sequence", "mixed")


class _Denormalizer(Protocol):
    def denormalize(self, z: torch.Tensor) -> torch.Tensor: ...


class DiffusionForcingLoss(LossModule):
    """Diffusion Forcing loss for a :class:`~forge_tree.modules.diffusion.transformer.DiffusionHead`.

    Each window gets a per-token level vector ``t [B, L]``, its tokens are noised to those levels
    and the head predicts the noise. The clean-token estimate ``x0_hat`` (from the predicted noise)
    is then anchored geometrically: ``pos3`` is the TCP position from forward kinematics of the
    de-normalized ``x0_hat``. The returned terms are **already weighted** by their coefficients; the
    training loss is their sum:

    - ``loss_noise = noise_coef * mean ||eps_hat - eps||^2`` over noised (``t > 0``), valid
      tokens, averaged over the token's features;
    - ``loss_eot = eot_coef * mean_b ||pos3(x0_hat[last valid]) - final_goal||^2``;
    - ``loss_stage = stage_coef * mean_b sum_{valid stage ends i} ||pos3(x0_hat[i]) - stage_goal[i]||^2``;
    - ``loss_traj = traj_coef * mean (x0_hat - x0)^2`` over valid tokens and features;
    - ``loss_smooth = smooth_coef * mean ||x0_hat[i+1] - 2 x0_hat[i] + x0_hat[i-1]||^2`` over
      triples of valid tokens.

    Padding (``valid == False``) is excluded from every term and its values never reach the head
    (they are zeroed and masked out of attention), so changing them changes no loss. For the
    geometric and trajectory terms ``x0_hat`` is clamped to ``+-clip_x0`` (tokens are clipped to
    3 sigma): near ``t = T`` the estimate is ``1 / sqrt(abar_T) ~ 1e4`` times the noise error and
    would otherwise swamp the noise term. Clean tokens (``t = 0``) have ``x0_hat == x0`` exactly
    and contribute no gradient.

    Timestep modes (``timestep_mode``), levels ``t`` on padding are always 0:

    - ``"stage"`` (the paper): 1 or 2 stages present in the window (uniformly chosen) share one
      level ``t_j ~ U[stage_levels[0], stage_levels[1]]`` (default ``[400, 900]``); all other
      tokens are clean.
    - ``"random_all"`` (the Diffusion Forcing repo): an independent level ``U[1, T]`` per token.
    - ``"full_sequence"`` (the Diffusion Policy baseline): one level ``U[1, T]`` for the whole
      window; only the noise term is used (the others are returned as zeros).
    - ``"mixed"``: like ``"stage"``, but with probability ``mixed_low_prob`` (default 0.5) the level
      is ``U[1, stage_levels[0] - 1]`` and otherwise ``U[stage_levels[0], T]``, so training
      covers every level the sampler denoises through at test time.

    Args:
        head (DiffusionHead or DiffusionHeadModule): the eps-predictor.

    Keyword Args:
        action_normalizer: object with ``denormalize(z)`` turning normalized tokens into joint
            targets (:class:`forge_tree.modules.diffusion.normalizer.Normalizer`). Required when ``eot_coef`` or
            ``stage_coef`` is non-zero.
        kinematics (PandaKinematics, optional): FK for ``pos3``. Defaults to ``PandaKinematics()``.
        schedule (CosineSchedule, optional): noise schedule. Defaults to ``CosineSchedule()``.
        timestep_mode (str, optional): one of :data:`TIMESTEP_MODES`. Defaults to ``"stage"``.
        stage_levels (tuple of int, optional): level range of noised stages. Defaults to
            ``(400, 900)``.
        mixed_low_prob (float, optional): see ``"mixed"``. Defaults to ``0.5``.
        noisy_future (bool, optional): in ``"stage"`` and ``"mixed"``, the tokens after the noised
            stages get one level in ``[level, T]`` per window instead of staying clean, as at test
            time, where the plan past the segment being denoised is still noisy (warm-started or at
            ``T``). Defaults to ``False`` (the paper's clean context).
        smooth_gripper (bool, optional): include the gripper token (the last dimension) in the
            smoothness term, whose command is a +-1 step. Defaults to ``True`` (every dimension, as
            in the paper).
        noise_coef, eot_coef, stage_coef, traj_coef, smooth_coef (float, optional): term weights.
            Default to ``1, 5, 3, 1, 0.1``.
        clip_x0 (float, optional): clamp of ``x0_hat`` for the geometric terms; ``None`` disables
            it. Defaults to ``3.0``.
        context_encoder (TensorDictModuleBase, optional): applied when the batch has no
            ``context`` entry (e.g. a :class:`~forge_tree.modules.diffusion.encoders.ContextEncoderModule`).
        generator (torch.Generator, optional): source of levels and noise, for reproducible
            training. Defaults to the global generator.
        validate (bool, optional): check inputs for NaN/inf (one host sync per call). Defaults
            to ``True``.
        relative_actions (bool, optional): tokens are relative to the batch's
            ``action_reference`` (see :class:`~forge_tree.data.windows.WindowDataset`), which FK
            adds back before the geometric terms. Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from forge_tree.modules.diffusion.transformer import DiffusionHead
        >>> from forge_tree.modules.diffusion.loss import DiffusionForcingLoss
        >>> class Identity:
        ...     def denormalize(self, z):
        ...         return z
        >>> head = DiffusionHead(context_dim=4, horizon=16, width=32, depth=1, num_heads=2)
        >>> loss_fn = DiffusionForcingLoss(head, action_normalizer=Identity())
        >>> B, L = 2, 16
        >>> td = TensorDict(
        ...     action=torch.randn(B, L, 8).clamp(-3, 3),
        ...     context=torch.randn(B, 4),
        ...     stage_id=torch.arange(L).div(8, rounding_mode="floor").expand(B, L),
        ...     stage_end=(torch.arange(L) % 8 == 7).expand(B, L),
        ...     stage_goal=torch.zeros(B, L, 3),
        ...     final_goal=torch.zeros(B, 3),
        ...     valid=torch.ones(B, L, dtype=torch.bool),
        ...     batch_size=[B],
        ... )
        >>> losses = loss_fn(td)
        >>> sorted(losses.keys())
        ['loss_eot', 'loss_noise', 'loss_smooth', 'loss_stage', 'loss_traj']
        >>> sum(losses.values()).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action (NestedKey): clean normalized tokens ``[B, L, D]``. Defaults to ``"action"``.
            context (NestedKey): context ``[B, d_c]``. Defaults to ``"context"``.
            timestep (NestedKey): optional precomputed levels ``[B, L]``; sampled per
                ``timestep_mode`` when absent. Defaults to ``"timestep"``.
            stage_id (NestedKey): stage index per token. Defaults to ``"stage_id"``.
            stage_end (NestedKey): True on a stage's last token. Defaults to ``"stage_end"``.
            stage_goal (NestedKey): TCP position at the token's stage end. Defaults to
                ``"stage_goal"``.
            final_goal (NestedKey): TCP position at the window's last valid token. Defaults to
                ``"final_goal"``.
            valid (NestedKey): False on padding. Defaults to ``"valid"``.
            action_reference (NestedKey): joint positions ``[B, D]`` that relative tokens are
                relative to (read only with ``relative_actions=True``). Defaults to
                ``"action_reference"``.
        """

        action: NestedKey = "action"
        context: NestedKey = "context"
        timestep: NestedKey = "timestep"
        stage_id: NestedKey = "stage_id"
        stage_end: NestedKey = "stage_end"
        stage_goal: NestedKey = "stage_goal"
        final_goal: NestedKey = "final_goal"
        valid: NestedKey = "valid"
        action_reference: NestedKey = "action_reference"

    default_keys = _AcceptedKeys

    head: DiffusionHead

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def __init__(
        self,
        head: DiffusionHead | DiffusionHeadModule,
        *,
        action_normalizer: _Denormalizer | None = None,
        kinematics: PandaKinematics | None = None,
        schedule: CosineSchedule | None = None,
        timestep_mode: TimestepMode = "stage",
        stage_levels: tuple[int, int] = (400, 900),
        mixed_low_prob: float = 0.5,
        noisy_future: bool = False,
        smooth_gripper: bool = True,
        noise_coef: float = 1.0,
        eot_coef: float = 5.0,
        stage_coef: float = 3.0,
        traj_coef: float = 1.0,
        smooth_coef: float = 0.1,
        clip_x0: float | None = 3.0,
        context_encoder: TensorDictModuleBase | None = None,
        generator: torch.Generator | None = None,
        validate: bool = True,
        relative_actions: bool = False,
    ) -> None:
        super().__init__()
        if timestep_mode not in TIMESTEP_MODES:
            raise ValueError(
                f"timestep_mode must be one of {TIMESTEP_MODES}, got {timestep_mode!r}."
            )
        self.head = head.head if isinstance(head, DiffusionHeadModule) else head
        self.schedule = schedule if schedule is not None else CosineSchedule()
        lo, hi = (int(v) for v in stage_levels)
        if not 1 <= lo <= hi <= self.schedule.num_timesteps:
            raise ValueError(
                f"stage_levels must satisfy 1 <= low <= high <= {self.schedule.num_timesteps}, "
                f"got {stage_levels}."
            )
        self.stage_levels = (lo, hi)
        self.timestep_mode = timestep_mode
        self.mixed_low_prob = float(mixed_low_prob)
        self.noisy_future = bool(noisy_future)
        self.smooth_gripper = bool(smooth_gripper)
        self.coefs = {
            "noise": float(noise_coef),
            "eot": float(eot_coef),
            "stage": float(stage_coef),
            "traj": float(traj_coef),
            "smooth": float(smooth_coef),
        }
        self._geometric = timestep_mode != "full_sequence" and (eot_coef != 0 or stage_coef != 0)
        if self._geometric and action_normalizer is None:
            raise ValueError(
                "action_normalizer is required for the eot and stage terms (FK needs joint angles)."
            )
        self.action_normalizer = action_normalizer
        if self._geometric:
            self.kinematics = kinematics if kinematics is not None else PandaKinematics()
        else:
            self.kinematics = kinematics
        self.clip_x0 = clip_x0
        self.context_encoder = context_encoder
        self.generator = generator
        self.validate = validate
        self.relative_actions = bool(relative_actions)

    @property
    def out_keys(self) -> list[NestedKey]:
        return ["loss_noise", "loss_eot", "loss_stage", "loss_traj", "loss_smooth"]

    @out_keys.setter
    def out_keys(self, value) -> None:
        raise AttributeError("DiffusionForcingLoss's out_keys are fixed.")

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        in_keys = [keys.action, keys.valid, keys.stage_id]
        if self._geometric:
            in_keys += [keys.stage_end, keys.stage_goal, keys.final_goal]
            if self.relative_actions:
                in_keys.append(keys.action_reference)
        if self.context_encoder is not None:
            in_keys += list(self.context_encoder.in_keys)
        else:
            in_keys.append(keys.context)
        return in_keys

    # -- sampling -------------------------------------------------------------------------------
    def _rand(self, *shape: int, device: torch.device) -> torch.Tensor:
        gen = self.generator
        gen_device = gen.device if gen is not None else device
        return torch.rand(shape, generator=gen, device=gen_device).to(device)

    def _randint(
        self, low: int, high: int, shape: tuple[int, ...], device: torch.device
    ) -> torch.Tensor:
        """Integers in ``[low, high]`` (inclusive)."""
        u = self._rand(*shape, device=device)
        return (low + (u * (high - low + 1)).floor().long()).clamp_max(high)

    def sample_noise(self, like: torch.Tensor) -> torch.Tensor:
        """Standard normal noise shaped like ``like`` from :attr:`generator`."""
        gen = self.generator
        gen_device = gen.device if gen is not None else like.device
        noise = torch.randn(like.shape, generator=gen, device=gen_device, dtype=torch.float32)
        return noise.to(device=like.device, dtype=like.dtype)

    def sample_timesteps(self, stage_id: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Per-token levels ``[B, L]`` (int64) for :attr:`timestep_mode`; 0 on padding."""
        batch, length = valid.shape
        device = valid.device
        T = self.schedule.num_timesteps
        mode = self.timestep_mode
        if mode == "random_all":
            t = self._randint(1, T, (batch, length), device)
        elif mode == "full_sequence":
            t = self._randint(1, T, (batch, 1), device).expand(batch, length)
        else:
            lo, hi = self.stage_levels
            if mode == "mixed":
                high = self._randint(lo, T, (batch,), device)
                low = self._randint(1, max(lo - 1, 1), (batch,), device)
                level = torch.where(
                    self._rand(batch, device=device) < self.mixed_low_prob, low, high
                )
            else:
                level = self._randint(lo, hi, (batch,), device)
            noised = self._noised_stages(stage_id, valid)
            if self.noisy_future:
                noised = self._consecutive(noised, stage_id, valid)
            t = torch.where(noised, level[:, None], 0)
            if self.noisy_future:
                t = torch.where(self._after_last(noised), self._future_levels(level), t)
        return torch.where(valid, t, 0)

    @staticmethod
    def _consecutive(noised: torch.Tensor, stage_id: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """The chosen stages moved together: the first chosen one and, if two were chosen, the next."""
        big = torch.iinfo(stage_id.dtype).max
        first = torch.where(noised, stage_id, big).min(dim=1).values
        last = torch.where(noised, stage_id, -1).max(dim=1).values
        count = 1 + (last > first).long()
        sid = stage_id - first[:, None]
        return (sid >= 0) & (sid < count[:, None]) & valid

    @staticmethod
    def _after_last(mask: torch.Tensor) -> torch.Tensor:
        """True on the tokens after each row's last True token of ``mask [B, L]``."""
        length = mask.shape[1]
        index = torch.arange(length, device=mask.device)
        last = torch.where(mask, index, -1).max(dim=1).values
        return (index[None, :] > last[:, None]) & (last[:, None] >= 0)

    def _future_levels(self, level: torch.Tensor) -> torch.Tensor:
        """One level per window in ``[level, T]``: the plan after the denoised segment is noisier."""
        T = self.schedule.num_timesteps
        u = self._rand(level.shape[0], device=level.device)
        return (level + (u * (T - level + 1)).floor().long()).clamp_max(T)[:, None]

    def _noised_stages(self, stage_id: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Token mask of 1 or 2 uniformly chosen stages among those present (valid) in each window."""
        batch, _ = stage_id.shape
        device = stage_id.device
        sid = torch.where(valid, stage_id, 0)
        num = int(sid.max()) + 1
        present = torch.zeros(batch, num, dtype=torch.bool, device=device)
        present.scatter_(1, sid, valid)
        scores = torch.where(present, self._rand(batch, num, device=device), -1.0)
        rank = scores.argsort(dim=1, descending=True).argsort(dim=1)
        count = 1 + (self._rand(batch, device=device) < 0.5).long()
        count = torch.minimum(count, present.sum(1).clamp_min(1))
        chosen = present & (rank < count[:, None])
        return chosen.gather(1, sid) & valid

    # -- loss -----------------------------------------------------------------------------------
    def _check_finite(self, name: NestedKey, value: torch.Tensor) -> None:
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"non-finite values (NaN or inf) in the batch entry {name!r}.")

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Samples levels (unless the batch has ``timestep``) and noise, and returns the terms."""
        keys = self.tensor_keys
        valid = tensordict.get(keys.valid)
        timestep = tensordict.get(keys.timestep, None)
        if timestep is None:
            timestep = self.sample_timesteps(tensordict.get(keys.stage_id), valid)
        noise = self.sample_noise(tensordict.get(keys.action))
        return self.loss_terms(tensordict, timestep, noise)

    def loss_terms(
        self, tensordict: TensorDictBase, timestep: torch.Tensor, noise: torch.Tensor
    ) -> TensorDict:
        """The weighted loss terms for given levels ``[B, L]`` and noise ``[B, L, D]``."""
        keys = self.tensor_keys
        valid = tensordict.get(keys.valid).bool()
        vmask = valid.unsqueeze(-1)
        x0 = torch.where(vmask, tensordict.get(keys.action), 0.0)
        noise = torch.where(vmask, noise, 0.0)
        timestep = torch.where(valid, timestep, 0)
        context = self._context(tensordict)
        if self.validate:
            self._check_finite(keys.action, x0)
            self._check_finite(keys.context, context)
        x_t = self.schedule.q_sample(x0, timestep, noise)
        stage_id = tensordict.get(keys.stage_id) if self.head.stage_embedding is not None else None
        eps = self.head(x_t, timestep, context, stage_id, valid=valid)

        zero = eps.new_zeros(()).float()
        noised = valid & (timestep > 0)
        err = (eps.float() - noise.float()).pow(2).mean(-1)
        loss_noise = (err * noised).sum() / noised.sum().clamp_min(1)
        out = {"loss_noise": self.coefs["noise"] * loss_noise}
        if self.timestep_mode == "full_sequence":
            out.update(loss_eot=zero, loss_stage=zero, loss_traj=zero, loss_smooth=zero)
            return TensorDict(out, batch_size=[])

        x0_hat = self.schedule.predict_x0(x_t.float(), timestep, eps.float(), clip_x0=self.clip_x0)
        x0_hat = torch.where(vmask, x0_hat, 0.0)
        num_valid = valid.sum().clamp_min(1)
        loss_traj = (x0_hat - x0.float()).pow(2).mean(-1).mul(valid).sum() / num_valid
        smoothed = x0_hat if self.smooth_gripper else x0_hat[..., :-1]
        accel = smoothed[:, 2:] - 2 * smoothed[:, 1:-1] + smoothed[:, :-2]
        triples = valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]
        loss_smooth = (accel.pow(2).sum(-1) * triples).sum() / triples.sum().clamp_min(1)
        out.update(
            loss_traj=self.coefs["traj"] * loss_traj,
            loss_smooth=self.coefs["smooth"] * loss_smooth,
        )
        if self._geometric:
            loss_eot, loss_stage = self._anchor_terms(tensordict, x0_hat, valid)
        else:
            loss_eot, loss_stage = zero, zero
        out.update(
            loss_eot=self.coefs["eot"] * loss_eot, loss_stage=self.coefs["stage"] * loss_stage
        )
        return TensorDict(out, batch_size=[])

    def _context(self, tensordict: TensorDictBase) -> torch.Tensor:
        key = self.tensor_keys.context
        context = tensordict.get(key, None)
        if context is None:
            if self.context_encoder is None:
                raise KeyError(
                    f"the batch has no {key!r} entry and the loss was built without a context_encoder."
                )
            context = self.context_encoder(tensordict.copy()).get(self.context_encoder.out_keys[0])
        return context

    def _anchor_terms(
        self, tensordict: TensorDictBase, x0_hat: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        keys = self.tensor_keys
        batch, length, _ = x0_hat.shape
        final_goal = tensordict.get(keys.final_goal).float()
        stage_goal = tensordict.get(keys.stage_goal).float()
        ends = tensordict.get(keys.stage_end).bool() & valid
        if self.validate:
            self._check_finite(keys.final_goal, final_goal)
            self._check_finite(keys.stage_goal, stage_goal[ends])
        last = (valid.long() * torch.arange(length, device=valid.device)).argmax(-1)
        rows = torch.arange(batch, device=valid.device)
        # FK only on the tokens that are anchored: the last valid one and the stage ends
        joints = self.action_normalizer.denormalize(torch.cat([x0_hat[rows, last], x0_hat[ends]]))
        if self.relative_actions:
            reference = tensordict.get(keys.action_reference).to(joints)
            count = ends.sum(-1)
            joints = joints + torch.cat([reference, reference.repeat_interleave(count, dim=0)])
        with torch.autocast(device_type=x0_hat.device.type, enabled=False):
            pos3 = self.kinematics.tcp_position(joints.float())
        loss_eot = (pos3[:batch] - final_goal).pow(2).sum(-1).mean()
        loss_stage = (pos3[batch:] - stage_goal[ends]).pow(2).sum(-1).sum() / batch
        return loss_eot, loss_stage
