from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict

from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene import scoring
from forge_tree.modules.scene.scoring import tracked_joints
from forge_tree.modules.scene.options import CollisionOptions, PredicateOptions, ScoreWeights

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


@pytest.fixture
def stack_graph():
    return SceneGraph.from_scene(
        _scene(cubeA=A, cubeB=B), [Relation("on_top", "cubeA", "cubeB")], kinematics=PointKinematics()
    )


def _good_and_bad():
    good = _plan((0.1, 0.0, 0.15), *PICK_AND_PLACE)
    bad = good.clone()
    bad[:, 7] = OPEN  # same path, never closes
    return torch.stack([good, bad])


class TestAttachInPlans:
    def test_the_picked_object_ends_on_top(self, stack_graph):
        plans = _good_and_bad()
        rollout = scoring.rollout(stack_graph, plans)
        assert torch.allclose(rollout.final.object_position[0, 0], torch.tensor([0.1, 0.15, 0.06], dtype=torch.float64))
        assert torch.allclose(rollout.final.object_position[1, 0], torch.tensor(A, dtype=torch.float64))
        assert rollout.held[0, :, 0].any() and not rollout.held[1].any()
        violation = stack_graph.violations(rollout.final)
        assert violation[0, 0] == 0.0 and violation[1, 0] > 0.1

    def test_good_plan_scores_better(self, stack_graph):
        plans = _good_and_bad()
        terms = scoring.score_terms(stack_graph, plans)
        assert terms["collision"][0] == 0.0  # the grasped and the supporting cube are exempt
        assert terms["satisfaction"][0] == pytest.approx(1.0)
        u, r = scoring.potential(stack_graph, plans), scoring.plan_return(stack_graph, plans)
        assert u[0] < u[1] and r[0] > r[1]

    def test_already_held_object_moves_with_the_plan(self):
        scene = _scene(tcp=(0.1, 0.0, 0.03), opening=0.04, cubeA=A, cubeB=B)
        graph = SceneGraph.from_scene(scene, [Relation("on_top", "cubeA", "cubeB")], kinematics=PointKinematics())
        plan = _plan((0.1, 0.0, 0.03), ((0.1, 0.15, 0.07), CLOSED, 10), ((0.1, 0.15, 0.07), OPEN, 2))
        rollout = scoring.rollout(graph, plan)
        assert torch.allclose(rollout.final.object_position[0], torch.tensor([0.1, 0.15, 0.06], dtype=torch.float64))
        assert graph.violations(rollout.final).item() == 0.0


class TestTokenViolations:
    def test_the_last_token_is_the_final_state_and_on_top_holds_only_once_placed(self, stack_graph):
        from forge_tree.modules.scene.scoring import token_violations

        plans = _good_and_bad()
        per_token = token_violations(stack_graph, plans)
        assert per_token.shape == (2, plans.shape[1], 1)
        torch.testing.assert_close(per_token[:, -1], stack_graph.violations(scoring.rollout(stack_graph, plans).final))
        good = per_token[0, :, 0]
        placed = 8 + 4 + 8 + 8 + 8  # tokens of PICK_AND_PLACE until cubeA sits 4 cm above cubeB's centre
        assert good[placed - 1] == 0.0 and bool((good[:20] > 0.1).all())
        assert bool((per_token[1, :, 0] == per_token[1, 0, 0]).all())  # never grasped: cubeA never moves

    def test_the_path_term_is_the_mean_of_the_token_violations_and_off_by_default(self, stack_graph):
        import dataclasses

        from forge_tree.modules.scene.scoring import token_violations

        plans = _good_and_bad()
        assert (scoring.score_terms(stack_graph, plans)["path"] == 0).all()
        weighted = SceneGraph.from_scene(
            _scene(cubeA=A, cubeB=B), list(stack_graph.relations), kinematics=PointKinematics(),
            weights=dataclasses.replace(ScoreWeights(), path=2.0),
        )
        path = scoring.score_terms(weighted, plans)["path"]
        torch.testing.assert_close(path, token_violations(stack_graph, plans).sum(-1).mean(-1))
        torch.testing.assert_close(scoring.potential(weighted, plans) - scoring.potential(stack_graph, plans), 2.0 * path)
        assert path[0] < path[1]  # the stacking plan meets on_top over its last tokens; the other never

    def test_near_the_tcp_reads_the_gripper_token_by_token(self):
        from forge_tree.modules.scene.scoring import token_violations

        graph = SceneGraph.from_scene(_scene(cubeA=A), [Relation("near", "gripper", "cubeA")], kinematics=PointKinematics())
        plan = _plan((0.1, 0.0, 0.15), ((0.1, 0.0, 0.02), OPEN, 10))
        expected = torch.relu((plan[:, :3] - torch.tensor(A, dtype=torch.float64)).norm(dim=-1) - 0.025)
        torch.testing.assert_close(token_violations(graph, plan)[:, 0], expected)


