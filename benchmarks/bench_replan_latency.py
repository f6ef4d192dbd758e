"""Replan latency of ForgeTreePolicy on a real StackCube scene: ms per replan, where the time goes, and the
ratio against the head's own batched calls.

Each replan is one ``policy(td)`` call right after ``policy.reset()`` (every env plans a fresh window),
on the scene of one ``ManiSkillEnv("StackCube-v1").reset()`` (no episode runs), with StackCube's
evaluation settings (``recipes/config/task/stack_cube.yaml``: the task's scorer, its ranker with the
arm's lag and a 10 mm ``on_top`` tolerance, 15 normalized refinement steps on guided plans, the
commit-through-release and hold rules). Two heads of the shipped sizes:

- ``transformer``: ``checkpoints/StackCube-v1/dp_full_sequence.pt`` (a transformer over 64 tokens,
  ``n_exec = 32``);
- ``unet``: an untrained ``UNetHead(context_dim=96, horizon=16)`` (Diffusion Policy's CNN shape over
  16 tokens, a history of 2 observations, ``n_exec = 8``): speed does not depend on the weights;
- ``ee``: ``checkpoints/StackCube-v1/ee100/df_random_all.pt`` (a UNet over 16 ``pd_ee_delta_pos``
  tokens, per-token levels) with the settings its evaluations use (``docs/results.md``): 8 tokens
  executed, all 32 levels of the grid, no execution rules, and for MCTD a grid of segment edits from
  the frontier (:data:`EE_META_ACTIONS`, 8 children per expansion). Its plans are TCP displacements:
  every score first turns them into joint targets by inverse kinematics (``ik`` column).

Rows: the Diffusion Policy (``diffusion_policy``), best-of-N and random-of-N at the N that matches
MCTD's plan evaluations (``best_of_n``, ``random_of_n``, where the library has them), and MCTD at
each budget; with ``--planners ... mctd_no_scene_graph``, also MCTD without the scene graph (no guidance,
prior or fast reward from it; ranked by ``--value`` where given, as ``evaluate.py
variants=[mctd_no_scene_graph] ranking.value=...`` builds it). Columns: the median wall time of the replanning call (with ``--envs E``, one call that
plans ``E`` envs; ``per env`` divides it by ``E``) and its breakdown, each the median over repeats
of the time spent, exclusive of what the other columns count:

- ``network``: the head's forward calls inside the replan;
- ``ik``: the ee head's plans turned into joint targets (``EEDisplacements.joint_targets``);
- ``scoring``: forward kinematics and the scene graph (the scorer's return, potential and terms, the
  prior's and fast reward's TCP positions), forward passes only;
- ``value``: the learned plan value's forward passes (with ``--value``: ``Q(context, plan)`` ranks instead of
  the scene-graph return);
- ``guidance bwd``: ``torch.autograd.grad`` (the backward of guidance and refinement);
- ``tree``: MCTD's bookkeeping (selection, backup, expansion records, candidates, the result);
- ``sampler``: the DDIM arithmetic, masks and grids of ``PartialDenoise`` around the network;
- ``other``: the rest (encoder, scene-graph construction, plan windows, rules, the policy's loop).

``floor``: the head alone, timed separately (median of ``--floor-repeats``) on the same batch
shapes as every call the replan made; ``ratio = wall / floor``. ``NFE`` counts the batched network
calls of one replan (the policy's ``planner_nfe``), ``plan NFE`` the plans they evaluated per env (a
call on B plans counts B): the compute best-of-N is matched on.

On a shared machine the times drift with its load: compare rows of one run, and run a "before"
against an older checkout in the same session (``PYTHONPATH=<checkout> python <this file>``: the
script reads only the public names; rows the older library lacks are left out).

Measured 2026-12-18 on the 2 shared cores (a training run on both), one env, StackCube's settings,
MCTD b16 (65 plan evaluations, the same at every budget: the whole-window grid's 8 root children are
all terminal): transformer 1067 ms (ratio 7.1) before the per-grasp attach rollout and the
hand-composed kinematics (commits 5948d7f, 6ef462b), 407 ms (2.7) after; UNet 433 ms (3.4) -> 341 ms
(2.6). What remains above the floor is the scene graph: 23 potential-and-gradient evaluations per
replan (8 guided denoising steps, 15 refinement steps) of about 7 ms each, most of it the fixed
cost of a few hundred small tensor operations per evaluation, whatever the batch.

Measured 2026-12-25 on the 2 cores with nothing else running, the ``ee`` head (``--heads ee --planners
diffusion_policy best_of_n mctd --budgets 1 16 --repeats 5 --floor-repeats 3``), before and after
``EEDisplacements.joint_targets`` solved all tokens at once with the implicit derivative (89939ba; the
"before" a checkout of cb5813c on ``PYTHONPATH``, in the same session): MCTD b1 1288 -> 416 ms per replan
(``ik`` 404 -> 113, ``guidance bwd`` 626 -> 98), b16 1525 -> 427 ms (``ik`` 494 -> 113, ``guidance bwd``
725 -> 101, ratio 16.0 -> 8.8); the Diffusion Policy 100 and 118 ms. Both budgets make 9 network calls:
the 8 children of the root are visited, and the simulations after them return to the whole-window
children, which are terminal.

Measured 2026-12-25 on the 2 cores with nothing else running, ranked by StackCube's plan value (``--heads ee
--planners diffusion_policy best_of_n mctd mctd_no_scene_graph --budgets 1 4 16 64 --repeats 5 --floor-repeats 3
--value checkpoints/StackCube-v1/ee100/plan_value.pt --grid whole``): MCTD without the scene graph 40-42 ms per
replan at every budget (ratio 1.27-1.36; with ``--envs 4`` 20-23 ms per env, ratio 1.42-1.53), with it 232-242 ms
(ratio 7.1-7.4; ``ik`` 70-73, ``scoring`` 60-63, ``guidance bwd`` 47-50), the Diffusion Policy 73 ms (1.24). The
value's own forward is 0.1-0.2 ms (docs/results.md).

    OMP_NUM_THREADS=1 python benchmarks/bench_replan_latency.py [--heads transformer unet ee]
        [--budgets 1 4 16 64] [--planners ...] [--repeats 5] [--envs 1] [--refine-steps 15] [--threads 1]
        [--value PLAN_VALUE] [--grid segments|whole]
"""
from __future__ import annotations

