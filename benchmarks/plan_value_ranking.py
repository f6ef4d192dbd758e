"""Can a value learned from the policy's own play-outs rank its candidate plans, where the scene-graph return cannot?

A diagnostic in steps, for any task and head ``recipes/evaluate.py`` can run (``--task`` and its
overrides, ``--set key=value``, as on that command line):

1. ``collect``: the plain sampler (``diffusion_policy``; with ``--value``, best-of-N ranked by that value: one
   more round of policy improvement) plays ``--episodes`` episodes from ``--seed`` (seeds outside the tuning
   and evaluation ranges); at every replan it keeps the context the head was conditioned on and the plan it
   executes (normalized tokens), and each row is labelled with its episode's success.
2. ``train``: :class:`~forge_tree.modules.planning.plan_value.PlanValue`, ``Q(context, plan) -> logit
   P(success)``, fitted by :func:`~forge_tree.training.plan_value.fit_plan_value` on the collected rows, one fifth of the episodes held out for the AUC it prints, once with each row's own plan
   and once with the plans shuffled between rows (how much of the prediction the plan carries), then
   refitted on every row.
3. ``rank``: ``best_of_n`` ranked by ``Q`` (the policy's ranker, as ``recipes/evaluate.py variants=[best_of_n]
   ranking.value=<q.pt>`` plays it: the same episodes seed by seed), ``--candidates`` samples per replan,
   the one ``Q`` ranks first executed; ``compare`` pairs its episodes with that command's runs
   (``--against NAME=run.csv``) and prints the sign test.
4. ``playouts`` then ``concordance``: the ranking judged against the simulator on tuning states. One
   replan per episode draws the ``N`` candidates, each is executed and the sampler plays on to the
   episode's end (``--repeats`` times); ``concordance`` prints the success of ``Q``'s top pick against a
   random pick, the sampler's own and the best candidate (the oracle), and how often ``Q`` orders two
   candidates as their outcomes do.

``collect`` and ``playouts`` wrap the policy's private ``_encode``, ``_replan`` and ``_objectives`` (to keep
the contexts, and to force a candidate): this is a diagnostic, not the library's interface.

    B=benchmarks/plan_value_ranking.py; S="--set checkpoint_dir=checkpoints/PickCube-v1/ee100 ..."
    .venv/bin/python $B collect --task pick_cube $S --seed 10000 --episodes 300 --out runs/plan_value/a.pt
    .venv/bin/python $B train runs/plan_value/a.pt runs/plan_value/b.pt --out runs/plan_value/q.pt
    .venv/bin/python $B rank --task pick_cube $S --value runs/plan_value/q.pt --seed 50000 --episodes 50 \\
        --out runs/plan_value/rank_50000.json
    .venv/bin/python $B compare runs/plan_value/rank_50000.json --against dp=results/.../diffusion_policy.csv
    .venv/bin/python $B playouts --task pick_cube $S --value runs/plan_value/q.pt --seed 50000 --episodes 40 \\
        --repeats 2 --out runs/plan_value/playouts.jsonl
    .venv/bin/python $B concordance runs/plan_value/playouts.jsonl
"""
from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from omegaconf import OmegaConf
from torchrl.envs import TransformedEnv

from forge_tree.envs.history import observation_history
from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for, task_progress
from forge_tree.envs.task_specs import get_task_spec
from forge_tree.evaluation.factory import HEAD_FOR_VARIANT, load_head, make_policy, make_rules
from forge_tree.evaluation.metrics import wilson_interval
from forge_tree.evaluation.runner import run_episode
from forge_tree.evaluation.settings import (
    evaluation_settings,
    head_expectation,
    make_scorers,
    policy_options,
    rule_options,
)
from forge_tree.training.checkpoint import save_checkpoint
from forge_tree.training.plan_value import fit_plan_value, save_plan_value

log = logging.getLogger("plan_value_ranking")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
from compare_runs import sign_test  # noqa: E402  (the recipe stays a light, torch-free script)


