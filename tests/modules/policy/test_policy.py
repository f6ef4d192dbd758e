from __future__ import annotations

import logging
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.diffusion.encoders import StateEncoder
from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionSpace
from forge_tree.modules.planning.plan_value import PlanValue
from forge_tree.modules.planning.plan_window import PlanWindow, predicted_boundaries, shift_window
from forge_tree.modules.policy import (
    WHOLE_WINDOW_GRID,
    CommitThroughRelease,
    CommitToGoal,
    ExecutionOptions,
    ExecutionRule,
    ForgeTreePolicy,
    HoldWhenSatisfied,
    SamplingOptions,
    SearchOptions,
    env_seed,
    make_replanner,
    matched_candidates,
)
from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene.options import PredicateOptions
from forge_tree.modules.scene.scorer import PlanScorer
from forge_tree.modules.scene.terms import ScoreTerm
from forge_tree.modules.diffusion.schedules import CosineSchedule

D_OBS, L, N_EXEC, STEPS = 10, 32, 4, 8
HOME = (0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.8, 0.0)
# the evaluation's variants as the policy's parts: a planner, and a scorer where one guides
VARIANTS = ("diffusion_policy", "df", "mctd", "mctd_no_scene_graph", "best_of_n", "random_of_n")
GRID = MetaActionSpace(lengths=(8,), strides=(4,), guidance=(0.0, 1.0), start_window=8)


def tiny_head(seed: int = 0, context_dim: int = D_OBS) -> DiffusionHead:
    torch.manual_seed(seed)
    return DiffusionHead(context_dim=context_dim, horizon=L, width=32, depth=1, num_heads=2).eval()


def normalizer(std: float = 0.2) -> Normalizer:
    return Normalizer(torch.tensor(HOME), torch.tensor([std] * 7 + [1.0]))


def scene(n: int) -> TensorDict:
    def rows(*values: float) -> torch.Tensor:
        return torch.tensor(values).expand(n, len(values))

    cube = TensorDict(position=rows(0.05, 0.0, 0.02), orientation=rows(1.0, 0, 0, 0), half_size=rows(0.02, 0.02, 0.02),
                      batch_size=[n])
    return TensorDict(cube=cube, tcp_position=rows(0.0, 0.0, 0.2), tcp_orientation=rows(0.0, 1, 0, 0),
                      gripper_opening=rows(0.08), goal_position=rows(0.0, 0.1, 0.2), batch_size=[n])


def pick_scene_graph(scene_td: TensorDict, instruction: str) -> SceneGraph:
    return SceneGraph.from_scene(scene_td, [Relation("near", "cube", "goal")])


def make_policy(
    variant: str = "df",
    *,
    head: nn.Module | None = None,
    normalizer_: Normalizer | None = None,
    execution: dict | None = None,
    sampling: dict | None = None,
    search: dict | None = None,
    **options,
) -> ForgeTreePolicy:
    """A small policy of ``variant`` (:data:`VARIANTS`): a few tokens per replan, a small grid."""
    sampling = {"num_inference_steps": STEPS, "stride": 2, **(sampling or {})}
    scored = variant in ("mctd", "best_of_n") or (variant == "df" and sampling.get("guidance", 0.0) != 0)
    options.setdefault("scorer", PlanScorer() if scored else None)
    options.setdefault("scene_builder", pick_scene_graph)
    options.setdefault("seed", 0)
    options.setdefault("episode_resets", "manual")  # these tests start episodes with reset(), not with is_init
    if variant in ("best_of_n", "random_of_n"):  # the small grid edits segments: N is given, not matched
        search = {"candidates": 3, **(search or {})}
    return ForgeTreePolicy(
        head if head is not None else tiny_head(), StateEncoder(D_OBS), normalizer_ or normalizer(),
        planner=options.pop("planner", "mctd" if variant.startswith("mctd") else variant),
        execution={"n_exec": N_EXEC, "warm_start_level": 600, **(execution or {})},
        sampling=sampling,
        search={"num_simulations": 2, "max_children": 4, "meta_actions": GRID, **(search or {})},
        **options,
    )


def observation_td(batch: tuple[int, ...], seed: int = 0) -> TensorDict:
    n = math.prod(batch)
    obs = torch.randn(*batch, D_OBS, generator=torch.Generator().manual_seed(seed))
    td = TensorDict(observation=obs, scene=scene(n).reshape(batch), batch_size=batch)
    td.set_non_tensor("instruction", "move the cube to the goal")
    return td


def expected_action(policy: ForgeTreePolicy, token: torch.Tensor) -> torch.Tensor:
    return policy.clip(policy.action_normalizer.denormalize(token))


class CountingHead(nn.Module):
    """The head as an eps-model that counts its network evaluations."""

    def __init__(self, head: DiffusionHead) -> None:
        super().__init__()
        self.inner, self.config, self.calls, self.rows = head, head.config, 0, 0

    def forward(self, x_t, t, context):
        self.calls += 1
        self.rows += x_t.shape[0]
        return self.inner(x_t, t, context)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("batch", [(3,), (2, 1)])
def test_action_shapes_over_batch_dims(variant, batch):
    policy = make_policy(variant)
    td = policy(observation_td(batch))
    assert td["action"].shape == (*batch, 8)
    assert td["planner_nfe"].shape == (*batch, 1)
    assert (td["planner_nfe"] > 0).all()  # every env planned on its first call
    assert len(policy.stats()) == math.prod(batch)


def test_unbatched_input_gives_one_action():
    policy = make_policy("diffusion_policy")
    td = TensorDict(observation=torch.zeros(D_OBS), batch_size=[])
    assert policy(td)["action"].shape == (8,)


@pytest.mark.parametrize("variant", ["df", "mctd"])
def test_committed_tokens_do_not_change_until_the_next_replan(variant):
    policy = make_policy(variant)
    td = observation_td((2,))
    first = policy(td.clone())["action"]
    planned = [policy.plan_window(i) for i in range(2)]
    assert all(w.committed_clean(N_EXEC) and w.pointer == 1 for w in planned)
    torch.testing.assert_close(first, torch.stack([expected_action(policy, w.x[0]) for w in planned]))
    for step in range(1, N_EXEC):
        out = policy(observation_td((2,), seed=step))  # new observations do not touch a committed plan
        assert (out["planner_nfe"] == 0).all()
        for i, window in enumerate(planned):
            now = policy.plan_window(i)
            assert torch.equal(now.x, window.x) and torch.equal(now.t, window.t)
            assert torch.equal(out["action"][i], expected_action(policy, window.x[step]))
    out = policy(observation_td((2,), seed=99))
    assert (out["planner_nfe"] > 0).all()
    assert policy.stats()[0]["replans"] == 2


def test_replan_warm_starts_from_the_remaining_tokens():
    generator = torch.Generator().manual_seed(5)
    # no coarse pass: it would move every noisy token, and this test reads the warm start off the untouched ones
    policy = make_policy("df", generator=generator, seed=None, execution={"warm_start_level": 600},
                         sampling={"boundary_level": None})
    td = observation_td((1,))
    for _ in range(N_EXEC):
        policy(td.clone())
    before = policy.plan_window(0)
    rng_state = generator.get_state()
    policy(td.clone())
    after = policy.plan_window(0)
    # the replan's first draw is the warm-start noise: rebuild the warm start it saw
    expected = shift_window(
        before, N_EXEC, CosineSchedule(), level=600, generator=torch.Generator().set_state(rng_state)
    )
    untouched = after.t > 0  # tokens no segment edit reached keep their warm-start value exactly
    assert untouched[: L - N_EXEC].any() and untouched[L - N_EXEC :].all()
    assert torch.equal(after.x[untouched], expected.x[untouched])
    assert torch.equal(after.t[untouched], expected.t[untouched])
    # old token N_EXEC + i is new token i: still-noisy ones carried over, clean ones re-noised to 600
    old_t, kept = before.t[N_EXEC:], untouched[: L - N_EXEC]
    assert torch.equal(after.x[: L - N_EXEC][kept], before.x[N_EXEC:][kept])
    assert (expected.t[: L - N_EXEC][old_t == 0] == 600).all() and (old_t == 0).any()
    assert (after.t[L - N_EXEC :] == 1000).all()


