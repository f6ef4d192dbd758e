"""Per-task adapters: the env's ``scene`` TensorDict + instruction -> a :class:`SceneGraph` with goal relations.

:class:`SceneAdapter` builds the graphs of one task (:mod:`forge_tree.envs.task_scenes` holds what it
knows per task): the scene graph of a ``scene`` entry (:func:`scene_graph_for`, the policy's
``scene_builder``), the task's planner scorer (:meth:`SceneAdapter.scorer`: its tolerances, collision
geometry and rollout dynamics), its ManiSkill success tolerances (used by
:class:`~forge_tree.envs.transforms.SceneGraphReward`) and the evaluation metrics of a real scene
(:meth:`SceneAdapter.progress`; :func:`task_progress` gives them per env from an env's step output).

Relations come from the instruction through a :class:`~forge_tree.envs.relation_parser.RelationParser`
(rule-based by default), over the task's node names: its objects, plus ``"goal"`` where the task has
a goal position. Success conditions a scene graph cannot see (the robot or the object standing still)
are the known disagreements, measured by ``benchmarks/bench_relation_agreement.py``.
"""
from __future__ import annotations

import dataclasses
import math
from functools import lru_cache
from typing import Any, Mapping

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from forge_tree.envs.relation_parser import RelationParser, RuleBasedParser
from forge_tree.envs.task_scenes import TASK_SCENES, TaskScene
from forge_tree.envs.task_specs import get_task_spec
from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene.options import CollisionOptions, PredicateOptions, RolloutDynamics
from forge_tree.modules.scene.rollout import KinematicsLike, observed_gripper_command
from forge_tree.modules.scene.scorer import PlanScorer

__all__ = [
    "SceneAdapter",
    "TASK_SCENES",
    "TaskProgress",
    "TaskScene",
    "instruction_texts",
    "relation_name",
    "scene_graph_for",
    "task_progress",
]


def relation_name(relation: Relation) -> str:
    """A key-safe name of a relation: ``on_top_cubeA_cubeB``, ``released_cubeA``.

    Examples:
        >>> relation_name(Relation("near", "cube", "goal"))
        'near_cube_goal'
    """
    return "_".join(part for part in relation if part)


def instruction_texts(value: object) -> set[str]:
    """The distinct strings of an ``instruction`` entry: a str, NonTensorData, NonTensorStack or lists.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(batch_size=[2]).set_non_tensor("instruction", "stack it")
        >>> instruction_texts(td.get("instruction"))
        {'stack it'}
    """
    if value is None:
        return set()
    if isinstance(value, str):
        return {value}
    if isinstance(value, NonTensorData):
        return instruction_texts(value.data)
    if isinstance(value, NonTensorStack):
        return instruction_texts(value.tolist())
    if isinstance(value, (list, tuple)):
        return set().union(*(instruction_texts(v) for v in value))
    raise TypeError(f"an instruction entry should hold strings, got {type(value).__name__}")


