"""Shared plumbing of the baselines: same keys, encoders and instruction handling as DISCPolicy."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY
from disc_modules.language import FrozenTextEncoder
from disc_modules.policy import read_instructions, unique_instructions
from disc_modules.vision import ObservationEncoder

__all__ = ["EntangledPolicy", "masked_mean"]


def masked_mean(tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of the real tokens: ``(B, L, D), (B, L) -> (B, D)``."""
    w = mask.to(tokens.dtype).unsqueeze(-1)
    return (tokens * w).sum(1) / w.sum(1).clamp_min(1.0)


class EntangledPolicy(TensorDictModuleBase):
    """Base of the entangled baselines: language and observation meet in shared weights.

    Subclasses implement :meth:`predict`. Reads and writes the same keys as
    :class:`~disc_modules.policy.DISCPolicy`, so recipes, trainer and evaluation
    treat all policies alike.

    Args:
        obs_encoder: shared observation encoder.
        text_encoder: frozen text encoder (outside the module tree).
        action_dim, horizon: the action chunk shape.
    """

    def __init__(
        self,
        obs_encoder: ObservationEncoder,
        text_encoder: FrozenTextEncoder,
        action_dim: int,
        horizon: int = 8,
        *,
        instruction_key: NestedKey = INSTRUCTION_KEY,
        action_chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
    ):
        super().__init__()
        self.obs_encoder = obs_encoder
        self.__dict__["text_encoder"] = text_encoder  # frozen, not saved, not trained
        self.action_dim, self.horizon = action_dim, horizon
        self.task_dim = text_encoder.feature_dim
        self.instruction_key = instruction_key
        self.in_keys = [instruction_key, *obs_encoder.in_keys]
        self.out_keys = [action_chunk_key, action_key]

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def predict(
        self, tokens: torch.Tensor, mask: torch.Tensor, features: torch.Tensor
    ) -> torch.Tensor:
        """``(N, L, D)`` text tokens, ``(N, L)`` mask, ``(N, F)`` features -> ``(N, H, A)``."""
        raise NotImplementedError

    def distinct_inputs(
        self, flat: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Text tokens ``(K, L, D)`` and mask ``(K, L)`` of the batch's K distinct
        instructions, each row's index into them ``(N,)``, and features ``(N, F)``.

        The text encoder runs once per distinct instruction; padded token vectors are
        zeroed (padding cannot leak).
        """
        n = flat.batch_size[0]
        distinct, inverse = unique_instructions(read_instructions(flat, self.instruction_key, n))
        tokens, mask = self.text_encoder.encode(distinct)
        features = self.obs_encoder(flat.select(*self.obs_encoder.in_keys))
        tokens = tokens.masked_fill(~mask.unsqueeze(-1), 0.0)
        return tokens.to(self.device), mask.to(self.device), inverse.to(self.device), features

    def inputs(self, flat: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-row text tokens ``(N, L, D)``, mask ``(N, L)`` and features ``(N, F)`` of a flat batch."""
        tokens, mask, inverse, features = self.distinct_inputs(flat)
        return tokens[inverse], mask[inverse], features

    def predict_batch(self, flat: TensorDictBase) -> torch.Tensor:
        """The ``(N, H, A)`` chunks of a flat batch: :meth:`predict` on :meth:`inputs`.

        A policy whose language path depends on the instruction alone overrides this
        to run that path once per distinct instruction.
        """
        return self.predict(*self.inputs(flat))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) != 1 else tensordict
        chunk = self.predict_batch(flat).reshape(*batch, self.horizon, self.action_dim)
        tensordict.set(self.out_keys[0], chunk)
        tensordict.set(self.out_keys[1], chunk[..., 0, :])
        return tensordict
