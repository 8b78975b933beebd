"""One learned refinement step: tokenize -> forward sim -> backward sim -> meta-update."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.backward_sim import BackwardSimulator
from disc_modules.hyper.forward_sim import ForwardSimulator
from disc_modules.hyper.layers import RowEncoder
from disc_modules.hyper.meta_update import MetaUpdate
from disc_modules.keys import PARAM_TOKENS_KEY, PARAMS_KEY
from disc_modules.target import TargetSpec

__all__ = ["ParamTokenizer", "RefinementStep", "cosine_step_sizes"]


def cosine_step_sizes(
    num_steps: int, max_size: float = 1e-2, min_size: float = 1e-4
) -> list[float]:
    """Cosine schedule of refinement step sizes from ``max_size`` to ``min_size``.

    Args:
        num_steps: T; a single step uses ``max_size``.
    """
    if num_steps <= 1:
        return [max_size] * num_steps
    return [
        min_size + 0.5 * (max_size - min_size) * (1 + math.cos(math.pi * t / (num_steps - 1)))
        for t in range(num_steps)
    ]


class ParamTokenizer(TensorDictModuleBase):
    """Current parameters -> one token per row of each layer (``omega_i``).

    Args:
        spec: the target layout.
        d_model: token width.

    Keyword Args:
        params_key: input parameter TensorDict.
        param_tokens_key: output ``{i: (B, out_i, d)}``.
    """

    def __init__(
        self,
        spec: TargetSpec,
        d_model: int,
        *,
        params_key: NestedKey = PARAMS_KEY,
        param_tokens_key: NestedKey = PARAM_TOKENS_KEY,
    ):
        super().__init__()
        self.spec = spec
        self.in_keys = [params_key]
        self.out_keys = [param_tokens_key]
        self.encoders = nn.ModuleList([RowEncoder(lay, d_model) for lay in spec.layers])
        self.layer_embed = nn.Parameter(torch.randn(len(spec.layers), d_model) * 0.02)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        params = tensordict.get(self.in_keys[0])
        rows = self.spec.to_rows(params)
        tokens = {
            str(i): enc(r) + self.layer_embed[i]
            for i, (enc, r) in enumerate(zip(self.encoders, rows))
        }
        tensordict.set(self.out_keys[0], TensorDict(tokens, batch_size=params.batch_size))
        return tensordict


class RefinementStep(TensorDictModuleBase):
    """``theta^(t+1) = theta^(t) + f(theta^(t), e_l)`` as four TensorDict modules.

    The blocks can be swapped for custom ones with the same keys, or shared
    between steps (pass the same instances to several steps).

    Args:
        tokenizer: :class:`ParamTokenizer` (params -> row tokens).
        forward_sim: :class:`ForwardSimulator` (row tokens -> pseudo-activations).
        backward_sim: :class:`BackwardSimulator` (-> pseudo-gradients).
        meta_update: :class:`MetaUpdate` (-> updated params).
        step_size: schedule value ``eta_t`` handed to the meta-update.
    """

    def __init__(
        self,
        tokenizer: ParamTokenizer,
        forward_sim: ForwardSimulator,
        backward_sim: BackwardSimulator,
        meta_update: MetaUpdate,
        step_size: float = 1e-2,
    ):
        super().__init__()
        self.tokenizer = tokenizer
        self.forward_sim = forward_sim
        self.backward_sim = backward_sim
        self.meta_update = meta_update
        self.step_size = step_size
        needed, produced = [], []
        for block in (tokenizer, forward_sim, backward_sim, meta_update):
            needed += [k for k in block.in_keys if k not in produced and k not in needed]
            produced += [k for k in block.out_keys if k not in produced]
        self.in_keys, self.out_keys = needed, produced

    @classmethod
    def build(
        cls,
        spec: TargetSpec,
        d_model: int,
        num_heads: int,
        ffn_mult: int = 2,
        dropout: float = 0.0,
        step_size: float = 1e-2,
    ) -> RefinementStep:
        """A step with freshly initialised blocks and default keys."""
        return cls(
            ParamTokenizer(spec, d_model),
            ForwardSimulator(spec, d_model, num_heads, ffn_mult, dropout),
            BackwardSimulator(spec, d_model, num_heads, ffn_mult, dropout),
            MetaUpdate(spec, d_model),
            step_size=step_size,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.tokenizer(tensordict)
        tensordict = self.forward_sim(tensordict)
        tensordict = self.backward_sim(tensordict)
        return self.meta_update(tensordict, step_size=self.step_size)