class SceneAdapter:
    """Builds scene graphs of one task from its ``scene`` TensorDict and instruction, and the task's scorer.

    Calling the adapter gives the scene graph (``ForgeTreePolicy(scene_builder=adapter)``);
    :meth:`scorer` the task's planner scorer (its tolerances, collision geometry and rollout dynamics,
    fields replaced as asked); :attr:`success_predicates` ManiSkill's success tolerances;
    :meth:`progress` the evaluation metrics of a real scene. Relations are parsed once per
    instruction; every scorer it makes shares one robot model.

    Args:
        task: a task id or a :class:`TaskScene`.

    Keyword Args:
        parser: instruction -> relations; default :class:`RuleBasedParser` with the task's aliases.
        kinematics: robot model of the scorers; default one shared
            :class:`~forge_tree.modules.robot.kinematics.PandaKinematics` (per dtype and device),
            built on first use.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> box = lambda *p: TensorDict(position=torch.tensor(p), orientation=torch.tensor([1.0, 0, 0, 0]),
        ...     half_size=torch.full((3,), 0.02))
        >>> scene = TensorDict(cubeA=box(0.0, 0.0, 0.06), cubeB=box(0.0, 0.0, 0.02),
        ...     tcp_position=torch.tensor([0.0, 0.0, 0.2]), tcp_orientation=torch.tensor([0.0, 1, 0, 0]),
        ...     gripper_opening=torch.tensor([0.08]))
        >>> adapter = scene_graph_for("StackCube-v1")
        >>> adapter(scene, "stack the red cube on top of the green cube")
        SceneGraph(objects=['cubeA', 'cubeB'], relations=[on_top(cubeA, cubeB), released(cubeA)], batch_size=())
        >>> progress = adapter.progress(scene)  # the task's own instruction
        >>> bool(progress["satisfied"]), progress["terminal_error"].item()
        (True, 0.0)
        >>> adapter.scorer(dynamics={"tracking_gain": 0.4}).dynamics.tracking_gain
        0.4
    """

    def __init__(
        self,
        task: str | TaskScene,
        *,
        parser: RelationParser | None = None,
        kinematics: KinematicsLike | None = None,
    ) -> None:
        if isinstance(task, str):
            if task not in TASK_SCENES:
                get_task_spec(task)  # an unknown id raises, listing the supported tasks
                raise ValueError(f"no TaskScene for {task!r}; tasks with one: {', '.join(sorted(TASK_SCENES))}")
            task = TASK_SCENES[task]
        self.task = task
        self.instruction = get_task_spec(task.env_id).instruction
        self.parser = parser if parser is not None else RuleBasedParser(aliases=task.aliases)
        self.kinematics = kinematics
        self.success_predicates = task.success_predicates
        self._parsed: dict[str, list[Relation]] = {}
        # the success metrics: ManiSkill's tolerances, the task's collision geometry, no drag or lag
        self._judge = PlanScorer([], tolerances=task.success_predicates, collisions=task.collisions, kinematics=kinematics)

    def scorer(
        self,
        *,
        weights: Mapping[str, float] | None = None,
        predicates: PredicateOptions | Mapping[str, Any] | None = None,
        dynamics: RolloutDynamics | Mapping[str, Any] | None = None,
        collisions: CollisionOptions | Mapping[str, Any] | None = None,
    ) -> PlanScorer:
        """The task's planner scorer: :meth:`PlanScorer.from_weights` with ``weights``, and the task's
        tolerances, rollout dynamics and collision geometry with these fields replaced (a mapping) or
        replaced whole (a dataclass).

        Raises:
            ValueError: an unknown term or option name.
        """
        task = self.task
        base = PlanScorer.from_weights(
            weights, tolerances=task.predicates, dynamics=task.dynamics, collisions=task.collisions,
            kinematics=self.kinematics,
        )
        return base.replace(tolerances=predicates, dynamics=dynamics, collisions=collisions)

    def relations(self, instruction: str | NonTensorData | None = None) -> list[Relation]:
        """Goal relations of ``instruction`` (default: the task's own) over the task's nodes.

        ``instruction`` may be an env's ``instruction`` entry (NonTensorData) holding one string.
        """
        if instruction is None:
            instruction = self.instruction
        elif not isinstance(instruction, str):
            texts = instruction_texts(instruction)
            if len(texts) != 1:
                raise ValueError(f"expected one instruction, got {sorted(texts)}")
            (instruction,) = texts
        if instruction not in self._parsed:
            self._parsed[instruction] = list(self.parser.parse(instruction, self.task.node_names))
        return list(self._parsed[instruction])

    def __call__(self, scene: TensorDictBase, instruction: str | NonTensorData | None = None) -> SceneGraph:
        """The scene graph of ``scene`` (any batch) with the goal relations of ``instruction``."""
        return SceneGraph.from_scene(scene, self.relations(instruction))

    def terminal_error(self, graph: SceneGraph) -> Tensor:
        """``[*S]`` distance (m) of the task's manipulated object to where the task wants it."""
        position = graph.objects["position"][..., graph.index(self.task.subject), :]
        return (position - self.task.target(graph)).norm(dim=-1)

    def lift_height(self, graph: SceneGraph) -> Tensor:
        """``[*S]`` height (m) of the bottom of the task's manipulated object above the table (z = 0)."""
        i = graph.index(self.task.subject)
        return graph.objects["position"][..., i, 2] - graph.object_half_height[..., i]

    def insertion_depth(self, graph: SceneGraph) -> Tensor:
        """``[*S]`` deepest :meth:`~forge_tree.modules.scene.graph.SceneGraph.insertion_depth` (m) over
        the graph's ``inserted`` relations: how far a bar's end is past its hole's face, negative
        before it; NaN for a task without an insertion."""
        depths = graph.insertion_depth()
        if depths.shape[-1] == 0:
            return torch.full(graph.batch_size, math.nan, dtype=depths.dtype, device=depths.device)
        return depths.amax(-1)

    @torch.no_grad()
    def progress(
        self,
        scene: TensorDictBase,
        instruction: str | None = None,
        *,
        joints: Tensor | None = None,
        tolerance: float = 0.0,
    ) -> TensorDict:
        """How far a real scene is from the task's goal, judged with the success tolerances.

        Args:
            scene: the env's ``scene`` entry, any batch ``[*S]``.
            instruction: default the task's own.

        Keyword Args:
            joints: ``[*S, >=7]`` robot joint positions, e.g. ``observation[..., :9]`` (ManiSkill's state
                observation starts with the 7 arm and 2 finger positions). The 7 arm joints are read;
                the gripper is the scene's, closed where it holds an object or its gap is under 7 cm
                (:func:`~forge_tree.modules.scene.rollout.observed_gripper_command`), so a held
                object is not an obstacle. Adds the collision entries.
            tolerance: a relation holds where ``phi_r <= tolerance`` (m or rad). The tolerances of the
                relations themselves live in ``success_predicates``, so the default is exact.

        Returns:
            A TensorDict of batch ``[*S]``: ``satisfaction`` (mean ``sat_r``), ``satisfied`` (every
            relation holds), ``relation_sat`` and ``violation`` (``{relation_name: [*S]}``),
            ``terminal_error`` (m), ``lift_height`` (m, the manipulated object's bottom above the
            table), ``insertion_depth`` (m, :meth:`insertion_depth`; NaN without an insertion); with ``joints``, ``collision`` (the planner's penalty of the current
            configuration, m^2, margins included) and ``in_collision`` (a link capsule penetrates an
            object or the table, no margins; contacts the task needs are exempt).
        """
        graph = self(scene, instruction)
        phi = graph.violations(self.success_predicates)
        sat = graph.satisfaction(self.success_predicates)
        names = [relation_name(r) for r in graph.relations]
        batch = graph.batch_size
        out = TensorDict(
            {
                "satisfaction": sat.mean(-1) if names else phi.new_ones(batch),
                "satisfied": (phi <= tolerance).all(-1),
                "relation_sat": TensorDict({n: sat[..., i] for i, n in enumerate(names)}, batch_size=batch),
                "violation": TensorDict({n: phi[..., i] for i, n in enumerate(names)}, batch_size=batch),
                "terminal_error": self.terminal_error(graph),
                "lift_height": self.lift_height(graph),
                "insertion_depth": self.insertion_depth(graph),
            },
            batch_size=batch,
        )
        if joints is not None:
            collisions = self._judge.collisions
            touching = dataclasses.replace(collisions, link_margin=0.0, object_margin=0.0)
            penalty, contact = self._collision(graph, joints, [collisions, touching])
            out["collision"] = penalty
            out["in_collision"] = contact > 0
        return out

    def _collision(self, graph: SceneGraph, joints: Tensor, options: list[CollisionOptions]) -> list[Tensor]:
        joints = joints.to(graph.objects["position"])
        if joints.shape[-1] < 7:
            raise ValueError(f"joints need the 7 arm joint positions, got shape {tuple(joints.shape)}")
        gripper = observed_gripper_command(graph, self.success_predicates).reshape(joints.shape[:-1] + (1,))
        token = torch.cat([joints[..., :7], gripper], dim=-1)
        return self._judge.collision_penalties(graph, token.unsqueeze(-2), options)

    def __repr__(self) -> str:
        return f"SceneAdapter({self.task.env_id!r}, parser={type(self.parser).__name__})"


