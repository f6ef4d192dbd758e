"""The shard layout of a demonstration directory, kept beside its shards so that no rerun mixes two.

Shard ``i`` of a directory holds the seeds ``[start_seed + i * S, start_seed + (i + 1) * S)`` of one
task, ``S = episodes_per_shard``. A rerun with another ``S`` or ``start_seed`` would redo seeds that
finished shards already hold (duplicates, and a success rate over 100 %); one with another task would
mix tasks. ``manifest.json`` records the layout when a directory is first used; a later run with
other settings is refused.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path

__all__ = ["MANIFEST", "ShardLayout", "ShardLayoutError", "check_shard_layout"]

MANIFEST = "manifest.json"


class ShardLayoutError(ValueError):
    """A demonstration directory was made with other shard settings than the ones requested."""


@dataclass(frozen=True)
class ShardLayout:
    """Which seeds each shard of a demonstration directory holds.

    Examples:
        >>> ShardLayout("PickCube-v1", start_seed=10, episodes_per_shard=4).seeds(2)
        range(18, 22)
    """

    env_id: str
    start_seed: int = 0
    episodes_per_shard: int = 4
    control_mode: str = "pd_joint_pos"

    def seeds(self, index: int) -> range:
        """The seeds of shard ``index``."""
        first = self.start_seed + index * self.episodes_per_shard
        return range(first, first + self.episodes_per_shard)

    def describe(self) -> str:
        return ", ".join(f"{f.name}={getattr(self, f.name)}" for f in fields(self))


def _refusal(out_dir: Path, stored: str, layout: ShardLayout, differs: str) -> ShardLayoutError:
    return ShardLayoutError(
        f"{out_dir} was generated with {stored}; this run asks for {layout.describe()} ({differs}). "
        "Resuming would mix two shard layouts (duplicated seeds, a wrong success rate): rerun with "
        "the stored settings, or write to another out_dir."
    )


def _read_manifest(path: Path) -> ShardLayout:
    try:
        return ShardLayout(**json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError) as err:
        raise ShardLayoutError(f"Unreadable shard manifest {path}: {err}; move it away to rebuild it") from err


def _check_legacy_shards(out_dir: Path, layout: ShardLayout) -> None:
    """Shards written before manifests existed: their task and seeds must fit ``layout``."""
    for js in sorted(out_dir.glob("shard_*.json")):
        meta = json.loads(js.read_text())
        env_id = meta.get("env_info", {}).get("env_id")
        if env_id and env_id != layout.env_id:
            raise _refusal(out_dir, f"env_id={env_id} ({js.name})", layout, "differs in env_id")
        control_mode = meta.get("env_info", {}).get("env_kwargs", {}).get("control_mode", "pd_joint_pos")
        if control_mode != layout.control_mode:
            raise _refusal(out_dir, f"control_mode={control_mode} ({js.name})", layout, "differs in control_mode")
        expected = layout.seeds(int(js.stem.split("_")[1]))
        seeds = sorted(int(e["episode_seed"]) for e in meta.get("episodes", []) if e.get("episode_seed") is not None)
        if any(s not in expected for s in seeds):
            raise _refusal(
                out_dir, f"other shard settings ({js.name} holds seeds {seeds})", layout,
                f"which puts seeds [{expected.start}, {expected.stop}) in that shard",
            )


def _write_manifest(path: Path, layout: ShardLayout) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(asdict(layout), indent=1))
    os.replace(tmp, path)


def check_shard_layout(out_dir: str | os.PathLike, layout: ShardLayout) -> None:
    """Refuses a directory made with another layout; records ``layout`` in a new one.

    A directory without a manifest but with shards (written before manifests existed) is checked shard
    by shard (task, seeds) and then gets one.

    Raises:
        ShardLayoutError: naming the directory, the stored and the requested settings.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:  # doctest: +ELLIPSIS
        ...     check_shard_layout(d, ShardLayout("PickCube-v1", episodes_per_shard=4))
        ...     check_shard_layout(d, ShardLayout("PickCube-v1", episodes_per_shard=2))
        Traceback (most recent call last):
        ...
        forge_tree.envs.demo_manifest.ShardLayoutError: ... (differs in episodes_per_shard). Resuming ...
    """
    out_dir = Path(out_dir)
    path = out_dir / MANIFEST
    if path.is_file():
        stored = _read_manifest(path)
        differs = [f.name for f in fields(layout) if getattr(stored, f.name) != getattr(layout, f.name)]
        if differs:
            raise _refusal(
                out_dir, f"{stored.describe()} (its {MANIFEST})", layout, f"differs in {', '.join(differs)}"
            )
        return
    _check_legacy_shards(out_dir, layout)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_manifest(path, layout)
