"""The policy's actions on a fixed seed, against those recorded before the policy became a planner, a
scorer and a list of rules (``data/golden_policy.pt``: the flat-option ``ForgeTreePolicy`` of commit
9580f9c, MCTD with a ranking graph and the Diffusion Policy, both with commit-to-release,
commit-to-goal and the hold): the parts must reproduce it."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from forge_tree.modules.diffusion.encoders import StateEncoder
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.planning.meta_actions import MetaActionSpace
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
    )


@pytest.mark.parametrize("planner", ["mctd", "diffusion_policy"])
def test_the_parts_reproduce_the_recorded_actions(planner, golden):
    policy = _policy(planner, golden)
    actions, nfe = [], []
    for td in _inputs():
        out = policy(td)
        actions.append(out["action"]), nfe.append(out["planner_nfe"])
    recorded = golden[planner]
    assert torch.equal(torch.stack(nfe), recorded["planner_nfe"])  # the same replans, the same budget spent
    assert [s["held_steps"] for s in policy.stats()] == recorded["held_steps"] == [3, 3]
    # bit for bit on the machine that recorded them; a tolerance for other BLAS builds
    torch.testing.assert_close(torch.stack(actions), recorded["action"], rtol=0.0, atol=1e-6)
