"""Octo-style baseline: one transformer over language tokens, observation tokens and a readout.

Attention follows Octo's block rules (Octo Model Team, 2024, Sec. 3.1; its
``OctoTransformer`` gives the task group ``{"task": CAUSAL}`` and the observation
group ``{"task": CAUSAL, "obs": CAUSAL}``): language tokens attend only to language
tokens, observation tokens to language and observation tokens, and the readout to
everything; no token attends to the readout. The language stream is then a
function of the instruction alone, so :meth:`OctoStylePolicy.predict_batch` runs
it once per *distinct* instruction of the batch (8 in a task-grouped batch of 256)
and only the observation and readout tokens once per sample. ``attention="full"``
is the earlier variant where every token attends to every other (each sample
then runs the whole transformer over its language tokens too).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from tensordict import TensorDictBase
from torch import nn

from disc_modules.baselines.common import EntangledPolicy
from disc_modules.policy_file import OCTO_ATTENTION  # checked in policy files too

__all__ = ["OCTO_ATTENTION", "OctoConfig", "OctoStylePolicy"]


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
    attention: ``"block_causal"`` (Octo's rules, the module docstring; the language
        stream runs once per distinct instruction) or ``"full"`` (every token attends
        to every token: the only variant before December 2026, which the committed
        shared-scene Octo-style results ran).

    Raises:
        ValueError: ``attention`` is not one of :data:`OCTO_ATTENTION`.

    Examples:
        >>> from disc_modules.baselines import OctoConfig
        >>> cfg = OctoConfig(d_model=32, num_layers=1, num_heads=2, obs_tokens=2)
        >>> cfg.attention, cfg.drop_unused_tokens
        ('block_causal', True)
        >>> OctoConfig(attention="causal")
        Traceback (most recent call last):
          ...
        ValueError: OctoConfig.attention='causal': choose one of ('block_causal', 'full').
    """

    d_model: int = 512
    num_layers: int = 8
    num_heads: int = 8
    obs_tokens: int = 4
    drop_unused_tokens: bool = True
    attention: str = "block_causal"

    def __post_init__(self):
        if self.attention not in OCTO_ATTENTION:
            raise ValueError(
                f"OctoConfig.attention={self.attention!r}: choose one of {OCTO_ATTENTION}."
            )


