"""HyPoGen baseline: optimisation-biased refinement from learned shared weights, one latent per layer."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from disc_modules.baselines.common import masked_mean
from disc_modules.baselines.low_rank import LowRankDecoder, SharedBase
from disc_modules.hyper.layers import check_task_inputs
from disc_modules.keys import PARAMS_KEY, TASK_MASK_KEY, TASK_TOKENS_KEY
from disc_modules.target import TargetSpec

__all__ = ["HyPoGenConfig", "HyPoGen"]


@dataclass
class HyPoGenConfig:
    """Attributes:
    latent: width of each layer's latent vector (paper: 32; the size knob).
    blocks: refinement blocks (paper: 3).
    rank: rank of each block's weight update.

    Examples:
        >>> from disc_modules.baselines import HyPoGenConfig
        >>> HyPoGenConfig()
        HyPoGenConfig(latent=32, blocks=3, rank=8)
        >>> HyPoGenConfig(latent=8, blocks=2, rank=2).blocks
        2
    """

    latent: int = 32
    blocks: int = 3
    rank: int = 8


class HyPoGen(TensorDictModuleBase):
    """No WIN: ``theta_0`` is one learned shared parameter set. Each block updates every
    layer's latent ``z_i`` from the instruction, its neighbours' latents and a
    summary of the current weights, then decodes a low-rank step ``U(z_i) V(z_i)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.baselines import HyPoGen, HyPoGenConfig
        >>> from disc_modules.keys import PARAMS_KEY, TASK_MASK_KEY, TASK_TOKENS_KEY
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(39, 16), nn.ReLU(), nn.Linear(16, 8))
        >>> spec = TargetSpec.from_module(target)
        >>> hyper = HyPoGen(spec, task_dim=12, config=HyPoGenConfig(latent=8, blocks=2, rank=2))
        >>> mask = torch.tensor([[True] * 5, [True, True, True, False, False]])
        >>> tasks = TensorDict(
        ...     {TASK_TOKENS_KEY: torch.randn(2, 5, 12), TASK_MASK_KEY: mask}, batch_size=[2]
        ... )
        >>> params = hyper(tasks)[PARAMS_KEY]  # one parameter set per instruction
        >>> sorted((k, tuple(v.shape)) for k, v in params.items(True, True))
        [(('0', 'bias'), (2, 16)), (('0', 'weight'), (2, 16, 39)),
         (('2', 'bias'), (2, 8)), (('2', 'weight'), (2, 8, 16))]
        >>> spec.apply(params, torch.randn(4, 39), task_index=torch.tensor([0, 1, 1, 0])).shape
        torch.Size([4, 8])
    """

    def __init__(self, spec: TargetSpec, task_dim: int, config: HyPoGenConfig | None = None):
        super().__init__()
        c = self.config = config or HyPoGenConfig()
        self.spec, self.task_dim = spec, task_dim
        self.in_keys, self.out_keys = [TASK_TOKENS_KEY, TASK_MASK_KEY], [PARAMS_KEY]
        n = len(spec.layers)
        self.task = nn.Linear(task_dim, c.latent)
        self.z0 = nn.Parameter(torch.randn(n, c.latent) * 0.02)
        # weight summary: per layer mean |row| and row norm statistics (4 numbers)
        self.update = nn.ModuleList(
            [
                nn.Sequential(
                    nn.Linear(4 * c.latent + 4, 2 * c.latent),
                    nn.GELU(),
                    nn.Linear(2 * c.latent, c.latent),
                )
                for _ in range(c.blocks)
            ]
        )
        self.decoder = LowRankDecoder(spec, c.latent, c.rank)
        self.step = nn.Parameter(torch.full((c.blocks,), -2.0))
        self.base = SharedBase(spec)

    def _summary(self, w: torch.Tensor) -> torch.Tensor:
        norms = w.norm(dim=-1)  # (B, out)
        return torch.stack([w.abs().mean((1, 2)), w.mean((1, 2)), norms.mean(1), norms.std(1)], -1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tokens, mask = tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])
        check_task_inputs(tokens, mask, self.task_dim)
        e = self.task(masked_mean(tokens, mask))  # (B, latent)
        b = e.shape[0]
        layers = self.spec.layers
        weights = [self.base.get((*lay.key, "weight")).expand(b, -1, -1) for lay in layers]
        biases = [
            self.base.get((*lay.key, "bias")).expand(b, -1) if lay.bias else None for lay in layers
        ]
        z = self.z0.unsqueeze(0).expand(b, -1, -1)  # (B, n, latent)
        for k, update in enumerate(self.update):
            prev = torch.cat([z[:, :1] * 0, z[:, :-1]], 1)
            nxt = torch.cat([z[:, 1:], z[:, -1:] * 0], 1)
            summary = torch.stack([self._summary(w) for w in weights], 1)  # (B, n, 4)
            z = z + update(torch.cat([z, prev, nxt, e.unsqueeze(1).expand_as(z), summary], -1))
            gate = torch.sigmoid(self.step[k])
            for i, lay in enumerate(layers):
                dw, db = self.decoder(i, z[:, i])
                weights[i] = weights[i] + gate * dw
                if lay.bias:
                    biases[i] = biases[i] + gate * db
        params = self.spec.init_params(b).to(e.device)
        for lay, w, bias in zip(layers, weights, biases):
            params.set((*lay.key, "weight"), w)
            if lay.bias:
                params.set((*lay.key, "bias"), bias)
        tensordict.set(self.out_keys[0], params)
        return tensordict
