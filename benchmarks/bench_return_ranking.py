"""Does the scene-graph return rank candidate plans the way the simulator does?

MCTD can only beat a single Diffusion Policy sample if its return prefers the plans that succeed.
This measures that directly. At the replan steps of Diffusion Policy rollouts (tuning seeds, never the
evaluation seeds) it samples ``--candidates`` whole-window plans as MCTD's whole-window children
are made (``PartialDenoise``, eta 1, from pure noise), scores them with the policy's scene-graph
return ``R``, and then plays each one out in ManiSkill from the same saved simulator state: the
plan's first ``n_exec`` tokens (through its planned release with ``--commit-to-release``, as the
policy executes it), then the Diffusion Policy (``--dp-eta``) to the end of the episode. It prints how
often the candidates succeed: on average (a random pick), the one ``R`` ranks first (what MCTD at a
budget that visits every child executes), the one it ranks last, the best one (an oracle), and the
share of states where the top-ranked candidate does at least as well as the average. A second table
says why: how far apart the candidates' executed TCP paths are, how often ``R`` orders two
candidates the way their outcomes do (0.5: no signal), and with ``--repeats 2`` how much of an
outcome the candidate decides and what picking by one simulator play-out would reach.

    .venv/bin/python benchmarks/bench_return_ranking.py PickCube-v1 --seeds 10 --candidates 8
    .venv/bin/python benchmarks/bench_return_ranking.py StackCube-v1 --seeds 10 --commit-to-release 4 --dp-eta 1
    .venv/bin/python benchmarks/bench_return_ranking.py PickCube-v1 --load rows.pt  # a saved run

``--guided`` makes every other candidate as MCTD's guided children are (guidance 1 on the policy's
potential, refined with ``--refine-steps`` / ``--refine-rate``). ``--rescore NAME:KEY=VALUE,...`` ranks
the same candidates again by the plan return ``R`` of the task's scorer with those ``PredicateOptions``
/ ``RolloutDynamics`` fields or term weights (``NAME:`` alone: the task's own), e.g.
``--rescore plain: --rescore tracking:tracking_gain=0.4 --rescore ontop:on_top_horizontal_tolerance=0.01``:
which return ranks candidates the way the simulator does, without a play-out per option:

    .venv/bin/python benchmarks/bench_return_ranking.py StackCube-v1 --seeds 10 --commit-to-release 4 --dp-eta 1 \
        --guided --refine-steps 15 --refine-rate 0.02 --save rows.pt
    .venv/bin/python benchmarks/bench_return_ranking.py StackCube-v1 --load rows.pt --rescore plain: \
        --rescore tracking:tracking_gain=0.4
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from forge_tree.envs.maniskill import ManiSkillEnv  # noqa: E402
from forge_tree.envs.scenes import scene_graph_for, task_progress  # noqa: E402
from forge_tree.envs.task_specs import get_task_spec  # noqa: E402
from forge_tree.evaluation.factory import make_policy  # noqa: E402
from forge_tree.modules.planning.meta_actions import MetaAction  # noqa: E402
from forge_tree.modules.planning.plan_window import PlanWindow, fresh_window  # noqa: E402
from forge_tree.modules.policy import CommitThroughRelease  # noqa: E402
from forge_tree.modules.scene.options import PredicateOptions, RolloutDynamics  # noqa: E402
from forge_tree.modules.scene.scorer import DEFAULT_WEIGHTS  # noqa: E402

TUNING_SEED = 50000  # evaluation seeds start at 100000, demo seeds at 0


def _step(env, td, action):
    td = td.clone()
    td.set("action", action.reshape(1, -1))
    return env.step(td).get("next")


def _play_out(env, dp, td, first_tokens, steps_left, progress):
    """Execute ``first_tokens`` (joint targets), then the Diffusion Policy; (success, best terminal error)."""
    success, best = False, np.inf
    dp.reset()
    for i in range(steps_left):
        if i < len(first_tokens):
            td = _step(env, td, first_tokens[i])
        else:
            with torch.no_grad():
                td = _step(env, td, dp(td.clone())["action"])
        success |= bool(td["success"].any())
        best = min(best, progress(td)[0]["terminal_error"])
    return success, best


def rank_states(
    env_id: str,
    checkpoint: str,
    *,
    seeds: int,
    first_seed: int = TUNING_SEED,
    candidates: int,
    n_exec: int,
    repeats: int = 1,
    commit_to_release: int | None = None,
    dp_eta: float = 0.0,
    guided: bool = False,
    refine: dict | None = None,
) -> list[dict]:
    spec = get_task_spec(env_id)
    horizon_steps = spec.max_episode_steps
    env = ManiSkillEnv(env_id, max_episode_steps=10 * horizon_steps, terminate_on_success=False)
    obs_dim = env.observation_spec["observation"].shape[-1]
    scene_fn = scene_graph_for(env_id)
    rules = [] if commit_to_release is None else [CommitThroughRelease(extra=commit_to_release)]
    common = dict(env_id=env_id, observation_dim=obs_dim, rules=rules, execution={"n_exec": n_exec}, seed=0)
    dp = make_policy("diffusion_policy", checkpoint, sampling={"eta": dp_eta}, **common)
    mctd = make_policy("mctd", checkpoint, scene_builder=scene_fn, scorer=scene_fn.scorer(),
                       sampling={"eta": 1.0, **(refine or {})}, **common)
    denoiser = mctd.replanner.planner.denoiser
    progress = task_progress(env_id)
    generator = torch.Generator().manual_seed(0)
    rows = []
    for s in range(seeds):
        env.set_seed(first_seed + s)
        td = env.reset()
        dp.reset()
        for step in range(horizon_steps):
            if step % n_exec == 0 and step + n_exec < horizon_steps:
                snapshot = env.unwrapped.get_state_dict()
                observation = td["observation"]
                # the pieces of one MCTD expansion (private helpers: this is a diagnostic)
                context = mctd._encode(observation.to(mctd.device), None)[0]
                reference = mctd._reference(observation[0])
                objectives = mctd._objectives(mctd.scene_builder(td["scene"][0], env.instruction), reference)
                window = fresh_window(mctd.horizon, mctd.action_dim, mctd.schedule.num_timesteps, generator=generator)
                actions = [MetaAction(0, mctd.horizon, 4, guidance=float(guided and k % 2))
                           for k in range(candidates)]
                with torch.no_grad():
                    out = denoiser(window.x, window.t, context, actions, generator=generator,
                                   potential_fn=objectives.potential_fn if guided else None)
                    ret = objectives.reward_fn(out.x)
                ret = (ret[0] if isinstance(ret, tuple) else ret).double().cpu().numpy()
                outcomes = []  # [candidates][repeats]: the Diffusion Policy's noise differs between repeats
                executed = []
                for k in range(candidates):
                    clean = PlanWindow(out.x[k], torch.zeros(mctd.horizon, dtype=torch.long))
                    executed.append(mctd._commit_length(clean))  # n_exec, or through the planned release
                    tokens = mctd.clip(mctd.denormalize(out.x[k, :executed[-1]], reference))
                    repeated = []
                    for _ in range(repeats):
                        env.unwrapped.set_state_dict(snapshot)
                        repeated.append(_play_out(env, dp, td, tokens, horizon_steps - step, progress))
                    outcomes.append(repeated)
                env.unwrapped.set_state_dict(snapshot)
                dp.reset()
                trials = np.array([[o[0] for o in rep] for rep in outcomes], float)  # [candidates, repeats]
                success = trials.mean(1)
                error = np.array([np.mean([o[1] for o in rep]) for rep in outcomes])
                plans = mctd.clip(mctd.denormalize(out.x, reference))
                rows.append({"seed": first_seed + s, "step": step, "ret": ret,
                             "success": success, "trials": trials, "error": error, "plans": plans.cpu(),
                             "executed": np.array(executed),
                             "scene": td["scene"][0].cpu(), "instruction": env.instruction})
            with torch.no_grad():
                td = _step(env, td, dp(td.clone())["action"])
    env.close()
    return rows


def summarize(rows: list[dict]) -> dict[str, float]:
    top = np.array([r["success"][int(np.argmax(r["ret"]))] for r in rows])
    bottom = np.array([r["success"][int(np.argmin(r["ret"]))] for r in rows])
    mean = np.array([r["success"].mean() for r in rows])
    oracle = np.array([r["success"].max() for r in rows])
    err_top = np.array([r["error"][int(np.argmax(r["ret"]))] for r in rows])
    err_mean = np.array([r["error"].mean() for r in rows])
    return {
        "states": len(rows),
        "random pick": mean.mean(),
        "top by R": top.mean(),
        "bottom by R": bottom.mean(),
        "any candidate (oracle)": oracle.mean(),
        "top >= mean": float((top >= mean).mean()),
        "best err, top (m)": err_top.mean(),
        "best err, mean (m)": err_mean.mean(),
    }


def concordance(rows: list[dict], key: str = "ret") -> float:
    """P(score of a candidate that did better > score of one that did worse), pairs within a state."""
    wins = pairs = 0.0
    for r in rows:
        success, score = r["success"], np.asarray(r[key], float)
        better = success[:, None] > success[None, :]
        wins += ((score[:, None] > score[None, :]) & better).sum() + 0.5 * ((score[:, None] == score[None, :]) & better).sum()
        pairs += better.sum()
    return wins / pairs if pairs else float("nan")


def diagnostics(rows: list[dict], env_id: str, n_exec: int) -> dict[str, float]:
    """Why the return can or cannot help: candidate spread, the return's concordance, a play-out ceiling."""
    kinematics = scene_graph_for(env_id).scorer().kinematics
    spread = []
    for r in rows:
        tcp = kinematics.tcp_position(r["plans"][:, :n_exec].double())
        spread.append(1000 * (tcp - tcp.mean(0)).norm(dim=-1).mean().item())
    stats = {"executed TCP spread (mm)": float(np.mean(spread)), "concordance of R": concordance(rows)}
    trials = [r.get("trials") for r in rows]
    if all(t is not None and t.shape[1] > 1 for t in trials):
        # how much of a play-out's outcome the candidate decides: agreement of two play-outs of the
        # same candidate against two of different candidates from the same state
        stats["agree, same candidate"] = np.mean([(t[:, 0] == t[:, 1]).mean() for t in trials])
        stats["agree, other candidate"] = np.mean([(t[:, 0] == np.roll(t[:, 1], 1)).mean() for t in trials])
        # the ceiling of a return that knew one simulator play-out: pick by the first, judge on the second
        stats["top by a play-out (held out)"] = np.mean([t[t[:, 0] == t[:, 0].max(), 1].mean() for t in trials])
    return stats


