"""The evaluation's configs: one source of defaults (the library), each task's chosen settings in its
task file, the command line over both. No simulator: the configs are composed, not run."""
from __future__ import annotations

import dataclasses
import importlib.util
import re
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from forge_tree.evaluation.factory import make_rules
from forge_tree.evaluation.settings import evaluation_settings
from forge_tree.modules.policy.options import ExecutionOptions, SamplingOptions, SearchOptions
from forge_tree.modules.scene.options import PredicateOptions, RolloutDynamics
from forge_tree.modules.scene.scorer import DEFAULT_WEIGHTS, PlanScorer

ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = ROOT / "recipes" / "config"
TASK_FILES = sorted((CONFIG_DIR / "task").glob("*.yaml"))
EVALUATED = ("stack_cube", "stack_pyramid", "peg_insertion_side", "plug_charger", "pick_cube")
EE_TASKS = ("stack_cube_ee", "pick_cube_ee", "stack_pyramid_ee", "peg_insertion_side_ee")  # preset=<name>'s demos


def _evaluate_module():
    name = "forge_tree_evaluate_recipe"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "recipes" / "evaluate.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)  # stores the library's defaults in hydra's ConfigStore
    return sys.modules[name]


def _config(*overrides: str):
    """The settings evaluate.py runs with for these command-line overrides."""
    recipe = _evaluate_module()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose(config_name="evaluate", overrides=list(overrides))
    keys = [o.split("=", 1)[0].lstrip("+~") for o in overrides if not o.startswith("task=")]
    return recipe.with_task_settings(cfg, keys)


def test_every_task_has_a_file_for_training_and_evaluation():
    names = {path.stem for path in TASK_FILES}
    assert set(EVALUATED) <= names
    for stem in EVALUATED:
        task = OmegaConf.load(CONFIG_DIR / "task" / f"{stem}.yaml")
        assert task.kind == "demos" and task.demo_dir == f"data/demos/{task.name}"  # what df_train reads
        assert "evaluate" in task


def test_the_policy_s_defaults_are_the_library_s_and_no_config_restates_them():
    cfg = _config("task=plug_charger")  # a task file that changes nothing
    assert OmegaConf.to_container(cfg.policy.execution) == dataclasses.asdict(ExecutionOptions())
    assert OmegaConf.to_container(cfg.policy.sampling) == {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(SamplingOptions()).items()
    }
    search = OmegaConf.to_container(cfg.policy.search)
    assert search["num_simulations"] == SearchOptions().num_simulations and search["meta_actions"]["lengths"] == [64]
    assert OmegaConf.to_container(cfg.weights) == DEFAULT_WEIGHTS
    evaluate_yaml = OmegaConf.load(CONFIG_DIR / "evaluate.yaml")
    assert set(evaluate_yaml.policy) == {"seed"} and "weights" not in evaluate_yaml  # the library's, not restated
    for path in TASK_FILES:  # a task file states only what its task chose differently
        settings = OmegaConf.load(path).get("evaluate") or {}
        for group, cls in (("execution", ExecutionOptions), ("sampling", SamplingOptions), ("search", SearchOptions)):
            chosen = (settings.get("policy") or {}).get(group) or {}
            for key, value in chosen.items():
                assert value != getattr(cls(), key), f"{path.name}: policy.{group}.{key} restates the default"


@pytest.mark.parametrize("stem", EVALUATED)
def test_each_task_s_settings_are_options_the_library_knows(stem):
    name = OmegaConf.load(CONFIG_DIR / "task" / f"{stem}.yaml").name
    cfg = _config(f"task={stem}")
    recipe = _evaluate_module()
    assert cfg.env_id == name
    for variant in cfg.variants:
        options = recipe._policy_options(cfg, variant)
        ExecutionOptions(**options["execution"]), SamplingOptions(**options["sampling"])
        SearchOptions(**options["search"])
    PredicateOptions(**cfg.predicates), RolloutDynamics(**cfg.dynamics)
    scorer = PlanScorer.from_weights(OmegaConf.to_container(cfg.weights))
    make_rules(OmegaConf.to_container(cfg.rules), scorer=scorer)


def test_the_ee_task_files_carry_their_preset_s_demos_and_their_shipped_head_s_settings():
    for stem in EE_TASKS:
        task = OmegaConf.load(CONFIG_DIR / "task" / f"{stem}.yaml")
        preset = OmegaConf.load(CONFIG_DIR / "preset" / f"{stem}.yaml")
        assert {"override /task": stem} in OmegaConf.to_container(preset.defaults)  # df_train preset=<stem> trains on it
        assert task.control_mode.startswith("pd_ee_delta_pos") and task.observation_history == 2
        assert task.demo_dir.startswith(f"data/demos/{task.name}-ee-")
    cube = _config("task=stack_cube_ee")
    assert cube.env_id == "StackCube-v1" and cube.checkpoint_dir == "checkpoints/StackCube-v1/ee100"
    assert cube.ranking.value == "checkpoints/StackCube-v1/ee100/plan_value.pt" and not cube.ranking.predicates
    assert cube.policy.execution.n_exec == 8 and cube.policy.sampling.stride == 1 and cube.heads.best_of_n == "full_sequence"
    assert cube.rules.commit_through_release is None and cube.rules.hold_when_satisfied is None
    assert cube.task.control_mode == "pd_ee_delta_pos" and cube.task.action_frame == "absolute"
    pick = _config("task=pick_cube_ee")
    assert pick.env_id == "PickCube-v1" and pick.ranking.value.startswith("checkpoints/PickCube-v1/ee100/")
    assert _evaluate_module()._policy_options(pick, "diffusion_policy")["sampling"]["eta"] == 1.0
    assert _config("task=stack_pyramid_ee").task.control_mode == "pd_ee_delta_pose"
    for stem in ("stack_cube_ee", "pick_cube_ee", "stack_pyramid_ee"):  # what they name is shipped
        cfg = _config(f"task={stem}")
        assert (ROOT / cfg.checkpoint_dir / cfg.checkpoints.full_sequence).is_file()
        assert (ROOT / cfg.ranking.value).is_file()


