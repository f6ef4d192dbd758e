"""Atomic, code-free training checkpoints: model, EMA, optimizer, scheduler, RNG, stats, config.

A checkpoint is one ``torch.save`` file holding only tensors, numbers, strings, lists and dicts, so
it loads with ``torch.load(..., weights_only=True)`` and never executes code. It is written to a
temporary file in the same directory and moved into place with ``os.replace``: a run killed while
saving leaves the previous checkpoint intact.
"""

from __future__ import annotations

import logging
import os
import pickle
import random
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel

from forge_tree.modules.diffusion.heads import build_head

__all__ = [
    "CHECKPOINT_VERSION",
    "CheckpointFileError",
    "ConfigMismatchError",
    "capture_rng_state",
    "ema_decay",
    "check_config_match",
    "export_inference_checkpoint",
    "latest_checkpoint",
    "load_checkpoint",
    "load_diffusion_head",
    "make_ema",
    "restore_rng_state",
    "save_checkpoint",
]

logger = logging.getLogger(__name__)

CHECKPOINT_VERSION = 1
_PREFIX = "step_"
_SUFFIX = ".pt"


class ConfigMismatchError(ValueError):
    """A checkpoint was loaded into a model built with a different configuration."""


class CheckpointFileError(ValueError):
    """A file is truncated, or is not a forge-tree checkpoint."""


def ema_decay(num_averaged: int, *, decay: float = 0.999, power: float = 0.75) -> float:
    """The EMA's decay after ``num_averaged`` updates: ``min(decay, 1 - (1 + n) ** -power)``.

    The warm-up of diffusers' ``EMAModel`` (``power = 3/4``, as in Diffusion Policy): early on the
    average follows the model closely, so it never carries much of the random initialisation (at a
    fixed 0.999, 13% of it is left after 2000 steps); from about 10 000 steps on it is ``decay``.

    Examples:
        >>> from forge_tree.training.checkpoint import ema_decay
        >>> round(ema_decay(1000), 4), ema_decay(100_000)
        (0.9944, 0.999)
    """
    return min(decay, 1.0 - (1.0 + num_averaged) ** -power)


def make_ema(model: nn.Module, *, decay: float = 0.999, power: float = 0.75) -> AveragedModel:
    """Exponential moving average of ``model``'s parameters and buffers, with :func:`ema_decay`'s warm-up.

    Examples:
        >>> import torch
        >>> from forge_tree.training.checkpoint import make_ema
        >>> model = torch.nn.Linear(2, 2)
        >>> ema = make_ema(model, decay=0.9)
        >>> ema.update_parameters(model)
        >>> torch.equal(ema.module.weight, model.weight)
        True
    """
    if not 0.0 <= decay <= 1.0:
        raise ValueError(f"the EMA decay must lie in [0, 1], got {decay}")

    @torch.no_grad()
    def update(averaged: list[torch.Tensor], current: list[torch.Tensor], num_averaged: torch.Tensor) -> None:
        weight = 1.0 - ema_decay(int(num_averaged), decay=decay, power=power)
        if torch.is_floating_point(averaged[0]) or torch.is_complex(averaged[0]):
            torch._foreach_lerp_(averaged, current, weight)
        else:
            for a, c in zip(averaged, current, strict=True):
                a.copy_(a * (1 - weight) + c * weight)

    return AveragedModel(model, multi_avg_fn=update, use_buffers=True)


