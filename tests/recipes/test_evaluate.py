import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from forge_tree.evaluation.factory import CheckpointError, load_head, make_policy, make_rules
from forge_tree.evaluation.metrics import summarize_episodes, wilson_interval
from forge_tree.evaluation.report import markdown_table, relations_table, write_run
from forge_tree.modules.policy import CommitThroughRelease, CommitToGoal, HoldWhenSatisfied
from forge_tree.modules.scene.scorer import DEFAULT_WEIGHTS, PlanScorer

ROOT = Path(__file__).resolve().parents[2]
CKPT = ROOT / "checkpoints" / "StackCube-v1"
EE100_EVALUATION = (
    "task=stack_cube", "checkpoint_dir=checkpoints/StackCube-v1/ee100", "task.observation_history=2",
    "task.action_frame=absolute", "task.control_mode=pd_ee_delta_pos", "policy.execution.n_exec=8",
    "policy.sampling.stride=1", "rules.commit_through_release=null", "rules.hold_when_satisfied=null",
)
"""How the ee100 heads' results were measured (docs/results.md): their recipe, 8 tokens executed, 32 levels, no rules."""


def _evaluate(*overrides: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "evaluate.py"), "progress=false", *overrides],
        capture_output=True, text=True, timeout=timeout, cwd=ROOT,
    )


