"""benchmarks/ppo_learning_curve.py: curves read from recipes/ppo.py's CSV logs (no simulator)."""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _module():
    spec = importlib.util.spec_from_file_location("ppo_learning_curve", ROOT / "benchmarks" / "ppo_learning_curve.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _log(run: Path, name: str, rows: list[tuple[int, float]]) -> None:
    path = run / "logs" / "ppo_x" / "scalars" / "train" / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{f},{v}\n" for f, v in rows))


def test_windows_weight_each_batch_by_the_episodes_that_ended_in_it(tmp_path):
    curve = _module()
    _log(tmp_path, "success_rate", [(100, 0.0), (200, 1.0), (400, 0.5)])  # no episode ended at 300
    _log(tmp_path, "episodes", [(100, 1), (200, 3), (400, 2)])
    frames, success, episodes = curve.read_curve(tmp_path)
    assert frames.tolist() == [100, 200, 400]
    windows = curve.windowed(frames, success, episodes, 200, 600)
    assert windows[0] == pytest.approx(0.75)  # (0 * 1 + 1 * 3) / 4
    assert windows[1] == pytest.approx(0.5) and math.isnan(windows[2])


def test_a_run_without_csv_logs_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"has no logs/\*/scalars/train/success_rate.csv \(logger=csv\)"):
        _module().read_curve(tmp_path)


def test_the_table_averages_seeds_and_shares_the_last_window_against_dense():
    rows = _module().table({"shaped": {0: [0.1, 0.2], 1: [0.3, 0.4]}, "dense": {0: [0.2, 0.6]}}, 1000)
    assert rows[0] == "| reward | seeds | 1k | 2k | last window vs dense |"
    assert rows[2] == "| shaped | mean of 2 | 20% | 30% | 50% |"  # 0.3 of dense's 0.6
    assert rows[3:5] == ["| | seed 0 | 10% | 20% | |", "| | seed 1 | 30% | 40% | |"]
    assert rows[5] == "| dense | mean of 1 | 20% | 60% | 100% |"
