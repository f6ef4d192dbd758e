from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict

from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene.options import CollisionOptions, PredicateOptions, RolloutDynamics
from forge_tree.modules.scene.scorer import DEFAULT_WEIGHTS, PlanScorer
from forge_tree.modules.scene.terms import TERMS, Approach, Collision, Reach, ScoreTerm

OPEN, CLOSED = 1.0, -1.0  # pd_joint_pos gripper commands
REST = (0.0, math.pi / 8, 0.0, -5 * math.pi / 8, 0.0, 3 * math.pi / 4, math.pi / 4)


class PointKinematics:
    """Test double: the TCP is the first three joint entries; capsules are a fixed base, an arm link
    from 10 to 30 cm above the TCP and a hand whose segment runs from one radius (2 cm) above the TCP
    to 12 cm above it, so its cap reaches the TCP (as in PandaKinematics)."""

    def tcp_position(self, joints):
        return joints[..., :3]

    def link_capsules(self, joints):
        tcp = joints[..., :3]
        up = tcp.new_tensor([0.0, 0.0, 1.0])
        base = tcp.new_tensor([-0.615, 0.0, 0.0]).expand_as(tcp)
        start = torch.stack([base, tcp + 0.1 * up, tcp + 0.02 * up], dim=-2)
        end = torch.stack([base + 0.3 * up, tcp + 0.3 * up, tcp + 0.12 * up], dim=-2)
        return start, end, tcp.new_tensor([0.08, 0.02, 0.02])


def _box(position, half=0.02):
    return TensorDict(
        position=torch.tensor(position, dtype=torch.float64),
        orientation=torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64),
        half_size=torch.full((3,), half, dtype=torch.float64),
    )


def _scene(tcp=(0.1, 0.0, 0.15), opening=0.08, **objects):
    scene = TensorDict({name: _box(position) for name, position in objects.items()})
    scene["tcp_position"] = torch.tensor(tcp, dtype=torch.float64)
    scene["tcp_orientation"] = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    scene["gripper_opening"] = torch.tensor([opening], dtype=torch.float64)
    return scene


def _plan(start, *moves):
    """Tokens moving the point TCP linearly: ``moves`` are ``(target, gripper, tokens)``."""
    tokens, here = [], torch.tensor(start, dtype=torch.float64)
    for target, gripper, count in moves:
        target = torch.tensor(target, dtype=torch.float64)
        for k in range(1, count + 1):
            token = torch.zeros(8, dtype=torch.float64)
            token[:3] = here + (target - here) * k / count
            token[7] = gripper
            tokens.append(token)
        here = target
    return torch.stack(tokens)


A, B = (0.1, 0.0, 0.02), (0.1, 0.15, 0.02)
PICK_AND_PLACE = [
    ((0.1, 0.0, 0.02), OPEN, 8),
    ((0.1, 0.0, 0.02), CLOSED, 4),
    ((0.1, 0.0, 0.15), CLOSED, 8),
    ((0.1, 0.15, 0.15), CLOSED, 8),
    ((0.1, 0.15, 0.06), CLOSED, 8),
    ((0.1, 0.15, 0.06), OPEN, 4),
    ((0.1, 0.15, 0.15), OPEN, 8),
]


def _scorer(weights=None, **options) -> PlanScorer:
    """A scorer over the point TCP: the default terms with these ``weights`` changed."""
    return PlanScorer.from_weights(weights, kinematics=PointKinematics(), **options)


POINT = _scorer()
STACK = [Relation("on_top", "cubeA", "cubeB")]


@pytest.fixture
def stack_graph():
    return SceneGraph.from_scene(_scene(cubeA=A, cubeB=B), STACK)


def _good_and_bad():
    good = _plan((0.1, 0.0, 0.15), *PICK_AND_PLACE)
    bad = good.clone()
    bad[:, 7] = OPEN  # same path, never closes
    return torch.stack([good, bad])


