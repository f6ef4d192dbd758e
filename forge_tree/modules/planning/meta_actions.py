"""Meta-actions of the MCTD planner: which segment to denoise, how fast, how guided, how noisy."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import torch

__all__ = ["MetaAction", "MetaActionBatch", "MetaActionSpace", "next_boundary", "plan_frontier"]


@dataclass(frozen=True)
class MetaAction:
    """One edit of a plan: partially denoise the segment ``[start, start + length)``.

    The paper writes a meta-action as ``a = (k, m, s, w, tau)``; the fields keep that order. A sixth,
    ``to_level``, stops the segment at a noise level instead of 0: the coarse pass of a plan whose
    stage boundaries are read from a clean estimate at that level (see
    :class:`~forge_tree.modules.planning.replanners.StageReplanner`).

    Args:
        start (int): first token of the segment, ``k``.
        length (int): number of tokens of the segment, ``m`` (clipped to the window when applied).
        stride (int): jump ``s`` on the denoising grid; the segment spends about
            ``ceil(level / (s * base_stride))`` network evaluations to reach level 0.
        guidance (float, optional): guidance weight ``w`` on the potential. Defaults to ``0.0``.
        temperature (float, optional): scale ``tau`` of the sampler's stochastic term.
            Defaults to ``1.0``.
        to_level (int, optional): the level the segment's tokens are brought to; tokens already at
            or below it stay. Defaults to ``0`` (clean).

    Examples:
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> a = MetaAction(8, 12, 4, guidance=1.0, temperature=0.5)
        >>> a.end, a.to_level
        (20, 0)
    """

    start: int
    length: int
    stride: int
    guidance: float = 0.0
    temperature: float = 1.0
    to_level: int = 0

    def __post_init__(self) -> None:
        if self.start < 0:
            raise ValueError(f"MetaAction start must be >= 0, got {self.start}.")
        if self.length < 1:
            raise ValueError(f"MetaAction length must be >= 1, got {self.length}.")
        if self.stride < 1:
            raise ValueError(f"MetaAction stride must be >= 1, got {self.stride}.")
        if not math.isfinite(self.guidance):
            raise ValueError(f"MetaAction guidance must be finite, got {self.guidance}.")
        if not (math.isfinite(self.temperature) and self.temperature >= 0):
            raise ValueError(f"MetaAction temperature must be finite and >= 0, got {self.temperature}.")
        if self.to_level < 0:
            raise ValueError(f"MetaAction to_level must be >= 0, got {self.to_level}.")

    @property
    def end(self) -> int:
        """One past the last token of the segment."""
        return self.start + self.length

    def as_dict(self) -> dict[str, float | int]:
        """Plain-number form, as written into decision traces."""
        return {
            "start": self.start,
            "length": self.length,
            "stride": self.stride,
            "guidance": self.guidance,
            "temperature": self.temperature,
            "to_level": self.to_level,
        }


class MetaActionBatch(NamedTuple):
    """Meta-actions of ``B`` candidates as tensors ``[B]``, the form :class:`PartialDenoise` consumes.

    Examples:
        >>> from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionBatch
        >>> batch = MetaActionBatch.from_actions([MetaAction(0, 8, 2), MetaAction(4, 16, 8, 1.0)])
        >>> batch.stride.tolist(), batch.guidance.tolist()
        ([2, 8], [0.0, 1.0])
    """

    start: torch.Tensor
    length: torch.Tensor
    stride: torch.Tensor
    guidance: torch.Tensor
    temperature: torch.Tensor
    to_level: torch.Tensor

    @classmethod
    def from_actions(
        cls,
        actions: Sequence[MetaAction],
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> MetaActionBatch:
        """Stacks meta-actions; integer fields become int64, weights ``dtype``."""
        if len(actions) == 0:
            raise ValueError("MetaActionBatch needs at least one meta-action, got an empty set.")

        def ints(name: str) -> torch.Tensor:
            return torch.tensor([getattr(a, name) for a in actions], dtype=torch.int64, device=device)

        def reals(name: str) -> torch.Tensor:
            return torch.tensor([getattr(a, name) for a in actions], dtype=dtype, device=device)

        return cls(
            ints("start"), ints("length"), ints("stride"), reals("guidance"), reals("temperature"), ints("to_level")
        )

    @property
    def num_candidates(self) -> int:
        return self.start.shape[0]


def plan_frontier(t: torch.Tensor, prefix_len: int) -> int | None:
    """Index of the first token at or after the executed prefix that is still noisy (``t > 0``).

    Returns ``None`` when every token from ``prefix_len`` on is clean.
    """
    noisy = (t[prefix_len:] > 0).nonzero()
    return None if noisy.numel() == 0 else prefix_len + int(noisy[0])


def next_boundary(boundaries: Sequence[int], frontier: int, horizon: int) -> int:
    """First predicted stage boundary at or after ``frontier``; the window's last token if none."""
    ahead = [int(b) for b in boundaries if frontier <= int(b) < horizon]
    return min(ahead) if ahead else horizon - 1


