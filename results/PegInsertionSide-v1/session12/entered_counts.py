"""Successes, lifts and entries of PegInsertionSide runs, with paired sign tests on entries.

    .venv/bin/python results/PegInsertionSide-v1/session12/entered_counts.py RUN_DIR[,RUN_DIR...] ...

Each argument is one run: one or more directories (comma-separated, e.g. the halves of a run split
by seed range), each holding one variant's JSON. An episode *entered* the hole when its best
distance to the goal pose (the peg with its head at the hole's centre) fell below 7.5 cm: the
hole is as deep as the peg's half length (8.5-12.5 cm), so the head was at least 1 cm past the
box's face. Lifted: ``max_lift_height > 0.02`` m. Seeds common to all runs.
"""
import json
import sys
from math import comb
from pathlib import Path

ENTERED = 0.075


def load(argument):
    episodes = {}
    for directory in argument.split(","):
        (path,) = [p for p in Path(directory).glob("*.json") if p.name != "summary.json"]
        episodes.update({e["seed"]: e for e in json.loads(path.read_text())["episodes"]})
    return episodes


def entered(episode):
    return episode["best_terminal_error"] < ENTERED


def sign_test(a, b, seeds, flag):
    ao = sum(flag(a[s]) and not flag(b[s]) for s in seeds)
    bo = sum(flag(b[s]) and not flag(a[s]) for s in seeds)
    n, k = ao + bo, min(ao, bo)
    return ao, bo, (min(1.0, 2 * sum(comb(n, j) for j in range(k + 1)) / 2**n) if n else 1.0)


data = {arg: load(arg) for arg in sys.argv[1:]}
seeds = sorted(set.intersection(*(set(d) for d in data.values())))
print(f"{len(seeds)} common seeds, {seeds[0]}-{seeds[-1]}")
print("| run | success | lifted | entered |\n|---|---|---|---|")
for name, d in data.items():
    print(f"| {name} | {sum(d[s]['success_any'] for s in seeds)} | "
          f"{sum(d[s]['max_lift_height'] > 0.02 for s in seeds)} | {sum(entered(d[s]) for s in seeds)} |")
print("\n| run A | run B | A entered alone | B entered alone | p | A succeeded alone | B alone | p |")
print("|---|---|---|---|---|---|---|---|")
names = list(data)
for i, x in enumerate(names):
    for y in names[i + 1:]:
        e = sign_test(data[x], data[y], seeds, entered)
        s = sign_test(data[x], data[y], seeds, lambda ep: ep["success_any"])
        print(f"| {x} | {y} | {e[0]} | {e[1]} | {e[2]:.3f} | {s[0]} | {s[1]} | {s[2]:.3f} |")
