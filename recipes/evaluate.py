"""Evaluate FORGE-Tree variants and the Diffusion Policy baseline on a ManiSkill task.

    python recipes/evaluate.py env_id=StackCube-v1 episodes=20 variants=[diffusion_policy,mctd] budgets=[1,16]

Writes ``<out_dir>/<variant>[_b<budget>].json|csv`` per run, ``summary.md`` (the table, rewritten as
each run ends) and ``success.png`` (success vs budget and vs planning time). Every checkpoint and
variant is checked before the first episode runs. Until the command ends, each run's finished
episodes are in ``<out_dir>/<name>.episodes.jsonl``: the same command after a kill skips the runs it
finished and resumes the one it stopped in (:class:`~forge_tree.evaluation.episode_log.EpisodeLog`;
a log from other options is refused).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path

import hydra
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for, task_progress
from forge_tree.evaluation.episode_log import EpisodeLog
from forge_tree.evaluation.factory import EVALUATION_VARIANTS, HEAD_FOR_VARIANT, load_head, make_policy
from forge_tree.evaluation.metrics import summarize_episodes
from forge_tree.evaluation.report import plot_success, summary_markdown, write_run
from forge_tree.evaluation.runner import run_episodes
from forge_tree.envs.task_specs import get_task_spec
from forge_tree.modules.scene.options import PredicateOptions, ScoreWeights

log = logging.getLogger(__name__)
HOLD_TOLERANCES = ("planner", "success")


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


def _make_env_fn(task: str, max_steps: int, video: bool, reconfigure: bool):
    # The evaluation reads success, never the reward: a sparse reward spares ManiSkill's dense one,
    # three quarters of a PegInsertionSide step on the CPU backend (docs/results.md, session 8).
    def make_env():
        return ManiSkillEnv(task, max_episode_steps=max_steps, terminate_on_success=False, reward_mode="sparse",
                            render_mode="rgb_array" if video else None, reconfigure_on_reset=reconfigure)

    return make_env


@hydra.main(version_base=None, config_path="config", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    spec = get_task_spec(cfg.env_id)
    max_steps = int(cfg.max_steps or spec.max_episode_steps)
    runs = _runs(cfg)
    probe = ManiSkillEnv(cfg.env_id)
    observation_dim = probe.observation_spec["observation"].shape[-1]
    probe.close()
    scene_fn = _scene_adapter(cfg)  # fail before any episode: unknown predicate options or score weights
    hold_graph_fn = _hold_graph_fn(cfg, scene_fn)  # and an unknown hold_tolerances
    ranking_graph_fn = _ranking_graph_fn(cfg, scene_fn)  # and unknown ranking options
    for variant, _ in runs:  # fail before any episode: missing / wrong checkpoints
        load_head(_checkpoint(cfg, variant), env_id=cfg.env_id, observation_dim=observation_dim)
    out_dir = Path(to_absolute_path(cfg.out_dir))
    metrics_fn = task_progress(cfg.env_id)
    rows, finished_logs = [], []
    for variant, budget in runs:
        name = variant if budget is None else f"{variant}_b{budget}"
        options = dict(OmegaConf.to_container(cfg.policy, resolve=True))
        if budget is not None:
            options["num_simulations"] = budget
        policy = make_policy(variant, _checkpoint(cfg, variant), env_id=cfg.env_id, observation_dim=observation_dim,
                             scene_graph_fn=scene_fn, hold_scene_graph_fn=hold_graph_fn,
                             ranking_scene_graph_fn=ranking_graph_fn, options=options)
        identity = {
            "task": cfg.env_id, "variant": variant, "budget": budget, "checkpoint": _checkpoint(cfg, variant).name,
        }
        run_options = _run_options(cfg, options, max_steps, ranks=policy.ranking_scene_graph_fn is not None)
        episode_log = EpisodeLog(out_dir / f"{name}.episodes.jsonl", {
            **identity, "seed": int(cfg.seed), "num_workers": int(cfg.num_workers), "options": run_options,
        })
        logged = _resumed(episode_log, cfg)
        episodes = logged[: int(cfg.episodes)]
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

        if len(episodes) < int(cfg.episodes):
            make_env = _make_env_fn(cfg.env_id, max_steps, bool(cfg.video), bool(cfg.reconfigure_each_episode))
            episodes += run_episodes(
                make_env, policy, num_episodes=int(cfg.episodes) - len(episodes), seed=int(cfg.seed) + len(episodes),
                max_steps=max_steps, num_workers=int(cfg.num_workers), metrics_fn=metrics_fn,
                success_hold_steps=int(cfg.success_hold_steps), on_episode=on_episode,
                record_frames=bool(cfg.video) and not episodes,
                policy_seed=int(cfg.policy.seed) if cfg.reseed_policy_each_episode else None,
            )
        bar.close()
        if cfg.video and episodes and "frames" in episodes[0]:
            _write_video(out_dir / f"{name}.mp4", episodes[0]["frames"])
        summary = {**identity, **summarize_episodes(episodes), "options": run_options}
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


def _write_summary(out_dir: Path, rows: list[dict]) -> None:
    for name, text in (("summary.md", summary_markdown(rows) + "\n"), ("summary.json", json.dumps(rows, indent=1))):
        tmp = out_dir / f"{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out_dir / name)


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


def _overrides(cfg: DictConfig, group: str, options: type, *, prefix: str = "") -> dict:
    overrides = dict(OmegaConf.to_container(cfg[group], resolve=True)) if cfg.get(group) else {}
    known = {field.name for field in dataclasses.fields(options)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"{prefix}{group}: unknown option(s) {unknown}; {options.__name__} has {sorted(known)}")
    return overrides


def _ranking_overrides(cfg: DictConfig) -> dict:
    """``ranking.predicates`` / ``ranking.weights``, the non-empty ones only."""
    ranking = cfg.get("ranking") or OmegaConf.create({})
    unknown = sorted(set(ranking) - {"predicates", "weights"})
    if unknown:
        raise ValueError(f"ranking: unknown group(s) {unknown}; it takes 'predicates' and 'weights'")
    groups = {"predicates": _overrides(ranking, "predicates", PredicateOptions, prefix="ranking."),
              "weights": _overrides(ranking, "weights", ScoreWeights, prefix="ranking.")}
    return {group: values for group, values in groups.items() if values}


def _scene_adapter(cfg: DictConfig):
    """The task's scene adapter, its planner tolerances and score weights overridden by the config."""
    return scene_graph_for(cfg.env_id).with_options(
        predicates=_overrides(cfg, "predicates", PredicateOptions), weights=_overrides(cfg, "weights", ScoreWeights)
    )


