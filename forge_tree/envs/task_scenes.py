"""What the scene graph knows about each supported task: its words, its tolerances, where it wants its object.

For every task of :func:`forge_tree.envs.task_specs.supported_tasks`, a :class:`TaskScene` holds

- ``aliases``: the words (colours) its instructions use for its objects;
- ``predicates``: the tolerances the *planner* scores plans with, tight enough that a plan reaching
  ``phi = 0`` leaves a stable, successful scene;
- ``dynamics``: what the planner's rollout assumes a plan does to the scene (StackPyramid's drag);
- ``success_predicates``: ManiSkill's own success geometry (``evaluate()`` of each task in
  ``mani_skill/envs/tasks/tabletop/``), so that "all goal relations hold" agrees with the simulator's
  success flag;
- ``subject`` and ``target``: the object the task moves and where it wants it (the terminal error).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping

import torch
from torch import Tensor

from forge_tree.envs.task_specs import get_task_spec
from forge_tree.modules.scene.graph import GOAL, SceneGraph
from forge_tree.modules.scene.options import CollisionOptions, PredicateOptions, RolloutDynamics

__all__ = ["TASK_SCENES", "TaskScene", "TargetFn"]

TargetFn = Callable[[SceneGraph], Tensor]


def _to_goal(graph: SceneGraph) -> Tensor:
    return graph.goal_position


def _on_top_of(support: str, subject: str) -> TargetFn:
    def target(graph: SceneGraph) -> Tensor:
        i, a = graph.index(support), graph.index(subject)
        height = graph.object_half_height[..., i] + graph.object_half_height[..., a]
        return graph.objects["position"][..., i, :] + _up(height)

    return target


def _on_top_of_both(first: str, second: str, subject: str) -> TargetFn:
    def target(graph: SceneGraph) -> Tensor:
        i, j, a = graph.index(first), graph.index(second), graph.index(subject)
        middle = 0.5 * (graph.objects["position"][..., i, :] + graph.objects["position"][..., j, :])
        support = 0.5 * (graph.object_half_height[..., i] + graph.object_half_height[..., j])
        return middle + _up(support + graph.object_half_height[..., a])

    return target


def _up(height: Tensor) -> Tensor:
    return torch.stack([torch.zeros_like(height), torch.zeros_like(height), height], dim=-1)


@dataclass(frozen=True)
class TaskScene:
    """What the scene graph needs to know about one task.

    Attributes:
        env_id: the ManiSkill task id.
        subject: the object the task moves (its terminal error is measured).
        target: where the task wants ``subject``, ``target(graph) -> [*S, 3]``.
        aliases: words that name the task's nodes in instructions (colours), for the parser.
        predicates: the planner's tolerances.
        success_predicates: tolerances matching ManiSkill's success check.
        collisions: the planner's collision geometry (nodes that are open space).
        dynamics: the planner's rollout dynamics.

    Examples:
        >>> TASK_SCENES["StackCube-v1"].aliases["red"]
        'cubeA'
    """

    env_id: str
    subject: str
    target: TargetFn
    aliases: Mapping[str, str] = field(default_factory=dict)
    predicates: PredicateOptions = PredicateOptions()
    success_predicates: PredicateOptions = PredicateOptions()
    collisions: CollisionOptions = CollisionOptions()
    dynamics: RolloutDynamics = RolloutDynamics()

    @property
    def node_names(self) -> tuple[str, ...]:
        """The nodes relations may name: the task's objects, plus ``"goal"`` where it has a goal."""
        spec = get_task_spec(self.env_id)
        return tuple(o.name for o in spec.objects) + ((GOAL,) if spec.goal is not None else ())


