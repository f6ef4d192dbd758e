"""An evaluation run's finished episodes on disk, one JSON line each, so a killed run resumes."""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, Mapping

__all__ = ["EpisodeLog"]

log = logging.getLogger(__name__)


class EpisodeLog:
    """Append-only record of a run's finished episodes: ``path`` holds a header line (what decides
    the run's episodes: task, variant, budget, checkpoint, first seed, options), then one episode
    record per line, each flushed to disk as its episode ends (in the order they end: episodes run
    on several processes end out of seed order).

    A killed run restarts with the seeds its log lacks: with the policy reseeded per episode
    (``reseed_policy_each_episode``) an episode depends on its own seed only, so the resumed run's
    records equal an uninterrupted run's. A log written with another header is refused, never mixed
    in; ``notes`` (how the run was run, e.g. on how many processes) are written beside the header and
    not compared. A last line cut short by the kill is dropped (its episode runs again).

    Args:
        path: the log file, ``<out_dir>/<run name>.episodes.jsonl``.
        header: JSON-serializable description of the run.

    Keyword Args:
        notes: JSON-serializable facts recorded with the header that do not decide the episodes.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "mctd_b16.episodes.jsonl"
        >>> run = EpisodeLog(path, {"variant": "mctd", "seed": 100000})
        >>> run.load()
        []
        >>> run.append({"seed": 100000, "success_any": True})
        >>> EpisodeLog(path, {"variant": "mctd", "seed": 100000}, notes={"processes": 2}).load()
        [{'seed': 100000, 'success_any': True}]
        >>> EpisodeLog(path, {"variant": "df", "seed": 100000}).load()  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: ... was written by a run with other options (variant: 'mctd' there, 'df' here)...
    """

    def __init__(
        self, path: str | os.PathLike, header: Mapping[str, Any], *, notes: Mapping[str, Any] | None = None
    ) -> None:
        self.path = Path(path)
        self.header = json.loads(json.dumps(header))  # as it reads back from disk
        self.notes = json.loads(json.dumps(dict(notes or {})))

    def load(self) -> list[dict[str, Any]]:
        """The episodes logged so far (none without a log file).

        Raises:
            ValueError: the log's header differs from this run's, or the file is not a log.
        """
        if not self.path.exists():
            return []
        lines = self.path.read_text().splitlines()
        try:
            header = json.loads(lines[0]) if lines else None
        except json.JSONDecodeError:
            header = None
        if not isinstance(header, dict) or "header" not in header:
            raise ValueError(f"{self.path} is not an episode log (no header line); delete it or pick another out_dir.")
        if header["header"] != self.header:
            raise ValueError(
                f"{self.path} was written by a run with other options ({_differences(header['header'], self.header)}); "
                "delete it to start afresh, or pick another out_dir."
            )
        records = []
        for number, line in enumerate(lines[1:], start=2):
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                if number != len(lines):
                    raise ValueError(f"{self.path}: line {number} is not JSON; the log is damaged.") from None
                log.warning("%s: dropped a last line cut short (its episode runs again)", self.path)
        return records

    def start(self, records: list[Mapping[str, Any]]) -> None:
        """(Re)write the log with the header and ``records`` (atomically), before new episodes append."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w") as f:
            f.write(json.dumps({"header": self.header, **({"notes": self.notes} if self.notes else {})}) + "\n")
            for record in records:
                f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def append(self, record: Mapping[str, Any]) -> None:
        """Adds one finished episode (``frames`` left out), on disk before this returns."""
        if not self.path.exists():
            self.start([])
        with self.path.open("a") as f:
            f.write(json.dumps({k: v for k, v in record.items() if k != "frames"}) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def remove(self) -> None:
        """Deletes the log (the run's results are written)."""
        self.path.unlink(missing_ok=True)


def _differences(there: Any, here: Any, prefix: str = "") -> str:
    if isinstance(there, dict) and isinstance(here, dict):
        keys = sorted(set(there) | set(here))
        parts = [_differences(there.get(k), here.get(k), f"{prefix}{k}.") for k in keys if there.get(k) != here.get(k)]
        return "; ".join(parts)
    return f"{prefix.rstrip('.')}: {there!r} there, {here!r} here"
