from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from forge_tree.envs.agreement import episode_scene, relation_agreement, state_success
from forge_tree.envs.relation_parser import (
    PHRASINGS,
    InstructionParseError,
    RelationParser,
    RuleBasedParser,
    UnknownObjectError,
)
from forge_tree.envs.scenes import TASK_SCENES, SceneAdapter, relation_name, scene_graph_for, task_progress
from forge_tree.envs.task_specs import get_task_spec, supported_tasks
from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene.options import RolloutDynamics
from forge_tree.modules.scene.scorer import PlanScorer

R = Relation
TASK_RELATIONS = {
    "PickCube-v1": [R("near", "cube", "goal")],
    "PushCube-v1": [R("near", "cube", "goal")],
    "StackCube-v1": [R("on_top", "cubeA", "cubeB"), R("released", "cubeA")],
    "StackPyramid-v1": [
        R("near", "cubeA", "cubeB"), R("released", "cubeA"),
        R("on_top", "cubeC", "cubeA"), R("on_top", "cubeC", "cubeB"), R("released", "cubeC"),
    ],
    "PegInsertionSide-v1": [R("near", "peg", "goal"), R("aligned_with", "peg", "hole"), R("inserted", "peg", "hole")],
    "PlugCharger-v1": [
        R("near", "charger", "goal"), R("aligned_with", "charger", "receptacle"), R("inserted", "charger", "receptacle"),
    ],
}


def _box(position, half=0.02):
    return TensorDict(
        position=torch.tensor(position), orientation=torch.tensor([1.0, 0.0, 0.0, 0.0]),
        half_size=torch.full((3,), half),
    )


def _stack_scene(a, b=(0.0, 0.0, 0.02), *, tcp=(0.0, 0.0, 0.3), opening=0.08):
    scene = TensorDict(cubeA=_box(a), cubeB=_box(b))
    scene["tcp_position"] = torch.tensor(tcp)
    scene["tcp_orientation"] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    scene["gripper_opening"] = torch.tensor([opening])
    return scene


