"""Meta-update: decode pseudo-gradients into a parameter update with a learned step size."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.layers import RowDecoder
from disc_modules.keys import PARAMS_KEY, PSEUDO_GRADS_KEY
from disc_modules.target import TargetSpec

__all__ = ["MetaUpdate"]


class MetaUpdate(TensorDictModuleBase):
    """``theta <- theta + eta_t * sigmoid(s_i) * Decode_i(LN(grad_i))`` (Algorithm 1, lines 15-16).

    Each layer's row pseudo-gradients are decoded into row updates by a
    :class:`RowDecoder`. The step size is a learned per-layer sigmoid gate
    times the schedule value ``eta_t`` of the refinement step it belongs to
    (the authors use a cosine from 1e-2 to 1e-4 over the steps).

    Args:
        spec: the target layout.
        d_model: token width.

    Keyword Args:
        pseudo_grads_key: input ``{i: (B, out_i, d)}``.
        params_key: parameters read and overwritten with the updated ones.
    """

    def __init__(
        self,
        spec: TargetSpec,
        d_model: int,
        *,
        pseudo_grads_key: NestedKey = PSEUDO_GRADS_KEY,
        params_key: NestedKey = PARAMS_KEY,
    ):
        super().__init__()
        self.spec = spec
        self.in_keys = [pseudo_grads_key, params_key]
        self.out_keys = [params_key]
        self.decoders = nn.ModuleList([RowDecoder(lay, d_model) for lay in spec.layers])
        self.step_logit = nn.Parameter(torch.zeros(len(spec.layers)))

    def forward(self, tensordict: TensorDictBase, step_size: float = 1e-2) -> TensorDictBase:
        grads = tensordict.get(self.in_keys[0])
        params = tensordict.get(self.in_keys[1])
        gate = torch.sigmoid(self.step_logit) * step_size  # (n_layers,)
        rows = [gate[i] * dec(grads.get(str(i))) for i, dec in enumerate(self.decoders)]
        delta = self.spec.from_rows(rows)
        tensordict.set(self.out_keys[0], params + delta)
        return tensordict
