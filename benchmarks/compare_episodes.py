"""Are two evaluations the same episode for episode? A table of per-episode differences.

Each argument is a run file of ``recipes/evaluate.py`` (``<variant>[_b<budget>].json``) or an
``out_dir`` of it: two directories are compared run by run (the run files both hold, by name). Per
run it counts the episodes (paired by seed) whose records agree on every compared field (by default
``success_any``, ``success_end``, ``first_success_step``, ``steps``, ``terminal_error`` and ``nfe``,
compared exactly), then lists every difference. It exits non-zero when any episode differs, so a
refactoring can be checked to change no outcome:

    .venv/bin/python benchmarks/compare_episodes.py /tmp/before/demo_results results/demo
    .venv/bin/python benchmarks/compare_episodes.py /tmp/before/peg/mctd_b16.json /tmp/after/peg/mctd_b16.json
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

FIELDS = ("success_any", "success_end", "first_success_step", "steps", "terminal_error", "nfe")


def run_files(path: Path) -> dict[str, Path]:
    """``{run name: file}`` of a run file or of an ``out_dir``."""
    if path.is_file():
        return {path.stem: path}
    return {p.stem: p for p in sorted(path.glob("*.json")) if p.name != "summary.json"}


def episodes(path: Path) -> dict:
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or "episodes" not in data:
        raise SystemExit(f"{path} is not a run file of recipes/evaluate.py (no 'episodes')")
    return {e["seed"]: e for e in data["episodes"]}


def compare(a: dict, b: dict, fields: tuple[str, ...]) -> tuple[int, list[tuple]]:
    """The episodes of ``a`` and ``b`` that agree on ``fields``, and every difference ``(seed, field, a, b)``."""
    differences, same = [], 0
    for seed in sorted(a.keys() | b.keys(), key=str):
        if seed not in a or seed not in b:
            differences.append((seed, "(episode)", "present" if seed in a else "absent",
                                "present" if seed in b else "absent"))
            continue
        diff = [(seed, f, a[seed].get(f), b[seed].get(f)) for f in fields if not _same(a[seed].get(f), b[seed].get(f))]
        differences += diff
        same += not diff
    return same, differences


def _same(a, b) -> bool:
    """Equal, NaN included (a metric a task does not report is NaN in both)."""
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("a", type=Path, help="a run file or out_dir")
    parser.add_argument("b", type=Path, help="a run file or out_dir")
    parser.add_argument("--fields", nargs="+", default=list(FIELDS), help="episode record fields to compare")
    args = parser.parse_args()
    runs_a, runs_b = run_files(args.a), run_files(args.b)
    if args.a.is_file() and args.b.is_file():
        pairs = [(f"{args.a.stem} / {args.b.stem}", args.a, args.b)]
    else:
        names = sorted(runs_a.keys() & runs_b.keys())
        if not names:
            raise SystemExit(f"{args.a} and {args.b} hold no run of the same name")
        pairs = [(name, runs_a[name], runs_b[name]) for name in names]
        for name in sorted(runs_a.keys() ^ runs_b.keys()):
            print(f"(only in {'A' if name in runs_a else 'B'}: {name})")
    print(f"| run | episodes | identical ({', '.join(args.fields)}) |")
    print("|---|---|---|")
    listed = []
    for name, path_a, path_b in pairs:
        a, b = episodes(path_a), episodes(path_b)
        same, differences = compare(a, b, tuple(args.fields))
        print(f"| {name} | {len(a.keys() | b.keys())} | {same} |")
        listed += [(name, *d) for d in differences]
    if listed:
        print("\n| run | seed | field | A | B |")
        print("|---|---|---|---|---|")
        for row in listed:
            print("| " + " | ".join(str(v) for v in row) + " |")
    else:
        print("\nevery episode identical")
    sys.exit(1 if listed else 0)


if __name__ == "__main__":
    main()