class TestTerms:
    def test_reach_pulls_the_nearest_token_toward_the_object(self, stack_graph):
        plan = _plan((0.1, 0.0, 0.15), ((0.2, 0.0, 0.15), OPEN, 10)).requires_grad_()
        terms = scoring.score_terms(stack_graph, plan)
        assert terms["reach"] > 0
        terms["reach"].backward()
        step = -plan.grad[:, :3]
        to_cube = torch.tensor(A, dtype=torch.float64) - plan.detach()[:, :3]
        nearest = to_cube.norm(dim=-1).argmin()
        assert (step[nearest] * to_cube[nearest]).sum() > 0

    def test_reach_is_off_once_the_plan_grasps(self, stack_graph):
        terms = scoring.score_terms(stack_graph, _good_and_bad())
        assert terms["reach"][0] == 0.0 and terms["reach"][1] > 0

    def test_collision_with_an_obstacle_in_the_way(self):
        scene = _scene(cubeA=A, cubeB=B, wall=(0.1, 0.075, 0.08))
        graph = SceneGraph.from_scene(scene, [Relation("on_top", "cubeA", "cubeB")], kinematics=PointKinematics())
        through = _plan((0.1, 0.0, 0.08), ((0.1, 0.15, 0.08), OPEN, 12))
        over = _plan((0.1, 0.0, 0.2), ((0.1, 0.15, 0.2), OPEN, 12))
        collision = scoring.score_terms(graph, torch.stack([through, over]))["collision"]
        assert collision[0] > 0 and collision[1] == 0

    def test_table_and_tcp_clearance(self, stack_graph):
        below = _plan((0.3, 0.0, 0.1), ((0.3, 0.0, -0.05), OPEN, 6))  # TCP under the table top
        assert scoring.score_terms(stack_graph, below)["collision"] > 0

    def test_hand_capsule_is_checked_against_the_table(self, stack_graph):
        # the TCP stays above the table top, but the hand's cap (reaching the TCP) comes within the
        # link + object margin of it
        skim = _plan((0.3, 0.0, 0.1), ((0.3, 0.0, 0.005), OPEN, 6))
        clear = _plan((0.3, 0.0, 0.1), ((0.3, 0.0, 0.05), OPEN, 6))
        assert scoring.score_terms(stack_graph, skim)["collision"] > 0
        assert scoring.score_terms(stack_graph, clear)["collision"] == 0

    def test_anchoring_terms(self, stack_graph):
        plan = _plan((0.1, 0.0, 0.15), ((0.2, 0.0, 0.15), OPEN, 10))
        goal = torch.tensor([0.2, 0.0, 0.25], dtype=torch.float64)
        stage_end = torch.zeros(10, dtype=torch.bool)
        stage_end[[4, 9]] = True
        stage_goal = plan[:, :3] + torch.tensor([0.0, 0.03, 0.0], dtype=torch.float64)
        terms = scoring.score_terms(stack_graph, plan, final_goal=goal, stage_goal=stage_goal, stage_end=stage_end)
        assert terms["terminal"].item() == pytest.approx(0.01)
        assert terms["stage"].item() == pytest.approx(0.0009)
        with pytest.raises(ValueError, match="both"):
            scoring.score_terms(stack_graph, plan, stage_goal=stage_goal)

    def test_roughness_at_boundaries(self, stack_graph):
        joints = torch.zeros(20, 8, dtype=torch.float64)
        joints[:, 0] = torch.linspace(0.0, 1.0, 20, dtype=torch.float64)
        joints[10:, 1] = 0.1 * torch.arange(10, dtype=torch.float64)  # a kink at token 10... and 9
        terms = lambda b: scoring.score_terms(stack_graph, joints, boundaries=b)["roughness"].item()  # noqa: E731
        assert terms([10]) == pytest.approx(0.01)
        assert terms([5, 15]) == pytest.approx(0.0, abs=1e-20)
        assert terms([0, 19]) == 0.0  # no second difference at the ends
        assert 0 < terms(None) < terms([10])

    def test_weights_scale_the_potential(self):
        scene = _scene(cubeA=A, cubeB=B)
        relations = [Relation("on_top", "cubeA", "cubeB")]
        plans = _good_and_bad()
        base = SceneGraph.from_scene(scene, relations, kinematics=PointKinematics())
        heavy = SceneGraph.from_scene(
            scene, relations, kinematics=PointKinematics(), weights=ScoreWeights(relation=3.0)
        )
        terms = scoring.score_terms(base, plans)
        assert torch.allclose(scoring.potential(heavy, plans) - scoring.potential(base, plans), 2.0 * terms["relation"])

    def test_batched_scenes_match_single_scenes(self):
        scenes = [_scene(cubeA=A, cubeB=B), _scene(cubeA=(0.1, 0.1, 0.02), cubeB=B)]
        relations = [Relation("on_top", "cubeA", "cubeB")]
        plans = _good_and_bad()
        batched = SceneGraph.from_scene(torch.stack(scenes), relations, kinematics=PointKinematics())
        u = scoring.potential(batched, plans.expand(2, 2, *plans.shape[1:]))
        assert u.shape == (2, 2)
        for e, scene in enumerate(scenes):
            single = SceneGraph.from_scene(scene, relations, kinematics=PointKinematics())
            assert torch.allclose(u[e], scoring.potential(single, plans))

    def test_plans_need_eight_entries_per_token(self, stack_graph):
        with pytest.raises(ValueError, match="8 entries"):
            scoring.potential(stack_graph, torch.zeros(2, 5, 7, dtype=torch.float64))