def _option_overrides(spec: str) -> tuple[str, dict, dict, dict]:
    """``NAME:KEY=VALUE,...`` into the name and its PredicateOptions, RolloutDynamics and term weight overrides."""
    name, _, body = spec.partition(":")
    fields = {"predicates": {f.name: f.type for f in dataclasses.fields(PredicateOptions)},
              "dynamics": {f.name: f.type for f in dataclasses.fields(RolloutDynamics)},
              "weights": {term: "float" for term in DEFAULT_WEIGHTS}}
    overrides = {"predicates": {}, "dynamics": {}, "weights": {}}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition("=")
        group = next((g for g, known in fields.items() if key in known), None)
        if group is None:
            raise SystemExit(f"--rescore {spec!r}: {key!r} is no PredicateOptions or RolloutDynamics field nor a term")
        kind = fields[group][key]
        overrides[group][key] = (value.lower() == "true") if kind in (bool, "bool") else float(value)
    return name or spec, overrides["predicates"], overrides["dynamics"], overrides["weights"]


def rescored(rows: list[dict], env_id: str, specs: list[str]) -> list[dict]:
    """Per ``--rescore`` spec: the concordance and the top candidate's success of its plan return."""
    adapter = scene_graph_for(env_id)
    table = []
    for spec in specs:
        name, predicates, dynamics, weights = _option_overrides(spec)
        scorer = adapter.scorer(predicates=predicates, dynamics=dynamics, weights=weights)
        key = f"R[{name}]"
        for r in rows:
            graph = adapter(r["scene"], r["instruction"])
            with torch.no_grad():
                r[key] = scorer.plan_return(graph, r["plans"].to(graph.objects["position"].dtype)).numpy()
        top = np.mean([r["success"][int(np.argmax(r[key]))] for r in rows])
        table.append({"return": name, "options": spec.partition(":")[2] or "-",
                      "concordance": concordance(rows, key), "top by it": float(top)})
    return table


