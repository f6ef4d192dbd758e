"""Execution rules: small parts a :class:`~forge_tree.modules.policy.policy.ForgeTreePolicy` lists, each
changing how its plans are executed.

A rule answers one of two questions, and leaves the other to the others:

- :meth:`ExecutionRule.commit_end`, after each replan: through which token to execute the new plan
  before the next replan (the policy takes the latest of ``n_exec`` and every rule's answer, capped at
  the plan's clean prefix): :class:`CommitThroughRelease`, :class:`CommitToGoal`;
- :meth:`ExecutionRule.hold`, before each step: what to send instead of the plan, if anything
  (the policy then plans afresh once no rule holds): :class:`HoldWhenSatisfied`.

A rule that reads the scene graph sets :attr:`ExecutionRule.needs_scene`; the policy then builds the
graph of the ``scene`` entry for it (once per step and env, shared with the planner).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

from torch import Tensor

from forge_tree.modules.planning.plan_window import PlanWindow, predicted_boundaries
from forge_tree.modules.scene.graph import SceneGraph
from forge_tree.modules.scene.options import PredicateOptions
from forge_tree.modules.scene.scorer import PlanScorer

__all__ = ["CommitThroughRelease", "CommitToGoal", "ExecutionRule", "HoldWhenSatisfied", "NewPlan", "Observed", "RULES"]


class NewPlan:
    """A plan just made for one env, as :meth:`ExecutionRule.commit_end` sees it.

    Attributes:
        window: the plan window (token 0 is the current step).
        n_exec: the tokens the policy executes at least.
        limit: the first token not clean (or the horizon): no rule may execute past it.
        graph: the env's scene graph at the replan (``None`` where nothing needs one).
        gripper_threshold: de-normalized gripper commands below this are closed.

    Args:
        window, n_exec, limit, graph, gripper_threshold: the attributes.
        denormalize: normalized tokens ``[..., D]`` -> joint targets (the env's relative-frame
            reference added back).
        denormalize_absolute: normalized tokens -> the normalizer's values alone (the gripper
            command is never relative).
    """

    def __init__(
        self,
        window: PlanWindow,
        *,
        n_exec: int,
        limit: int,
        graph: SceneGraph | None,
        denormalize: Callable[[Tensor], Tensor],
        denormalize_absolute: Callable[[Tensor], Tensor],
        gripper_threshold: float = 0.0,
    ) -> None:
        self.window, self.n_exec, self.limit, self.graph = window, int(n_exec), int(limit), graph
        self.gripper_threshold = float(gripper_threshold)
        self._denormalize, self._absolute = denormalize, denormalize_absolute

    def joints(self) -> Tensor:
        """``[limit, D]`` the joint targets of the plan's clean prefix."""
        return self._denormalize(self.window.x[: self.limit])

    def gripper(self) -> Tensor:
        """``[L]`` the plan's gripper commands (every token)."""
        return self._absolute(self.window.x)[:, -1]


class Observed(NamedTuple):
    """One env at one step, as :meth:`ExecutionRule.hold` sees it.

    Attributes:
        graph: the scene graph of the observed scene (``None`` where no rule needs one).
        joints: ``[D]`` the action that keeps the arm where it is observed, and a 0 for the gripper:
            the observed arm joints (the current frame's first 7 observation entries) for
            ``pd_joint_pos``, no displacement for the end-effector modes
            (:meth:`~forge_tree.modules.robot.action_spaces.ActionSpace.still`).
        last_action: ``[D]`` the joint targets sent on the previous step (``None`` at an episode's start).
        holding: ``[D]`` what the env's current hold sends (``None``: not holding).
        open_command: the gripper command that opens the gripper.
    """

    graph: SceneGraph | None
    joints: Tensor
    last_action: Tensor | None
    holding: Tensor | None
    open_command: float