class TestFastHeuristics:
    def test_straight_line_collision(self):
        scene = _scene(cube=(0.1, 0.0, 0.1), obstacle=(0.1, 0.3, 0.1))
        graph = SceneGraph.from_scene(scene, [Relation("grasped", "cube")], kinematics=PointKinematics())
        start = torch.tensor([[0.0, 0.0, 0.1], [0.0, 0.15, 0.1], [0.0, 0.0, 0.1], [0.0, 0.3, 0.1]], dtype=torch.float64)
        end = torch.tensor([[0.2, 0.0, 0.1], [0.2, 0.15, 0.1], [0.1, 0.0, 0.13], [0.1, 0.3, 0.13]], dtype=torch.float64)
        penalty = scoring.straight_line_collision(graph, start, end)
        assert penalty[0] > 0  # through the cube
        assert penalty[1] == 0  # between the two
        assert penalty[2] == 0  # ending at the cube to grasp it is exempt
        assert penalty[3] > 0  # ending in an object no relation names is not

    def test_progress_toward_the_subject_then_the_target(self, stack_graph):
        start = torch.tensor([0.1, 0.0, 0.15], dtype=torch.float64)
        toward = torch.tensor([0.1, 0.0, 0.1], dtype=torch.float64)
        progress = scoring.relation_progress(stack_graph, start.expand(2, 3), torch.stack([toward, start + 0.05]))
        assert progress[0].item() == pytest.approx(0.05)
        assert progress[1] < 0

        holding = SceneGraph.from_scene(
            _scene(tcp=(0.1, 0.0, 0.03), opening=0.04, cubeA=A, cubeB=B),
            [Relation("on_top", "cubeA", "cubeB")],
            kinematics=PointKinematics(),
        )
        tcp = torch.tensor([0.1, 0.0, 0.03], dtype=torch.float64)
        above_b = torch.tensor([0.1, 0.15, 0.07], dtype=torch.float64)
        phi_now = holding.violations().item()
        assert scoring.relation_progress(holding, tcp, above_b).item() == pytest.approx(phi_now)


PANDA_RELATIONS = [Relation("grasped", "cube"), Relation("near", "other", "gripper")]


def _panda_scene():
    # The obstacle, which no relation names, sits in the way of the random plans: collisions are active.
    return _scene(tcp=(0.0, 0.0, 0.17), cube=(0.05, 0.05, 0.02), other=(0.1, -0.1, 0.02), obstacle=(0.0, 0.05, 0.22))


@pytest.fixture(scope="module")
def panda_graph():
    return SceneGraph.from_scene(
        _panda_scene(),
        PANDA_RELATIONS,
        kinematics=PandaKinematics(dtype=torch.float64),
        collisions=CollisionOptions(iterations=40),
    )