def capture_rng_state() -> dict[str, Any]:
    """Torch (CPU and CUDA), NumPy and Python RNG states as tensors and plain numbers."""
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": str(np_name),
            "keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),
            "pos": int(np_pos),
            "has_gauss": int(np_has_gauss),
            "cached_gaussian": float(np_gauss),
        },
        "python": {
            "version": int(py_version),
            "state": torch.tensor(py_state, dtype=torch.int64),
            "gauss_next": py_gauss,
        },
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"].cpu())
    npst = state["numpy"]
    np.random.set_state(
        (
            npst["name"],
            npst["keys"].numpy().astype(np.uint32),
            npst["pos"],
            npst["has_gauss"],
            npst["cached_gaussian"],
        )
    )
    pyst = state["python"]
    random.setstate(
        (pyst["version"], tuple(int(v) for v in pyst["state"].tolist()), pyst["gauss_next"])
    )
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> Path:
    """Writes ``state`` to ``path`` atomically (temporary file, fsync, ``os.replace``).

    ``state`` must hold only tensors, numbers, strings, ``None``, lists, tuples and dicts (what
    ``weights_only=True`` accepts); ``CHECKPOINT_VERSION`` is added under ``"version"``.

    Examples:
        >>> import tempfile, torch
        >>> from forge_tree.training.checkpoint import load_checkpoint, save_checkpoint
        >>> with tempfile.TemporaryDirectory() as d:
        ...     path = save_checkpoint(f"{d}/step_1.pt", {"step": 1, "w": torch.ones(2)})
        ...     load_checkpoint(path)["step"]
        1
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"version": CHECKPOINT_VERSION, **state}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    logger.info("saved checkpoint %s", path)
    return path


def load_checkpoint(
    path: str | os.PathLike, *, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Loads a checkpoint with ``weights_only=True`` (no code runs) and checks its version.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointFileError: a directory, a truncated file, a file that is no ``torch.save`` dict of
            tensors, numbers and strings, or one without forge-tree's ``version``; each names ``path``.
    """
    path = Path(path)
    if path.is_dir():
        latest = latest_checkpoint(path)
        found = f"its newest checkpoint is {latest}" if latest else f"it holds no {_PREFIX}*{_SUFFIX} files"
        raise CheckpointFileError(f"{path} is a directory, not a checkpoint file: {found}")
    if not path.is_file():
        raise FileNotFoundError(f"No checkpoint file at {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        refused = [line.strip() for line in str(err).splitlines() if "global" in line.lower()]
        if refused:  # weights_only refuses classes and functions
            raise CheckpointFileError(
                f"{path} holds Python objects beyond tensors, numbers and strings, which weights_only "
                f"loading refuses (no forge-tree checkpoint does): {refused[0]}"
            ) from err
        raise _unreadable(path, err) from err
    except (EOFError, KeyError, ValueError) as err:
        raise _unreadable(path, err) from err
    except RuntimeError as err:
        if "PytorchStreamReader" in str(err) or "zip archive" in str(err):
            raise _unreadable(path, err) from err
        raise RuntimeError(f"{path}: {err}") from err
    if not isinstance(ckpt, dict) or "version" not in ckpt:
        what = f"a dict of {sorted(ckpt)[:8]}" if isinstance(ckpt, dict) else f"a {type(ckpt).__name__}"
        raise CheckpointFileError(f"{path} is not a forge-tree checkpoint: it holds {what}, with no 'version'")
    version = ckpt.get("version")
    if version != CHECKPOINT_VERSION:
        raise CheckpointFileError(f"{path}: checkpoint version {version!r}, expected {CHECKPOINT_VERSION}.")
    return ckpt


def _unreadable(path: Path, err: BaseException) -> CheckpointFileError:
    detail = str(err).splitlines()[0].split(". ")[0] if str(err) else ""
    return CheckpointFileError(
        f"{path} ({path.stat().st_size} bytes) is truncated or not a torch checkpoint: "
        f"{type(err).__name__}{': ' + detail if detail else ''}"
    )


def checkpoint_path(directory: str | os.PathLike, step: int) -> Path:
    """``directory/step_<step>.pt`` with a zero-padded step, so names sort by step."""
    return Path(directory) / f"{_PREFIX}{step:09d}{_SUFFIX}"


def latest_checkpoint(directory: str | os.PathLike) -> Path | None:
    """The checkpoint with the highest step in ``directory``, or ``None``."""
    directory = Path(directory)
    if not directory.is_dir():
        return None
    found = sorted(
        p for p in directory.glob(f"{_PREFIX}*{_SUFFIX}") if p.stem[len(_PREFIX) :].isdigit()
    )
    return found[-1] if found else None


def check_config_match(
    saved: Mapping[str, Any], current: Mapping[str, Any], *, what: str = "model"
) -> None:
    """Raises :class:`ConfigMismatchError` naming every field where two configs differ.

    Examples:
        >>> from forge_tree.training.checkpoint import check_config_match
        >>> check_config_match({"width": 128, "depth": 4}, {"width": 64, "depth": 4})
        Traceback (most recent call last):
        ...
        forge_tree.training.checkpoint.ConfigMismatchError: checkpoint model config differs in: width (checkpoint 128, requested 64)
    """
    missing = object()
    diffs = [
        f"{k} (checkpoint {saved.get(k, '<absent>')!r}, requested {current.get(k, '<absent>')!r})"
        for k in sorted(set(saved) | set(current))
        if saved.get(k, missing) != current.get(k, missing)
    ]
    if diffs:
        raise ConfigMismatchError(f"checkpoint {what} config differs in: {', '.join(diffs)}")


def load_diffusion_head(
    path: str | os.PathLike,
    *,
    use_ema: bool = True,
    expected_config: Mapping[str, Any] | None = None,
    map_location: str | torch.device = "cpu",
) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuilds the trained head of a checkpoint, in eval mode, and returns it with the checkpoint.

    Args:
        path: a checkpoint written by ``recipes/df_train.py``.

    Keyword Args:
        use_ema: load the EMA weights (what evaluation should use) instead of the raw ones.
        expected_config: if given, the checkpoint's model config must equal it
            (:class:`ConfigMismatchError` names the fields that differ).
        map_location: device for the tensors.

    An inference checkpoint (:func:`export_inference_checkpoint`) holds the EMA weights as its
    ``"model"``. The checkpoint's ``"normalization"`` entry holds the ``Normalizer`` state dicts
    (``Normalizer.from_state_dict``) for ``"action"`` and ``"observation"``.
    """
    ckpt = load_checkpoint(path, map_location=map_location)
    missing = [k for k in ("model_config", "model") if k not in ckpt]
    if missing:
        raise CheckpointFileError(
            f"{path} is a checkpoint but not of a diffusion head (no {', '.join(missing)}); "
            "recipes/df_train.py writes those"
        )
    if expected_config is not None:
        check_config_match(ckpt["model_config"], expected_config)
    head = build_head(ckpt["model_config"])
    if use_ema and "ema" in ckpt:
        prefix = "module."
        state = {k[len(prefix) :]: v for k, v in ckpt["ema"].items() if k.startswith(prefix)}
    else:
        state = ckpt["model"]
    try:
        head.load_state_dict(state)
    except RuntimeError as err:
        raise CheckpointFileError(f"{path}: its weights do not fit the head of its own model_config: {err}") from err
    return head.to(map_location).eval(), ckpt


def export_inference_checkpoint(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    *,
    use_ema: bool = True,
    weights_dtype: torch.dtype | None = None,
) -> Path:
    """Writes a small checkpoint for evaluation: EMA weights (as ``"model"``), model config,
    normalization, encoder description, resolved training config and step. No optimizer or RNG state,
    so it cannot be resumed; about a quarter of the training checkpoint's size.

    ``weights_dtype`` (e.g. ``torch.float16``) stores the floating-point weights in that type, half the
    file at 16 bits; :func:`load_diffusion_head` casts them back to the head's own float32.

    Examples:
        >>> export_inference_checkpoint("runs/x/checkpoints/step_000006000.pt", "head.pt",
        ...                             weights_dtype=torch.float16)  # doctest: +SKIP
    """
    if weights_dtype is not None and not weights_dtype.is_floating_point:
        raise ValueError(f"weights_dtype must be a floating-point dtype, got {weights_dtype}")
    ckpt = load_checkpoint(src)
    if use_ema and "ema" not in ckpt:
        raise CheckpointFileError(f"{src} holds no EMA weights; export its raw weights with use_ema=False")
    if use_ema:
        prefix = "module."
        weights = {k[len(prefix) :]: v for k, v in ckpt["ema"].items() if k.startswith(prefix)}
    else:
        weights = ckpt["model"]
    if weights_dtype is not None:
        weights = {k: v.to(weights_dtype) if v.is_floating_point() else v for k, v in weights.items()}
    keep = ("step", "model_config", "action_frame", "control_mode", "normalization", "encoder", "config")
    state = {k: ckpt[k] for k in keep if k in ckpt}
    state.update(model=weights, weights="ema" if use_ema else "raw", source=str(src))
    return save_checkpoint(dst, state)
