"""The evaluation factory refuses a head its settings cannot run, before any episode."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl.envs import Compose, InitTracker, TransformedEnv

from forge_tree.envs.history import observation_history
from forge_tree.evaluation.factory import (
    CheckpointError,
    from_checkpoint,
    head_settings,
    load_head,
    make_policy,
    make_rules,
)
from forge_tree.evaluation.settings import evaluation_settings, policy_options, ranking_overrides, rule_options
from forge_tree.modules.diffusion.heads import build_head, head_config
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.policy.options import ExecutionOptions, SamplingOptions, SearchOptions, options_from
from forge_tree.modules.scene.scorer import PlanScorer
from forge_tree.training.checkpoint import save_checkpoint


def _checkpoint(tmp_path, *, history=2, frame="relative", horizon=16, control_mode=None, action_dim=8):
    head = build_head({"kind": "unet", "context_dim": 48 * history, "horizon": horizon, "widths": [8, 16],
                       "action_dim": action_dim})
    stats = Normalizer(torch.zeros(action_dim), torch.ones(action_dim)).state_dict()
    obs = Normalizer(torch.zeros(48), torch.ones(48)).state_dict()
    return save_checkpoint(tmp_path / "head.pt", {
        "model": head.state_dict(), "model_config": head_config(head), "action_frame": frame,
        "normalization": {"action": stats, "observation": obs},
        "encoder": {"kind": "state", "observation_dim": 48, "history": history},
        "config": {"task": {"name": "StackCube-v1"}},
        **({} if control_mode is None else {"control_mode": control_mode}),
    })


def test_a_head_trained_as_the_settings_ask_loads(tmp_path):
    path = _checkpoint(tmp_path)
    head, ckpt = load_head(path, env_id="StackCube-v1", observation_dim=48,
                           expect={"observation_history": 2, "action_frame": "relative", "horizon": 16})
    assert head_settings(head, ckpt) == {
        "observation_history": 2, "horizon": 16, "action_frame": "relative", "control_mode": "pd_joint_pos"
    }
    load_head(path, env_id="StackCube-v1", observation_dim=48, expect={"horizon": None})  # None: not checked


@pytest.mark.parametrize(
    "expect, message",
    [
        ({"observation_history": 1}, "trained with observation_history=2; the policy's settings ask for observation_history=1"),
        ({"action_frame": "absolute"}, "action_frame='relative'; the policy's settings ask for action_frame='absolute'"),
        ({"horizon": 64, "observation_history": 2}, "horizon=16; the policy's settings ask for horizon=64"),
    ],
)
def test_a_head_trained_otherwise_is_refused_naming_both(tmp_path, expect, message):
    path = _checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match=str(path).replace(".", r"\.") + " was .*" + message.replace("(", r"\(")):
        load_head(path, env_id="StackCube-v1", observation_dim=48, expect=expect)


def test_make_policy_checks_the_execution_horizon_before_building(tmp_path):
    path = _checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="horizon=16; the policy's settings ask for horizon=32"):
        make_policy("diffusion_policy", path, env_id="StackCube-v1", observation_dim=48, execution={"horizon": 32, "n_exec": 8})
    policy = make_policy("diffusion_policy", path, env_id="StackCube-v1", observation_dim=48,
                         execution={"n_exec": 8}, expect={"observation_history": 2})
    assert policy.encoder.context_dim == 96


def test_an_ee_displacement_head_builds_a_policy_of_its_action_space(tmp_path):
    path = _checkpoint(tmp_path, frame="absolute", control_mode="pd_ee_delta_pos", action_dim=4)
    with pytest.raises(CheckpointError, match="control_mode='pd_ee_delta_pos'; the policy's settings ask for control_mode='pd_joint_pos'"):
        load_head(path, env_id="StackCube-v1", observation_dim=48, expect={"control_mode": "pd_joint_pos"})
    policy = make_policy("diffusion_policy", path, env_id="StackCube-v1", observation_dim=48, execution={"n_exec": 8},
                         sampling={"num_inference_steps": 4, "stride": 1})
    assert policy.control_mode == "pd_ee_delta_pos"
    td = policy(TensorDict(observation=torch.zeros(1, 2, 48), batch_size=[1]))
    assert td["action"].shape == (1, 4) and td["action"].abs().max() <= 1.0


def test_a_head_whose_actions_do_not_fit_its_control_mode_is_refused(tmp_path):
    path = _checkpoint(tmp_path, frame="absolute", control_mode="pd_joint_pos", action_dim=4)
    with pytest.raises(CheckpointError, match="has 4-D actions; its control mode pd_joint_pos has 8-D actions"):
        load_head(path, env_id="StackCube-v1", observation_dim=48)
    path = _checkpoint(tmp_path, frame="absolute", control_mode="pd_joint_vel")
    with pytest.raises(CheckpointError, match="drives control_mode 'pd_joint_vel'"):
        load_head(path, env_id="StackCube-v1", observation_dim=48)


def test_an_unknown_head_setting_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"unknown head setting\(s\) \['history'\]"):
        load_head(_checkpoint(tmp_path), env_id="StackCube-v1", observation_dim=48, expect={"history": 2})


def test_the_equal_compute_baselines_sample_n_and_best_of_n_ranks_by_the_ranker(tmp_path):
    from forge_tree.modules.planning.replanners import BestOfNReplanner
    from forge_tree.modules.scene.scorer import PlanScorer

    path, scorer = _checkpoint(tmp_path), PlanScorer()
    ranker = scorer.replace(weights={"collision": 0.0})
    options = dict(env_id="StackCube-v1", observation_dim=48, execution={"n_exec": 8}, scene_builder=lambda s, i: None)
    best = make_policy("best_of_n", path, scorer=scorer, ranker=ranker, **options)
    assert isinstance(best.replanner, BestOfNReplanner) and best.replanner.select == "best"
    assert best.replanner.candidates == 8 and best.ranker is ranker  # one MCTD decision's plan NFE, the library's grid
    rand = make_policy("random_of_n", path, scorer=scorer, ranker=ranker, search={"candidates": 3}, **options)
    assert rand.replanner.select == "random" and rand.replanner.candidates == 3 and rand.scorer is rand.ranker is None
    with pytest.raises(ValueError, match="plans with a scorer"):
        make_policy("best_of_n", path, **options)


def test_a_plan_value_file_ranks_best_of_n_without_a_scorer_and_one_of_another_task_is_refused(tmp_path):
    from forge_tree.modules.planning.plan_value import PlanValue
    from forge_tree.training.plan_value import PlanValueMismatch, save_plan_value

    path, scorer = _checkpoint(tmp_path), PlanScorer()
    options = dict(env_id="StackCube-v1", observation_dim=48, execution={"n_exec": 8}, scene_builder=lambda s, i: None,
                   scorer=scorer)
    value = save_plan_value(tmp_path / "q.pt", PlanValue(96, 16, 8), env_id="StackCube-v1")
    best = make_policy("best_of_n", path, ranker=value, **options)
    assert isinstance(best.ranker, PlanValue) and best.scorer is None and "scene" not in best.in_keys
    searched = make_policy("mctd", path, ranker=str(value), **options)
    assert isinstance(searched.ranker, PlanValue) and searched.scorer is scorer  # the scorer still guides MCTD
    other = save_plan_value(tmp_path / "pick.pt", PlanValue(96, 16, 8), env_id="PickCube-v1")
    with pytest.raises(PlanValueMismatch, match=r"env_id 'PickCube-v1' \(the policy's: 'StackCube-v1'\)"):
        make_policy("best_of_n", path, ranker=other, **options)
    wider = save_plan_value(tmp_path / "wide.pt", PlanValue(48, 16, 8), env_id="StackCube-v1")
    with pytest.raises(PlanValueMismatch, match=r"context_dim 48 \(the policy's: 96\)"):
        make_policy("best_of_n", path, ranker=wider, **options)
    with pytest.raises(CheckpointError, match="plan value not found: .*missing.pt"):
        make_policy("best_of_n", path, ranker=tmp_path / "missing.pt", **options)


def test_the_scene_free_search_ranks_by_a_plan_value_and_reads_no_scene(tmp_path):
    from forge_tree.modules.planning.plan_value import PlanValue
    from forge_tree.training.plan_value import save_plan_value

    path, scorer = _checkpoint(tmp_path), PlanScorer()
    options = dict(env_id="StackCube-v1", observation_dim=48, execution={"n_exec": 8}, scene_builder=lambda s, i: None,
                   scorer=scorer)
    value = save_plan_value(tmp_path / "q.pt", PlanValue(96, 16, 8), env_id="StackCube-v1")
    free = make_policy("mctd_no_scene_graph", path, ranker=str(value), **options)
    assert isinstance(free.ranker, PlanValue) and free.scorer is None and "scene" not in free.in_keys
    assert set(free.replanner.planner.meta_actions.guidance) == {0.0}
    dropped = make_policy("mctd_no_scene_graph", path, ranker=scorer.replace(weights={"collision": 0.0}), **options)
    assert dropped.ranker is None and dropped.scorer is None  # a scorer ranker is a scene graph: not this variant's


def test_ranking_value_is_refused_beside_scorer_overrides_and_unknown_ranking_keys_are_named():
    from omegaconf import OmegaConf

    from forge_tree.evaluation.settings import ranking_value

    settings = OmegaConf.create({"ranking": {"value": "q.pt", "weights": {}, "predicates": {}, "dynamics": {}}})
    assert ranking_value(settings) == "q.pt" and ranking_overrides(settings) == {}
    settings.ranking.weights = {"collision": 0.0}
    with pytest.raises(ValueError, match=r"ranking.value ranks by a learned plan value.*\['weights'\]"):
        ranking_value(settings)
    with pytest.raises(ValueError, match=r"unknown group\(s\) \['values'\]"):
        ranking_overrides(OmegaConf.create({"ranking": {"values": "q.pt"}}))


# ------------------------------------------------------------------------------ from_checkpoint
def _head_in(directory, **options):
    directory.mkdir(exist_ok=True)
    return _checkpoint(directory, **options)


def test_from_checkpoint_reads_the_env_and_takes_the_evaluation_s_settings(tmp_path, drift_env):
    path = _head_in(tmp_path, history=1, horizon=64)
    env = TransformedEnv(drift_env(48, env_id="StackCube-v1", control_mode="pd_joint_pos"), InitTracker())
    settings = evaluation_settings(env_id="StackCube-v1")  # what `evaluate.py task=stack_cube` runs with
    expected = policy_options(settings, "diffusion_policy")
    policy = from_checkpoint(path, env=env, rules=(), sampling={"num_inference_steps": 4, "stride": 1})
    assert policy.encoder.context_dim == 48 and policy.observation_history == 1 and policy.episode_resets == "auto"
    assert policy.execution == options_from(ExecutionOptions, expected["execution"])
    assert policy.sampling == options_from(SamplingOptions, {**expected["sampling"], "num_inference_steps": 4,
                                                             "stride": 1})  # a mapping changes those fields only
    rollout = env.rollout(2, policy)
    assert rollout["action"].shape == (1, 2, 8) and rollout["planner_nfe"][0, 0] == 4

    evaluated = from_checkpoint(path, env=env, variant="mctd")
    expected = policy_options(settings, "mctd")
    assert evaluated.search == options_from(SearchOptions, expected["search"]) and evaluated._seed == expected["seed"]
    assert [type(r) for r in evaluated.rules] == [
        type(r) for r in make_rules(rule_options(settings), scorer=PlanScorer())
    ]
    assert evaluated.scorer is not None and (evaluated.ranker is not None) == bool(ranking_overrides(settings))


def test_from_checkpoint_takes_the_last_dim_of_a_history_and_refuses_another_history(tmp_path, drift_env):
    stacked = TransformedEnv(drift_env(48, env_id="StackCube-v1"), Compose(observation_history(2), InitTracker()))
    policy = from_checkpoint(_head_in(tmp_path / "h2", history=2, horizon=64), env=stacked, rules=())
    assert policy.observation_history == 2 and policy.encoder.context_dim == 96
    with pytest.raises(CheckpointError, match=r"trained with observation_history=1; the policy's settings ask for observation_history=2 "
                       r"\(an env stacks 1 observations with TransformedEnv\(env, forge_tree.envs.observation_history\(1\)\)\)"):
        from_checkpoint(_head_in(tmp_path / "h1", history=1, horizon=64), env=stacked)


def test_from_checkpoint_refuses_an_env_the_head_was_not_trained_for(tmp_path, drift_env):
    path = _head_in(tmp_path, history=1, horizon=64)
    with pytest.raises(CheckpointError, match="expects 48-D observations, StackCube-v1 gives 40"):
        from_checkpoint(path, env=drift_env(40, env_id="StackCube-v1"))
    with pytest.raises(CheckpointError, match="trained with control_mode='pd_joint_pos'; the policy's settings ask for control_mode='pd_ee_delta_pos'"):
        from_checkpoint(path, env=drift_env(48, env_id="StackCube-v1", control_mode="pd_ee_delta_pos"))
    with pytest.raises(ValueError, match="cannot read the task from a DriftEnv: give env_id="):
        from_checkpoint(path, env=drift_env(48))
    with pytest.raises(CheckpointError, match="trained on StackCube-v1, not PickCube-v1"):
        from_checkpoint(path, env=drift_env(48), env_id="PickCube-v1")
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['observation_dim'\]"):
        from_checkpoint(path, env=drift_env(48, env_id="StackCube-v1"), observation_dim=48)
