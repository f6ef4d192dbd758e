"""Train the FORGE-Tree diffusion head with Diffusion Forcing.

    python recipes/df_train.py preset=quick
    python recipes/df_train.py task=synthetic model=tiny train.steps=200
    python recipes/df_train.py preset=quick resume=true
    torchrun --nproc_per_node=2 recipes/df_train.py preset=quick

Every step's batch, levels and noise are drawn from generators seeded by ``(seed, step, rank)``, so
``resume=true`` continues from the newest checkpoint in ``${out_dir}/checkpoints`` with the loss
curve an uninterrupted run would have had.
"""

from __future__ import annotations

import gc
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import hydra
import torch
import torch.distributed as dist
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch.nn.parallel import DistributedDataParallel
from torchrl.record.loggers import Logger, generate_exp_name, get_logger
from tqdm import tqdm

from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.loss import DiffusionForcingLoss
from forge_tree.modules.diffusion.heads import build_head, head_config
from forge_tree.envs.state_entries import state_features
from forge_tree.modules.diffusion.encoders import ContextEncoderModule, StateEncoder
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.training.checkpoint import (
    capture_rng_state,
    check_config_match,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    make_ema,
    restore_rng_state,
    save_checkpoint,
)
from forge_tree.training.optim import make_optimizer, make_scheduler
from forge_tree.training.synthetic import synthetic_windows
from forge_tree.training.train_step import SeededBatches, TrainStep, step_seed

log = logging.getLogger(__name__)

_LOSS_STREAM, _GLOBAL_STREAM = 1, 2


@dataclass
class TrainingData:
    """What the training loop needs from a dataset."""

    sample: Callable[[int], TensorDictBase]
    num_windows: int
    observation_dim: int
    action_normalizer: Normalizer
    observation_normalizer: Normalizer
    action_frame: str = "absolute"
    observation_history: int = 1
    control_mode: str = "pd_joint_pos"
    action_dim: int = 8


def make_training_data(
    task: DictConfig, *, horizon: int, batch_size: int, kinematics: PandaKinematics
) -> TrainingData:
    """Windows of length ``horizon`` for ``task``; demonstrations are served by a TorchRL replay buffer.

    ``sample(n)`` draws from torch's global generator, which :class:`SeededBatches` seeds per step.
    """
    if task.kind == "synthetic":
        windows, action_norm, obs_norm = synthetic_windows(
            int(task.num_episodes),
            horizon,
            episode_length=task.episode_length,
            spread=float(task.spread),
            kinematics=kinematics,
        )
        return TrainingData(
            sample=lambda n: windows[torch.randint(windows.shape[0], (n,))],
            num_windows=windows.shape[0],
            observation_dim=windows["observation"].shape[-1],
            action_normalizer=action_norm,
            observation_normalizer=obs_norm,
        )
    if task.kind == "demos":
        path = to_absolute_path(task.demo_dir)
        if not Path(path).exists():
            raise FileNotFoundError(
                f"no demonstrations at {path}; run recipes/make_demos.py first."
            )
        dataset = _demo_windows(
            task,
            path,
            horizon=horizon,
            max_episodes=task.get("max_episodes"),
            observation_history=int(task.get("observation_history", 1)),
            label_missing=bool(task.label_missing),
            min_valid=task.min_valid,
            stride=int(task.stride),
            action_frame=str(task.get("action_frame", "absolute")),
            padding=str(task.get("padding", "masked")),
        )
        wanted = task.get("control_mode")
        if wanted is not None and wanted != dataset.control_mode:
            raise ValueError(
                f"task.control_mode={wanted} but task.demo_dir={path} holds {dataset.control_mode} demonstrations: "
                f"make them with recipes/make_demos.py env_id={task.name} control_mode={wanted}, or set "
                f"task.control_mode={dataset.control_mode}"
            )
        buffer = dataset.replay_buffer(batch_size=batch_size)
        return TrainingData(
            sample=lambda n: buffer.sample(n),
            num_windows=len(dataset),
            observation_dim=dataset.observation_dim,
            action_normalizer=dataset.action_normalizer,
            observation_normalizer=dataset.observation_normalizer,
            action_frame=dataset.action_frame,
            observation_history=dataset.observation_history,
            control_mode=dataset.control_mode,
            action_dim=int(dataset.windows["action"].shape[-1]),
        )
    raise ValueError(f"unknown task kind {task.kind!r} (expected 'synthetic' or 'demos').")