def _ranking_graph_fn(cfg: DictConfig, scene_fn):
    """The graph that ranks MCTD's candidates: the planner's with ``ranking``'s overrides, or ``None``
    (no overrides: the planner's graph ranks as it guides)."""
    overrides = _ranking_overrides(cfg)
    return scene_fn.with_options(**overrides) if overrides else None


def _hold_graph_fn(cfg: DictConfig, scene_fn):
    """The graph ``policy.hold_when_satisfied`` judges with: the planner's (``None``) or the task's success one."""
    choice = cfg.get("hold_tolerances", "planner")
    if choice not in HOLD_TOLERANCES:
        raise ValueError(f"unknown hold_tolerances {choice!r}; choose one of {list(HOLD_TOLERANCES)}")
    return scene_fn.success_graph if choice == "success" else None


def _run_options(cfg: DictConfig, policy_options: dict, max_steps: int, *, ranks: bool = False) -> dict:
    """What, besides the variant, budget and checkpoint, decides a run's episodes (kept in its json);
    ``ranks``: the run's policy ranks by ``ranking``'s graph."""
    return {"policy": policy_options, "predicates": _overrides(cfg, "predicates", PredicateOptions),
            "weights": _overrides(cfg, "weights", ScoreWeights), "max_steps": max_steps,
            "success_hold_steps": int(cfg.success_hold_steps),
            "reseed_policy_each_episode": bool(cfg.reseed_policy_each_episode),
            "reconfigure_each_episode": bool(cfg.reconfigure_each_episode),
            # only where not the default, so runs from before the option pool with runs after it
            **({"hold_tolerances": cfg.hold_tolerances} if cfg.get("hold_tolerances", "planner") != "planner" else {}),
            **({"ranking": _ranking_overrides(cfg)} if ranks else {})}


def _write_video(path: Path, frames) -> None:
    try:
        import imageio.v2 as imageio

        imageio.mimsave(path, frames, fps=20)
    except Exception as err:  # video is optional: no ffmpeg backend is not a failed evaluation
        log.warning("could not write %s: %s", path, err)


if __name__ == "__main__":
    main()
