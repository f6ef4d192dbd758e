"""Language instruction -> goal relations of the scene graph.

:class:`RelationParser` is the seam: anything with ``parse(instruction, object_names) -> relations``
plugs in (a VLM-backed parser later). :class:`RuleBasedParser` reads the task instructions of
:mod:`forge_tree.envs.task_specs` and their common paraphrases with a handful of clause patterns
(:data:`PHRASINGS`); noun phrases resolve to node names through per-task aliases ("red" -> ``cubeA``).

What a clause means, as relations on the *final* state:

- placing verbs (stack, put, place, set, drop, lay, move) with ``on``, ``in``, ``left of``,
  ``next to`` add ``released(X)``: a placed object has been let go of (ManiSkill's stacking tasks
  count a cube as placed only once the gripper has released it);
- ``move X to Y`` / ``push X to Y`` / ``pick up X and move it to Y`` give ``near(X, Y)`` only: the
  object may still be held there (PickCube's success holds the cube at the goal);
- ``insert`` / ``plug`` give ``near(X, goal), aligned_with(X, Y), inserted(X, Y)`` where the scene
  has a goal node (ManiSkill's insertion tasks define the goal as X's pose once inserted; ``in``
  judges X's centre, which an inserted peg leaves outside the hole; ``inserted`` judges X's end and
  axis at the hole's clearance), else ``in(X, Y), aligned_with(X, Y)``;
- ``pick up X`` alone gives ``grasped(X)``; it is dropped when a later clause says where X goes.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Callable, Mapping, Protocol, Sequence, runtime_checkable

from forge_tree.modules.scene.graph import GOAL, Relation

__all__ = [
    "InstructionParseError",
    "PHRASINGS",
    "RelationParser",
    "RuleBasedParser",
    "UnknownObjectError",
]

PHRASINGS: tuple[str, ...] = (
    "stack/put/place X on (top of) Y -> on_top(X, Y), released(X); Y may be 'both' (two objects named before)",
    "X on (top of) Y -> on_top(X, Y)",
    "(put/place) X (to the) left/right of Y -> left_of(X, Y) / left_of(Y, X) [+ released(X) with a verb]",
    "(put/place) X next to / beside Y -> near(X, Y) [+ released(X) with a verb]",
    "insert/plug X into Y -> near(X, goal), aligned_with(X, Y), inserted(X, Y) (without a goal: in(X, Y), aligned_with(X, Y))",
    "put/place/drop X in(to) Y -> in(X, Y), released(X)",
    "pick up X and move it to the goal / move (push) X to Y -> near(X, Y)",
    "pick up / grasp / lift X -> grasped(X)",
    "align X with Y -> aligned_with(X, Y)",
)
_JOINERS = "clauses join with ',', ';', 'then', 'and then', or 'and' before a verb"

_PLACE = r"(?:stack|put|place|set|drop|lay|move|position)"
_PICK = r"(?:pick\s+up|pick|grab|grasp|lift|hold)"
_CARRY = r"(?:move|bring|carry|take|transport|put|place|push|slide)"
_INSERT = r"(?:insert|plug|push|slide|fit)"
_VERBS = (
    "stack", "put", "place", "set", "drop", "lay", "move", "position", "pick", "grab", "grasp", "lift",
    "hold", "bring", "carry", "take", "transport", "insert", "plug", "push", "slide", "fit", "align",
)
_SPLIT = re.compile(
    r"\s*[,;.]\s*(?:and\s+)?(?:then\s+)?|\s+(?:and\s+)?then\s+|\s+and\s+(?=(?:" + "|".join(_VERBS) + r")\b)",
    re.IGNORECASE,
)
_GROUP = re.compile(
    r"(?:the\s+)?(?:both(?:\s+of\s+them)?|them(?:\s+both)?|other\s+two|two\s+others|"
    r"both\s+\w+|two\s+\w+|other\s+two\s+\w+)",
    re.IGNORECASE,
)
_PRONOUN = re.compile(r"(?:it|that|this(?:\s+one)?)", re.IGNORECASE)
_GOAL_WORDS = ("goal position", "goal", "target position", "target")


class InstructionParseError(ValueError):
    """An instruction (or a clause of it) matches none of the phrasings the parser understands."""


class UnknownObjectError(InstructionParseError):
    """A noun phrase names no node of the scene, or a node the scene lacks."""


@runtime_checkable
class RelationParser(Protocol):
    """Instruction -> goal relations over a scene's node names (``docs/interfaces.md``).

    ``object_names`` are the nodes relations may name: the scene's objects, plus ``"goal"`` where the
    scene has a ``goal_position``. A parser raises a ``ValueError`` naming what it cannot read.
    """

    def parse(self, instruction: str, object_names: Sequence[str]) -> list[Relation]: ...


@dataclass
class _Context:
    """What earlier clauses mentioned, for ``it`` and ``both``."""

    mentioned: list[str] = field(default_factory=list)
    last_subject: str | None = None

    def mention(self, *names: str) -> None:
        for name in names:
            if name != GOAL:
                self.mentioned.append(name)


_Handler = Callable[[re.Match, "_Resolver"], list[Relation]]


@dataclass
class _Resolver:
    """Resolves the noun phrases of one instruction against one scene's node names."""

    parser: RuleBasedParser
    instruction: str
    names: tuple[str, ...]
    context: _Context = field(default_factory=_Context)

    def subject(self, span: str) -> str:
        name = self.one(span)
        if name == GOAL:
            raise UnknownObjectError(f"{span!r} in {self.instruction!r} is the goal position, which cannot be moved")
        self.context.last_subject = name
        self.context.mention(name)
        return name

    def references(self, span: str, subject: str) -> list[str]:
        span = re.sub(r"^top\s+of\s+", "", span.strip(), flags=re.IGNORECASE)
        if _GROUP.fullmatch(span):
            others = [n for n in dict.fromkeys(reversed(self.context.mentioned)) if n != subject][:2]
            if len(others) < 2:
                raise UnknownObjectError(
                    f"{span!r} in {self.instruction!r} refers to two objects named before it; "
                    f"{len(others)} were: {others}"
                )
            return list(reversed(others))
        name = self.one(span)
        self.context.mention(name)
        return [name]

    def one(self, span: str) -> str:
        span = span.strip()
        if _PRONOUN.fullmatch(span):
            if self.context.last_subject is None:
                raise UnknownObjectError(f"{span!r} in {self.instruction!r} refers to no object named before it")
            return self.context.last_subject
        best: tuple[int, int, str, str] | None = None  # (position, -length, alias, target)
        for alias, target in self.parser.alias_table(self.names).items():
            match = re.search(rf"(?<!\w){re.escape(alias)}(?!\w)", span, flags=re.IGNORECASE)
            if match is not None:
                key = (match.start(), -len(alias), alias, target)
                best = key if best is None or key < best else best
        if best is None:
            raise UnknownObjectError(
                f"{span!r} in {self.instruction!r} names none of the scene's nodes; "
                f"{self.parser.describe_nodes(self.names)}"
            )
        alias, target = best[2], best[3]
        if target not in self.names:
            what = "a goal position" if target == GOAL else f"an object {target!r}"
            raise UnknownObjectError(
                f"{span!r} in {self.instruction!r} names {what} ({alias!r}), which the scene lacks; "
                f"{self.parser.describe_nodes(self.names)}"
            )
        return target


