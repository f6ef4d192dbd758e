from __future__ import annotations

import importlib.util
import os
import re
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from forge_tree.data.episode import Episode
from forge_tree.data.trajectories import write_trajectories
from forge_tree.envs.state_entries import state_features
from forge_tree.modules.diffusion.loss import DiffusionForcingLoss
from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.diffusion.encoders import ContextEncoderModule, StateEncoder
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.training.checkpoint import ConfigMismatchError, latest_checkpoint, load_checkpoint
from forge_tree.training.optim import make_optimizer, make_scheduler
from forge_tree.training.synthetic import synthetic_windows
from forge_tree.training.train_step import SeededBatches, TrainStep, uniform_source

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "df_train.py"
CONFIG_DIR = ROOT / "recipes" / "config"
PYTHON = sys.executable
# every run here is tiny, single-threaded and on the CPU
TINY = [
    "task=synthetic",
    "task.num_episodes=8",
    "model=tiny",
    "device=cpu",
    "train.num_threads=1",
    "train.progress=false",
    "train.batch_size=8",
    "train.warmup_steps=5",
]


def _recipe():
    """recipes/df_train.py as a module (recipes/ is not a package)."""
    name = "df_train_recipe"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, RECIPE)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up here
        spec.loader.exec_module(module)
    return sys.modules[name]


def _cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose(config_name="df_train", overrides=[*TINY, *overrides])