def _table(rows: dict | list[dict]) -> str:
    """A markdown table of one row (a dict) or several with the same keys."""
    rows = [rows] if isinstance(rows, dict) else rows
    return "\n".join([
        "| " + " | ".join(rows[0]) + " |",
        "|" + "---|" * len(rows[0]),
        *("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in row.values()) + " |"
          for row in rows),
    ])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_id", nargs="?", default="PickCube-v1")
    parser.add_argument("--checkpoint", default=None, help="default: checkpoints/<env_id>/dp_full_sequence.pt")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--candidates", type=int, default=8)
    parser.add_argument("--n-exec", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=1, help="play-outs per candidate (>1: also report agreement)")
    parser.add_argument("--commit-to-release", type=int, default=None,
                        help="N: execute a candidate through its planned release + N (ForgeTreePolicy's option)")
    parser.add_argument("--dp-eta", type=float, default=0.0, help="DDIM eta of the Diffusion Policy play-out")
    parser.add_argument("--guided", action="store_true",
                        help="every other candidate guided (weight 1) and refined, as MCTD's guided children")
    parser.add_argument("--refine-steps", type=int, default=0)
    parser.add_argument("--refine-rate", type=float, default=0.02)
    parser.add_argument("--rescore", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                        help="also rank by the plan return with these PredicateOptions/RolloutDynamics fields or weights")
    parser.add_argument("--save", default=None, help="torch.save the per-state rows (plans, scene, outcomes) here")
    parser.add_argument("--first-seed", type=int, default=TUNING_SEED,
                        help=f"first tuning seed (default {TUNING_SEED}; evaluation seeds start at 100000)")
    parser.add_argument("--load", nargs="+", default=None,
                        help="summarize rows saved by --save (one or more files, pooled) instead of running")
    args = parser.parse_args()
    checkpoint = args.checkpoint or f"checkpoints/{args.env_id}/dp_full_sequence.pt"
    torch.set_num_threads(1)
    if args.load:
        rows = [row for path in args.load for row in torch.load(path, weights_only=False)]
    elif not Path(checkpoint).is_file():
        print(f"skipped: no checkpoint {checkpoint}")
        return
    else:
        if args.first_seed >= 100000:
            raise SystemExit(f"--first-seed {args.first_seed} is an evaluation seed; rank on tuning seeds")
        rows = rank_states(args.env_id, checkpoint, seeds=args.seeds, first_seed=args.first_seed,
                           candidates=args.candidates,
                           n_exec=args.n_exec, repeats=args.repeats,
                           commit_to_release=args.commit_to_release, dp_eta=args.dp_eta, guided=args.guided,
                           refine={"refine_steps": args.refine_steps, "refine_rate": args.refine_rate})
    if args.save:
        torch.save(rows, args.save)
    seeds = sorted({r["seed"] for r in rows})
    print(f"{args.env_id}: {len(rows[0]['success'])} whole-window candidates per replan state, tuning seeds "
          f"{seeds[0]}..{seeds[-1]}, success of the play-out (candidate, then Diffusion Policy)")
    print(_table(summarize(rows)))
    print()
    print(_table(diagnostics(rows, args.env_id, args.n_exec)))
    table = rescored(rows, args.env_id, args.rescore)
    if table:
        print()
        print(_table(table))


if __name__ == "__main__":
    main()
