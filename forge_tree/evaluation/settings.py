"""The evaluation's settings without hydra: what ``recipes/evaluate.py task=<task>`` runs a variant with.

One source for the recipe and the library: the library's defaults (:func:`library_defaults`), under
``recipes/config/evaluate.yaml``, under the ``evaluate:`` block of the task's file
``recipes/config/task/<task>.yaml`` (:func:`with_task_settings`), under the command line. The recipe
composes the first two with hydra and applies the rest here; :func:`evaluation_settings` composes all
of them from the same files without hydra, for :func:`~forge_tree.evaluation.factory.from_checkpoint`.
The helpers below turn those settings into the policy's options, its scorers and what they ask of a
head, checked against the library's dataclasses.
"""
from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

from omegaconf import DictConfig, OmegaConf

from forge_tree.modules.policy.options import ExecutionOptions, SamplingOptions, SearchOptions
from forge_tree.modules.scene.options import PredicateOptions, RolloutDynamics
from forge_tree.modules.scene.scorer import DEFAULT_WEIGHTS, PlanScorer

__all__ = [
    "CONFIG_DIR",
    "checked_options",
    "checked_weights",
    "evaluation_settings",
    "head_expectation",
    "library_defaults",
    "make_scorers",
    "policy_options",
    "ranker_for",
    "ranking_overrides",
    "ranking_value",
    "rule_options",
    "task_file",
    "with_task_settings",
]

CONFIG_DIR = Path(__file__).resolve().parents[2] / "recipes" / "config"
"""The repository's recipe configs (``evaluate.yaml`` and ``task/``), where the tasks' chosen settings live."""

_POLICY_GROUPS = (("execution", ExecutionOptions), ("sampling", SamplingOptions), ("search", SearchOptions))


def library_defaults() -> dict[str, Any]:
    """The library's defaults of what evaluate.yaml configures: the policy's option groups and the
    score weights (``config/evaluate.yaml`` lists them first in its defaults, as ``_library``)."""
    return {
        "policy": {group: dataclasses.asdict(cls()) for group, cls in _POLICY_GROUPS},
        "weights": dict(DEFAULT_WEIGHTS),
    }


def task_file(env_id: str, *, config_dir: str | os.PathLike = CONFIG_DIR) -> Path | None:
    """The file of ``<config_dir>/task/`` whose ``name`` is ``env_id`` (``None`` without one).

    Where several name it (``stack_cube.yaml`` and ``stack_cube_ee.yaml``, the settings of another head
    of the task), the one named after the task (``StackCube-v1`` -> ``stack_cube.yaml``); the others
    are picked with ``task=``.

    Examples:
        >>> task_file("StackCube-v1").name, task_file("PushCube-v1")
        ('stack_cube.yaml', None)
    """
    paths = sorted((Path(config_dir) / "task").glob("*.yaml"))
    found = [path for path in paths if OmegaConf.load(path).get("name") == env_id]
    if len(found) > 1:
        stem = re.sub(r"(?<!^)(?=[A-Z])", "_", env_id.rsplit("-v", 1)[0]).lower()
        named = [path for path in found if path.stem == stem]
        if not named:
            raise ValueError(f"several task files name {env_id}: {[p.name for p in found]}; pick one with task=")
        return named[0]
    return found[0] if found else None


def with_task_settings(
    cfg: DictConfig, command_line: Sequence[str] = (), *, config_dir: str | os.PathLike = CONFIG_DIR
) -> DictConfig:
    """``cfg`` with the task's ``evaluate:`` block applied over evaluate.yaml and under the command line.

    Args:
        cfg: the composed config (the library's defaults, evaluate.yaml, the ``task`` group's file if
            one was chosen, the command line).
        command_line: the keys the command line set (``policy.sampling.refine_steps``, ...).

    Keyword Args:
        config_dir: where the task files are, to find the one whose ``name`` is ``cfg.env_id`` where
            ``cfg`` has no ``task``.
    """
    task = cfg.get("task")
    if task is None:
        path = task_file(cfg.env_id, config_dir=config_dir)
        task = None if path is None else OmegaConf.load(path)
    elif "env_id" in command_line and cfg.env_id != task.name:
        raise ValueError(f"env_id={cfg.env_id} is not the task file's {task.name}; give one of the two")
    settings = OmegaConf.create({}) if task is None else task.get("evaluate") or OmegaConf.create({})
    unknown = sorted(set(settings) - set(cfg))
    if unknown:
        raise ValueError(f"the task file's evaluate block sets unknown key(s) {unknown}")
    merged = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    if task is not None:
        merged.task = task
        merged.env_id = task.name
    merged = OmegaConf.merge(merged, settings)
    given = OmegaConf.to_container(cfg, resolve=False)
    for key in command_line:  # the command line has the last word
        found, value = _lookup(given, key)
        if found:
            OmegaConf.update(merged, key, value, merge=False)
    return merged


