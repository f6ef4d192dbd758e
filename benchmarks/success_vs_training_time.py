"""Success of the plain sampler against training minutes, beside ManiSkill's Diffusion Policy baseline.

    # train for 60 minutes with checkpoints at 15, 30 and 45, then evaluate each (about 2 hours on 2 cores)
    .venv/bin/python benchmarks/success_vs_training_time.py --train runs/curve/stack_cube --task stack_cube
    # evaluate the minute checkpoints of runs that exist, one curve each
    .venv/bin/python benchmarks/success_vs_training_time.py runs/curve/stack_cube runs/curve/other --episodes 100 \
        --seed 100000 --plot docs/figures/stackcube_success_vs_training_minutes.png

With ``--train`` the run is ``recipes/df_train.py`` with :data:`RECIPE` (then ``--train-args``) and
``train.max_minutes`` / ``train.checkpoint_minutes``: time it alone on the machine, the minutes are
wall-clock minutes of training. Each checkpoint then runs through ``recipes/evaluate.py task=<task>
variants=[diffusion_policy]`` with ``--eval-args`` (default :data:`EVALUATION`) on ``--episodes``
evaluation episodes; the table gives success at any step with its 95%
Wilson interval, and ``--plot`` writes the curve. ManiSkill's own Diffusion Policy
(``examples/baselines/diffusion_policy``, 100 StackCube demonstrations, ``pd_ee_delta_pos``, batch
256) was measured on a machine of the same kind (2 CPU cores), 50 episodes of 200 steps:
:data:`MANISKILL_DP_STACKCUBE`; its figures are quoted, not rerun.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from forge_tree.evaluation.metrics import wilson_interval
from forge_tree.training.checkpoint import export_inference_checkpoint

ROOT = Path(__file__).resolve().parents[1]
MANISKILL_DP_STACKCUBE = ((17, 0.42), (33, 0.54), (50, 0.70), (67, 0.70))
"""(training minutes, success) of ManiSkill's Diffusion Policy on StackCube-v1 from 100 demonstrations."""
MINUTES = (15, 30, 45, 60)
RECIPE = ("preset=stack_cube_ee",)
"""ManiSkill's Diffusion Policy recipe here (``recipes/config/preset/stack_cube_ee.yaml``): its action space
(demos made by ``recipes/make_demos.py env_id=StackCube-v1 num_episodes=100 num_procs=2
control_mode=pd_ee_delta_pos out_dir=data/demos/StackCube-v1-ee-100``), history 2, 16 tokens, hold padding,
batch 256, a UNet of half ManiSkill's widths (1.28M parameters, 2.7 times the windows per second of the
4.43M one on 2 cores: 32% against 22% of 100 evaluation episodes after 30 minutes, docs/results.md), and a
context of the 15 placement-invariant state features (docs/results.md; ``--train-args
task.observation_features=null`` trains on the whole state)."""
EVALUATION = (
    "task.observation_history=2", "task.action_frame=absolute", "task.control_mode=pd_ee_delta_pos",
    "policy.execution.n_exec=8", "policy.sampling.stride=1", "rules.commit_through_release=null",
    "rules.hold_when_satisfied=null",
)
"""How :data:`RECIPE`'s heads are evaluated: the plain sampler on every level of the 32-level grid (32
network calls per plan), 8 of 16 tokens executed, no execution rules."""


def _table(rows: list[dict]) -> str:
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    return "\n".join(lines + ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows])


def _train(run: Path, task: str, minutes: tuple[int, ...], extra: list[str]) -> None:
    marks = ",".join(str(m) for m in minutes[:-1])
    cmd = [
        sys.executable, str(ROOT / "recipes" / "df_train.py"), f"task={task}", *RECIPE, *extra,
        f"train.max_minutes={minutes[-1]}", f"train.checkpoint_minutes=[{marks}]", "train.checkpoint_every=1000000",
        "train.keep_checkpoints=100", "train.progress=false", f"out_dir={run}",
    ]
    subprocess.run(cmd, cwd=ROOT, check=True)