def _episode_env_and_policy(args, variant: str, candidates: int | None = None, value: str | None = None):
    """``evaluate.py task=<task> <overrides>``'s env, policy and episode options for ``variant``
    (with ``value``: as ``ranking.value=<value>`` ranks)."""
    cfg = evaluation_settings(args.task)
    for item in args.set:
        key, _, text = item.partition("=")
        OmegaConf.update(cfg, key, yaml.safe_load(text), merge=False)  # as hydra reads a value: 2, null, 1.0
    probe = ManiSkillEnv(cfg.env_id)
    observation_dim = probe.observation_spec["observation"].shape[-1]
    probe.close()
    adapter = scene_graph_for(cfg.env_id)
    scorer, ranker = make_scorers(cfg, adapter)
    options = policy_options(cfg, variant)
    if candidates is not None:
        options["search"]["candidates"] = candidates
    head = cfg.get("heads", {}).get(variant, HEAD_FOR_VARIANT[variant])
    checkpoint = ROOT / cfg.checkpoint_dir / cfg.checkpoints[head]
    _, ckpt = load_head(checkpoint, env_id=cfg.env_id, observation_dim=observation_dim,
                        expect=head_expectation(cfg, options))
    policy = make_policy(
        variant, checkpoint, env_id=cfg.env_id, observation_dim=observation_dim, scene_builder=adapter,
        scorer=scorer, ranker=ranker if value is None else value, rules=make_rules(rule_options(cfg), scorer=scorer),
        execution=options["execution"], sampling=options["sampling"], search=options["search"],
        seed=options["seed"], expect=head_expectation(cfg, options), episode_resets="manual",
    )
    max_steps = int(cfg.max_steps or get_task_spec(cfg.env_id).max_episode_steps)
    env = ManiSkillEnv(cfg.env_id, max_episode_steps=max_steps, terminate_on_success=False, reward_mode="sparse",
                       reconfigure_on_reset=bool(cfg.reconfigure_each_episode),
                       control_mode=str(ckpt.get("control_mode", "pd_joint_pos")))
    history = int(ckpt.get("encoder", {}).get("history", 1))
    env = env if history == 1 else TransformedEnv(env, observation_history(history))
    episode = dict(env_id=cfg.env_id, max_steps=max_steps, metrics_fn=task_progress(cfg.env_id),
                   success_hold_steps=int(cfg.success_hold_steps), policy_seed=int(cfg.policy.seed))
    return policy, env, episode


def _keep_contexts(policy) -> dict:
    kept = {}
    encode = policy._encode

    def _encode(observation, instructions):
        kept["context"] = encode(observation, instructions)
        return kept["context"]

    policy._encode = _encode
    return kept


def _playing_policy(args):
    """The plain sampler, or with ``args.value`` best-of-N ranked by that value (the policy's ranker, as
    ``evaluate.py ranking.value=`` plays it); ``(policy, env, episode, kept)`` where ``kept["context"]`` is
    the context of the last replan."""
    value_path = getattr(args, "value", None)
    variant = "diffusion_policy" if value_path is None else "best_of_n"
    policy, env, episode = _episode_env_and_policy(
        args, variant, candidates=None if value_path is None else args.candidates, value=value_path
    )
    return policy, env, episode, _keep_contexts(policy)


def collect(args) -> None:
    policy, env, episode, kept = _playing_policy(args)
    env_id = episode.pop("env_id")
    rows, episodes = [], []
    replan = policy._replan

    def _replan(due, *rest, **kwargs):
        replan(due, *rest, **kwargs)
        for row, i in enumerate(due):
            rows.append((kept["context"][row].clone(), policy._envs[i].window.x0_hat.clone(), kept["seed"]))

    policy._replan = _replan
    start = time.perf_counter()
    for seed in range(args.seed, args.seed + args.episodes):
        kept["seed"] = seed
        record = run_episode(env, policy, seed=seed, **episode)
        episodes.append({"seed": seed, "success": bool(record["success_any"])})
        if len(episodes) % 25 == 0:
            log.info("%d episodes, %d solved, %.0f s", len(episodes), sum(e["success"] for e in episodes),
                     time.perf_counter() - start)
    env.close()
    save_checkpoint(args.out, {"contexts": torch.stack([r[0] for r in rows]), "plans": torch.stack([r[1] for r in rows]),
           "seeds": torch.tensor([r[2] for r in rows]), "episodes": episodes, "env_id": env_id})
    print(f"{args.out}: {len(rows)} replans of {len(episodes)} episodes, {sum(e['success'] for e in episodes)} solved")


