from __future__ import annotations

import pytest
import torch

from forge_tree.modules.planning.plan_value import PlanValue
from forge_tree.training.checkpoint import save_checkpoint
from forge_tree.training.plan_value import PlanValueMismatch, fit_plan_value, load_plan_value, save_plan_value


def _play_outs(n: int = 1024, seed: int = 0):
    """States where success depends on the plan: it succeeds when its first token moves towards the
    state's target side (context[0] > 0: right, else left), as a replan's candidates differ."""
    g = torch.Generator().manual_seed(seed)
    contexts = torch.randn(n, 3, generator=g)
    plans = torch.randn(n, 4, 2, generator=g)
    success = ((plans[:, 0, 0] > 0) == (contexts[:, 0] > 0)).float()
    return contexts, plans, success


def test_one_context_scores_every_candidate_as_if_repeated():
    value = PlanValue(3, 4, 2, hidden=(16,))
    context, plans = torch.randn(1, 3), torch.randn(5, 4, 2)
    assert torch.allclose(value(context, plans), value(context.expand(5, -1), plans))


@pytest.mark.parametrize(
    "context, plans, match",
    [
        (torch.zeros(1, 3), torch.zeros(5, 8, 2), r"plans \[B, 4, 2\]"),
        (torch.zeros(1, 4), torch.zeros(5, 4, 2), r"context \[1 or 5, 3\]"),
        (torch.zeros(2, 3), torch.zeros(5, 4, 2), r"context \[1 or 5, 3\]"),
    ],
)
def test_a_plan_or_context_of_another_shape_is_refused(context, plans, match):
    with pytest.raises(ValueError, match=match):
        PlanValue(3, 4, 2)(context, plans)


def test_the_fit_ranks_candidates_by_their_play_outs_where_the_state_decides_which_wins():
    contexts, plans, success = _play_outs()
    value = fit_plan_value(contexts, plans, success, epochs=40, hidden=(64,))
    test_contexts, test_plans, _ = _play_outs(512, seed=1)
    clear = test_contexts[:, 0].abs() > 0.5  # states whose side the fit has seen plenty of
    test_contexts, test_plans = test_contexts[clear], test_plans[clear]
    right = test_plans.clone()
    right[:, 0, 0] = test_plans[:, 0, 0].abs()
    left = test_plans.clone()
    left[:, 0, 0] = -test_plans[:, 0, 0].abs()
    with torch.no_grad():
        prefers_right = value(test_contexts, right) > value(test_contexts, left)
    agrees = (prefers_right == (test_contexts[:, 0] > 0)).float().mean()
    assert agrees > 0.95  # the winner of each pair of candidates is the one its state's play-outs favour


def test_a_fit_is_reproducible():
    contexts, plans, success = _play_outs(256)
    first = fit_plan_value(contexts, plans, success, epochs=2, hidden=(8,), seed=3)
    again = fit_plan_value(contexts, plans, success, epochs=2, hidden=(8,), seed=3)
    assert all(torch.equal(a, b) for a, b in zip(first.state_dict().values(), again.state_dict().values()))


def test_mismatched_rows_are_refused():
    contexts, plans, success = _play_outs(16)
    with pytest.raises(ValueError, match=r"contexts \[N, d_c\], plans \[N, L, D\] and success \[N\]"):
        fit_plan_value(contexts[:8], plans, success)


def test_save_and_load_round_trip(tmp_path):
    value = PlanValue(3, 4, 2, hidden=(16, 8))
    path = save_plan_value(tmp_path / "value.pt", value, env_id="PickCube-v1", episodes=600)
    loaded = load_plan_value(path, env_id="PickCube-v1", context_dim=3, horizon=4, action_dim=2)
    context, plans = torch.randn(1, 3), torch.randn(5, 4, 2)
    assert torch.equal(loaded(context, plans), value.eval()(context, plans))
    assert loaded.hidden == (16, 8) and not loaded.training


def test_a_value_of_another_task_or_shape_is_refused_naming_both(tmp_path):
    path = save_plan_value(tmp_path / "value.pt", PlanValue(3, 4, 2), env_id="PickCube-v1")
    with pytest.raises(PlanValueMismatch, match=r"env_id 'PickCube-v1' \(the policy's: 'StackCube-v1'\)"):
        load_plan_value(path, env_id="StackCube-v1", context_dim=3, horizon=4, action_dim=2)
    with pytest.raises(PlanValueMismatch, match=r"horizon 4 \(the policy's: 16\)"):
        load_plan_value(path, env_id="PickCube-v1", context_dim=3, horizon=16, action_dim=2)
    other = save_checkpoint(tmp_path / "head.pt", {"step": 1})
    with pytest.raises(PlanValueMismatch, match="is not a PlanValue checkpoint"):
        load_plan_value(other, env_id="PickCube-v1", context_dim=3, horizon=4, action_dim=2)