class ExecutionRule:
    """One rule of how a plan is executed (module docstring); override one of the two hooks.

    Examples:
        >>> class ExecuteWholePlans(ExecutionRule):
        ...     '''Execute every plan through its clean prefix.'''
        ...     def commit_end(self, plan):
        ...         return plan.limit
        >>> ExecuteWholePlans().needs_scene
        False
    """

    needs_scene: bool = False

    def commit_end(self, plan: NewPlan) -> int | None:
        """The token (exclusive) through which to execute ``plan``; ``None``: no opinion."""
        return None

    def hold(self, observed: Observed) -> Tensor | None:
        """The joint targets ``[D]`` to send instead of the plan this step; ``None``: do not hold."""
        return None

    def __repr__(self) -> str:
        options = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({options})"


class CommitThroughRelease(ExecutionRule):
    """When the gripper is closed at a replan and the plan opens it at token ``k >= n_exec``, execute
    through token ``k + extra``.

    Without it a head that always places its release more than ``n_exec`` tokens ahead never
    releases: every replan pushes the release back (StackCube went from 0% to 15-41% with it,
    docs/results.md, 2026-12-15).

    Keyword Args:
        extra (int, optional): tokens executed after the release. Defaults to ``4``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import PlanWindow
        >>> tokens = torch.zeros(32, 8)
        >>> tokens[:20, -1] = -1.0  # closed until token 20
        >>> tokens[20:, -1] = 1.0
        >>> plan = NewPlan(PlanWindow(tokens, torch.zeros(32, dtype=torch.long)), n_exec=8, limit=32, graph=None,
        ...                denormalize=lambda z: z, denormalize_absolute=lambda z: z)
        >>> CommitThroughRelease(extra=2).commit_end(plan)  # tokens 0..22
        23
    """

    def __init__(self, *, extra: int = 4) -> None:
        if int(extra) < 0:
            raise ValueError(f"CommitThroughRelease: extra must be >= 0 tokens, got {extra}.")
        self.extra = int(extra)

    def commit_end(self, plan: NewPlan) -> int | None:
        gripper = plan.gripper()
        switches = predicted_boundaries(gripper, threshold=plan.gripper_threshold)
        if not bool(gripper[0] < plan.gripper_threshold) or not switches:
            return None  # open at the replan (a grasp ahead, not a release), or no switch
        release = switches[0] + 1  # closed at token 0: the first switch opens the gripper
        return release + self.extra + 1 if release >= plan.n_exec else None


class CommitToGoal(ExecutionRule):
    """When the plan's summed goal violation is least at token ``k >= n_exec``, by at least ``progress``
    below its value at token ``n_exec - 1``, execute through token ``k + extra``.

    The goal relations are judged at every token of the new plan
    (:meth:`~forge_tree.modules.scene.scorer.PlanScorer.token_violations`, summed over relations). A head
    that plans the decisive motion in the second half of its window (PegInsertionSide: the push into
    the hole) otherwise replans before it every time (the Diffusion Policy: 0 to 7 insertions in 100
    episodes with it, docs/results.md, 2026-12-16).

    Keyword Args:
        extra (int, optional): tokens executed after the nearest approach. Defaults to ``4``.
        progress (float, optional): the least drop of the summed violation (metres for positional
            relations) it acts on. Defaults to ``0.01``.
        scorer (PlanScorer, optional): judges the relations along the plan (its tolerances, rollout
            dynamics and robot model). Defaults to ``PlanScorer()``.
    """

    needs_scene = True

    def __init__(self, *, extra: int = 4, progress: float = 0.01, scorer: PlanScorer | None = None) -> None:
        if int(extra) < 0:
            raise ValueError(f"CommitToGoal: extra must be >= 0 tokens, got {extra}.")
        if progress < 0:
            raise ValueError(f"CommitToGoal: progress must be >= 0, got {progress}.")
        self.extra, self.progress = int(extra), float(progress)
        self.scorer = scorer if scorer is not None else PlanScorer()

    def commit_end(self, plan: NewPlan) -> int | None:
        violation = self.scorer.token_violations(plan.graph, plan.joints()).sum(-1)
        if violation.numel() <= plan.n_exec:
            return None
        best = int(violation.argmin())
        if best < plan.n_exec or float(violation[plan.n_exec - 1] - violation[best]) < self.progress:
            return None
        return best + self.extra + 1