def evaluation_settings(
    task: str | None = None, *, env_id: str | None = None, config_dir: str | os.PathLike = CONFIG_DIR
) -> DictConfig:
    """The settings of ``recipes/evaluate.py task=<task>`` (or ``env_id=<env_id>``), composed without hydra.

    The library's defaults, ``<config_dir>/evaluate.yaml`` (without its ``defaults`` list and its
    ``hydra`` block) and the task file's ``evaluate:`` block, as the recipe composes them: ``task``
    names a file of ``<config_dir>/task/``; ``env_id`` finds the one whose ``name`` it is (none: the
    library's defaults and evaluate.yaml alone).

    Examples:
        >>> settings = evaluation_settings(env_id="PushCube-v1")  # no task file: evaluate.yaml's settings
        >>> settings.env_id, settings.policy.seed, settings.rules.hold_when_satisfied
        ('PushCube-v1', 0, {})
    """
    config_dir = Path(config_dir)
    path = config_dir / "evaluate.yaml"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found: the evaluation's settings live in the repository's recipes/config; give config_dir="
        )
    recipe = OmegaConf.load(path)
    for key in ("defaults", "hydra"):
        recipe.pop(key, None)
    cfg = OmegaConf.merge(OmegaConf.create(library_defaults()), recipe)
    command_line = []
    if task is not None:
        task_path = config_dir / "task" / f"{task}.yaml"
        if not task_path.is_file():
            known = sorted(p.stem for p in (config_dir / "task").glob("*.yaml"))
            raise ValueError(f"no task file {task_path}; the tasks are {known}")
        cfg.task = OmegaConf.load(task_path)
    if env_id is not None:
        cfg.env_id = env_id
        command_line.append("env_id")
    return with_task_settings(cfg, command_line, config_dir=config_dir)


def policy_options(settings: DictConfig, variant: str) -> dict[str, Any]:
    """The policy's option groups for ``variant``: ``policy`` with ``variant_policy.<variant>`` on top,
    checked against the library's dataclasses (``execution``, ``sampling``, ``search`` and ``seed``)."""
    merged = OmegaConf.merge(settings.policy, (settings.get("variant_policy") or {}).get(variant) or {})
    options = OmegaConf.to_container(merged, resolve=True)
    unknown = sorted(set(options) - {"execution", "sampling", "search", "seed"})
    if unknown:
        raise ValueError(f"policy: unknown group(s) {unknown}; it has execution, sampling, search and seed")
    for group, cls in _POLICY_GROUPS:
        checked_options(options[group], cls, prefix=f"policy.{group}")
    return options


def rule_options(settings: DictConfig) -> dict[str, Any]:
    """``rules`` as a plain dict for :func:`~forge_tree.evaluation.factory.make_rules`: ``{name: options
    or None (off)}``."""
    return dict(OmegaConf.to_container(settings.rules, resolve=True) or {})


