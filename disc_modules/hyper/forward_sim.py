"""Forward simulator: pseudo-activations of the target, layer by layer."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.layers import CrossAttention
from disc_modules.keys import ACTIVATIONS_KEY, PARAM_TOKENS_KEY, TASK_EMBED_KEY, TASK_MASK_KEY
from disc_modules.target import TargetSpec

__all__ = ["ForwardSimulator"]


class ForwardSimulator(TensorDictModuleBase):
    """Simulates a forward pass of the target in token space (Algorithm 1, lines 5-8).

    ``tau_0 = CrossAttn(learned input queries, e_l)`` gives one token per input
    feature of the target; then, layer by layer, ``tau_i = CrossAttn(omega_i,
    tau_{i-1})``: the row tokens of layer ``i`` (queries) read the previous
    layer's neuron tokens, giving one token per output neuron.

    Args:
        spec: the target layout.
        d_model: token width d.
        num_heads: attention heads.
        ffn_mult: feed-forward width in multiples of d.
        dropout: attention / FFN dropout.

    With ``HyperConfig.rows_per_token = g`` every row token stands for ``g``
    consecutive rows, so ``out_i`` below reads ``ceil(out_i / g)``: the block
    attends over whatever tokens it is given.

    Keyword Args:
        param_tokens_key: input ``{i: (B, out_i, d)}`` row tokens.
        task_embed_key, task_mask_key: task embedding and mask.
        activations_key: output ``{"0": (B, in_0, d), "i": (B, out_{i-1}, d)}``
            for ``i = 1..n_layers`` (``"i"`` is ``z_i``, the output of layer ``i-1``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.hyper import ForwardSimulator
        >>> from disc_modules.keys import ACTIVATIONS_KEY, PARAM_TOKENS_KEY
        >>> from disc_modules.keys import TASK_EMBED_KEY, TASK_MASK_KEY
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> td = TensorDict(
        ...     {
        ...         PARAM_TOKENS_KEY: {"0": torch.randn(2, 8, 16), "1": torch.randn(2, 2, 16)},
        ...         TASK_EMBED_KEY: torch.randn(2, 5, 16),
        ...         TASK_MASK_KEY: torch.ones(2, 5, dtype=torch.bool),
        ...     },
        ...     batch_size=[2],
        ... )
        >>> acts = ForwardSimulator(spec, d_model=16, num_heads=2)(td)[ACTIVATIONS_KEY]
        >>> [(z, tuple(tau.shape)) for z, tau in acts.items()]  # a token per neuron of z_0..z_2
        [('0', (2, 3, 16)), ('1', (2, 8, 16)), ('2', (2, 2, 16))]
    """

    def __init__(
        self,
        spec: TargetSpec,
        d_model: int,
        num_heads: int,
        ffn_mult: int = 2,
        dropout: float = 0.0,
        *,
        param_tokens_key: NestedKey = PARAM_TOKENS_KEY,
        task_embed_key: NestedKey = TASK_EMBED_KEY,
        task_mask_key: NestedKey = TASK_MASK_KEY,
        activations_key: NestedKey = ACTIVATIONS_KEY,
    ):
        super().__init__()
        self.num_layers = len(spec.layers)
        self.in_keys = [param_tokens_key, task_embed_key, task_mask_key]
        self.out_keys = [activations_key]
        self.input_queries = nn.Parameter(torch.randn(spec.in_features, d_model) * 0.02)
        self.input_attn = CrossAttention(d_model, num_heads, ffn_mult, dropout=dropout)
        self.layer_attn = nn.ModuleList(
            [CrossAttention(d_model, num_heads, ffn_mult, dropout=dropout) for _ in spec.layers]
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        omega = tensordict.get(self.in_keys[0])
        embed = tensordict.get(self.in_keys[1])  # (B, L, d)
        mask = tensordict.get(self.in_keys[2])  # (B, L)
        batch = embed.shape[0]
        tau = self.input_attn(self.input_queries.expand(batch, -1, -1), embed, key_mask=mask)
        acts = {"0": tau}  # z_0: (B, in_0, d)
        for i, attn in enumerate(self.layer_attn):
            tau = attn(omega.get(str(i)), tau)  # (B, out_i, d)
            acts[str(i + 1)] = tau
        tensordict.set(self.out_keys[0], TensorDict(acts, batch_size=[batch]))
        return tensordict