class OctoStylePolicy(EntangledPolicy):
    """``[lang tokens | obs tokens | readout] -> TransformerEncoder -> readout -> chunk head``.

    Language and observations share every transformer weight (concatenation
    conditioning, as Octo); padded language tokens are masked.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules.baselines import OctoConfig, OctoStylePolicy
        >>> from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY
        >>> from disc_modules.language import FrozenTextEncoder
        >>> from disc_modules.presets import metaworld_obs_config
        >>> from disc_modules.vision import ObservationEncoder
        >>> policy = OctoStylePolicy(
        ...     ObservationEncoder(metaworld_obs_config()),
        ...     FrozenTextEncoder.from_config(),
        ...     action_dim=4,
        ...     horizon=2,
        ...     config=OctoConfig(d_model=32, num_layers=1, num_heads=2, obs_tokens=2),
        ... ).eval()
        >>> td = TensorDict(
        ...     {
        ...         INSTRUCTION_KEY: ["open the drawer", "push the puck", "open the drawer"],
        ...         STATE_KEY: torch.randn(3, 39),
        ...     },
        ...     batch_size=[3],
        ... )
        >>> with torch.no_grad():
        ...     chunk = policy(td.clone())[ACTION_CHUNK_KEY]
        >>> chunk.shape, policy(td)[ACTION_KEY].shape
        (torch.Size([3, 2, 4]), torch.Size([3, 4]))

        Cutting the padded text-token columns changes the cost, not the output:

        >>> policy.config.drop_unused_tokens = False
        >>> with torch.no_grad():
        ...     padded = policy(td.clone())[ACTION_CHUNK_KEY]
        >>> torch.allclose(chunk, padded, atol=1e-6)
        True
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
        """Per-row ``(N, L, D)`` tokens, ``(N, L)`` mask, ``(N, F)`` features -> ``(N, H, A)``."""
        if self.config.attention == "block_causal":
            inverse = torch.arange(features.shape[0], device=features.device)
            return self._block_causal(tokens, mask, inverse, features)
        return self._full(tokens, mask, features)

    def predict_batch(self, flat: TensorDictBase) -> torch.Tensor:
        if self.config.attention == "block_causal":
            return self._block_causal(*self.distinct_inputs(flat))
        return super().predict_batch(flat)

    def _drop_unused(self, tokens, mask):
        # Token columns that no row uses (padding up to the encoder's max length: most
        # instructions need 8-15 of its 32) are masked keys whose outputs are dropped, so
        # cutting them changes nothing but the cost: ~2x fewer tokens per sample.
        used = mask.any(0)
        if self.config.drop_unused_tokens and not bool(used.all()):
            tokens, mask = tokens[:, used], mask[:, used]
        return tokens, mask

    def _rest_tokens(self, features):
        """Observation tokens and the readout of each sample: ``(N, O + 1, d)``."""
        n, c = features.shape[0], self.config
        obs = self.obs_proj(features).view(n, c.obs_tokens, c.d_model) + self.type_embed[1]
        readout = self.readout.expand(n, 1, -1) + self.type_embed[2]  # (N, 1, d)
        return torch.cat([obs, readout], 1)

    def _full(self, tokens, mask, features):
        n, c = features.shape[0], self.config
        tokens, mask = self._drop_unused(tokens, mask)
        lang = self.lang_proj(tokens) + self.type_embed[0]  # (N, L, d)
        x = torch.cat([lang, self._rest_tokens(features)], 1)
        keep = torch.cat([mask, mask.new_ones(n, c.obs_tokens + 1)], 1)
        x = self.transformer(x, src_key_padding_mask=~keep)
        return self.head(self.norm(x[:, -1])).unflatten(-1, (self.horizon, self.action_dim))

    def _block_causal(self, tokens, mask, inverse, features):
        """Octo's block rules with the language stream computed once per instruction.

        Args:
            tokens: ``(K, L, D)`` text tokens of the K distinct instructions.
            mask: ``(K, L)`` real-token mask.
            inverse: ``(N,)`` each sample's instruction index in ``[0, K)``.
            features: ``(N, F)`` observation features.
        """
        tokens, mask = self._drop_unused(tokens, mask)
        lang = self.lang_proj(tokens) + self.type_embed[0]  # (K, L, d)
        rest = self._rest_tokens(features)  # (N, R, d), R = O + 1
        # the readout is the last token, and no token attends to it
        n, r, length = rest.shape[0], rest.shape[1], mask.shape[1]
        among_rest = torch.ones(r, r, dtype=torch.bool, device=rest.device)
        among_rest[:-1, -1] = False  # observation tokens do not see the readout
        lang_keep = mask[:, None, None, :]  # (K, 1, 1, L)
        rest_keep = torch.cat(
            [
                mask[inverse][:, None, None, :].expand(n, 1, r, length),
                among_rest.expand(n, 1, r, r),
            ],
            -1,
        )  # (N, 1, R, L + R)
        for layer in self.transformer.layers:
            lang, rest = _block_layer(layer, lang, rest, lang_keep, rest_keep, inverse)
        return self.head(self.norm(rest[:, -1])).unflatten(-1, (self.horizon, self.action_dim))


def _block_layer(layer, lang, rest, lang_keep, rest_keep, inverse):
    """One pre-norm ``nn.TransformerEncoderLayer`` (its own weights) under the block rules.

    Language queries see language keys only; the other tokens see the language keys
    of their sample's instruction (``inverse``) and the keys ``rest_keep`` allows.

    Args:
        layer: a ``norm_first`` ``nn.TransformerEncoderLayer`` with GELU, no dropout.
        lang: ``(K, L, d)`` language stream of the distinct instructions.
        rest: ``(N, R, d)`` observation and readout stream of the samples.
        lang_keep: ``(K, 1, 1, L)`` bool, the language keys each instruction attends to.
        rest_keep: ``(N, 1, R, L + R)`` bool, the keys each sample's tokens attend to.
        inverse: ``(N,)`` each sample's instruction.

    Returns:
        The layer's outputs ``(K, L, d)`` and ``(N, R, d)``.
    """
    attn = layer.self_attn
    heads = attn.num_heads

    def split(x):  # (B, S, d) -> three (B, heads, S, d / heads)
        q, k, v = F.linear(x, attn.in_proj_weight, attn.in_proj_bias).chunk(3, -1)
        return [t.unflatten(-1, (heads, -1)).transpose(1, 2) for t in (q, k, v)]

    ql, kl, vl = split(layer.norm1(lang))
    qr, kr, vr = split(layer.norm1(rest))
    out_l = F.scaled_dot_product_attention(ql, kl, vl, attn_mask=lang_keep)
    keys = torch.cat([kl[inverse], kr], 2)  # (N, heads, L + R, dh)
    values = torch.cat([vl[inverse], vr], 2)
    out_r = F.scaled_dot_product_attention(qr, keys, values, attn_mask=rest_keep)
    lang = lang + attn.out_proj(out_l.transpose(1, 2).flatten(2))
    rest = rest + attn.out_proj(out_r.transpose(1, 2).flatten(2))

    def feed_forward(x):
        return layer.linear2(layer.activation(layer.linear1(layer.norm2(x))))

    return lang + feed_forward(lang), rest + feed_forward(rest)