def checked_options(values: Any, options: type, *, prefix: str) -> dict[str, Any]:
    """``values`` (a mapping of ``options`` fields) as a dict, refused where it names another field."""
    values = _plain(values)
    known = {field.name for field in dataclasses.fields(options)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{prefix}: unknown option(s) {unknown}; {options.__name__} has {sorted(known)}")
    return values


def checked_weights(values: Any, *, prefix: str) -> dict[str, float]:
    """``values`` (score term weights) as a dict, refused where it names another term."""
    values = _plain(values)
    unknown = sorted(set(values) - set(DEFAULT_WEIGHTS))
    if unknown:
        raise ValueError(f"{prefix}: unknown score term(s) {unknown}; the terms are {list(DEFAULT_WEIGHTS)}")
    return values


def ranking_overrides(settings: DictConfig) -> dict[str, dict[str, Any]]:
    """``ranking.predicates`` / ``ranking.dynamics`` / ``ranking.weights``, the non-empty ones only.

    Raises:
        ValueError: an unknown key in ``ranking``, or overrides beside ``ranking.value`` (a learned
            value ranks instead of any scorer, so they would be ignored).
    """
    ranking = settings.get("ranking") or OmegaConf.create({})
    unknown = sorted(set(ranking) - {"predicates", "dynamics", "weights", "value"})
    if unknown:
        raise ValueError(
            f"ranking: unknown group(s) {unknown}; it takes 'predicates', 'dynamics', 'weights' and 'value'"
        )
    groups = {
        "predicates": checked_options(ranking.get("predicates"), PredicateOptions, prefix="ranking.predicates"),
        "dynamics": checked_options(ranking.get("dynamics"), RolloutDynamics, prefix="ranking.dynamics"),
        "weights": checked_weights(ranking.get("weights"), prefix="ranking.weights"),
    }
    overrides = {group: values for group, values in groups.items() if values}
    if overrides and ranking.get("value") is not None:
        clear = " ".join(f"ranking.{group}={{}}" for group in sorted(overrides))
        raise ValueError(
            f"ranking.value ranks by a learned plan value, so ranking's scorer overrides {sorted(overrides)} (the task "
            f"file's or the command line's) would be unused: clear them ({clear}) or drop ranking.value."
        )
    return overrides


def ranking_value(settings: DictConfig) -> str | None:
    """``ranking.value``: the path of a :class:`~forge_tree.modules.planning.plan_value.PlanValue` that ranks
    the candidates of MCTD and best-of-N instead of the scene graph's return, or ``None``."""
    ranking_overrides(settings)  # validates the group
    value = (settings.get("ranking") or {}).get("value")
    return None if value is None else str(value)


def make_scorers(settings: DictConfig, adapter: Any) -> tuple[PlanScorer, PlanScorer | None]:
    """The planner's scorer and the ranker of the searching variants' candidates.

    The scorer: the task's tolerances, dynamics and collision geometry (``adapter``, a
    :class:`~forge_tree.envs.scenes.SceneAdapter`) with ``predicates`` and ``dynamics`` on top, weighted
    by ``weights``. The ranker: that scorer with ``ranking``'s overrides on top, or ``None`` (no
    overrides: the planner's scorer ranks as it guides).
    """
    scorer = adapter.scorer(
        weights=checked_weights(settings.weights, prefix="weights"),
        predicates=checked_options(settings.predicates, PredicateOptions, prefix="predicates"),
        dynamics=checked_options(settings.dynamics, RolloutDynamics, prefix="dynamics"),
    )
    return scorer, ranker_for(settings, scorer)


def ranker_for(settings: DictConfig, scorer: PlanScorer) -> PlanScorer | None:
    """``scorer`` with ``ranking``'s overrides on top, or ``None`` where ``ranking`` overrides nothing."""
    overrides = ranking_overrides(settings)
    if not overrides:
        return None
    return scorer.replace(
        tolerances=overrides.get("predicates"), dynamics=overrides.get("dynamics"), weights=overrides.get("weights")
    )


def head_expectation(settings: DictConfig, options: Mapping[str, Any]) -> dict[str, Any]:
    """What the settings require of every head: the task file's training recipe (its
    ``observation_history``, ``action_frame`` and ``control_mode``) and ``policy.execution.horizon``
    (``options``: :func:`policy_options`); ``None`` where unset."""
    task = settings.get("task") or {}
    return {
        "observation_history": task.get("observation_history"),
        "action_frame": task.get("action_frame"),
        "control_mode": task.get("control_mode"),
        "horizon": (options.get("execution") or {}).get("horizon"),
    }


def _plain(values: Any) -> dict[str, Any]:
    if isinstance(values, DictConfig):
        return dict(OmegaConf.to_container(values, resolve=True))
    return dict(values or {})


def _lookup(tree: Any, key: str) -> tuple[bool, Any]:
    for part in key.split("."):
        if not isinstance(tree, dict) or part not in tree:
            return False, None
        tree = tree[part]
    return True, tree
