"""Scene graph: objects, gripper and table with their poses, and the goal relations between them.

The graph is built from the privileged ``scene`` TensorDict (``docs/interfaces.md``) and a list of
:class:`Relation`. It holds the scene and the goal only: the tolerances its relations are judged
with are an argument of :meth:`SceneGraph.violations` and :meth:`SceneGraph.satisfaction`, and a
:class:`~forge_tree.modules.scene.scorer.PlanScorer` scores candidate plans of joint tokens against it
(with its own tolerances, collision geometry, rollout dynamics and robot model).

Node names: every object sub-TensorDict of the scene is a node under its own key; ``"gripper"`` is the
TCP (position, orientation, finger gap), ``"goal"`` the scene's ``goal_position`` where there is one,
and ``"table"`` the plane ``z = 0``.
"""
from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from forge_tree.modules.robot.rotations import quaternion_to_matrix
from forge_tree.modules.scene.collision import safe_norm
from forge_tree.modules.scene import predicates as P
from forge_tree.modules.scene.options import PredicateOptions

__all__ = [
    "GOAL",
    "GRIPPER",
    "RELATION_KINDS",
    "Relation",
    "SceneGraph",
    "SceneState",
    "TABLE",
]

GRIPPER = "gripper"
GOAL = "goal"
TABLE = "table"
RELATION_KINDS = ("on_top", "in", "inserted", "left_of", "aligned_with", "grasped", "released", "near")

_OBJECT = "object"
# Which node types each relation accepts as its subject ``a`` and its reference ``b``.
_SUBJECTS = {
    "on_top": {_OBJECT},
    "in": {_OBJECT},
    "inserted": {_OBJECT},
    "left_of": {_OBJECT, GRIPPER},
    "aligned_with": {_OBJECT, GRIPPER},
    "grasped": {_OBJECT},
    "released": {_OBJECT},
    "near": {_OBJECT, GRIPPER},
}
_REFERENCES = {
    "on_top": {_OBJECT, TABLE},
    "in": {_OBJECT},
    "inserted": {_OBJECT},
    "left_of": {_OBJECT, GRIPPER, GOAL},
    "aligned_with": {_OBJECT, GRIPPER},
    "grasped": {GRIPPER},
    "released": {GRIPPER},
    "near": {_OBJECT, GRIPPER, GOAL},
}
_ANGULAR = {"aligned_with"}
_GRIPPER_RELATIONS = {"grasped", "released"}


class Relation(NamedTuple):
    """A goal relation ``kind(a, b)``: ``a`` is the subject, ``b`` the reference node.

    ``grasped`` and ``released`` (its negation: the gripper has let go of ``a``) take no reference
    (``b`` defaults to the gripper).

    Examples:
        >>> Relation("on_top", "cubeA", "cubeB")
        Relation(kind='on_top', a='cubeA', b='cubeB')
        >>> Relation("grasped", "cube").b is None
        True
    """

    kind: str
    a: str
    b: str | None = None


class SceneState(NamedTuple):
    """The moving part of a scene: what a plan changes. Sizes stay in the graph.

    Attributes:
        object_position: ``[..., N, 3]``.
        tcp_position: ``[..., 3]``.
        gripper_opening: ``[...]`` finger gap (m).
        object_rotation: ``[..., N, 3, 3]`` object orientations; ``None``: the graph's own.
        tcp_rotation: ``[..., 3, 3]`` TCP-to-world rotation; ``None``: the graph's gripper's.
    """

    object_position: Tensor
    tcp_position: Tensor
    gripper_opening: Tensor
    object_rotation: Tensor | None = None
    tcp_rotation: Tensor | None = None


def _check_finite(name: str, key: str, value: Tensor) -> None:
    if not torch.isfinite(value).all():
        raise ValueError(f"scene node {name!r} has a non-finite {key}: {value.tolist()}")


