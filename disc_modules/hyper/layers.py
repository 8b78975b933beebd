"""Shared neural pieces of the hypernetwork: cross-attention and row (de)tokenizers."""

from __future__ import annotations

import math

import torch
from torch import nn

from disc_modules.target import LinearLayout

__all__ = ["CrossAttention", "RowEncoder", "RowDecoder", "check_task_inputs"]


class CrossAttention(nn.Module):
    """One pre-norm cross-attention layer with a feed-forward block.

    ``out = q + Attn(LN(q), LN(k), LN(v)); out = out + FFN(LN(out))``.

    Args:
        d_model: token width d.
        num_heads: attention heads (d must divide by it).
        ffn_mult: hidden width of the feed-forward block, in multiples of d.
        separate_value: values come from a different sequence than keys (used
            by the backward simulator's chain rule); gets its own LayerNorm.
        dropout: attention / FFN dropout.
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
        self.norm_q = nn.LayerNorm(d_model)
        self.norm_k = nn.LayerNorm(d_model)
        self.norm_v = nn.LayerNorm(d_model) if separate_value else None
        self.attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout, batch_first=True)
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
        k = self.norm_k(key)
        if self.norm_v is not None:
            if value is None:
                raise ValueError(
                    "This CrossAttention was built with separate_value=True: pass value."
                )
            v = self.norm_v(value)
        else:
            v = k
        pad = None if key_mask is None else ~key_mask
        attended, _ = self.attn(self.norm_q(query), k, v, key_padding_mask=pad, need_weights=False)
        x = query + attended
        return x + self.ffn(self.norm_ff(x))


class RowEncoder(nn.Module):
    """Encodes a layer's parameter rows into one token per row (output neuron).

    Rows are scaled by ``sqrt(in_features)`` so that default-initialised weights
    reach the encoder at unit scale, embedded chunk by chunk, and merged.

    Args:
        layout: the layer's token layout.
        d_model: token width.
    """

    def __init__(self, layout: LinearLayout, d_model: int):
        super().__init__()
        self.scale = math.sqrt(layout.in_features)
        self.embed = nn.Linear(layout.chunk_size, d_model)
        self.merge = (
            nn.Linear(layout.num_chunks * d_model, d_model) if layout.num_chunks > 1 else None
        )
        self.norm = nn.LayerNorm(d_model)

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        """``(B, out, chunks, chunk_size)`` rows -> ``(B, out, d)`` tokens."""
        tokens = self.embed(rows * self.scale)  # (B, out, chunks, d)
        if self.merge is not None:
            tokens = self.merge(tokens.flatten(-2))
        else:
            tokens = tokens.squeeze(-2)
        return self.norm(tokens)


class RowDecoder(nn.Module):
    """Decodes one token per row into the row's values (the inverse of :class:`RowEncoder`).

    Each row token is expanded into ``num_chunks`` tokens with a learned chunk
    embedding, normalised and projected to ``chunk_size`` values; the result is
    divided by ``sqrt(in_features)`` so unit-scale outputs are weight-scale.

    Args:
        layout: the layer's token layout.
        d_model: token width.
        init_scale: multiplies the output projection's default init (small
            values make the first generated parameters close to the base).
    """

    def __init__(self, layout: LinearLayout, d_model: int, init_scale: float = 1.0):
        super().__init__()
        self.scale = 1.0 / math.sqrt(layout.in_features)
        self.chunk_embed = (
            nn.Parameter(torch.randn(layout.num_chunks, d_model) * 0.02)
            if layout.num_chunks > 1
            else None
        )
        self.norm = nn.LayerNorm(d_model)
        self.proj = nn.Linear(d_model, layout.chunk_size)
        with torch.no_grad():
            self.proj.weight.mul_(init_scale)
            self.proj.bias.mul_(init_scale)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """``(B, out, d)`` tokens -> ``(B, out, chunks, chunk_size)`` rows."""
        x = tokens.unsqueeze(-2)  # (B, out, 1, d)
        if self.chunk_embed is not None:
            x = x + self.chunk_embed  # (B, out, chunks, d)
        return self.proj(self.norm(x)) * self.scale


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