class TestParser:
    def test_every_supported_task_has_a_scene_adapter(self):
        assert sorted(TASK_SCENES) == supported_tasks()

    @pytest.mark.parametrize("env_id", sorted(TASK_RELATIONS))
    def test_task_instruction(self, env_id):
        assert SceneAdapter(env_id).relations() == TASK_RELATIONS[env_id]
        assert scene_graph_for(env_id).relations(get_task_spec(env_id).instruction) == TASK_RELATIONS[env_id]

    @pytest.mark.parametrize(
        "env_id, instruction, expected",
        [
            ("StackCube-v1", "Put the red block onto the green one.", TASK_RELATIONS["StackCube-v1"]),
            ("StackCube-v1", "place cubeA on cubeB", TASK_RELATIONS["StackCube-v1"]),
            ("StackCube-v1", "pick up the red cube, then put it on top of the green cube",
             TASK_RELATIONS["StackCube-v1"]),
            ("StackCube-v1", "the red cube on the green cube", [R("on_top", "cubeA", "cubeB")]),
            ("StackCube-v1", "red cube left of the green cube", [R("left_of", "cubeA", "cubeB")]),
            ("StackCube-v1", "move the red cube to the right of the green cube",
             [R("left_of", "cubeB", "cubeA"), R("released", "cubeA")]),
            ("StackCube-v1", "grasp the green cube", [R("grasped", "cubeB")]),
            ("StackPyramid-v1", "put the red cube next to the green cube and then stack the blue cube on both of them",
             [R("near", "cubeA", "cubeB"), R("released", "cubeA"), R("on_top", "cubeC", "cubeA"),
              R("on_top", "cubeC", "cubeB"), R("released", "cubeC")]),
            ("PickCube-v1", "grab the cube and bring it to the target", [R("near", "cube", "goal")]),
            ("PickCube-v1", "move the red cube to the goal", [R("near", "cube", "goal")]),
            ("PegInsertionSide-v1", "insert the peg into the box", TASK_RELATIONS["PegInsertionSide-v1"]),
            ("PlugCharger-v1", "please insert the plug into the socket", TASK_RELATIONS["PlugCharger-v1"]),
        ],
    )
    def test_paraphrases(self, env_id, instruction, expected):
        assert SceneAdapter(env_id).relations(instruction) == expected

    def test_insertion_without_a_goal_node_is_containment(self):
        relations = RuleBasedParser().parse("insert the peg into the hole", ["peg", "hole"])
        assert relations == [R("in", "peg", "hole"), R("aligned_with", "peg", "hole")]

    def test_unreadable_instruction_lists_the_phrasings(self):
        with pytest.raises(InstructionParseError, match="Understood phrasings") as info:
            SceneAdapter("StackCube-v1").relations("juggle the red cube")
        message = str(info.value)
        assert "'juggle the red cube'" in message
        assert all(phrasing in message for phrasing in PHRASINGS)
        assert "cubeA ('red')" in message  # and what X and Y may name

    def test_relation_naming_a_missing_object(self):
        pyramid_words = RuleBasedParser(aliases=TASK_SCENES["StackPyramid-v1"].aliases)
        with pytest.raises(UnknownObjectError, match=r"'cubeC' \('blue'\), which the scene lacks"):
            pyramid_words.parse("stack the blue cube on the green cube", ["cubeA", "cubeB"])
        with pytest.raises(UnknownObjectError, match=r"'cubeC'.*names none of the scene's nodes.*cubeA"):
            SceneAdapter("StackCube-v1").relations("stack cubeC on cubeB")
        with pytest.raises(UnknownObjectError, match="goal position.*lacks"):
            SceneAdapter("StackCube-v1").relations("move the red cube to the goal")
        with pytest.raises(UnknownObjectError, match="two objects named before"):
            SceneAdapter("StackPyramid-v1").relations("stack the blue cube on both")
        with pytest.raises(InstructionParseError, match="non-empty"):
            RuleBasedParser().parse("  ", ["cube"])

    def test_a_custom_parser_plugs_in(self):
        class FixedParser:  # e.g. a VLM behind the same protocol
            def parse(self, instruction, object_names):
                assert "goal" not in object_names and "cubeA" in object_names
                return [R("left_of", "cubeB", "cubeA")]

        assert isinstance(RuleBasedParser(), RelationParser) and isinstance(FixedParser(), RelationParser)
        graph = SceneAdapter("StackCube-v1", parser=FixedParser())(_stack_scene((0.0, 0.1, 0.02)), "anything")
        assert graph.relations == (R("left_of", "cubeB", "cubeA"),)


