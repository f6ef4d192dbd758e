"""Compare evaluation runs episode by episode: successes, depth reached, and paired sign tests.

Each argument is a run file of ``recipes/evaluate.py`` (``<out_dir>/<variant>.json``, or
``<variant>_b<budget>.json``) or an ``out_dir`` (of ``evaluate.py`` or ``merge_results.py``) holding one run
file. Per run: successes (at any step and at the end), how many episodes ended their best step
within 9 cm and 5 cm of the target (``best_terminal_error``), and the seeds that succeeded. Per pair
of runs, over their common seeds: the episodes only one of them solved, and the exact two-sided
sign test on those.

    .venv/bin/python recipes/compare_runs.py results/PegInsertionSide-v1/{dp_eta1,mctd_b16_approach}_2026-12-17
    .venv/bin/python recipes/compare_runs.py results/PickCube-v1/tuning/<run>/best_of_n.json results/PickCube-v1/tuning/<run>/random_of_n.json
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def _episodes(path: Path) -> dict[int, dict]:
    if path.is_file():
        runs = [path]
    else:
        runs = [p for p in sorted(path.glob("*.json")) if p.name != "summary.json"]
        if len(runs) != 1:
            raise SystemExit(
                f"{path} must hold exactly one run file (<variant>.json), found {len(runs)}: name the file instead"
            )
    data = json.loads(runs[0].read_text())
    if not isinstance(data, dict) or "episodes" not in data:
        raise SystemExit(f"{runs[0]} is not a run file of recipes/evaluate.py (no 'episodes')")
    return {e["seed"]: e for e in data["episodes"]}


def sign_test(only_a: int, only_b: int) -> float:
    """Exact two-sided sign test p-value of ``only_a`` against ``only_b`` discordant pairs."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1)) / 2**n)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", type=Path, help="run files, or out_dirs of one run each")
    args = parser.parse_args()
    runs = {str(d): _episodes(d) for d in args.dirs}
    print("| run | N | success | at the end | best error <= 9 cm | best error <= 5 cm | successful seeds |")
    print("|---|---|---|---|---|---|---|")
    for name, episodes in runs.items():
        eps = list(episodes.values())
        best = [e.get("best_terminal_error") for e in eps]  # absent in runs older than the metric

        def within(radius: float) -> str:
            return "-" if None in best else str(sum(b <= radius for b in best))

        print(f"| {name} | {len(eps)} | {sum(e['success_any'] for e in eps)} | {sum(e['success_end'] for e in eps)} "
              f"| {within(0.09)} | {within(0.05)} "
              f"| {' '.join(str(e['seed']) for e in eps if e['success_any'])} |")
    names = list(runs)
    if len(names) > 1:
        print("\n| run A | run B | common seeds | A alone | B alone | sign test p |")
        print("|---|---|---|---|---|---|")
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            seeds = runs[a].keys() & runs[b].keys()
            only_a = sum(runs[a][s]["success_any"] and not runs[b][s]["success_any"] for s in seeds)
            only_b = sum(runs[b][s]["success_any"] and not runs[a][s]["success_any"] for s in seeds)
            print(f"| {a} | {b} | {len(seeds)} | {only_a} | {only_b} | {sign_test(only_a, only_b):.3f} |")


if __name__ == "__main__":
    main()
