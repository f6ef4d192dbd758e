from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene.options import PredicateOptions, RolloutDynamics
from forge_tree.modules.scene.rollout import held_objects

TOL = PredicateOptions()


def _box(position, half=0.02, orientation=(1.0, 0.0, 0.0, 0.0)):
    return TensorDict(
        position=torch.tensor(position),
        orientation=torch.tensor(orientation),
        half_size=torch.full((3,), half) if isinstance(half, float) else torch.tensor(half),
    )


def _scene(tcp=(0.0, 0.0, 0.2), opening=0.08, goal=None, **objects):
    scene = TensorDict(
        {name: _box(*spec) if isinstance(spec[0], tuple) else _box(spec) for name, spec in objects.items()}
    )
    scene["tcp_position"] = torch.tensor(tcp)
    scene["tcp_orientation"] = torch.tensor([0.0, 1.0, 0.0, 0.0])  # pointing down
    scene["gripper_opening"] = torch.tensor([opening])
    if goal is not None:
        scene["goal_position"] = torch.tensor(goal)
    return scene


class TestFromScene:
    def test_nodes_in_scene_order(self):
        graph = SceneGraph.from_scene(_scene(cubeA=(0.1, 0.0, 0.02), cubeB=(0.0, 0.1, 0.02)), [])
        assert graph.object_names == ("cubeA", "cubeB")
        assert graph.objects["position"].shape == (2, 3)
        assert graph.batch_size == torch.Size([])
        assert graph.index("cubeB") == 1

    def test_quaternions_are_normalized(self):
        scene = _scene(cube=((0.0, 0.0, 0.02), 0.02, (2.0, 0.0, 0.0, 0.0)))
        graph = SceneGraph.from_scene(scene, [])
        assert torch.allclose(graph.objects["orientation"], torch.tensor([[1.0, 0.0, 0.0, 0.0]]))

    def test_relation_naming_a_missing_object_lists_the_present_ones(self):
        scene = _scene(cubeA=(0.1, 0.0, 0.02), cubeB=(0.0, 0.1, 0.02))
        with pytest.raises(KeyError, match=r"'cubeC'.*cubeA.*cubeB"):
            SceneGraph.from_scene(scene, [Relation("on_top", "cubeC", "cubeB")])
        with pytest.raises(KeyError, match="'goal'"):  # no goal_position in this scene
            SceneGraph.from_scene(scene, [Relation("near", "cubeA", "goal")])

    def test_released_asks_for_the_gripper_to_let_go(self):
        relations = [Relation("on_top", "cubeA", "cubeB"), Relation("released", "cubeA")]
        closed = _scene(tcp=(0.0, 0.0, 0.06), opening=0.04, cubeA=(0.0, 0.0, 0.06), cubeB=(0.0, 0.0, 0.02))
        opened = _scene(tcp=(0.0, 0.0, 0.06), opening=0.08, cubeA=(0.0, 0.0, 0.06), cubeB=(0.0, 0.0, 0.02))
        held = SceneGraph.from_scene(closed, relations).violations(TOL)
        let_go = SceneGraph.from_scene(opened, relations).violations(TOL)
        assert held[0] == 0.0 and held[1] > 0.0
        assert torch.equal(let_go, torch.zeros(2))
        with pytest.raises(ValueError, match="released"):
            SceneGraph.from_scene(closed, [Relation("released", "cubeA", "cubeB")])

    @pytest.mark.parametrize("key", ["position", "orientation", "half_size"])
    def test_nan_pose_is_refused_naming_the_node(self, key):
        scene = _scene(cubeA=(0.1, 0.0, 0.02), cubeB=(0.0, 0.1, 0.02))
        scene["cubeB", key][0] = float("nan")
        with pytest.raises(ValueError, match=rf"'cubeB'.*{key}"):
            SceneGraph.from_scene(scene, [])

    def test_nan_tcp_and_goal_are_refused(self):
        scene = _scene(cube=(0.1, 0.0, 0.02))
        scene["tcp_position"][2] = float("inf")
        with pytest.raises(ValueError, match="'gripper'"):
            SceneGraph.from_scene(scene, [])
        with pytest.raises(ValueError, match="'goal'"):
            SceneGraph.from_scene(_scene(goal=(0.0, float("nan"), 0.1), cube=(0.1, 0.0, 0.02)), [])

    def test_malformed_scenes_are_refused(self):
        scene = _scene(cube=(0.1, 0.0, 0.02))
        del scene["cube", "half_size"]
        with pytest.raises(KeyError, match="'cube'.*'half_size'"):
            SceneGraph.from_scene(scene, [])
        scene = _scene(cube=((0.0, 0.0, 0.02), 0.02, (0.0, 0.0, 0.0, 0.0)))
        with pytest.raises(ValueError, match="zero orientation"):
            SceneGraph.from_scene(scene, [])
        scene = _scene(cube=(0.1, 0.0, 0.02))
        del scene["gripper_opening"]
        with pytest.raises(KeyError, match="gripper_opening"):
            SceneGraph.from_scene(scene, [])
        scene = _scene(cube=(0.1, 0.0, 0.02))
        scene["gripper_opening"] = torch.tensor(0.08)
        with pytest.raises(ValueError, match=r"gripper_opening.*\[\.\.\., 1\]"):
            SceneGraph.from_scene(scene, [])
        with pytest.raises(ValueError, match="reserved"):
            SceneGraph.from_scene(_scene(table=(0.1, 0.0, 0.02)), [])

    def test_the_grasp_point_of_a_batch_is_each_scene_s_own(self):
        # "bar" is a cube in one scene and a 10 cm bar in the other; the TCP hovers over one end.
        cube = _scene(tcp=(0.08, 0.0, 0.05), bar=((0.0, 0.0, 0.02), 0.02))
        bar = _scene(tcp=(0.08, 0.0, 0.05), bar=((0.0, 0.0, 0.02), (0.1, 0.02, 0.02)))
        relations = [Relation("grasped", "bar")]
        alone = [SceneGraph.from_scene(s, relations).violations(TOL) for s in (cube, bar)]
        both = SceneGraph.from_scene(torch.stack([cube, bar]), relations).violations(TOL)
        assert torch.equal(both, torch.stack(alone))
        # the cube is held at its centre (8.6 cm from the TCP), the bar at x = 0.08 (3 cm below it);
        # both less the 3 cm radius, plus the open gripper's 8 cm less the closed width (4 cm + 1 cm)
        expected = [math.hypot(0.08, 0.03) - 0.03 + 0.03, 0.0 + 0.03]
        assert both.flatten().tolist() == pytest.approx(expected, abs=1e-6)

    @pytest.mark.parametrize(
        "entry, value, match",
        [
            (("cubeB", "position"), [0.0, math.nan, 0.02], r"'cubeB' has a non-finite position"),
            (("cubeA", "orientation"), [math.inf, 0.0, 0.0, 0.0], r"'cubeA' has a non-finite orientation"),
            ("tcp_position", [0.0, 0.0, math.nan], r"'gripper' has a non-finite position"),
            ("gripper_opening", [math.inf], r"'gripper' has a non-finite opening"),
            ("goal_position", [math.nan, 0.0, 0.1], r"'goal' has a non-finite position"),
            (("cubeB", "half_size"), [0.02, -0.01, 0.02], r"'cubeB' has a negative half_size"),
            ("tcp_orientation", [0.0, 0.0, 0.0, 0.0], r"'gripper' has a zero orientation"),
        ],
    )
    def test_an_invalid_entry_is_refused_by_name(self, entry, value, match):
        scene = _scene(goal=(0.1, 0.1, 0.1), cubeA=(0.1, 0.0, 0.02), cubeB=(0.0, 0.1, 0.02))
        SceneGraph.from_scene(scene, [])  # valid as built
        scene[entry] = torch.tensor(value)
        with pytest.raises(ValueError, match=match):
            SceneGraph.from_scene(scene, [])

    @pytest.mark.parametrize(
        "relation, match",
        [
            (Relation("stacked", "cubeA", "cubeB"), "unknown relation kind"),
            (Relation("on_top", "table", "cubeB"), "accepts"),
            (Relation("in", "cubeA", "table"), "accepts"),
            (Relation("near", "cubeA"), "needs a reference"),
            (Relation("near", "cubeA", "cubeA"), "itself"),
        ],
    )
    def test_malformed_relations_are_refused(self, relation, match):
        scene = _scene(cubeA=(0.1, 0.0, 0.02), cubeB=(0.0, 0.1, 0.02))
        with pytest.raises(ValueError, match=match):
            SceneGraph.from_scene(scene, [relation])


