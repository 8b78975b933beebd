"""Shared neural pieces of the hypernetwork: cross-attention and row (de)tokenizers."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from disc_modules.target import LinearLayout

__all__ = ["CrossAttention", "RowEncoder", "RowDecoder", "check_task_inputs", "num_row_tokens"]


class CrossAttention(nn.Module):
    """One pre-norm cross-attention layer with a feed-forward block.

    ``out = q + Attn(LN(q), LN(k), LN(v)); out = out + FFN(LN(out))``.

    The attention is written on ``F.scaled_dot_product_attention`` with one
    fused key/value projection rather than ``nn.MultiheadAttention``: the
    latter transposes batch-first inputs to sequence-first and back and splits
    its packed projection on every call, which cost ~2,000 tensor copies per
    DISC training step (profiled, docs/benchmarks.md).

    Args:
        d_model: token width d.
        num_heads: attention heads (d must divide by it).
        ffn_mult: hidden width of the feed-forward block, in multiples of d.
        separate_value: values come from a different sequence than keys (used
            by the backward simulator's chain rule); gets its own LayerNorm and
            projection.
        dropout: attention / FFN dropout.

    Examples:
        >>> import torch
        >>> from disc_modules.hyper import CrossAttention
        >>> attn = CrossAttention(d_model=16, num_heads=2)
        >>> query, key = torch.randn(2, 5, 16), torch.randn(2, 7, 16)
        >>> mask = torch.ones(2, 7, dtype=torch.bool)
        >>> mask[1, 4:] = False  # the second sequence has 4 real tokens, then padding
        >>> out = attn(query, key, key_mask=mask)
        >>> out.shape
        torch.Size([2, 5, 16])
        >>> padded = key.clone()
        >>> padded[1, 4:] = 100.0  # whatever the padding holds
        >>> torch.allclose(attn(query, padded, key_mask=mask), out)
        True
        >>> CrossAttention(16, 2, separate_value=True)(query, key)
        Traceback (most recent call last):
          ...
        ValueError: This CrossAttention was built with separate_value=True: pass value.
    """

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        ffn_mult: int = 2,
        separate_value: bool = False,
        dropout: float = 0.0,
    ):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model={d_model} is not divisible by num_heads={num_heads}.")
        self.num_heads = num_heads
        self.dropout = dropout
        self.norm_q = nn.LayerNorm(d_model)
        self.norm_k = nn.LayerNorm(d_model)
        self.q_proj = nn.Linear(d_model, d_model)
        if separate_value:
            self.norm_v = nn.LayerNorm(d_model)
            self.k_proj = nn.Linear(d_model, d_model)
            self.v_proj = nn.Linear(d_model, d_model)
            self.kv_proj = None
        else:
            self.norm_v = self.k_proj = self.v_proj = None
            self.kv_proj = nn.Linear(d_model, 2 * d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.norm_ff = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(
            nn.Linear(d_model, ffn_mult * d_model),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(ffn_mult * d_model, d_model),
        )

    def forward(
        self,
        query: torch.Tensor,
        key: torch.Tensor,
        value: torch.Tensor | None = None,
        key_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attend from ``query`` to ``key`` / ``value``.

        Args:
            query: ``(B, Q, d)``.
            key: ``(B, S, d)``.
            value: ``(B, S, d)``; required iff ``separate_value``.
            key_mask: ``(B, S)`` bool, ``True`` = real token; padding is ignored.

        Returns:
            ``(B, Q, d)``.
        """
        b, q_len, d = query.shape
        s_len, h = key.shape[1], self.num_heads
        q = self.q_proj(self.norm_q(query)).view(b, q_len, h, d // h).transpose(1, 2)
        if self.kv_proj is not None:
            kv = self.kv_proj(self.norm_k(key)).view(b, s_len, 2, h, d // h)
            k, v = kv.permute(2, 0, 3, 1, 4).unbind(0)  # 2 x (B, H, S, d/H)
        else:
            if value is None:
                raise ValueError(
                    "This CrossAttention was built with separate_value=True: pass value."
                )
            k = self.k_proj(self.norm_k(key)).view(b, s_len, h, d // h).transpose(1, 2)
            v = self.v_proj(self.norm_v(value)).view(b, s_len, h, d // h).transpose(1, 2)
        mask = None if key_mask is None else key_mask[:, None, None, :]  # (B, 1, 1, S)
        attended = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )  # (B, H, Q, d/H)
        x = query + self.out_proj(attended.transpose(1, 2).reshape(b, q_len, d))
        return x + self.ffn(self.norm_ff(x))


def num_row_tokens(out_features: int, rows_per_token: int = 1) -> int:
    """Tokens for a layer of ``out_features`` rows at ``rows_per_token`` rows each (rounded up)."""
    if rows_per_token < 1:
        raise ValueError(f"rows_per_token must be >= 1, got {rows_per_token}.")
    return -(-out_features // rows_per_token)


class RowEncoder(nn.Module):
    """Encodes a layer's parameter rows into tokens: one per ``rows_per_token`` rows.

    Rows are scaled by ``sqrt(in_features)`` so that default-initialised weights
    reach the encoder at unit scale, embedded chunk by chunk, merged and
    normalised. The LayerNorm makes the token blind to the row's overall
    scale, so the log of the row's RMS is added back as a feature: the
    refinement can tell a row that grew from one that shrank.

    With ``rows_per_token = g > 1`` the ``g`` row embeddings of consecutive
    rows are concatenated and projected to one token (``g d -> d``, its own
    weights per slot), so the simulators attend over ``g`` times fewer tokens
    (attention cost falls ``g^2``-fold). A last group short of ``g`` rows is
    padded with zero embeddings.

    Args:
        layout: the layer's token layout.
        d_model: token width.
        rows_per_token: rows per token ``g`` (1: one token per output neuron, the paper's).

    Examples:
        >>> from torch import nn
        >>> from disc_modules.hyper import RowEncoder
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 10), nn.ReLU(), nn.Linear(10, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> rows = spec.to_rows(spec.init_params(batch_size=2))[0]  # layer 0: 10 rows of 3 + 1
        >>> rows.shape
        torch.Size([2, 10, 1, 4])
        >>> RowEncoder(spec.layers[0], d_model=16)(rows).shape  # a token per row
        torch.Size([2, 10, 16])
        >>> RowEncoder(spec.layers[0], d_model=16, rows_per_token=4)(rows).shape  # ceil(10 / 4)
        torch.Size([2, 3, 16])
    """

    def __init__(self, layout: LinearLayout, d_model: int, rows_per_token: int = 1):
        super().__init__()
        self.scale = math.sqrt(layout.in_features)
        self.row_len = layout.row_len
        self.rows_per_token = rows_per_token
        self.num_tokens = num_row_tokens(layout.out_features, rows_per_token)
        self.embed = nn.Linear(layout.chunk_size, d_model)
        self.merge = (
            nn.Linear(layout.num_chunks * d_model, d_model) if layout.num_chunks > 1 else None
        )
        self.norm = nn.LayerNorm(d_model)
        self.scale_embed = nn.Linear(1, d_model)
        self.group = nn.Linear(rows_per_token * d_model, d_model) if rows_per_token > 1 else None

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        """``(B, out, chunks, chunk_size)`` rows -> ``(B, ceil(out / g), d)`` tokens."""
        scaled = rows * self.scale
        tokens = self.embed(scaled)  # (B, out, chunks, d)
        if self.merge is not None:
            tokens = self.merge(tokens.flatten(-2))
        else:
            tokens = tokens.squeeze(-2)
        # zero padding of the last chunk does not count towards the RMS
        rms = scaled.float().pow(2).sum((-1, -2)).div(self.row_len).add(1e-12).sqrt()  # (B, out)
        tokens = self.norm(tokens) + self.scale_embed(rms.log().unsqueeze(-1).to(tokens.dtype))
        if self.group is None:
            return tokens  # (B, out, d)
        pad = self.num_tokens * self.rows_per_token - tokens.shape[1]
        if pad:
            tokens = F.pad(tokens, (0, 0, 0, pad))  # zero embeddings for the missing rows
        return self.group(tokens.flatten(-2).unflatten(-1, (self.num_tokens, -1)))  # (B, G, d)


class RowDecoder(nn.Module):
    """Decodes row tokens into the rows' values (the inverse of :class:`RowEncoder`).

    The normalised row token is projected to all ``num_chunks * chunk_size``
    values at once, so every chunk of a long row has its own output weights
    (a shared projection would make chunks ``j, j+c, j+2c`` near-copies); the
    result is divided by ``sqrt(in_features)`` so unit-scale outputs are
    weight-scale.

    With ``rows_per_token = g > 1`` each token is first split into ``g`` row
    embeddings by its own projection per slot (``d -> g d``), then each row
    embedding is projected to its values as above; rows past ``out_features``
    (the padding of the last group) are dropped.

    Args:
        layout: the layer's token layout.
        d_model: token width.
        init_scale: multiplies the output projection's default init (small
            values make the first generated parameters close to the base).
        rows_per_token: rows per token ``g``.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from disc_modules.hyper import RowDecoder
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 10), nn.ReLU(), nn.Linear(10, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> layer = spec.layers[0]  # 10 rows of 3 weights + a bias
        >>> RowDecoder(layer, d_model=16)(torch.randn(2, 10, 16)).shape
        torch.Size([2, 10, 1, 4])
        >>> grouped = RowDecoder(layer, d_model=16, rows_per_token=4)
        >>> grouped(torch.randn(2, 3, 16)).shape  # 12 decoded rows, the 2 past 10 dropped
        torch.Size([2, 10, 1, 4])
        >>> silent = RowDecoder(layer, d_model=16, init_scale=0.0)  # starts at zero updates
        >>> silent(torch.randn(2, 10, 16)).abs().max().item()
        0.0
    """

    def __init__(
        self, layout: LinearLayout, d_model: int, init_scale: float = 1.0, rows_per_token: int = 1
    ):
        super().__init__()
        self.scale = 1.0 / math.sqrt(layout.in_features)
        self.chunks = (layout.num_chunks, layout.chunk_size)
        self.out_features = layout.out_features
        self.rows_per_token = rows_per_token
        self.num_tokens = num_row_tokens(layout.out_features, rows_per_token)
        self.norm = nn.LayerNorm(d_model)
        self.ungroup = nn.Linear(d_model, rows_per_token * d_model) if rows_per_token > 1 else None
        self.proj = nn.Linear(d_model, layout.num_chunks * layout.chunk_size)
        with torch.no_grad():
            self.proj.weight.mul_(init_scale)
            self.proj.bias.mul_(init_scale)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """``(B, ceil(out / g), d)`` tokens -> ``(B, out, chunks, chunk_size)`` rows."""
        x = self.norm(tokens)
        if self.ungroup is not None:
            x = self.ungroup(x).unflatten(-1, (self.rows_per_token, -1)).flatten(-3, -2)
            x = x[..., : self.out_features, :]  # (B, out, d)
        return (self.proj(x) * self.scale).unflatten(-1, self.chunks)


def check_task_inputs(tokens: torch.Tensor, mask: torch.Tensor, task_dim: int) -> None:
    """Raise a clear error for malformed task tokens / mask.

    Args:
        tokens: ``(B, L, task_dim)`` text features.
        mask: ``(B, L)`` bool, ``True`` = real token.
        task_dim: the width the hypernetwork was built for.
    """
    if tokens.dim() != 3:
        raise ValueError(f"task_tokens must be (B, L, task_dim), got shape {tuple(tokens.shape)}.")
    if tokens.shape[-1] != task_dim:
        raise ValueError(
            f"task_tokens have width {tokens.shape[-1]} but the hypernetwork was built with "
            f"task_dim={task_dim}; build it with the text encoder's feature size "
            "(e.g. HyperPolicy.build(spec, task_dim=encoder.feature_dim))."
        )
    if mask.shape != tokens.shape[:-1]:
        raise ValueError(
            f"task_mask shape {tuple(mask.shape)} does not match task_tokens {tuple(tokens.shape[:-1])}."
        )
    if mask.dtype != torch.bool:
        raise TypeError(f"task_mask must be bool (True = real token), got {mask.dtype}.")
    if mask.numel() and not bool(mask.any(-1).all()):
        raise ValueError(
            "Every instruction needs at least one unmasked token; got an all-padding row."
        )
    if not bool(torch.isfinite(tokens[mask]).all()):
        raise ValueError(
            "task_tokens hold NaN or inf at unmasked positions; check the text encoder."
        )