def test_warm_start_level_zero_carries_the_previous_plan_over():
    # segments of 2 * n_exec: the first replan leaves tokens n_exec..2 n_exec clean for the next one
    policy = make_policy(
        "df", execution={"warm_start_level": 0}, sampling={"segment_lengths": (2 * N_EXEC, 2 * N_EXEC)}
    )
    td = observation_td((1,))
    for _ in range(N_EXEC):
        policy(td.clone())
    before = policy.plan_window(0)
    assert before.committed_clean(2 * N_EXEC)
    for step in range(N_EXEC):
        out = policy(td.clone())
        assert int(out["planner_nfe"]) == 0  # nothing left to denoise in the committed tokens
        assert torch.equal(out["action"][0], expected_action(policy, before.x[N_EXEC + step]))


def test_shift_window_renoises_the_clean_estimate():
    schedule = CosineSchedule()
    x, x0_hat = torch.randn(8, 2), torch.randn(8, 2)
    t = torch.tensor([0, 0, 0, 0, 200, 200, 900, 900])
    new = shift_window(PlanWindow(x, t, x0_hat), 2, schedule, level=600, generator=torch.Generator().manual_seed(1))
    noise = torch.randn(8, 2, generator=torch.Generator().manual_seed(1))
    source = torch.where((t == 0).unsqueeze(-1), x, x0_hat)[2:]
    warm = schedule.q_sample(source, torch.full((6,), 600), noise[:6])
    assert new.t.tolist() == [600, 600, 600, 600, 900, 900, 1000, 1000]
    assert torch.equal(new.x[:4], warm[:4])
    assert torch.equal(new.x[4:6], x[6:])  # noisier than the warm-start level: kept as they are
    assert torch.equal(new.x[6:], noise[6:])


def test_predicted_boundaries_are_last_tokens_before_gripper_switches():
    assert predicted_boundaries(torch.tensor([0.9, 0.8, -0.5, -1.0, -1.0, 0.2])) == [1, 4]
    assert predicted_boundaries(torch.full((5,), -1.0)) == []


@pytest.mark.parametrize(
    "variant, options",
    [
        ("df", dict(sampling=dict(guidance=1e4, temperature=10.0))),
        ("mctd", dict(search=dict(meta_actions=MetaActionSpace(lengths=(8,), strides=(4,), guidance=(1e4,),
                                                                temperatures=(10.0,))))),
    ],
)
def test_actions_stay_inside_joint_limits_under_extreme_guidance(variant, options):
    policy = make_policy(variant, normalizer_=normalizer(std=2.0), **options)
    low, high = policy.action_low, policy.action_high
    raw = []
    for step in range(2 * N_EXEC):
        if step % N_EXEC == 0:
            action = policy(observation_td((2,), seed=step))["action"]
            raw += [policy.action_normalizer.denormalize(policy.plan_window(i).x[:N_EXEC]) for i in range(2)]
        else:
            action = policy(observation_td((2,), seed=step))["action"]
        assert torch.isfinite(action).all()
        assert ((action >= low) & (action <= high)).all()
    raw = torch.cat(raw)
    assert ((raw < low) | (raw > high)).any()  # the clip had work to do


def test_same_seed_same_actions_other_seed_other_actions():
    head = tiny_head()

    def run(seed: int) -> torch.Tensor:
        policy = make_policy("mctd", head=head, seed=seed)
        return torch.stack([policy(observation_td((2,)))["action"] for _ in range(N_EXEC + 2)])

    first = run(3)
    assert torch.equal(first, run(3))
    assert not torch.equal(first, run(4))


@pytest.mark.parametrize("variant", VARIANTS)
def test_nfe_accounting_matches_network_calls(variant):
    head = CountingHead(tiny_head())
    policy = make_policy(variant, head=head)
    spent = 0
    for step in range(2 * N_EXEC):
        spent += int(policy(observation_td((1,), seed=step))["planner_nfe"].sum())
    stats = policy.stats()[0]
    assert stats["replans"] == 2 and stats["actions"] == 2 * N_EXEC
    assert sum(stats["replan_nfe"]) == spent == head.calls
    assert stats["plan_nfe"] == sum(stats["replan_plan_nfe"]) == head.rows  # a call on B plans counts B
    assert stats["nfe_per_action"] == pytest.approx(head.calls / (2 * N_EXEC))
    assert len(stats["replan_time_s"]) == 2 and min(stats["replan_time_s"]) > 0