class TestAdapter:
    def test_planner_and_success_tolerances_differ_where_maniskill_is_looser(self):
        adapter = scene_graph_for("StackCube-v1")
        off_centre = _stack_scene((0.025, 0.0, 0.06))  # 2.5 cm off: ManiSkill still counts it stacked
        graph = adapter(off_centre)
        assert graph.violations(adapter.scorer().tolerances)[0] > 0
        assert graph.violations(adapter.success_predicates)[0] == 0

    def test_progress_on_a_stacked_and_a_held_cube(self):
        adapter = scene_graph_for("StackCube-v1")
        stacked = adapter.progress(_stack_scene((0.0, 0.0, 0.06)))
        assert bool(stacked["satisfied"]) and stacked["satisfaction"].item() == pytest.approx(1.0)
        held = adapter.progress(_stack_scene((0.0, 0.0, 0.06), tcp=(0.0, 0.0, 0.06), opening=0.04))
        assert not bool(held["satisfied"])
        assert held["relation_sat", "on_top_cubeA_cubeB"].item() == pytest.approx(1.0)
        # closed 1 cm narrower than the cube's width + slack: open 1 cm more to let go
        assert held["violation", "released_cubeA"].item() == pytest.approx(0.01, abs=1e-6)
        assert held["relation_sat", "released_cubeA"].item() < 1.0
        far = adapter.progress(_stack_scene((0.3, 0.4, 0.02)))
        assert far["terminal_error"].item() == pytest.approx((0.3**2 + 0.4**2 + 0.04**2) ** 0.5, abs=1e-6)
        # a 2 cm half-size cube: on the table its bottom is at 0, on another cube at 4 cm
        assert far["lift_height"].item() == pytest.approx(0.0, abs=1e-6)
        assert stacked["lift_height"].item() == pytest.approx(0.04, abs=1e-6)

    def test_metrics_read_the_current_frame_of_a_stacked_history(self):
        scene = _stack_scene((0.0, 0.0, 0.06)).unsqueeze(0)
        joints = torch.tensor([[0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.8, 0.04, 0.04]])
        flat = TensorDict(scene=scene, observation=joints, batch_size=[1])
        stacked = TensorDict(scene=scene, observation=torch.stack([joints + 0.5, joints], dim=1), batch_size=[1])
        progress = task_progress("StackCube-v1")
        (from_stack,), (from_frame,) = progress(stacked), progress(flat)
        assert math.isnan(from_stack.pop("insertion_depth")) and math.isnan(from_frame.pop("insertion_depth"))
        assert "collision_penalty" in from_stack and from_stack == from_frame

    def test_scorers_share_one_robot_model(self):
        first, second = scene_graph_for("StackCube-v1"), scene_graph_for("PickCube-v1")
        scene = _stack_scene((0.0, 0.1, 0.02))
        kinematics = first.scorer().kinematics
        assert kinematics is first.scorer(weights={"approach": 1.0}).kinematics is second.scorer().kinematics
        assert kinematics is PlanScorer().kinematics  # every scorer made without one
        joints = torch.zeros(2, 4, 8)
        model = kinematics.model(joints)
        assert kinematics.model(torch.zeros(1)) is model  # built once per dtype and device
        assert first.scorer().potential(first(scene), joints).shape == (2,)

    def test_the_task_s_scorer_with_fields_replaced(self):
        adapter = scene_graph_for("StackPyramid-v1")
        scorer = adapter.scorer()
        assert scorer.dynamics.drag_height == 0.03 and scorer.tolerances.on_top_horizontal_tolerance == 0.035
        ranked = adapter.scorer(predicates={"on_top_horizontal_tolerance": 0.01}, dynamics={"tracking_gain": 0.4},
                                weights={"approach": 10.0})
        assert (ranked.tolerances.on_top_horizontal_tolerance, ranked.tolerances.near_radius) == (0.01, 0.05)
        assert (ranked.dynamics.tracking_gain, ranked.dynamics.drag_height) == (0.4, 0.03)  # the task's drag kept
        assert ranked.weights["approach"] == 10.0 and "approach" not in scorer.weights
        assert adapter.scorer().tolerances == scorer.tolerances  # the adapter is unchanged
        with pytest.raises(ValueError, match="traking_gain"):
            adapter.scorer(dynamics={"traking_gain": 0.4})
        with pytest.raises(ValueError, match=r"unknown score term\(s\) \['settle'\]"):
            adapter.scorer(weights={"settle": 10.0})

    @pytest.mark.parametrize("env_id", supported_tasks())
    def test_graph_from_a_real_env_reset(self, env_id):
        from forge_tree.envs.maniskill import ManiSkillEnv

        env = ManiSkillEnv(env_id)
        try:
            env.set_seed(0)
            td = env.reset()
        finally:
            env.close()
        adapter = scene_graph_for(env_id)
        graph = adapter(td["scene"], td.get("instruction"))
        assert isinstance(graph, SceneGraph) and graph.batch_size == (1,)
        assert list(graph.relations) == TASK_RELATIONS[env_id]
        assert set(graph.object_names) == {o.name for o in get_task_spec(env_id).objects}
        single = adapter(td["scene"][0], td.get("instruction"))  # what the policy passes: one env's scene
        tolerances = adapter.scorer().tolerances
        assert single.batch_size == () and torch.allclose(single.violations(tolerances), graph.violations(tolerances)[0])
        progress = task_progress(env_id).tensors(td)  # joints from the observation
        assert progress.batch_size == (1,)
        assert not progress["satisfied"].any()  # nothing is solved at reset
        assert (progress["terminal_error"] > 0.01).all() and torch.isfinite(progress["terminal_error"]).all()
        assert (progress["lift_height"].abs() < 0.01).all()  # the manipulated object rests on the table
        assert set(progress["relation_sat"].keys()) == {relation_name(r) for r in TASK_RELATIONS[env_id]}
        assert not progress["in_collision"].any() and (progress["collision"] >= 0).all()
        (metrics,) = task_progress(env_id)(td)  # what the evaluation runner reads, per env
        assert metrics["collision"] is False and metrics["satisfied"] is False
        assert metrics["terminal_error"] == pytest.approx(progress["terminal_error"].item())
        assert metrics["lift_height"] == pytest.approx(progress["lift_height"].item())
        has_insertion = any(r.kind == "inserted" for r in TASK_RELATIONS[env_id])
        assert math.isnan(metrics["insertion_depth"]) != has_insertion
        if has_insertion:
            assert metrics["insertion_depth"] < 0  # at reset every bar is outside its hole
        assert 0.0 < metrics["relation_sat"] <= 1.0
        held = {k[len("held_"):]: v for k, v in metrics.items() if k.startswith("held_")}
        assert set(held) == set(progress["violation"].keys())  # one flag per goal relation
        assert held == {n: bool(progress["violation", n].item() <= 0) for n in held}
        assert all(held.values()) == metrics["satisfied"] and not all(held.values())


