"""Merge evaluation runs made apart over seed ranges (machines without a Ray cluster) into one table and plot.

To use several cores, or the machines of a Ray cluster, run one command instead:
``recipes/evaluate.py processes=N`` (``ray_address=`` for a cluster) plays the episodes on N processes
and writes one run. This script is for runs made separately, where no cluster joins the machines.

``recipes/evaluate.py`` writes one ``<run>.json`` per (variant, budget) into its ``out_dir``. Runs of
the same variant and budget split over seed ranges (e.g. ``seed=100000 episodes=50`` on one machine
and ``seed=100050 episodes=50`` on another) are merged here by pooling their episodes; the metrics are
recomputed from the pooled episodes, never averaged from the summaries. Seeds must not repeat, and
the runs must agree on what decides their episodes (task, variant, budget, checkpoint and the
recorded ``options``: policy options, step limits, seeding), except for policy options their
variant does not read (``diffusion_policy_eta`` for any variant but the Diffusion Policy).

    R=results/StackCube-v1/mctd_b16_ranking
    .venv/bin/python recipes/merge_results.py ${R}_2026-12-17 ${R}_seeds100100-100199_2026-12-17 \
        --out ${R}_seeds100000-100199_2026-12-17
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from forge_tree.evaluation.metrics import summarize_episodes
from forge_tree.evaluation.report import plot_success, summary_markdown, write_run

_RUN_KEYS = ("task", "variant", "budget", "checkpoint", "options")  # options: absent before commit 074d07d (2026-12-16)
# policy options that only some variants read: runs of another variant may differ in them
_VARIANT_ONLY_OPTIONS = {"diffusion_policy_eta": {"diffusion_policy"}}


def _identity(summary: dict) -> dict:
    identity = {k: summary.get(k) for k in _RUN_KEYS}
    policy = (identity.get("options") or {}).get("policy")
    if isinstance(policy, dict):
        unread = [k for k, variants in _VARIANT_ONLY_OPTIONS.items() if summary.get("variant") not in variants]
        options = dict(identity["options"])
        options["policy"] = {k: v for k, v in policy.items() if k not in unread}
        identity["options"] = options
    return identity


def _differences(a: object, b: object, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b), key=str):
            out += _differences(a.get(key), b.get(key), f"{prefix}{key}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')}: {a!r} vs {b!r}"]


def _runs(directory: Path) -> list[tuple[str, dict]]:
    if not directory.is_dir():
        raise SystemExit(f"not a directory of evaluation runs: {directory}")
    found = []
    for path in sorted(directory.glob("*.json")):
        if path.name == "summary.json":
            continue
        data = json.loads(path.read_text())
        if not isinstance(data, dict) or "summary" not in data or "episodes" not in data:
            raise SystemExit(f"{path} is not a run file of recipes/evaluate.py (no 'summary' / 'episodes')")
        found.append((path.stem, data))
    if not found:
        raise SystemExit(f"no run files (<variant>.json) in {directory}")
    return found


def merge(directories: list[Path]) -> dict[str, tuple[dict, list[dict]]]:
    """``{run name: (identity of the run, pooled episodes)}`` over ``directories``."""
    merged: dict[str, tuple[dict, list[dict]]] = {}
    for directory in directories:
        for name, data in _runs(directory):
            identity = _identity(data["summary"])
            if name in merged:
                if merged[name][0] != identity:
                    differ = "; ".join(_differences(identity, merged[name][0]))
                    raise SystemExit(f"{directory / name}.json is not the same run as another directory's: {differ}")
                seen = {e["seed"] for e in merged[name][1]}
                repeated = sorted(seen.intersection(e["seed"] for e in data["episodes"]))
                if repeated:
                    raise SystemExit(f"{directory / name}.json repeats seeds {repeated[:5]} of another directory")
                merged[name][1].extend(data["episodes"])
            else:
                merged[name] = (identity, list(data["episodes"]))
    return merged


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", type=Path, help="out_dirs of recipes/evaluate.py runs")
    parser.add_argument("--out", type=Path, required=True, help="where the merged runs, summary.md and plot go")
    args = parser.parse_args()
    rows = []
    for name, (identity, episodes) in merge(args.dirs).items():
        episodes.sort(key=lambda e: e["seed"])
        summary = {**identity, **summarize_episodes(episodes)}
        write_run(args.out, name, summary, episodes)
        rows.append(summary)
    rows.sort(key=lambda r: (r["task"], r["budget"] is not None, r["budget"] or 0, r["variant"]))
    table = summary_markdown(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.md").write_text(table + "\n")
    (args.out / "summary.json").write_text(json.dumps(rows, indent=1))
    plot_success(rows, args.out / "success.png")
    print(table)
    print(f"\nmerged {len(args.dirs)} directories into {args.out}/summary.md, summary.json, success.png")


if __name__ == "__main__":
    main()
