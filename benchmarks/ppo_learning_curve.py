"""PPO learning curves at equal frames: the scene graph's shaped reward against ManiSkill's dense and sparse ones.

    .venv/bin/python benchmarks/ppo_learning_curve.py --env-id PickCube-v1 --frames 200000 \
        --plot docs/figures/ppo_pickcube.png

For each reward (``--rewards``) this runs ``recipes/ppo.py`` into ``--runs/<env>/<reward>`` (a run
that is there already resumes, and a finished one is only read), one run at a time, then prints the
success rate of the training episodes that ended in each window of ``--window`` frames, per reward,
and the share of the dense reward's final success each reaches (the last window). With ``--plot`` it
writes success against frames, one curve per reward. Extra arguments after ``--`` go to every run
(e.g. ``-- num_workers=2 seed=1``).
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument("--rewards", nargs="+", default=["shaped", "dense", "sparse"])
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--window", type=int, default=20_000)
    parser.add_argument("--runs", type=Path, default=Path("runs/ppo_curve"))
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("overrides", nargs="*", help="after --: hydra overrides for every run")
    args = parser.parse_args()
    curves = {}
    for reward in args.rewards:
        out = args.runs / args.env_id / reward
        command = [sys.executable, str(ROOT / "recipes" / "ppo.py"), f"env_id={args.env_id}", f"reward={reward}",
                   f"frames={args.frames}", f"out_dir={out}", "resume=true", "logger=csv", *args.overrides]
        log.info("%s", " ".join(command))
        subprocess.run(command, check=True, cwd=ROOT)
        curves[reward] = windowed(*read_curve(out), args.window, args.frames)
    ends = [f"{(k + 1) * args.window // 1000}k" for k in range(len(next(iter(curves.values()))))]
    print(f"| reward | {' | '.join(ends)} | last window vs dense |")
    print(f"|---|{'---|' * len(ends)}---|")
    dense = curves.get("dense", [float("nan")])[-1]
    for reward, values in curves.items():
        share = values[-1] / dense if dense and np.isfinite(dense) and dense > 0 else float("nan")
        print(f"| {reward} | {' | '.join(f'{v:.0%}' if np.isfinite(v) else '-' for v in values)} | {share:.0%} |")
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for reward, values in curves.items():
            ax.plot([(k + 1) * args.window for k in range(len(values))], values, marker="o", label=reward)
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