class TestRelationsOnTheScene:
    def test_violations_hand_computed(self):
        scene = _scene(
            tcp=(0.1, 0.0, 0.03),
            opening=0.04,
            goal=(0.3, 0.0, 0.2),
            cubeA=(0.1, 0.0, 0.02),
            cubeB=(0.0, 0.1, 0.02),
        )
        relations = [
            Relation("on_top", "cubeA", "cubeB"),
            Relation("on_top", "cubeB", "table"),
            Relation("left_of", "cubeB", "cubeA"),
            Relation("near", "cubeA", "goal"),
            Relation("grasped", "cubeA"),
            Relation("grasped", "cubeB"),
            Relation("aligned_with", "cubeA", "cubeB"),
        ]
        graph = SceneGraph.from_scene(scene, relations)
        expected = torch.tensor(
            [
                math.hypot(0.1, 0.1) - 0.02 + (0.04 - 0.01),  # beside B, at B's height
                0.0,  # B rests on the table
                0.0,  # B at y = 0.1 is left of A at y = 0
                math.hypot(0.2, 0.18) - 0.025,
                0.0,  # the TCP is on A, the gripper closed to A's width
                math.hypot(0.1, 0.1, 0.01) - 0.03,
                0.0,
            ]
        )
        assert torch.allclose(graph.violations(TOL), expected, atol=1e-6)
        sat = graph.satisfaction(TOL)
        assert torch.equal(sat == 1.0, expected == 0.0)
        assert torch.equal(held_objects(graph, TOL), torch.tensor([True, False]))

    def test_angular_relations_use_their_own_gamma(self):
        tilted = (math.cos(0.25), math.sin(0.25), 0.0, 0.0)  # 0.5 rad about x
        scene = _scene(cubeA=((0.1, 0.0, 0.02), 0.02, tilted), cubeB=(0.0, 0.1, 0.02))
        options = PredicateOptions(angular_gamma=2.0, aligned_tolerance=0.0)
        graph = SceneGraph.from_scene(scene, [Relation("aligned_with", "cubeA", "cubeB")])
        assert graph.violations(options).item() == pytest.approx(0.5, abs=1e-6)
        assert graph.satisfaction(options).item() == pytest.approx(2 * torch.sigmoid(torch.tensor(-1.0)).item(), abs=1e-6)

    def test_tipped_object_uses_its_vertical_extent(self):
        tipped = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)  # y up
        scene = _scene(peg=((0.0, 0.0, 0.01), (0.05, 0.01, 0.03), tipped))
        graph = SceneGraph.from_scene(scene, [Relation("on_top", "peg", "table")])
        assert graph.violations(TOL).item() == pytest.approx(0.0, abs=1e-6)

    def test_batched_scene_matches_single_scenes(self):
        scenes = [
            _scene(cubeA=(0.1, 0.0, 0.02), cubeB=(0.0, 0.1, 0.02)),
            _scene(cubeA=(0.0, 0.1, 0.06), cubeB=(0.0, 0.1, 0.02)),
        ]
        relations = [Relation("on_top", "cubeA", "cubeB"), Relation("left_of", "cubeA", "cubeB")]
        batched = SceneGraph.from_scene(torch.stack(scenes), relations)
        assert batched.batch_size == torch.Size([2])
        single = torch.stack([SceneGraph.from_scene(s, relations).violations(TOL) for s in scenes])
        assert torch.allclose(batched.violations(TOL), single)
        assert batched.violations(TOL)[1, 0] == 0.0

    def test_repr_lists_objects_and_relations(self):
        graph = SceneGraph.from_scene(_scene(cube=(0.1, 0.0, 0.02)), [Relation("grasped", "cube")])
        assert "grasped(cube)" in repr(graph) and "'cube'" in repr(graph)