def _observation_features(task: DictConfig) -> tuple[int, ...] | None:
    """The indices of ``task.observation_features`` (a feature set's name or state entries), or None for all."""
    return state_features(str(task.name), task.get("observation_features"))


def _demo_windows(task: DictConfig, path: str, **kwargs: Any) -> Any:
    """The demos' windows; demonstrations of another task than ``task.name`` are refused."""
    from forge_tree.data.trajectories import TaskMismatchError
    from forge_tree.data.windows import WindowDataset

    name = task.get("name")
    try:
        return WindowDataset.from_path(path, env_id=name, **kwargs)
    except TaskMismatchError as err:
        message = (
            f"task.name is {name} but task.demo_dir={path} holds {err.found} demonstrations "
            f"({err.path.name}): point task.demo_dir at {name} demonstrations, or train with a task config "
            f"whose name is {err.found}"
        )
        raise TaskMismatchError(err.path, err.found, err.expected, message=message) from None


@dataclass
class _Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_cfg: str) -> tuple[_Dist, torch.device]:
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if device_cfg == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device=cuda but CUDA is not available here; use device=cpu or auto.")
    use_cuda = device_cfg == "cuda" or (device_cfg == "auto" and torch.cuda.is_available())
    if world_size == 1:
        return _Dist(), torch.device("cuda" if use_cuda else "cpu")
    info = _Dist(int(os.environ["RANK"]), world_size, int(os.environ.get("LOCAL_RANK", "0")))
    if use_cuda:
        torch.cuda.set_device(info.local_rank)
        device = torch.device("cuda", info.local_rank)
    else:
        device = torch.device("cpu")
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return info, device


