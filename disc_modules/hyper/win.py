"""Weight Initialization Network (WIN): task tokens -> first parameters theta^(0)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.layers import CrossAttention, RowDecoder, num_row_tokens
from disc_modules.keys import PARAMS_KEY, TASK_EMBED_KEY, TASK_MASK_KEY
from disc_modules.target import TargetSpec

__all__ = ["WeightInitNetwork"]


class WeightInitNetwork(TensorDictModuleBase):
    """Generates the initial target parameters from the task tokens.

    One learned query token per parameter row (per layer, with a layer
    embedding) goes through a ``num_layers`` transformer decoder whose
    cross-attention reads the task tokens; each row token is decoded to its
    row values ``delta``. The parameters are a learned base modulated
    element-wise, in fp32: ``theta0 = base * (1 + delta)`` (the authors multiply the
    generated weights by a learned base; the ``1 +`` keeps the first
    generations at the target's default initialisation).

    Args:
        spec: the target layout.
        d_model: token width d.
        num_heads: attention heads.
        num_layers: decoder layers (paper: 4).
        ffn_mult: feed-forward width in multiples of d.
        self_attention: let row queries attend to each other (a full
            transformer decoder). ``False`` keeps only cross-attention, which
            is cheaper for targets with thousands of rows.
        dropout: dropout inside the decoder.
        init_scale: scale of the decoders' initial output projection.
        rows_per_token: parameter rows per query token ``g`` (1: one per row, the
            paper's); see :class:`~disc_modules.hyper.layers.RowDecoder`.

    Keyword Args:
        task_embed_key: input ``(B, L, d)`` task embedding.
        task_mask_key: input ``(B, L)`` bool mask.
        params_key: output parameter TensorDict, batch ``[B]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.hyper import WeightInitNetwork
        >>> from disc_modules.keys import PARAMS_KEY, TASK_EMBED_KEY, TASK_MASK_KEY
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> win = WeightInitNetwork(spec, d_model=16, num_heads=2, num_layers=1)
        >>> tasks = TensorDict(  # 2 instructions of 5 tokens, already projected to d = 16
        ...     {
        ...         TASK_EMBED_KEY: torch.randn(2, 5, 16),
        ...         TASK_MASK_KEY: torch.ones(2, 5, dtype=torch.bool),
        ...     },
        ...     batch_size=[2],
        ... )
        >>> params = win(tasks)[PARAMS_KEY]  # one parameter set per instruction
        >>> params["0", "weight"].shape, params["2", "bias"].shape
        (torch.Size([2, 8, 3]), torch.Size([2, 2]))
        >>> spec.apply(params, torch.randn(2, 3)).shape  # row k runs with task k's parameters
        torch.Size([2, 2])
        >>> base = WeightInitNetwork(spec, 16, 2, num_layers=1, init_scale=0.0)(tasks)[PARAMS_KEY]
        >>> torch.equal(base["0", "weight"][0], base["0", "weight"][1])  # theta0 = the base
        True
    """

    def __init__(
        self,
        spec: TargetSpec,
        d_model: int,
        num_heads: int,
        num_layers: int = 4,
        ffn_mult: int = 2,
        self_attention: bool = True,
        dropout: float = 0.0,
        init_scale: float = 0.1,
        rows_per_token: int = 1,
        *,
        task_embed_key: NestedKey = TASK_EMBED_KEY,
        task_mask_key: NestedKey = TASK_MASK_KEY,
        params_key: NestedKey = PARAMS_KEY,
    ):
        super().__init__()
        self.spec = spec
        self.in_keys = [task_embed_key, task_mask_key]
        self.out_keys = [params_key]
        self.num_tokens = [num_row_tokens(lay.out_features, rows_per_token) for lay in spec.layers]
        self.row_queries = nn.ParameterList(
            [nn.Parameter(torch.randn(n, d_model) * 0.02) for n in self.num_tokens]
        )
        self.layer_embed = nn.Parameter(torch.randn(len(spec.layers), d_model) * 0.02)
        if self_attention:
            layer = nn.TransformerDecoderLayer(
                d_model,
                num_heads,
                ffn_mult * d_model,
                dropout,
                batch_first=True,
                norm_first=True,
                activation="gelu",
            )
            self.decoder = nn.TransformerDecoder(layer, num_layers)
            self.cross = None
        else:
            self.decoder = None
            self.cross = nn.ModuleList(
                [
                    CrossAttention(d_model, num_heads, ffn_mult, dropout=dropout)
                    for _ in range(num_layers)
                ]
            )
        self.out_norm = nn.LayerNorm(d_model)
        self.decoders = nn.ModuleList(
            [
                RowDecoder(lay, d_model, init_scale=init_scale, rows_per_token=rows_per_token)
                for lay in spec.layers
            ]
        )
        base = spec.init_params(1)[0]
        self.base = nn.ParameterList(
            [nn.Parameter(base.get(k).clone()) for k in self._param_keys()]
        )

    def _param_keys(self) -> list[tuple[str, ...]]:
        return self.spec.param_keys()

    def compile_core(self, **kwargs) -> None:
        """``torch.compile`` :meth:`param_values`, the tensor-only part of the forward
        (``TrainConfig.compile``, :func:`~disc_modules.experiments.train.trainer.compile_policy`).

        Its graph fuses the element-wise passes over the generated rows (the decode scale,
        the slices, ``base * (1 + delta)`` and their backward) around the matmuls; the
        TensorDict around it stays eager, as compiling through TensorDict ops cost minutes
        of tracing here. The unbound method is compiled, so a copy of the module runs its
        own weights (the graph guards on the module and recompiles for a copy).

        Args:
            **kwargs: passed to ``torch.compile``.
        """
        self._compiled_values = torch.compile(type(self).param_values, **kwargs)

    def param_values(self, embed: torch.Tensor, mask: torch.Tensor) -> list[torch.Tensor]:
        """The generated parameters as tensors, in ``spec.param_keys()`` order.

        Args:
            embed: ``(B, L, d)`` task tokens.
            mask: ``(B, L)`` bool, ``True`` = real token.

        Returns:
            ``(B, out, in)`` weights and ``(B, out)`` biases, fp32.
        """
        batch = embed.shape[0]
        queries = torch.cat(
            [q + self.layer_embed[i] for i, q in enumerate(self.row_queries)], 0
        )  # (N_tokens, d)
        x = queries.unsqueeze(0).expand(batch, -1, -1)  # (B, N_tokens, d)
        if self.decoder is not None:
            for layer in self.decoder.layers:
                x = _decoder_layer(layer, x, embed, mask)
        else:
            for block in self.cross:
                x = block(x, embed, key_mask=mask)
        x = self.out_norm(x)
        rows = [dec(t) for dec, t in zip(self.decoders, x.split(self.num_tokens, 1))]
        # Parameter arithmetic in fp32 whatever the autocast context: in bf16,
        # 1 + delta rounds to 1 for |delta| < 2^-8 and every task would start alike.
        with torch.autocast(embed.device.type, enabled=False):
            delta = self.spec.row_values([r.float() for r in rows])
            return [base * (1.0 + d) for base, d in zip(self.base, delta)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        embed = tensordict.get(self.in_keys[0])  # (B, L, d)
        mask = tensordict.get(self.in_keys[1])  # (B, L)
        compiled = getattr(self, "_compiled_values", None)
        values = compiled(self, embed, mask) if compiled else self.param_values(embed, mask)
        tensordict.set(self.out_keys[0], self.spec.params_from_values(values))
        return tensordict


def _decoder_layer(
    layer: nn.TransformerDecoderLayer, x: torch.Tensor, memory: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """``layer(x, memory, memory_key_padding_mask=~mask)`` (pre-norm), on scaled dot-product
    attention.

    The same function of the same weights as the module's own forward (tested), which
    on the inference path runs ``nn.MultiheadAttention``'s native kernel: that kernel
    materialises the ``(B, H, N_rows, N_rows)`` score matrix of the row self-attention
    (the paper preset: 4 x 1,336^2 floats per instruction), so a batch of instructions
    fell out of cache and cost more per instruction than one. ``F.scaled_dot_product_attention``
    runs a fused (flash) kernel on CPU and GPU that never holds the whole matrix.

    Args:
        layer: a ``norm_first=True`` decoder layer.
        x: row tokens ``(B, N_rows, d)``.
        memory: task tokens ``(B, L, d)``.
        mask: ``(B, L)`` bool, ``True`` = real token.

    Returns:
        ``(B, N_rows, d)``.
    """
    if not layer.norm_first or not layer.self_attn.batch_first:
        raise ValueError("_decoder_layer computes a norm_first, batch_first decoder layer only.")
    train = layer.training
    attn, cross = layer.self_attn, layer.multihead_attn
    d, heads = x.shape[-1], attn.num_heads

    def split(t: torch.Tensor) -> torch.Tensor:  # (B, S, d) -> (B, H, S, d/H)
        return t.unflatten(-1, (heads, d // heads)).transpose(1, 2)

    def merge(t: torch.Tensor) -> torch.Tensor:  # (B, H, S, d/H) -> (B, S, d)
        return t.transpose(1, 2).flatten(-2)

    h = layer.norm1(x)
    q, k, v = F.linear(h, attn.in_proj_weight, attn.in_proj_bias).chunk(3, -1)
    a = F.scaled_dot_product_attention(
        split(q), split(k), split(v), dropout_p=attn.dropout if train else 0.0
    )
    x = x + layer.dropout1(attn.out_proj(merge(a)))
    h = layer.norm2(x)
    w, b = cross.in_proj_weight, cross.in_proj_bias
    q = F.linear(h, w[:d], b[:d])
    k, v = F.linear(memory, w[d:], b[d:]).chunk(2, -1)
    a = F.scaled_dot_product_attention(
        split(q), split(k), split(v), attn_mask=mask[:, None, None, :],
        dropout_p=cross.dropout if train else 0.0,
    )  # fmt: skip
    x = x + layer.dropout2(cross.out_proj(merge(a)))
    h = layer.norm3(x)
    return x + layer.dropout3(layer.linear2(layer.dropout(layer.activation(layer.linear1(h)))))