class HoldWhenSatisfied(ExecutionRule):
    """While every goal relation holds in the observed scene, hold the arm where it was when the hold
    began instead of executing the plan; plan afresh once a relation breaks.

    A head trained on demos that end at the goal keeps moving after it and can undo the success
    (StackCube: it re-grasped the stacked cube; success at the end went from 0% to 24-35% with the
    hold, docs/results.md, 2026-12-16). The arm's targets are its joints observed at the hold's first
    step (sending the last targets instead kept a hand pressing on the placed cube, which then
    jittered); the gripper command stays, and opens where the goal asks for a ``released`` object (a
    gripper closed on a cube turned between its fingers measures wider than the cube, which
    ``released`` reads as let go). Nothing is held at an episode's first step.

    Keyword Args:
        tolerances (PredicateOptions, optional): what "holds" means. Defaults to ``PredicateOptions()``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from forge_tree.modules.scene.graph import Relation, SceneGraph
        >>> cube = TensorDict(position=torch.tensor([0.1, 0.0, 0.02]), orientation=torch.tensor([1.0, 0, 0, 0]),
        ...     half_size=torch.full((3,), 0.02))
        >>> scene = TensorDict(cube=cube, goal_position=torch.tensor([0.1, 0.0, 0.03]),
        ...     tcp_position=torch.tensor([0.0, 0.0, 0.2]), tcp_orientation=torch.tensor([0.0, 1, 0, 0]),
        ...     gripper_opening=torch.tensor([0.08]))
        >>> graph = SceneGraph.from_scene(scene, [Relation("near", "cube", "goal")])
        >>> rule = HoldWhenSatisfied()
        >>> joints, sent = torch.arange(8.0), torch.full((8,), -1.0)
        >>> rule.hold(Observed(graph, joints, sent, None, 1.0)).tolist()  # the arm where it is, gripper as sent
        [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -1.0]
    """

    needs_scene = True

    def __init__(self, *, tolerances: PredicateOptions | None = None) -> None:
        self.tolerances = tolerances or PredicateOptions()

    def satisfied(self, graph: SceneGraph) -> bool:
        """Every goal relation of ``graph`` holds (``phi_r <= 0``); ``False`` without relations."""
        violations = graph.violations(self.tolerances)
        return bool(violations.numel() and bool((violations <= 0).all()))

    def hold(self, observed: Observed) -> Tensor | None:
        if observed.last_action is None or not self.satisfied(observed.graph):
            return None
        if observed.holding is not None:
            return observed.holding  # the targets of the hold's first step, not a drift
        target = observed.last_action.clone()
        target[:-1] = observed.joints.to(target)[:-1]  # the arm; the gripper command stays
        if any(r.kind == "released" for r in observed.graph.relations):
            target[-1] = observed.open_command
        return target


# the rules by the names a config gives them
RULES: dict[str, type[ExecutionRule]] = {
    "commit_through_release": CommitThroughRelease,
    "commit_to_goal": CommitToGoal,
    "hold_when_satisfied": HoldWhenSatisfied,
}


def commit_length(rules: Sequence[ExecutionRule], plan: NewPlan) -> int:
    """How many tokens of ``plan`` to execute: ``n_exec``, or the latest end a rule asks for (capped at
    ``plan.limit``)."""
    ends = [plan.n_exec]
    for rule in rules:
        end = rule.commit_end(plan)
        if end is not None:
            ends.append(min(int(end), plan.limit))
    return max(ends)


def clean_limit(window: PlanWindow, horizon: int) -> int:
    """The first token of ``window`` that is not clean (the horizon when all are)."""
    noisy = (window.t > 0).nonzero().flatten()
    return min(horizon, int(noisy[0]) if noisy.numel() else horizon)