def _placed(relations: list[Relation], subject: str, verb: str | None) -> list[Relation]:
    return relations + [Relation("released", subject)] if verb else relations


def _on_top(m: re.Match, r: _Resolver) -> list[Relation]:
    x = r.subject(m["x"])
    relations = [Relation("on_top", x, y) for y in r.references(m["y"], x)]
    return _placed(relations, x, m["verb"])


def _side(m: re.Match, r: _Resolver) -> list[Relation]:
    x = r.subject(m["x"])
    (y,) = r.references(m["y"], x)
    relation = Relation("left_of", x, y) if m["side"].lower() == "left" else Relation("left_of", y, x)
    return _placed([relation], x, m["verb"])


def _next_to(m: re.Match, r: _Resolver) -> list[Relation]:
    x = r.subject(m["x"])
    return _placed([Relation("near", x, y) for y in r.references(m["y"], x)], x, m["verb"])


def _insert(m: re.Match, r: _Resolver) -> list[Relation]:
    x = r.subject(m["x"])
    (y,) = r.references(m["y"], x)
    if GOAL in r.names:
        return [Relation("near", x, GOAL), Relation("aligned_with", x, y), Relation("inserted", x, y)]
    return [Relation("in", x, y), Relation("aligned_with", x, y)]


def _put_in(m: re.Match, r: _Resolver) -> list[Relation]:
    x = r.subject(m["x"])
    (y,) = r.references(m["y"], x)
    return [Relation("in", x, y), Relation("released", x)]


def _move_to(m: re.Match, r: _Resolver) -> list[Relation]:
    x = r.subject(m["x"])
    (y,) = r.references(m["y"], x)
    return [Relation("near", x, y)]


def _align(m: re.Match, r: _Resolver) -> list[Relation]:
    x = r.subject(m["x"])
    (y,) = r.references(m["y"], x)
    return [Relation("aligned_with", x, y)]


def _pick(m: re.Match, r: _Resolver) -> list[Relation]:
    return [Relation("grasped", r.subject(m["x"]))]