def _run(args: list[str], timeout: float = 240) -> subprocess.CompletedProcess:
    """Run a recipe; past ``timeout`` kill its whole process group (torchrun's workers too) and fail."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    with subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          start_new_session=True) as proc:
        try:
            stdout, stderr = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            stdout, stderr = proc.communicate()
            pytest.fail(f"{' '.join(map(str, args[1:6]))} ... ran past {timeout} s (killed with its workers); "
                        f"its output ends:\n{stdout[-2000:]}\n{stderr[-2000:]}")
    return subprocess.CompletedProcess(args, proc.returncode, stdout, stderr)


def _params(path: Path) -> dict[str, torch.Tensor]:
    ckpt = load_checkpoint(path)
    flat = {f"model.{k}": v for k, v in ckpt["model"].items()}
    flat.update({f"ema.{k}": v for k, v in ckpt["ema"].items()})
    for i, state in ckpt["optimizer"]["state"].items():
        flat.update({f"opt.{i}.{k}": v for k, v in state.items()})
    return flat


def test_loss_decreases_over_200_steps():
    kin = PandaKinematics()
    windows, action_norm, _ = synthetic_windows(16, 16, kinematics=kin)
    torch.manual_seed(0)
    encoder = ContextEncoderModule(StateEncoder(windows["observation"].shape[-1]))
    head = DiffusionHead(
        context_dim=encoder.context_dim, horizon=16, width=32, depth=1, num_heads=2
    )
    loss = DiffusionForcingLoss(
        head,
        action_normalizer=action_norm,
        kinematics=kin,
        context_encoder=encoder,
        generator=torch.Generator().manual_seed(0),
    )
    optimizer = make_optimizer(head, lr=1e-3)
    step = TrainStep(
        loss, optimizer, scheduler=make_scheduler(optimizer, warmup_steps=10, total_steps=200)
    )
    batches = SeededBatches(uniform_source(windows), 16, seed=0)
    history = [step(batches(k)) for k in range(200)]
    for key in ("loss", "loss_noise", "loss_eot", "loss_stage", "loss_traj", "loss_smooth"):
        first = statistics.mean(float(h[key]) for h in history[:20])
        last = statistics.mean(float(h[key]) for h in history[-20:])
        assert last < 0.6 * first, (key, first, last)
    assert all(float(h["grad_norm"]) > 0 for h in history)


def test_smoke_run_through_hydra_overrides(tmp_path):
    out = tmp_path / "run"
    result = _run(
        [
            PYTHON,
            str(RECIPE),
            *TINY,
            "train.steps=6",
            "train.log_every=3",
            "train.checkpoint_every=3",
            "loss=mixed",
            "train.bf16=true",
            f"out_dir={out}",
            f"hydra.run.dir={tmp_path / 'h'}",
        ]
    )
    assert result.returncode == 0, result.stderr[-3000:]
    ckpt = load_checkpoint(latest_checkpoint(out / "checkpoints"))
    assert ckpt["step"] == 6 and ckpt["config"]["loss"]["timestep_mode"] == "mixed"
    assert ckpt["model_config"]["width"] == 32
    assert set(ckpt["normalization"]) == {"action", "observation"}
    assert {"torch", "numpy", "python"} <= set(ckpt["rng"])
    (csv,) = (out / "logs").glob("*/scalars/train/loss_noise.csv")
    rows = [line.split(",") for line in csv.read_text().splitlines()]
    assert [int(r[0]) for r in rows] == [3, 6] and all(np.isfinite(float(r[1])) for r in rows)


def test_a_time_budget_stops_training_with_a_checkpoint_of_its_seconds(tmp_path):
    out = tmp_path / "run"
    result = _run([PYTHON, str(RECIPE), *TINY, "train.steps=100000", "train.max_minutes=0.05",
                   "train.checkpoint_every=100000", "train.checkpoint_minutes=[0.01]", "train.keep_checkpoints=5",
                   "logger=none", f"out_dir={out}", f"hydra.run.dir={tmp_path / 'h'}"])
    assert result.returncode == 0, result.stderr[-3000:]
    found = sorted((out / "checkpoints").glob("step_*.pt"))
    assert len(found) == 2  # the 0.6 s mark and the 3 s budget
    mark, last = (load_checkpoint(f) for f in found)
    assert 0.6 <= mark["train_seconds"] < last["train_seconds"] and 3.0 <= last["train_seconds"] < 60
    assert mark["step"] < last["step"] < 100000


def test_a_unet_head_with_an_observation_history_trains_and_records_both(tmp_path):
    out = tmp_path / "run"
    _short_demos(tmp_path / "demos", length=20)
    tiny = [o for o in TINY if not o.startswith("task")]
    result = _run([PYTHON, str(RECIPE), *tiny, "task=stack_cube", f"task.demo_dir={tmp_path / 'demos'}",
                   "task.observation_history=2", "task.min_valid=4", "model=unet", "model.widths=[8,16]",
                   "model.horizon=8", "model.time_dim=8", "loss=full_sequence", "train.steps=2", "logger=none",
                   f"out_dir={out}", f"hydra.run.dir={tmp_path / 'h'}"])
    assert result.returncode == 0, result.stderr[-3000:]
    from forge_tree.training.checkpoint import load_diffusion_head

    head, ckpt = load_diffusion_head(latest_checkpoint(out / "checkpoints"))
    assert type(head).__name__ == "UNetHead" and ckpt["model_config"]["kind"] == "unet"
    assert ckpt["encoder"]["history"] == 2 and head.config.context_dim == 2 * ckpt["encoder"]["observation_dim"]


def test_kill_and_resume_matches_an_uninterrupted_run(tmp_path):
    common = [
        *TINY,
        "train.steps=80",
        "train.checkpoint_every=10",
        "train.log_every=5",
        "train.keep_checkpoints=100",
    ]
    # uninterrupted, in this process
    full = tmp_path / "full"
    _recipe().train(_cfg(*common, f"out_dir={full}"))

    # killed with SIGKILL after its second checkpoint, then resumed
    part = tmp_path / "part"
    args = [PYTHON, str(RECIPE), *common, f"out_dir={part}", f"hydra.run.dir={tmp_path / 'h'}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        args, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    target = part / "checkpoints" / "step_000000020.pt"
    deadline = time.monotonic() + 120
    while not target.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert latest_checkpoint(part / "checkpoints").name < "step_000000080.pt", "killed too late"
    result = _run(args + ["resume=true"])
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resumed from" in result.stderr + result.stdout

    a = _params(full / "checkpoints" / "step_000000080.pt")
    b = _params(part / "checkpoints" / "step_000000080.pt")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    # the logged curve is the same, with no duplicated steps from the killed run
    (csv_a,) = (full / "logs").glob("*/scalars/train/loss.csv")
    (csv_b,) = (part / "logs").glob("*/scalars/train/loss.csv")
    assert csv_a.read_text() == csv_b.read_text()
    assert len(csv_a.read_text().splitlines()) == 16


def test_resume_into_a_different_model_names_the_fields(tmp_path):
    recipe = _recipe()
    recipe.train(_cfg("train.steps=2", f"out_dir={tmp_path}"))
    with pytest.raises(ConfigMismatchError, match=r"width \(checkpoint 32, requested 64\)") as err:
        recipe.train(
            _cfg(
                "train.steps=4",
                "model.width=64",
                "model.num_heads=4",
                f"out_dir={tmp_path}",
                "resume=true",
            )
        )
    assert "num_heads (checkpoint 2, requested 4)" in str(err.value)
    assert "depth" not in str(err.value)


def test_non_finite_batch_stops_training_naming_the_key(tmp_path, monkeypatch):
    recipe = _recipe()
    original = recipe.synthetic_windows

    def poisoned(*args, **kwargs):
        windows, a, o = original(*args, **kwargs)
        windows["final_goal"][:] = float("nan")
        return windows, a, o

    monkeypatch.setattr(recipe, "synthetic_windows", poisoned)
    with pytest.raises(ValueError, match="'final_goal'"):
        recipe.train(_cfg("train.steps=2", f"out_dir={tmp_path}"))


def _short_demos(path: Path, length: int, control_mode: str = "pd_joint_pos", observation_dim: int = 9) -> None:
    rng = np.random.default_rng(0)
    episodes = [
        Episode(
            actions=rng.normal(size=(length, 8 if control_mode == "pd_joint_pos" else 4)).astype(np.float32),
            observations=rng.normal(size=(length + 1, observation_dim)).astype(np.float32),
            success=np.zeros(length, dtype=bool),
            stage_id=np.zeros(length, dtype=np.int64),
            env_id="StackCube-v1",
            control_mode=control_mode,
            episode_id=i,
        )
        for i in range(2)
    ]
    write_trajectories(path / "demos.h5", episodes, env_id="StackCube-v1")


def test_dataset_too_short_for_the_horizon_explains_the_minimum(tmp_path):
    recipe = _recipe()
    _short_demos(tmp_path, length=3)
    task = OmegaConf.create(
        {
            "kind": "demos",
            "demo_dir": str(tmp_path),
            "label_missing": False,
            "min_valid": None,
            "stride": 1,
        }
    )
    with pytest.raises(ValueError, match=r"L=64.*3 steps.*at least min_valid=16"):
        recipe.make_training_data(task, horizon=64, batch_size=4, kinematics=PandaKinematics())
    synthetic = OmegaConf.create(
        {"kind": "synthetic", "num_episodes": 2, "episode_length": 10, "spread": 0.3}
    )
    with pytest.raises(ValueError, match=r"episode_length \(10\) must be >= horizon \(16\)"):
        recipe.make_training_data(synthetic, horizon=16, batch_size=4, kinematics=PandaKinematics())


def test_demo_directory_feeds_the_loop(tmp_path):
    recipe = _recipe()
    _short_demos(tmp_path, length=20)
    task = OmegaConf.create(
        {
            "kind": "demos",
            "demo_dir": str(tmp_path),
            "label_missing": False,
            "min_valid": None,
            "stride": 1,
        }
    )
    data = recipe.make_training_data(task, horizon=16, batch_size=4, kinematics=PandaKinematics())
    batches = SeededBatches(data.sample, 4, seed=0)
    first, again, other = batches(3), batches(3), batches(4)
    assert first["action"].shape == (4, 16, 8) and data.observation_dim == 9
    assert torch.equal(first["action"], again["action"]) and not torch.equal(
        first["action"], other["action"]
    )


def test_the_task_padding_reaches_the_windows(tmp_path):
    recipe = _recipe()
    _short_demos(tmp_path, length=20)
    task = {"kind": "demos", "demo_dir": str(tmp_path), "label_missing": False, "min_valid": None, "stride": 1}
    held = recipe.make_training_data(OmegaConf.create({**task, "padding": "hold"}), horizon=16, batch_size=64,
                                     kinematics=PandaKinematics())
    masked = recipe.make_training_data(OmegaConf.create(task), horizon=16, batch_size=64, kinematics=PandaKinematics())
    assert held.sample(64)["valid"].all() and not masked.sample(64)["valid"].all()


def _ee_cfg(tmp_path, *overrides: str):
    tiny = [o for o in TINY if not o.startswith("task")]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose(config_name="df_train", overrides=[
            *tiny, "task=stack_cube", f"task.demo_dir={tmp_path / 'demos'}", "task.min_valid=4",
            "task.action_frame=absolute", "model=unet", "model.widths=[8,16]", "model.horizon=8", "model.time_dim=8",
            "loss=full_sequence", "train.steps=2", "logger=none", f"out_dir={tmp_path / 'run'}", *overrides,
        ])


def test_ee_displacement_demos_train_a_head_of_their_action_size_and_record_the_control_mode(tmp_path):
    from forge_tree.training.checkpoint import load_diffusion_head

    recipe = _recipe()
    _short_demos(tmp_path / "demos", length=20, control_mode="pd_ee_delta_pos")
    recipe.train(_ee_cfg(tmp_path, "task.control_mode=pd_ee_delta_pos"))
    head, ckpt = load_diffusion_head(latest_checkpoint(tmp_path / "run" / "checkpoints"))
    assert head.config.action_dim == 4 and ckpt["control_mode"] == "pd_ee_delta_pos"
    assert ckpt["normalization"]["action"]["mean"].numel() == 4


def test_observation_features_by_name_reach_the_head_and_the_evaluated_policy(tmp_path):
    from forge_tree.envs.state_entries import state_features
    from forge_tree.evaluation.factory import make_policy
    from forge_tree.training.checkpoint import export_inference_checkpoint, load_diffusion_head

    recipe = _recipe()
    _short_demos(tmp_path / "demos", length=20, control_mode="pd_ee_delta_pos", observation_dim=48)
    recipe.train(_ee_cfg(tmp_path, "task.control_mode=pd_ee_delta_pos", "task.observation_history=2",
                         'task.observation_features=["qpos[7:9]",tcp_to_cubeA_pos]'))
    head, ckpt = load_diffusion_head(latest_checkpoint(tmp_path / "run" / "checkpoints"))
    assert ckpt["encoder"]["features"] == [7, 8, 39, 40, 41] and head.config.context_dim == 10
    export_inference_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"), tmp_path / "head.pt")
    policy = make_policy("diffusion_policy", tmp_path / "head.pt", env_id="StackCube-v1", observation_dim=48,
                         execution={"horizon": 8, "n_exec": 4})
    obs = torch.randn(3, 2, 48)
    assert torch.equal(policy.encoder(obs), obs[..., [7, 8, 39, 40, 41]].flatten(1))
    _short_demos(tmp_path / "set" / "demos", length=20, control_mode="pd_ee_delta_pos", observation_dim=48)
    recipe.train(_ee_cfg(tmp_path / "set", "task.control_mode=pd_ee_delta_pos",
                         "task.observation_features=placement_invariant"))
    _, ckpt = load_diffusion_head(latest_checkpoint(tmp_path / "set" / "run" / "checkpoints"))
    assert tuple(ckpt["encoder"]["features"]) == state_features("StackCube-v1", "placement_invariant")
    with pytest.raises(ValueError, match="unknown state feature 'cubeC_pose' for StackCube-v1"):
        recipe.train(_ee_cfg(tmp_path, "task.control_mode=pd_ee_delta_pos", "task.observation_features=[cubeC_pose]"))


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["task.control_mode=pd_joint_pos"], "task.control_mode=pd_joint_pos but task.demo_dir=.* holds pd_ee_delta_pos "
         "demonstrations: make them with recipes/make_demos.py env_id=StackCube-v1 control_mode=pd_joint_pos"),
        (["task.control_mode=pd_ee_delta_pos", "+model.action_dim=8"], "model.action_dim=8 but the demos .* have 4-D "
         "pd_ee_delta_pos actions"),
        (["task.control_mode=pd_ee_delta_pos", "loss=stage"], "these demos are pd_ee_delta_pos actions: train them "
         "with loss.eot_coef=0 loss.stage_coef=0"),
        (["task.control_mode=pd_ee_delta_pos", "task.action_frame=relative"], "action_frame='relative' offsets joint "
         "targets"),
    ],
)
def test_ee_displacement_demos_refuse_what_does_not_fit_them(tmp_path, overrides, message):
    recipe = _recipe()
    _short_demos(tmp_path / "demos", length=20, control_mode="pd_ee_delta_pos")
    with pytest.raises(ValueError, match=message):
        recipe.train(_ee_cfg(tmp_path, *overrides))


def test_ddp_two_processes_with_torchrun(tmp_path):
    out = tmp_path / "ddp"
    result = _run(
        [
            PYTHON,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node=2",
            str(RECIPE),
            *TINY,
            "train.steps=4",
            "train.log_every=2",
            f"out_dir={out}",
            f"hydra.run.dir={tmp_path / 'h'}",
        ]
    )
    assert result.returncode == 0, result.stderr[-3000:]
    ckpt = load_checkpoint(latest_checkpoint(out / "checkpoints"))
    assert ckpt["step"] == 4 and ckpt["world_size"] == 2
    assert len(list((out / "checkpoints").glob("step_*.pt"))) == 1


def test_demos_of_another_task_are_refused_naming_both_and_the_directory(tmp_path):
    from forge_tree.data.trajectories import TaskMismatchError

    recipe = _recipe()
    _short_demos(tmp_path, length=20)  # StackCube-v1 demos
    task = OmegaConf.create(
        {"name": "PickCube-v1", "kind": "demos", "demo_dir": str(tmp_path), "label_missing": False,
         "min_valid": None, "stride": 1}
    )
    expected = f"task.name is PickCube-v1 but task.demo_dir={tmp_path} holds StackCube-v1 demonstrations (demos.h5)"
    with pytest.raises(TaskMismatchError, match=re.escape(expected)):
        recipe.make_training_data(task, horizon=16, batch_size=4, kinematics=PandaKinematics())
    task.name = "StackCube-v1"
    assert recipe.make_training_data(task, horizon=16, batch_size=4, kinematics=PandaKinematics()).num_windows > 0


def test_the_stack_cube_ee_preset_is_the_recipe_of_the_results():
    """``preset=stack_cube_ee``: ManiSkill's action space and windows, the half-width UNet, the 15
    placement-invariant features; the command line still has the last word."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose(config_name="df_train", overrides=["preset=stack_cube_ee"])
        whole = compose(config_name="df_train", overrides=["preset=stack_cube_ee", "task.observation_features=null"])
        forcing = compose(config_name="df_train", overrides=["preset=stack_cube_ee", "loss=random_all"])
    assert cfg.task.name == "StackCube-v1" and cfg.task.control_mode == "pd_ee_delta_pos"
    assert (cfg.task.observation_history, cfg.task.action_frame, cfg.task.padding) == (2, "absolute", "hold")
    assert cfg.task.max_episodes == 100
    assert cfg.model.kind == "unet" and list(cfg.model.widths) == [32, 64, 128] and cfg.model.horizon == 16
    assert cfg.loss.timestep_mode == "full_sequence"
    assert (cfg.train.batch_size, cfg.train.lr, cfg.train.max_minutes) == (256, 1e-4, 60)
    assert len(state_features("StackCube-v1", cfg.task.observation_features)) == 15
    assert whole.task.observation_features is None and whole.task.control_mode == "pd_ee_delta_pos"
    # a Diffusion Forcing head of the same recipe: per-token levels, the noise term alone
    assert forcing.loss.timestep_mode == "random_all" and forcing.model.kind == "unet"
    assert (forcing.loss.eot_coef, forcing.loss.stage_coef, forcing.loss.traj_coef, forcing.loss.smooth_coef) == (0, 0, 0, 0)