import argparse
import functools
import inspect
import statistics
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable

import torch

from forge_tree.modules.diffusion.encoders import StateEncoder
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.unet import UNetHead
from forge_tree.modules.planning import mctd as mctd_module
from forge_tree.modules.planning import partial_denoise as pd_module
from forge_tree.modules.planning.plan_value import PlanValue
from forge_tree.modules.planning import search_tree as tree_module
from forge_tree.modules.policy import ForgeTreePolicy
from forge_tree.modules.policy.planners import PLANNERS
from forge_tree.modules.policy.rules import CommitThroughRelease, HoldWhenSatisfied
from forge_tree.modules.robot.action_spaces import EEDisplacements
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.scene.scorer import PlanScorer

CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "StackCube-v1" / "dp_full_sequence.pt"
ENV_ID = "StackCube-v1"
EE_CHECKPOINT = CHECKPOINT.parent / "ee100" / "df_random_all.pt"
EE_META_ACTIONS = {
    "lengths": [8, 16], "strides": [4], "guidance": [0.0, 1.0], "temperatures": [1.0, 0.5], "start_window": 0,
}
"""MCTD's grid on the ee head: segments of 8 or 16 tokens from the frontier, guided or not, at two temperatures."""
COLUMNS = ("network", "ik", "scoring", "value", "guidance bwd", "tree", "sampler", "other")