class TestAttachInPlans:
    def test_the_picked_object_ends_on_top(self, stack_graph):
        plans = _good_and_bad()
        rollout = POINT.rollout(stack_graph, plans)
        assert torch.allclose(rollout.final.object_position[0, 0], torch.tensor([0.1, 0.15, 0.06], dtype=torch.float64))
        assert torch.allclose(rollout.final.object_position[1, 0], torch.tensor(A, dtype=torch.float64))
        assert rollout.held[0, :, 0].any() and not rollout.held[1].any()
        violation = stack_graph.violations(POINT.tolerances, rollout.final)
        assert violation[0, 0] == 0.0 and violation[1, 0] > 0.1

    def test_good_plan_scores_better(self, stack_graph):
        plans = _good_and_bad()
        terms = POINT.score_terms(stack_graph, plans)
        assert terms["collision"][0] == 0.0  # the grasped and the supporting cube are exempt
        assert terms["satisfaction"][0] == pytest.approx(1.0)
        assert terms["satisfaction"][1] < 0.5  # the cube never leaves the table
        u, r = POINT.potential(stack_graph, plans), POINT.plan_return(stack_graph, plans)
        assert u[0] < u[1] and r[0] > r[1]

    def test_already_held_object_moves_with_the_plan(self):
        scene = _scene(tcp=(0.1, 0.0, 0.03), opening=0.04, cubeA=A, cubeB=B)
        graph = SceneGraph.from_scene(scene, STACK)
        plan = _plan((0.1, 0.0, 0.03), ((0.1, 0.15, 0.07), CLOSED, 10), ((0.1, 0.15, 0.07), OPEN, 2))
        rollout = POINT.rollout(graph, plan)
        assert torch.allclose(rollout.final.object_position[0], torch.tensor([0.1, 0.15, 0.06], dtype=torch.float64))
        assert graph.violations(POINT.tolerances, rollout.final).item() == 0.0


class TestTokenViolations:
    def test_the_last_token_is_the_final_state_and_on_top_holds_only_once_placed(self, stack_graph):
        plans = _good_and_bad()
        per_token = POINT.token_violations(stack_graph, plans)
        assert per_token.shape == (2, plans.shape[1], 1)
        final = POINT.rollout(stack_graph, plans).final
        torch.testing.assert_close(per_token[:, -1], stack_graph.violations(POINT.tolerances, final))
        good = per_token[0, :, 0]
        placed = 8 + 4 + 8 + 8 + 8  # tokens of PICK_AND_PLACE until cubeA sits 4 cm above cubeB's centre
        assert good[placed - 1] == 0.0 and bool((good[:20] > 0.1).all())
        assert bool((per_token[1, :, 0] == per_token[1, 0, 0]).all())  # never grasped: cubeA never moves

    def test_near_the_tcp_reads_the_gripper_token_by_token(self):
        graph = SceneGraph.from_scene(_scene(cubeA=A), [Relation("near", "gripper", "cubeA")])
        plan = _plan((0.1, 0.0, 0.15), ((0.1, 0.0, 0.02), OPEN, 10))
        expected = torch.relu((plan[:, :3] - torch.tensor(A, dtype=torch.float64)).norm(dim=-1) - 0.025)
        torch.testing.assert_close(POINT.token_violations(graph, plan)[:, 0], expected)
        loose = POINT.replace(tolerances={"near_radius": 0.05})  # the scorer's tolerances, not the graph's
        distance = (plan[:, :3] - torch.tensor(A, dtype=torch.float64)).norm(dim=-1)
        torch.testing.assert_close(loose.token_violations(graph, plan)[:, 0], torch.relu(distance - 0.05))