def _raise_invalid(scene: TensorDictBase, names: Sequence[str], has_goal: bool) -> None:
    """Raise the ``ValueError`` that names the scene entry :meth:`SceneGraph.from_scene` refuses."""
    entries = [(name, key, scene.get((name, key))) for key in ("position", "orientation", "half_size") for name in names]
    entries += [(GRIPPER, key, scene.get(scene_key)) for key, scene_key in (
        ("position", "tcp_position"), ("orientation", "tcp_orientation"), ("opening", "gripper_opening"),
    )]
    if "arm_joints" in scene.keys():
        entries.append((GRIPPER, "arm_joints", scene.get("arm_joints")))
    if has_goal:
        entries.append((GOAL, "position", scene.get("goal_position")))
    for entry in entries:
        _check_finite(*entry)
    for name in names:
        if (scene.get((name, "half_size")) < 0).any():
            raise ValueError(f"scene node {name!r} has a negative half_size: {scene.get((name, 'half_size')).tolist()}")
    for name, quaternion in [(name, scene.get((name, "orientation"))) for name in names] + [
        (GRIPPER, scene.get("tcp_orientation"))
    ]:
        if (quaternion.norm(dim=-1) < 1e-8).any():
            raise ValueError(f"scene node {name!r} has a zero orientation quaternion")
    raise AssertionError("from_scene found an invalid entry that _raise_invalid could not name")  # unreachable