class TestThroughPandaKinematics:

    def _joints(self, batch=4, length=12):
        g = torch.Generator().manual_seed(0)
        rest = torch.tensor(REST + (OPEN,), dtype=torch.float64)
        return rest + 0.1 * torch.randn(batch, length, 8, generator=g, dtype=torch.float64)

    def test_step_against_the_gradient_lowers_u(self, panda_graph):
        graph = panda_graph
        joints = self._joints().requires_grad_()
        goal = torch.tensor([0.1, 0.0, 0.1], dtype=torch.float64)
        u = scoring.potential(graph, joints, final_goal=goal)
        assert (scoring.score_terms(graph, joints)["collision"] > 0).all() and (scoring.score_terms(graph, joints)["reach"] > 0).all()
        (grad,) = torch.autograd.grad(u.sum(), joints)
        assert torch.isfinite(grad).all() and (grad[..., :7].abs().sum((-1, -2)) > 0).all()
        step = 1e-3 * grad / grad.abs().amax()
        with torch.no_grad():
            assert (scoring.potential(graph, joints - step, final_goal=goal) < u).all()
            assert (scoring.potential(graph, joints + step, final_goal=goal) > u).all()

    def test_gradient_matches_finite_differences(self, panda_graph):
        graph = panda_graph
        joints = self._joints(batch=2, length=8).requires_grad_()
        direction = torch.randn(joints.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        direction[..., 7] = 0.0  # the gripper switches are discrete
        (grad,) = torch.autograd.grad(scoring.potential(graph, joints).sum(), joints)
        eps = 1e-6
        with torch.no_grad():
            ahead, behind = scoring.potential(graph, joints + eps * direction), scoring.potential(graph, joints - eps * direction)
            numeric = (ahead - behind) / (2 * eps)
        assert torch.allclose((grad * direction).sum((-1, -2)), numeric, rtol=1e-4, atol=1e-7)


def test_collision_penalties_equal_score_terms_under_each_option(panda_graph):
    import dataclasses

    from forge_tree.modules.scene.scoring import collision_penalties

    g = torch.Generator().manual_seed(3)
    rest = torch.tensor(REST + (OPEN,), dtype=torch.float64)
    joints = rest + 0.3 * torch.randn(6, 1, 8, generator=g, dtype=torch.float64)  # one pose per plan
    loose = panda_graph.collision_options
    options = [loose, dataclasses.replace(loose, link_margin=0.0, object_margin=0.0)]
    shared = collision_penalties(panda_graph, joints, options)
    for option, penalty in zip(options, shared):
        alone = scoring.score_terms(
            SceneGraph.from_scene(_panda_scene(), PANDA_RELATIONS, kinematics=panda_graph.kinematics, collisions=option),
            joints,
        )["collision"]
        assert penalty.shape == (6,)
        assert torch.equal(penalty, alone)
    assert (shared[0] > shared[1]).any() and (shared[0] >= shared[1]).all()


class TestWall:
    """A peg (10 cm half length) held at the point TCP, and a 10 cm deep hole along world x whose
    face is at x = 0.35: two plans leave the peg inserted, one along the axis, one sweeping through
    the wall from 3 cm aside."""

    @staticmethod
    def _graph(weights=None, peg=(0.1, 0.0, 0.1), opening=0.04, collisions=None, predicates=None):
        scene = _scene(tcp=peg, opening=opening, hole=(0.45, 0.0, 0.1))
        scene["peg"] = _box(peg)
        scene["peg", "half_size"] = torch.tensor([0.1, 0.02, 0.02], dtype=torch.float64)
        scene["hole", "half_size"] = torch.tensor([0.1, 0.023, 0.023], dtype=torch.float64)
        return SceneGraph.from_scene(
            scene, [Relation("inserted", "peg", "hole")], kinematics=PointKinematics(), weights=weights,
            collisions=collisions, predicates=predicates,
        )

    @staticmethod
    def _plans():
        straight = _plan((0.1, 0.0, 0.1), ((0.35, 0.0, 0.1), CLOSED, 16))
        swept = _plan((0.1, 0.0, 0.1), ((0.3, 0.03, 0.1), CLOSED, 8), ((0.35, 0.0, 0.1), CLOSED, 8))
        return torch.stack([straight, swept])

    def test_only_the_plan_through_the_wall_pays(self):
        import dataclasses

        off, on = self._graph(), self._graph(dataclasses.replace(ScoreWeights(), wall=2.0))
        assert off.held_objects()[off.index("peg")]
        plans = self._plans()
        terms = scoring.score_terms(on, plans)
        assert (scoring.score_terms(off, plans)["wall"] == 0).all()
        assert terms["relation"].abs().max() < 1e-12  # both end inserted
        assert terms["wall"][0] == 0.0 and terms["wall"][1] > 0.05
        torch.testing.assert_close(scoring.potential(on, plans) - scoring.potential(off, plans), 2.0 * terms["wall"])
        torch.testing.assert_close(scoring.plan_return(off, plans) - scoring.plan_return(on, plans), 2.0 * terms["wall"])

    def test_the_swept_plans_wall_is_its_tokens_past_the_face(self):
        import dataclasses

        from forge_tree.modules.scene.scoring import rollout
        from forge_tree.modules.scene.predicates import wall_violation

        graph = self._graph(dataclasses.replace(ScoreWeights(), wall=1.0))
        swept = self._plans()[1]
        peg = rollout(graph, swept).object_position[:, graph.index("peg")]
        eye = torch.eye(3, dtype=torch.float64)
        half, hole = graph.objects["half_size"], graph.index("hole")
        expected = sum(
            wall_violation(p, eye, half[graph.index("peg")], graph.objects["position"][hole], eye, half[hole],
                           slack=graph.predicate_options.inserted_slack)
            for p in peg
        )
        torch.testing.assert_close(scoring.score_terms(graph, swept)["wall"], expected)

    def test_an_open_object_is_never_checked_against_the_arm(self):
        # the hand passes through the channel 8 cm from the hole's centre, beyond the contact radius
        tcp = (0.53, 0.0, 0.05)
        plan = _plan(tcp, (tcp, OPEN, 2))
        far = (-0.2, 0.3, 0.02)  # the peg on the table, not held
        box = self._graph(peg=far, opening=0.08)
        hole = self._graph(peg=far, opening=0.08, collisions=CollisionOptions(open_objects=("hole",)))
        assert hole.open_objects.tolist() == [name == "hole" for name in hole.object_names]
        assert not box.open_objects.any()
        assert scoring.score_terms(hole, plan)["collision"] == 0.0 and scoring.score_terms(box, plan)["collision"] > 0.0

    def test_an_unknown_open_object_is_named(self):
        with pytest.raises(ValueError, match=r"open_objects names \['socket'\]"):
            self._graph(collisions=CollisionOptions(open_objects=("socket",)))


class TestApproach:
    """TestWall's peg and channel (face at x = 0.35): two plans line the peg up and push it in, one
    lined up 5 cm before the face, one that first comes 5 mm short of it 1 cm aside (as a
    motion-planner demo does); neither touches the wall."""

    EARLY = ((0.2, 0.01, 0.1), (0.24, 0.0, 0.1))  # peg centres: the head 15 cm, then 1 cm, before the face
    LATE = ((0.245, 0.01, 0.1), (0.24, 0.0, 0.1))  # the head 5 mm before the face, 1 cm aside

    @classmethod
    def _plans(cls):
        return torch.stack([
            _plan((0.1, 0.0, 0.1), (first, CLOSED, 6), (second, CLOSED, 4), ((0.35, 0.0, 0.1), CLOSED, 6))
            for first, second in (cls.EARLY, cls.LATE)
        ])

    @staticmethod
    def _graph(predicates=None, **weights):
        import dataclasses

        return TestWall._graph(dataclasses.replace(ScoreWeights(), **weights), predicates=predicates)

    def test_only_the_late_plan_pays(self):
        off, on = self._graph(), self._graph(approach=3.0, wall=1.0)
        plans = self._plans()
        terms = scoring.score_terms(on, plans)
        assert (scoring.score_terms(off, plans)["approach"] == 0).all()
        assert terms["relation"].abs().max() < 1e-12 and (terms["wall"] == 0).all()
        assert terms["approach"][0] == 0.0 and terms["approach"][1] > 0.01
        torch.testing.assert_close(scoring.potential(on, plans) - scoring.potential(off, plans), 3.0 * terms["approach"])
        torch.testing.assert_close(scoring.plan_return(off, plans) - scoring.plan_return(on, plans), 3.0 * terms["approach"])

    def test_the_term_is_the_predicate_summed_over_tokens(self):
        from forge_tree.modules.scene.scoring import rollout
        from forge_tree.modules.scene.predicates import approach_violation

        graph = self._graph(approach=1.0)
        late = self._plans()[1]
        peg = rollout(graph, late).object_position[:, graph.index("peg")]
        eye = torch.eye(3, dtype=torch.float64)
        half, hole = graph.objects["half_size"], graph.index("hole")
        options = graph.predicate_options
        expected = sum(
            approach_violation(p, eye, half[graph.index("peg")], graph.objects["position"][hole], eye, half[hole],
                               standoff=options.approach_standoff, slack=options.inserted_slack)
            for p in peg
        )
        torch.testing.assert_close(scoring.score_terms(graph, late)["approach"], expected)
        assert options.approach_standoff == 0.01

    def test_a_standoff_of_2_mm_lets_the_late_plan_pass(self):
        from forge_tree.modules.scene.options import PredicateOptions

        graph = self._graph(PredicateOptions(approach_standoff=0.002), approach=1.0)
        assert scoring.score_terms(graph, self._plans())["approach"].abs().max() == 0.0


class TestRetreat:
    """TestWall's peg and channel (face at x = 0.35, the peg's end 10 cm ahead of its centre): one
    plan pushes the peg straight in, one pushes it 5 cm in, pulls it 3 cm back and pushes again."""

    @staticmethod
    def _plans():
        straight = _plan((0.1, 0.0, 0.1), ((0.25, 0.0, 0.1), CLOSED, 8), ((0.35, 0.0, 0.1), CLOSED, 12))
        in_out = _plan(
            (0.1, 0.0, 0.1), ((0.3, 0.0, 0.1), CLOSED, 8), ((0.27, 0.0, 0.1), CLOSED, 4), ((0.35, 0.0, 0.1), CLOSED, 8)
        )
        return torch.stack([straight, in_out])

    @staticmethod
    def _graph(**weights):
        import dataclasses

        return TestWall._graph(dataclasses.replace(ScoreWeights(), **weights))

    def test_the_pulled_back_depth_is_the_term(self):
        off, on = self._graph(), self._graph(retreat=5.0)
        plans = self._plans()
        terms = scoring.score_terms(on, plans)
        assert (scoring.score_terms(off, plans)["retreat"] == 0).all()
        assert terms["relation"].abs().max() < 1e-12  # both end inserted
        assert terms["retreat"][0] == 0.0
        assert terms["retreat"][1].item() == pytest.approx(0.03, abs=1e-12)
        torch.testing.assert_close(scoring.potential(on, plans) - scoring.potential(off, plans), 5.0 * terms["retreat"])
        torch.testing.assert_close(scoring.plan_return(off, plans) - scoring.plan_return(on, plans), 5.0 * terms["retreat"])

    def test_backing_off_before_the_face_is_free(self):
        # the end stops 2 cm before the face, backs off 3 cm, then goes in
        plan = _plan((0.1, 0.0, 0.1), ((0.23, 0.0, 0.1), CLOSED, 8), ((0.2, 0.0, 0.1), CLOSED, 4),
                     ((0.35, 0.0, 0.1), CLOSED, 8))
        assert scoring.score_terms(self._graph(retreat=1.0), plan)["retreat"] == 0.0

    def test_the_gradient_pushes_the_pulled_back_token_in(self):
        graph = self._graph(retreat=1.0)
        plan = self._plans()[1].clone().requires_grad_(True)
        (gradient,) = torch.autograd.grad(scoring.score_terms(graph, plan)["retreat"], plan)
        # TCP x of the token at the deepest point before the pull-back, and of the last one pulled back
        assert gradient[7, 0] > 0 and gradient[11, 0] < 0
        assert gradient[:7].abs().max() == 0 and gradient[12:].abs().max() == 0
        assert gradient[..., 1:].abs().max() == 0

    def test_depth_of_the_scene_graph(self):
        graph = self._graph()
        assert graph.insertion_depth().item() == pytest.approx(-0.15, abs=1e-12)  # the end at 0.2, face 0.35
        free = SceneGraph.from_scene(_scene(cube=(0.1, 0.0, 0.02)), [], kinematics=PointKinematics())
        assert free.insertion_depth().shape == (0,)


def _stack_graph(*, scene=None, predicates=None, collisions=None, **weights):
    """A graph of StackCube's goal, ``on_top(cubeA, cubeB)``, with these score weight overrides."""
    return SceneGraph.from_scene(
        _scene(cubeA=A, cubeB=B) if scene is None else scene, [Relation("on_top", "cubeA", "cubeB")],
        kinematics=PointKinematics(), predicates=predicates, collisions=collisions,
        weights=dataclasses.replace(ScoreWeights(), **weights),
    )


class TestOverlap:
    """StackCube's pick and place, once as planned (A set down resting on B) and once pressing A
    7 mm into B, where a simulated cube cannot go and the arm then drags it across B's top."""

    _graph = staticmethod(_stack_graph)

    @staticmethod
    def _plans():
        pressed = [((0.1, 0.15, 0.053), g, n) if target == (0.1, 0.15, 0.06) else (target, g, n)
                   for target, g, n in PICK_AND_PLACE]
        return torch.stack([_plan((0.1, 0.0, 0.15), *PICK_AND_PLACE), _plan((0.1, 0.0, 0.15), *pressed)])

    def test_resting_is_free_and_pressing_in_costs_its_depth_on_every_token(self):
        off, on = self._graph(), self._graph(overlap=10.0)
        plans = self._plans()
        terms = scoring.score_terms(on, plans)
        assert (scoring.score_terms(off, plans)["overlap"] == 0).all()
        assert terms["overlap"][0].abs() < 1e-12  # resting: the boxes touch
        # 7 mm from the last lowering token on: 1 token down, 4 opening, 8 lifting (A stays where it was let go)
        assert terms["overlap"][1].item() == pytest.approx(0.007 * 13, abs=1e-12)
        torch.testing.assert_close(scoring.potential(on, plans) - scoring.potential(off, plans), 10.0 * terms["overlap"])
        torch.testing.assert_close(scoring.plan_return(off, plans) - scoring.plan_return(on, plans), 10.0 * terms["overlap"])

    def test_the_gradient_lifts_the_pressed_cube(self):
        plan = self._plans()[1].clone().requires_grad_(True)
        (gradient,) = torch.autograd.grad(scoring.score_terms(self._graph(overlap=1.0), plan)["overlap"], plan)
        lowered = 8 + 4 + 8 + 8 + 8 - 1  # the last token of the move down onto B
        assert gradient[lowered, 2] < 0  # raising the TCP there (and A with it) lowers the term
        # the other token it reaches is the grasp's (A's offset from the TCP is fixed there)
        assert gradient[8, 2] > 0 and (gradient.abs() > 0).sum() == 2 and gradient[..., :2].abs().max() == 0

    def test_open_objects_never_overlap(self):
        graph = _stack_graph(overlap=1.0, collisions=CollisionOptions(open_objects=("cubeB",)))
        assert scoring.score_terms(graph, self._plans()[1])["overlap"] == 0.0


class TestSettle:
    """StackCube's pick and place opens the gripper on the token after A arrives over B, at the end
    of a 9 cm descent in 8 equal steps; a settled plan holds A there 4 more tokens first."""

    _graph = staticmethod(_stack_graph)

    @staticmethod
    def _plans():
        settled = [*PICK_AND_PLACE[:5], ((0.1, 0.15, 0.06), CLOSED, 4), *PICK_AND_PLACE[5:-1], ((0.1, 0.15, 0.15), OPEN, 4)]
        return torch.stack([_plan((0.1, 0.0, 0.15), *PICK_AND_PLACE), _plan((0.1, 0.0, 0.15), *settled)])

    @pytest.mark.parametrize(("window", "descent_steps"), [(4, 3), (8, 7)])
    def test_the_distance_moved_in_the_window_before_the_release(self, window, descent_steps):
        off, on = self._graph(), self._graph(settle=2.0, settle_tokens=window)
        plans = self._plans()
        terms = scoring.score_terms(on, plans)
        assert (scoring.score_terms(off, plans)["settle"] == 0).all()
        # the release is the first opening token, so the window ends on it and holds descent_steps
        # of the descent's 8 steps
        assert terms["settle"][0].item() == pytest.approx(descent_steps * 0.09 / 8, abs=1e-9)
        if window == 4:
            assert terms["settle"][1].abs() < 1e-12  # still over the window: nothing moved
        torch.testing.assert_close(scoring.potential(on, plans) - scoring.potential(off, plans), 2.0 * terms["settle"])
        torch.testing.assert_close(scoring.plan_return(off, plans) - scoring.plan_return(on, plans), 2.0 * terms["settle"])

    def test_an_object_already_held_and_never_released_costs_nothing(self):
        graph = _stack_graph(scene=_scene(tcp=(0.1, 0.0, 0.03), opening=0.04, cubeA=A, cubeB=B), settle=1.0)
        carry = _plan((0.1, 0.0, 0.03), ((0.1, 0.15, 0.15), CLOSED, 8))
        assert scoring.score_terms(graph, carry)["settle"] == 0.0
        drop = _plan((0.1, 0.0, 0.03), ((0.1, 0.15, 0.15), CLOSED, 8), ((0.1, 0.15, 0.15), OPEN, 1))
        assert scoring.score_terms(graph, drop)["settle"] > 0.1  # let go at the end of a 19 cm move

    def test_an_empty_window_is_refused(self):
        with pytest.raises(ValueError, match="settle_tokens"):
            ScoreWeights(settle=1.0, settle_tokens=0)


class TestTrackedJoints:
    """The controller model ``q_t = q_{t-1} + g (a_t - q_{t-1})`` from the observed arm joints."""

    @staticmethod
    def _graph(gain, arm_joints=(0.1, 0.0, 0.15, 0.0, 0.0, 0.0, 0.0), **weights):
        scene = _scene(cubeA=A, cubeB=B)
        if arm_joints is not None:
            scene["arm_joints"] = torch.tensor(arm_joints, dtype=torch.float64)
        return _stack_graph(scene=scene, predicates=PredicateOptions(tracking_gain=gain), **weights)

    def test_each_token_moves_the_gain_of_the_way_from_the_observed_joints(self):
        graph = self._graph(0.4)
        plans = torch.randn(3, 6, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        tracked = tracked_joints(graph, plans)
        q = graph.gripper["arm_joints"].expand(3, 7)
        for t in range(6):  # the recursion by hand
            q = q + 0.4 * (plans[:, t, :7] - q)
            torch.testing.assert_close(tracked[:, t, :7], q)
        assert torch.equal(tracked[..., 7], plans[..., 7])  # the gripper command is the command
        assert tracked_joints(self._graph(1.0), plans) is plans

    def test_gradients_pass(self):
        graph = self._graph(0.3)
        plan = torch.randn(1, 4, 8, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda p: tracked_joints(graph, p), (plan,))

    def test_a_plan_at_rest_on_its_targets_is_where_it_is_sent(self):
        graph = self._graph(0.4)
        start = graph.gripper["arm_joints"]
        resting = torch.cat([start, torch.tensor([OPEN], dtype=torch.float64)]).expand(5, 8)
        torch.testing.assert_close(tracked_joints(graph, resting), resting)

    def test_scores_see_the_lag_and_roughness_the_commands(self):
        plan = _plan((0.1, 0.0, 0.15), ((0.1, 0.15, 0.15), OPEN, 4))  # a 15 cm move in 4 tokens
        lagged, reached = scoring.score_terms(self._graph(0.4), plan), scoring.score_terms(self._graph(1.0), plan)
        assert lagged["roughness"] == reached["roughness"]
        # the point TCP ends short of the move's end: y = 0.015, 0.039, 0.0684, 0.10104 by hand
        final_goal = torch.tensor([0.1, 0.15, 0.15], dtype=torch.float64)
        lagged = scoring.score_terms(self._graph(0.4), plan, final_goal=final_goal)
        assert lagged["terminal"].item() == pytest.approx((0.15 - 0.10104) ** 2, rel=1e-9)
        assert scoring.score_terms(self._graph(1.0), plan, final_goal=final_goal)["terminal"].item() == pytest.approx(0.0)

    def test_a_scene_without_arm_joints_or_a_bad_gain_is_refused(self):
        plan = _plan((0.1, 0.0, 0.15), ((0.1, 0.15, 0.15), OPEN, 4))
        with pytest.raises(KeyError, match="no 'arm_joints' entry"):
            scoring.score_terms(self._graph(0.4, arm_joints=None), plan)
        assert scoring.score_terms(self._graph(1.0, arm_joints=None), plan)["relation"].shape == ()
        for gain in (0.0, 1.5):
            with pytest.raises(ValueError, match="tracking_gain must be in"):
                PredicateOptions(tracking_gain=gain)
        with pytest.raises(ValueError, match="arm_joints has shape"):
            self._graph(0.4, arm_joints=(0.0,) * 9)


class TestHeldObjectsTurnWithTheWrist:
    """A peg held in a top-down grasp and a hole turned 0.3 rad about z from it: turning the last
    joint turns the peg (``attach_rotation``), so ``aligned_with`` depends on the plan and its
    gradient can align the peg; without it the peg keeps its orientation whatever the plan does."""

    @staticmethod
    def _graph(attach_rotation):
        import dataclasses

        from pytorch_kinematics.transforms import matrix_to_quaternion

        from forge_tree.modules.scene.options import PredicateOptions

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
        options = PredicateOptions(aligned_axis=0, aligned_tolerance=0.0)
        graph = SceneGraph.from_scene(
            scene,
            [Relation("aligned_with", "peg", "hole")],
            kinematics=kinematics,
            predicates=dataclasses.replace(options, attach_rotation=attach_rotation),
        )
        assert graph.held_objects()[graph.index("peg")]
        return graph, joints

    @staticmethod
    def _turned(joints, delta):
        """One-token plans: the observed joints, the last one turned by ``delta``, gripper closed."""
        token = torch.cat([joints, torch.tensor([CLOSED], dtype=torch.float64)]).expand(*delta.shape, 8)
        turn = torch.zeros(8, dtype=torch.float64)
        turn[6] = 1.0
        return (token + delta.unsqueeze(-1) * turn).unsqueeze(-2)

    def test_turning_the_wrist_aligns_the_held_peg(self):
        graph, joints = self._graph(True)
        delta = torch.linspace(-0.6, 0.6, 121, dtype=torch.float64)
        violation = scoring.score_terms(graph, self._turned(joints, delta))["relation"]
        assert violation[60].item() == pytest.approx(0.3, abs=1e-6)  # no turn: 0.3 rad off
        assert violation.min() < 1e-3 and delta[violation.argmin()].abs().item() == pytest.approx(0.3, abs=0.011)

    def test_the_gradient_turns_the_wrist_towards_alignment(self):
        graph, joints = self._graph(True)
        delta = torch.zeros((), dtype=torch.float64, requires_grad=True)
        violation = scoring.score_terms(graph, self._turned(joints, delta))["relation"]
        (gradient,) = torch.autograd.grad(violation, delta)
        after = scoring.score_terms(graph, self._turned(joints, -0.05 * gradient.sign()))["relation"]
        assert gradient.abs() > 0.5 and after < violation.detach() - 0.04

    def test_without_attach_rotation_the_peg_keeps_its_orientation(self):
        graph, joints = self._graph(False)
        delta = torch.linspace(-0.6, 0.6, 13, dtype=torch.float64).requires_grad_()
        violation = scoring.score_terms(graph, self._turned(joints, delta))["relation"]
        torch.testing.assert_close(violation, torch.full_like(violation, 0.3))
        assert not violation.requires_grad
