"""``SceneGraphReward``: a dense relation-satisfaction reward as a TorchRL transform any agent can reuse."""
from __future__ import annotations

import functools
from typing import Literal, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from forge_tree.envs.scenes import SceneAdapter, instruction_texts, relation_name
from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene.options import PredicateOptions
from forge_tree.modules.scene.predicates import satisfaction

__all__ = ["MissingSceneError", "REWARD_MODES", "RewardMode", "SceneGraphReward"]

RewardMode = Literal["shaped", "satisfaction"]
REWARD_MODES: tuple[str, ...] = ("shaped", "satisfaction")


class MissingSceneError(KeyError):
    """The env or the data holds no ``scene`` entry for :class:`SceneGraphReward` to read."""

    def __str__(self) -> str:  # a KeyError quotes its message; this one is a sentence
        return str(self.args[0]) if self.args else ""


@functools.lru_cache(maxsize=64)
def _relation_names(relations: tuple[Relation, ...]) -> tuple[str, ...]:
    """The breakdown entry names of ``relations``, made once per relation set (the reward runs per step)."""
    return tuple(relation_name(r) for r in relations)


def _default_dtype(value: torch.Tensor) -> torch.Tensor:
    dtype = torch.get_default_dtype()
    return value if value.dtype == dtype else value.to(dtype)


