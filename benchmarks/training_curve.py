"""Loss-curve table (and plot) of a df_train run from its CSV logs.

    .venv/bin/python benchmarks/training_curve.py runs/df_train/StackCube-v1/stage [--plot out.png]

Each row averages the logged values over a window of steps (every 10th step is logged).
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

TERMS = ("loss", "loss_noise", "loss_eot", "loss_stage", "loss_traj", "loss_smooth")


def _read(run: Path) -> dict[str, np.ndarray]:
    out: dict[str, dict[int, float]] = {}
    for log_dir in sorted((run / "logs").iterdir()):  # a resumed run logs into a new directory
        for term in TERMS:
            f = log_dir / "scalars" / "train" / f"{term}.csv"
            if f.is_file():
                with f.open() as fh:
                    for row in csv.reader(fh):
                        out.setdefault(term, {})[int(float(row[0]))] = float(row[1])
    return {k: np.array(sorted(v.items())) for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run")
    parser.add_argument("--plot", default=None)
    parser.add_argument("--window", type=int, default=100)
    args = parser.parse_args()
    curves = _read(Path(args.run))
    steps = curves["loss"][:, 0]
    fixed = (args.window, 500, 1000, 2000, 3000, 5000, 7500, 10000, 15000, 20000, 50000, 100000, 200000)
    marks = sorted({int(s) for s in fixed if s <= steps.max()} | {int(steps.max())})
    print(f"| step (mean over the last {args.window}) | " + " | ".join(TERMS) + " |")
    print("|---|" + "---|" * len(TERMS))
    for m in marks:
        cells = []
        for term in TERMS:
            c = curves.get(term)
            sel = c[(c[:, 0] > m - args.window) & (c[:, 0] <= m), 1] if c is not None else np.zeros(0)
            cells.append(f"{sel.mean():.4f}" if sel.size else "-")
        print(f"| {m} | " + " | ".join(cells) + " |")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for term in TERMS:
            if term in curves:
                ax.plot(curves[term][:, 0], curves[term][:, 1], label=term, lw=1)
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_ylabel("loss (weighted terms)")
        ax.set_title(Path(args.run).as_posix())
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)


if __name__ == "__main__":
    main()
