"""Diffusion Policy baseline: 1-D conditional U-Net over the action chunk, FiLM conditioning, DDIM."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from disc_modules.baselines.common import EntangledPolicy, masked_mean
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY

__all__ = ["DiffusionConfig", "DiffusionPolicy", "DiffusionChunkLoss"]


@dataclass
class DiffusionConfig:
    """Attributes:
    down_dims: U-Net widths (paper: 128, 256, 512; the size knob scales them).
    time_embed_dim: diffusion-step embedding width (paper: 256).
    train_steps: diffusion steps of the noise schedule (paper: 100).
    inference_steps: DDIM steps at inference (paper: 100).
    """

    down_dims: tuple[int, ...] = (128, 256, 512)
    time_embed_dim: int = 256
    train_steps: int = 100
    inference_steps: int = 100


def _cosine_alphas_cumprod(steps: int) -> torch.Tensor:
    """Squared-cosine schedule (Nichol & Dhariwal), betas capped at 0.999."""
    t = torch.linspace(0, steps, steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, 0).float()


class _TimeEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10_000) * torch.arange(half, device=t.device) / half)
        args = t.float().unsqueeze(-1) * freqs
        return self.mlp(torch.cat([args.sin(), args.cos()], -1))


class _ResBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, FiLM from the condition, Conv1d, residual."""

    def __init__(self, cin: int, cout: int, cond: int):
        super().__init__()
        groups = 8 if cout % 8 == 0 else 1
        self.c1 = nn.Sequential(
            nn.Conv1d(cin, cout, 3, padding=1), nn.GroupNorm(groups, cout), nn.Mish()
        )
        self.c2 = nn.Sequential(
            nn.Conv1d(cout, cout, 3, padding=1), nn.GroupNorm(groups, cout), nn.Mish()
        )
        self.film = nn.Linear(cond, 2 * cout)
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(cond).unsqueeze(-1).chunk(2, 1)  # (N, C, 1)
        return self.c2(self.c1(x) * (1 + scale) + shift) + self.skip(x)