class TestTerms:
    def test_reach_pulls_the_nearest_token_toward_the_object(self, stack_graph):
        plan = _plan((0.1, 0.0, 0.15), ((0.2, 0.0, 0.15), OPEN, 10)).requires_grad_()
        terms = POINT.score_terms(stack_graph, plan)
        assert terms["reach"] > 0
        terms["reach"].backward()
        step = -plan.grad[:, :3]
        to_cube = torch.tensor(A, dtype=torch.float64) - plan.detach()[:, :3]
        nearest = to_cube.norm(dim=-1).argmin()
        assert (step[nearest] * to_cube[nearest]).sum() > 0

    def test_reach_is_off_once_the_plan_grasps(self, stack_graph):
        terms = POINT.score_terms(stack_graph, _good_and_bad())
        assert terms["reach"][0] == 0.0 and terms["reach"][1] > 0

    def test_collision_with_an_obstacle_in_the_way(self):
        scene = _scene(cubeA=A, cubeB=B, wall=(0.1, 0.075, 0.08))
        graph = SceneGraph.from_scene(scene, STACK)
        through = _plan((0.1, 0.0, 0.08), ((0.1, 0.15, 0.08), OPEN, 12))
        over = _plan((0.1, 0.0, 0.2), ((0.1, 0.15, 0.2), OPEN, 12))
        collision = POINT.score_terms(graph, torch.stack([through, over]))["collision"]
        assert collision[0] > 0 and collision[1] == 0

    def test_table_and_tcp_clearance(self, stack_graph):
        below = _plan((0.3, 0.0, 0.1), ((0.3, 0.0, -0.05), OPEN, 6))  # TCP under the table top
        assert POINT.score_terms(stack_graph, below)["collision"] > 0

    def test_hand_capsule_is_checked_against_the_table(self, stack_graph):
        # the TCP stays above the table top, but the hand's cap (reaching the TCP) comes within the
        # link + object margin of it
        skim = _plan((0.3, 0.0, 0.1), ((0.3, 0.0, 0.005), OPEN, 6))
        clear = _plan((0.3, 0.0, 0.1), ((0.3, 0.0, 0.05), OPEN, 6))
        assert POINT.score_terms(stack_graph, skim)["collision"] > 0
        assert POINT.score_terms(stack_graph, clear)["collision"] == 0

    def test_anchoring_terms(self, stack_graph):
        plan = _plan((0.1, 0.0, 0.15), ((0.2, 0.0, 0.15), OPEN, 10))
        goal = torch.tensor([0.2, 0.0, 0.25], dtype=torch.float64)
        stage_end = torch.zeros(10, dtype=torch.bool)
        stage_end[[4, 9]] = True
        stage_goal = plan[:, :3] + torch.tensor([0.0, 0.03, 0.0], dtype=torch.float64)
        terms = POINT.score_terms(stack_graph, plan, final_goal=goal, stage_goal=stage_goal, stage_end=stage_end)
        assert terms["terminal"].item() == pytest.approx(0.01)
        assert terms["stage"].item() == pytest.approx(0.0009)
        with pytest.raises(ValueError, match="both"):
            POINT.score_terms(stack_graph, plan, stage_goal=stage_goal)

    def test_roughness_at_boundaries(self, stack_graph):
        joints = torch.zeros(20, 8, dtype=torch.float64)
        joints[:, 0] = torch.linspace(0.0, 1.0, 20, dtype=torch.float64)
        joints[10:, 1] = 0.1 * torch.arange(10, dtype=torch.float64)  # a kink at token 10... and 9
        terms = lambda b: POINT.score_terms(stack_graph, joints, boundaries=b)["roughness"].item()  # noqa: E731
        assert terms([10]) == pytest.approx(0.01)
        assert terms([5, 15]) == pytest.approx(0.0, abs=1e-20)
        assert terms([0, 19]) == 0.0  # no second difference at the ends
        assert 0 < terms(None) < terms([10])

    def test_weights_scale_the_potential(self, stack_graph):
        plans = _good_and_bad()
        heavy = _scorer({"relation": 3.0})
        terms = POINT.score_terms(stack_graph, plans)
        assert torch.allclose(heavy.potential(stack_graph, plans) - POINT.potential(stack_graph, plans), 2.0 * terms["relation"])
        # relation is a term of U only: the return does not move
        torch.testing.assert_close(heavy.plan_return(stack_graph, plans), POINT.plan_return(stack_graph, plans))

    def test_batched_scenes_match_single_scenes(self):
        scenes = [_scene(cubeA=A, cubeB=B), _scene(cubeA=(0.1, 0.1, 0.02), cubeB=B)]
        plans = _good_and_bad()
        batched = SceneGraph.from_scene(torch.stack(scenes), STACK)
        u = POINT.potential(batched, plans.expand(2, 2, *plans.shape[1:]))
        assert u.shape == (2, 2)
        for e, scene in enumerate(scenes):
            single = SceneGraph.from_scene(scene, STACK)
            assert torch.allclose(u[e], POINT.potential(single, plans))

    def test_plans_need_eight_entries_per_token(self, stack_graph):
        with pytest.raises(ValueError, match="8 entries"):
            POINT.potential(stack_graph, torch.zeros(2, 5, 7, dtype=torch.float64))


