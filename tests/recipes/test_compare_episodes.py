"""benchmarks/compare_episodes.py: two evaluations compared episode for episode (no simulator)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _write_run(directory: Path, successes: list[bool], *, name: str = "mctd_b16") -> Path:
    episodes = [
        {"seed": 100000 + i, "success_any": ok, "success_end": ok, "first_success_step": 40 if ok else -1,
         "steps": 50 if ok else 200, "terminal_error": 0.01 if ok else 0.1, "nfe": 20, "wall_s": 3.0 + i}
        for i, ok in enumerate(successes)
    ]
    directory.mkdir(parents=True, exist_ok=True)
    (directory / f"{name}.json").write_text(json.dumps({"summary": {}, "episodes": episodes}))
    (directory / "summary.json").write_text("[]")
    return directory / f"{name}.json"


def _compare(a: Path, b: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / "compare_episodes.py"), str(a), str(b)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_identical_runs_pass_and_a_changed_episode_is_listed_field_by_field(tmp_path):
    _write_run(tmp_path / "a", [True, False, True])
    _write_run(tmp_path / "b", [True, False, True])
    same = _compare(tmp_path / "a", tmp_path / "b")  # out_dirs: run by run (wall time is not compared)
    assert same.returncode == 0, same.stderr
    assert "| mctd_b16 | 3 | 3 |" in same.stdout and "every episode identical" in same.stdout
    changed = _write_run(tmp_path / "c", [True, True, True])
    other = _compare(tmp_path / "a" / "mctd_b16.json", changed)
    assert other.returncode == 1 and "| 3 | 2 |" in other.stdout
    for field, before, after in (("success_any", False, True), ("steps", 200, 50), ("terminal_error", 0.1, 0.01)):
        assert f"| 100001 | {field} | {before} | {after} |" in other.stdout


def test_a_missing_episode_or_run_is_reported(tmp_path):
    _write_run(tmp_path / "a", [True, False])
    _write_run(tmp_path / "b", [True])
    _write_run(tmp_path / "b", [True], name="diffusion_policy")
    result = _compare(tmp_path / "a", tmp_path / "b")
    assert result.returncode == 1
    assert "(only in B: diffusion_policy)" in result.stdout and "| 100001 | (episode) | present | absent |" in result.stdout