# ManiSkill's success geometry, task by task (mani_skill/envs/tasks/tabletop/*.py, evaluate()):
_CUBE_XY = math.hypot(0.02, 0.02)  # norm of a cube's half size in x and y
TASK_SCENES: dict[str, TaskScene] = {
    scene.env_id: scene
    for scene in (
        # cube within goal_thresh = 0.025 of the goal (and the robot static: not a relation)
        TaskScene(
            "PickCube-v1",
            subject="cube",
            target=_to_goal,
            aliases={"red": "cube", "block": "cube"},
            predicates=PredicateOptions(near_radius=0.01),
            success_predicates=PredicateOptions(near_radius=0.025),
        ),
        # cube's xy within goal_radius = 0.1 of the goal region's centre (1 mm above the table): `near`
        # judges 3-D distance, the cube's centre 1.9 cm above the region's, within 2 mm of the same disc
        TaskScene(
            "PushCube-v1",
            subject="cube",
            target=_to_goal,
            aliases={"block": "cube", "target": "goal"},
            predicates=PredicateOptions(near_radius=0.05),
            success_predicates=PredicateOptions(near_radius=0.1),
        ),
        # |xy offset| <= |half_size_xy| + 0.005, |dz - 0.04| <= 0.005, A not grasped (and A static)
        TaskScene(
            "StackCube-v1",
            subject="cubeA",
            target=_on_top_of("cubeB", "cubeA"),
            aliases={"red": "cubeA", "green": "cubeB"},
            success_predicates=PredicateOptions(
                on_top_horizontal_tolerance=_CUBE_XY + 0.005, on_top_vertical_tolerance=0.005
            ),
        ),
        # A next to B: |xy| <= |2 half_size_xy| + 0.005; C on A and on B: same xy and |dz| > 0.02;
        # A and C not grasped (and static). The planner's tolerances let C sit across A and B; its
        # rollout drags a cube the closed fingers press on (TCP under 3 cm above the centre),
        # as ManiSkill's solution pushes A to B (benchmarks/drag_agreement.py)
        TaskScene(
            "StackPyramid-v1",
            subject="cubeC",
            target=_on_top_of_both("cubeA", "cubeB", "cubeC"),
            aliases={"red": "cubeA", "green": "cubeB", "blue": "cubeC"},
            predicates=PredicateOptions(
                near_radius=0.05, on_top_horizontal_tolerance=0.035, on_top_vertical_tolerance=0.01
            ),
            dynamics=RolloutDynamics(drag_height=0.03),
            success_predicates=PredicateOptions(
                near_radius=2 * _CUBE_XY + 0.005,
                on_top_horizontal_tolerance=2 * _CUBE_XY + 0.005,
                on_top_vertical_tolerance=0.02,
            ),
        ),
        # the peg head inside the hole: 1.5 cm before its centre or deeper, within the hole's radius;
        # the goal is the peg's pose with its head at the hole centre, so |peg - goal| <= 1.5 cm
        TaskScene(
            "PegInsertionSide-v1",
            subject="peg",
            target=_to_goal,
            aliases={"box": "hole"},
            predicates=PredicateOptions(near_radius=0.01, aligned_axis=0, aligned_tolerance=0.05),
            success_predicates=PredicateOptions(near_radius=0.015, aligned_axis=0, aligned_tolerance=0.1),
            collisions=CollisionOptions(open_objects=("hole",)),  # a channel through the box
        ),
        # charger within 5 mm of the goal pose and within 0.2 rad of its orientation. Plugged in, the
        # charger's centre (the front of its base, where its pins start) sits at the receptacle's,
        # so the end of the modelled 4 cm bar is 2 cm past it: `inserted` asks for 1.5 cm past it,
        # within ManiSkill's 5 mm of plugged in
        TaskScene(
            "PlugCharger-v1",
            subject="charger",
            target=_to_goal,
            aliases={"plug": "charger", "socket": "receptacle", "outlet": "receptacle"},
            predicates=PredicateOptions(
                near_radius=0.003, aligned_axis=0, aligned_tolerance=0.1, inserted_depth=-0.015
            ),
            success_predicates=PredicateOptions(
                near_radius=0.005, aligned_axis=0, aligned_tolerance=0.2, inserted_depth=-0.015
            ),
        ),
    )
}
