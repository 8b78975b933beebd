"""A tiny learnable LeRobot v3 dataset, written by the library's exporter.

Two tasks; each task's action is a fixed function of the state, so a policy that
reads the instruction can fit both (and a loss curve shows it learning).
"""

from __future__ import annotations

from pathlib import Path

import torch
from disc_modules.experiments.data.lerobot_format import export_lerobot
from disc_modules.experiments.data.storage import open_store, record_task, write_task
from disc_modules.keys import (
    ACTION_KEY,
    EPISODE_KEY,
    IMAGE_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
    WRIST_IMAGE_KEY,
)
from tensordict import TensorDict

__all__ = ["TINY_TASKS", "make_tiny_dataset"]

#: Instruction of each task of the tiny dataset.
TINY_TASKS = {"drawer-open": "open the drawer", "button-press": "press the button"}


def make_tiny_dataset(
    folder: Path,
    state_dim: int,
    action_dim: int,
    episodes: int = 4,
    length: int = 20,
    cameras: bool = False,
) -> Path:
    """Write a demo store under ``folder / "store"`` and export it to ``folder / "dataset"``.

    Args:
        folder: an empty working folder.
        state_dim, action_dim: feature widths.
        episodes, length: episodes per task and steps per episode.
        cameras: also write two 16 px cameras (``observation.images.image`` and
            ``observation.images.wrist_image``, lossless video).

    Returns:
        The LeRobot dataset root (``meta/info.json`` inside).
    """
    store = folder / "store"
    manifest = open_store(store, {"demos_per_task": episodes})
    g = torch.Generator().manual_seed(0)
    for t, (task, instruction) in enumerate(TINY_TASKS.items()):
        weight = torch.randn(state_dim, action_dim, generator=g) * 0.5
        n = episodes * length
        state = torch.randn(n, state_dim, generator=g)
        fields = {
            STATE_KEY: state,
            ACTION_KEY: (state @ weight).tanh(),
            TASK_ID_KEY: torch.full((n,), t),
            EPISODE_KEY: torch.arange(episodes).repeat_interleave(length),
            STEP_KEY: torch.arange(length).repeat(episodes),
        }
        if cameras:
            for key in (IMAGE_KEY, WRIST_IMAGE_KEY):
                fields[key] = torch.randint(0, 256, (n, 16, 16, 3), generator=g, dtype=torch.uint8)
        write_task(store, task, TensorDict(fields, batch_size=[n]))
        record_task(store, manifest, task, {"instruction": instruction})
    return export_lerobot(store, folder / "dataset", fps=10)