def _make_logger(cfg: DictConfig, out_dir: Path, exp_name: str | None) -> Logger | None:
    backend = cfg.logger.backend
    if not backend:
        return None
    exp_name = exp_name or generate_exp_name("df_train", str(cfg.task.name))
    kwargs: dict[str, Any] = {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = {
            "project": cfg.logger.project,
            "config": OmegaConf.to_container(cfg, resolve=True),
        }
    return get_logger(
        backend, logger_name=str(out_dir / "logs"), experiment_name=exp_name, **kwargs
    )


def _trim_csv_logs(out_dir: Path, exp_name: str, step: int) -> None:
    """Drops CSV rows logged after ``step`` by a run that died before its next checkpoint."""
    scalars = out_dir / "logs" / exp_name / "scalars"
    for path in scalars.rglob("*.csv"):
        rows = path.read_text().splitlines()
        kept = [r for r in rows if r and int(r.split(",", 1)[0]) <= step]
        if len(kept) != len(rows):
            path.write_text("".join(r + "\n" for r in kept))


def _prune_checkpoints(directory: Path, keep: int) -> None:
    found = sorted(directory.glob("step_*.pt"))
    for old in found[: max(len(found) - keep, 0)]:
        old.unlink()


def _make_loss(
    lcfg: DictConfig,
    head: torch.nn.Module,
    data: TrainingData,
    kinematics: PandaKinematics,
    encoder: ContextEncoderModule,
    device: torch.device,
) -> DiffusionForcingLoss:
    geometric = lcfg.timestep_mode != "full_sequence" and (float(lcfg.eot_coef) or float(lcfg.stage_coef))
    if geometric and data.control_mode != "pd_joint_pos":
        raise ValueError(
            f"the eot and stage terms place joint targets by forward kinematics; these demos are "
            f"{data.control_mode} actions: train them with loss.eot_coef=0 loss.stage_coef=0"
        )
    return DiffusionForcingLoss(
        head,
        action_normalizer=data.action_normalizer,
        kinematics=kinematics,
        timestep_mode=lcfg.timestep_mode,
        stage_levels=tuple(lcfg.stage_levels),
        mixed_low_prob=float(lcfg.mixed_low_prob),
        noisy_future=bool(lcfg.get("noisy_future", False)),
        smooth_gripper=bool(lcfg.get("smooth_gripper", True)),
        noise_coef=float(lcfg.noise_coef),
        eot_coef=float(lcfg.eot_coef),
        stage_coef=float(lcfg.stage_coef),
        traj_coef=float(lcfg.traj_coef),
        smooth_coef=float(lcfg.smooth_coef),
        clip_x0=lcfg.clip_x0,
        context_encoder=encoder,
        generator=torch.Generator(device=device),
        relative_actions=data.action_frame == "relative",
    ).to(device)


def _warn_on_changed_settings(saved: dict[str, Any], cfg: DictConfig) -> None:
    current = OmegaConf.to_container(cfg, resolve=True)
    for group in ("task", "loss", "train"):
        try:
            check_config_match(saved.get(group, {}), current.get(group, {}), what=group)
        except ValueError as err:
            log.warning("%s; the resumed run will not replay the original one", err)


def train(cfg: DictConfig) -> dict[str, float]:
    """Runs (or resumes) training; returns the last logged metrics."""
    info, device = _init_distributed(str(cfg.device))
    if cfg.train.num_threads:
        torch.set_num_threads(int(cfg.train.num_threads))
    seed = int(cfg.seed)
    torch.manual_seed(seed)
    out_dir = Path(to_absolute_path(cfg.out_dir))
    ckpt_dir = out_dir / "checkpoints"
    steps = int(cfg.train.steps)
    if int(cfg.train.batch_size) % info.world_size:
        raise ValueError(
            f"train.batch_size={cfg.train.batch_size} is not divisible by the {info.world_size} processes."
        )
    batch_size = int(cfg.train.batch_size) // info.world_size

    kinematics = PandaKinematics()
    data = make_training_data(
        cfg.task, horizon=int(cfg.model.horizon), batch_size=batch_size, kinematics=kinematics
    )
    state_encoder = StateEncoder(
        data.observation_dim, history=data.observation_history, features=_observation_features(cfg.task)
    )
    encoder = ContextEncoderModule(state_encoder)
    model_cfg = OmegaConf.to_container(cfg.model, resolve=True)
    if int(model_cfg.get("action_dim", data.action_dim)) != data.action_dim:
        raise ValueError(
            f"model.action_dim={model_cfg['action_dim']} but the demos at {cfg.task.get('demo_dir')} have "
            f"{data.action_dim}-D {data.control_mode} actions; drop model.action_dim (it follows the demos)"
        )
    head = build_head({**model_cfg, "context_dim": encoder.context_dim, "action_dim": data.action_dim})
    loss_module = _make_loss(cfg.loss, head, data, kinematics, encoder, device)
    ema = make_ema(head, decay=float(cfg.train.ema_decay))
    optimizer = make_optimizer(
        head,
        lr=float(cfg.train.lr),
        betas=tuple(cfg.train.betas),
        weight_decay=float(cfg.train.weight_decay),
    )
    scheduler = make_scheduler(
        optimizer,
        warmup_steps=int(cfg.train.warmup_steps),
        total_steps=steps,
        min_ratio=float(cfg.train.min_lr_ratio),
    )

    start, exp_name, trained_s = 0, None, 0.0
    if cfg.resume:
        path = latest_checkpoint(ckpt_dir)
        if path is None:
            log.warning("resume=true but no checkpoint in %s: starting from scratch", ckpt_dir)
        else:
            ckpt = load_checkpoint(path, map_location=device)
            check_config_match(ckpt["model_config"], head_config(head))
            _warn_on_changed_settings(ckpt["config"], cfg)
            head.load_state_dict(ckpt["model"])
            ema.load_state_dict(ckpt["ema"])
            optimizer.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
            restore_rng_state(ckpt["rng"])
            start = int(ckpt["step"])
            trained_s = float(ckpt.get("train_seconds", 0.0))
            exp_name = ckpt["logger"].get("exp_name")
            log.info("resumed from %s at step %d", path, start)

    forward_module = loss_module
    if info.world_size > 1:
        forward_module = DistributedDataParallel(
            loss_module,
            device_ids=[device.index] if device.type == "cuda" else None,
            broadcast_buffers=False,
        )
    step_fn = TrainStep(
        loss_module,
        optimizer,
        model=head,
        forward_module=forward_module,
        scheduler=scheduler,
        ema=ema,
        grad_clip=cfg.train.grad_clip,
        autocast_dtype=torch.bfloat16 if cfg.train.bf16 else None,
    )
    batches = SeededBatches(data.sample, batch_size, seed=seed, rank=info.rank, device=device)

    logger = None
    if info.is_main:
        logger = _make_logger(cfg, out_dir, exp_name)
        if logger is not None and cfg.logger.backend == "csv" and start > 0:
            _trim_csv_logs(out_dir, logger.exp_name, start)
        log.info(
            "%d windows, head with %d parameters, %d steps of %d x %d windows on %s",
            data.num_windows,
            sum(p.numel() for p in head.parameters()),
            steps,
            batch_size,
            info.world_size,
            device,
        )

    def checkpoint(step: int, seconds: float) -> None:
        if not info.is_main:
            return
        save_checkpoint(
            checkpoint_path(ckpt_dir, step),
            {
                "step": step,
                "train_seconds": seconds,
                "model": head.state_dict(),
                "model_config": head_config(head),
                "ema": ema.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "rng": capture_rng_state(),
                "action_frame": data.action_frame,
                "control_mode": data.control_mode,
                "normalization": {
                    "action": data.action_normalizer.state_dict(),
                    "observation": data.observation_normalizer.state_dict(),
                },
                "encoder": state_encoder.config,
                "config": OmegaConf.to_container(cfg, resolve=True),
                "logger": {
                    "backend": str(cfg.logger.backend),
                    "exp_name": None if logger is None else logger.exp_name,
                },
                "world_size": info.world_size,
            },
        )
        _prune_checkpoints(ckpt_dir, int(cfg.train.keep_checkpoints))

    metrics: dict[str, float] = {}
    bar = tqdm(
        total=steps,
        initial=start,
        desc="df_train",
        disable=not (info.is_main and cfg.train.progress),
    )
    log_every, ckpt_every = int(cfg.train.log_every), int(cfg.train.checkpoint_every)
    budget_s = None if cfg.train.get("max_minutes") is None else 60.0 * float(cfg.train.max_minutes)
    marks_s = sorted(60.0 * float(m) for m in cfg.train.get("checkpoint_minutes") or ())
    marks_s = [m for m in marks_s if m > trained_s]
    began = time.perf_counter() - trained_s  # wall seconds of training, resumed runs included
    head.train()
    for step in range(start, steps):
        torch.manual_seed(step_seed(seed, step, info.rank, _GLOBAL_STREAM))
        loss_module.generator.manual_seed(step_seed(seed, step, info.rank, _LOSS_STREAM))
        out = step_fn(batches(step))
        done = step + 1
        bar.update(1)
        if done % log_every == 0 or done == steps:
            names = sorted(out.keys())
            stacked = torch.stack([out[k].float() for k in names])
            if info.world_size > 1:
                dist.all_reduce(stacked)
                stacked = stacked / info.world_size
            metrics = dict(zip(names, stacked.tolist()))
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(f"train/{name}", value, step=done)
            bar.set_postfix(
                {k.removeprefix("loss_"): f"{v:.3g}" for k, v in metrics.items() if k != "lr"}
            )
        elapsed = time.perf_counter() - began
        if info.world_size > 1:  # every rank stops at the same step
            elapsed_t = torch.tensor([elapsed], device=device)
            dist.all_reduce(elapsed_t, op=dist.ReduceOp.MAX)
            elapsed = float(elapsed_t)
        out_of_time = budget_s is not None and elapsed >= budget_s
        at_mark = bool(marks_s) and elapsed >= marks_s[0]
        while marks_s and elapsed >= marks_s[0]:
            marks_s.pop(0)
        if done % ckpt_every == 0 or done == steps or out_of_time or at_mark:
            checkpoint(done, elapsed)
            if info.world_size > 1:
                dist.barrier()
        if out_of_time:
            log.info("stopped at step %d: the %.1f min budget is spent", done, budget_s / 60)
            break
    bar.close()
    if info.world_size > 1:
        # Free DDP (its reducer holds the process group) while the group is alive: left to train's
        # return, after destroy_process_group, one rank hung at exit in about 1 of 15 two-process runs.
        del step_fn, forward_module
        gc.collect()
        dist.destroy_process_group()
    return metrics


@hydra.main(version_base=None, config_path="config", config_name="df_train")
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    main()
