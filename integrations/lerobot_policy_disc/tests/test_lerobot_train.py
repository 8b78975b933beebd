"""End to end: ``lerobot-train --policy.type=disc`` on a dataset the library exported, offline."""

import os
import re
import subprocess
import sys
from pathlib import Path

import torch
from conftest import ACTION_DIM, STATE_DIM, TINY
from tiny_dataset import TINY_TASKS, make_tiny_dataset

from lerobot_policy_disc.modeling_disc import DISCPolicy

STEPS = 200


def lerobot_train_command() -> list[str]:
    """The ``lerobot-train`` console script of this interpreter's environment."""
    script = Path(sys.executable).with_name("lerobot-train")
    return (
        [str(script)]
        if script.exists()
        else [sys.executable, "-m", "lerobot.scripts.lerobot_train"]
    )


def test_lerobot_train_learns_and_checkpoints(tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    root = make_tiny_dataset(tmp_path, STATE_DIM, ACTION_DIM)
    policy_args = [
        f"--policy.{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in TINY.items()
    ]
    command = [
        *lerobot_train_command(),
        "--policy.type=disc",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.horizon=4",
        "--policy.optimizer_lr=3e-3",
        "--policy.scheduler_warmup_steps=10",  # the default 500 is for 10,000-step runs
        *policy_args,
        # any repo id: with a local root LeRobot reads the folder and never asks the Hub
        "--dataset.repo_id=local/disc_tiny",
        f"--dataset.root={root}",
        "--batch_size=32",
        f"--steps={STEPS}",
        "--log_freq=20",
        f"--save_freq={STEPS}",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={tmp_path / 'out'}",
    ]
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "TRANSFORMERS_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "HF_LEROBOT_HOME": str(tmp_path / "lerobot_home"),
        "OMP_NUM_THREADS": "1",
    }
    run = subprocess.run(
        command, env=env, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL
    )
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-4000:]
    losses = [float(x) for x in re.findall(r"step:\S+ .*? loss:([0-9.]+)", log)]
    assert len(losses) == STEPS // 20, log[-4000:]
    print(f"lerobot-train loss: first {losses[0]:.4f}, last {losses[-1]:.4f}")
    assert losses[-1] < 0.85 * losses[0], losses

    checkpoint = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    policy = DISCPolicy.from_pretrained(checkpoint)
    assert policy.config.d_model == TINY["d_model"] and policy.config.optimizer_lr == 3e-3
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    obs = {"observation.state": torch.randn(STATE_DIM), "task": next(iter(TINY_TASKS.values()))}
    policy.reset()
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, ACTION_DIM) and torch.isfinite(action).all()