class Breakdown:
    """Exclusive wall time per category of the functions it wraps (a nested call's time is its own)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.batches: list[torch.Size] = []
        self._stack: list[list[float]] = []
        self.active = False

    def reset(self) -> None:
        self.seconds.clear()
        self.batches = []

    def _timed(self, category: str, call: Callable[[], Any]) -> Any:
        if not self.active:
            return call()
        self._stack.append([0.0])
        start = time.perf_counter()
        try:
            return call()
        finally:
            elapsed = time.perf_counter() - start
            inner = self._stack.pop()[0]
            self.seconds[category] += elapsed - inner
            if self._stack:
                self._stack[-1][0] += elapsed

    def wrap(self, fn: Callable, category: str) -> Callable:
        """``fn`` timed; a generator function (a planning coroutine) is timed while it runs, not while it waits."""
        if inspect.isgeneratorfunction(fn):
            @functools.wraps(fn)
            def timed_generator(*args, **kwargs):
                generator = fn(*args, **kwargs)
                answer = None
                while True:
                    try:
                        request = self._timed(category, lambda: generator.send(answer))
                    except StopIteration as stop:
                        return stop.value
                    answer = yield request

            return timed_generator

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            return self._timed(category, lambda: fn(*args, **kwargs))

        return timed

    def patch(self, owner: Any, name: str, category: str) -> None:
        if hasattr(owner, name):
            setattr(owner, name, self.wrap(getattr(owner, name), category))


def instrument(breakdown: Breakdown) -> None:
    """Wraps the library's functions by category (class attributes: every instance is timed)."""
    for name in ("plan_return", "potential", "score_terms", "relation_progress", "straight_line_collision"):
        breakdown.patch(PlanScorer, name, "scoring")
    for name in ("tcp_position", "arm_geometry", "link_capsules", "tcp_pose"):
        breakdown.patch(PandaKinematics, name, "scoring")
    breakdown.patch(EEDisplacements, "joint_targets", "ik")
    breakdown.patch(PlanValue, "forward", "value")
    torch.autograd.grad = breakdown.wrap(torch.autograd.grad, "guidance bwd")
    for name in ("select", "update", "expand", "add_children", "child", "puct"):
        breakdown.patch(tree_module.SearchNode, name, "tree")
    for name in ("_simulate", "_children", "_expand", "_widen", "_candidates", "_best_child", "_result",
                 "_principal_variation", "_action_scores", "_returns", "_trace", "plan", "plan_steps"):
        breakdown.patch(mctd_module.MCTDPlanner, name, "tree")
    for name in ("forward", "guidance_eps", "refine", "denoise_batch", "predict_batch"):
        breakdown.patch(pd_module.PartialDenoise, name, "sampler")


class TimedHead(torch.nn.Module):
    """The head with its forward timed as ``network`` and its batch shapes recorded (for the floor)."""

    def __init__(self, head: torch.nn.Module, breakdown: Breakdown) -> None:
        super().__init__()
        self.head, self.config, self.breakdown = head, head.config, breakdown
        self._forward = breakdown.wrap(head.__call__, "network")

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        if self.breakdown.active:
            self.breakdown.batches.append(x_t.shape)
        return self._forward(x_t, t, context)


def floor_seconds(head: torch.nn.Module, shapes: list[torch.Size], context_dim: int, repeats: int) -> float:
    """The head alone on every batch shape of a replan, each the median of ``repeats`` timed calls."""
    per_shape = {}
    with torch.no_grad():
        for shape in set(shapes):
            x = torch.randn(shape)
            t = torch.full(shape[:2], 500)
            c = torch.randn(shape[0], context_dim)
            head(x, t, c)
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                head(x, t, c)
                times.append(time.perf_counter() - start)
            per_shape[shape] = statistics.median(times)
    return sum(per_shape[s] for s in shapes)


def stack_cube_input(history: int, envs: int):
    """One env's reset (observation, scene, instruction), repeated for ``envs`` envs."""
    from forge_tree.envs.maniskill import ManiSkillEnv

    env = ManiSkillEnv(ENV_ID)
    env.set_seed(0)
    td = env.reset()
    env.close()
    td = td.select("observation", "scene", "instruction").expand(envs).clone()
    if history > 1:
        td.set("observation", td["observation"].unsqueeze(1).expand(envs, history, -1).clone())
    return td