class MetaActionSpace:
    """The finite meta-action grid the planner expands at every node.

    Around the next predicted stage boundary ``b`` (the last token of a stage, ``stage_end``
    convention; the window's last token when no boundary lies ahead) the segment starts are
    ``k = b - j * start_step`` for ``j >= 1`` with ``k >= b - start_window``, i.e. within
    ``start_window`` tokens before ``b``, and never before the plan's frontier (the first noisy
    token after the executed prefix). With ``include_frontier`` the frontier itself is a start too,
    so a child can always advance the clean part of the plan; it is the only start when no other
    fits. Segments are clipped to the window, duplicates removed, and segments without a noisy
    token dropped. Every start is combined with every length, stride, guidance weight and
    temperature of the grid, in that nesting order.

    Keyword Args:
        lengths (Sequence[int], optional): segment lengths ``m``. Defaults to ``(8, 12, 16)``.
        strides (Sequence[int], optional): grid strides ``s``. Defaults to ``(2, 4, 8)``.
        guidance (Sequence[float], optional): guidance weights ``w``. Defaults to ``(0.0, 1.0)``.
        temperatures (Sequence[float], optional): temperatures ``tau``. Defaults to ``(1.0,)``.
        start_window (int, optional): how far before the boundary a segment may start.
            Defaults to ``16``.
        start_step (int, optional): spacing of the starts. Defaults to ``4``.
        include_frontier (bool, optional): also start a segment at the frontier.
            Defaults to ``True``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.meta_actions import MetaActionSpace
        >>> space = MetaActionSpace(lengths=(8,), strides=(4,), guidance=(0.0,))
        >>> t = torch.tensor([0] * 4 + [1000] * 60)
        >>> [a.start for a in space.candidates(t, prefix_len=4, boundaries=[30])]
        [4, 14, 18, 22, 26]
    """

    def __init__(
        self,
        *,
        lengths: Sequence[int] = (8, 12, 16),
        strides: Sequence[int] = (2, 4, 8),
        guidance: Sequence[float] = (0.0, 1.0),
        temperatures: Sequence[float] = (1.0,),
        start_window: int = 16,
        start_step: int = 4,
        include_frontier: bool = True,
    ) -> None:
        for name, grid in (
            ("lengths", lengths),
            ("strides", strides),
            ("guidance", guidance),
            ("temperatures", temperatures),
        ):
            if len(grid) == 0:
                raise ValueError(f"MetaActionSpace {name} is empty; the meta-action set would be empty.")
        if start_window < 0 or start_step < 1:
            raise ValueError(
                "MetaActionSpace needs start_window >= 0 and start_step >= 1, "
                f"got {start_window}, {start_step}."
            )
        self.lengths = tuple(int(m) for m in lengths)
        self.strides = tuple(int(s) for s in strides)
        self.guidance = tuple(float(w) for w in guidance)
        self.temperatures = tuple(float(tau) for tau in temperatures)
        self.start_window = int(start_window)
        self.start_step = int(start_step)
        self.include_frontier = include_frontier
        # validates every grid value once, by building one meta-action of each
        for m in self.lengths:
            MetaAction(0, m, self.strides[0])
        for s in self.strides:
            MetaAction(0, self.lengths[0], s)
        for w in self.guidance:
            for tau in self.temperatures:
                MetaAction(0, self.lengths[0], self.strides[0], w, tau)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(lengths={self.lengths}, strides={self.strides}, "
            f"guidance={self.guidance}, temperatures={self.temperatures}, "
            f"start_window={self.start_window}, start_step={self.start_step}, "
            f"include_frontier={self.include_frontier})"
        )

    def starts(self, frontier: int, boundary: int) -> list[int]:
        """Segment starts for a plan whose first noisy token is ``frontier``."""
        starts = []
        k = boundary - self.start_step
        while k >= boundary - self.start_window and k >= frontier:
            starts.append(k)
            k -= self.start_step
        if self.include_frontier or not starts:
            starts.append(frontier)
        return sorted(set(starts))

    def candidates(
        self,
        t: torch.Tensor,
        *,
        prefix_len: int = 0,
        boundaries: Sequence[int] | torch.Tensor | None = None,
    ) -> list[MetaAction]:
        """Applicable meta-actions for a plan at per-token levels ``t [L]``.

        Args:
            t (torch.Tensor): the plan's levels ``[L]``.

        Keyword Args:
            prefix_len (int, optional): executed prefix length; no segment touches it.
            boundaries (Sequence[int] or torch.Tensor, optional): predicted stage boundaries
                (token indices of stage ends). Defaults to none (the window end).

        Returns:
            the meta-actions, empty when every token after the prefix is clean.
        """
        horizon = t.shape[-1]
        frontier = plan_frontier(t, prefix_len)
        if frontier is None:
            return []
        if isinstance(boundaries, torch.Tensor):
            boundaries = boundaries.flatten().tolist()
        boundary = next_boundary(boundaries or (), frontier, horizon)
        noisy = (t > 0).tolist()
        segments: list[tuple[int, int]] = []
        for k in self.starts(frontier, boundary):
            for m in self.lengths:
                segment = (k, min(k + m, horizon) - k)
                if segment not in segments and any(noisy[k : k + segment[1]]):
                    segments.append(segment)
        return [
            MetaAction(k, m, s, w, tau)
            for k, m in segments
            for s in self.strides
            for w in self.guidance
            for tau in self.temperatures
        ]
