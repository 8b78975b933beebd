"""Shared fixtures: a tiny DISC config (seconds on one CPU thread), offline."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import pytest  # noqa: E402
import torch  # noqa: E402
from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402

from lerobot_policy_disc import DISCConfig  # noqa: E402

torch.set_num_threads(1)

STATE_DIM, ACTION_DIM, HORIZON = 6, 3, 4

#: The smallest sizes the library's own tests train (tests/test_train.py's TINY).
TINY = {
    "d_model": 16,
    "num_heads": 2,
    "win_layers": 1,
    "num_steps": 1,
    "win_self_attention": False,
    "target_hidden": 32,
    "target_depth": 3,
}


def tiny_config(cameras: tuple[str, ...] = (), **overrides) -> DISCConfig:
    """A tiny DISC config on the CPU: a 6-dim state, optional 16 px cameras, 3-dim actions."""
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))}
    for name in cameras:
        inputs[f"observation.images.{name}"] = PolicyFeature(FeatureType.VISUAL, (3, 16, 16))
    fields = {
        "device": "cpu",
        "horizon": HORIZON,
        "input_features": inputs,
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        **TINY,
        **overrides,
    }
    return DISCConfig(**fields)


def make_batch(
    n: int = 5, tasks: list[str] | None = None, cameras: tuple[str, ...] = (), seed: int = 0
) -> dict:
    """A LeRobot-style training batch (normalised space) with the last chunk steps padded."""
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observation.state": torch.randn(n, STATE_DIM, generator=g),
        "action": torch.randn(n, HORIZON, ACTION_DIM, generator=g),
        "action_is_pad": torch.zeros(n, HORIZON, dtype=torch.bool),
        "task": tasks or [("open the drawer", "press the button")[i % 2] for i in range(n)],
    }
    batch["action_is_pad"][0, -2:] = True
    for name in cameras:
        batch[f"observation.images.{name}"] = torch.rand(n, 3, 16, 16, generator=g)
    return batch


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