def build_policy(
    head_kind: str, planner: str, budget: int | None, breakdown: Breakdown, *, candidates: int | None,
    refine_steps: int, value: Path | None = None, grid: str = "segments",
):
    from forge_tree.envs.scenes import scene_graph_for
    from forge_tree.training.checkpoint import load_diffusion_head
    from forge_tree.training.plan_value import load_plan_value

    adapter = scene_graph_for(ENV_ID)
    scorer = adapter.scorer()
    ranker = scorer.replace(tolerances={"on_top_horizontal_tolerance": 0.01}, dynamics={"tracking_gain": 0.4})
    rules = [CommitThroughRelease(), HoldWhenSatisfied(tolerances=scorer.tolerances)]
    sampling, search, control_mode = {"refine_steps": refine_steps}, {}, "pd_joint_pos"
    if head_kind in ("transformer", "ee"):
        head, ckpt = load_diffusion_head(CHECKPOINT if head_kind == "transformer" else EE_CHECKPOINT)
        norm = ckpt["normalization"]
        action_normalizer = Normalizer.from_state_dict(norm["action"])
        observation_normalizer = Normalizer.from_state_dict(norm["observation"])
        history, n_exec = int(ckpt.get("encoder", {}).get("history", 1)), 32
        frame = ckpt.get("action_frame", "absolute")
        observation_dim = norm["observation"]["mean"].numel()
        encoder = ckpt.get("encoder", {})
        if head_kind == "ee":
            n_exec, rules, control_mode = 8, [], ckpt["control_mode"]
            sampling["stride"] = 1
            if planner in ("mctd", "mctd_no_scene_graph") and grid == "segments":  # else the whole-window grid of policy.search
                search["meta_actions"] = EE_META_ACTIONS
    else:
        torch.manual_seed(0)
        head = UNetHead(context_dim=96, horizon=16).eval()
        action_normalizer = Normalizer(torch.tensor([0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.8, 0.0]), torch.full((8,), 0.3))
        observation_normalizer, history, n_exec, frame, observation_dim = None, 2, 8, "relative", 48
        encoder = {"history": history}
    scene_free = planner == "mctd_no_scene_graph"  # MCTD without guidance, prior or fast reward from the scene graph
    planner = "mctd" if scene_free else planner
    scored = planner in ("mctd", "best_of_n") and not scene_free  # random_of_n reads no scene (its rules do)
    if not scored:
        scorer = ranker = None
    if value is not None and planner in ("mctd", "best_of_n"):  # the learned value ranks
        ranker = load_plan_value(
            value, env_id=ENV_ID, context_dim=head.config.context_dim, horizon=head.config.horizon,
            action_dim=head.config.action_dim,
        )
        scorer = scorer if planner == "mctd" else None  # best-of-N ranked by a value reads no scene graph at all
    if budget is not None:
        search["num_simulations"] = budget
    if candidates is not None:
        search["candidates"] = candidates
    policy = ForgeTreePolicy(
        TimedHead(head, breakdown), StateEncoder.from_config(encoder, observation_dim=observation_dim), action_normalizer,
        planner=planner, scene_builder=adapter if scorer is not None or rules else None, scorer=scorer, ranker=ranker,
        rules=rules, execution={"n_exec": n_exec}, sampling=sampling, search=search,
        observation_normalizer=observation_normalizer, action_frame=frame, control_mode=control_mode, seed=0,
        episode_resets="manual",
    )
    return policy, head, history


