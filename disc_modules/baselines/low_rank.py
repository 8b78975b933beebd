"""Low-rank per-layer weight decoders shared by the HyperZero and HyPoGen baselines."""

from __future__ import annotations

import torch
from torch import nn

from disc_modules.target import TargetSpec

__all__ = ["LowRankDecoder", "SharedBase"]


class SharedBase(nn.Module):
    """Learned shared parameters, initialised from the target's own initialisation.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from disc_modules.baselines.low_rank import SharedBase
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(39, 16), nn.ReLU(), nn.Linear(16, 8))
        >>> spec = TargetSpec.from_module(target)
        >>> base = SharedBase(spec)
        >>> sorted(base.params.keys())
        ['0/bias', '0/weight', '2/bias', '2/weight']
        >>> w = base.get(("0", "weight"))
        >>> w.shape, w.requires_grad
        (torch.Size([16, 39]), True)
        >>> torch.equal(w, spec.init_params(1)["0", "weight"][0])
        True
    """

    def __init__(self, spec: TargetSpec):
        super().__init__()
        base = spec.init_params(1)[0]
        self.params = nn.ParameterDict(
            {"/".join(k): nn.Parameter(v.clone()) for k, v in base.items(True, True)}
        )

    def get(self, key: tuple[str, ...]) -> torch.Tensor:
        return self.params["/".join(key)]


class LowRankDecoder(nn.Module):
    """One head per target layer: ``z -> (dW = U V / sqrt(r), db)``, heads initialised near zero.

    Args:
        spec: the target layout.
        in_dim: width of the code ``z``.
        rank: r.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from disc_modules.baselines.low_rank import LowRankDecoder
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(39, 16), nn.ReLU(), nn.Linear(16, 8))
        >>> spec = TargetSpec.from_module(target)
        >>> decoder = LowRankDecoder(spec, in_dim=10, rank=2)
        >>> dw, db = decoder(0, torch.randn(3, 10))  # layer "0" for a batch of 3 codes
        >>> dw.shape, db.shape
        (torch.Size([3, 16, 39]), torch.Size([3, 16]))
        >>> torch.linalg.matrix_rank(dw).tolist()
        [2, 2, 2]
    """

    def __init__(self, spec: TargetSpec, in_dim: int, rank: int):
        super().__init__()
        self.layers, self.rank = spec.layers, rank
        self.heads = nn.ModuleList(
            [
                nn.Linear(in_dim, rank * (lay.out_features + lay.in_features) + lay.out_features)
                for lay in spec.layers
            ]
        )
        for head in self.heads:
            nn.init.normal_(head.weight, std=1e-3)
            nn.init.zeros_(head.bias)

    def forward(self, index: int, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Layer ``index``'s update from ``z`` ``(B, in_dim)``: ``(B, out, in)`` and ``(B, out)``."""
        lay, r = self.layers[index], self.rank
        out = self.heads[index](z)
        u = out[:, : r * lay.out_features].view(-1, lay.out_features, r)
        v = out[:, r * lay.out_features : r * (lay.out_features + lay.in_features)].view(
            -1, r, lay.in_features
        )
        return u @ v / r**0.5, out[:, -lay.out_features :]