def _auc(score: np.ndarray, label: np.ndarray) -> float:
    """The probability that a success scores above a failure (ties count half)."""
    positive, negative = score[label == 1], score[label == 0]
    if len(positive) == 0 or len(negative) == 0:
        return float("nan")
    greater = (positive[:, None] > negative[None, :]).mean()
    equal = (positive[:, None] == negative[None, :]).mean()
    return float(greater + 0.5 * equal)


def train(args) -> None:
    data = [torch.load(p) for p in args.rows]
    contexts = torch.cat([d["contexts"] for d in data]).float()
    plans = torch.cat([d["plans"] for d in data]).float()
    seeds = torch.cat([d["seeds"] for d in data])
    solved = {e["seed"]: e["success"] for d in data for e in d["episodes"]}
    labels = torch.tensor([float(solved[int(s)]) for s in seeds])
    generator = torch.Generator().manual_seed(args.fit_seed)
    episodes = seeds.unique()
    held = episodes[torch.randperm(len(episodes), generator=generator)[: len(episodes) // 5]]
    test = torch.isin(seeds, held)
    fit = torch.nonzero(~test).flatten()
    model = fit_plan_value(contexts[fit], plans[fit], labels[fit], epochs=args.epochs, seed=args.fit_seed)
    with torch.no_grad():
        own = model(contexts[test], plans[test]).numpy()
        others = model(contexts[test], plans[test][torch.randperm(int(test.sum()), generator=generator)]).numpy()
    y = labels[test].numpy()
    print(f"| rows | episodes | solved | held-out AUC | AUC, plans shuffled between rows |")
    print(f"|---|---|---|---|---|")
    print(f"| {len(labels)} | {len(solved)} | {np.mean(list(solved.values())):.0%} | {_auc(own, y):.3f} | "
          f"{_auc(others, y):.3f} |")
    env_ids = {d["env_id"] for d in data}
    if len(env_ids) != 1:
        raise ValueError(f"the rows come from several tasks ({sorted(env_ids)}); fit one value per task")
    model = fit_plan_value(contexts, plans, labels, epochs=args.epochs, seed=args.fit_seed)
    save_plan_value(args.out, model, env_id=env_ids.pop(), rows=[str(p) for p in args.rows], episodes=len(solved))
    print(f"wrote {args.out}")


def rank(args) -> None:
    policy, env, episode, _ = _playing_policy(args)
    episode.pop("env_id")
    episodes = []
    for seed in range(args.seed, args.seed + args.episodes):
        record = run_episode(env, policy, seed=seed, **episode)
        episodes.append({"seed": seed, "success": bool(record["success_any"]),
                         "max_lift_height": float(record["max_lift_height"]),
                         "s_per_replan": float(np.mean(record["plan_times"])) if record["plan_times"] else 0.0})
    env.close()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(episodes, indent=1))
    print(f"{args.out}: {sum(e['success'] for e in episodes)} of {len(episodes)}")


def playouts(args) -> None:
    """Every candidate of one replan per episode, played out: what the value's ranking is judged against.

    Episode ``seed`` runs best-of-N ranked by ``args.value`` as ``rank`` plays it, except that only its
    replan number ``seed % args.spread`` draws ``N`` candidates; every other replan draws one (the
    sampler itself, candidate 0 of the same generator), so the state of that decision is the same for
    every candidate. The episode is played ``N x args.repeats`` times: at the decision candidate ``c``
    is executed whatever ``Q`` says (``Q``'s scores are recorded), and the sampler plays on (repeat
    ``r > 0`` reseeds it after the decision with ``seed * 1000 + r``). One JSON line per state, appended
    as each ends: a killed run resumes at the next seed.
    """
    policy, env, episode, _ = _playing_policy(args)
    episode.pop("env_id")
    out = Path(args.out)
    done = {json.loads(line)["seed"] for line in out.read_text().splitlines()} if out.is_file() else set()
    state = {}
    objectives, replan = policy._objectives, policy._replan

    def _objectives(*inputs):
        base = objectives(*inputs)
        if state["replan"] != state["decision"]:
            return base  # one candidate: nothing to rank

        def reward_fn(x0):
            state["q"] = base.reward_fn(x0).tolist()
            forced = torch.full((len(x0),), -1.0, dtype=torch.float64)
            forced[state["candidate"]] = 0.0
            return forced

        return base._replace(reward_fn=reward_fn)

    def _replan(due, *rest, **kwargs):
        deciding = state["replan"] == state["decision"]
        policy.replanner.candidates = args.candidates if deciding else 1
        replan(due, *rest, **kwargs)
        if deciding:
            state["decided"] = True
            if state["repeat"] > 0:
                policy.manual_seed(state["seed"] * 1000 + state["repeat"])
        state["replan"] += 1

    policy._objectives, policy._replan = _objectives, _replan
    start = time.perf_counter()
    for seed in range(args.seed, args.seed + args.episodes):
        if seed in done:
            continue
        success = np.zeros((args.candidates, args.repeats), dtype=bool)
        q = None
        for candidate in range(args.candidates):
            for repeat in range(args.repeats):
                state.update(replan=0, decision=seed % args.spread, candidate=candidate, repeat=repeat, seed=seed,
                             decided=False)
                record = run_episode(env, policy, seed=seed, **episode)
                success[candidate, repeat] = bool(record["success_any"])
                q = state.get("q", q)
        if not state["decided"]:
            log.info("seed %d ended before replan %d: no state", seed, seed % args.spread)
            continue
        row = {"seed": seed, "decision": seed % args.spread, "q": q, "success": success.astype(int).tolist()}
        with out.open("a") as handle:
            handle.write(json.dumps(row) + "\n")
        log.info("seed %d: successes per candidate %s, Q's pick %d (%.0f s)", seed, success.mean(1).tolist(),
                 int(np.argmax(q)), time.perf_counter() - start)
    env.close()


def _ranking_scores(success: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """``(oracle gap in points, concordance)`` of ``Q [states, N]`` against play-out success ``[states, N]``."""
    top = success[np.arange(len(q)), q.argmax(1)]
    better = success[:, :, None] > success[:, None, :]
    wins = ((q[:, :, None] > q[:, None, :]) & better).sum() + 0.5 * ((q[:, :, None] == q[:, None, :]) & better).sum()
    return 100 * (success.max(1).mean() - top.mean()), wins / better.sum() if better.any() else float("nan")


def concordance(args) -> None:
    """How well ``Q`` ranks the played-out candidates: its top pick against a random one, the sampler's own
    (candidate 0) and the best (the oracle), and the concordance over pairs whose outcomes differ; 95%
    intervals of the last two from a bootstrap over states (2000 resamples, seed 0)."""
    rows = [json.loads(line) for path in args.playouts for line in Path(path).read_text().splitlines()]
    success = np.array([np.mean(r["success"], axis=1) for r in rows])  # [states, candidates]
    q = np.array([r["q"] for r in rows])
    top = success[np.arange(len(rows)), q.argmax(1)]
    gap, agree = _ranking_scores(success, q)
    pairs = int((success[:, :, None] > success[:, None, :]).sum())
    rng = np.random.default_rng(0)
    draws = np.array([_ranking_scores(success[i], q[i]) for i in rng.integers(0, len(rows), (2000, len(rows)))])
    low, high = np.nanpercentile(draws, 2.5, axis=0), np.nanpercentile(draws, 97.5, axis=0)
    repeats = {len(r["success"][0]) for r in rows}
    differ = int((success.max(1) > success.min(1)).sum())
    print(f"{len(rows)} states, {q.shape[1]} candidates, {sorted(repeats)} play-out(s) each; in {differ} of them "
          f"the candidates' outcomes differ (all fail in {int((success.max(1) == 0).sum())}, all succeed in "
          f"{int((success.min(1) == 1).sum())})")
    print("| random pick | the sampler's (candidate 0) | top by Q | oracle (best of the candidates) | oracle gap "
          "| concordance of Q (pairs) |")
    print("|---|---|---|---|---|---|")
    print(f"| {success.mean():.1%} | {success[:, 0].mean():.1%} | {top.mean():.1%} | {success.max(1).mean():.1%} | "
          f"{gap:.1f} points [{low[0]:.1f}, {high[0]:.1f}] | {agree:.3f} [{low[1]:.3f}, {high[1]:.3f}] ({pairs}) |")


def compare(args) -> None:
    records = {e["seed"]: e for p in args.runs for e in json.loads(Path(p).read_text())}
    ours = {seed: e["success"] for seed, e in records.items()}
    seeds = sorted(ours)

    def interval(k: int, n: int | None = None) -> str:
        n = len(seeds) if n is None else n
        low, high = wilson_interval(k, n)
        return f"{k} of {n} [{low:.0%}, {high:.0%}]"

    replan = np.mean([e["s_per_replan"] for e in records.values()])
    print(f"| run | seeds | success [95% CI] | value's pick alone / run alone | sign test p |")
    print(f"|---|---|---|---|---|")
    print(f"| best of {args.candidates} by the learned value ({replan:.2f} s per replan) | {seeds[0]}-{seeds[-1]} | "
          f"{interval(sum(ours.values()))} | | |")
    for item in args.against:
        name, _, paths = item.partition("=")
        theirs = {}
        for path in paths.split(","):  # an evaluate.py run csv, or rank's json files (comma-separated)
            if path.endswith(".json"):
                theirs.update({int(e["seed"]): bool(e["success"]) for e in json.loads(Path(path).read_text())})
            else:
                theirs.update({int(r["seed"]): r["success_any"] == "True" for r in csv.DictReader(open(path))})
        missing = [s for s in seeds if s not in theirs]
        if missing and not args.common_seeds:
            raise ValueError(f"{paths} lacks seeds {missing[:5]}...: pair runs of the same seeds (or --common-seeds)")
        paired = [s for s in seeds if s in theirs]
        a = sum(ours[s] and not theirs[s] for s in paired)
        b = sum(theirs[s] and not ours[s] for s in paired)
        mine = f" (this run: {sum(ours[s] for s in paired)})" if missing else ""
        print(f"| {name} | {paired[0]}-{paired[-1]} | {interval(sum(theirs[s] for s in paired), len(paired))}{mine} | {a} / {b} | "
              f"{sign_test(a, b):.3f} |")


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    steps = parser.add_subparsers(dest="step", required=True)
    for name in ("collect", "rank"):
        step = steps.add_parser(name)
        step.add_argument("--task", required=True, help="a file of recipes/config/task/")
        step.add_argument("--set", nargs="*", default=[], help="evaluate.py overrides, key=value")
        step.add_argument("--seed", type=int, required=True)
        step.add_argument("--episodes", type=int, required=True)
        step.add_argument("--out", required=True)
    steps.choices["rank"].add_argument("--value", required=True)
    steps.choices["collect"].add_argument("--value", default=None,
                                          help="play best-of-N ranked by this value instead of the plain sampler")
    for name in ("collect", "rank"):
        steps.choices[name].add_argument("--candidates", type=int, default=8)
    step = steps.add_parser("playouts")
    step.add_argument("--task", required=True, help="a file of recipes/config/task/")
    step.add_argument("--set", nargs="*", default=[], help="evaluate.py overrides, key=value")
    step.add_argument("--value", required=True)
    step.add_argument("--seed", type=int, required=True)
    step.add_argument("--episodes", type=int, required=True)
    step.add_argument("--candidates", type=int, default=8)
    step.add_argument("--repeats", type=int, default=1, help="play-outs per candidate")
    step.add_argument("--spread", type=int, default=3, help="the decision is replan number seed %% spread")
    step.add_argument("--out", required=True, help="a JSON-lines file (appended; a rerun resumes)")
    step = steps.add_parser("concordance")
    step.add_argument("playouts", nargs="+", help="playouts' JSON-lines files")
    step = steps.add_parser("train")
    step.add_argument("rows", nargs="+")
    step.add_argument("--out", required=True)
    step.add_argument("--epochs", type=int, default=60)
    step.add_argument("--fit-seed", type=int, default=0)
    step = steps.add_parser("compare")
    step.add_argument("runs", nargs="+", help="rank's json files")
    step.add_argument("--against", nargs="+", default=[],
                      help="NAME=an evaluate.py run csv, or NAME=rank's json files, comma-separated")
    step.add_argument("--common-seeds", action="store_true", help="pair the seeds both runs played, not all of ours")
    step.add_argument("--candidates", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(1)
    steps_ = {"collect": collect, "train": train, "rank": rank, "compare": compare, "playouts": playouts,
              "concordance": concordance}
    steps_[args.step](args)


if __name__ == "__main__":
    main()
