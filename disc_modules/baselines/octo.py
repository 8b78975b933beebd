"""Octo-style baseline: one transformer over language tokens, observation tokens and a readout."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from disc_modules.baselines.common import EntangledPolicy

__all__ = ["OctoConfig", "OctoStylePolicy"]


@dataclass
class OctoConfig:
    """Attributes:
    d_model: token width (paper: 512; the size knob).
    num_layers: transformer layers (paper: 8).
    num_heads: attention heads (paper: 8).
    obs_tokens: tokens the observation features are projected into.
    drop_unused_tokens: cut the text-token columns no row of the batch uses (padding)
        before the transformer; the output is the same, the cost lower. ``False`` runs
        all of the encoder's padded length (the earlier behaviour; ``benchmarks/throughput.py``
        row ``octo/padded``).
    """

    d_model: int = 512
    num_layers: int = 8
    num_heads: int = 8
    obs_tokens: int = 4
    drop_unused_tokens: bool = True


class OctoStylePolicy(EntangledPolicy):
    """``[lang tokens | obs tokens | readout] -> TransformerEncoder -> readout -> chunk head``.

    Language and observations share every transformer weight (concatenation
    conditioning, as Octo); padded language tokens are masked.
    """

    def __init__(
        self, obs_encoder, text_encoder, action_dim, horizon=8, config: OctoConfig | None = None
    ):
        super().__init__(obs_encoder, text_encoder, action_dim, horizon)
        c = self.config = config or OctoConfig()
        self.lang_proj = nn.Linear(self.task_dim, c.d_model)
        self.obs_proj = nn.Linear(obs_encoder.feature_dim, c.obs_tokens * c.d_model)
        self.readout = nn.Parameter(torch.randn(1, 1, c.d_model) * 0.02)
        self.type_embed = nn.Parameter(torch.randn(3, c.d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(
            c.d_model,
            c.num_heads,
            4 * c.d_model,
            0.0,
            batch_first=True,
            norm_first=True,
            activation="gelu",
        )
        self.transformer = nn.TransformerEncoder(layer, c.num_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(c.d_model)
        self.head = nn.Linear(c.d_model, horizon * action_dim)

    def predict(self, tokens, mask, features):
        n, c = features.shape[0], self.config
        # Token columns that no row uses (padding up to the encoder's max length: most
        # instructions need 8-15 of its 32) are masked keys whose outputs are dropped, so
        # cutting them changes nothing but the cost: ~2x fewer tokens per sample.
        used = mask.any(0)
        if c.drop_unused_tokens and not bool(used.all()):
            tokens, mask = tokens[:, used], mask[:, used]
        lang = self.lang_proj(tokens) + self.type_embed[0]  # (N, L, d)
        obs = (
            self.obs_proj(features).view(n, c.obs_tokens, c.d_model) + self.type_embed[1]
        )  # (N, O, d)
        readout = self.readout.expand(n, 1, -1) + self.type_embed[2]  # (N, 1, d)
        x = torch.cat([lang, obs, readout], 1)
        keep = torch.cat([mask, mask.new_ones(n, c.obs_tokens + 1)], 1)
        x = self.transformer(x, src_key_padding_mask=~keep)
        return self.head(self.norm(x[:, -1])).unflatten(-1, (self.horizon, self.action_dim))