def test_the_pick_cube_ee_preset_is_the_stack_cube_recipe_on_pick_cube():
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        pick = compose(config_name="df_train", overrides=["preset=pick_cube_ee"])
        stack = compose(config_name="df_train", overrides=["preset=stack_cube_ee"])
    assert pick.task.name == "PickCube-v1" and pick.task.demo_dir == "data/demos/PickCube-v1-ee-100"
    same = ("control_mode", "observation_history", "action_frame", "padding", "max_episodes", "observation_features")
    assert [pick.task[k] for k in same] == [stack.task[k] for k in same]
    assert pick.model == stack.model and pick.loss == stack.loss and pick.train == stack.train


def test_the_stack_pyramid_ee_preset_is_the_stack_cube_recipe_on_200_turning_demonstrations():
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        pyramid = compose(config_name="df_train", overrides=["preset=stack_pyramid_ee"])
        stack = compose(config_name="df_train", overrides=["preset=stack_cube_ee"])
    assert pyramid.task.name == "StackPyramid-v1" and pyramid.task.demo_dir == "data/demos/StackPyramid-v1-ee-pose-200"
    assert pyramid.task.max_episodes == 200 and pyramid.task.observation_features == "placement_invariant"
    assert pyramid.task.control_mode == "pd_ee_delta_pose"
    same = ("observation_history", "action_frame", "padding")
    assert [pyramid.task[k] for k in same] == [stack.task[k] for k in same]
    assert pyramid.model == stack.model and pyramid.loss == stack.loss and pyramid.train == stack.train


def test_the_peg_insertion_side_ee_preset_is_the_stack_cube_recipe_on_the_whole_state():
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        peg = compose(config_name="df_train", overrides=["preset=peg_insertion_side_ee"])
        stack = compose(config_name="df_train", overrides=["preset=stack_cube_ee"])
    assert peg.task.name == "PegInsertionSide-v1" and peg.task.demo_dir == "data/demos/PegInsertionSide-v1-ee-pose-200"
    assert peg.task.max_episodes == 200 and peg.task.observation_features is None
    assert peg.task.control_mode == "pd_ee_delta_pose"
    same = ("observation_history", "action_frame", "padding")
    assert [peg.task[k] for k in same] == [stack.task[k] for k in same]
    assert peg.model == stack.model and peg.loss == stack.loss and peg.train == stack.train
