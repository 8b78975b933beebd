"""CUDA-only checks (``-m cuda``): skipped on a machine without a GPU.

``benchmarks/gpu_check.sh`` runs ``pytest -m cuda`` first. These cover what only a GPU
exercises: the same policy on both devices, the trainer's bf16 autocast step, and the
target executors on CUDA kernels.
"""

import warnings

import pytest
import torch
from tensordict import TensorDict

from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
)
from disc_modules.presets import build_disc_policy, libero_obs_config, metaworld_obs_config

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
]

TASKS = ["open the drawer", "push the puck", "close the window"]


def batch(n: int, obs_cfg, action_dim: int, image_size: int = 32) -> TensorDict:
    data = {
        INSTRUCTION_KEY: [TASKS[i % len(TASKS)] for i in range(n)],
        STATE_KEY: torch.randn(n, obs_cfg.state_dim),
        ACTION_CHUNK_KEY: torch.rand(n, 8, action_dim) * 2 - 1,
        ACTION_IS_PAD_KEY: torch.zeros(n, 8, dtype=torch.bool),
    }
    for key in obs_cfg.image_keys:
        data[key] = torch.randint(0, 255, (n, image_size, image_size, 3), dtype=torch.uint8)
    return TensorDict(data, batch_size=[n])


def test_the_same_policy_acts_alike_on_cpu_and_cuda(text_encoder):
    policy = build_disc_policy("cpu", text_encoder, metaworld_obs_config(), action_dim=4).eval()
    td = batch(6, metaworld_obs_config(), 4)
    with torch.no_grad():
        on_cpu = policy(td.clone())[ACTION_CHUNK_KEY]
        on_cuda = policy.to("cuda")(td.to("cuda"))[ACTION_CHUNK_KEY].cpu()
    torch.testing.assert_close(on_cuda, on_cpu, atol=1e-3, rtol=1e-3)


@pytest.mark.parametrize("name", ["disc", "film", "octo", "dp"])
def test_a_bf16_autocast_training_step_on_cuda_pixels(text_encoder, name, tmp_path):
    """The trainer's step (bf16 autocast on CUDA) on two cameras: finite loss, weights move."""
    from disc_modules.experiments.train.trainer import BCTrainer, TrainConfig
    from disc_modules.policies import build_policy

    obs_cfg = libero_obs_config()
    widths = {"disc": 16, "film": 32, "octo": 32, "dp": 8}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random-init ResNet-18
        policy = build_policy(name, text_encoder, obs_cfg, 7, 8, "cpu", widths[name]).to("cuda")
    cfg = TrainConfig(
        steps=2, warmup_steps=0, batch_size=8, device="cuda", logger="none", progress=False
    )
    assert cfg.amp  # the trainer's default: bf16 autocast on CUDA
    trainer = BCTrainer(policy, buffer=None, instructions=TASKS, config=cfg, out_dir=tmp_path)
    before = [p.detach().clone() for p in policy.parameters() if p.requires_grad]
    policy.train()
    losses = [float(trainer.train_step(batch(8, obs_cfg, 7).to("cuda"))) for _ in range(2)]
    assert all(torch.isfinite(torch.tensor(losses)))
    after = [p.detach() for p in policy.parameters() if p.requires_grad]
    assert any(not torch.equal(a, b) for a, b in zip(after, before))
    assert all(p.dtype == torch.float32 for p in after)  # autocast, not a bf16 model


def test_target_executors_agree_on_cuda(text_encoder):
    from disc_modules.target import apply_grouped

    policy = build_disc_policy("cpu", text_encoder, metaworld_obs_config(), action_dim=4)
    spec = policy.spec
    base = spec.init_params(4).to("cuda").apply(lambda t: torch.randn_like(t) * 0.1)
    obs = torch.randn(4, 16, spec.in_features, device="cuda")
    outs, grads = [], []
    for fast in (True, False):
        params = base.apply(lambda t: t.clone().requires_grad_())
        out = apply_grouped(spec, params, obs, fast=fast)
        out.pow(2).sum().backward()
        outs.append(out.detach())
        grads.append(params.apply(lambda t: t.grad))
    torch.testing.assert_close(outs[0], outs[1], atol=1e-4, rtol=1e-4)
    for key, grad in grads[0].items(True, True):
        torch.testing.assert_close(grad, grads[1].get(key), atol=1e-4, rtol=1e-4)
