"""The policy's actions on a fixed seed, against recorded ones (``data/golden_policy.pt``): MCTD with a
ranking graph and the Diffusion Policy, both with commit-to-release, commit-to-goal and the hold.

- ``single``: each env alone (a one-env policy seeded with :func:`env_seed` ``(0, i)``), recorded by the
  sequential policy of commit dfd3b4f, whose two-env actions equalled those of the flat-option policy of
  commit 9580f9c: planning one env at a time must not change;
- ``batched``: the two envs in one policy (planned together, one network call per denoising step,
  each env with its own generator); recorded when planning became batched over envs. Before, the
  envs shared one generator in turn, so env 1's draws (and env 0's after the first replan) differ
  from that older recording. :func:`test_batched_envs_plan_as_each_alone` shows these draws are each
  env's own: the batched actions equal the ``single`` ones.

``python tests/modules/policy/test_golden.py`` records both anew (after a deliberate change).
"""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from forge_tree.modules.diffusion.encoders import StateEncoder
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.planning.meta_actions import MetaActionSpace
from forge_tree.modules.policy.policy import env_seed
from forge_tree.modules.policy import (
    CommitThroughRelease,
    CommitToGoal,
    ExecutionOptions,
    ForgeTreePolicy,
    HoldWhenSatisfied,
    SamplingOptions,
    SearchOptions,
)
from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene.scorer import PlanScorer

GOLDEN = Path(__file__).parent / "data" / "golden_policy.pt"
D_OBS, L = 10, 32
HOME = (0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.8, 0.0)


def _scene(n: int, at_goal: bool) -> TensorDict:
    def rows(*values: float) -> torch.Tensor:
        return torch.tensor(values).expand(n, len(values)).clone()

    cube = TensorDict(position=rows(0.05, 0.0, 0.02), orientation=rows(1.0, 0, 0, 0), half_size=rows(0.02, 0.02, 0.02),
                      batch_size=[n])
    td = TensorDict(cube=cube, tcp_position=rows(0.0, 0.0, 0.2), tcp_orientation=rows(0.0, 1, 0, 0),
                    gripper_opening=rows(0.08), goal_position=rows(0.0, 0.1, 0.2), batch_size=[n])
    if at_goal:
        td["cube", "position"] = td["goal_position"].clone()
    return td


def _inputs(steps: int = 14, n: int = 2) -> list[TensorDict]:
    """Two envs for 14 steps; the cube sits at the goal on steps 9-11 (the hold), elsewhere beside it."""
    out = []
    for step in range(steps):
        obs = 0.05 * torch.randn(n, D_OBS, generator=torch.Generator().manual_seed(step))
        td = TensorDict(observation=obs, scene=_scene(n, at_goal=step in (9, 10, 11)), batch_size=[n])
        td.set_non_tensor("instruction", "move the cube to the goal")
        out.append(td)
    return out


def _pick_graph(scene: TensorDict, instruction: str) -> SceneGraph:
    return SceneGraph.from_scene(scene, [Relation("near", "cube", "goal")])


@pytest.fixture(scope="module")
def golden():
    return torch.load(GOLDEN, weights_only=True)


def _policy(planner: str, golden: dict) -> ForgeTreePolicy:
    head = DiffusionHead(context_dim=D_OBS, horizon=L, width=32, depth=1, num_heads=2)
    head.load_state_dict(golden["head"])
    scorer = PlanScorer()
    searching = planner == "mctd"
    return ForgeTreePolicy(
        head.eval(), StateEncoder(D_OBS), Normalizer(torch.tensor(HOME), torch.tensor([0.2] * 7 + [1.0])),
        planner=planner, scene_builder=_pick_graph,
        scorer=scorer if searching else None,
        ranker=scorer.replace(tolerances={"near_radius": 0.05}) if searching else None,
        rules=[CommitThroughRelease(extra=2), CommitToGoal(extra=2, scorer=scorer), HoldWhenSatisfied()],
        execution=ExecutionOptions(n_exec=4, warm_start_level=600),
        sampling=SamplingOptions(num_inference_steps=8, stride=2, refine_steps=3, refine_rate=0.02),
        search=SearchOptions(
            num_simulations=3, max_children=4,
            meta_actions=MetaActionSpace(lengths=(8,), strides=(4,), guidance=(0.0, 1.0), start_window=8),
        ),
        seed=0,
        episode_resets="manual",  # one episode, driven by hand
    )


PLANNERS = ("mctd", "diffusion_policy")


def _run(planner: str, golden: dict, env: int | None = None) -> dict:
    """The actions, NFE and held steps of both envs in one policy (``env=None``) or of env ``env`` alone."""
    policy = _policy(planner, golden)
    if env is not None:
        policy.manual_seed(env_seed(0, env))
    actions, nfe = [], []
    for td in _inputs():
        out = policy(td if env is None else td[env : env + 1])
        actions.append(out["action"]), nfe.append(out["planner_nfe"])
    return {"action": torch.stack(actions), "planner_nfe": torch.stack(nfe),
            "held_steps": [s["held_steps"] for s in policy.stats()]}


def _assert_recorded(run: dict, recorded: dict) -> None:
    assert torch.equal(run["planner_nfe"], recorded["planner_nfe"])  # the same replans, the same budget spent
    assert run["held_steps"] == recorded["held_steps"]
    # bit for bit on the machine that recorded them. Another CPU's float32 kernels round differently and
    # MCTD's guided refinement carries that along: up to 3.9e-4 rad on one (2026-12-23), where a change
    # of behaviour moves the actions by far more
    torch.testing.assert_close(run["action"], recorded["action"], rtol=0.0, atol=2e-3)


@pytest.mark.parametrize("planner", PLANNERS)
def test_the_parts_reproduce_the_recorded_actions(planner, golden):
    run = _run(planner, golden)
    assert run["held_steps"] == [3, 3]
    _assert_recorded(run, golden["batched"][planner])


@pytest.mark.parametrize("planner", PLANNERS)
@pytest.mark.parametrize("env", [0, 1])
def test_one_env_alone_reproduces_the_sequential_policy(planner, env, golden):
    _assert_recorded(_run(planner, golden, env), golden["single"][planner][env])


@pytest.mark.parametrize("planner", PLANNERS)
def test_batched_envs_plan_as_each_alone(planner, golden):
    """Each env's column of the batched recording is the recording of that env alone (its own draws)."""
    batched = golden["batched"][planner]
    for env in (0, 1):
        alone = golden["single"][planner][env]
        assert torch.equal(batched["planner_nfe"][:, env], alone["planner_nfe"][:, 0])
        assert batched["held_steps"][env] == alone["held_steps"][0]
        # the head sees 2 envs' rows at once: equal up to the last bits of its batched matmuls
        torch.testing.assert_close(batched["action"][:, env], alone["action"][:, 0], rtol=0.0, atol=1e-6)


if __name__ == "__main__":
    golden = torch.load(GOLDEN, weights_only=True)
    golden = {
        "head": golden["head"],
        "batched": {p: _run(p, golden) for p in PLANNERS},
        "single": {p: [_run(p, golden, env) for env in (0, 1)] for p in PLANNERS},
    }
    torch.save(golden, GOLDEN)
    print(f"recorded {GOLDEN}")