@pytest.mark.parametrize(("opening", "held_without_drag", "held_with_drag"), [(0.04, True, True), (0.0, True, False)])
def test_an_empty_closed_gripper_on_a_cube_holds_it_only_without_the_drag(opening, held_without_drag, held_with_drag):
    """StackPyramid's push: the closed fingers on cubeA's top, the TCP 2.9 cm above its centre (within
    the 3 cm grasp radius). With the drag on, fingers closed past half the cube's width hold nothing."""
    scene = _scene(tcp=(0.0, 0.0, 0.049), opening=opening, cubeA=(0.0, 0.0, 0.02))
    graph = SceneGraph.from_scene(scene, [])
    assert bool(held_objects(graph, TOL, RolloutDynamics())[0]) is held_without_drag
    assert bool(held_objects(graph, TOL, RolloutDynamics(drag_height=0.03))[0]) is held_with_drag


@pytest.mark.parametrize("options", [{"drag_height": -0.01}, {"drag_radius": 0.0}])
def test_bad_drag_options_name_the_field(options):
    with pytest.raises(ValueError, match="drag_height must be >= 0 and drag_radius > 0"):
        RolloutDynamics(**options)


def test_the_graph_holds_no_tolerances_they_are_the_callers():
    """One graph, two judges: the same scene under two ``near`` radii."""
    scene = _scene(cube=(0.1, 0.0, 0.02), goal=(0.14, 0.0, 0.02))
    graph = SceneGraph.from_scene(scene, [Relation("near", "cube", "goal")])
    assert graph.violations(PredicateOptions(near_radius=0.025)).item() == pytest.approx(0.015, abs=1e-6)
    assert graph.violations(PredicateOptions(near_radius=0.05)).item() == 0.0
    assert not hasattr(graph, "predicate_options") and not hasattr(graph, "weights")


