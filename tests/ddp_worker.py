"""Run under torchrun by tests/test_train.py::test_ddp_two_cpu_processes."""

import sys

import torch

from tests.conftest import *  # noqa: F401,F403 - env vars, threads
from tests.test_train import make_trainer

if __name__ == "__main__":
    from disc_modules.language import FrozenTextEncoder

    out = sys.argv[1]
    trainer = make_trainer(FrozenTextEncoder.from_config(), out, steps=4)
    assert trainer.distributed and trainer.model is not trainer.loss_module
    trainer.train()
    flat = torch.cat([p.detach().flatten() for p in trainer.policy.parameters()])
    torch.save(flat, f"{out}/params_rank{trainer.rank}.pt")
