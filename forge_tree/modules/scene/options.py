"""What plan scoring assumes besides the scene: tolerances, collision geometry and rollout dynamics.

Frozen dataclasses of plain numbers. Recipes build them from hydra groups
(``PredicateOptions(**cfg.predicates)``); the library itself only sees the dataclasses. None of them
lives in the scene graph: a :class:`~forge_tree.modules.scene.scorer.PlanScorer` holds them, and
the graph's relation methods take the tolerances as an argument.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CollisionOptions", "PredicateOptions", "RolloutDynamics"]


@dataclass(frozen=True)
class PredicateOptions:
    """Tolerances of the predicates and sharpness of ``sat = 2 sigmoid(-gamma phi)``.

    Attributes:
        gamma: sharpness for distance predicates (1/m).
        angular_gamma: sharpness for ``aligned_with`` (1/rad).
        on_top_horizontal_tolerance: ``delta_perp`` of ``on_top`` (m).
        on_top_vertical_tolerance: ``h_tol`` of ``on_top`` (m).
        in_margin: ``in`` region shrink (m).
        left_of_margin: ``left_of`` margin along ``y`` (m).
        aligned_axis: body axis compared by ``aligned_with`` (``None``: whole rotation).
        aligned_symmetric: ``aligned_with`` treats opposite axes as aligned.
        aligned_tolerance: ``aligned_with`` angle tolerance (rad).
        grasp_radius: ``grasped``: the object's grasp segment (its centre for a cube, the length of a
            peg: :func:`~forge_tree.modules.scene.predicates.grasp_axis`) within this of the TCP (m); also
            the attach radius and the reach of ``released``.
        grasp_slack: ``grasped``: the gap may exceed the object's thinnest width by this (m);
            ``released`` needs the gap wider than that.
        near_radius: ``near`` radius (m).
        inserted_depth: ``inserted``: how far short of the hole's centre, along its axis, the
            inserted end may stop (m; ManiSkill's ``has_peg_inserted`` allows 1.5 cm; negative:
            how far past the centre it must go).
        inserted_slack: ``inserted``: off-axis distance allowed beyond the clearance (m); a peg
            tilted inside its hole's 3 mm clearance has its centre a fraction of a millimetre
            further off (PegInsertionSide demos, tests/envs/test_scenes.py).
        approach_standoff: ``approach``: how far before a hole's face the inserted bar must be
            lined up with its axis (m; the motion planner's pre-insertion pose is 1 cm before it).

    Examples:
        >>> PredicateOptions(on_top_horizontal_tolerance=0.01).gamma
        100.0
    """

    gamma: float = 100.0
    angular_gamma: float = 10.0
    on_top_horizontal_tolerance: float = 0.02
    on_top_vertical_tolerance: float = 0.01
    in_margin: float = 0.0
    left_of_margin: float = 0.0
    aligned_axis: int | None = 2
    aligned_symmetric: bool = True
    aligned_tolerance: float = 0.05
    grasp_radius: float = 0.03
    grasp_slack: float = 0.01
    near_radius: float = 0.025
    inserted_depth: float = 0.015
    inserted_slack: float = 0.001
    approach_standoff: float = 0.01


@dataclass(frozen=True)
class RolloutDynamics:
    """What a plan does to the scene beyond the attach model's grasp (:mod:`forge_tree.modules.scene.rollout`).

    Held objects always move rigidly with the plan's TCP pose (turning the wrist turns them) where the
    robot model gives the TCP's orientation.

    Attributes:
        tracking_gain: the joint controller as the plan rollout sees it: each token's arm joints
            move ``g`` of the way from the last ones to the token's targets, from the scene's
            observed ``arm_joints`` (``q_t = q_{t-1} + g (a_t - q_{t-1})``). ManiSkill's Panda under
            ``pd_joint_pos`` follows that with ``g`` about 0.4 (about 1.5 steps behind a ramp;
            tests/envs/test_joint_tracking.py). ``1.0``: the arm reaches every target at once.
        drag_radius: the attach model's drag (:func:`~forge_tree.modules.scene.attach.attach_rollout`):
            a closed gripper holding nothing drags an object whose centre is this close to the TCP
            horizontally (m).
        drag_height: ... and less than this below the TCP (m); ``0`` (the default): no dragging.

    Examples:
        >>> RolloutDynamics(drag_height=0.03).drags
        True
    """

    tracking_gain: float = 1.0
    drag_radius: float = 0.02
    drag_height: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 < float(self.tracking_gain) <= 1.0:
            raise ValueError(f"RolloutDynamics.tracking_gain must be in (0, 1], got {self.tracking_gain}")
        if float(self.drag_height) < 0.0 or float(self.drag_radius) <= 0.0:
            raise ValueError(
                "RolloutDynamics.drag_height must be >= 0 and drag_radius > 0, "
                f"got {self.drag_height} and {self.drag_radius}"
            )

    @property
    def drags(self) -> bool:
        """Whether a closed, empty gripper drags what it presses on."""
        return float(self.drag_height) > 0.0


@dataclass(frozen=True)
class CollisionOptions:
    """Collision geometry of plans: robot link capsules against object boxes and the table.

    A link collides with an object when the gap between the link capsule (inflated by
    ``link_margin``, ``r_EE``) and the object box (inflated by ``object_margin``, ``r_o``) closes:
    ``penalty = relu(r_EE + r_o - gap) ** 2``.

    Attributes:
        link_margin: ``r_EE`` (m), added around every link capsule.
        object_margin: ``r_o`` (m), added around every object box.
        ee_radius: radius of the end-effector capsule swept along the straight-line proxy (m).
        contact_radius: an object named by a goal relation (a grasp target, a support, a container)
            whose centre is this close to the TCP is exempt on that token, where the hand must touch
            it (m). Held objects are always exempt; other objects never are.
        object_capsules: capsule indices checked against objects; ``None``: all but the first (the
            fixed base of :class:`~forge_tree.modules.robot.kinematics.PandaKinematics`).
        table_capsules: capsule indices checked against the table; ``None``: all but the first (the
            fixed base, which stands on the table). The hand capsule's cap ends at the TCP, so the hand
            is checked like every other link.
        tcp_table_clearance: the TCP must stay this far above the table (m).
        iterations: golden-section steps of the capsule-box distance.
        open_objects: names of nodes that are open space, never checked against the links (a hole:
            PegInsertionSide's is a channel as deep as its box; the wall around it is
            :func:`~forge_tree.modules.scene.predicates.wall_violation`'s).

    Examples:
        >>> CollisionOptions(object_margin=0.01, table_capsules=(1, 2, 3)).table_capsules
        (1, 2, 3)
    """

    link_margin: float = 0.01
    object_margin: float = 0.005
    ee_radius: float = 0.04
    contact_radius: float = 0.06
    object_capsules: tuple[int, ...] | None = None
    table_capsules: tuple[int, ...] | None = None
    tcp_table_clearance: float = 0.0
    iterations: int = 14
    open_objects: tuple[str, ...] = ()