class TestFastHeuristics:
    def test_straight_line_collision(self):
        scene = _scene(cube=(0.1, 0.0, 0.1), obstacle=(0.1, 0.3, 0.1))
        graph = SceneGraph.from_scene(scene, [Relation("grasped", "cube")])
        start = torch.tensor([[0.0, 0.0, 0.1], [0.0, 0.15, 0.1], [0.0, 0.0, 0.1], [0.0, 0.3, 0.1]], dtype=torch.float64)
        end = torch.tensor([[0.2, 0.0, 0.1], [0.2, 0.15, 0.1], [0.1, 0.0, 0.13], [0.1, 0.3, 0.13]], dtype=torch.float64)
        penalty = POINT.straight_line_collision(graph, start, end)
        assert penalty[0] > 0  # through the cube
        assert penalty[1] == 0  # between the two
        assert penalty[2] == 0  # ending at the cube to grasp it is exempt
        assert penalty[3] > 0  # ending in an object no relation names is not

    def test_progress_toward_the_subject_then_the_target(self, stack_graph):
        start = torch.tensor([0.1, 0.0, 0.15], dtype=torch.float64)
        toward = torch.tensor([0.1, 0.0, 0.1], dtype=torch.float64)
        progress = POINT.relation_progress(stack_graph, start.expand(2, 3), torch.stack([toward, start + 0.05]))
        assert progress[0].item() == pytest.approx(0.05)
        assert progress[1] < 0

        holding = SceneGraph.from_scene(_scene(tcp=(0.1, 0.0, 0.03), opening=0.04, cubeA=A, cubeB=B), STACK)
        tcp = torch.tensor([0.1, 0.0, 0.03], dtype=torch.float64)
        above_b = torch.tensor([0.1, 0.15, 0.07], dtype=torch.float64)
        phi_now = holding.violations(POINT.tolerances).item()
        assert POINT.relation_progress(holding, tcp, above_b).item() == pytest.approx(phi_now)


PANDA_RELATIONS = [Relation("grasped", "cube"), Relation("near", "other", "gripper")]


def _panda_scene():
    # The obstacle, which no relation names, sits in the way of the random plans: collisions are active.
    return _scene(tcp=(0.0, 0.0, 0.17), cube=(0.05, 0.05, 0.02), other=(0.1, -0.1, 0.02), obstacle=(0.0, 0.05, 0.22))


@pytest.fixture(scope="module")
def panda_graph():
    return SceneGraph.from_scene(_panda_scene(), PANDA_RELATIONS)


PANDA = PlanScorer(kinematics=PandaKinematics(dtype=torch.float64), collisions=CollisionOptions(iterations=40))