@pytest.fixture(scope="module")
def pickcube_episodes(tmp_path_factory):
    from forge_tree.data.trajectories import read_trajectories
    from forge_tree.envs.demos import DemoConfig, generate_demos

    out = tmp_path_factory.mktemp("pick") / "PickCube-v1"
    generate_demos(DemoConfig("PickCube-v1", str(out), num_episodes=2, episodes_per_shard=2))
    return read_trajectories(out)


class TestAgreementWithManiSkillSuccess:
    def test_state_success_pairs_state_t_plus_1_with_success_t(self, stackcube_episodes):
        episode = stackcube_episodes[0]
        flags = state_success(episode)
        assert flags.shape == (len(episode) + 1,) and not flags[0]
        assert (flags[1:] == episode.success).all()
        assert episode_scene(episode).batch_size == (len(episode) + 1,)

    @pytest.mark.parametrize("fixture", ["stackcube_episodes", "pickcube_episodes"])
    def test_at_least_95_percent_of_demo_frames_agree(self, fixture, request):
        episodes = request.getfixturevalue(fixture)
        result = relation_agreement(episodes, episodes[0].env_id)
        assert result.frames == sum(len(e) + 1 for e in episodes)
        assert result.rate >= 0.95, result
        assert result.false_negatives == 0, result  # every ManiSkill success is a relation success

    def test_dropping_released_makes_the_lowering_frames_false_positives(self, stackcube_episodes):
        # the evidence for `released`: with on_top alone, frames where the cube sits on B but is still
        # held count as successes, which ManiSkill refuses
        with_release = relation_agreement(stackcube_episodes, "StackCube-v1")
        on_top_only = relation_agreement(
            stackcube_episodes, "StackCube-v1", instruction="the red cube on the green cube"
        )
        assert on_top_only.false_positives > with_release.false_positives


