"""Run evaluation episodes on Ray actors, one env and one policy per process, each episode its own seed."""
from __future__ import annotations

import logging
from collections import deque
from typing import Any, Callable, Iterable

import torch
from torchrl.envs import EnvBase

from forge_tree.evaluation.runner import EvaluationPolicy, MetricsFn, run_episode

__all__ = ["EpisodeFailed", "run_episodes_on_ray"]

logger = logging.getLogger(__name__)


class EpisodeFailed(RuntimeError):
    """An episode raised on its Ray actor, or the actor died; ``seed`` is the episode's seed."""

    def __init__(self, seed: int, cause: BaseException, *, actor_died: bool = False) -> None:
        what = (f"the Ray actor playing the episode of seed {seed} died (or its env or policy failed to build)"
                if actor_died else f"the episode of seed {seed} raised on its Ray actor")
        super().__init__(f"{what}: {cause}")
        self.seed = seed


class _EpisodeActor:
    """One process's env and policy, built once; :meth:`run` plays one episode per seed."""

    def __init__(
        self,
        make_env: Callable[[], EnvBase],
        make_policy: Callable[[], EvaluationPolicy],
        options: dict[str, Any],
        num_threads: int | None,
    ) -> None:
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self.env = make_env()
        self.policy = make_policy()
        self.options = options

    def run(self, seed: int) -> dict[str, Any]:
        return run_episode(self.env, self.policy, seed=seed, **self.options)

    def close(self) -> None:
        self.env.close()


