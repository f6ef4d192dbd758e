"""recipes/evaluate.py processes=N: episodes on Ray actors, the same run as processes=1."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray")
pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[2]
RUN = ("env_id=StackCube-v1", "max_steps=8", "variants=[diffusion_policy]")


def _evaluate(*overrides: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "evaluate.py"), "progress=false", *overrides],
        capture_output=True, text=True, timeout=timeout, cwd=ROOT,
    )


def test_a_run_on_two_processes_resumes_on_one_running_only_the_seeds_its_log_lacks(tmp_path):
    whole = _evaluate(*RUN, "episodes=3", "processes=2", f"out_dir={tmp_path / 'whole'}")
    assert whole.returncode == 0, whole.stderr[-3000:]
    summary, episodes = json.loads((tmp_path / "whole" / "diffusion_policy.json").read_text()).values()
    assert summary["processes"] == 2 and [e["seed"] for e in episodes] == [100000, 100001, 100002]
    assert not (tmp_path / "whole" / "diffusion_policy.episodes.jsonl").exists()
    # the log a two-process run killed mid-way leaves: its episodes in the order they ended, 100001 missing;
    # wall_s marks the logged records. Its header is the one a processes=1 run writes: the same run
    log = tmp_path / "resumed" / "diffusion_policy.episodes.jsonl"
    log.parent.mkdir()
    header = {**{k: summary[k] for k in ("task", "variant", "budget", "checkpoint")}, "seed": 100000,
              "num_workers": 1, "options": summary["options"]}
    logged = [{**episodes[2], "wall_s": -1.0}, {**episodes[0], "wall_s": -1.0}]
    lines = [{"header": header, "notes": {"processes": 2}}, *logged]
    log.write_text("\n".join(json.dumps(line) for line in lines) + "\n")
    resumed = _evaluate(*RUN, "episodes=3", "processes=1", f"out_dir={tmp_path / 'resumed'}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming from" in resumed.stdout + resumed.stderr and "2 episodes done" in resumed.stdout + resumed.stderr
    summary_again, again = json.loads((tmp_path / "resumed" / "diffusion_policy.json").read_text()).values()
    assert [e["seed"] for e in again] == [100000, 100001, 100002] and summary_again["processes"] == 1
    assert again[0] == logged[1] and again[2] == logged[0]  # not run again
    assert again[1]["wall_s"] > 0  # run now, in one process, as the two-process run played it
    keys = ("success_any", "steps", "actions", "nfe", "terminal_error", "best_terminal_error", "relations_end")
    assert {k: again[1][k] for k in keys} == {k: episodes[1][k] for k in keys}
    assert not log.exists()


def test_processes_is_refused_with_options_under_which_the_processes_would_change_the_episodes(tmp_path):
    for option, words in (("reseed_policy_each_episode=false", "processes=2 needs reseed_policy_each_episode=true"),
                          ("reconfigure_each_episode=false", "processes=2 needs reconfigure_each_episode=true"),
                          ("num_workers=2", "processes=2 and num_workers=2 do not combine"),
                          ("video=true", "processes=2 records no video; run video=true with processes=1")):
        result = _evaluate(*RUN, "processes=2", option, f"out_dir={tmp_path}", timeout=120)
        assert result.returncode != 0 and words in result.stderr, (option, result.stderr[-2000:])
    assert not list(tmp_path.iterdir())  # refused before any episode
