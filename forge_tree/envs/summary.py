"""A human-readable summary of a demonstration dataset."""
from __future__ import annotations

from collections import Counter
from typing import Sequence

import numpy as np

from forge_tree.data.episode import Episode

__all__ = ["dataset_summary"]


def dataset_summary(episodes: Sequence[Episode]) -> str:
    """Markdown table: episodes, steps, success, and the stage sequence with mean stage lengths."""
    if not episodes:
        return "(no episodes)"
    lengths = np.array([len(e) for e in episodes])
    sequences = Counter(" > ".join(s["name"] for s in e.stages) for e in episodes)
    stage_len: dict[str, list[int]] = {}
    for e in episodes:
        for s in e.stages:
            stage_len.setdefault(s["name"], []).append(s["end"] - s["start"] + 1)
    rows = [
        f"| task | {episodes[0].env_id} |",
        "|---|---|",
        f"| episodes | {len(episodes)} |",
        f"| steps (min / mean / max) | {lengths.min()} / {lengths.mean():.1f} / {lengths.max()} |",
        f"| success at the last step | {np.mean([bool(e.success[-1]) for e in episodes]):.0%} |",
        f"| action dim / observation dim | {episodes[0].actions.shape[1]} / {episodes[0].observations.shape[1]} |",
    ]
    for name, lens in stage_len.items():
        rows.append(f"| stage `{name}`: count, mean length | {len(lens)}, {np.mean(lens):.1f} |")
    seq, count = sequences.most_common(1)[0]
    rows.append(f"| most common stage sequence ({count}/{len(episodes)}) | {seq} |")
    return "\n".join(rows)