class SceneGraph:
    """Objects, gripper and table with poses and sizes, and the task's goal relations.

    The graph is the scene and the goal, nothing else: the tolerances of its relations are passed to
    :meth:`violations` (:class:`~forge_tree.modules.scene.options.PredicateOptions`), and plans are
    scored by a :class:`~forge_tree.modules.scene.scorer.PlanScorer`, so ranking by another score is
    another scorer over the same graph.

    Args:
        objects: TensorDict of batch ``[*S, N]`` with ``position [3]``, ``orientation [4]`` (wxyz)
            and ``half_size [3]``; ``S`` is the scene batch (``[]`` for one scene).
        gripper: TensorDict of batch ``[*S]`` with ``position [3]``, ``orientation [4]`` and
            ``opening []`` (finger gap, m).
        object_names: the ``N`` node names, in order.
        relations: goal relations over these names.

    Keyword Args:
        goal_position: ``[*S, 3]``, the ``"goal"`` node.

    Scene tensors are ``[*S, ...]``; states judged against the graph may add batch dims after the
    scene's (``[*S, *B, ...]``, e.g. the tokens of candidate plans).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> box = lambda x, y, z: TensorDict(position=torch.tensor([x, y, z]),
        ...     orientation=torch.tensor([1.0, 0, 0, 0]), half_size=torch.full((3,), 0.02))
        >>> scene = TensorDict(cubeA=box(0.1, 0.0, 0.02), cubeB=box(0.0, 0.1, 0.02),
        ...     tcp_position=torch.tensor([0.0, 0.0, 0.2]), tcp_orientation=torch.tensor([0.0, 1, 0, 0]),
        ...     gripper_opening=torch.tensor([0.08]))
        >>> graph = SceneGraph.from_scene(scene, [Relation("on_top", "cubeA", "cubeB")])
        >>> graph.violations(PredicateOptions())  # 14.14 cm apart (2 cm tolerated) + 4 cm too low (1 cm tolerated)
        tensor([0.1514])
    """

    def __init__(
        self,
        objects: TensorDictBase,
        gripper: TensorDictBase,
        object_names: Sequence[str],
        relations: Sequence[Relation],
        *,
        goal_position: Tensor | None = None,
    ) -> None:
        self.object_names = tuple(object_names)
        for reserved in (GRIPPER, GOAL, TABLE):
            if reserved in self.object_names:
                raise ValueError(f"{reserved!r} is a reserved node name and cannot name an object")
        if objects.batch_size[-1:] != torch.Size([len(self.object_names)]):
            raise ValueError(
                f"objects has batch size {tuple(objects.batch_size)}, expected [*S, {len(self.object_names)}]"
            )
        self.batch_size = objects.batch_size[:-1]
        self.objects = objects
        self.gripper = gripper
        self.goal_position = goal_position
        self.relations = tuple(Relation(*r) for r in relations)
        self._index = {name: i for i, name in enumerate(self.object_names)}
        _check_relations(self.object_names, goal_position is not None, self.relations)

    # Derived from the poses on first use: a graph is rebuilt at every env step, and a reward that
    # judges positions only (near, on_top of cubes) should not pay for rotations it never reads.
    @functools.cached_property
    def object_rotation(self) -> Tensor:
        """``[*S, N, 3, 3]`` object-to-world rotations."""
        return quaternion_to_matrix(self.objects["orientation"])

    @functools.cached_property
    def tcp_rotation(self) -> Tensor:
        """``[*S, 3, 3]`` TCP-to-world rotation."""
        return quaternion_to_matrix(self.gripper["orientation"])

    @functools.cached_property
    def object_half_height(self) -> Tensor:
        """``[*S, N]`` half height of each object along world ``z``."""
        return P.vertical_half_extent(self.object_rotation, self.objects["half_size"])

    @functools.cached_property
    def grasp_axis(self) -> Tensor:
        """``[*S, N, 3]`` half of each object's grasp segment (:func:`~forge_tree.modules.scene.predicates.grasp_axis`)."""
        return P.grasp_axis(self.object_rotation, self.objects["half_size"])

    @functools.cached_property
    def related_objects(self) -> Tensor:
        """``[N]`` bool, True on the objects the goal relations name."""
        named = {name for r in self.relations for name in (r.a, r.b)}
        return self.object_mask(named & set(self.object_names))

    @classmethod
    def from_scene(
        cls,
        scene: TensorDictBase,
        relations: Sequence[Relation],
    ) -> SceneGraph:
        """Build the graph from a ``scene`` TensorDict (format in ``docs/interfaces.md``).

        Every sub-TensorDict of ``scene`` is an object; ``tcp_position``, ``tcp_orientation`` and
        ``gripper_opening`` (and, optionally, the arm's ``arm_joints [7]``) make the gripper node;
        ``goal_position`` (optional) the goal node.

        Raises:
            KeyError: a required entry is missing, or a relation names a node the scene lacks.
            ValueError: a pose or size is NaN/inf, a quaternion is zero, or a relation is malformed.
        """
        entries = dict(scene.items())  # one pass over the scene, not a lookup per entry
        names = [key for key, value in entries.items() if isinstance(value, TensorDictBase)]
        if not names:
            raise ValueError(f"scene has no object sub-TensorDict; its keys are {sorted(entries)}")
        for key in ("tcp_position", "tcp_orientation", "gripper_opening"):
            if key not in entries:
                raise KeyError(f"scene lacks {key!r}; its keys are {sorted(entries)}")
        nodes = [dict(entries[name].items()) for name in names]
        fields = {}
        for key, size in (("position", 3), ("orientation", 4), ("half_size", 3)):
            values = []
            for name, node in zip(names, nodes):
                value = node.get(key, None)
                if value is None:
                    raise KeyError(f"scene node {name!r} lacks {key!r}; it holds {sorted(node)}")
                if value.shape[-1:] != (size,):
                    raise ValueError(
                        f"scene node {name!r}: {key} has shape {tuple(value.shape)}, expected [..., {size}]"
                    )
                values.append(value)
            if key == "position":
                dtype = values[0].dtype  # every entry in the first node's position dtype
            fields[key] = _as(torch.stack(values, dim=scene.batch_dims), dtype)  # [*S, N, size]

        gripper_entries = {}
        for key, scene_key, size in (
            ("position", "tcp_position", 3),
            ("orientation", "tcp_orientation", 4),
            ("opening", "gripper_opening", 1),
        ):
            value = _as(entries[scene_key], dtype)
            if value.shape[-1:] != (size,):
                raise ValueError(f"scene {scene_key} has shape {tuple(value.shape)}, expected [..., {size}]")
            gripper_entries[key] = value
        if "arm_joints" in entries:  # optional: only a tracking rollout reads it
            value = _as(entries["arm_joints"], dtype)
            if value.shape[-1:] != (7,):
                raise ValueError(f"scene arm_joints has shape {tuple(value.shape)}, expected [..., 7]")
            gripper_entries["arm_joints"] = value
        goal = _as(entries["goal_position"], dtype) if "goal_position" in entries else None

        # One sync for every check of a valid scene (the reward rebuilds the graph at every env
        # step), over one tensor of every value: the entry at fault is looked for only when one fails.
        n = len(names)
        quaternions = torch.cat([fields["orientation"], gripper_entries["orientation"].unsqueeze(-2)], dim=-2)
        norms = torch.linalg.vector_norm(quaternions, dim=-1, keepdim=True)  # [*S, N + 1, 1]
        values = torch.cat(
            [fields["position"].flatten(-2), fields["half_size"].flatten(-2), quaternions.flatten(-2),
             *(v for k, v in gripper_entries.items() if k != "orientation"), *([] if goal is None else [goal])],
            dim=-1,
        )
        # finite (x - x is 0 exactly there, NaN at a NaN or inf), and each half size and quaternion
        # norm above its bound (a NaN fails both)
        bounds = torch.cat([fields["half_size"].flatten(-2), norms.flatten(-2) - 1e-8], dim=-1)
        if not bool((values - values == 0).all() & (bounds.amin() >= 0)):
            _raise_invalid(scene, names, goal is not None)
        quaternions = quaternions / norms
        fields["orientation"] = quaternions[..., :n, :]
        objects = TensorDict(fields, batch_size=(*scene.batch_size, n))
        gripper_entries["opening"] = gripper_entries["opening"][..., 0]
        gripper_entries["orientation"] = quaternions[..., n, :]
        gripper = TensorDict(gripper_entries, batch_size=scene.batch_size)

        return cls(objects, gripper, names, relations, goal_position=goal)

    # -------------------------------------------------------------------------------------- access
    def index(self, name: str) -> int:
        """Index of an object node in the ``N`` dimension."""
        if name not in self._index:
            raise KeyError(f"no object node {name!r}; objects: {list(self.object_names)}")
        return self._index[name]

    def align(self, tensor: Tensor, batch_ndim: int) -> Tensor:
        """View a scene tensor ``[*S, *F]`` as ``[*S, 1, ..., 1, *F]`` with ``batch_ndim`` batch dims.

        Scene batch dims lead, so ``[*S, *F]`` broadcasts against a plan batch ``[*S, *B]``.
        """
        scene_ndim = len(self.batch_size)
        extra = batch_ndim - scene_ndim
        if extra < 0:
            raise ValueError(
                f"a batch of {batch_ndim} dims cannot hold the scene batch {tuple(self.batch_size)}"
            )
        if extra == 0:  # the scene's own batch (the reward's): nothing to insert
            return tensor
        shape = tensor.shape
        return tensor.reshape(shape[:scene_ndim] + (1,) * extra + shape[scene_ndim:])

    def state(self) -> SceneState:
        """The scene's current :class:`SceneState`."""
        return self._state

    @functools.cached_property
    def _state(self) -> SceneState:
        return SceneState(self.objects["position"], self.gripper["position"], self.gripper["opening"])

    def object_mask(self, names: Sequence[str] | set[str]) -> Tensor:
        """``[N]`` bool, True on the objects named (every name must be an object of the scene)."""
        unknown = set(names) - set(self.object_names)
        if unknown:
            raise ValueError(f"{sorted(unknown)} are not objects of this scene: {list(self.object_names)}")
        return _constant(tuple(name in names for name in self.object_names), torch.bool, self.objects.device)

    def closed_width(self, tolerances: PredicateOptions) -> Tensor:
        """``[*S, N]`` the finger gap (m) below which a gripper on an object holds it (``grasped``)."""
        return 2.0 * self.objects["half_size"].min(-1).values + tolerances.grasp_slack

    # ---------------------------------------------------------------------------------- relations
    def violations(self, tolerances: PredicateOptions, state: SceneState | None = None) -> Tensor:
        """``phi_r >= 0`` of every relation, ``[..., R]`` (zero where a relation holds).

        Args:
            tolerances: what each relation tolerates (:class:`~forge_tree.modules.scene.options.PredicateOptions`).
            state: the state to judge, batch ``[*S, *B]``; default the current scene.
        """
        state = self.state() if state is None else state
        if not self.relations:
            return state.tcp_position.new_zeros(state.tcp_position.shape[:-1] + (0,))
        return torch.stack([self._violation(relation, tolerances, state) for relation in self.relations], dim=-1)

    def wall_violation(self, tolerances: PredicateOptions, state: SceneState | None = None) -> Tensor:
        """``[...]`` :func:`~forge_tree.modules.scene.predicates.wall_violation` summed over ``inserted`` relations.

        Zero without one; ``tolerances.inserted_slack`` widens the clearance as for ``inserted``.
        """
        return self._inserted_bars(P.wall_violation, state, slack=tolerances.inserted_slack)

    def approach_violation(self, tolerances: PredicateOptions, state: SceneState | None = None) -> Tensor:
        """``[...]`` :func:`~forge_tree.modules.scene.predicates.approach_violation` summed over ``inserted``
        relations, ``tolerances.approach_standoff`` before each hole's face.

        Zero without one; ``tolerances.inserted_slack`` widens the clearance as for ``inserted``.
        """
        return self._inserted_bars(
            P.approach_violation, state, slack=tolerances.inserted_slack, standoff=tolerances.approach_standoff
        )

    def insertion_depth(self, state: SceneState | None = None) -> Tensor:
        """``[..., K]`` :func:`~forge_tree.modules.scene.predicates.insertion_depth` of each of the ``K``
        ``inserted`` relations, in their order (``K = 0`` without one)."""
        state = self.state() if state is None else state
        depths = self._per_inserted_bar(P.insertion_depth, state)
        if not depths:
            return state.tcp_position.new_zeros(state.tcp_position.shape[:-1] + (0,))
        return torch.stack(depths, dim=-1)

    def _inserted_bars(self, predicate, state: SceneState | None, **options) -> Tensor:
        state = self.state() if state is None else state
        total = state.tcp_position.new_zeros(state.tcp_position.shape[:-1])
        for value in self._per_inserted_bar(predicate, state, **options):
            total = total + value
        return total

    def _per_inserted_bar(self, predicate, state: SceneState, **options) -> list[Tensor]:
        ndim = state.tcp_position.dim() - 1
        return [
            predicate(
                self._position(a, state, ndim),
                self._rotation(a, state, ndim),
                self._object_static(self.objects["half_size"], a, ndim),
                self._position(b, state, ndim),
                self._rotation(b, state, ndim),
                self._object_static(self.objects["half_size"], b, ndim),
                **options,
            )
            for _, a, b in (r for r in self.relations if r.kind == "inserted")
        ]

    def satisfaction(self, tolerances: PredicateOptions, state: SceneState | None = None) -> Tensor:
        """``sat_r = 2 sigmoid(-gamma phi_r)`` in ``(0, 1]`` of every relation, ``[..., R]``."""
        return P.satisfaction(self.violations(tolerances, state), self.gammas(tolerances))

    def progress_potential(
        self,
        tolerances: PredicateOptions,
        state: SceneState | None = None,
        *,
        violations: Tensor | None = None,
        satisfaction: Tensor | None = None,
    ) -> Tensor:
        """``Phi = -sum_r (w_r phi_r + (1 - sat_r) d_r)``, ``[...]``: how far the scene is from the goal.

        ``phi_r`` is each relation's violation (:meth:`violations`), weighted by
        ``w_r = gamma_r / tolerances.gamma`` so that angular relations count in metres' units, and
        ``d_r`` the distance from the TCP to where it moves the relation's first node when that is
        an object (``0`` for the gripper or the goal), counted while the relation is unmet
        (``sat_r`` of :meth:`satisfaction`). That point is the object's grasp point, except for a
        ``near`` target no higher than the object's centre, which the object reaches by sliding: then
        it is the push point on the object's far side from the target, at its height
        (:func:`~forge_tree.modules.scene.predicates.push_point`; blended in over the object's half
        height above its centre). The reach term is what makes the potential rise before an object
        moves: along a demonstration the TCP first closes on the object, then the object closes on
        its goal. Zero when every relation holds with the TCP anywhere; no saturation at any distance.

        Args:
            tolerances: what each relation tolerates.
            state: the state to judge, batch ``[*S, *B]``; default the current scene.

        Keyword Args:
            violations: :meth:`violations` of that state with these tolerances, where the caller
                has them already.
            satisfaction: :meth:`satisfaction` of those violations, likewise (with ``violations``).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> box = lambda x, y, z: TensorDict(position=torch.tensor([x, y, z]),
            ...     orientation=torch.tensor([1.0, 0, 0, 0]), half_size=torch.full((3,), 0.02))
            >>> scene = TensorDict(cubeA=box(0.1, 0.0, 0.02), cubeB=box(0.0, 0.1, 0.02),
            ...     tcp_position=torch.tensor([0.1, 0.0, 0.32]), tcp_orientation=torch.tensor([0.0, 1, 0, 0]),
            ...     gripper_opening=torch.tensor([0.08]))
            >>> graph = SceneGraph.from_scene(scene, [Relation("on_top", "cubeA", "cubeB")])
            >>> graph.progress_potential(PredicateOptions())  # -(0.1514 violated + 0.30 m of reach)
            tensor(-0.4514)
        """
        state = self.state() if state is None else state
        ndim = state.tcp_position.dim() - 1
        if not self.relations:
            return state.tcp_position.new_zeros(state.tcp_position.shape[:-1])
        if violations is None and satisfaction is not None:
            raise ValueError("progress_potential takes `satisfaction` only with the `violations` it was made from")
        violation = self.violations(tolerances, state) if violations is None else violations
        gammas = self.gammas(tolerances)
        unmet = 1.0 - (P.satisfaction(violation, gammas) if satisfaction is None else satisfaction)
        potential = (violation * self._negative_weights(tolerances)).sum(-1)
        reaches: dict[tuple, Tensor] = {}  # relations that move one object the same way share its reach
        for i, relation in enumerate(self.relations):
            if relation.a in self._index:
                key = (relation.a, relation.b) if relation.kind == "near" else (relation.a,)
                if key not in reaches:
                    reaches[key] = safe_norm(self._reach_point(relation, state, ndim) - state.tcp_position)
                potential = potential - unmet[..., i] * reaches[key]
        return potential

    def _negative_weights(self, tolerances: PredicateOptions) -> Tensor:
        """``[R]`` ``-w_r = -gamma_r / tolerances.gamma`` of :meth:`progress_potential`."""
        position = self.objects["position"]
        gamma = float(tolerances.gamma)
        values = tuple(
            -(tolerances.angular_gamma if r.kind in _ANGULAR else tolerances.gamma) / gamma for r in self.relations
        )
        return _constant(values, position.dtype, position.device)

    def _reach_point(self, relation: Relation, state: SceneState, ndim: int) -> Tensor:
        """Where the TCP goes to move ``relation.a``: its grasp point, or for a ``near`` goal no
        higher than its centre, the push point behind it (:func:`~forge_tree.modules.scene.predicates.push_point`)."""
        grasp = self._grasp_point(relation.a, state, ndim)
        if relation.kind != "near":
            return grasp
        box = (
            self._position(relation.a, state, ndim),
            self._rotation(relation.a, state, ndim),
            self._object_static(self.objects["half_size"], relation.a, ndim),
            self._position(relation.b, state, ndim),
        )
        weight = P.push_weight(*box)
        if not bool(weight.any()):  # every goal a half height or more above its object: lifted, never pushed
            return grasp
        return grasp + weight.unsqueeze(-1) * (P.push_position(*box) - grasp)

    def gammas(self, tolerances: PredicateOptions) -> Tensor:
        """``[R]`` sharpness of each relation (angular ones use ``angular_gamma``)."""
        position = self.objects["position"]
        values = tuple(tolerances.angular_gamma if r.kind in _ANGULAR else tolerances.gamma for r in self.relations)
        return _constant(values, position.dtype, position.device)

    def _position(self, name: str, state: SceneState, ndim: int) -> Tensor:
        if name == GRIPPER:
            return state.tcp_position
        if name == GOAL:
            return self.align(self.goal_position, ndim).expand(state.tcp_position.shape)
        return state.object_position[..., self._index[name], :]

    def _grasp_point(self, name: str, state: SceneState, ndim: int) -> Tensor:
        position = self._position(name, state, ndim)
        if name not in self._elongated_objects:  # a zero grasp axis: the point is the centre, bit for bit
            return position
        axis = self._object_static(self.grasp_axis, name, ndim)
        return P.grasp_point(position, axis, state.tcp_position)

    @functools.cached_property
    def _elongated_objects(self) -> frozenset[str]:
        """Objects whose grasp segment has a length in some scene of the batch (not cubes): the others'
        grasp point is their centre, without the rotations and the projection."""
        shortest, longest = self.objects["half_size"].aminmax(dim=-1)
        long = (longest > shortest).reshape(-1, len(self.object_names)).any(0)
        return frozenset(name for name, flag in zip(self.object_names, long.tolist()) if flag)

    def _object_static(self, tensor: Tensor, name: str, ndim: int) -> Tensor:
        return self.align(tensor.select(len(self.batch_size), self._index[name]), ndim)

    def _rotation(self, name: str, state: SceneState, ndim: int) -> Tensor:
        if name == GRIPPER:
            if state.tcp_rotation is not None:
                return state.tcp_rotation
            return self.align(self.tcp_rotation, ndim)
        if state.object_rotation is not None:
            return state.object_rotation[..., self._index[name], :, :]
        return self._object_static(self.object_rotation, name, ndim)

    def _half_height(self, name: str, state: SceneState, ndim: int) -> Tensor:
        if state.object_rotation is None:
            return self._object_static(self.object_half_height, name, ndim)
        half_size = self._object_static(self.objects["half_size"], name, ndim)
        return P.vertical_half_extent(self._rotation(name, state, ndim), half_size)

    def _violation(self, relation: Relation, options: PredicateOptions, state: SceneState) -> Tensor:
        ndim = state.tcp_position.dim() - 1
        kind, a, b = relation
        if kind == "grasped":
            return P.grasped_violation(
                self._grasp_point(a, state, ndim),
                state.tcp_position,
                state.gripper_opening,
                self._object_static(self.closed_width(options), a, ndim),
                radius=options.grasp_radius,
            )
        if kind == "released":
            return P.released_violation(
                self._grasp_point(a, state, ndim),
                state.tcp_position,
                state.gripper_opening,
                self._object_static(self.closed_width(options), a, ndim),
                radius=options.grasp_radius,
            )
        if kind == "aligned_with":
            return P.aligned_rotation_violation(
                self._rotation(a, state, ndim),
                self._rotation(b, state, ndim),
                axis=options.aligned_axis,
                symmetric=options.aligned_symmetric,
                tolerance=options.aligned_tolerance,
            ).expand(state.tcp_position.shape[:-1])
        position_a = self._position(a, state, ndim)
        if kind == "on_top":
            half_a = self._half_height(a, state, ndim)
            if b == TABLE:
                # The table is unbounded in x and y: only the height above z = 0 counts.
                position_b = torch.cat([position_a[..., :2], torch.zeros_like(position_a[..., 2:])], dim=-1)
                half_b = torch.zeros_like(half_a)
            else:
                position_b = self._position(b, state, ndim)
                half_b = self._half_height(b, state, ndim)
            return P.on_top_violation(
                position_a,
                half_a,
                position_b,
                half_b,
                horizontal_tolerance=options.on_top_horizontal_tolerance,
                vertical_tolerance=options.on_top_vertical_tolerance,
            )
        position_b = self._position(b, state, ndim)
        if kind == "in":
            return P.in_violation(
                position_a,
                position_b,
                self._rotation(b, state, ndim),
                self._object_static(self.objects["half_size"], b, ndim),
                margin=options.in_margin,
            )
        if kind == "inserted":
            return P.inserted_violation(
                position_a,
                self._rotation(a, state, ndim),
                self._object_static(self.objects["half_size"], a, ndim),
                position_b,
                self._rotation(b, state, ndim),
                self._object_static(self.objects["half_size"], b, ndim),
                depth=options.inserted_depth,
                slack=options.inserted_slack,
            )
        if kind == "left_of":
            return P.left_of_violation(position_a, position_b, margin=options.left_of_margin)
        return P.near_violation(position_a, position_b, radius=options.near_radius)

    def __repr__(self) -> str:
        relations = ", ".join(f"{r.kind}({r.a}{', ' + r.b if r.b else ''})" for r in self.relations)
        return (
            f"SceneGraph(objects={list(self.object_names)}, relations=[{relations}], "
            f"batch_size={tuple(self.batch_size)})"
        )