def run_episodes_on_ray(
    make_env: Callable[[], EnvBase],
    make_policy: Callable[[], EvaluationPolicy],
    *,
    seeds: Iterable[int],
    max_steps: int,
    processes: int,
    policy_seed: int = 0,
    metrics_fn: MetricsFn | None = None,
    success_hold_steps: int = 10,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    address: str | None = None,
    num_threads: int | None = 1,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Run one episode per seed on ``processes`` Ray actors and return the records, sorted by seed.

    Each actor builds its env (``make_env()``, one sub-env) and its policy (``make_policy()``) once,
    then plays the seeds it is handed, one at a time, as :func:`~forge_tree.evaluation.runner.run_episodes`
    plays them with one worker and ``policy_seed``: the env reset with the seed, the policy reset and
    reseeded with ``seed + policy_seed``. An episode then depends on its own seed only (where the env
    rebuilds its scene at each reset, ManiSkill's ``reconfigure``), so the records equal those of
    ``run_episodes(make_env, make_policy(), num_episodes=n, seed=s, policy_seed=policy_seed, ...)``
    for ``seeds = range(s, s + n)``, whatever the number of processes, except for the timings
    (``wall_s``, ``plan_times``). Seeds go to whichever actor is idle; ``on_episode(record)`` runs in
    the calling process as each episode ends (e.g. an
    :class:`~forge_tree.evaluation.episode_log.EpisodeLog`'s ``append``, so a killed run keeps its
    finished episodes, in the order they finished).

    Ray starts here unless it runs already (``ray.init``: a local instance of ``processes`` CPUs, or
    the cluster at ``address``), and stops here if it started here. The factories, ``metrics_fn``
    and whatever they hold travel to the actors by pickling (cloudpickle): a factory that returns a
    policy built in the caller ships its weights, so a cluster's nodes need the package, not the
    checkpoint files.

    Args:
        make_env: builds one env of batch ``[1]`` (a :class:`~forge_tree.envs.ManiSkillEnv`, or a
            ``TransformedEnv`` of one), in each actor.
        make_policy: builds the policy, in each actor; it is reset between episodes (``reset()``) and
            reseeded where it has ``manual_seed``.

    Keyword Args:
        seeds: one episode per seed.
        max_steps: actions per episode at most.
        processes: Ray actors (at most one per seed), each with one env and one policy.
        policy_seed: an episode's policy generator starts from ``seed + policy_seed``. Defaults to 0.
        metrics_fn: per-step metrics, as :func:`~forge_tree.evaluation.runner.run_episodes` takes them.
        success_hold_steps: an episode ends once success has held this many steps. Defaults to 10.
        on_episode: called with each record as its episode ends, in the calling process.
        address: a running Ray cluster to join (``ray.init(address=...)``, e.g. ``"auto"``); ``None``
            starts a local instance. Ignored where Ray runs already.
        num_threads: ``torch.set_num_threads`` in each actor, which also asks Ray for as many CPUs
            per actor; ``None`` leaves torch's default (one CPU asked). Defaults to 1.
        progress: show a tqdm bar of finished episodes. Defaults to ``False``.

    Raises:
        EpisodeFailed: an episode raised on its actor, or the actor died (its env or policy failed
            to build); ``seed`` says which episode, the cause is chained.
        ImportError: Ray is not installed (``pip install 'forge-tree[distributed]'``).

    Examples:
        >>> from functools import partial
        >>> from forge_tree.envs import ManiSkillEnv
        >>> from forge_tree.evaluation import make_policy
        >>> make_env = partial(ManiSkillEnv, "StackCube-v1", terminate_on_success=False, reconfigure_on_reset=True)
        >>> policy_fn = partial(make_policy, "diffusion_policy", "checkpoints/StackCube-v1/dp_full_sequence.pt",
        ...                     env_id="StackCube-v1", observation_dim=48)
        >>> records = run_episodes_on_ray(make_env, policy_fn, seeds=range(100000, 100004), max_steps=8,
        ...                               processes=2)  # doctest: +SKIP
        >>> [r["seed"] for r in records]  # doctest: +SKIP
        [100000, 100001, 100002, 100003]
    """
    try:
        import ray
    except ImportError as err:
        raise ImportError("run_episodes_on_ray needs Ray: pip install 'forge-tree[distributed]'") from err
    seeds = [int(s) for s in seeds]
    if processes < 1:
        raise ValueError(f"processes must be >= 1, got {processes}")
    if len(set(seeds)) != len(seeds):
        raise ValueError("seeds repeat: each seed is one episode")
    if num_threads is not None and num_threads < 1:
        raise ValueError(f"num_threads must be >= 1 or None, got {num_threads}")
    if not seeds:
        return []
    cpus = num_threads or 1
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=processes * cpus if address is None else None,
                 include_dashboard=False, logging_level=logging.WARNING)
    elif address is not None:
        logger.info("Ray runs already; address=%r is not joined", address)
    available = ray.cluster_resources().get("CPU", 0)
    if available < min(processes, len(seeds)) * cpus:
        logger.warning("Ray has %g CPUs: of %d actors of %d CPU(s), some wait for others to end",
                       available, min(processes, len(seeds)), cpus)
    options = {"max_steps": max_steps, "metrics_fn": metrics_fn, "success_hold_steps": success_hold_steps,
               "policy_seed": policy_seed}
    actor_class = ray.remote(num_cpus=cpus)(_EpisodeActor)
    count = min(processes, len(seeds))
    actors = [actor_class.remote(make_env, make_policy, options, num_threads) for _ in range(count)]
    queue = deque(seeds)
    running: dict[Any, tuple[Any, int]] = {}  # ObjectRef -> (actor, seed)

    def hand_out(actor: Any) -> None:
        if queue:
            seed = queue.popleft()
            running[actor.run.remote(seed)] = (actor, seed)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(seeds), unit="ep", desc=f"{len(actors)} Ray processes")
    records = []
    try:
        for actor in actors:
            hand_out(actor)
        while running:
            [ready], _ = ray.wait(list(running), num_returns=1)
            actor, seed = running.pop(ready)
            try:
                record = ray.get(ready)
            except ray.exceptions.RayError as err:
                raise EpisodeFailed(seed, err, actor_died=isinstance(err, ray.exceptions.RayActorError)) from err
            hand_out(actor)
            records.append(record)
            if on_episode is not None:
                on_episode(record)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        _close(ray, actors, failed=len(records) < len(seeds))
        if started:
            ray.shutdown()
    return sorted(records, key=lambda r: r["seed"])


def _close(ray: Any, actors: list, *, failed: bool) -> None:
    """Closes the actors' envs (kills them where a run failed: their episodes are not waited for)."""
    if not failed:
        try:
            ray.get([actor.close.remote() for actor in actors])
        except ray.exceptions.RayError as err:
            logger.warning("closing the Ray actors' envs: %s", err)
    for actor in actors:
        ray.kill(actor)
