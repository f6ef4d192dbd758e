"""Evaluation outputs: CSV / JSON per run, a markdown table and plots."""
from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

__all__ = ["markdown_table", "relations_table", "summary_markdown", "write_run", "plot_success"]

_COLUMNS = (
    ("task", "task", "{}"),
    ("variant", "variant", "{}"),
    ("budget", "budget", "{}"),
    ("checkpoint", "head", "{}"),
    ("episodes", "N", "{}"),
    ("success", "success", "{:.0%}"),
    ("success_ci", "95% CI", "{}"),
    ("success_end", "success at end", "{:.0%}"),
    ("plan_time_mean_s", "plan s/replan (mean)", "{:.3f}"),
    ("plan_time_p95_s", "p95", "{:.3f}"),
    ("nfe_per_action", "NFE/action", "{:.1f}"),
    ("plan_nfe_per_action", "plan NFE/action", "{:.1f}"),
    ("collisions_per_episode", "collision steps/ep", "{:.1f}"),
    ("terminal_error_m", "terminal error (m)", "{:.3f}"),
    ("best_terminal_error_m", "best error (m)", "{:.3f}"),
    ("lifted", "lifted", "{:.0%}"),
    ("entered", "entered", "{:.0%}"),
    ("max_insertion_depth_m", "max depth (m)", "{:.3f}"),
    ("relation_satisfaction", "relation sat", "{:.2f}"),
)


def _cell(row: Mapping[str, Any], key: str, fmt: str) -> str:
    if key == "success_ci":
        return f"[{row['success_ci_low']:.0%}, {row['success_ci_high']:.0%}]"
    value = row.get(key, "")
    if isinstance(value, float) and math.isnan(value):
        return "-"
    if value is None or value == "":
        return "-"
    return fmt.format(value)


# shown only where some row reports them (insertion tasks)
_OPTIONAL_COLUMNS = frozenset({"entered", "max_insertion_depth_m"})


def _reported(rows: Sequence[Mapping[str, Any]], key: str) -> bool:
    return any(_cell(r, key, "{}") != "-" for r in rows)


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """One line per (task, variant, budget) summary row; the insertion columns only where reported."""
    columns = [c for c in _COLUMNS if c[0] not in _OPTIONAL_COLUMNS or _reported(rows, c[0])]
    head = "| " + " | ".join(title for _, title, _ in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(_cell(r, k, f) for k, _, f in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def relations_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Each goal relation's share of episodes in which it held at the end / at some step, one line per run.

    Rows are summaries with ``relations_end`` and ``relations_any`` (:func:`summarize_episodes`); rows
    without them are left out, and the result is empty where no row has them. ``N`` counts the
    episodes that report relations (``relations_episodes``). A relation a run's task lacks reads ``-``.

    Examples:
        >>> row = {"task": "StackCube-v1", "variant": "mctd", "budget": 16, "episodes": 4,
        ...        "relations_end": {"on_top_cubeA_cubeB": 0.25}, "relations_any": {"on_top_cubeA_cubeB": 0.5}}
        >>> print(relations_table([row]))
        | task | variant | budget | N | on_top_cubeA_cubeB (end / any) |
        |---|---|---|---|---|
        | StackCube-v1 | mctd | 16 | 4 | 25% / 50% |
    """
    rows = [r for r in rows if r.get("relations_end") is not None and r.get("relations_any") is not None]
    names = list(dict.fromkeys(name for r in rows for name in (*r["relations_end"], *r["relations_any"])))
    if not names:
        return ""

    def cell(row: Mapping[str, Any], name: str) -> str:
        end, any_step = row["relations_end"].get(name), row["relations_any"].get(name)
        return "-" if end is None or any_step is None else f"{end:.0%} / {any_step:.0%}"

    head = "| task | variant | budget | N | " + " | ".join(f"{n} (end / any)" for n in names) + " |"
    sep = "|" + "|".join("---" for _ in range(4 + len(names))) + "|"
    body = [
        f"| {r['task']} | {r['variant']} | {r.get('budget') or '-'} | {r.get('relations_episodes', r['episodes'])} | "
        + " | ".join(cell(r, n) for n in names) + " |"
        for r in rows
    ]
    return "\n".join([head, sep, *body])


def summary_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """:func:`markdown_table`, then :func:`relations_table` where some row reports relations."""
    relations = relations_table(rows)
    if not relations:
        return markdown_table(rows)
    return f"{markdown_table(rows)}\n\nGoal relations held, share of episodes: at the last step / at some step\n\n{relations}"


def _flat(record: Mapping[str, Any]) -> dict[str, Any]:
    """One CSV row: nested dicts (the relation flags) become ``key.name`` columns."""
    row: dict[str, Any] = {}
    for key, value in record.items():
        if isinstance(value, Mapping):
            row.update({f"{key}.{name}": v for name, v in value.items()})
        else:
            row[key] = value
    return row


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_run(out_dir: str | os.PathLike, name: str, summary: Mapping[str, Any], episodes: Sequence[Mapping]) -> None:
    """``name.json`` (summary + episodes) and ``name.csv`` (one row per episode), written atomically."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clean = [{k: v for k, v in e.items() if k != "frames"} for e in episodes]
    _atomic_write(out / f"{name}.json", json.dumps({"summary": summary, "episodes": clean}, indent=1))
    flat = [_flat(e) for e in clean]
    keys = [k for k in dict.fromkeys(k for row in flat for k in row) if k != "plan_times"]
    tmp = out / f"{name}.csv.tmp"
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys + ["plan_time_mean_s"])
        writer.writeheader()
        for e, row in zip(clean, flat):
            times = e.get("plan_times") or []
            writer.writerow({**{k: row.get(k, "") for k in keys}, "plan_time_mean_s": sum(times) / len(times) if times else ""})
    os.replace(tmp, out / f"{name}.csv")


def plot_success(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> None:
    """Success vs search budget and success vs planning time, one line per task (MCTD variants),
    baselines as horizontal markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_b, ax_t) = plt.subplots(1, 2, figsize=(11, 4))
    tasks = sorted({r["task"] for r in rows})
    for i, task in enumerate(tasks):
        color = f"C{i}"
        search = sorted((r for r in rows if r["task"] == task and r.get("budget")), key=lambda r: r["budget"])
        if search:
            b = [r["budget"] for r in search]
            s = [r["success"] for r in search]
            err = [
                [max(0.0, r["success"] - r["success_ci_low"]) for r in search],
                [max(0.0, r["success_ci_high"] - r["success"]) for r in search],
            ]
            ax_b.errorbar(b, s, yerr=err, marker="o", color=color, capsize=3, label=f"{task} DF+MCTD")
            ax_t.plot([r["plan_time_mean_s"] for r in search], s, marker="o", color=color, label=f"{task} DF+MCTD")
        for r in rows:
            if r["task"] == task and not r.get("budget"):
                style = "--" if r["variant"] == "diffusion_policy" else ":"
                ax_b.axhline(r["success"], color=color, linestyle=style, alpha=0.7, label=f"{task} {r['variant']}")
                ax_t.scatter([r["plan_time_mean_s"]], [r["success"]], color=color, marker="x")
    ax_b.set_xscale("log", base=2)
    ax_b.set_xlabel("MCTD simulations per replan")
    ax_t.set_xscale("log")
    ax_t.set_xlabel("planning time per replan (s)")
    for ax in (ax_b, ax_t):
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    ax_b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
