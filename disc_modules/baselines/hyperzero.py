"""HyperZero baseline: an MLP maps the pooled instruction straight to every target parameter."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from disc_modules.baselines.common import masked_mean
from disc_modules.baselines.low_rank import LowRankDecoder, SharedBase
from disc_modules.hyper.layers import check_task_inputs
from disc_modules.keys import PARAMS_KEY, TASK_MASK_KEY, TASK_TOKENS_KEY
from disc_modules.target import TargetSpec

__all__ = ["HyperZeroConfig", "HyperZero"]


@dataclass
class HyperZeroConfig:
    """Attributes:
    hidden: MLP width (paper: 48; the size knob).
    depth: MLP layers (paper: 5).
    rank: rank of each generated weight update ``U V`` (keeps the heads affordable).

    Examples:
        >>> from disc_modules.baselines import HyperZeroConfig
        >>> HyperZeroConfig()
        HyperZeroConfig(hidden=48, depth=5, rank=16)
        >>> HyperZeroConfig(hidden=16, depth=2, rank=4).hidden
        16
    """

    hidden: int = 48
    depth: int = 5
    rank: int = 16


class HyperZero(TensorDictModuleBase):
    """``e = mean(tokens)``; ``z = MLP(e)``; per layer ``W = W0 + U(z) V(z)``, ``b = b0 + c(z)``.

    One low-rank head per target layer; ``W0, b0`` are learned shared weights
    (the target's initialisation). Drop-in for :class:`~disc_modules.HyperPolicy`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.baselines import HyperZero, HyperZeroConfig
        >>> from disc_modules.keys import PARAMS_KEY, TASK_MASK_KEY, TASK_TOKENS_KEY
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(39, 16), nn.ReLU(), nn.Linear(16, 8))
        >>> spec = TargetSpec.from_module(target)
        >>> hyper = HyperZero(spec, task_dim=12, config=HyperZeroConfig(hidden=16, depth=2, rank=4))
        >>> mask = torch.ones(2, 5, dtype=torch.bool)
        >>> tasks = TensorDict(
        ...     {TASK_TOKENS_KEY: torch.randn(2, 5, 12), TASK_MASK_KEY: mask}, batch_size=[2]
        ... )
        >>> params = hyper(tasks)[PARAMS_KEY]  # one parameter set per instruction
        >>> params["0", "weight"].shape, params["2", "bias"].shape
        (torch.Size([2, 16, 39]), torch.Size([2, 8]))
        >>> task_index = torch.tensor([0, 0, 0, 1, 1, 1])  # the instruction of each observation
        >>> spec.apply(params, torch.randn(6, 39), task_index).shape
        torch.Size([6, 8])

        The heads start near zero, so the first parameters are close to the shared ones:

        >>> torch.allclose(params["0", "weight"][0], hyper.base.get(("0", "weight")), atol=1e-3)
        True
    """

    def __init__(self, spec: TargetSpec, task_dim: int, config: HyperZeroConfig | None = None):
        super().__init__()
        c = self.config = config or HyperZeroConfig()
        self.spec, self.task_dim = spec, task_dim
        self.in_keys, self.out_keys = [TASK_TOKENS_KEY, TASK_MASK_KEY], [PARAMS_KEY]
        dims = [task_dim] + [c.hidden] * c.depth
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.decoder = LowRankDecoder(spec, c.hidden, c.rank)
        self.base = SharedBase(spec)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tokens, mask = tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])
        check_task_inputs(tokens, mask, self.task_dim)
        z = self.mlp(masked_mean(tokens, mask))  # (B, hidden)
        params = self.spec.init_params(z.shape[0]).to(z.device)
        for i, lay in enumerate(self.spec.layers):
            dw, db = self.decoder(i, z)
            params.set((*lay.key, "weight"), self.base.get((*lay.key, "weight")) + dw)
            if lay.bias:
                params.set((*lay.key, "bias"), self.base.get((*lay.key, "bias")) + db)
        tensordict.set(self.out_keys[0], params)
        return tensordict