def test_evaluate_smoke_run(tmp_path):
    out = tmp_path / "eval"
    result = _evaluate(
        "env_id=StackCube-v1", "episodes=2", "max_steps=8", "budgets=[1]", "variants=[diffusion_policy,mctd]",
        "policy.search.max_children=2", f"out_dir={out}",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    rows = json.loads((out / "summary.json").read_text())
    assert [(r["variant"], r["budget"]) for r in rows] == [("diffusion_policy", None), ("mctd", 1)]
    assert [r["checkpoint"] for r in rows] == ["dp_full_sequence.pt"] * 2  # task/stack_cube.yaml: heads.mctd
    assert "search" not in rows[0]["options"]["policy"]  # what made each run: the baseline does not search
    assert rows[1]["options"]["policy"]["search"]["num_simulations"] == 1
    assert rows[1]["options"]["policy"]["search"]["max_children"] == 2  # the command line
    assert [r["options"]["policy"]["sampling"]["refine_steps"] for r in rows] == [15, 15]  # the task's file
    assert rows[0]["options"]["max_steps"] == 8 and rows[0]["options"]["reseed_policy_each_episode"] is True
    assert rows[0]["options"]["predicates"] == {} and rows[0]["options"]["weights"] == DEFAULT_WEIGHTS
    assert rows[0]["options"]["rules"] == {"commit_through_release": {}, "commit_to_goal": None, "hold_when_satisfied": {}}
    for r in rows:
        assert r["episodes"] == 2
        assert 0.0 <= r["success_ci_low"] <= r["success"] <= r["success_ci_high"] <= 1.0
        assert r["nfe_per_action"] > 0
    episodes = json.loads((out / "mctd_b1.json").read_text())["episodes"]
    assert [e["seed"] for e in episodes] == [100000, 100001]  # disjoint from demo seeds (0, 1, ...)
    assert all(e["steps"] == 8 for e in episodes)
    for e in episodes:  # partial progress: the best step is no worse than the last, the cube starts on the table
        assert e["best_terminal_error"] <= e["terminal_error"] and e["max_lift_height"] > -0.01
    for e in episodes:  # each goal relation, held at the last step and at some step
        assert set(e["relations_end"]) == set(e["relations_any"]) == {"on_top_cubeA_cubeB", "released_cubeA"}
        assert all(e["relations_any"][n] for n, held in e["relations_end"].items() if held)
    summary_md = (out / "summary.md").read_text()
    assert summary_md.startswith("| task |") and "| on_top_cubeA_cubeB (end / any) |" in summary_md
    assert (out / "success.png").stat().st_size > 0


def _log_header(summary: dict, seed: int = 100000) -> dict:
    """What evaluate.py writes at the top of a run's episode log: the summary's identity fields."""
    keys = ("task", "variant", "budget", "checkpoint")
    return {**{k: summary[k] for k in keys}, "seed": seed, "num_workers": 1, "options": summary["options"]}


def test_a_killed_run_resumes_where_it_stopped(tmp_path):
    run = ("env_id=StackCube-v1", "episodes=2", "max_steps=8", "variants=[diffusion_policy]")
    whole = _evaluate(*run, f"out_dir={tmp_path / 'whole'}")
    assert whole.returncode == 0, whole.stderr[-3000:]
    summary, episodes = json.loads((tmp_path / "whole" / "diffusion_policy.json").read_text()).values()
    assert not (tmp_path / "whole" / "diffusion_policy.episodes.jsonl").exists()  # removed once the run is written
    # the log a run killed after its first episode leaves; wall_s marks the record as the logged one
    log = tmp_path / "resumed" / "diffusion_policy.episodes.jsonl"
    log.parent.mkdir()
    first = {**episodes[0], "wall_s": -1.0}
    log.write_text(json.dumps({"header": _log_header(summary)}) + "\n" + json.dumps(first) + "\n")
    resumed = _evaluate(*run, f"out_dir={tmp_path / 'resumed'}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    output = resumed.stdout + resumed.stderr  # hydra logs to stdout
    assert "resuming from" in output and "1 episodes done" in output
    again = json.loads((tmp_path / "resumed" / "diffusion_policy.json").read_text())["episodes"]
    assert again[0] == first  # not run again
    keys = ("seed", "success_any", "steps", "nfe", "terminal_error", "best_terminal_error")
    assert {k: again[1][k] for k in keys} == {k: episodes[1][k] for k in keys}  # the second, as the whole run had it
    assert not log.exists()
    # a smaller episodes= reports the first ones logged, runs none, and keeps the log whole
    log.write_text("\n".join(json.dumps(line) for line in [{"header": _log_header(summary)}, *episodes]) + "\n")
    fewer = _evaluate(*run[:1], "episodes=1", *run[2:], f"out_dir={tmp_path / 'resumed'}")
    assert fewer.returncode == 0, fewer.stderr[-3000:]
    assert json.loads((tmp_path / "resumed" / "diffusion_policy.json").read_text())["episodes"] == episodes[:1]
    assert len(log.read_text().splitlines()) == 3


def test_a_command_killed_in_its_second_run_does_not_run_the_first_again(tmp_path):
    out = tmp_path / "eval"
    command = [sys.executable, str(ROOT / "recipes" / "evaluate.py"), "progress=false", "env_id=StackCube-v1",
               "episodes=1", "max_steps=6", "budgets=[1]", "variants=[diffusion_policy,mctd]", "policy.search.max_children=2",
               f"out_dir={out}"]
    second = out / "mctd_b1.episodes.jsonl"  # its header is written before the second run's first episode
    with subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) as proc:
        deadline = time.monotonic() + 600
        while not second.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.kill()
    assert second.exists() and not (out / "mctd_b1.json").exists(), "the command ended before the kill"
    first = json.loads((out / "diffusion_policy.json").read_text())["episodes"]
    assert (out / "diffusion_policy.episodes.jsonl").exists()  # kept until the command ends
    assert [r["variant"] for r in json.loads((out / "summary.json").read_text())] == ["diffusion_policy"]
    resumed = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert json.loads((out / "diffusion_policy.json").read_text())["episodes"] == first  # not run again
    assert [r["variant"] for r in json.loads((out / "summary.json").read_text())] == ["diffusion_policy", "mctd"]
    assert not list(out.glob("*.episodes.jsonl"))  # removed once every run is written


def test_a_log_from_other_options_is_refused_before_any_episode(tmp_path):
    log = tmp_path / "diffusion_policy.episodes.jsonl"
    log.write_text(json.dumps({"header": {"task": "StackCube-v1", "variant": "diffusion_policy"}}) + "\n")
    result = _evaluate("env_id=StackCube-v1", "episodes=2", "max_steps=8", "variants=[diffusion_policy]",
                       f"out_dir={tmp_path}")
    assert result.returncode != 0
    assert "other options" in result.stderr and "diffusion_policy.episodes.jsonl" in result.stderr
    assert "budget: None there" not in result.stderr and "checkpoint: None there" in result.stderr
    assert not (tmp_path / "diffusion_policy.json").exists()


def test_unknown_variant_fails_before_any_episode(tmp_path):
    result = _evaluate("variants=[alphago]", f"out_dir={tmp_path}", timeout=120)
    assert result.returncode != 0
    assert "unknown variant 'alphago'" in result.stderr
    assert not (tmp_path / "summary.json").exists()


def test_a_variant_paired_with_an_unknown_head_fails_before_any_episode(tmp_path):
    result = _evaluate("variants=[mctd]", "heads.mctd=ensemble", f"out_dir={tmp_path}", timeout=120)
    assert result.returncode != 0
    assert "no checkpoint configured for the 'ensemble' head that 'mctd' needs" in result.stderr
    assert not (tmp_path / "summary.json").exists()


def test_unknown_predicate_option_or_weight_fails_before_any_episode(tmp_path):
    result = _evaluate("+predicates.grasp_raduis=0.05", f"out_dir={tmp_path}", timeout=120)
    assert result.returncode != 0
    assert "predicates: unknown option(s) ['grasp_raduis']" in result.stderr
    result = _evaluate("+weights.pathh=1.0", f"out_dir={tmp_path}", timeout=120)
    assert result.returncode != 0
    assert "weights: unknown score term(s) ['pathh']; the terms are" in result.stderr
    result = _evaluate("+ranking.dynamics.traking_gain=0.4", f"out_dir={tmp_path}", timeout=120)
    assert result.returncode != 0
    assert "ranking.dynamics: unknown option(s) ['traking_gain']; RolloutDynamics has" in result.stderr
    result = _evaluate("+rules.commit_to_grasp={}", f"out_dir={tmp_path}", timeout=120)
    assert result.returncode != 0
    assert "unknown execution rule 'commit_to_grasp'" in result.stderr
    result = _evaluate("+policy.sampling.refine_stepz=3", f"out_dir={tmp_path}", timeout=120)
    assert result.returncode != 0
    assert "policy.sampling: unknown option(s) ['refine_stepz']; SamplingOptions has" in result.stderr
    assert not (tmp_path / "summary.json").exists()


def test_ranking_options_reach_the_searching_variants_only_and_are_recorded_there(tmp_path):
    out = tmp_path / "eval"
    result = _evaluate("task=stack_cube", "episodes=1", "max_steps=4", "budgets=[1]",
                       "variants=[diffusion_policy,mctd]", "policy.search.max_children=2",
                       "+ranking.dynamics.tracking_gain=0.3", "+ranking.weights.approach=10.0", f"out_dir={out}")
    assert result.returncode == 0, result.stderr[-3000:]
    dp, mctd = json.loads((out / "summary.json").read_text())
    assert "ranking" not in dp["options"]  # the baseline ranks nothing: it pools with runs without the option
    # the task's ranking, the command line's on top
    assert mctd["options"]["ranking"] == {"predicates": {"on_top_horizontal_tolerance": 0.01},
                                          "dynamics": {"tracking_gain": 0.3}, "weights": {"approach": 10.0}}
    assert mctd["options"]["predicates"] == {} and mctd["options"]["dynamics"] == {}  # the planner's scorer's own


def test_a_plan_value_ranks_best_of_n_is_recorded_and_one_of_another_task_is_refused(tmp_path):
    value = "checkpoints/StackCube-v1/ee100/plan_value.pt"  # fitted on that head's play-outs (docs/results.md)
    result = _evaluate("variants=[best_of_n]", *EE100_EVALUATION, "policy.search.candidates=2", f"ranking.value={value}",
                       "episodes=1", "max_steps=8", f"out_dir={tmp_path / 'overrides'}", timeout=120)
    assert result.returncode != 0  # the task file's ranking overrides would be unused beside a value
    assert "clear them (ranking.dynamics={} ranking.predicates={}) or drop ranking.value" in result.stderr.replace("\n", " ")
    result = _evaluate("variants=[best_of_n]", *EE100_EVALUATION, "policy.search.candidates=2", f"ranking.value={value}",
                       "ranking.predicates={}", "ranking.dynamics={}", "episodes=1", "max_steps=8", f"out_dir={tmp_path}")
    assert result.returncode == 0, result.stderr[-3000:]
    (row,) = json.loads((tmp_path / "summary.json").read_text())
    ranking = row["options"]["ranking"]
    assert ranking["value"] == str(ROOT / value) and len(ranking["sha256"]) == 64  # another fit: another run
    (episode,) = json.loads((tmp_path / "best_of_n.json").read_text())["episodes"]
    assert episode["plan_nfe"] == 2 * episode["nfe"]  # two candidates per network call
    other = tmp_path / "other"
    result = _evaluate("variants=[best_of_n]", *EE100_EVALUATION, "ranking.value=checkpoints/PickCube-v1/ee100/plan_value.pt",
                       "ranking.predicates={}", "ranking.dynamics={}", "episodes=1", f"out_dir={other}", timeout=120)
    assert result.returncode != 0
    assert "was fitted for env_id 'PickCube-v1' (the policy's: 'StackCube-v1')" in result.stderr
    assert not (other / "summary.json").exists()


def test_missing_checkpoint_fails_before_any_episode(tmp_path):
    result = _evaluate(f"checkpoint_dir={tmp_path}", f"out_dir={tmp_path}", timeout=120)
    assert result.returncode != 0
    assert "checkpoint not found" in result.stderr
    assert not (tmp_path / "summary.json").exists()


def test_checkpoint_for_another_task_or_space_is_refused():
    with pytest.raises(CheckpointError, match="trained on StackCube-v1, not PickCube-v1"):
        load_head(CKPT / "df_stage.pt", env_id="PickCube-v1", observation_dim=48)
    with pytest.raises(CheckpointError, match="expects 48-D observations"):
        load_head(CKPT / "df_stage.pt", env_id="StackCube-v1", observation_dim=42)
    with pytest.raises(ValueError, match="unknown variant"):
        make_policy("nope", CKPT / "df_stage.pt", env_id="StackCube-v1", observation_dim=48)


def test_wilson_interval_against_hand_values():
    assert wilson_interval(0, 10)[0] == 0.0
    # the bounds never cross the estimate: 0/100 computed a low of 3.5e-18 before, which crashed the plot
    assert wilson_interval(0, 100)[0] == 0.0 and wilson_interval(100, 100)[1] == 1.0
    assert all(lo <= k / n <= hi for n in (7, 100, 333) for k in range(n + 1) for lo, hi in [wilson_interval(k, n)])
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    rec = dict(success_any=True, success_end=False, steps=4, plan_times=[0.5, 1.5], nfe=8, actions=4,
               collisions=1, terminal_error=0.1, relation_sat=0.5)
    s = summarize_episodes([rec, {**rec, "success_any": False, "terminal_error": float("nan")}])
    assert s["success"] == 0.5 and s["success_end"] == 0.0 and s["nfe_per_action"] == 2.0
    assert s["plan_time_mean_s"] == 1.0 and s["terminal_error_m"] == pytest.approx(0.1)
    assert math.isnan(s["best_terminal_error_m"]) and math.isnan(s["lifted"])  # not reported: not zero
    lifted = {**rec, "best_terminal_error": 0.02, "max_lift_height": 0.05}
    s = summarize_episodes([lifted, {**lifted, "best_terminal_error": 0.04, "max_lift_height": 0.019}])
    assert s["best_terminal_error_m"] == pytest.approx(0.03) and s["lifted"] == 0.5
    assert math.isnan(s["entered"]) and math.isnan(s["max_insertion_depth_m"])  # no insertion: not zero


def test_entered_counts_bars_a_centimetre_past_the_face_and_the_table_shows_it_only_then():
    rec = dict(success_any=False, success_end=False, steps=4, plan_times=[0.5], nfe=8, actions=4,
               collisions=0, terminal_error=0.1, relation_sat=0.5)
    depths = [0.03, 0.0099, -0.02, float("nan")]  # the last episode reports no depth
    s = summarize_episodes([{**rec, "max_insertion_depth": d} for d in depths])
    assert s["entered"] == pytest.approx(1 / 3) and s["max_insertion_depth_m"] == pytest.approx((0.03 + 0.0099 - 0.02) / 3)
    row = {**s, "task": "PegInsertionSide-v1", "variant": "mctd", "budget": 16, "checkpoint": "x"}
    stack = {**summarize_episodes([rec]), "task": "StackCube-v1", "variant": "mctd", "budget": 16, "checkpoint": "x"}
    assert "| entered | max depth (m) |" in markdown_table([row, stack])
    assert "| 33% | 0.007 |" in markdown_table([row]) and "| - | - |" in markdown_table([row, stack])
    assert "entered" not in markdown_table([stack])


def test_relation_shares_count_the_episodes_that_report_each_relation(tmp_path):
    rec = dict(success_any=False, success_end=False, steps=4, plan_times=[0.5], nfe=8, actions=4,
               collisions=0, terminal_error=0.1, relation_sat=0.5)
    flags = [({"near": True, "released": True}, {"near": True, "released": True}),
             ({"near": False, "released": True}, {"near": True, "released": True}),
             ({"near": False}, {"near": False})]  # the third reports no `released`
    episodes = [{**rec, "relations_end": end, "relations_any": any_} for end, any_ in flags]
    episodes.append(rec)  # a record from before the flags (a resumed log): counted nowhere
    s = summarize_episodes(episodes)
    assert s["relations_end"] == {"near": pytest.approx(1 / 3), "released": 1.0}
    assert s["relations_any"] == {"near": pytest.approx(2 / 3), "released": 1.0}
    assert s["relations_episodes"] == 3 and s["episodes"] == 4
    assert "relations_end" not in summarize_episodes([rec]) and "relations_episodes" not in summarize_episodes([rec])
    row = {**s, "task": "StackPyramid-v1", "variant": "diffusion_policy", "budget": None}
    other = {"task": "PickCube-v1", "variant": "mctd", "budget": 16, "episodes": 2,
             "relations_end": {"grasped": 0.5}, "relations_any": {"grasped": 1.0}}
    table = relations_table([row, other, {**rec, "task": "x"}]).splitlines()
    assert table[0] == "| task | variant | budget | N | near (end / any) | released (end / any) | grasped (end / any) |"
    assert table[2] == "| StackPyramid-v1 | diffusion_policy | - | 3 | 33% / 67% | 100% / 100% | - |"
    assert table[3] == "| PickCube-v1 | mctd | 16 | 2 | - | - | 50% / 100% |" and len(table) == 4
    assert relations_table([{**rec, "task": "x"}]) == ""
    write_run(tmp_path, "run", s, episodes)  # the CSV: one column per relation flag, blank where absent
    lines = (tmp_path / "run.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert {"relations_end.near", "relations_end.released", "relations_any.near"} <= set(header)
    assert lines[-1].split(",")[header.index("relations_end.near")] == ""
    assert json.loads((tmp_path / "run.json").read_text())["episodes"][0]["relations_end"] == flags[0][0]


@pytest.mark.parametrize("name", ["df_stage.pt", "dp_full_sequence.pt"])
def test_the_checkpoint_action_frame_reaches_the_policy(name):
    _, ckpt = load_head(CKPT / name, env_id="StackCube-v1", observation_dim=48)
    policy = make_policy("df", CKPT / name, env_id="StackCube-v1", observation_dim=48)
    assert policy.action_frame == ckpt.get("action_frame", "absolute")


def test_the_shipped_ee_head_runs_as_its_results_were_measured(tmp_path):
    """checkpoints/StackCube-v1/ee100 (docs/results.md): 2 stacked observations, 15 of the 48 state
    features, ``pd_ee_delta_pos``; the evaluation drives its env in that mode and refuses other settings."""
    head = ROOT / "checkpoints" / "StackCube-v1" / "ee100" / "dp_full_sequence.pt"
    _, ckpt = load_head(head, env_id="StackCube-v1", observation_dim=48, expect={
        "observation_history": 2, "horizon": 16, "action_frame": "absolute", "control_mode": "pd_ee_delta_pos"})
    assert len(ckpt["encoder"]["features"]) == 15
    with pytest.raises(CheckpointError, match="observation_history=2.*observation_history=1"):
        load_head(head, env_id="StackCube-v1", observation_dim=48, expect={"observation_history": 1})
    result = _evaluate(
        "variants=[diffusion_policy]", *EE100_EVALUATION, "episodes=1", "max_steps=16", f"out_dir={tmp_path}",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    (row,) = json.loads((tmp_path / "summary.json").read_text())
    assert row["checkpoint"] == "dp_full_sequence.pt" and row["options"]["policy"]["sampling"]["stride"] == 1
    (episode,) = json.loads((tmp_path / "diffusion_policy.json").read_text())["episodes"]
    assert episode["steps"] == 16 and episode["nfe"] == 2 * 32  # two plans of 8 executed tokens, 32 calls each


def test_the_shipped_turning_head_drives_pd_ee_delta_pose_and_its_plans_are_scored(tmp_path):
    """checkpoints/StackPyramid-v1/ee_pose200: 7-entry actions (displacement, turn, gripper) in a
    ``pd_ee_delta_pose`` env; MCTD's scene graph scores its plans through the turning IK."""
    result = _evaluate(
        "task=stack_pyramid", "checkpoint_dir=checkpoints/StackPyramid-v1/ee_pose200", "task.observation_history=2",
        "task.action_frame=absolute", "task.control_mode=pd_ee_delta_pose", "policy.execution.n_exec=8",
        "rules.commit_through_release=null", "rules.hold_when_satisfied=null", "variants=[diffusion_policy,mctd]",
        "budgets=[1]", "policy.search.max_children=2", "policy.sampling.refine_steps=0", "episodes=1", "max_steps=8",
        f"out_dir={tmp_path}",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert [(r["variant"], r["checkpoint"]) for r in rows] == [("diffusion_policy", "dp_full_sequence.pt")] * 1 + [
        ("mctd", "dp_full_sequence.pt")]
    for name in ("diffusion_policy", "mctd_b1"):
        (episode,) = json.loads((tmp_path / f"{name}.json").read_text())["episodes"]
        assert episode["steps"] == 8 and episode["actions"] == 8


@pytest.mark.parametrize("head", ["random_all", "stage"])
def test_the_shipped_ee_forcing_heads_plan_segment_by_segment(tmp_path, head):
    """checkpoints/StackCube-v1/ee100/df_{random_all,stage}.pt: the per-token-level heads of the same recipe
    (independent and stage-aligned levels), planned by ``df`` (one segment at a time, the rest of the window at
    the boundary level) as their results were measured."""
    result = _evaluate(
        "variants=[df]", f"heads.df={head}", *EE100_EVALUATION, "episodes=1", "max_steps=16", f"out_dir={tmp_path}",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    (row,) = json.loads((tmp_path / "summary.json").read_text())
    assert row["checkpoint"] == f"df_{head}.pt" and row["variant"] == "df"
    (episode,) = json.loads((tmp_path / "df.json").read_text())["episodes"]
    # two plans of 8 executed tokens: the coarse pass T -> 250 (24 of the 32 levels, for the stage boundaries),
    # then one segment from the frontier (at least the 8 executed tokens) on the 8 levels from 250 to 0
    assert episode["steps"] == 16 and episode["nfe"] == 2 * (24 + 8)


def test_checkpoint_with_an_unknown_action_frame_is_refused(tmp_path):
    import torch

    ckpt = torch.load(CKPT / "df_stage.pt", weights_only=False)
    ckpt["action_frame"] = "polar"
    torch.save(ckpt, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="action_frame 'polar'"):
        load_head(tmp_path / "bad.pt", env_id="StackCube-v1", observation_dim=48)


def test_plot_accepts_bounds_a_hair_past_the_estimate(tmp_path):
    # summaries written before the Wilson fix carry a low bound of 3.5e-18 at 0 successes
    from forge_tree.evaluation.report import plot_success

    row = dict(task="PickCube-v1", variant="mctd", budget=16, success=0.0, success_ci_low=3.5e-18,
               success_ci_high=0.037, plan_time_mean_s=0.3)
    plot_success([row, {**row, "variant": "diffusion_policy", "budget": None}], tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 0


def _write_fake_run(
    directory: Path, seeds: list[int], successes: list[bool], *, eta: float = 0.0, variant: str = "mctd", **policy
) -> None:
    from forge_tree.evaluation.report import write_run

    episodes = [
        {"seed": s, "success_any": ok, "success_end": ok, "steps": 10, "actions": 10, "nfe": 20,
         "plan_times": [0.1, 0.3], "collisions": 0, "terminal_error": 0.01 if ok else 0.1, "relation_sat": 1.0}
        for s, ok in zip(seeds, successes)
    ]
    summary = {"task": "StackCube-v1", "variant": variant, "budget": 16 if variant == "mctd" else None,
               "checkpoint": "h.pt", **summarize_episodes(episodes),
               "options": {"policy": {"eta": eta, "n_exec": 32, **policy}, "max_steps": 200}}
    write_run(directory, "mctd_b16" if variant == "mctd" else variant, summary, episodes)


def _merge(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "merge_results.py"), *args],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_merge_results_pools_episodes_of_split_runs(tmp_path):
    _write_fake_run(tmp_path / "a", [100000, 100001], [True, False])
    _write_fake_run(tmp_path / "b", [100002, 100003, 100004], [True, True, False])
    result = _merge(str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m"))
    assert result.returncode == 0, result.stderr[-3000:]
    [row] = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert row["episodes"] == 5 and row["success"] == pytest.approx(3 / 5)
    low, high = wilson_interval(3, 5)
    assert (row["success_ci_low"], row["success_ci_high"]) == pytest.approx((low, high))
    pooled = json.loads((tmp_path / "m" / "mctd_b16.json").read_text())["episodes"]
    assert [e["seed"] for e in pooled] == [100000, 100001, 100002, 100003, 100004]


def test_merge_results_ignores_options_the_variant_does_not_read(tmp_path):
    _write_fake_run(tmp_path / "a", [100000], [True], diffusion_policy_eta=1.0)
    _write_fake_run(tmp_path / "b", [100001], [False], diffusion_policy_eta=0.0)  # MCTD never reads it
    assert _merge(str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m")).returncode == 0
    for name in ("c", "d"):  # the baseline does read it
        _write_fake_run(tmp_path / name, [100002 + (name == "d")], [True], variant="diffusion_policy",
                        diffusion_policy_eta=1.0 if name == "c" else 0.0)
    result = _merge(str(tmp_path / "c"), str(tmp_path / "d"), "--out", str(tmp_path / "n"))
    assert result.returncode != 0 and "diffusion_policy_eta: 0.0 vs 1.0" in result.stderr


def test_compare_runs_counts_discordant_seeds_and_the_sign_test(tmp_path):
    _write_fake_run(tmp_path / "a", [1, 2, 3, 4], [True, True, True, False])
    _write_fake_run(tmp_path / "b", [1, 2, 3, 4], [False, False, False, True], variant="diffusion_policy")
    result = subprocess.run([sys.executable, str(ROOT / "recipes" / "compare_runs.py"), str(tmp_path / "a"),
                             str(tmp_path / "b")], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "| 4 | 3 | 1 | 0.625 |" in result.stdout  # 4 common seeds, 3 vs 1: p = 2 * (1 + 4) / 16
    assert "| 4 | 3 | 3 | - | - | 1 2 3 |" in result.stdout  # the fake episodes carry no best_terminal_error


def test_compare_runs_takes_the_run_files_of_one_out_dir(tmp_path):
    """evaluate.py writes every variant of one call into its out_dir: the files compare, the directory is refused."""
    _write_fake_run(tmp_path / "both", [1, 2, 3, 4], [True, True, True, False])
    _write_fake_run(tmp_path / "both", [1, 2, 3, 4], [False, False, False, True], variant="diffusion_policy")
    runs = sorted(p for p in (tmp_path / "both").glob("*.json") if p.name != "summary.json")
    assert len(runs) == 2
    compare = [sys.executable, str(ROOT / "recipes" / "compare_runs.py")]
    result = subprocess.run(compare + [str(p) for p in runs], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "| 4 | 1 | 3 | 0.625 |" in result.stdout  # diffusion_policy.json first: 1 against 3
    refused = subprocess.run(compare + [str(tmp_path / "both")], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert refused.returncode != 0 and "found 2: name the file instead" in refused.stderr


def test_merge_results_refuses_repeated_seeds(tmp_path):
    _write_fake_run(tmp_path / "a", [100000, 100001], [True, False])
    _write_fake_run(tmp_path / "b", [100001], [True])
    result = _merge(str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m"))
    assert result.returncode != 0 and "repeats seeds [100001]" in result.stderr
    assert not (tmp_path / "m").exists()


def test_no_scene_graph_ablation_keeps_the_grid_without_guidance():
    grid = {"lengths": [64], "start_window": 0, "strides": [4], "guidance": [0.0, 1.0], "temperatures": [1.0, 0.5]}
    common = dict(env_id="StackCube-v1", observation_dim=48, execution={"n_exec": 32}, search={"meta_actions": grid})
    full = make_policy("mctd", CKPT / "df_stage.pt", scene_builder=lambda scene, text: None, scorer=PlanScorer(),
                       **common)
    ablation = make_policy("mctd_no_scene_graph", CKPT / "df_stage.pt", scorer=PlanScorer(), **common)
    assert full.replanner.planner.meta_actions.guidance == (0.0, 1.0) and full.scorer is not None
    assert ablation.replanner.planner.meta_actions.guidance == (0.0, 0.0) and ablation.scorer is None
    assert grid["guidance"] == [0.0, 1.0]  # the caller's options are not modified
    with pytest.raises(ValueError, match="'mctd' plans with a scorer"):
        make_policy("mctd", CKPT / "df_stage.pt", **common)


def test_a_rule_that_reads_the_scene_gives_every_variant_the_scene_builder():
    def scene_fn(scene, text):
        return None

    for variant in ("diffusion_policy", "mctd_no_scene_graph"):
        for rule in (HoldWhenSatisfied(), CommitToGoal(extra=4)):
            plain = make_policy(variant, CKPT / "dp_full_sequence.pt", env_id="StackCube-v1", observation_dim=48,
                                scene_builder=scene_fn, rules=[CommitThroughRelease()])
            reading = make_policy(variant, CKPT / "dp_full_sequence.pt", env_id="StackCube-v1", observation_dim=48,
                                  scene_builder=scene_fn, rules=[rule])
            assert plain.scene_builder is None and "scene" not in plain.in_keys
            assert reading.scene_builder is scene_fn and "scene" in reading.in_keys and reading.rules == (rule,)
            assert reading.scorer is None  # the planner itself still plans without a scorer


def test_rules_from_a_config_judge_the_scene_as_the_planner_does():
    scorer = PlanScorer.from_weights({"approach": 10.0})
    release, goal, hold = make_rules(
        {"commit_through_release": {}, "commit_to_goal": {"extra": 2}, "hold_when_satisfied": {}}, scorer=scorer
    )
    assert release.extra == 4 and goal.extra == 2 and goal.progress == 0.01  # the library's defaults
    assert goal.scorer is scorer and hold.tolerances is scorer.tolerances
    assert make_rules({"commit_through_release": None, "hold_when_satisfied": None}, scorer=scorer) == []
    with pytest.raises(ValueError, match="rules.commit_to_goal: .*unexpected keyword argument 'extrra'"):
        make_rules({"commit_to_goal": {"extrra": 2}}, scorer=scorer)


class _NoisyPolicy:
    """Random joint targets from its own generator; remembers each episode's actions."""

    def __init__(self) -> None:
        self.generator = torch.Generator().manual_seed(123)
        self.episodes: list[list[torch.Tensor]] = []

    def reset(self, env_ids=None) -> None:
        self.episodes.append([])

    def manual_seed(self, seed: int) -> None:
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, td):
        action = 0.01 * torch.randn(td.batch_size.numel(), 8, generator=self.generator)
        self.episodes[-1].append(action)
        td.set("action", action.reshape(*td.batch_size, 8))
        return td


@pytest.mark.parametrize("policy_seed", [0, None])
def test_policy_seed_makes_an_episode_independent_of_the_ones_before(policy_seed):
    from forge_tree.envs.maniskill import ManiSkillEnv
    from forge_tree.evaluation.runner import run_episodes

    def make_env():
        return ManiSkillEnv("PickCube-v1", max_episode_steps=3, terminate_on_success=False)

    def actions(num_episodes: int, seed: int) -> list[torch.Tensor]:
        policy = _NoisyPolicy()
        run_episodes(make_env, policy, num_episodes=num_episodes, seed=seed, max_steps=3, policy_seed=policy_seed)
        return [torch.cat(episode) for episode in policy.episodes]

    whole, split = actions(2, 100000), actions(1, 100001)
    assert not torch.equal(whole[0], whole[1])
    # the second episode of a whole run is the first of a run started at its seed, only when reseeded
    assert torch.equal(whole[1], split[0]) == (policy_seed is not None)


def test_merge_results_refuses_runs_made_with_other_options(tmp_path):
    _write_fake_run(tmp_path / "a", [100000], [True], eta=0.0)
    _write_fake_run(tmp_path / "b", [100001], [True], eta=1.0)
    result = _merge(str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m"))
    assert result.returncode != 0 and "options.policy.eta: 1.0 vs 0.0" in result.stderr
    assert not (tmp_path / "m").exists()
