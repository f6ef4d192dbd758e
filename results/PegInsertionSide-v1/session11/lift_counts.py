"""Successes, lifts (max_lift_height > 0.02 m) and paired lift sign tests of evaluation runs.

    .venv/bin/python results/PegInsertionSide-v1/session11/lift_counts.py RUN_DIR [RUN_DIR ...]

Each RUN_DIR holds one variant's JSON (``*.json`` other than summary.json); seeds common to all runs.
"""
import json
import sys
from math import comb
from pathlib import Path


def load(directory):
    (path,) = [p for p in Path(directory).glob("*.json") if p.name != "summary.json"]
    return {e["seed"]: e for e in json.loads(path.read_text())["episodes"]}


def lifted(episode):
    return episode["max_lift_height"] > 0.02


data = {d: load(d) for d in sys.argv[1:]}
seeds = sorted(set.intersection(*(set(d) for d in data.values())))
print(f"{len(seeds)} common seeds, {seeds[0]}-{seeds[-1]}")
print("| run | success | lifted |\n|---|---|---|")
for name, d in data.items():
    print(f"| {name} | {sum(d[s]['success_any'] for s in seeds)} | {sum(lifted(d[s]) for s in seeds)} |")
print("\n| run A | run B | A lifted alone | B lifted alone | sign test p |\n|---|---|---|---|---|")
names = list(data)
for i, x in enumerate(names):
    for y in names[i + 1:]:
        a, b = data[x], data[y]
        ao = sum(lifted(a[s]) and not lifted(b[s]) for s in seeds)
        bo = sum(lifted(b[s]) and not lifted(a[s]) for s in seeds)
        n, k = ao + bo, min(ao, bo)
        p = min(1.0, 2 * sum(comb(n, j) for j in range(k + 1)) / 2**n) if n else 1.0
        print(f"| {x} | {y} | {ao} | {bo} | {p:.3f} |")
