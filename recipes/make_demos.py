"""Generate stage-labelled motion-planner demonstrations for a ManiSkill task.

    python recipes/make_demos.py env_id=StackCube-v1 num_episodes=50 num_procs=2
    python recipes/make_demos.py env_id=StackCube-v1 num_episodes=100 control_mode=pd_ee_delta_pos

Rerunning the same command after an interruption continues with the first unfinished shard.
"""
from __future__ import annotations

import logging

import hydra
from hydra.utils import to_absolute_path
from omegaconf import DictConfig
from tqdm import tqdm

from forge_tree.data.trajectories import read_trajectories
from forge_tree.envs.demos import DemoConfig, generate_demos
from forge_tree.envs.summary import dataset_summary

log = logging.getLogger(__name__)


@hydra.main(version_base=None, config_path="config", config_name="make_demos")
def main(cfg: DictConfig) -> None:
    out_dir = to_absolute_path(cfg.out_dir)
    config = DemoConfig(
        env_id=cfg.env_id,
        out_dir=out_dir,
        num_episodes=int(cfg.num_episodes),
        start_seed=int(cfg.start_seed),
        episodes_per_shard=int(cfg.episodes_per_shard),
        num_procs=int(cfg.num_procs),
        max_attempts=cfg.max_attempts,
        control_mode=str(cfg.control_mode),
    )
    bar = tqdm(total=config.num_episodes, desc=f"demos {cfg.env_id}", unit="ep")

    def progress(successes: int, attempts: int) -> None:
        bar.n = min(successes, config.num_episodes)
        bar.set_postfix(attempts=attempts, success_rate=f"{successes / max(attempts, 1):.0%}")
        bar.refresh()

    stats = generate_demos(config, progress=progress)
    bar.close()
    log.info("%s: %d successful episodes in %d attempts -> %s", cfg.env_id, stats["episodes"], stats["attempts"], out_dir)
    print(dataset_summary(read_trajectories(out_dir)))


if __name__ == "__main__":
    main()
