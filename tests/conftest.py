import os
import warnings

import pytest
import torch
from tensordict import TensorDict

from disc_modules.keys import TASK_MASK_KEY, TASK_TOKENS_KEY

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
# Tiny models: one thread is faster than two fighting over the cores with other work.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(autouse=True)
def _one_thread():
    """Every test starts at one thread, whatever the test before it left: closing a
    TorchRL batched env (``SerialEnv`` or ``ParallelEnv``) sets this process's count to
    ``min(initial, current + workers)``, and the small training tests ran many times
    slower at two threads beside other work on two cores."""
    yield
    if torch.get_num_threads() != 1:
        warnings.warn(f"this test left torch at {torch.get_num_threads()} threads", stacklevel=1)
        torch.set_num_threads(1)


def task_batch(batch: int = 3, length: int = 6, dim: int = 16, valid=None) -> TensorDict:
    """Random task tokens with a mask (``valid[i]`` real tokens in row i)."""
    mask = torch.ones(batch, length, dtype=torch.bool)
    if valid is not None:
        for i, v in enumerate(valid):
            mask[i, v:] = False
    return TensorDict(
        {TASK_TOKENS_KEY: torch.randn(batch, length, dim), TASK_MASK_KEY: mask}, batch_size=[batch]
    )


@pytest.fixture(scope="session")
def text_encoder():
    from disc_modules.language import FrozenTextEncoder

    return FrozenTextEncoder.from_config()