def scene_graph_for(env_id: str, **options) -> SceneAdapter:
    """The policy's ``scene_builder(scene, instruction) -> SceneGraph`` for ``env_id``.

    Keyword arguments are those of :class:`SceneAdapter`; every scorer made without a ``kinematics``
    shares the same robot model.

    Examples:
        >>> scene_graph_for("PickCube-v1").relations()
        [Relation(kind='near', a='cube', b='goal')]
    """
    return SceneAdapter(env_id, **options)


class TaskProgress:
    """The evaluation's per-step metrics of one task, from an env's step output.

    Called on a TensorDict of batch ``[N]`` holding ``scene``, ``observation`` (its first 9 entries are
    the robot's joint positions, for the collision check; of a stacked history ``[N, H, d]``, the last
    frame's) and ``instruction`` (default: the task's),
    it returns one plain dict per env: ``relation_sat`` (mean ``sat_r``), ``satisfied`` (every relation
    holds), ``terminal_error`` (m, the manipulated object to where the task wants it), ``lift_height``
    (m, that object's bottom above the table), ``insertion_depth`` (m, a bar's end past its hole's
    face; NaN for a task without an insertion), ``collision`` (a link penetrates an object or the
    table), ``collision_penalty`` (m^2), ``sat_<relation name>`` and ``held_<relation name>`` (that
    relation's ``phi_r <= tolerance``: which goal relations an episode reached, one by one).

    Args:
        adapter: the task's :class:`SceneAdapter`.

    Keyword Args:
        scene_key, observation_key, instruction_key: entry names.
        tolerance: see :meth:`SceneAdapter.progress`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cube = TensorDict(position=torch.tensor([[0.1, 0.0, 0.02]]), orientation=torch.tensor([[1.0, 0, 0, 0]]),
        ...     half_size=torch.full((1, 3), 0.02), batch_size=[1])
        >>> scene = TensorDict(cube=cube, goal_position=torch.tensor([[0.1, 0.0, 0.22]]),
        ...     tcp_position=torch.tensor([[0.0, 0.0, 0.3]]), tcp_orientation=torch.tensor([[0.0, 1, 0, 0]]),
        ...     gripper_opening=torch.tensor([[0.08]]), batch_size=[1])
        >>> metrics = task_progress("PickCube-v1")(TensorDict(scene=scene, batch_size=[1]))
        >>> metrics[0]["satisfied"], round(metrics[0]["terminal_error"], 3)
        (False, 0.2)
    """

    def __init__(
        self,
        adapter: SceneAdapter,
        *,
        scene_key: NestedKey = "scene",
        observation_key: NestedKey = "observation",
        instruction_key: NestedKey = "instruction",
        tolerance: float = 0.0,
    ) -> None:
        self.adapter = adapter
        self.scene_key, self.observation_key, self.instruction_key = scene_key, observation_key, instruction_key
        self.tolerance = tolerance

    def tensors(self, tensordict: TensorDictBase) -> TensorDict:
        """:meth:`SceneAdapter.progress` of the TensorDict's scene (any batch), as tensors."""
        texts = instruction_texts(tensordict.get(self.instruction_key, None))
        if len(texts) > 1:
            raise ValueError(f"one batch holds several instructions {sorted(texts)}; judge them separately")
        observation = tensordict.get(self.observation_key, None)
        if observation is not None and observation.dim() > tensordict.batch_dims + 1:
            observation = observation[..., -1, :]  # a stacked history [*B, H, d]: the current frame
        joints = None if observation is None else observation[..., :9]
        return self.adapter.progress(
            tensordict.get(self.scene_key), next(iter(texts), None), joints=joints, tolerance=self.tolerance
        )

    def __call__(self, tensordict: TensorDictBase) -> list[dict[str, Any]]:
        progress = self.tensors(tensordict.reshape(-1))
        columns: dict[str, list] = {
            "relation_sat": progress["satisfaction"].tolist(),
            "satisfied": progress["satisfied"].tolist(),
            "terminal_error": progress["terminal_error"].tolist(),
            "lift_height": progress["lift_height"].tolist(),
            "insertion_depth": progress["insertion_depth"].tolist(),
        }
        if "collision" in progress.keys():
            columns["collision"] = progress["in_collision"].tolist()
            columns["collision_penalty"] = progress["collision"].tolist()
        for name, sat in progress["relation_sat"].items():
            columns[f"sat_{name}"] = sat.tolist()
        for name, phi in progress["violation"].items():
            columns[f"held_{name}"] = (phi <= self.tolerance).tolist()
        return [dict(zip(columns, row)) for row in zip(*columns.values())]

    def __repr__(self) -> str:
        return f"TaskProgress({self.adapter.task.env_id!r})"


@lru_cache(maxsize=None)
def _default_adapter(env_id: str) -> SceneAdapter:
    return SceneAdapter(env_id)


def task_progress(env_id: str | SceneAdapter, **options: Any) -> TaskProgress:
    """The evaluation's metrics function of a task: ``task_progress(env_id)(step_output) -> [dict per env]``.

    Keyword arguments are those of :class:`TaskProgress`. With a task id, the adapter is made once per
    task and shared. For tensors instead of dicts: ``task_progress(env_id).tensors(td)`` or
    :meth:`SceneAdapter.progress`.

    Examples:
        >>> task_progress("StackCube-v1")
        TaskProgress('StackCube-v1')
    """
    adapter = _default_adapter(env_id) if isinstance(env_id, str) else env_id
    return TaskProgress(adapter, **options)