class _UNet1D(nn.Module):
    """``(N, A, H)`` noisy chunk + condition -> predicted noise ``(N, A, H)``."""

    def __init__(self, action_dim: int, cond_dim: int, dims: tuple[int, ...]):
        super().__init__()
        chans = [action_dim, *dims]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(chans[:-1], chans[1:])):
            last = i == len(dims) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        _ResBlock(cin, cout, cond_dim),
                        _ResBlock(cout, cout, cond_dim),
                        nn.Identity() if last else nn.Conv1d(cout, cout, 3, 2, 1),
                    ]
                )
            )
        self.mid = nn.ModuleList([_ResBlock(dims[-1], dims[-1], cond_dim) for _ in range(2)])
        self.up = nn.ModuleList()
        for cout, cin in zip(reversed(dims[:-1]), reversed(dims[1:])):
            self.up.append(
                nn.ModuleList(
                    [
                        _ResBlock(2 * cin, cout, cond_dim),
                        _ResBlock(cout, cout, cond_dim),
                        nn.ConvTranspose1d(cout, cout, 4, 2, 1),
                    ]
                )
            )
        self.out = nn.Sequential(
            nn.Conv1d(dims[0], dims[0], 3, padding=1), nn.Mish(), nn.Conv1d(dims[0], action_dim, 1)
        )

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        skips = []
        for r1, r2, down in self.down:
            x = r2(r1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for block in self.mid:
            x = block(x, cond)
        for (r1, r2, up), skip in zip(self.up, reversed(skips[1:])):
            x = up(r2(r1(torch.cat([x, skip[..., : x.shape[-1]]], 1), cond), cond))
        return self.out(x)


class DiffusionPolicy(EntangledPolicy):
    """Diffusion Policy (Chi et al. 2023) over the action chunk.

    The condition is ``[obs features, mean text token, step embedding]``,
    applied by FiLM in every U-Net block; observation and language share the
    whole denoiser. Inference runs DDIM (deterministic, eta = 0) from noise
    drawn from the global torch RNG, so ``torch.manual_seed`` fixes samples.
    Chunks of length H are padded to a multiple of ``2 ** (len(down_dims) - 1)``.
    """

    def __init__(
        self,
        obs_encoder,
        text_encoder,
        action_dim,
        horizon=8,
        config: DiffusionConfig | None = None,
    ):
        super().__init__(obs_encoder, text_encoder, action_dim, horizon)
        c = self.config = config or DiffusionConfig()
        factor = 2 ** (len(c.down_dims) - 1)
        self.padded_horizon = math.ceil(horizon / factor) * factor
        self.time = _TimeEmbedding(c.time_embed_dim)
        cond = obs_encoder.feature_dim + self.task_dim + c.time_embed_dim
        self.unet = _UNet1D(action_dim, cond, tuple(c.down_dims))
        self.register_buffer(
            "alphas_cumprod", _cosine_alphas_cumprod(c.train_steps), persistent=False
        )

    def condition(self, tokens, mask, features) -> torch.Tensor:
        return torch.cat([features, masked_mean(tokens, mask)], -1)

    def denoise(self, noisy: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Predicted noise for ``noisy`` ``(N, H', A)`` at steps ``t`` ``(N,)``."""
        full = torch.cat([cond, self.time(t)], -1)
        return self.unet(noisy.transpose(1, 2), full).transpose(1, 2)

    def predict(self, tokens, mask, features):
        cond = self.condition(tokens, mask, features)
        n, c = features.shape[0], self.config
        x = torch.randn(
            n, self.padded_horizon, self.action_dim, device=features.device, dtype=features.dtype
        )
        steps = (
            torch.linspace(c.train_steps - 1, 0, c.inference_steps, device=features.device)
            .round()
            .long()
        )
        ac = self.alphas_cumprod
        for i, t in enumerate(steps):
            eps = self.denoise(x, t.expand(n), cond)
            a_t = ac[t]
            a_prev = ac[steps[i + 1]] if i + 1 < len(steps) else torch.ones((), device=x.device)
            x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps  # DDIM, eta = 0
        return x[:, : self.horizon]

    def make_loss(self) -> DiffusionChunkLoss:
        return DiffusionChunkLoss(self)


class DiffusionChunkLoss(LossModule):
    """Noise-prediction loss on padded action chunks.

    TorchRL's ``DiffusionBCLoss`` expects a flat observation vector and a
    ``DiffusionActor``; here the condition comes from images, states and an
    instruction, and padded chunk steps must be masked, hence this loss.
    Writes ``"loss_bc"`` like ``BCLoss`` so the trainer treats both alike.
    """

    def __init__(self, policy: DiffusionPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        p = self.policy
        flat = tensordict.reshape(-1)
        n = flat.batch_size[0]
        cond = p.condition(*p.inputs(flat))
        clean = flat.get(ACTION_CHUNK_KEY)  # (N, H, A)
        keep = ~flat.get(ACTION_IS_PAD_KEY)  # (N, H)
        pad = p.padded_horizon - p.horizon
        if pad:
            clean = torch.cat([clean, clean[:, -1:].expand(-1, pad, -1)], 1)
            keep = torch.cat([keep, keep.new_zeros(n, pad)], 1)
        t = torch.randint(0, p.config.train_steps, (n,), device=clean.device)
        a = p.alphas_cumprod[t].view(n, 1, 1)
        noise = torch.randn_like(clean)
        pred = p.denoise(a.sqrt() * clean + (1 - a).sqrt() * noise, t, cond)
        err = (pred - noise).pow(2) * keep.unsqueeze(-1)
        loss = err.sum() / (keep.sum() * clean.shape[-1]).clamp_min(1)
        return TensorDict({"loss_bc": loss}, batch_size=[])
