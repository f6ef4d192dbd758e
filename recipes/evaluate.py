"""Evaluate FORGE-Tree variants and the Diffusion Policy baseline on a ManiSkill task.

    python recipes/evaluate.py task=stack_pyramid                    # the task's chosen settings
    python recipes/evaluate.py env_id=PegInsertionSide-v1 episodes=8  # the same: env_id finds its task file
    python recipes/evaluate.py task=stack_cube policy.sampling.refine_steps=0 out_dir=/tmp/no_refine

Settings, lowest first: the library's defaults (the policy's option groups and the score weights,
stored here from :mod:`forge_tree.modules.policy.options` and
:data:`~forge_tree.modules.scene.scorer.DEFAULT_WEIGHTS`), ``config/evaluate.yaml``, the ``evaluate:``
block of the task's file ``config/task/<task>.yaml`` (the one named by ``task=``, else the one whose
``name`` is ``env_id``), the command line. Hydra composes the first two; the rest, and turning the
settings into the policy's options, scorers and rules, is the library's
(:mod:`forge_tree.evaluation.settings`), which gives ``forge_tree.from_checkpoint`` the same defaults.

The MCTD variants run once per budget of ``budgets``; ``best_of_n`` and ``random_of_n`` (MCTD's
equal-compute baselines) once, at the N of ``policy.search.candidates``, by default the N whose plan
evaluations match one MCTD decision (with the whole-window grid every budget spends exactly that:
the root's children are all terminal), so their rows sit beside every MCTD row at equal compute
(the table's ``plan NFE/action``).

Writes ``<out_dir>/<variant>[_b<budget>].json|csv`` per run, ``summary.md`` (the table, rewritten as
each run ends) and ``success.png`` (success vs budget and vs planning time). Every checkpoint and
variant is checked before the first episode runs. Until the command ends, each run's finished
episodes are in ``<out_dir>/<name>.episodes.jsonl``: the same command after a kill skips the runs it
finished and resumes the one it stopped in, running the seeds its log lacks
(:class:`~forge_tree.evaluation.episode_log.EpisodeLog`; a log from other options is refused).

``processes=N`` (N > 1) uses N cores: the episodes run on N Ray actors, each with its env and a copy
of the policy (:func:`~forge_tree.evaluation.distributed.run_episodes_on_ray`; ``ray_address=``
joins a running Ray cluster instead of starting a local one). Each episode is the one a single
process plays for its seed, so ``processes`` is no part of a run's identity: a run resumes with
another ``processes``, and its records equal the serial run's (timings aside). It needs
``reseed_policy_each_episode`` and ``reconfigure_each_episode`` (else an episode would depend on
the ones its process played before it) and no ``num_workers`` or ``video``.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from itertools import groupby
from pathlib import Path
from typing import Any

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from torchrl.envs import TransformedEnv

from forge_tree.envs.history import observation_history
from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for, task_progress
from forge_tree.envs.task_specs import get_task_spec
from forge_tree.evaluation.distributed import run_episodes_on_ray
from forge_tree.evaluation.episode_log import EpisodeLog
from forge_tree.evaluation.factory import (
    EVALUATION_VARIANTS,
    HEAD_FOR_VARIANT,
    load_head,
    load_ranker_value,
    make_policy,
    make_rules,
    ranks_candidates,
)
from forge_tree.evaluation.metrics import summarize_episodes
from forge_tree.evaluation.report import plot_success, summary_markdown, write_run
from forge_tree.evaluation.runner import run_episodes
from forge_tree.evaluation.settings import (
    checked_options,
    checked_weights,
    head_expectation,
    library_defaults,
    make_scorers,
    policy_options,
    ranking_overrides,
    ranking_value,
    rule_options,
    with_task_settings,
)
from forge_tree.modules.scene.options import PredicateOptions, RolloutDynamics

log = logging.getLogger(__name__)
CONFIG_DIR = Path(__file__).resolve().parent / "config"


ConfigStore.instance().store(name="_library", node=library_defaults())


def _runs(cfg: DictConfig) -> list[tuple[str, int | None]]:
    runs = []
    for variant in cfg.variants:
        if variant not in EVALUATION_VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose from {sorted(EVALUATION_VARIANTS)}")
        if variant.startswith("mctd"):
            runs += [(variant, int(b)) for b in cfg.budgets]
        else:
            runs.append((variant, None))
    if any(b is not None and b < 1 for _, b in runs):
        raise ValueError(f"budgets must be >= 1, got {list(cfg.budgets)}")
    return runs


def _checkpoint(cfg: DictConfig, variant: str) -> Path:
    head = cfg.get("heads", {}).get(variant, HEAD_FOR_VARIANT[variant])
    if head not in cfg.checkpoints:
        raise ValueError(f"no checkpoint configured for the {head!r} head that {variant!r} needs")
    return Path(to_absolute_path(cfg.checkpoint_dir)) / cfg.checkpoints[head]


def _make_env_fn(
    task: str, max_steps: int, video: bool, reconfigure: bool, history: int = 1, control_mode: str = "pd_joint_pos"
):
    # The evaluation reads success, never the reward: a sparse reward spares ManiSkill's dense one,
    # three quarters of a PegInsertionSide step on the CPU backend (commit 28e4ea1, 2026-12-16).
    def make_env():
        env = ManiSkillEnv(task, max_episode_steps=max_steps, terminate_on_success=False, reward_mode="sparse",
                           render_mode="rgb_array" if video else None, reconfigure_on_reset=reconfigure,
                           control_mode=control_mode)
        # a head trained on H stacked observations sees them stacked here too: [*B, H, d_obs]
        return env if history == 1 else TransformedEnv(env, observation_history(history))

    return make_env


def _command_line_keys() -> list[str]:
    keys = []
    for override in HydraConfig.get().overrides.task:
        key = override.split("=", 1)[0].lstrip("+~")
        if key != "task" and not key.startswith("hydra"):
            keys.append(key)
    return keys


@hydra.main(version_base=None, config_path="config", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    cfg = with_task_settings(cfg, _command_line_keys(), config_dir=CONFIG_DIR)
    processes = _processes(cfg)
    spec = get_task_spec(cfg.env_id)
    max_steps = int(cfg.max_steps or spec.max_episode_steps)
    runs = _runs(cfg)
    probe = ManiSkillEnv(cfg.env_id)
    observation_dim = probe.observation_spec["observation"].shape[-1]
    probe.close()
    adapter = scene_graph_for(cfg.env_id)
    scorer, ranker = make_scorers(cfg, adapter)  # fail before any episode: unknown tolerances, dynamics,
    rules = make_rules(rule_options(cfg), scorer=scorer)  # weights or ranking options, and unknown rules
    value_path = ranking_value(cfg)
    value_path = None if value_path is None else to_absolute_path(value_path)
    values = {}  # the plan value each ranking variant ranks by, loaded and checked against its head
    histories = {}  # observations per encoder input, as each variant's head was trained
    control_modes = {}  # the env's action space, as each variant's head was trained
    for variant, _ in runs:  # fail before any episode: missing / wrong checkpoints and bad policy options
        options = _policy_options(cfg, variant)
        head, ckpt = load_head(_checkpoint(cfg, variant), env_id=cfg.env_id, observation_dim=observation_dim,
                               expect=head_expectation(cfg, options))
        histories[variant] = int(ckpt.get("encoder", {}).get("history", 1))
        control_modes[variant] = str(ckpt.get("control_mode", "pd_joint_pos"))
        if value_path is not None and ranks_candidates(variant):  # a value of another task or head: refused here
            values[variant] = load_ranker_value(value_path, env_id=cfg.env_id, head=head,
                                                horizon=options["execution"]["horizon"])
    out_dir = Path(to_absolute_path(cfg.out_dir))
    metrics_fn = task_progress(cfg.env_id)
    rows, finished_logs = [], []
    for variant, budget in runs:
        name = variant if budget is None else f"{variant}_b{budget}"
        options = _policy_options(cfg, variant)
        if budget is not None:
            options["search"]["num_simulations"] = budget
        policy = make_policy(
            variant, _checkpoint(cfg, variant), env_id=cfg.env_id, observation_dim=observation_dim,
            scene_builder=adapter, scorer=scorer, ranker=values.get(variant, ranker), rules=rules,
            execution=options["execution"],
            sampling=options["sampling"], search=options["search"], seed=options["seed"],
            expect=head_expectation(cfg, options), episode_resets="manual",  # run_episodes resets it
        )
        identity = {
            "task": cfg.env_id, "variant": variant, "budget": budget, "checkpoint": _checkpoint(cfg, variant).name,
        }
        read = _options_read(options, EVALUATION_VARIANTS[variant].planner)
        run_options = _run_options(cfg, read, max_steps, ranks=policy.ranker is not None,
                                   value=value_path if variant in values else None)
        episode_log = EpisodeLog(out_dir / f"{name}.episodes.jsonl", {
            **identity, "seed": int(cfg.seed), "num_workers": int(cfg.num_workers), "options": run_options,
        }, notes={"processes": processes})  # processes: recorded, not compared (the episodes do not depend on it)
        logged = _resumed(episode_log, cfg)
        episodes, seeds_left = _logged_and_left(logged, cfg)
        keep_log = len(logged) > len(episodes)  # a smaller episodes= than was run: report, lose nothing
        if not keep_log:
            episode_log.start(episodes)
        bar = tqdm(total=int(cfg.episodes), desc=f"{cfg.env_id} {name}", unit="ep", disable=not cfg.progress)
        bar.update(len(episodes))
        successes = sum(e["success_any"] for e in episodes)

        def on_episode(rec, bar=bar, episode_log=episode_log):
            nonlocal successes
            episode_log.append(rec)
            successes += rec["success_any"]
            bar.update(1)
            bar.set_postfix(success=f"{successes}/{bar.n}")

        if seeds_left:
            make_env = _make_env_fn(cfg.env_id, max_steps, bool(cfg.video), bool(cfg.reconfigure_each_episode),
                                    histories[variant], control_modes[variant])
            common = dict(max_steps=max_steps, metrics_fn=metrics_fn, success_hold_steps=int(cfg.success_hold_steps),
                          on_episode=on_episode)
            if processes > 1:
                episodes += run_episodes_on_ray(
                    make_env, _PolicyCopy(policy), seeds=seeds_left, processes=processes,
                    policy_seed=int(cfg.policy.seed), address=cfg.ray_address, **common,
                )
            else:
                for first, count in _seed_ranges(seeds_left):
                    episodes += run_episodes(
                        make_env, policy, num_episodes=count, seed=first, num_workers=int(cfg.num_workers),
                        record_frames=bool(cfg.video) and not episodes,
                        policy_seed=int(cfg.policy.seed) if cfg.reseed_policy_each_episode else None, **common,
                    )
            if int(cfg.num_workers) == 1:  # a resumed log holds its episodes in the order they ended
                episodes.sort(key=lambda e: e["seed"])
        bar.close()
        if cfg.video and episodes and "frames" in episodes[0]:
            _write_video(out_dir / f"{name}.mp4", episodes[0]["frames"])
        summary = {**identity, **summarize_episodes(episodes), "options": run_options, "processes": processes}
        write_run(out_dir, name, summary, episodes)
        if keep_log:
            log.info("kept %s: it holds %d episodes, %s reports the first %d", episode_log.path, len(logged), name,
                     len(episodes))
        else:
            finished_logs.append(episode_log)
        rows.append(summary)
        _write_summary(out_dir, rows)  # a command killed in a later run still leaves the table of the finished ones
        log.info("%s: success %.0f%% over %d episodes", name, 100 * summary["success"], summary["episodes"])
    for episode_log in finished_logs:  # kept until every run is written: a killed command skips the finished ones
        episode_log.remove()
    table = summary_markdown(rows)
    plot_success(rows, out_dir / "success.png")
    print(table)
    print(f"\nwrote {out_dir}/summary.md, summary.json, success.png and one json/csv per run")


def _options_read(options: dict, planner: str) -> dict:
    """The policy options a planner reads (a run's identity): MCTD all but ``search.candidates``,
    best-of-N and random-of-N all (their N follows MCTD's grid), the others all but ``search``."""
    if planner == "mctd":
        return {**options, "search": {k: v for k, v in options["search"].items() if k != "candidates"}}
    if planner in ("best_of_n", "random_of_n"):
        return options
    return {k: v for k, v in options.items() if k != "search"}


def _write_summary(out_dir: Path, rows: list[dict]) -> None:
    for name, text in (("summary.md", summary_markdown(rows) + "\n"), ("summary.json", json.dumps(rows, indent=1))):
        tmp = out_dir / f"{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out_dir / name)


def _processes(cfg: DictConfig) -> int:
    """``cfg.processes``, refused (before any episode) where N processes would not play the serial run's episodes."""
    processes = int(cfg.processes)
    if processes < 1:
        raise ValueError(f"processes must be >= 1, got {processes}")
    if processes == 1:
        return processes
    if int(cfg.num_workers) > 1:
        raise ValueError(
            f"processes={processes} and num_workers={cfg.num_workers} do not combine: both spread episodes over "
            "processes, and num_workers seeds a ParallelEnv by rounds (records '<round seed>/worker<i>'), which "
            "episodes played one seed at a time on Ray actors cannot reproduce; use processes=N (the serial "
            "run's episodes, seed by seed) or num_workers=N alone."
        )
    for option in ("reseed_policy_each_episode", "reconfigure_each_episode"):
        if not cfg[option]:
            raise ValueError(
                f"processes={processes} needs {option}=true: without it an episode depends on the episodes its "
                f"process played before it, so the run would depend on how the seeds fell to the processes; "
                f"set {option}=true or processes=1."
            )
    if cfg.video:
        raise ValueError(f"processes={processes} records no video; run video=true with processes=1.")
    return processes


class _PolicyCopy:
    """A picklable ``make_policy`` for the Ray actors: each gets its own copy of ``policy`` (weights
    included, so a cluster's nodes need no checkpoint files)."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def __call__(self) -> Any:
        return self.policy


def _logged_and_left(logged: list[dict], cfg: DictConfig) -> tuple[list[dict], list[int]]:
    """The logged episodes of this command's seeds, and the seeds still to run. Records of a
    ``num_workers > 1`` run name their round and worker, not a seed: its first logged ones count."""
    first, count = int(cfg.seed), int(cfg.episodes)
    if int(cfg.num_workers) > 1:
        kept = logged[:count]
        return kept, list(range(first + len(kept), first + count))
    by_seed = {e["seed"]: e for e in logged}
    seeds = range(first, first + count)
    return [by_seed[s] for s in seeds if s in by_seed], [s for s in seeds if s not in by_seed]


def _seed_ranges(seeds: list[int]) -> list[tuple[int, int]]:
    """``(first seed, count)`` of each run of consecutive seeds in ``seeds`` (ascending)."""
    runs = groupby(enumerate(seeds), key=lambda pair: pair[1] - pair[0])
    return [(group[0][1], len(group)) for group in (list(g) for _, g in runs)]


def _resumed(episode_log: EpisodeLog, cfg: DictConfig) -> list[dict]:
    """The episodes a killed run with this run's options finished (none without its log); refused
    where the episodes still to run would not equal an uninterrupted run's."""
    episodes = episode_log.load()
    if episodes and len(episodes) < int(cfg.episodes):
        if not cfg.reseed_policy_each_episode:
            raise ValueError(
                f"{episode_log.path} holds {len(episodes)} episodes of a killed run, but with "
                "reseed_policy_each_episode=false the episodes left depend on the ones before them and would "
                "not equal an uninterrupted run's; delete the log to start afresh."
            )
        if len(episodes) % int(cfg.num_workers):
            raise ValueError(f"{episode_log.path} holds {len(episodes)} episodes, not whole rounds of "
                             f"num_workers={cfg.num_workers}; delete it to start afresh.")
        log.info("resuming from %s: %d episodes done", episode_log.path, len(episodes))
    return episodes


def _policy_options(cfg: DictConfig, variant: str) -> dict[str, Any]:
    """The policy's option groups for ``variant`` (:func:`~forge_tree.evaluation.settings.policy_options`)."""
    return policy_options(cfg, variant)


def _value_identity(path: str) -> dict[str, str]:
    """A plan value file as a run's identity: its path and the SHA-256 of its bytes (another fit, another run)."""
    return {"value": path, "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest()}


def _run_options(
    cfg: DictConfig, read: dict, max_steps: int, *, ranks: bool = False, value: str | None = None
) -> dict:
    """What, besides the variant, budget and checkpoint, decides a run's episodes (kept in its json);
    ``ranks``: the run's policy ranks by ``ranking``'s scorer, ``value``: by that plan value file."""
    return {"policy": read, "rules": rule_options(cfg),
            "predicates": checked_options(cfg.predicates, PredicateOptions, prefix="predicates"),
            "dynamics": checked_options(cfg.dynamics, RolloutDynamics, prefix="dynamics"),
            "weights": checked_weights(cfg.weights, prefix="weights"), "max_steps": max_steps,
            "success_hold_steps": int(cfg.success_hold_steps),
            "reseed_policy_each_episode": bool(cfg.reseed_policy_each_episode),
            "reconfigure_each_episode": bool(cfg.reconfigure_each_episode),
            **({"ranking": _value_identity(value) if value is not None else ranking_overrides(cfg)} if ranks else {})}


def _write_video(path: Path, frames) -> None:
    try:
        import imageio.v2 as imageio

        imageio.mimsave(path, frames, fps=20)
    except Exception as err:  # video is optional: no ffmpeg backend is not a failed evaluation
        log.warning("could not write %s: %s", path, err)


if __name__ == "__main__":
    main()