def _evaluate(ckpt: Path, task: str, episodes: int, seed: int, out: Path, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        export_inference_checkpoint(ckpt, Path(tmp) / "head.pt")
        cmd = [
            sys.executable, str(ROOT / "recipes" / "evaluate.py"), f"task={task}", "variants=[diffusion_policy]",
            f"checkpoint_dir={tmp}", "checkpoints.full_sequence=head.pt", f"episodes={episodes}", f"seed={seed}",
            f"out_dir={out}", "progress=false", *extra,
        ]
        subprocess.run(cmd, cwd=ROOT, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    (row,) = json.loads((out / "summary.json").read_text())
    return row


def _minute_checkpoints(found: list[Path], minutes: list[int]) -> list[Path]:
    """For each of ``minutes``, the checkpoint whose training time is nearest, where one lies within a
    minute of it (a run checkpointed at fewer marks gives fewer points)."""
    seconds = {p: float(torch.load(p, map_location="cpu", weights_only=True).get("train_seconds", "nan")) for p in found}
    chosen, missing = [], []
    for m in minutes:
        best = min(found, key=lambda p: abs(seconds[p] - 60 * m) if seconds[p] == seconds[p] else float("inf"))
        if abs(seconds[best] - 60 * m) > 60:
            missing.append(m)
        else:
            chosen.append(best)
    if not chosen:
        raise SystemExit(f"no checkpoint within a minute of {minutes} training minutes under {found[0].parent}")
    if missing:
        print(f"{found[0].parent.parent.name}: no checkpoint within a minute of {missing} training minutes", file=sys.stderr)
    return chosen


def _curve(run: Path, args: argparse.Namespace, pool: ThreadPoolExecutor) -> list[dict]:
    """The rows of one run: its checkpoint nearest each of ``args.minutes``, evaluated (or read back)."""
    found = sorted((run / "checkpoints").glob("step_*.pt"))
    if not found:
        raise SystemExit(f"no checkpoints under {run / 'checkpoints'}")

    def row_of(ckpt: Path) -> dict:
        meta = torch.load(ckpt, map_location="cpu", weights_only=True)
        settings = hashlib.sha1(" ".join(args.eval_args).encode()).hexdigest()[:8]  # one evaluation per settings
        out = run / "curve" / f"{ckpt.stem}_seed{args.seed}_n{args.episodes}_{settings}"
        row = json.loads((out / "summary.json").read_text())[0] if (out / "summary.json").is_file() else None
        if row is None:
            row = _evaluate(ckpt, args.task, args.episodes, args.seed, out, args.eval_args)
        successes = round(row["success"] * row["episodes"])
        lo, hi = wilson_interval(successes, row["episodes"])
        return {"run": run.name, "minutes": float(meta["train_seconds"]) / 60, "step": int(meta["step"]),
                "episodes": row["episodes"], "success": row["success"], "low": lo, "high": hi,
                "replan_ms": 1000 * row["plan_time_mean_s"]}

    return list(pool.map(row_of, _minute_checkpoints(found, args.minutes)))


def _plot(curves: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for name, rows in curves.items():
        ax.errorbar([r["minutes"] for r in rows], [100 * r["success"] for r in rows],
                    yerr=[[100 * (r["success"] - r["low"]) for r in rows], [100 * (r["high"] - r["success"]) for r in rows]],
                    marker="o", capsize=3, label=f"{name} ({rows[0]['episodes']} episodes)")
    ax.plot(*zip(*[(m, 100 * s) for m, s in MANISKILL_DP_STACKCUBE]), marker="s", ls="--",
            label="ManiSkill Diffusion Policy (quoted, 50 episodes)")
    ax.set_xlabel("training minutes on 2 CPU cores")
    ax.set_ylabel("success at any step (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="df_train out_dirs, one curve each (with --train: one, where to train)")
    parser.add_argument("--task", default="stack_cube")
    parser.add_argument("--train", action="store_true", help="train first (time it alone)")
    parser.add_argument("--train-args", nargs="*", default=[], help="df_train overrides after the recipe's")
    parser.add_argument("--minutes", type=int, nargs="+", default=list(MINUTES))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=100000)
    parser.add_argument("--eval-args", nargs="*", default=list(EVALUATION), help="evaluate.py overrides")
    parser.add_argument("--jobs", type=int, default=2, help="evaluations run side by side (one thread each)")
    parser.add_argument("--plot", type=Path, default=None)
    args = parser.parse_args()
    if args.train:
        if len(args.runs) != 1:
            raise SystemExit(f"--train trains one run, got {len(args.runs)}")
        _train(args.runs[0], args.task, tuple(args.minutes), args.train_args)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:  # each evaluation is a process of its own
        curves = {run.name: _curve(run, args, pool) for run in args.runs}
    table = [{"run": r["run"], "training minutes": f"{r['minutes']:.1f}", "steps": r["step"], "episodes": r["episodes"],
              "success": f"{r['success']:.0%}", "95% interval": f"[{r['low']:.0%}, {r['high']:.0%}]",
              "ms / replan": f"{r['replan_ms']:.0f}"} for rows in curves.values() for r in rows]
    print(_table(table))
    print()
    print(_table([{"training minutes": m, "ManiSkill Diffusion Policy (quoted)": f"{s:.0%}"}
                  for m, s in MANISKILL_DP_STACKCUBE]))
    if args.plot:
        _plot(curves, args.plot)
        print(f"\nwrote {args.plot}")


if __name__ == "__main__":
    main()