def _one_demo(tmp_path_factory, env_id: str, seed: int):
    from forge_tree.data.trajectories import read_trajectories
    from forge_tree.envs.demos import DemoConfig, generate_demos

    out = tmp_path_factory.mktemp(env_id) / env_id
    generate_demos(DemoConfig(env_id, str(out), num_episodes=1, start_seed=seed, episodes_per_shard=1))
    return read_trajectories(out)[0]


@pytest.fixture(scope="module")
def peg_episode(tmp_path_factory):
    # seed 2: the first seed the motion planner solves (0 and 1 fail), so one attempt is enough
    return _one_demo(tmp_path_factory, "PegInsertionSide-v1", 2)


def test_a_peg_held_near_its_end_is_held_and_no_obstacle(peg_episode):
    """The motion planner grasps the peg about 6 cm from its centre, twice the grasp radius.

    Before the grasp segment the scene graph never saw the peg held, and the evaluation counted the
    gripper holding it as a collision on every frame it was carried.
    """
    from forge_tree.envs.agreement import episode_scene

    scene = episode_scene(peg_episode)
    adapter = scene_graph_for("PegInsertionSide-v1")
    graph = adapter(scene)
    peg = graph.index("peg")
    carried = adapter.lift_height(graph) > 0.02  # off the table: only the gripper can hold it there
    centre_distance = (graph.objects["position"][:, peg] - graph.gripper["position"]).norm(dim=-1)
    assert carried.sum() > 20 and (centre_distance[carried] > 0.05).all()
    assert adapter.scorer().held_objects(graph)[carried, peg].all()
    observation = torch.as_tensor(peg_episode.observations)
    progress = task_progress("PegInsertionSide-v1").tensors(
        TensorDict(scene=scene, observation=observation, batch_size=[observation.shape[0]])
    )
    assert not progress["in_collision"][carried].any()
    # the planner pushes the peg in: from before the face to past it, where ManiSkill counts it inserted
    depth = progress["insertion_depth"]
    assert depth[0] < -0.05 and depth[-1] > 0.01
    success = torch.as_tensor(peg_episode.success)
    assert (depth[1:][success] > 0.01).all()


def test_inserted_holds_on_exactly_the_demo_frames_maniskill_counts_inserted(peg_episode):
    """``inserted`` judges the peg at the hole's 3 mm clearance: no frame before the insertion
    passes, every frame ManiSkill counts inserted does (a ``near`` radius of 1 cm cannot tell a
    peg pressed against the box 1 cm off the hole from one going in)."""
    adapter = scene_graph_for("PegInsertionSide-v1")
    graph = adapter(episode_scene(peg_episode))
    inserted = graph.violations(adapter.scorer().tolerances)[:, list(graph.relations).index(R("inserted", "peg", "hole"))]
    success = state_success(peg_episode)
    assert success.sum() >= 5 and not success[0]
    assert (inserted[success] == 0).all() and (inserted[~success] > 0).all()


def test_the_demo_never_pushes_the_peg_into_the_wall(peg_episode):
    """The hole is a channel as deep as ManiSkill's box; the motion planner lines the peg up before
    its face, so ``wall_violation`` is zero on every frame, and the same frames with the peg moved
    1 cm off the axis are in the wall wherever the peg has gone in."""
    scene = episode_scene(peg_episode)
    adapter = scene_graph_for("PegInsertionSide-v1")
    graph, tolerances = adapter(scene), adapter.scorer().tolerances
    peg, hole = graph.index("peg"), graph.index("hole")
    torch.testing.assert_close(graph.objects["half_size"][:, hole, 0], graph.objects["half_size"][:, peg, 0])
    assert adapter.scorer().collisions.open_objects == ("hole",)  # no box for the arm
    assert (graph.wall_violation(tolerances) == 0).all()
    aside = graph.object_rotation[:, hole, :, 1] * 0.01  # the hole's y axis, 1 cm
    moved = scene.clone()
    moved["peg", "position"] = scene["peg", "position"] + aside
    wall = adapter(moved).wall_violation(tolerances)
    success = state_success(peg_episode)
    assert (wall[success] > 0.005).all() and (wall[0] == 0)


