"""Diffusion Policy baseline: 1-D conditional U-Net over the action chunk, FiLM conditioning, DDIM.

Conventions: those of ``diffusers``' ``DDIMScheduler`` with
``beta_schedule="squaredcos_cap_v2"``, ``prediction_type="epsilon"``,
``clip_sample=True``, ``set_alpha_to_one=True``, ``steps_offset=0``,
``timestep_spacing="trailing"`` and ``step(..., eta=0,
use_clipped_model_output=True)`` (``tests/test_diffusion.py`` checks the two
samplers agree):

* diffusion steps are ``t = 0 .. train_steps - 1``; ``alphas_cumprod[t]`` is the
  signal fraction of step ``t`` in training and in sampling alike;
* the denoiser predicts the noise; DDIM (eta = 0) turns it into an estimate of
  the clean chunk, clipped to ``[-clip_sample_range, clip_sample_range]`` (the
  noise re-derived from the clipped estimate), and its last step
  (``alpha_prev = 1``) returns that estimate;
* actions are diffused as they are: Meta-World actions (and LIBERO's) already
  lie in ``[-1, 1]``, the range the clipping assumes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from disc_modules.baselines.common import EntangledPolicy, masked_mean
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY

__all__ = [
    "DiffusionConfig",
    "DiffusionPolicy",
    "DiffusionChunkLoss",
    "ddim_timesteps",
    "squared_cosine_alphas_cumprod",
]


@dataclass
class DiffusionConfig:
    """Settings of :class:`DiffusionPolicy`.

    Attributes:
        down_dims: U-Net widths (paper: 128, 256, 512; the size knob scales them).
        time_embed_dim: diffusion-step embedding width (paper: 256).
        train_steps: diffusion steps of the noise schedule (paper: 100).
        inference_steps: DDIM steps at inference (paper: 100); any number in
            ``[1, train_steps]``, spaced as :func:`ddim_timesteps`.
        clip_sample: clip each DDIM step's clean-chunk estimate to
            ``[-clip_sample_range, clip_sample_range]`` (paper, diffusers and
            LeRobot: on). Without it the first step of the squared-cosine
            schedule multiplies the noise-prediction error by
            ``sqrt(alphas_cumprod[t_next] / alphas_cumprod[T - 1])`` (about 350
            at 10 steps, 32 at 100).
        clip_sample_range: the action range (Meta-World and LIBERO: 1).
        mask_padding: leave the chunk steps past an episode's end out of the
            loss (default: supervise them with the repeated last action; see
            :class:`DiffusionChunkLoss`).

    Examples:
        >>> from disc_modules.baselines import DiffusionConfig
        >>> from disc_modules.baselines.diffusion import ddim_timesteps
        >>> cfg = DiffusionConfig(down_dims=(8, 16), time_embed_dim=16, inference_steps=5)
        >>> cfg.train_steps, cfg.clip_sample, cfg.mask_padding
        (100, True, False)
        >>> ddim_timesteps(cfg.train_steps, cfg.inference_steps).tolist()
        [99, 79, 59, 39, 19]
    """

    down_dims: tuple[int, ...] = (128, 256, 512)
    time_embed_dim: int = 256
    train_steps: int = 100
    inference_steps: int = 100
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    mask_padding: bool = False


def squared_cosine_alphas_cumprod(steps: int) -> torch.Tensor:
    """Squared-cosine schedule (Nichol & Dhariwal 2021), betas capped at 0.999.

    The same values as diffusers' ``beta_schedule="squaredcos_cap_v2"``.

    Args:
        steps: number of diffusion steps T.

    Returns:
        ``(T,)`` float32: ``alphas_cumprod[t] = prod_{s <= t} (1 - beta_s)``, the
        signal fraction ``a`` of ``x_t = sqrt(a) x_0 + sqrt(1 - a) noise``.
    """
    t = torch.linspace(0, steps, steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, 0).float()


def ddim_timesteps(train_steps: int, inference_steps: int) -> torch.Tensor:
    """The DDIM steps, from ``train_steps - 1`` down, evenly spaced ("trailing").

    ``t_i = round(T - i T / n) - 1`` for ``i = 0 .. n - 1``: sampling starts at
    the last training step (pure noise) and ends at ``T / n - 1``, whose clean
    estimate is returned. For ``n`` dividing ``T`` these are diffusers'
    ``timestep_spacing="trailing"`` steps (``n = T``: every step).

    Args:
        train_steps: T.
        inference_steps: n, in ``[1, T]``.

    Returns:
        ``(n,)`` int64, strictly decreasing.
    """
    if not 1 <= inference_steps <= train_steps:
        raise ValueError(
            f"inference_steps must be in [1, {train_steps}] (train_steps), got {inference_steps}."
        )
    i = torch.arange(inference_steps, dtype=torch.float64)
    return (train_steps - i * train_steps / inference_steps).round().long() - 1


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
    Actions are diffused as they come, so they must lie in
    ``[-clip_sample_range, clip_sample_range]`` (Meta-World, LIBERO: [-1, 1]).

    Args:
        obs_encoder: shared observation encoder.
        text_encoder: frozen text encoder.
        action_dim: A, the action width.
        horizon: H, the chunk length (the chunk is ``(H, A)``).
        config: :class:`DiffusionConfig`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules.baselines import DiffusionConfig, DiffusionPolicy
        >>> from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY
        >>> from disc_modules.language import FrozenTextEncoder
        >>> from disc_modules.presets import metaworld_obs_config
        >>> from disc_modules.vision import ObservationEncoder
        >>> policy = DiffusionPolicy(
        ...     ObservationEncoder(metaworld_obs_config()),
        ...     FrozenTextEncoder.from_config(),
        ...     action_dim=4,
        ...     horizon=3,
        ...     config=DiffusionConfig(down_dims=(8, 16), time_embed_dim=16, inference_steps=2),
        ... ).eval()
        >>> policy.padded_horizon  # 3 rounded up to a multiple of 2 ** (2 - 1)
        4
        >>> instructions = ["open the drawer", "push the puck"]
        >>> td = TensorDict(
        ...     {INSTRUCTION_KEY: instructions, STATE_KEY: torch.zeros(2, 39)}, batch_size=[2]
        ... )
        >>> with torch.no_grad():
        ...     _ = torch.manual_seed(1)
        ...     chunk = policy(td.clone())[ACTION_CHUNK_KEY]
        ...     _ = torch.manual_seed(1)
        ...     again = policy(td.clone())[ACTION_CHUNK_KEY]
        >>> chunk.shape, policy(td)[ACTION_KEY].shape
        (torch.Size([2, 3, 4]), torch.Size([2, 4]))
        >>> torch.equal(chunk, again), bool(chunk.abs().max() <= 1.0)  # seeded, clipped
        (True, True)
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
            "alphas_cumprod", squared_cosine_alphas_cumprod(c.train_steps), persistent=False
        )

    def condition(
        self, tokens: torch.Tensor, mask: torch.Tensor, features: torch.Tensor
    ) -> torch.Tensor:
        """``(N, L, D)`` tokens, ``(N, L)`` mask, ``(N, F)`` features -> ``(N, F + D)``."""
        return torch.cat([features, masked_mean(tokens, mask)], -1)

    def denoise(self, noisy: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Predicted noise ``(N, H', A)`` of ``noisy`` ``(N, H', A)`` at steps ``t`` ``(N,)``.

        ``cond`` ``(N, F + D)`` comes from :meth:`condition`; ``H'`` is
        :attr:`padded_horizon`.
        """
        full = torch.cat([cond, self.time(t)], -1)
        return self.unet(noisy.transpose(1, 2), full).transpose(1, 2)

    def sample(self, cond: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Deterministic DDIM (eta = 0) from ``noise`` ``(N, H', A)`` to a chunk ``(N, H', A)``.

        One denoising loop for the whole batch. Each step estimates the clean
        chunk ``x0 = (x - sqrt(1 - a_t) eps) / sqrt(a_t)``; with
        ``config.clip_sample`` it clips ``x0`` to the action range and re-derives
        the noise from the clipped estimate, ``eps = (x - sqrt(a_t) x0) /
        sqrt(1 - a_t)`` (diffusers' ``use_clipped_model_output=True``), then moves
        to the next step, ``x = sqrt(a_prev) x0 + sqrt(1 - a_prev) eps``
        (``a_prev = 1`` after the last step, which thus returns ``x0``).

        Clipping alone, with the unclipped noise kept, is not enough: near
        ``t = T - 1`` (``a_t ~ 2e-7``) every estimate is clipped, and the steps
        add up the clipped corner instead of the data (on the overfitted toy
        models of ``tests/test_diffusion.py``, 100 steps gave a mean error of
        0.3-0.6 with entries at the opposite bound, against 0.01-0.04 here).

        Args:
            cond: ``(N, F + D)`` from :meth:`condition`.
            noise: ``(N, H', A)`` standard normal.
        """
        c = self.config
        steps = ddim_timesteps(c.train_steps, c.inference_steps).tolist()
        ac = self.alphas_cumprod.to(noise.dtype)
        one = torch.ones((), device=noise.device, dtype=noise.dtype)
        x = noise
        for i, t in enumerate(steps):
            eps = self.denoise(x, torch.full((x.shape[0],), t, device=x.device), cond)
            a_t = ac[t]
            a_prev = ac[steps[i + 1]] if i + 1 < len(steps) else one
            x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
            if c.clip_sample:
                x0 = x0.clamp(-c.clip_sample_range, c.clip_sample_range)
                eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()  # the noise of the clipped x0
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return x

    def predict(
        self, tokens: torch.Tensor, mask: torch.Tensor, features: torch.Tensor
    ) -> torch.Tensor:
        """``(N, L, D)`` tokens, ``(N, L)`` mask, ``(N, F)`` features -> chunk ``(N, H, A)``.

        The initial noise is drawn from the global torch RNG.
        """
        cond = self.condition(tokens, mask, features)
        noise = torch.randn(
            features.shape[0],
            self.padded_horizon,
            self.action_dim,
            device=features.device,
            dtype=features.dtype,
        )
        return self.sample(cond, noise)[:, : self.horizon]

    def make_loss(self) -> DiffusionChunkLoss:
        return DiffusionChunkLoss(self)


class DiffusionChunkLoss(LossModule):
    """Noise-prediction loss on (padded) action chunks.

    TorchRL's ``DiffusionBCLoss`` expects a flat observation vector and a
    ``DiffusionActor``; here the condition comes from images, states and an
    instruction, hence this loss. Writes ``"loss_bc"`` like ``BCLoss`` so the
    trainer treats both alike.

    Every step of the U-Net's ``padded_horizon`` is supervised: steps past an
    episode's end hold its last action (:func:`~disc_modules.data.chunks.add_action_chunks`)
    and the steps added to reach a multiple of the U-Net's downsampling hold the
    chunk's last one, as in Chi et al. and LeRobot (``do_mask_loss_for_padding=False``).
    Unlike a regression head, the denoiser reads its own output at those steps
    back in at every DDIM step, through the convolutions, so an untrained
    output there corrupts the steps that matter; ``config.mask_padding``
    restores the masked loss.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules.baselines import DiffusionChunkLoss, DiffusionConfig, DiffusionPolicy
        >>> from disc_modules.keys import (
        ...     ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, INSTRUCTION_KEY, STATE_KEY
        ... )
        >>> from disc_modules.language import FrozenTextEncoder
        >>> from disc_modules.presets import metaworld_obs_config
        >>> from disc_modules.vision import ObservationEncoder
        >>> policy = DiffusionPolicy(
        ...     ObservationEncoder(metaworld_obs_config()),
        ...     FrozenTextEncoder.from_config(),
        ...     action_dim=4,
        ...     horizon=3,
        ...     config=DiffusionConfig(down_dims=(8, 16), time_embed_dim=16),
        ... )
        >>> loss_fn = DiffusionChunkLoss(policy)  # or policy.make_loss()
        >>> batch = TensorDict(
        ...     {
        ...         INSTRUCTION_KEY: ["open the drawer", "push the puck"],
        ...         STATE_KEY: torch.zeros(2, 39),
        ...         ACTION_CHUNK_KEY: torch.zeros(2, 3, 4),
        ...         ACTION_IS_PAD_KEY: torch.tensor([[False, False, True]] * 2),
        ...     },
        ...     batch_size=[2],
        ... )
        >>> losses = loss_fn(batch)
        >>> list(losses.keys()), losses["loss_bc"].shape
        (['loss_bc'], torch.Size([]))
        >>> losses["loss_bc"].backward()
        >>> policy.unet.out[-1].weight.grad.shape
        torch.Size([4, 8, 1])
    """

    def __init__(self, policy: DiffusionPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``tensordict`` ``[*B]`` with the VLA inputs, ``("vla_action","chunk")`` and
        ``"action_is_pad"`` -> ``{"loss_bc": ()}``."""
        p = self.policy
        flat = tensordict.reshape(-1)
        n = flat.batch_size[0]
        cond = p.condition(*p.inputs(flat))
        clean = flat.get(ACTION_CHUNK_KEY)  # (N, H, A)
        if p.config.mask_padding:
            keep = ~flat.get(ACTION_IS_PAD_KEY)  # (N, H)
        else:
            keep = torch.ones(clean.shape[:2], dtype=torch.bool, device=clean.device)
        pad = p.padded_horizon - p.horizon
        if pad:  # always supervised: no sample ever constrains these steps otherwise
            clean = torch.cat([clean, clean[:, -1:].expand(-1, pad, -1)], 1)
            keep = torch.cat([keep, keep.new_ones(n, pad)], 1)
        t = torch.randint(0, p.config.train_steps, (n,), device=clean.device)
        a = p.alphas_cumprod[t].view(n, 1, 1)
        noise = torch.randn_like(clean)
        pred = p.denoise(a.sqrt() * clean + (1 - a).sqrt() * noise, t, cond)
        err = (pred - noise).pow(2) * keep.unsqueeze(-1)
        loss = err.sum() / (keep.sum() * clean.shape[-1]).clamp_min(1)
        return TensorDict({"loss_bc": loss}, batch_size=[])