@pytest.mark.parametrize("stride, steps", [(1, STEPS), (2, STEPS // 2)])
def test_diffusion_policy_spends_one_evaluation_per_ddim_step(stride, steps):
    policy = make_policy("diffusion_policy", sampling={"stride": stride})
    for _ in range(N_EXEC + 1):
        policy(observation_td((1,)))
    assert policy.stats()[0]["replan_nfe"] == [steps, steps]


def test_trace_records_every_decision():
    policy = make_policy("mctd", trace=True)
    policy(observation_td((1,)))
    (trace,) = policy.stats()[0]["traces"]
    decision = trace["decisions"][0]
    assert trace["step"] == 0 and trace["nfe"] == policy.stats()[0]["replan_nfe"][0]
    assert sum(child["chosen"] for child in decision["children"]) == 1
    assert "satisfaction" in decision["children"][0]["breakdown"]


def test_nan_observation_is_refused_naming_the_key():
    policy = make_policy("diffusion_policy")
    td = observation_td((2,))
    td["observation"][1, 3] = float("nan")
    with pytest.raises(ValueError, match="'observation'"):
        policy(td)
    policy.set_keys(observation="state")
    bad = TensorDict(state=torch.full((1, D_OBS), float("nan")), batch_size=[1])
    with pytest.raises(ValueError, match="'state'"):
        policy(bad)


def test_context_of_the_wrong_width_is_refused():
    with pytest.raises(ValueError, match="context_dim=12"):
        ForgeTreePolicy(tiny_head(context_dim=12), StateEncoder(D_OBS), normalizer(), planner="df")

    class Misdeclared(nn.Module):  # declares the right width but returns another: caught at the first call
        context_dim = D_OBS

        def forward(self, observation, instruction=None):
            return observation[:, :3]

    policy = ForgeTreePolicy(tiny_head(), Misdeclared(), normalizer(), planner="df", episode_resets="manual")
    with pytest.raises(ValueError, match=r"context of shape \(1, 3\)"):
        policy(observation_td((1,)))


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="budget"):
        make_policy("mctd", search={"num_simulations": 0})
    with pytest.raises(ValueError, match="unknown planner"):
        make_policy("beam_search")
    with pytest.raises(ValueError, match="give a scene_builder"):
        make_policy("mctd", scene_builder=None)
    with pytest.raises(ValueError, match="n_exec"):
        make_policy("df", execution={"n_exec": L + 1})
    with pytest.raises(ValueError, match="are not SamplingOptions options"):
        make_policy("df", sampling={"refine_mode": "smoothed"})  # one refinement now: normalized steps
    with pytest.raises(ValueError, match="never reads a scorer"):
        make_policy("diffusion_policy", scorer=PlanScorer())  # the baseline plans without one
    with pytest.raises(ValueError, match="df' with guidance != 0 needs a scorer"):
        make_policy("df", sampling={"guidance": 1.0}, scorer=None)
    with pytest.raises(TypeError, match="ExecutionRule instances"):
        make_policy("df", rules=[lambda plan: None])


def test_meta_actions_from_a_config_mapping():
    # what hydra passes: whole-window edits from the frontier, so one decision leaves the window clean
    grid = {"lengths": [L], "strides": [4], "guidance": [0.0, 1.0], "start_window": 0}
    policy = make_policy("mctd", search={"meta_actions": grid})
    assert policy.replanner.planner.meta_actions.lengths == (L,)
    policy(observation_td((1,)))
    window = policy.plan_window(0)
    assert (window.t == 0).all() and policy.stats()[0]["replan_nfe"][0] > 0
    with pytest.raises(ValueError, match="not MetaActionSpace options"):
        make_policy("mctd", search={"meta_actions": {"lenghts": [8]}})
    # a search without a scorer has no potential: every guidance weight is 0, as many children
    no_graph = make_policy("mctd_no_scene_graph", search={"meta_actions": {"lengths": [8], "guidance": [0.0, 1.0]}})
    assert no_graph.replanner.planner.meta_actions.guidance == (0.0, 0.0)
    assert make_policy("mctd_no_scene_graph").replanner.planner.meta_actions.guidance == (0.0, 0.0)
    assert grid["guidance"] == [0.0, 1.0]  # the caller's options are not modified
    with pytest.raises(ValueError, match="no potential to guide with"):
        make_policy("mctd_no_scene_graph", search={"meta_actions": [MetaAction(0, 8, 4, 1.0)]})


def test_the_library_defaults_are_the_measured_ones():
    policy = ForgeTreePolicy(tiny_head(), StateEncoder(D_OBS), normalizer(), planner="mctd", scorer=PlanScorer(),
                             scene_builder=pick_scene_graph)
    assert (policy.n_exec, policy.warm_start_level) == (min(32, L), 1000)
    planner = policy.replanner.planner
    assert planner.meta_actions.lengths == (64,) and planner.meta_actions.start_window == 0
    assert planner.meta_actions.temperatures == (1.0, 0.75, 0.5, 0.25) and planner.max_children == 8
    assert planner.denoiser.eta == 1.0 and planner.denoiser.refine_mode == "normalized"
    assert policy.replanner.completion.stride == 4 and policy.rules == ()


def test_a_replanner_built_by_hand_is_a_planner_too():
    """Options the groups do not carry (MCTDPlanner's widening, ...) come with a planner built by hand."""
    from forge_tree.modules.planning.mctd import MCTDPlanner
    from forge_tree.modules.planning.partial_denoise import PartialDenoise
    from forge_tree.modules.planning.replanners import SearchReplanner, StageReplanner

    whole_window = MetaActionSpace(lengths=(L,), strides=(4,), guidance=(0.0,), start_window=0)
    nfe = {}
    for widen in (False, True):
        head = tiny_head()
        denoiser = PartialDenoise(head, num_inference_steps=STEPS)
        search = SearchReplanner(
            MCTDPlanner(denoiser, meta_actions=whole_window, num_simulations=3, widen=widen), StageReplanner(denoiser),
            uses_scene=True,
        )
        policy = make_policy("mctd", head=head, planner=search)
        assert policy.replanner is search
        policy(observation_td((1,)))
        nfe[widen] = policy.stats()[0]["replan_nfe"][0]
    # one whole-window child (guidance 0, temperature 1): without widening the budget re-scores it,
    # with widening each of the 3 simulations denoises a new one
    assert nfe[True] - 1 == 3 * (nfe[False] - 1)


def test_planner_fallback_warns_and_keeps_the_plan(caplog):
    # the only meta-action edits tokens 16..23; once they are clean no candidate is left
    policy = make_policy("mctd_no_scene_graph", search={"meta_actions": [MetaAction(16, 8, 4)]})
    with caplog.at_level(logging.WARNING):
        action = policy(observation_td((1,)))["action"]
    assert any("no candidate" in r.getMessage() for r in caplog.records)
    window = policy.plan_window(0)
    assert window.committed_clean(N_EXEC) and (window.t[16:24] == 0).all()
    assert policy.stats()[0]["fallbacks"] == 1
    assert ((action >= policy.action_low) & (action <= policy.action_high)).all()


def test_reset_is_init_and_step_count_start_new_episodes():
    policy = make_policy("diffusion_policy", execution={"n_exec": 8})
    td = observation_td((2, 1))
    policy(td.clone())
    policy(td.clone())
    policy.reset(env_ids=[1])
    assert policy(td.clone())["planner_nfe"].flatten().tolist() == [0, STEPS // 2]
    assert policy.plan_window(1).pointer == 1  # replanned from scratch

    marked = td.clone()
    marked["is_init"] = torch.tensor([[[True]], [[False]]])
    assert policy(marked)["planner_nfe"].flatten().tolist() == [STEPS // 2, 0]

    for count in (5, 6):
        policy(td.clone().set("step_count", torch.full((2, 1, 1), count)))
    dropped = td.clone().set("step_count", torch.tensor([[[0]], [[7]]]))
    assert policy(dropped)["planner_nfe"].flatten().tolist() == [STEPS // 2, 0]

    episodes = policy.pop_stats()
    assert sorted((e["env"], e["actions"]) for e in episodes) == [(0, 1), (0, 3), (0, 3), (1, 2), (1, 5)]
    assert policy.pop_stats() == []


def test_an_input_that_cannot_say_where_episodes_start_is_refused():
    policy = make_policy("diffusion_policy", episode_resets="auto")
    td = observation_td((2, 1))
    with pytest.raises(KeyError, match=r"neither 'is_init' nor 'step_count'.*TransformedEnv\(env, InitTracker\(\)\)"):
        policy(td.clone())
    assert policy.stats() == []  # refused before it planned
    policy(td.clone().set("is_init", torch.ones(2, 1, 1, dtype=torch.bool)))  # either key will do
    policy(td.clone().set("step_count", torch.ones(2, 1, 1, dtype=torch.int64)))
    with pytest.raises(KeyError, match="episode_resets='manual' and call policy.reset"):
        policy(td.clone())
    policy.set_keys(is_init="first_step")
    with pytest.raises(KeyError, match="neither 'first_step' nor 'step_count'"):  # the keys it reads
        policy(td.clone().set("is_init", torch.ones(2, 1, 1, dtype=torch.bool)))
    assert make_policy("diffusion_policy", episode_resets="manual")(td.clone())["action"].shape == (2, 1, 8)
    with pytest.raises(ValueError, match="unknown episode_resets 'sometimes'"):
        make_policy("diffusion_policy", episode_resets="sometimes")


def test_the_second_episode_of_a_rollout_does_not_run_on_the_first_s_plan(drift_env):
    from torchrl.envs import InitTracker, TransformedEnv

    def stale_action(policy):  # what the previous episode's plan sends next
        window = policy.plan_window(0)
        return policy.clip(policy.denormalize(window.x[window.pointer]))

    env = TransformedEnv(drift_env(D_OBS), InitTracker())
    policy = make_policy("diffusion_policy", execution={"n_exec": 8}, episode_resets="auto")
    first = env.rollout(3, policy)
    stale = stale_action(policy)
    second = env.rollout(3, policy)  # is_init at its first step: a new plan
    assert second["is_init"][0, 0] and first["planner_nfe"][0, 0] > 0 and second["planner_nfe"][0, 0] > 0
    assert (second["planner_nfe"][0, 1:] == 0).all() and not torch.allclose(second["action"][0, 0], stale)
    assert [e["actions"] for e in policy.pop_stats()] == [3, 3]

    bare = drift_env(D_OBS)  # no InitTracker: "auto" refuses, "manual" nobody resets runs the old plan on
    with pytest.raises(KeyError, match="InitTracker"):
        bare.rollout(3, make_policy("diffusion_policy", episode_resets="auto"))
    manual = make_policy("diffusion_policy", execution={"n_exec": 8})
    bare.rollout(3, manual)
    stale = stale_action(manual)
    again = bare.rollout(3, manual)
    assert again["planner_nfe"][0, 0] == 0 and torch.equal(again["action"][0, 0], stale)


@pytest.fixture(scope="module")
def pick_env():
    from forge_tree.envs.maniskill import ManiSkillEnv

    env = ManiSkillEnv("PickCube-v1")
    yield env
    env.close()


def _maniskill_policy(env, **overrides) -> ForgeTreePolicy:
    d_obs = env.observation_spec["observation"].shape[-1]
    head = DiffusionHead(context_dim=d_obs, horizon=L, width=32, depth=1, num_heads=2)
    options = dict(
        planner="mctd", scene_builder=pick_scene_graph, scorer=PlanScorer(), execution={"n_exec": 8},
        sampling={"num_inference_steps": STEPS}, seed=0,
        search={"num_simulations": 2, "max_children": 4,
                "meta_actions": MetaActionSpace(lengths=(8, 16), strides=(4,), guidance=(0.0, 1.0))},
    )
    options.update(overrides)
    return ForgeTreePolicy(head, StateEncoder(d_obs), normalizer(), **options)


@pytest.mark.sim
def test_policy_runs_inside_a_torchrl_collector():
    from torchrl.collectors import Collector

    from forge_tree.envs.maniskill import ManiSkillEnv

    env = ManiSkillEnv("PickCube-v1")  # the collector closes its env when done
    policy = _maniskill_policy(env)
    # the collector adds an InitTracker, whose is_init the policy reads to detect new episodes
    collector = Collector(env, policy, frames_per_batch=16, total_frames=16, auto_register_policy_transforms=True)
    try:
        (batch,) = list(collector)
    finally:
        collector.shutdown()
    assert batch.numel() == 16
    assert batch["is_init"].flatten()[0] and not batch["is_init"].flatten()[1:].any()
    assert env.action_spec.is_in(batch["action"][..., 0, :])
    assert torch.isfinite(batch["next", "observation"]).all()
    (stats,) = policy.pop_stats()
    # no dry run (the policy's spec spares it): every policy call drove the env, two replans of 8 tokens
    assert stats["actions"] == 16 and stats["replans"] == 2
    assert int(batch["planner_nfe"].sum()) == stats["nfe"] > 0


def _make_pick():
    from forge_tree.envs.maniskill import ManiSkillEnv

    return ManiSkillEnv("PickCube-v1")


@pytest.mark.sim
def test_policy_drives_a_parallel_env_with_its_scorer_and_rules():
    from torchrl.envs import InitTracker, ParallelEnv, TransformedEnv

    penv = ParallelEnv(2, _make_pick, mp_start_method="spawn")
    try:
        policy = _maniskill_policy(penv, rules=[CommitThroughRelease(), HoldWhenSatisfied()])
        penv.set_seed(0)
        env = TransformedEnv(penv, InitTracker())
        rollout = env.rollout(3, policy=policy)  # a batch of [2, 1] envs: one plan per env
    finally:
        penv.close()
    assert rollout.batch_size == torch.Size([2, 1, 3])
    assert ((rollout["action"] >= policy.action_low) & (rollout["action"] <= policy.action_high)).all()
    assert (rollout["planner_nfe"][:, :, 0] > 0).all() and (rollout["planner_nfe"][:, :, 1:] == 0).all()
    assert [s["actions"] for s in policy.stats()] == [3, 3]


def test_rollout_with_init_tracker_resets_the_plan(pick_env):
    from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv

    env = TransformedEnv(pick_env, Compose(InitTracker(), StepCounter()))
    policy = _maniskill_policy(env, planner="df", scorer=None)
    td = env.reset()
    for _ in range(3):
        td = env.step(policy(td))["next"]
    rollout = env.rollout(5, policy=policy)
    assert rollout["planner_nfe"][0, 0].item() > 0  # a new episode: planned again at its first step
    episodes = policy.pop_stats()
    assert [e["actions"] for e in episodes] == [3, 5]


def _small_joint_observations(seed: int) -> TensorDict:
    td = observation_td((2,), seed=seed)
    td["observation"] = td["observation"] * 0.05  # joint offsets well inside the limits
    return td


@pytest.mark.parametrize("variant", ["diffusion_policy", "df"])
def test_relative_frame_adds_the_observed_joints_back(variant):
    absolute = make_policy(variant)
    relative = make_policy(variant, action_frame="relative")
    td = _small_joint_observations(0)
    a, r = absolute(td.clone())["action"], relative(td.clone())["action"]
    expected = a + torch.cat([td["observation"][:, :7], torch.zeros(2, 1)], dim=-1)
    torch.testing.assert_close(r, expected)


def test_relative_replan_keeps_the_plan_in_joint_space():
    # warm start at level 0 with 2 n_exec clean tokens: the replan spends no NFE, so the tokens after
    # it are the old plan moved to the new reference, i.e. the same joint targets as before
    policy = make_policy(
        "df", action_frame="relative", execution={"warm_start_level": 0},
        sampling={"segment_lengths": (2 * N_EXEC, 2 * N_EXEC)},
    )
    first = _small_joint_observations(0)
    for _ in range(N_EXEC):
        policy(first.clone())
    before = [policy.plan_window(i) for i in range(2)]
    old_ref = torch.cat([first["observation"][:, :7], torch.zeros(2, 1)], dim=-1)
    moved = _small_joint_observations(1)  # the arm is somewhere else at the replan
    for step in range(N_EXEC):
        out = policy(moved.clone())
        assert (out["planner_nfe"] == 0).all()
        for i in range(2):
            planned = policy.clip(policy.denormalize(before[i].x[N_EXEC + step], old_ref[i]))
            torch.testing.assert_close(out["action"][i], planned)


def test_unknown_action_frame_is_refused():
    with pytest.raises(ValueError, match="action_frame"):
        make_policy("df", action_frame="delta")


class FixedPlanHead(nn.Module):
    """An eps-model whose clean estimate is always ``plan``: DDIM at eta 0 ends exactly on it."""

    def __init__(self, plan: torch.Tensor, schedule: CosineSchedule) -> None:
        super().__init__()
        self.plan, self.schedule, self.context_dim = plan, schedule, D_OBS

    def forward(self, x_t, t, context):
        abar = self.schedule.abar(t, x_t)
        return (x_t - abar.sqrt() * self.plan) / (1 - abar).clamp_min(1e-8).sqrt()


def _release_plan(*, closed_until: int, closed_from: int = 0) -> torch.Tensor:
    plan = torch.zeros(L, 8)
    plan[:, -1] = 1.0
    plan[closed_from:closed_until, -1] = -1.0  # normalizer(): gripper mean 0, std 1
    return plan


def _calls_until_replan(policy: ForgeTreePolicy, td: TensorDict | None = None, limit: int = 3 * L) -> int:
    td = TensorDict(observation=torch.zeros(1, D_OBS), batch_size=[1]) if td is None else td
    assert policy(td.clone())["planner_nfe"].item() > 0
    for call in range(1, limit):
        if policy(td.clone())["planner_nfe"].item() > 0:
            return call
    raise AssertionError("the policy never replanned")


def _fixed_plan_policy(plan: torch.Tensor, **options) -> ForgeTreePolicy:
    """The Diffusion Policy's sampler at eta 0 over a head whose clean estimate is always ``plan``."""
    schedule = CosineSchedule()
    return make_policy(
        "diffusion_policy", head=FixedPlanHead(plan, schedule), schedule=schedule, execution={"horizon": L},
        sampling={"eta": 0.0}, **options,
    )


@pytest.mark.parametrize(
    ("extra", "closed_from", "closed_until", "expected"),
    [
        (None, 0, 20, N_EXEC),  # no rule: always n_exec
        (2, 0, 20, 23),  # holding, release at token 20: execute tokens 0..22
        (0, 0, 20, 21),  # through the first open token
        (2, 0, 2, N_EXEC),  # release inside the first n_exec tokens anyway
        (2, 5, 20, N_EXEC),  # open at the replan: a grasp ahead, not a release
        (2, 0, L, N_EXEC),  # no release planned
        (40, 0, 20, L),  # capped at the horizon
    ],
)
def test_commit_through_release_executes_through_a_planned_release(extra, closed_from, closed_until, expected):
    rules = [] if extra is None else [CommitThroughRelease(extra=extra)]
    policy = _fixed_plan_policy(_release_plan(closed_until=closed_until, closed_from=closed_from), rules=rules)
    assert _calls_until_replan(policy) == expected


def test_commit_through_release_stops_at_the_first_noisy_token():
    policy = _fixed_plan_policy(_release_plan(closed_until=20), rules=[CommitThroughRelease(extra=2)])
    t = torch.zeros(L, dtype=torch.long)
    t[12:] = 500
    window = PlanWindow(_release_plan(closed_until=20), t)
    assert policy._commit_length(window) == 12


def test_negative_extra_tokens_are_refused():
    with pytest.raises(ValueError, match="CommitThroughRelease: extra must be >= 0"):
        CommitThroughRelease(extra=-1)


_REACH_JOINTS = torch.tensor([0.4, 0.6, -0.2, -1.6, 0.1, 2.4, 0.6])  # a pose the TCP reaches ~20 cm from HOME's


def _reach_plan(*, at: int | None) -> torch.Tensor:
    """Arm at HOME on every token but ``at``, where it takes ``_REACH_JOINTS``; gripper open."""
    plan = torch.zeros(L, 8)
    plan[:, -1] = 1.0
    if at is not None:
        plan[at, :7] = (_REACH_JOINTS - torch.tensor(HOME[:7])) / 0.2  # normalizer(): std 0.2
    return plan


def _tcp_goal_graph_fn(goal: torch.Tensor):
    def graph_fn(scene_td: TensorDict, instruction: str) -> SceneGraph:
        scene_td = scene_td.clone()
        scene_td["goal_position"] = goal.to(scene_td["goal_position"])
        return SceneGraph.from_scene(scene_td, [Relation("near", "gripper", "goal")])

    return graph_fn


def _reach_goal() -> torch.Tensor:
    from forge_tree.modules.robot.kinematics import PandaKinematics

    return PandaKinematics().tcp_position(_REACH_JOINTS.unsqueeze(0))[0]


def _goal_policy(plan: torch.Tensor, *, goal: torch.Tensor | None = None, rules=()) -> ForgeTreePolicy:
    return _fixed_plan_policy(plan, scene_builder=_tcp_goal_graph_fn(_reach_goal() if goal is None else goal),
                              rules=rules)


def _goal_calls_until_replan(policy: ForgeTreePolicy) -> int:
    return _calls_until_replan(policy, observation_td((1,)))  # with a scene for the goal relations


@pytest.mark.parametrize(
    ("extra", "at", "expected"),
    [
        (None, 20, N_EXEC),  # no rule
        (2, 20, 23),  # the TCP reaches the goal at token 20: execute tokens 0..22
        (0, 20, 21),
        (2, 2, N_EXEC),  # reached within the first n_exec tokens anyway
        (2, None, N_EXEC),  # never nearer than at token n_exec - 1
        (40, 20, L),  # capped at the horizon
    ],
)
def test_commit_to_goal_executes_through_the_plans_nearest_approach(extra, at, expected):
    rules = [] if extra is None else [CommitToGoal(extra=extra)]
    assert _goal_calls_until_replan(_goal_policy(_reach_plan(at=at), rules=rules)) == expected


def test_commit_to_goal_ignores_progress_below_its_progress():
    goal = _reach_goal()
    plan = _reach_plan(at=20)
    # the drop from token n_exec - 1 (HOME) to token 20 is |tcp_home - goal| - radius, about 0.2 m
    assert _goal_calls_until_replan(_goal_policy(plan, goal=goal, rules=[CommitToGoal(extra=2, progress=0.05)])) == 23
    assert _goal_calls_until_replan(_goal_policy(plan, goal=goal, rules=[CommitToGoal(extra=2, progress=5.0)])) == N_EXEC


def test_commit_to_goal_judges_with_its_scorer_s_tolerances():
    from forge_tree.modules.robot.kinematics import PandaKinematics

    far = _reach_goal() + torch.tensor([0.0, 0.0, 0.04])  # 4 cm above where token 20 takes the TCP
    home = (PandaKinematics().tcp_position(torch.tensor(HOME[:7]).unsqueeze(0))[0] - far).norm().item()
    # the drop from HOME's violation to token 20's: home - 0.04 under near's 2.5 cm, home - 0.05 under 5 cm
    progress = home - 0.045
    tight = [CommitToGoal(extra=2, progress=progress)]
    loose = [CommitToGoal(extra=2, progress=progress, scorer=PlanScorer(tolerances=PredicateOptions(near_radius=0.05)))]
    plan = _reach_plan(at=20)
    assert _goal_calls_until_replan(_goal_policy(plan, goal=far, rules=tight)) == 23
    assert _goal_calls_until_replan(_goal_policy(plan, goal=far, rules=loose)) == N_EXEC


def test_the_rules_take_the_latest_end():
    plan = _reach_plan(at=10)
    plan[:20, -1] = -1.0  # holding, released at token 20
    rules = [CommitToGoal(extra=1), CommitThroughRelease(extra=2)]
    assert _goal_calls_until_replan(_goal_policy(plan, rules=rules)) == 23
    plan = _reach_plan(at=25)
    plan[:20, -1] = -1.0
    assert _goal_calls_until_replan(_goal_policy(plan, rules=rules)) == 27
    assert _goal_calls_until_replan(_goal_policy(plan, rules=rules[::-1])) == 27  # in any order


def test_commit_to_goal_is_validated():
    with pytest.raises(ValueError, match="CommitToGoal judge.* give a scene_builder"):
        make_policy("diffusion_policy", scene_builder=None, rules=[CommitToGoal(extra=2)])
    with pytest.raises(ValueError, match="CommitToGoal: extra must be >= 0"):
        CommitToGoal(extra=-1)
    with pytest.raises(ValueError, match="CommitToGoal: progress must be >= 0"):
        CommitToGoal(extra=2, progress=-0.1)
    assert "scene" in make_policy("diffusion_policy", rules=[CommitToGoal(extra=2)]).in_keys
    assert "scene" not in make_policy("diffusion_policy", rules=[CommitThroughRelease()]).in_keys


def test_a_rule_of_ones_own_joins_the_others():
    class ExecuteWholePlans(ExecutionRule):
        """Execute every plan through its clean prefix."""

        def commit_end(self, plan):
            return plan.limit

    policy = _fixed_plan_policy(_release_plan(closed_until=L), rules=[ExecuteWholePlans()])
    assert _calls_until_replan(policy) == L
    assert "ExecuteWholePlans()" == repr(ExecuteWholePlans())


def test_eta_makes_the_baseline_stochastic():
    def policy_with(eta: float) -> ForgeTreePolicy:
        return make_policy("diffusion_policy", sampling={"eta": eta}, seed=0)

    assert policy_with(0.0).replanner.denoiser.eta == 0.0  # deterministic DDIM
    assert make_policy("diffusion_policy").replanner.denoiser.eta == 1.0  # the default: as stochastic as DF / MCTD
    assert policy_with(1.0).replanner.denoiser.eta == 1.0
    td = observation_td((2,))
    deterministic, stochastic = policy_with(0.0)(td.clone())["action"], policy_with(1.0)(td.clone())["action"]
    assert not torch.equal(deterministic, stochastic)  # same x_T, fresh noise at every DDIM step
    assert torch.equal(stochastic, policy_with(1.0)(td.clone())["action"])  # and seeded


def _with_cube_at_goal(td: TensorDict, at_goal: bool) -> TensorDict:
    td = td.clone()
    if at_goal:
        td["scene", "cube", "position"] = td["scene", "goal_position"].clone()
    return td


def _observed_hold(action: torch.Tensor, td: TensorDict, policy: ForgeTreePolicy) -> torch.Tensor:
    """What a hold that starts on ``td`` sends after ``action``: the observed arm, the gripper as sent."""
    expected = action.clone()
    expected[..., :7] = td["observation"][..., :7]
    return policy.clip(expected)


@pytest.mark.parametrize("variant", ["diffusion_policy", "mctd"])
def test_hold_when_satisfied_repeats_its_first_targets_and_replans_when_a_relation_breaks(variant):
    policy = make_policy(variant, rules=[HoldWhenSatisfied()])
    assert ("scene" in policy.in_keys) and ("instruction" in policy.in_keys)
    td = observation_td((2,))
    first = policy(_with_cube_at_goal(td, False))
    assert first["planner_nfe"].flatten().tolist() == [s["replan_nfe"][0] for s in policy.stats()]
    held = [policy(_with_cube_at_goal(td, True)) for _ in range(3)]
    assert torch.equal(held[0]["action"], _observed_hold(first["action"], td, policy))
    for out in held:  # the goal holds: the same joint targets again, no planning
        assert torch.equal(out["action"], held[0]["action"])
        assert out["planner_nfe"].sum() == 0
    assert [s["held_steps"] for s in policy.stats()] == [3, 3]
    assert all(policy.plan_window(i) is None for i in range(2))
    resumed = policy(_with_cube_at_goal(td, False))  # the relation broke: a fresh plan, before n_exec ran out
    assert (resumed["planner_nfe"] > 0).all()
    assert [len(s["replan_nfe"]) for s in policy.stats()] == [2, 2]


def test_a_hold_freezes_the_arm_where_it_was_at_the_hold_start():
    policy = make_policy("diffusion_policy", rules=[HoldWhenSatisfied()])
    td = observation_td((2,))
    first = policy(_with_cube_at_goal(td, False))["action"]
    start = _with_cube_at_goal(observation_td((2,), seed=1), True)
    held = policy(start.clone())["action"]
    assert torch.equal(held, _observed_hold(first, start, policy))  # the observed arm joints; the gripper as sent
    later = _with_cube_at_goal(observation_td((2,), seed=2), True)  # the arm moved during the hold
    assert torch.equal(policy(later)["action"], held)  # the targets of the hold's first step, not a drift
    policy(_with_cube_at_goal(td, False))  # the relation broke: plan again
    restart = policy(later.clone())["action"]  # a new hold starts from where the arm is now
    assert torch.equal(restart[..., :7], policy.clip(later["observation"][..., :8])[..., :7])


def test_hold_when_satisfied_plans_at_an_episode_start_even_at_the_goal():
    policy = make_policy("diffusion_policy", rules=[HoldWhenSatisfied()])
    out = policy(_with_cube_at_goal(observation_td((1,)), True))  # nothing to repeat yet
    assert (out["planner_nfe"] > 0).all() and policy.stats()[0]["held_steps"] == 0


def test_hold_when_satisfied_without_a_scene_builder_or_scene_is_refused():
    with pytest.raises(ValueError, match="HoldWhenSatisfied judge.* give a scene_builder"):
        make_policy("diffusion_policy", rules=[HoldWhenSatisfied()], scene_builder=None)
    policy = make_policy("diffusion_policy", rules=[HoldWhenSatisfied()])
    td = observation_td((1,))
    del td["scene"]
    with pytest.raises(KeyError, match="HoldWhenSatisfied judge.* no 'scene' entry"):
        policy(td)


def test_the_hold_judges_with_its_own_tolerances_while_the_planner_keeps_its_scorer_s():
    loose = PredicateOptions(near_radius=0.05)  # near within 5 cm, not 2.5
    td = observation_td((1,))
    first_off_goal = _with_cube_at_goal(td, False)
    near = _with_cube_at_goal(td, True)
    near["scene", "cube", "position"] = near["scene", "goal_position"] + torch.tensor([0.035, 0.0, 0.0])
    graph = pick_scene_graph(near["scene"][0], "")
    assert graph.violations(PredicateOptions()).item() > 0  # the planner's tolerances: not there
    assert graph.violations(loose).item() <= 0
    for tolerances, planned in ((None, True), (loose, False)):
        scorer = PlanScorer()
        policy = make_policy("mctd", scorer=scorer, rules=[HoldWhenSatisfied(tolerances=tolerances)])
        policy(first_off_goal)
        policy(near)
        assert policy.stats()[0]["held_steps"] == (0 if planned else 1)
        assert policy.scorer is scorer and scorer.tolerances == PredicateOptions()
    policy = make_policy("diffusion_policy", rules=[HoldWhenSatisfied(tolerances=loose)])
    policy(first_off_goal)
    policy(near)
    assert policy.stats()[0]["held_steps"] == 1  # a baseline without a scorer holds by the loose tolerances


def test_hold_opens_the_gripper_where_the_goal_asks_for_a_release():
    def place_graph(scene_td: TensorDict, instruction: str) -> SceneGraph:
        return SceneGraph.from_scene(scene_td, [Relation("near", "cube", "goal"), Relation("released", "cube")])

    policy = make_policy("diffusion_policy", rules=[HoldWhenSatisfied()], scene_builder=place_graph)
    td = observation_td((1,))
    first = policy(_with_cube_at_goal(td, False))["action"]
    held = policy(_with_cube_at_goal(td, True))["action"]  # the scene's gripper is open: released holds
    assert torch.equal(held[..., :7], _observed_hold(first, td, policy)[..., :7])
    assert held[..., 7].item() == 1.0  # the env's open command, whatever the last one was
    no_release = make_policy("diffusion_policy", rules=[HoldWhenSatisfied()])
    first = no_release(_with_cube_at_goal(td, False))["action"]
    assert no_release(_with_cube_at_goal(td, True))["action"][..., 7].item() == first[..., 7].item()  # as it was


def test_refine_options_reach_the_guided_samplers_only():
    mctd = make_policy("mctd", sampling={"refine_steps": 3, "refine_rate": 0.2})
    denoiser = mctd.replanner.planner.denoiser
    assert (denoiser.refine_steps, denoiser.refine_rate, denoiser.refine_mode) == (3, 0.2, "normalized")
    assert make_policy("df", sampling={"refine_steps": 3}).replanner.denoiser.refine_steps == 3
    assert make_policy("diffusion_policy", sampling={"refine_steps": 3}).replanner.denoiser.refine_steps == 0  # no potential
    with pytest.raises(ValueError, match="refine_steps"):
        make_policy("mctd", sampling={"refine_steps": -1})


def test_the_boundary_level_reaches_the_stage_replanner_of_df_only():
    assert make_policy("df", sampling={"boundary_level": 250}).replanner.boundary_level == 250
    assert make_policy("mctd", sampling={"boundary_level": 250}).replanner.completion.boundary_level is None
    with pytest.raises(ValueError, match="boundary_level must lie in"):
        make_policy("df", sampling={"boundary_level": 1000})


REACH_ONLY = PlanScorer.from_weights({"collision": 0.0, "roughness": 0.0})  # another return over the same plans


def test_scene_graph_objectives_rank_by_the_ranker_and_guide_by_the_scorer():
    from forge_tree.modules.planning.objectives import scene_graph_objectives

    scene_td = scene(1)[0]
    graph, scorer = pick_scene_graph(scene_td, ""), PlanScorer()
    plans = torch.randn(3, L, 8, generator=torch.Generator().manual_seed(0)) * 0.3 + torch.tensor(HOME)
    same = scene_graph_objectives(graph, scorer, lambda z: z, lambda x0: [L // 2])
    ranked = scene_graph_objectives(graph, scorer, lambda z: z, lambda x0: [L // 2], ranker=REACH_ONLY)
    assert torch.equal(ranked.reward_fn(plans), REACH_ONLY.plan_return(graph, plans))
    assert torch.equal(same.reward_fn(plans), scorer.plan_return(graph, plans))
    assert not torch.allclose(ranked.reward_fn(plans), same.reward_fn(plans))
    assert torch.equal(ranked.potential_fn(plans), same.potential_fn(plans))  # guidance: the planner's scorer
    traced = scene_graph_objectives(graph, scorer, lambda z: z, lambda x0: [L // 2], ranker=REACH_ONLY, breakdown=True)
    returns, terms = traced.reward_fn(plans)
    assert torch.equal(returns, REACH_ONLY.plan_return(graph, plans))
    assert terms.keys() == REACH_ONLY.score_terms(graph, plans).keys()


def test_a_ranker_changes_the_kept_plan_and_the_planner_s_scorer_as_ranker_changes_nothing():
    calls = []

    def counted(scene_td, instruction):
        calls.append(instruction)
        return pick_scene_graph(scene_td, instruction)

    td = observation_td((1,))
    search = dict(num_simulations=4, meta_actions=MetaActionSpace(lengths=(L,), strides=(4,), guidance=(0.0, 1.0),
                                                                  temperatures=(1.0, 0.5), start_window=0))
    scorer = PlanScorer()
    default = make_policy("mctd", scorer=scorer, search=search)(td.clone())["action"]
    same = make_policy("mctd", scorer=scorer, ranker=scorer, scene_builder=counted, search=search)(td.clone())["action"]
    assert torch.equal(same, default) and len(calls) == 1  # one scene graph per replan serves both
    other = make_policy("mctd", scorer=scorer, ranker=REACH_ONLY, search=search)(td.clone())["action"]
    assert not torch.equal(other, default)
    # budget 1 keeps the best child by r_fast, which reads the planner's scorer: the ranker cannot act
    search["num_simulations"] = 1
    greedy = make_policy("mctd", search=search)(td.clone())["action"]
    assert torch.equal(make_policy("mctd", ranker=REACH_ONLY, search=search)(td.clone())["action"], greedy)


@pytest.mark.parametrize("variant", ["diffusion_policy", "df", "mctd_no_scene_graph"])
def test_a_ranker_outside_a_scored_search_is_refused(variant):
    with pytest.raises(ValueError, match="a ranker ranks MCTD's candidates"):
        make_policy(variant, ranker=REACH_ONLY)


class _HistoryEncoder(nn.Module):
    """Encodes a stacked history ``[B, H, d]`` by its mean over frames (what a head trained on H frames sees)."""

    context_dim = D_OBS

    def forward(self, observation, instruction=None):
        assert observation.dim() == 3, "the history reaches the encoder as stacked"
        return observation.mean(-2)


def _history_td(frames: int, seed: int = 0) -> TensorDict:
    td = observation_td((2,), seed=seed)
    older = 0.05 * torch.randn(2, frames - 1, D_OBS, generator=torch.Generator().manual_seed(seed + 100))
    td["observation"] = torch.cat([older, 0.05 * td["observation"].unsqueeze(-2)], dim=-2)  # [2, H, d], oldest first
    return td


def test_a_stacked_history_reaches_the_encoder_and_the_current_frame_is_the_last():
    policy = ForgeTreePolicy(tiny_head(), _HistoryEncoder(), normalizer(), planner="diffusion_policy",
                             action_frame="relative", execution={"n_exec": N_EXEC},
                             sampling={"num_inference_steps": STEPS}, seed=0, episode_resets="manual")
    flat = ForgeTreePolicy(tiny_head(), StateEncoder(D_OBS), normalizer(), planner="diffusion_policy",
                           execution={"n_exec": N_EXEC}, sampling={"num_inference_steps": STEPS}, seed=0,
                           episode_resets="manual")
    td = _history_td(3)
    context = td["observation"].mean(-2)
    relative = policy(td.clone())["action"]
    absolute = flat(TensorDict(observation=context, batch_size=[2]))["action"]  # the same context, no frame
    expected = absolute + torch.cat([td["observation"][:, -1, :7], torch.zeros(2, 1)], dim=-1)
    torch.testing.assert_close(relative, flat.clip(expected))


def test_a_hold_freezes_the_arm_of_the_history_s_last_frame():
    policy = ForgeTreePolicy(tiny_head(), _HistoryEncoder(), normalizer(), planner="diffusion_policy",
                             scene_builder=pick_scene_graph, rules=[HoldWhenSatisfied()],
                             execution={"n_exec": N_EXEC}, sampling={"num_inference_steps": STEPS}, seed=0,
                             episode_resets="manual")
    first = policy(_with_cube_at_goal(_history_td(2), False))["action"]
    start = _with_cube_at_goal(_history_td(2, seed=1), True)
    held = policy(start)["action"]
    expected = first.clone()
    expected[..., :7] = start["observation"][:, -1, :7]
    assert torch.equal(held, policy.clip(expected))


def test_an_observation_of_another_rank_is_refused():
    policy = make_policy("diffusion_policy")
    with pytest.raises(ValueError, match=r"expected \[d_obs\] or a history \[H, d_obs\]"):
        policy(TensorDict(observation=torch.zeros(2, 1, 3, D_OBS), batch_size=[2]))


# ------------------------------------------------------------------ several envs, one batched replan
def _envs_alone(variant: str, steps: int, n: int, **options) -> list[dict[str, torch.Tensor]]:
    """Env ``i`` of ``n`` planned by a one-env policy of generator seed ``env_seed(0, i)``."""
    runs = []
    for i in range(n):
        policy = make_policy(variant, seed=env_seed(0, i), **options)
        outs = [policy(observation_td((n,), seed=step)[i : i + 1]) for step in range(steps)]
        runs.append({key: torch.stack([o[key][0] for o in outs]) for key in ("action", "planner_nfe")})
    return runs


@pytest.mark.parametrize("variant", VARIANTS)
def test_envs_planned_together_plan_as_each_env_alone(variant):
    """Three envs replanning on the same calls, planned in one batch, each with its own generator: each
    env's actions and NFE are those of a policy of that env alone (two replans each)."""
    steps, n = N_EXEC + 2, 3
    policy = make_policy(variant)
    outs = [policy(observation_td((n,), seed=step)) for step in range(steps)]
    together = {key: torch.stack([o[key] for o in outs]) for key in ("action", "planner_nfe")}
    for i, alone in enumerate(_envs_alone(variant, steps, n)):
        assert torch.equal(together["planner_nfe"][:, i], alone["planner_nfe"])
        # the head sees the envs' rows at once: equal up to the last bits of its batched matmuls
        torch.testing.assert_close(together["action"][:, i], alone["action"], rtol=0.0, atol=1e-5)
    assert not torch.equal(together["action"][:, 0], together["action"][:, 1])


def test_envs_ranked_by_a_plan_value_plan_together_as_each_env_alone():
    """Best-of-N ranked by a fitted-size value: each env's candidates ranked under its own context."""
    torch.manual_seed(0)
    options = dict(scorer=None, scene_builder=None, ranker=PlanValue(D_OBS, L, 8, hidden=(16,)).eval(),
                   search={"candidates": 4})
    steps, n = N_EXEC + 2, 3
    policy = make_policy("best_of_n", **options)
    together = torch.stack([policy(observation_td((n,), seed=step))["action"] for step in range(steps)])
    for i, alone in enumerate(_envs_alone("best_of_n", steps, n, **options)):
        torch.testing.assert_close(together[:, i], alone["action"], rtol=0.0, atol=1e-5)


@pytest.mark.parametrize("variant", ["diffusion_policy", "best_of_n", "random_of_n"])
def test_envs_planned_together_share_each_network_call(variant):
    def calls(n: int) -> tuple[int, int]:
        head = CountingHead(tiny_head())
        make_policy(variant, head=head)(observation_td((n,)))
        return head.calls, head.rows

    (one, rows_one), (four, rows_four) = calls(1), calls(4)
    assert one == four and rows_four == 4 * rows_one  # every env's candidates in each denoising step's call


def test_env_generators_follow_the_policy_seed():
    policy = make_policy("diffusion_policy", seed=7)
    same = observation_td((1,)).expand(2).clone()  # two envs, one observation: different draws, other plans
    first = policy(same)["action"]
    assert not torch.equal(first[0], first[1])
    policy.manual_seed(7).reset()
    assert torch.equal(policy(same)["action"], first)
    assert env_seed(7, 0) == 7 and len({env_seed(7, i) for i in range(100)}) == 100


# --------------------------------------------------------------------- best-of-N and random-of-N
class _FirstJoint(ScoreTerm):
    """A hand-built return: the first token's first joint target (rad), higher is better."""

    name = "first_joint"
    reward = True
    in_potential = False

    def __call__(self, evaluation):
        return evaluation.commands[..., 0, 0]


def test_best_of_n_keeps_the_plan_of_the_highest_return():
    scorer = PlanScorer(terms=[(_FirstJoint(), 1.0)])
    policy = make_policy("best_of_n", scorer=scorer, search={"candidates": 5}, trace=True)
    policy(observation_td((1,)))
    (decision,) = policy.stats()[0]["traces"][0]["decisions"]
    assert decision["candidates"] == 5 and decision["chosen"] == max(range(5), key=decision["returns"].__getitem__)
    kept = policy.denormalize(policy.plan_window(0).x[0])[0]
    assert float(kept) == pytest.approx(max(decision["returns"]), abs=1e-6)


def test_best_of_n_ranks_by_the_ranker_where_one_is_given():
    ranker = PlanScorer(terms=[(_FirstJoint(), -1.0)])  # the lowest first joint wins instead
    policy = make_policy("best_of_n", scorer=PlanScorer(terms=[(_FirstJoint(), 1.0)]), ranker=ranker,
                         search={"candidates": 5}, trace=True)
    policy(observation_td((1,)))
    (decision,) = policy.stats()[0]["traces"][0]["decisions"]
    assert decision["chosen"] == max(range(5), key=decision["returns"].__getitem__)
    kept = float(policy.denormalize(policy.plan_window(0).x[0])[0])
    assert kept == pytest.approx(-max(decision["returns"]), abs=1e-6)


def _minus_first_token(context_dim: int = D_OBS, *, entry: int = 0, sign: float = -1.0) -> PlanValue:
    """A hand-set linear plan value: ``Q = -x0[0, entry]``, of the first token's (normalized) entry, lowest wins."""
    value = PlanValue(context_dim, L, 8, hidden=())
    with torch.no_grad():
        value.net[0].weight.zero_()
        value.net[0].bias.zero_()
        value.net[0].weight[0, context_dim + entry] = sign  # the plan's entries follow the context in the input
    return value.eval()


class _RecordingValue(PlanValue):
    """A plan value that keeps the contexts it is asked about."""

    def __init__(self) -> None:
        super().__init__(D_OBS, L, 8, hidden=(4,))
        self.contexts: list[torch.Tensor] = []

    def forward(self, context, plans):
        self.contexts.append(context.clone())
        return super().forward(context, plans)


def test_best_of_n_ranked_by_a_plan_value_keeps_the_plan_it_ranks_first_and_reads_no_scene():
    minus_first_joint = PlanScorer(terms=[(_FirstJoint(), -1.0)])  # the same order: joints = mean + std * tokens
    by_value = make_policy("best_of_n", scorer=None, ranker=_minus_first_token(), scene_builder=None,
                           search={"candidates": 5}, trace=True)
    by_scorer = make_policy("best_of_n", scorer=minus_first_joint, search={"candidates": 5}, trace=True)
    td = observation_td((1,))
    del td["scene"]
    action = by_value(td.clone())["action"]
    assert "scene" not in by_value.in_keys
    torch.testing.assert_close(action, by_scorer(observation_td((1,)))["action"], rtol=0.0, atol=0.0)
    (decision,) = by_value.stats()[0]["traces"][0]["decisions"]
    kept = float(by_value.plan_window(0).x[0, 0])
    assert decision["chosen"] == max(range(5), key=decision["returns"].__getitem__)
    assert kept == pytest.approx(-max(decision["returns"]), abs=1e-6)


def test_a_plan_value_ranks_under_the_context_the_head_was_conditioned_on():
    value = _RecordingValue()
    policy = make_policy("best_of_n", scorer=None, ranker=value, scene_builder=None, search={"candidates": 3})
    td = observation_td((2,), seed=1)
    policy(td.clone())
    expected = policy.encoder(td["observation"], None)  # the policy's encoder, as the head sees it
    assert len(value.contexts) == 2  # one call per env, all its candidates together
    for row, context in enumerate(value.contexts):
        torch.testing.assert_close(context, expected[row : row + 1])


def test_mctd_ranked_by_a_plan_value_keeps_the_scorer_s_guidance():
    search = dict(num_simulations=4, meta_actions=MetaActionSpace(lengths=(L,), strides=(4,), guidance=(0.0, 1.0),
                                                                  temperatures=(1.0, 0.5), start_window=0))
    def kept_plan(variant: str = "mctd", **options) -> torch.Tensor:
        policy = make_policy(variant, search=search, **options)
        policy(observation_td((1,)))
        return policy.plan_window(0).x

    by_value = kept_plan(ranker=_minus_first_token())
    torch.testing.assert_close(by_value, kept_plan(ranker=PlanScorer(terms=[(_FirstJoint(), -1.0)])), rtol=0.0, atol=0.0)
    plus = _minus_first_token(sign=1.0)
    torch.testing.assert_close(kept_plan(ranker=plus), kept_plan(ranker=PlanScorer(terms=[(_FirstJoint(), 1.0)])),
                               rtol=0.0, atol=0.0)
    # an entry no guided child saturates: the two orders keep different plans, with and without a scene
    for variant, options in (("mctd", {}), ("mctd_no_scene_graph", {"scene_builder": None})):
        lowest = kept_plan(variant, ranker=_minus_first_token(entry=4), **options)[0, 4]
        highest = kept_plan(variant, ranker=_minus_first_token(entry=4, sign=1.0), **options)[0, 4]
        assert float(lowest) < float(highest)


def test_a_plan_value_of_other_shapes_or_beside_an_unused_scorer_is_refused():
    with pytest.raises(ValueError, match=r"horizon 16 \(the policy's: 32\)"):
        make_policy("best_of_n", scorer=None, scene_builder=None, ranker=PlanValue(D_OBS, 16, 8))
    with pytest.raises(ValueError, match=r"context_dim 3 \(the policy's: 10\)"):
        make_policy("best_of_n", scorer=None, scene_builder=None, ranker=PlanValue(3, L, 8))
    with pytest.raises(ValueError, match="best-of-N ranked by a PlanValue never reads a scorer"):
        make_policy("best_of_n", ranker=PlanValue(D_OBS, L, 8))
    with pytest.raises(ValueError, match="a ranker ranks MCTD's candidates"):
        make_policy("random_of_n", scene_builder=None, ranker=PlanValue(D_OBS, L, 8))


@pytest.mark.parametrize("variant", ["best_of_n", "random_of_n"])
def test_one_candidate_is_the_diffusion_policy(variant):
    def actions(variant_: str, **options) -> torch.Tensor:
        policy = make_policy(variant_, **options)
        return torch.stack([policy(observation_td((2,), seed=step))["action"] for step in range(N_EXEC + 1)])

    torch.testing.assert_close(
        actions(variant, search={"candidates": 1}), actions("diffusion_policy"), rtol=0.0, atol=0.0
    )


def test_random_of_n_is_reproducible_per_seed_and_reads_no_scene():
    def actions(seed: int) -> torch.Tensor:
        policy = make_policy("random_of_n", seed=seed, scene_builder=None)
        return torch.stack([policy(observation_td((2,), seed=step))["action"] for step in range(N_EXEC + 1)])

    assert torch.equal(actions(3), actions(3)) and not torch.equal(actions(3), actions(4))
    assert "scene" not in make_policy("random_of_n", scene_builder=None).in_keys


def test_the_baselines_are_validated():
    with pytest.raises(ValueError, match="best_of_n' ranks its samples by a return"):
        make_policy("best_of_n", scorer=None)
    with pytest.raises(ValueError, match="never reads a scorer"):
        make_policy("random_of_n", scorer=PlanScorer())
    with pytest.raises(ValueError, match="best-of-N's N"):
        make_policy("best_of_n", search={"candidates": 0})
    with pytest.raises(ValueError, match="give search.candidates"):
        make_policy("best_of_n", search={"candidates": None})  # the test grid edits segments


def test_best_of_n_matches_mctd_s_plan_evaluations_at_every_budget():
    """The library's whole-window grid: every root child is terminal, so one MCTD decision at any budget
    denoises the same children; best-of-N's default N spends as many plan evaluations (MCTD adds the
    one prediction its prior reads)."""
    whole = {"meta_actions": dict(WHOLE_WINDOW_GRID, lengths=(L,)), "candidates": None, "max_children": 8}

    def plan_nfe(variant: str, **search) -> list[int]:
        head = CountingHead(tiny_head())
        policy = make_policy(variant, head=head, search={**whole, **search})
        policy(observation_td((1,)))
        stats = policy.stats()[0]
        assert stats["replan_plan_nfe"] == [head.rows]
        return stats["replan_plan_nfe"][0]

    n = matched_candidates(SamplingOptions(num_inference_steps=STEPS, stride=2), SearchOptions(**whole), L)
    assert n == 8 * math.ceil(STEPS / 4) // math.ceil(STEPS / 2)  # 8 children at stride 4, best-of-N at stride 2
    best = plan_nfe("best_of_n")
    assert best == n * math.ceil(STEPS / 2) == plan_nfe("random_of_n")
    assert [plan_nfe("mctd", num_simulations=b) for b in (1, 4, 16)] == [best + 1] * 3


class _FinalTcpX(ScoreTerm):
    """A hand-built return: the plan's final TCP x (m), higher is better."""

    name = "final_tcp_x"
    reward = True
    in_potential = False

    def __call__(self, evaluation):
        return evaluation.plan.tcp_position[..., -1, 0]


def test_an_ee_displacement_policy_scores_the_tcp_path_its_displacements_make():
    head = DiffusionHead(context_dim=D_OBS, horizon=L, width=32, depth=1, num_heads=2, action_dim=4).eval()
    policy = make_policy(
        "best_of_n", head=head, normalizer_=Normalizer(torch.zeros(4), torch.full((4,), 0.02)),
        control_mode="pd_ee_delta_pos", scorer=PlanScorer(terms=[(_FinalTcpX(), 1.0)]),
        search={"candidates": 5}, trace=True,
    )
    td = observation_td((1,))
    td["observation"][..., :7] = torch.tensor(HOME[:7])
    action = policy(td)["action"]
    assert action.shape == (1, 4) and action.abs().max() <= 1.0
    (decision,) = policy.stats()[0]["traces"][0]["decisions"]
    assert decision["chosen"] == max(range(5), key=decision["returns"].__getitem__)
    displacements = policy.denormalize(policy.plan_window(0).x).clamp(-1, 1)
    start = policy.action_space.kinematics.tcp_position(torch.tensor(HOME))
    # the kept plan's final TCP x: the start's plus 10 cm per unit of x displacement (hand-summed)
    assert float(start[0] + 0.1 * displacements[:, 0].sum()) == pytest.approx(max(decision["returns"]), abs=2e-3)


def test_relative_tokens_of_an_ee_displacement_head_are_refused():
    head = DiffusionHead(context_dim=D_OBS, horizon=L, width=32, depth=1, num_heads=2, action_dim=4)
    with pytest.raises(ValueError, match="pd_ee_delta_pos heads plan absolute tokens"):
        make_policy("diffusion_policy", head=head, normalizer_=Normalizer(torch.zeros(4), torch.ones(4)),
                    control_mode="pd_ee_delta_pos", action_frame="relative")
    with pytest.raises(ValueError, match="action tokens have 4 entries; pd_joint_pos actions have 8"):
        make_policy("diffusion_policy", head=head, normalizer_=Normalizer(torch.zeros(4), torch.ones(4)))