def measure(policy: ForgeTreePolicy, head: torch.nn.Module, td, breakdown: Breakdown, repeats: int,
            floor_repeats: int) -> dict[str, float]:
    envs = td.batch_size.numel()
    walls, parts, nfe, rows, shapes = [], defaultdict(list), 0, 0, []
    for i in range(repeats + 1):
        policy.reset()
        breakdown.reset()
        breakdown.active = True
        start = time.perf_counter()
        out = policy(td.clone())
        wall = time.perf_counter() - start
        breakdown.active = False
        if i == 0:
            continue  # warm-up
        walls.append(wall)
        for column in COLUMNS[:-1]:
            parts[column].append(breakdown.seconds.get(column, 0.0))
        parts["other"].append(wall - sum(breakdown.seconds.values()))
        nfe = int(out["planner_nfe"].max())
        shapes = list(breakdown.batches)
        rows = sum(s[0] for s in shapes) // envs
    floor = floor_seconds(head, shapes, policy.context_dim, floor_repeats)
    wall = statistics.median(walls)
    return {
        "wall": wall, "per env": wall / envs, "floor": floor, "ratio": wall / floor, "nfe": nfe, "rows": rows,
        **{c: statistics.median(parts[c]) for c in COLUMNS},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--heads", nargs="+", default=["transformer", "unet"], choices=["transformer", "unet", "ee"])
    parser.add_argument("--budgets", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--planners", nargs="+", default=None,
                        help="default: every one the library has; also mctd_no_scene_graph (the ablation variant)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--floor-repeats", type=int, default=5)
    parser.add_argument("--envs", type=int, default=1, help="envs planned by one policy call")
    parser.add_argument("--candidates", type=int, default=None, help="best-of-N's N (default: MCTD's plan NFE)")
    parser.add_argument("--refine-steps", type=int, default=15, help="StackCube's setting: 15")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--value", type=Path, default=None,
                        help="a PlanValue fitted for StackCube (e.g. checkpoints/StackCube-v1/ee100/plan_value.pt): "
                             "the ranker of best-of-N and MCTD instead of the scene-graph return")
    parser.add_argument("--grid", choices=["segments", "whole"], default="segments",
                        help="the ee head's MCTD grid: segment edits from the frontier (EE_META_ACTIONS) or "
                             "policy.search's whole windows (8 children of stride 4)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    breakdown = Breakdown()
    instrument(breakdown)
    planners = args.planners or [p for p in ("diffusion_policy", "best_of_n", "random_of_n", "mctd") if p in PLANNERS]
    inputs: dict[int, Any] = {}
    for head_kind in args.heads:
        rows = []
        for planner in planners:
            budgets = args.budgets if planner.startswith("mctd") else [None]
            for budget in budgets:
                policy, head, history = build_policy(
                    head_kind, planner, budget, breakdown, candidates=args.candidates, refine_steps=args.refine_steps,
                    value=args.value, grid=args.grid,
                )
                if history not in inputs:
                    inputs[history] = stack_cube_input(history, args.envs)
                result = measure(policy, head, inputs[history], breakdown, args.repeats, args.floor_repeats)
                label = planner if budget is None else f"{planner} b{budget}"
                if planner in ("best_of_n", "random_of_n"):
                    label += f" N={policy.replanner.candidates}"
                rows.append((label, result))
        ranked_by = f"the plan value {args.value}" if args.value is not None else "the scene-graph return"
        grid = f", MCTD grid: {args.grid}" if head_kind == "ee" else ""
        print(f"\n{head_kind} head, {ENV_ID} scene, {args.envs} env(s) per call, refine_steps={args.refine_steps}, "
              f"threads={args.threads}, ranked by {ranked_by}{grid}, median of {args.repeats} replans "
              f"(ms per replanning call)\n")
        print("| planner | NFE | plan NFE | wall | per env | " + " | ".join(COLUMNS) + " | floor | ratio |")
        print("|---|---:|---:|---:|---:|" + "---:|" * len(COLUMNS) + "---:|---:|")
        for label, r in rows:
            cells = " | ".join(f"{r[c] * 1e3:.1f}" for c in COLUMNS)
            print(f"| {label} | {r['nfe']} | {r['rows']} | {r['wall'] * 1e3:.1f} | {r['per env'] * 1e3:.1f} "
                  f"| {cells} | {r['floor'] * 1e3:.1f} | {r['ratio']:.2f} |")


if __name__ == "__main__":
    main()