def test_a_task_brings_its_chosen_settings():
    pyramid = _config("task=stack_pyramid")
    assert pyramid.env_id == "StackPyramid-v1" and pyramid.checkpoint_dir == "checkpoints/StackPyramid-v1/demos205"
    assert pyramid.heads.mctd == "full_sequence" and pyramid.heads.diffusion_policy == "full_sequence"
    assert pyramid.policy.sampling.refine_steps == 15 and pyramid.policy.sampling.eta == 1.0
    assert pyramid.rules.commit_to_goal is None and pyramid.rules.hold_when_satisfied == {}
    peg = _config("env_id=PegInsertionSide-v1")  # env_id finds the task's file
    assert peg.rules.commit_to_goal == {} and peg.weights.approach == 10.0 and peg.policy.sampling.refine_steps == 15
    assert peg.checkpoint_dir == "checkpoints/PegInsertionSide-v1" and peg.task.name == "PegInsertionSide-v1"
    cube = _config("task=stack_cube")
    assert OmegaConf.to_container(cube.ranking) == {
        "predicates": {"on_top_horizontal_tolerance": 0.01}, "dynamics": {"tracking_gain": 0.4}, "weights": {},
        "value": None,  # evaluate.yaml's: no learned plan value ranks
    }
    pick = _config("task=pick_cube")
    assert pick.rules.commit_through_release is None and pick.variant_policy.diffusion_policy.sampling.eta == 0.0
    assert _evaluate_module()._policy_options(pick, "diffusion_policy")["sampling"]["eta"] == 0.0
    assert _evaluate_module()._policy_options(pick, "mctd")["sampling"]["eta"] == 1.0


@pytest.mark.parametrize(
    "override",
    [f"task={stem}" for stem in EVALUATED + EE_TASKS] + ["env_id=PegInsertionSide-v1", "env_id=PushCube-v1"],
)
def test_the_library_composes_the_settings_evaluate_py_runs_with(override):
    """``evaluation_settings`` (``from_checkpoint``'s defaults) is what hydra and evaluate.py compose."""
    key, value = override.split("=")
    ours = evaluation_settings(value) if key == "task" else evaluation_settings(env_id=value)
    assert OmegaConf.to_container(ours, resolve=True) == OmegaConf.to_container(_config(override), resolve=True)


def test_the_command_line_has_the_last_word():
    cfg = _config("task=stack_cube", "policy.sampling.refine_steps=3", "+ranking.dynamics.tracking_gain=0.3",
                  "rules.hold_when_satisfied=null", "out_dir=/tmp/x")
    assert cfg.policy.sampling.refine_steps == 3 and cfg.ranking.dynamics.tracking_gain == 0.3
    assert cfg.ranking.predicates.on_top_horizontal_tolerance == 0.01  # the task's, where the command line says nothing
    assert cfg.rules.hold_when_satisfied is None and cfg.out_dir == "/tmp/x"
    with pytest.raises(ValueError, match="env_id=PickCube-v1 is not the task file's StackCube-v1"):
        _config("task=stack_cube", "env_id=PickCube-v1")


def test_make_demo_needs_at_most_two_overrides():
    makefile = (ROOT / "Makefile").read_text()
    (line,) = [line for line in makefile.splitlines() if "recipes/evaluate.py" in line and "demo" in line]
    overrides = [arg for arg in line.split("recipes/evaluate.py", 1)[1].split() if "=" in arg]
    assert "task=pick_cube_ee" in overrides and len([o for o in overrides if not o.startswith("task=")]) <= 2
    assert not re.search(r"policy\.|ranking\.|heads\.", line)  # the task's file carries its settings


def test_the_equal_compute_baselines_run_once_on_mctd_s_head():
    recipe = _evaluate_module()
    cfg = _config("task=stack_cube", "variants=[diffusion_policy,best_of_n,random_of_n,mctd]", "budgets=[1,16]")
    assert recipe._runs(cfg) == [
        ("diffusion_policy", None), ("best_of_n", None), ("random_of_n", None), ("mctd", 1), ("mctd", 16),
    ]
    assert cfg.heads.best_of_n == cfg.heads.random_of_n == cfg.heads.mctd == "full_sequence"  # the task's MCTD head
    assert _config("task=plug_charger").heads.best_of_n == "stage"  # evaluate.yaml's MCTD head
    options = recipe._policy_options(cfg, "best_of_n")
    assert options["search"]["candidates"] is None  # N: matched to MCTD's plan NFE
    # a run's identity: the options its planner reads (MCTD's without the baselines' N)
    assert "candidates" not in recipe._options_read(options, "mctd")["search"]
    assert recipe._options_read(options, "best_of_n")["search"]["candidates"] is None
    assert "search" not in recipe._options_read(options, "diffusion_policy")