@functools.lru_cache(maxsize=256)
def _check_relations(object_names: tuple[str, ...], has_goal: bool, relations: tuple[Relation, ...]) -> None:
    """Raise where a relation is malformed or names a node the scene lacks; once per (scene nodes,
    relations), as a graph is rebuilt at every env step with the same ones (a raise is not cached)."""
    for relation in relations:
        _check_relation(object_names, has_goal, relation)


def _node_type(object_names: tuple[str, ...], has_goal: bool, name: str | None) -> str:
    if name in object_names:
        return _OBJECT
    if name in (GRIPPER, TABLE) or (name == GOAL and has_goal):
        return name
    present = list(object_names) + [GRIPPER, TABLE] + ([GOAL] if has_goal else [])
    raise KeyError(f"relation names node {name!r}, which the scene lacks; present nodes: {present}")


def _check_relation(object_names: tuple[str, ...], has_goal: bool, relation: Relation) -> None:
    if relation.kind not in RELATION_KINDS:
        raise ValueError(f"unknown relation kind {relation.kind!r} in {relation}; known: {list(RELATION_KINDS)}")
    reference = GRIPPER if relation.kind in _GRIPPER_RELATIONS and relation.b is None else relation.b
    if reference is None:
        raise ValueError(f"relation {relation} needs a reference node b")
    for role, name, allowed in (("a", relation.a, _SUBJECTS), ("b", reference, _REFERENCES)):
        node_type = _node_type(object_names, has_goal, name)
        if node_type not in allowed[relation.kind]:
            raise ValueError(
                f"relation {relation}: {role}={name!r} is a {node_type} node; {relation.kind} accepts "
                f"{sorted(allowed[relation.kind])} there"
            )
    if relation.a == reference:
        raise ValueError(f"relation {relation} relates a node to itself")


def _as(value: Tensor, dtype: torch.dtype) -> Tensor:
    """``value`` in ``dtype``, without a call where it is already (``from_scene`` runs at every env step)."""
    return value if value.dtype == dtype else value.to(dtype)


@functools.lru_cache(maxsize=256)
def _constant(values: tuple, dtype: torch.dtype, device: torch.device) -> Tensor:
    """A tensor of ``values``, made once per (values, dtype, device): graphs are rebuilt at every
    env step, and ``torch.tensor`` costs more than the predicates it feeds. Never written in place."""
    return torch.tensor(values, dtype=dtype, device=device)
