"""PPO learning curves at equal frames: the scene graph's shaped reward against ManiSkill's dense and sparse ones.

    .venv/bin/python benchmarks/ppo_learning_curve.py --env-id PickCube-v1 --frames 200000 \
        --plot docs/figures/ppo_pickcube.png

For each reward (``--rewards``) and seed (``--seeds``) this runs ``recipes/ppo.py`` into
``--runs/<env>/<reward>/seed<k>`` (a run that is there already resumes, and a finished one is only
read), one run at a time, then prints the success rate of the training episodes that ended in each
window of ``--window`` frames: per reward the mean over seeds, then one row per seed, and the share
of the dense reward's success (mean of the last window) each reaches. With ``--plot`` it writes
success against frames, the seeds' mean per reward and each seed thin. Extra arguments after ``--``
go to every run (e.g. ``-- num_workers=2``). ``--jobs 2`` runs two at a time (on 2 cores each runs at
about two thirds of its speed alone: compare frames, not minutes).
"""
from __future__ import annotations

import argparse
import csv
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[1]


def read_curve(run_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(frames, success rate, episodes)`` per logged batch of a ``recipes/ppo.py`` run (CSV logger)."""
    def column(name: str) -> dict[int, float]:
        found = sorted(run_dir.glob(f"logs/*/scalars/train/{name}.csv"))
        if not found:
            raise FileNotFoundError(f"{run_dir} has no logs/*/scalars/train/{name}.csv (logger=csv)")
        return {int(r[0]): float(r[1]) for r in csv.reader(open(found[-1])) if r}

    success, episodes = column("success_rate"), column("episodes")
    frames = np.array(sorted(success))
    return frames, np.array([success[f] for f in frames]), np.array([episodes.get(f, 0.0) for f in frames])


def windowed(frames: np.ndarray, success: np.ndarray, episodes: np.ndarray, window: int, total: int) -> list[float]:
    """Episode-weighted success per window ``(k * window, (k + 1) * window]`` up to ``total`` (NaN: none ended)."""
    out = []
    for start in range(0, total, window):
        inside = (frames > start) & (frames <= start + window)
        n = episodes[inside].sum()
        out.append(float((success[inside] * episodes[inside]).sum() / n) if n > 0 else float("nan"))
    return out


def table(curves: dict[str, dict[int, list[float]]], window: int) -> list[str]:
    """Markdown rows: per reward the mean over its seeds per window, then each seed; the last column is the
    mean of the last window as a share of the dense reward's."""
    width = max(len(v) for runs in curves.values() for v in runs.values())
    ends = [f"{(k + 1) * window // 1000}k" for k in range(width)]
    rows = [f"| reward | seeds | {' | '.join(ends)} | last window vs dense |", f"|---|---|{'---|' * len(ends)}---|"]
    means = {reward: np.nanmean(np.array(list(runs.values())), axis=0) for reward, runs in curves.items()}
    dense = means["dense"][-1] if "dense" in means else float("nan")

    def cells(values) -> str:
        return " | ".join(f"{v:.0%}" if np.isfinite(v) else "-" for v in values)

    for reward, runs in curves.items():
        share = means[reward][-1] / dense if np.isfinite(dense) and dense > 0 else float("nan")
        shown = f"{share:.0%}" if np.isfinite(share) else "-"
        rows.append(f"| {reward} | mean of {len(runs)} | {cells(means[reward])} | {shown} |")
        if len(runs) > 1:
            rows += [f"| | seed {seed} | {cells(values)} | |" for seed, values in runs.items()]
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument("--rewards", nargs="+", default=["shaped", "dense", "sparse"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--window", type=int, default=20_000)
    parser.add_argument("--runs", type=Path, default=Path("runs/ppo_curve"))
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time")
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("overrides", nargs="*", help="after --: hydra overrides for every run")
    args = parser.parse_args()
    runs = [(reward, seed, args.runs / args.env_id / reward / f"seed{seed}") for reward in args.rewards
            for seed in args.seeds]
    pending = list(runs)
    active: list[subprocess.Popen] = []
    while pending or active:
        while pending and len(active) < args.jobs:
            reward, seed, out = pending.pop(0)
            command = [sys.executable, str(ROOT / "recipes" / "ppo.py"), f"env_id={args.env_id}", f"reward={reward}",
                       f"seed={seed}", f"frames={args.frames}", f"out_dir={out}", "resume=true", "logger=csv",
                       *args.overrides]
            log.info("%s", " ".join(command))
            active.append(subprocess.Popen(command, cwd=ROOT))
        done = active.pop(0)
        if done.wait() != 0:
            raise SystemExit(f"{' '.join(map(str, done.args[2:]))} failed with exit code {done.returncode}")
    curves: dict[str, dict[int, list[float]]] = {}
    for reward, seed, out in runs:
        curves.setdefault(reward, {})[seed] = windowed(*read_curve(out), args.window, args.frames)
    print("\n".join(table(curves, args.window)))
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for i, (reward, by_seed) in enumerate(curves.items()):
            values = np.array(list(by_seed.values()))
            x = [(k + 1) * args.window for k in range(values.shape[1])]
            color = f"C{i}"
            ax.plot(x, np.nanmean(values, axis=0), marker="o", color=color, label=f"{reward} ({len(by_seed)} seeds)")
            if len(by_seed) > 1:
                for row in values:
                    ax.plot(x, row, color=color, alpha=0.3, linewidth=0.8)
        ax.set_xlabel("frames")
        ax.set_ylabel("success of the training episodes")
        ax.set_title(f"PPO on {args.env_id}")
        ax.set_ylim(0, 1)
        ax.legend()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120, bbox_inches="tight")
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    main()