def test_the_demo_is_lined_up_before_it_pushes(peg_episode):
    """The motion planner first brings the peg's head 5 mm short of the box's face a centimetre off
    the axis, then refines its pre-insertion pose onto the axis and pushes: ``approach_violation``
    is positive on that first pass and zero on the frames before the head crosses the face and
    every frame after."""
    from forge_tree.modules.scene.predicates import _bar_points

    adapter = scene_graph_for("PegInsertionSide-v1")
    graph = adapter(episode_scene(peg_episode))
    peg, hole = graph.index("peg"), graph.index("hole")
    position, rotation, half = graph.objects["position"], graph.object_rotation, graph.objects["half_size"]
    head, _ = _bar_points(position[:, peg], rotation[:, peg], half[:, peg], position[:, hole], rotation[:, hole])
    crossed = int((head[:, 0] > -half[:, hole, 0]).nonzero()[0])
    approach = graph.approach_violation(adapter.scorer().tolerances)
    assert approach[:crossed - 10].max() > 0.01
    assert (approach[crossed - 10:] == 0).all()


class _PositionOnly:
    """A Panda model without the TCP's orientation: the attach model then only translates a held object."""

    def __init__(self, kinematics):
        self.kinematics = kinematics

    def tcp_position(self, joints):
        return self.kinematics.tcp_position(joints)

    def link_capsules(self, joints):
        return self.kinematics.link_capsules(joints)


@pytest.mark.parametrize("attach_rotation", [True, False])
def test_the_attach_model_follows_the_simulated_peg_until_it_enters_the_hole(peg_episode, attach_rotation):
    """From the first held frame, roll the demo's own joint positions (gripper closed) through the
    attach model and compare with ManiSkill's peg. Turning the held peg with the wrist predicts it
    to a fraction of a millimetre and a few milliradians until the hole pushes it in the grasp
    (first inserted frame); translating it only (a robot model without the TCP's orientation)
    misses by centimetres and tenths of a radian, since the motion planner turns the peg to the box's yaw."""
    from forge_tree.modules.scene.predicates import aligned_rotation_violation
    from forge_tree.modules.robot.rotations import quaternion_to_matrix

    scene = episode_scene(peg_episode)
    adapter = scene_graph_for("PegInsertionSide-v1")
    scorer = adapter.scorer()
    if not attach_rotation:
        scorer = PlanScorer(tolerances=scorer.tolerances, dynamics=scorer.dynamics, collisions=scorer.collisions,
                            kinematics=_PositionOnly(scorer.kinematics))
    peg = adapter(scene).index("peg")
    held = scorer.held_objects(adapter(scene))[:, peg]
    first = int(held.nonzero()[0])
    inserted = int(torch.as_tensor(state_success(peg_episode)).nonzero()[0])
    graph = adapter(scene[first])
    frames = slice(first + 1, inserted)
    joints = torch.as_tensor(peg_episode.observations[frames, :7]).to(graph.objects["position"])
    plan = scorer.rollout(graph, torch.cat([joints, -torch.ones_like(joints[:, :1])], dim=-1))
    assert inserted - first > 50 and plan.held[:, peg].all()
    truth = scene[frames]["peg"]
    position_error = (plan.object_position[:, peg] - truth["position"]).norm(dim=-1)
    rotation = plan.object_rotation[:, peg] if attach_rotation else graph.object_rotation[peg].expand(len(truth), 3, 3)
    truth_rotation = quaternion_to_matrix(truth["orientation"])
    angle_error = aligned_rotation_violation(rotation, truth_rotation, axis=None, tolerance=0.0)
    if attach_rotation:
        assert position_error.max() < 2e-3 and angle_error.max() < 0.02, (position_error.max(), angle_error.max())
    else:
        assert position_error.mean() > 0.01 and angle_error.mean() > 0.2, (position_error.mean(), angle_error.mean())


