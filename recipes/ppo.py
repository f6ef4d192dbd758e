"""PPO on a ManiSkill task with the scene graph's reward or ManiSkill's own (TorchRL: Collector, GAE, ClipPPOLoss).

    python recipes/ppo.py env_id=PickCube-v1 reward=shaped
    python recipes/ppo.py env_id=PickCube-v1 reward=dense frames=400000
    python recipes/ppo.py reward=sparse resume=true   # continue from the newest checkpoint in out_dir

Every batch logs, at its frame count, the success rate and the return of the episodes that ended in
it (``logs/<exp>/scalars/train/*.csv``), the scale of the learning curves of
``benchmarks/ppo_learning_curve.py``. A checkpoint (actor, critic, optimizer, frames) is written
atomically every ``checkpoint_every`` batches and at the end; ``resume=true`` continues the frame
count from the newest one (the collector starts from fresh episodes).
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import generate_exp_name, get_logger
from tqdm import tqdm

from forge_tree.training.checkpoint import checkpoint_path, latest_checkpoint, load_checkpoint, save_checkpoint
from forge_tree.envs.rl_env import make_rl_env

log = logging.getLogger(__name__)


def make_agent(observation_dim: int, action_spec, hidden: list[int]) -> tuple[ProbabilisticActor, ValueOperator]:
    """A TanhNormal actor within the action bounds and a state-value critic, both MLPs of ``hidden``."""
    action_dim = action_spec.shape[-1]
    body = nn.Sequential(
        MLP(in_features=observation_dim, out_features=2 * action_dim, num_cells=list(hidden), activation_class=nn.Tanh),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(body, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low[0], "high": action_spec.space.high[0]},
        return_log_prob=True,
    )
    critic = ValueOperator(
        MLP(in_features=observation_dim, out_features=1, num_cells=list(hidden), activation_class=nn.Tanh),
        in_keys=["observation"],
    )
    return actor, critic


def episode_stats(batch) -> dict[str, float]:
    """Success rate and mean return of the episodes that ended in ``batch`` (NaN-free: absent when none)."""
    done = batch["next", "done"].reshape(-1)
    if not bool(done.any()):
        return {}
    success = batch["next", "success"].reshape(-1)[done].float()
    returns = batch["next", "episode_reward"].reshape(-1)[done]
    return {"success_rate": float(success.mean()), "episode_return": float(returns.mean()), "episodes": float(done.sum())}


def train(cfg: DictConfig) -> dict[str, float]:
    torch.manual_seed(int(cfg.seed))
    torch.set_num_threads(int(cfg.num_threads))
    out_dir = Path(cfg.out_dir)
    ckpt_dir = out_dir / "checkpoints"
    env = make_rl_env(
        str(cfg.env_id), reward=str(cfg.reward), control_mode=str(cfg.control_mode),
        max_episode_steps=cfg.max_episode_steps, num_workers=int(cfg.num_workers),
    )
    env.set_seed(int(cfg.seed))
    observation_dim = env.observation_spec["observation"].shape[-1]
    actor, critic = make_agent(observation_dim, env.action_spec, list(cfg.hidden))
    with torch.no_grad():
        probe = env.fake_tensordict()
        actor(probe), critic(probe)
    advantage = GAE(gamma=float(cfg.gamma), lmbda=float(cfg.gae_lambda), value_network=critic, average_gae=True)
    loss_module = ClipPPOLoss(
        actor, critic, clip_epsilon=float(cfg.clip_epsilon), entropy_coeff=float(cfg.entropy_coef),
        critic_coeff=float(cfg.critic_coef), normalize_advantage=True,
    )
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=float(cfg.lr), eps=1e-5)
    frames = 0
    exp_name = None
    if cfg.resume and (found := latest_checkpoint(ckpt_dir)) is not None:
        state = load_checkpoint(found)
        actor.load_state_dict(state["actor"]), critic.load_state_dict(state["critic"])
        optimizer.load_state_dict(state["optimizer"])
        frames, exp_name = int(state["frames"]), state.get("exp_name")
        log.info("resumed %s at %d frames", found, frames)
    exp_name = exp_name or generate_exp_name("ppo", f"{cfg.env_id}_{cfg.reward}")
    logger = None
    if cfg.logger.backend:
        kwargs = {"wandb_kwargs": {"project": cfg.logger.project}} if cfg.logger.backend == "wandb" else {}
        logger = get_logger(
            str(cfg.logger.backend), logger_name=str(out_dir / "logs"), experiment_name=exp_name, **kwargs
        )
    remaining = int(cfg.frames) - frames
    if remaining <= 0:
        log.info("%s already holds %d frames", ckpt_dir, frames)
        env.close()
        return {"frames": float(frames)}
    per_batch = int(cfg.frames_per_batch)
    collector = Collector(
        env, actor, frames_per_batch=per_batch, total_frames=remaining, split_trajs=False,
        auto_register_policy_transforms=False,  # the MLP actor keeps no state between steps
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(per_batch), sampler=SamplerWithoutReplacement(), batch_size=int(cfg.minibatch_size)
    )

    def checkpoint() -> None:
        save_checkpoint(checkpoint_path(ckpt_dir, frames), {
            "frames": frames, "actor": actor.state_dict(), "critic": critic.state_dict(),
            "optimizer": optimizer.state_dict(), "exp_name": exp_name,
            "config": OmegaConf.to_container(cfg, resolve=True),
        })

    bar = tqdm(total=int(cfg.frames), initial=frames, unit="frames", disable=not cfg.progress)
    last: dict[str, float] = {}
    saved = frames
    start = time.perf_counter()
    for batch_index, batch in enumerate(collector):
        frames += batch.numel()
        with torch.no_grad():
            advantage(batch)
        buffer.empty()
        buffer.extend(batch.reshape(-1))
        for _ in range(int(cfg.epochs)):
            for minibatch in buffer:
                losses = loss_module(minibatch)
                total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                optimizer.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss_module.parameters(), float(cfg.max_grad_norm))
                optimizer.step()
        collector.update_policy_weights_()
        stats = {"reward": float(batch["next", "reward"].mean()), **episode_stats(batch)}
        stats["frames_per_s"] = frames / max(time.perf_counter() - start, 1e-9)
        last.update(stats)
        if logger is not None:
            for key, value in stats.items():
                logger.log_scalar(f"train/{key}", value, step=frames)
        bar.update(batch.numel())
        bar.set_postfix(success=f"{last.get('success_rate', float('nan')):.2f}", reward=f"{stats['reward']:.3f}")
        if (batch_index + 1) % int(cfg.checkpoint_every) == 0:
            checkpoint()
            saved = frames
    bar.close()
    if saved != frames:
        checkpoint()
    collector.shutdown()
    return {"frames": float(frames), **last}


@hydra.main(config_path="config", config_name="ppo", version_base=None)
def main(cfg: DictConfig) -> None:
    result = train(cfg)
    log.info("done: %s", {k: round(v, 4) for k, v in result.items()})


if __name__ == "__main__":
    main()