_X, _Y = r"(?P<x>.+?)", r"(?P<y>.+)"
_CLAUSES: tuple[tuple[re.Pattern, _Handler], ...] = tuple(
    (re.compile(pattern, re.IGNORECASE), handler)
    for pattern, handler in (
        (rf"(?:(?P<verb>{_PLACE})\s+)?{_X}\s+(?:is\s+)?(?:to\s+the\s+|on\s+the\s+)?(?P<side>left|right)"
         rf"\s+(?:side\s+)?of\s+{_Y}", _side),
        (rf"(?:(?P<verb>{_PLACE})\s+)?{_X}\s+(?:is\s+)?(?:next\s+to|beside|adjacent\s+to|alongside)\s+{_Y}",
         _next_to),
        (rf"(?P<verb>{_INSERT})\s+{_X}\s+(?:all\s+the\s+way\s+)?(?:into|in)\s+{_Y}", _insert),
        (rf"(?P<verb>{_PLACE})\s+{_X}\s+(?:into|inside(?:\s+of)?|in)\s+{_Y}", _put_in),
        (rf"(?P<verb>{_CARRY})\s+{_X}\s+(?:over\s+)?(?:to|towards|toward)\s+{_Y}", _move_to),
        (rf"(?:(?P<verb>{_PLACE})\s+)?{_X}\s+(?:is\s+)?(?:on\s+top\s+of|onto|on\s+to|on|atop|upon)\s+{_Y}",
         _on_top),
        (rf"align\s+{_X}\s+(?:with|to)\s+{_Y}", _align),
        (rf"{_PICK}\s+{_X}(?:\s+up)?", _pick),
    )
)


def _normalize(text: str) -> str:
    text = re.sub(r"\s+", " ", text.strip())
    text = re.sub(r"^(?:please\s+)|(?:\s+please)$", "", text, flags=re.IGNORECASE)
    return text.strip(" .!")


class RuleBasedParser:
    """A small pattern parser for tabletop instructions (see :data:`PHRASINGS`).

    Keyword Args:
        aliases: phrase -> node name, e.g. ``{"red": "cubeA", "green": "cubeB"}``. Node names always
            name themselves (case-insensitive); "goal", "goal position", "target" name the ``"goal"``
            node. In a noun phrase the earliest alias wins (the longest where two start together), so
            "the hole on the side of the box" is the hole. An alias whose node the scene lacks is
            reported as a missing object, not skipped.

    Examples:
        >>> parser = RuleBasedParser(aliases={"red": "cubeA", "green": "cubeB"})
        >>> parser.parse("stack the red cube on top of the green cube", ["cubeA", "cubeB"])
        [Relation(kind='on_top', a='cubeA', b='cubeB'), Relation(kind='released', a='cubeA', b=None)]
        >>> parser.parse("pick up cubeA and move it to the goal", ["cubeA", "cubeB", "goal"])
        [Relation(kind='near', a='cubeA', b='goal')]
    """

    phrasings: tuple[str, ...] = PHRASINGS

    def __init__(self, *, aliases: Mapping[str, str] | None = None) -> None:
        self.aliases = {_normalize(k).lower(): v for k, v in (aliases or {}).items()}

    def alias_table(self, names: Sequence[str]) -> dict[str, str]:
        """Every phrase that names a node: the names themselves, the goal words and the aliases."""
        table = {word: GOAL for word in _GOAL_WORDS}
        table.update(self.aliases)
        table.update({name.lower(): name for name in names})
        return table

    def describe_nodes(self, names: Sequence[str]) -> str:
        """``"nodes: cubeA ('red'), cubeB ('green')"``, for error messages."""
        return "nodes: " + self._node_list(names)

    def _node_list(self, names: Sequence[str]) -> str:
        parts = []
        for name in names:
            said = [alias for alias, target in self.aliases.items() if target == name]
            parts.append(f"{name} ({', '.join(repr(a) for a in said)})" if said else name)
        return ", ".join(parts)

    def parse(self, instruction: str, object_names: Sequence[str]) -> list[Relation]:
        """Goal relations of ``instruction`` over ``object_names`` (the scene's nodes).

        Raises:
            InstructionParseError: a clause matches no phrasing; the message lists the phrasings.
            UnknownObjectError: a noun phrase names no node, or a node the scene lacks.
        """
        if not isinstance(instruction, str) or not instruction.strip():
            raise InstructionParseError(f"expected a non-empty instruction string, got {instruction!r}")
        resolver = _Resolver(self, instruction, tuple(object_names))
        per_clause = []
        for clause in _clauses(instruction):
            per_clause.append(self._parse_clause(clause, resolver))
        return _goal_relations(per_clause)

    def _parse_clause(self, clause: str, resolver: _Resolver) -> list[Relation]:
        for pattern, handler in _CLAUSES:
            match = pattern.fullmatch(clause)
            if match is not None:
                return handler(match, resolver)
        listing = "\n  ".join(self.phrasings)
        raise InstructionParseError(
            f"cannot read {clause!r} in {resolver.instruction!r}. Understood phrasings:\n  {listing}\n"
            f"({_JOINERS}; X and Y name scene nodes: {self._node_list(resolver.names)})"
        )


def _clauses(instruction: str) -> list[str]:
    parts = [part.strip() for part in _SPLIT.split(_normalize(instruction))]
    return [re.sub(r"^(?:and|then)\s+", "", part, flags=re.IGNORECASE) for part in parts if part]


def _goal_relations(per_clause: list[list[Relation]]) -> list[Relation]:
    """Concatenate, drop duplicates, and drop ``grasped(X)`` where a later clause places X."""
    relations: list[Relation] = []
    for i, clause in enumerate(per_clause):
        later = {r.a for rest in per_clause[i + 1 :] for r in rest if r.kind != "grasped"}
        for relation in clause:
            if relation.kind == "grasped" and relation.a in later:
                continue
            if relation not in relations:
                relations.append(relation)
    return relations