@pytest.mark.parametrize(("env_id", "subject"), [("PegInsertionSide-v1", "peg"), ("PlugCharger-v1", "charger")])
def test_every_insertion_relation_holds_at_the_goal_pose(env_id, subject):
    from forge_tree.envs.maniskill import ManiSkillEnv

    env = ManiSkillEnv(env_id)
    try:
        env.set_seed(0)
        td = env.reset()
        adapter = scene_graph_for(env_id)
        tolerances = adapter.scorer().tolerances
        assert (adapter(td["scene"][0]).violations(tolerances) > 0).any()
        task = env.unwrapped
        getattr(task, subject).set_pose(task.goal_pose)  # where ManiSkill's success puts it
        assert bool(task.evaluate()["success"].all())
        graph = adapter(env._scene_td()[0])
        # 3 cm back out along the goal's axis (PlugCharger's receptacle x axis once pointed out of
        # its socket, so `inserted` held 4 cm short and the depth fell as the charger went in)
        from mani_skill.utils.structs.pose import Pose

        getattr(task, subject).set_pose(task.goal_pose * Pose.create_from_pq(p=[-0.03, 0.0, 0.0]))
        assert not bool(task.evaluate()["success"].any())
        short = adapter(env._scene_td()[0])
    finally:
        env.close()
    assert (graph.violations(tolerances) == 0).all(), dict(zip(graph.relations, graph.violations(tolerances).tolist()))
    inserted = [i for i, r in enumerate(graph.relations) if r.kind == "inserted"]
    assert short.violations(tolerances)[inserted].min() > 0.005
    assert graph.insertion_depth() - short.insertion_depth() == pytest.approx(0.03, abs=1e-3)
    assert graph.insertion_depth().item() > 0.01  # in, past the face


@pytest.fixture(scope="module")
def pyramid_episode(tmp_path_factory):
    # seed 2: the first seed the motion planner solves; it pushes cubeA 7.8 cm
    return _one_demo(tmp_path_factory, "StackPyramid-v1", 2)


def test_the_drag_puts_cubea_where_the_motion_planners_push_leaves_it(pyramid_episode):
    """ManiSkill's StackPyramid solution presses the closed fingers on cubeA and slides it next to
    cubeB. Rolling the demo's own joint targets from its first frame through the attach model, the
    drag (on while the commanded TCP is under 3 cm above the cube's centre, the height of the fingers
    on its top) ends cubeA within 1 cm of where ManiSkill has it; without the drag the model leaves
    it where it was, the whole push off. The empty closed gripper never counts as holding cubeA."""
    scene = episode_scene(pyramid_episode)
    truth = scene["cubeA", "position"]
    pushed = float((truth[-1, :2] - truth[0, :2]).norm())
    plan = torch.as_tensor(pyramid_episode.actions).to(truth)
    errors = {}
    adapter = scene_graph_for("StackPyramid-v1")
    graph = adapter(scene[0])
    cube = graph.index("cubeA")
    for height in (0.0, 0.03):
        end = adapter.scorer(dynamics={"drag_height": height}).rollout(graph, plan).object_position[-1, cube, :2]
        errors[height] = float((end - truth[-1, :2]).norm())
    assert pushed > 0.05
    assert errors[0.0] == pytest.approx(pushed, abs=1e-3)
    assert errors[0.03] < 0.01, errors
    dragging = adapter.scorer()  # the task's planner drags by default
    assert dragging.dynamics.drag_height == 0.03
    assert not dragging.held_objects(adapter(scene))[:, cube].any()
    assert RolloutDynamics().drag_height == 0.0  # every other task's, and the success metrics' (no drag)