class SceneGraphReward(Transform):
    """Reward from the task's goal relations on the ``scene`` entry, shaped by a progress potential.

    Two modes:

    - ``"shaped"`` (default): ``reward = scale * mean_r sat_r(s') + potential_scale * (discount *
      Phi(s') - Phi(s))``, shaping by
      :meth:`~forge_tree.modules.scene.graph.SceneGraph.progress_potential`, which keeps rising with
      the task's progress at any distance (metres of violation plus the TCP's reach to each unmet
      relation's object). With ``discount`` equal to the agent's it is potential-based shaping (Ng
      et al., 1999), which leaves the optimal policy unchanged, but ``(1 - discount) * |Phi|`` is then
      paid at every step for being far from the goal; the default ``discount = 1`` pays progress
      only (with PPO at gamma 0.8 on PushCube it learned, the agent's discount did not:
      ``docs/results.md``). ``Phi`` is written under ``potential_key`` at reset and at every step,
      so the next step reads ``Phi(s)`` instead of judging the scene twice;
    - ``"satisfaction"``: ``reward = scale * mean_r sat_r`` only, ``sat_r = 2 sigmoid(-gamma phi_r)``
      in ``(0, 1]``: 1 exactly when every goal relation holds, decaying over about ``1 / gamma`` (1 cm
      at the default ``gamma = 100``) of violation, so nearly 0 beyond a few centimetres.

    The per-relation ``sat_r`` is written under ``(breakdown_key, relation_name)`` (e.g.
    ``("scene_reward", "on_top_cubeA_cubeB")``), shaped like the reward. Like
    :class:`~torchrl.envs.transforms.SuccessReward` it replaces the step reward and is a leaf transform:

    - on an env (``TransformedEnv(env, SceneGraphReward(...))``) the reward is written at every step;
      the breakdown is an observation, written at reset and at every step; the reward spec becomes
      ``Bounded(0, scale)`` and the breakdown joins the observation spec;
    - on stored data (``replay_buffer.append_transform(...)``, or calling the transform on a
      TensorDict) a transition with ``("next", scene_key)`` gets ``("next", reward_key)`` and the
      breakdown under ``"next"`` (and at the root where the root holds a scene); a TensorDict with only
      a root ``scene_key`` gets both at the root.

    Relations come either from a task adapter and the data's instruction (``scene_graph`` a task id or
    a :class:`~forge_tree.envs.scenes.SceneAdapter`; judged with its ManiSkill success tolerances
    unless ``predicates`` is given), or fixed (``relations=...``), for any env whose ``scene`` entry
    follows ``docs/interfaces.md``. On stored data a transition's ``Phi(s)`` is read from its root
    (``potential_key``, else judged from the root ``scene``). ``Phi`` of a terminal ``s'`` is not
    zeroed; where an episode ends on success every relation holds, so ``Phi(s')`` is 0 there anyway.

    Args:
        scene_graph: a task id or :class:`~forge_tree.envs.scenes.SceneAdapter`; ``None`` with ``relations``.

    Keyword Args:
        relations: fixed goal relations instead of parsing an instruction.
        predicates: tolerances the relations are judged with (default: the task's success tolerances
            with an adapter, :class:`PredicateOptions` with fixed relations).
        mode: ``"shaped"`` or ``"satisfaction"``.
        discount: the discount of the shaping term (``"shaped"`` only); the agent's for
            policy-invariant shaping.
        potential_scale: reward per metre of progress (``"shaped"`` only).
        instruction: used where the data carries none; with an adapter, also fixes the breakdown names
            (default: the parent env's instruction spec, else the task's instruction).
        scene_key, instruction_key, reward_key, breakdown_key, potential_key: entry names.
        scale: the reward when every relation holds.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from forge_tree.modules.scene.graph import Relation
        >>> box = lambda *p: TensorDict(position=torch.tensor([p]), orientation=torch.tensor([[1.0, 0, 0, 0]]),
        ...     half_size=torch.full((1, 3), 0.02), batch_size=[1])
        >>> scene = TensorDict(cubeA=box(0.0, 0.0, 0.06), cubeB=box(0.0, 0.0, 0.02),
        ...     tcp_position=torch.tensor([[0.0, 0.0, 0.3]]), tcp_orientation=torch.tensor([[0.0, 1, 0, 0]]),
        ...     gripper_opening=torch.tensor([[0.08]]), batch_size=[1])
        >>> reward = SceneGraphReward(relations=[Relation("on_top", "cubeA", "cubeB")], mode="satisfaction")
        >>> td = reward(TensorDict(scene=scene, batch_size=[1]))
        >>> td["reward"], td["scene_reward", "on_top_cubeA_cubeB"]
        (tensor([[1.]]), tensor([[1.]]))

        Shaped, on a transition that carries cubeA (held at the TCP) 1 cm closer to cubeB, 10 cm away:

        >>> def held(x):
        ...     s = scene.clone(); s["cubeA", "position"][0] = torch.tensor([x, 0.0, 0.02])
        ...     s["tcp_position"][0] = torch.tensor([x, 0.0, 0.02]); return s
        >>> shaped = SceneGraphReward(relations=[Relation("on_top", "cubeA", "cubeB")])
        >>> step = shaped(TensorDict(scene=held(0.10), next=TensorDict(scene=held(0.09), batch_size=[1]), batch_size=[1]))
        >>> step["next", "reward"]  # sat_r is 1e-4 at 10 cm of violation; 1 cm of it gained, x 10 per metre
        tensor([[0.1001]])

        Plugged into an env (ours, or another agent's whose step output has a ``scene`` entry)::

            env = TransformedEnv(ManiSkillEnv("StackCube-v1"), SceneGraphReward("StackCube-v1"))
            env = TransformedEnv(
                TheirEnv(), SceneGraphReward(relations=[Relation("near", "cube", "goal")], reward_key="shaped")
            )
            buffer.append_transform(SceneGraphReward("StackCube-v1"))  # relabel stored transitions
    """

    def __init__(
        self,
        scene_graph: str | SceneAdapter | None = None,
        *,
        relations: Sequence[Relation] | None = None,
        predicates: PredicateOptions | None = None,
        instruction: str | None = None,
        scene_key: NestedKey = "scene",
        instruction_key: NestedKey = "instruction",
        reward_key: NestedKey = "reward",
        breakdown_key: NestedKey = "scene_reward",
        potential_key: NestedKey = "scene_potential",
        scale: float = 1.0,
        mode: RewardMode = "shaped",
        discount: float = 1.0,
        potential_scale: float = 10.0,
    ) -> None:
        if (scene_graph is None) == (relations is None):
            raise ValueError("SceneGraphReward needs either a task (id or SceneAdapter) or fixed `relations`")
        if mode not in REWARD_MODES:
            raise ValueError(f"SceneGraphReward mode must be one of {REWARD_MODES}, got {mode!r}")
        if not 0.0 < float(discount) <= 1.0:
            raise ValueError(f"SceneGraphReward discount must be in (0, 1], got {discount}")
        out_keys = [reward_key, breakdown_key] + ([potential_key] if mode == "shaped" else [])
        super().__init__(in_keys=[scene_key], out_keys=out_keys)
        self.adapter = SceneAdapter(scene_graph) if isinstance(scene_graph, str) else scene_graph
        self.fixed_relations = None if relations is None else [Relation(*r) for r in relations]
        self.predicates = predicates
        self.instruction = instruction
        self.scene_key, self.instruction_key = scene_key, instruction_key
        self.reward_key, self.breakdown_key, self.potential_key = reward_key, breakdown_key, potential_key
        self.scale = float(scale)
        self.mode = mode
        self.discount = float(discount)
        self.potential_scale = float(potential_scale)
        self._names: tuple[str, ...] | None = None  # the breakdown entries of the specs

    # ------------------------------------------------------------------------------------ graphs
    def _instruction(self, tensordict: TensorDictBase, fallback: str | None) -> str | None:
        found = instruction_texts(tensordict.get(self.instruction_key, None))
        if len(found) > 1:
            relations = {tuple(self.adapter.relations(i)) for i in found} if self.adapter else {None}
            if len(relations) > 1:
                raise ValueError(
                    f"{type(self).__name__}: one batch mixes instructions with different goal relations "
                    f"({sorted(found)}); split it by instruction"
                )
        return next(iter(sorted(found)), None) or fallback or self.instruction

    def _graph(self, scene: TensorDictBase, instruction: str | None) -> tuple[SceneGraph, PredicateOptions]:
        if self.fixed_relations is not None:
            return SceneGraph.from_scene(scene, self.fixed_relations), self.predicates or PredicateOptions()
        return self.adapter(scene, instruction), self.predicates or self.adapter.success_predicates

    def relation_names(self, instruction: str | None = None) -> list[str]:
        """Breakdown entry names, one per goal relation."""
        if self.fixed_relations is not None:
            return list(_relation_names(tuple(self.fixed_relations)))
        return list(_relation_names(tuple(self.adapter.relations(instruction or self.instruction))))

    def _missing_scene(self, keys: list, where: str) -> MissingSceneError:
        shown = sorted(str(k) for k in keys)
        return MissingSceneError(
            f"{type(self).__name__} reads a {self.scene_key!r} entry, but {where} has none (it has "
            f"{shown}). On a ManiSkill env this project did not build (GymWrapper(gym.make(...)), "
            "ManiSkillVectorEnv), add forge_tree.envs.SceneState before it: "
            "TransformedEnv(env, Compose(SceneState(), SceneGraphReward(...)))"
        )

    def _potential(self, tensordict: TensorDictBase, fallback: str | None = None) -> torch.Tensor:
        """``Phi`` of ``tensordict``'s scene ``[*B, 1]``: read where written, else judged (under ``_write``'s no_grad)."""
        potential = tensordict.get(self.potential_key, None)
        if isinstance(potential, torch.Tensor):
            return potential
        scene = tensordict.get(self.scene_key, None)
        if scene is None:
            raise self._missing_scene(list(tensordict.keys()), "the transition's first state")
        graph, tolerances = self._graph(scene, self._instruction(tensordict, fallback))
        return _default_dtype(graph.progress_potential(tolerances).unsqueeze(-1))

    @torch.no_grad()
    def _write(
        self,
        tensordict: TensorDictBase,
        *,
        reward: bool,
        fallback: str | None = None,
        previous: TensorDictBase | None = None,
    ) -> TensorDictBase:
        scene = tensordict.get(self.scene_key, None)
        if scene is None:
            raise self._missing_scene(list(tensordict.keys()), "the data")
        graph, tolerances = self._graph(scene, self._instruction(tensordict, fallback))
        names = _relation_names(graph.relations)
        if self._names is not None and names != self._names:
            raise ValueError(
                f"{type(self).__name__}: the data's relations {list(names)} differ from those of the specs "
                f"{list(self._names)}; give the instruction the env was built with"
            )
        violation = graph.violations(tolerances)
        sat = satisfaction(violation, graph.gammas(tolerances))  # [*B, R]
        batch = scene.batch_size
        breakdown = _default_dtype(sat.unsqueeze(-1))  # [*B, R, 1]
        tensordict.set(
            self.breakdown_key,
            TensorDict(dict(zip(names, breakdown.unbind(-2))), batch_size=batch, device=tensordict.device),
        )
        potential = None
        if self.mode == "shaped":
            phi = graph.progress_potential(tolerances, violations=violation, satisfaction=sat)
            potential = _default_dtype(phi.unsqueeze(-1))
        if reward:
            value = self.scale * (breakdown.mean(-2) if names else breakdown.new_ones(*batch, 1))
            if potential is not None and previous is not None:
                before = self._potential(previous, fallback).reshape(potential.shape).to(potential)
                shaping = potential - before if self.discount == 1.0 else self.discount * potential - before
                value = value + self.potential_scale * shaping
            env_reward = tensordict.get(self.reward_key, None)  # keep the env's reward shape
            if isinstance(env_reward, torch.Tensor) and env_reward.numel() == value.numel():
                value = value.reshape(env_reward.shape)
            tensordict.set(self.reward_key, value)
        if potential is not None:
            tensordict.set(self.potential_key, potential)
        return tensordict

    # ----------------------------------------------------------------------- transform entry points
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.mode == "shaped":
            raise RuntimeError(
                f"{type(self).__name__}(mode='shaped') needs the transition's first state: call it on a "
                "TensorDict with a 'next' entry, or use mode='satisfaction'"
            )
        return self._write(next_tensordict, reward=True)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        previous = tensordict if self.mode == "shaped" else None
        return self._write(next_tensordict, reward=True, previous=previous)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset, reward=False)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        next_td = tensordict.get("next", None)
        if isinstance(next_td, TensorDictBase) and self.scene_key in next_td.keys(True):
            root = instruction_texts(tensordict.get(self.instruction_key, None))
            fallback = next(iter(sorted(root)), None)
            if self.scene_key in tensordict.keys(True):
                self._write(tensordict, reward=False)
            previous = tensordict if self.mode == "shaped" else None
            self._write(next_td, reward=True, fallback=fallback, previous=previous)
            return tensordict
        if self.mode == "shaped":
            raise ValueError(
                f"{type(self).__name__}(mode='shaped') rewards transitions: the data has a {self.scene_key!r} "
                "but no ('next', scene) entry; use mode='satisfaction' to reward single states"
            )
        return self._write(tensordict, reward=True)

    # ------------------------------------------------------------------------------------ specs
    def _spec_instruction(self, observation_spec: Composite) -> str | None:
        if self.instruction is not None or self.instruction_key not in observation_spec.keys(True):
            return self.instruction
        found = instruction_texts(getattr(observation_spec[self.instruction_key], "example_data", None))
        return next(iter(sorted(found)), None)

    def set_container(self, container: Transform | EnvBase) -> None:
        """Refuses, when the env is built, a parent env whose observation spec has no scene entry."""
        super().set_container(container)
        try:
            spec = self.parent.observation_spec if self.parent is not None else None
        except Exception:  # a lazy transform before this one: checked again when the specs are made
            spec = None
        if spec is not None:
            self._check_scene_spec(spec)

    def _check_scene_spec(self, observation_spec: Composite) -> None:
        if self.scene_key not in observation_spec.keys(True):
            raise self._missing_scene(list(observation_spec.keys()), "the parent env's observation spec")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._check_scene_spec(observation_spec)
        names = self.relation_names(self._spec_instruction(observation_spec))
        self._names = tuple(names)
        batch = observation_spec.shape
        device = observation_spec.device
        leaves = {
            n: Bounded(low=0.0, high=1.0, shape=(*batch, 1), dtype=torch.get_default_dtype(), device=device)
            for n in names
        }
        observation_spec[self.breakdown_key] = Composite(leaves, shape=batch, device=device)
        if self.mode == "shaped":
            observation_spec[self.potential_key] = Unbounded(
                shape=(*batch, 1), dtype=torch.get_default_dtype(), device=device
            )
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        key = self.reward_key
        if key in reward_spec.keys(True, True):
            shape, device = reward_spec[key].shape, reward_spec[key].device
        else:
            shape, device = (*reward_spec.shape, 1), reward_spec.device
        if self.mode == "shaped":  # the shaping term is bounded by the workspace only
            reward_spec[key] = Unbounded(shape=shape, device=device, dtype=torch.get_default_dtype())
            return reward_spec
        reward_spec[key] = Bounded(
            low=min(0.0, self.scale), high=max(0.0, self.scale), shape=shape, device=device,
            dtype=torch.get_default_dtype(),
        )
        return reward_spec

    def __repr__(self) -> str:
        source = repr(self.adapter) if self.adapter is not None else f"relations={self.fixed_relations}"
        return f"{type(self).__name__}({source}, reward_key={self.reward_key!r}, breakdown_key={self.breakdown_key!r})"