class TestThroughPandaKinematics:

    def _joints(self, batch=4, length=12):
        g = torch.Generator().manual_seed(0)
        rest = torch.tensor(REST + (OPEN,), dtype=torch.float64)
        return rest + 0.1 * torch.randn(batch, length, 8, generator=g, dtype=torch.float64)

    def test_step_against_the_gradient_lowers_u(self, panda_graph):
        graph = panda_graph
        joints = self._joints().requires_grad_()
        goal = torch.tensor([0.1, 0.0, 0.1], dtype=torch.float64)
        u = PANDA.potential(graph, joints, final_goal=goal)
        assert (PANDA.score_terms(graph, joints)["collision"] > 0).all() and (PANDA.score_terms(graph, joints)["reach"] > 0).all()
        (grad,) = torch.autograd.grad(u.sum(), joints)
        assert torch.isfinite(grad).all() and (grad[..., :7].abs().sum((-1, -2)) > 0).all()
        step = 1e-3 * grad / grad.abs().amax()
        with torch.no_grad():
            assert (PANDA.potential(graph, joints - step, final_goal=goal) < u).all()
            assert (PANDA.potential(graph, joints + step, final_goal=goal) > u).all()

    def test_gradient_matches_finite_differences(self, panda_graph):
        graph = panda_graph
        joints = self._joints(batch=2, length=8).requires_grad_()
        direction = torch.randn(joints.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        direction[..., 7] = 0.0  # the gripper switches are discrete
        (grad,) = torch.autograd.grad(PANDA.potential(graph, joints).sum(), joints)
        eps = 1e-6
        with torch.no_grad():
            ahead, behind = PANDA.potential(graph, joints + eps * direction), PANDA.potential(graph, joints - eps * direction)
            numeric = (ahead - behind) / (2 * eps)
        assert torch.allclose((grad * direction).sum((-1, -2)), numeric, rtol=1e-4, atol=1e-7)


def test_collision_penalties_equal_score_terms_under_each_option(panda_graph):
    import dataclasses

    g = torch.Generator().manual_seed(3)
    rest = torch.tensor(REST + (OPEN,), dtype=torch.float64)
    joints = rest + 0.3 * torch.randn(6, 1, 8, generator=g, dtype=torch.float64)  # one pose per plan
    loose = PANDA.collisions
    options = [loose, dataclasses.replace(loose, link_margin=0.0, object_margin=0.0)]
    shared = PANDA.collision_penalties(panda_graph, joints, options)
    for option, penalty in zip(options, shared):
        alone = PANDA.replace(collisions=option).score_terms(panda_graph, joints)["collision"]
        assert penalty.shape == (6,)
        assert torch.equal(penalty, alone)
    assert (shared[0] > shared[1]).any() and (shared[0] >= shared[1]).all()


class TestScorer:
    """What a scorer is: a weighted list of terms, each entering U, R or both, with its own tolerances."""

    def test_the_default_terms_in_their_order_and_a_zero_weight_leaves_a_term_out(self):
        assert [t.term.name for t in PlanScorer().terms] == [n for n, w in DEFAULT_WEIGHTS.items() if w != 0]
        assert "approach" not in PlanScorer().weights  # off by default: not computed at all
        with_approach = PlanScorer.from_weights({"approach": 10.0})
        assert list(with_approach.weights)[-3:] == ["approach", "collision", "roughness"]
        assert "collision" not in PlanScorer.from_weights({"collision": 0.0}).weights

    def test_an_unknown_term_or_option_is_named(self):
        with pytest.raises(ValueError, match=r"unknown score term\(s\) \['pathh'\]"):
            PlanScorer.from_weights({"pathh": 1.0})
        with pytest.raises(ValueError, match=r"PredicateOptions has no option\(s\) \['near_raduis'\]"):
            PlanScorer().replace(tolerances={"near_raduis": 0.01})
        with pytest.raises(ValueError, match="each term once"):
            PlanScorer([(Reach(), 1.0), (Reach(), 2.0)])

    def test_u_sums_the_costs_of_the_potential_and_r_the_rewards_minus_the_costs_of_the_return(self, stack_graph):
        plans = _good_and_bad()
        terms = POINT.score_terms(stack_graph, plans)
        w = POINT.weights
        u = sum(w[t.name] * terms[t.name] for t, _ in POINT.terms if t.in_potential and not t.reward)
        r = sum((1 if t.reward else -1) * w[t.name] * terms[t.name] for t, _ in POINT.terms if t.in_return)
        torch.testing.assert_close(POINT.potential(stack_graph, plans), u)
        torch.testing.assert_close(POINT.plan_return(stack_graph, plans), r)
        assert set(terms.keys()) == set(w)

    def test_ranking_by_another_score_is_another_scorer_over_the_same_graph(self, stack_graph):
        plans = _good_and_bad()
        loose = POINT.replace(tolerances={"on_top_horizontal_tolerance": 0.2})
        assert loose.kinematics is POINT.kinematics and loose.weights == POINT.weights
        assert loose.tolerances.on_top_horizontal_tolerance == 0.2 and POINT.tolerances.on_top_horizontal_tolerance == 0.02
        # the bad plan leaves cubeA 15 cm beside cubeB: on_top is nearer to holding under the loose tolerance
        assert (loose.score_terms(stack_graph, plans)["relation"][1] < POINT.score_terms(stack_graph, plans)["relation"][1])
        assert not torch.equal(loose.plan_return(stack_graph, plans), POINT.plan_return(stack_graph, plans))
        reweighted = POINT.replace(weights={"collision": 0.0, "approach": 1.0})
        assert "collision" not in reweighted.weights and reweighted.weights["approach"] == 1.0

    def test_a_term_of_ones_own_joins_the_scores(self, stack_graph):
        class Height(ScoreTerm):
            name = "height"
            in_return = False

            def __call__(self, evaluation):
                return evaluation.plan.tcp_position[..., -1, 2]

        plans = _good_and_bad()
        scorer = PlanScorer([*POINT.terms, (Height(), 2.0)], kinematics=PointKinematics())
        torch.testing.assert_close(
            scorer.potential(stack_graph, plans) - POINT.potential(stack_graph, plans), 2.0 * plans[:, -1, 2]
        )
        torch.testing.assert_close(scorer.plan_return(stack_graph, plans), POINT.plan_return(stack_graph, plans))
        assert "height" in scorer.score_terms(stack_graph, plans).keys()


class TestPegInTheHole:
    """A peg (10 cm half length) held at the point TCP, and a 10 cm deep hole along world x whose
    face is at x = 0.35."""

    @staticmethod
    def _graph(peg=(0.1, 0.0, 0.1), opening=0.04):
        scene = _scene(tcp=peg, opening=opening, hole=(0.45, 0.0, 0.1))
        scene["peg"] = _box(peg)
        scene["peg", "half_size"] = torch.tensor([0.1, 0.02, 0.02], dtype=torch.float64)
        scene["hole", "half_size"] = torch.tensor([0.1, 0.023, 0.023], dtype=torch.float64)
        return SceneGraph.from_scene(scene, [Relation("inserted", "peg", "hole")])

    def test_an_open_object_is_never_checked_against_the_arm(self):
        # the hand passes through the channel 8 cm from the hole's centre, beyond the contact radius
        tcp = (0.53, 0.0, 0.05)
        plan = _plan(tcp, (tcp, OPEN, 2))
        graph = self._graph(peg=(-0.2, 0.3, 0.02), opening=0.08)  # the peg on the table, not held
        hole = POINT.replace(collisions=CollisionOptions(open_objects=("hole",)))
        assert graph.object_mask(("hole",)).tolist() == [name == "hole" for name in graph.object_names]
        assert hole.score_terms(graph, plan)["collision"] == 0.0 and POINT.score_terms(graph, plan)["collision"] > 0.0

    def test_an_unknown_open_object_is_named(self):
        socket = POINT.replace(collisions=CollisionOptions(open_objects=("socket",)))
        with pytest.raises(ValueError, match=r"\['socket'\] are not objects of this scene"):
            socket.score_terms(self._graph(), _plan((0.1, 0.0, 0.1), ((0.2, 0.0, 0.1), CLOSED, 2)))

    def test_the_wall_around_the_hole_stops_a_sweep_but_not_a_push_along_the_axis(self):
        graph = self._graph()
        assert POINT.held_objects(graph)[graph.index("peg")]
        straight = _plan((0.1, 0.0, 0.1), ((0.35, 0.0, 0.1), CLOSED, 16))
        swept = _plan((0.1, 0.0, 0.1), ((0.3, 0.03, 0.1), CLOSED, 8), ((0.35, 0.0, 0.1), CLOSED, 8))
        walls = [graph.wall_violation(POINT.tolerances, POINT.rollout(graph, plan).states(
            torch.zeros(plan.shape[0], dtype=torch.float64))).sum() for plan in (straight, swept)]
        assert walls[0] == 0.0 and walls[1] > 0.05
        assert POINT.score_terms(graph, torch.stack([straight, swept]))["relation"].abs().max() < 1e-12  # both in

    def test_depth_of_the_scene_graph(self):
        graph = self._graph()
        assert graph.insertion_depth().item() == pytest.approx(-0.15, abs=1e-12)  # the end at 0.2, face 0.35
        free = SceneGraph.from_scene(_scene(cube=(0.1, 0.0, 0.02)), [])
        assert free.insertion_depth().shape == (0,)


class TestApproach:
    """TestPegInTheHole's peg and channel (face at x = 0.35): two plans line the peg up and push it in,
    one lined up 5 cm before the face, one that first comes 5 mm short of it 1 cm aside (as a
    motion-planner demo does); neither touches the wall."""

    EARLY = ((0.2, 0.01, 0.1), (0.24, 0.0, 0.1))  # peg centres: the head 15 cm, then 1 cm, before the face
    LATE = ((0.245, 0.01, 0.1), (0.24, 0.0, 0.1))  # the head 5 mm before the face, 1 cm aside

    @classmethod
    def _plans(cls):
        return torch.stack([
            _plan((0.1, 0.0, 0.1), (first, CLOSED, 6), (second, CLOSED, 4), ((0.35, 0.0, 0.1), CLOSED, 6))
            for first, second in (cls.EARLY, cls.LATE)
        ])

    def test_only_the_late_plan_pays(self):
        graph = TestPegInTheHole._graph()
        off, on = POINT, _scorer({"approach": 3.0})
        plans = self._plans()
        terms = on.score_terms(graph, plans)
        assert "approach" not in off.score_terms(graph, plans).keys()  # off: not computed
        assert terms["relation"].abs().max() < 1e-12
        assert terms["approach"][0] == 0.0 and terms["approach"][1] > 0.01
        torch.testing.assert_close(on.potential(graph, plans) - off.potential(graph, plans), 3.0 * terms["approach"])
        torch.testing.assert_close(off.plan_return(graph, plans) - on.plan_return(graph, plans), 3.0 * terms["approach"])

    def test_the_term_is_the_predicate_summed_over_tokens(self):
        from forge_tree.modules.scene.predicates import approach_violation

        graph = TestPegInTheHole._graph()
        scorer = _scorer({"approach": 1.0})
        late = self._plans()[1]
        peg = scorer.rollout(graph, late).object_position[:, graph.index("peg")]
        eye = torch.eye(3, dtype=torch.float64)
        half, hole = graph.objects["half_size"], graph.index("hole")
        options = scorer.tolerances
        expected = sum(
            approach_violation(p, eye, half[graph.index("peg")], graph.objects["position"][hole], eye, half[hole],
                               standoff=options.approach_standoff, slack=options.inserted_slack)
            for p in peg
        )
        torch.testing.assert_close(Approach()(scorer.evaluate(graph, late)), expected)
        torch.testing.assert_close(scorer.score_terms(graph, late)["approach"], expected)
        assert options.approach_standoff == 0.01

    def test_a_standoff_of_2_mm_lets_the_late_plan_pass(self):
        scorer = _scorer({"approach": 1.0}, tolerances=PredicateOptions(approach_standoff=0.002))
        assert scorer.score_terms(TestPegInTheHole._graph(), self._plans())["approach"].abs().max() == 0.0

    def test_without_an_insertion_the_term_is_zero(self, stack_graph):
        assert (_scorer({"approach": 1.0}).score_terms(stack_graph, _good_and_bad())["approach"] == 0).all()


class TestTrackedJoints:
    """The controller model ``q_t = q_{t-1} + g (a_t - q_{t-1})`` from the observed arm joints."""

    @staticmethod
    def _graph(arm_joints=(0.1, 0.0, 0.15, 0.0, 0.0, 0.0, 0.0)):
        scene = _scene(cubeA=A, cubeB=B)
        if arm_joints is not None:
            scene["arm_joints"] = torch.tensor(arm_joints, dtype=torch.float64)
        return SceneGraph.from_scene(scene, STACK)

    @staticmethod
    def _scorer(gain):
        return _scorer(dynamics=RolloutDynamics(tracking_gain=gain))

    def test_each_token_moves_the_gain_of_the_way_from_the_observed_joints(self):
        graph = self._graph()
        plans = torch.randn(3, 6, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        tracked = self._scorer(0.4).tracked_joints(graph, plans)
        q = graph.gripper["arm_joints"].expand(3, 7)
        for t in range(6):  # the recursion by hand
            q = q + 0.4 * (plans[:, t, :7] - q)
            torch.testing.assert_close(tracked[:, t, :7], q)
        assert torch.equal(tracked[..., 7], plans[..., 7])  # the gripper command is the command
        assert self._scorer(1.0).tracked_joints(graph, plans) is plans

    def test_gradients_pass(self):
        graph, scorer = self._graph(), self._scorer(0.3)
        plan = torch.randn(1, 4, 8, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda p: scorer.tracked_joints(graph, p), (plan,))

    def test_a_plan_at_rest_on_its_targets_is_where_it_is_sent(self):
        graph = self._graph()
        start = graph.gripper["arm_joints"]
        resting = torch.cat([start, torch.tensor([OPEN], dtype=torch.float64)]).expand(5, 8)
        torch.testing.assert_close(self._scorer(0.4).tracked_joints(graph, resting), resting)

    def test_scores_see_the_lag_and_roughness_the_commands(self):
        plan = _plan((0.1, 0.0, 0.15), ((0.1, 0.15, 0.15), OPEN, 4))  # a 15 cm move in 4 tokens
        graph = self._graph()
        lagged, reached = self._scorer(0.4).score_terms(graph, plan), self._scorer(1.0).score_terms(graph, plan)
        assert lagged["roughness"] == reached["roughness"]
        # the point TCP ends short of the move's end: y = 0.015, 0.039, 0.0684, 0.10104 by hand
        final_goal = torch.tensor([0.1, 0.15, 0.15], dtype=torch.float64)
        lagged = self._scorer(0.4).score_terms(graph, plan, final_goal=final_goal)
        assert lagged["terminal"].item() == pytest.approx((0.15 - 0.10104) ** 2, rel=1e-9)
        assert self._scorer(1.0).score_terms(graph, plan, final_goal=final_goal)["terminal"].item() == pytest.approx(0.0)

    def test_a_scene_without_arm_joints_or_a_bad_gain_is_refused(self):
        plan = _plan((0.1, 0.0, 0.15), ((0.1, 0.15, 0.15), OPEN, 4))
        with pytest.raises(KeyError, match="no 'arm_joints' entry"):
            self._scorer(0.4).score_terms(self._graph(arm_joints=None), plan)
        assert self._scorer(1.0).score_terms(self._graph(arm_joints=None), plan)["relation"].shape == ()
        for gain in (0.0, 1.5):
            with pytest.raises(ValueError, match="tracking_gain must be in"):
                RolloutDynamics(tracking_gain=gain)
        with pytest.raises(ValueError, match="arm_joints has shape"):
            self._graph(arm_joints=(0.0,) * 9)


class _PositionOnly:
    """A Panda model that gives no TCP orientation: held objects then translate with the TCP only."""

    def __init__(self, kinematics):
        self.kinematics = kinematics

    def tcp_position(self, joints):
        return self.kinematics.tcp_position(joints)

    def link_capsules(self, joints):
        return self.kinematics.link_capsules(joints)


class TestHeldObjectsTurnWithTheWrist:
    """A peg held in a top-down grasp and a hole turned 0.3 rad about z from it: turning the last
    joint turns the peg, so ``aligned_with`` depends on the plan and its gradient can align the peg;
    with a robot model that gives no TCP orientation the peg keeps its orientation whatever the plan does."""

    @staticmethod
    def _graph():
        from pytorch_kinematics.transforms import matrix_to_quaternion

        def yaw(angle):
            angle = torch.as_tensor(angle, dtype=torch.float64)
            return torch.stack([torch.cos(angle / 2), 0 * angle, 0 * angle, torch.sin(angle / 2)])

        kinematics = PandaKinematics(dtype=torch.float64)
        joints = torch.tensor(REST, dtype=torch.float64)
        pose = kinematics.tcp_pose(joints)
        tcp, frame = pose[:3, 3], pose[:3, :3]
        peg_yaw = torch.atan2(frame[1, 1], frame[0, 1])  # the peg lies across the fingers (TCP y)
        scene = TensorDict(
            peg=TensorDict(
                position=tcp.clone(), orientation=yaw(peg_yaw), half_size=torch.tensor([0.1, 0.01, 0.01]).double()
            ),
            hole=TensorDict(
                position=tcp + torch.tensor([0.3, 0.0, 0.0]).double(),
                orientation=yaw(peg_yaw + 0.3),
                half_size=torch.tensor([0.01, 0.02, 0.02]).double(),
            ),
            tcp_position=tcp,
            tcp_orientation=matrix_to_quaternion(frame),
            gripper_opening=torch.tensor([0.02]).double(),
        )
        graph = SceneGraph.from_scene(scene, [Relation("aligned_with", "peg", "hole")])
        scorer = PlanScorer(tolerances=PredicateOptions(aligned_axis=0, aligned_tolerance=0.0), kinematics=kinematics)
        assert scorer.held_objects(graph)[graph.index("peg")]
        return graph, scorer, joints

    @staticmethod
    def _turned(joints, delta):
        """One-token plans: the observed joints, the last one turned by ``delta``, gripper closed."""
        token = torch.cat([joints, torch.tensor([CLOSED], dtype=torch.float64)]).expand(*delta.shape, 8)
        turn = torch.zeros(8, dtype=torch.float64)
        turn[6] = 1.0
        return (token + delta.unsqueeze(-1) * turn).unsqueeze(-2)

    def test_turning_the_wrist_aligns_the_held_peg(self):
        graph, scorer, joints = self._graph()
        delta = torch.linspace(-0.6, 0.6, 121, dtype=torch.float64)
        violation = scorer.score_terms(graph, self._turned(joints, delta))["relation"]
        assert violation[60].item() == pytest.approx(0.3, abs=1e-6)  # no turn: 0.3 rad off
        assert violation.min() < 1e-3 and delta[violation.argmin()].abs().item() == pytest.approx(0.3, abs=0.011)

    def test_the_gradient_turns_the_wrist_towards_alignment(self):
        graph, scorer, joints = self._graph()
        delta = torch.zeros((), dtype=torch.float64, requires_grad=True)
        violation = scorer.score_terms(graph, self._turned(joints, delta))["relation"]
        (gradient,) = torch.autograd.grad(violation, delta)
        after = scorer.score_terms(graph, self._turned(joints, -0.05 * gradient.sign()))["relation"]
        assert gradient.abs() > 0.5 and after < violation.detach() - 0.04

    def test_without_the_tcp_orientation_the_peg_keeps_its_orientation(self):
        graph, scorer, joints = self._graph()
        translating = PlanScorer(tolerances=scorer.tolerances, kinematics=_PositionOnly(scorer.kinematics))
        delta = torch.linspace(-0.6, 0.6, 13, dtype=torch.float64).requires_grad_()
        violation = translating.score_terms(graph, self._turned(joints, delta))["relation"]
        torch.testing.assert_close(violation, torch.full_like(violation, 0.3))
        assert not violation.requires_grad