def test_progress_potential_adds_each_unmet_relations_reach_to_its_violation():
    scene = _scene(tcp=(0.1, 0.0, 0.2), cubeA=(0.1, 0.0, 0.02), cubeB=(0.0, 0.0, 0.02),
                   goal=(0.3, 0.0, 0.1))
    options = PredicateOptions()
    relations = [Relation("on_top", "cubeA", "cubeB"), Relation("near", "gripper", "goal")]
    graph = SceneGraph.from_scene(scene, relations)
    # on_top: 10 cm off (2 cm tolerated) and 4 cm low (1 cm tolerated): 0.11, unmet, TCP 18 cm from cubeA;
    # near(gripper, goal): |(0.2, 0, -0.1)| - 2.5 cm, and a gripper subject adds no reach
    near = math.hypot(0.2, 0.1) - options.near_radius
    assert graph.progress_potential(options).item() == pytest.approx(-(0.11 + 0.18 + near), abs=1e-5)
    met = SceneGraph.from_scene(_scene(tcp=(0.3, 0.0, 0.1), cubeA=(0.0, 0.0, 0.06), cubeB=(0.0, 0.0, 0.02),
                                       goal=(0.3, 0.0, 0.1)), relations)
    assert met.progress_potential(options).item() == pytest.approx(0.0, abs=1e-4)  # the TCP away counts nothing


def test_progress_potential_reaches_behind_an_object_it_must_push_and_above_one_it_must_lift():
    options = PredicateOptions(near_radius=0.1)
    tcp = (0.0, 0.0, 0.2)
    on_table = SceneGraph.from_scene(_scene(tcp=tcp, cube=(0.1, 0.0, 0.02), goal=(0.4, 0.0, 0.001)),
                                     [Relation("near", "cube", "goal")])
    # the goal lies 30 cm away on the table (0.2 m past the radius): the TCP's target is the push
    # point 2 cm + 5 mm behind the cube, at its height
    push = math.dist(tcp, (0.1 - 0.025, 0.0, 0.02))
    near = math.hypot(0.3, 0.019) - 0.1
    assert on_table.progress_potential(options).item() == pytest.approx(-(near + push), abs=1e-5)
    lifted = SceneGraph.from_scene(_scene(tcp=tcp, cube=(0.1, 0.0, 0.02), goal=(0.4, 0.0, 0.3)),
                                   [Relation("near", "cube", "goal")])
    near = math.hypot(0.3, 0.28) - 0.1  # a goal in the air is reached by a grasp: the cube's centre
    assert lifted.progress_potential(options).item() == pytest.approx(-(near + math.dist(tcp, (0.1, 0.0, 0.02))),
                                                                      abs=1e-5)


def test_progress_potential_pulls_the_tcp_to_the_object_it_must_move():
    graph = SceneGraph.from_scene(_scene(cubeA=(0.1, 0.0, 0.02), cubeB=(0.0, 0.0, 0.02)),
                                  [Relation("on_top", "cubeA", "cubeB")])
    state = graph.state()
    tcp = state.tcp_position.clone().requires_grad_(True)
    potential = graph.progress_potential(PredicateOptions(), state._replace(tcp_position=tcp))
    (grad,) = torch.autograd.grad(potential, tcp)
    toward = torch.tensor([0.1, 0.0, 0.02]) - tcp.detach()
    assert torch.allclose(grad, toward / toward.norm(), atol=1e-3)  # ascent moves the TCP straight to cubeA
