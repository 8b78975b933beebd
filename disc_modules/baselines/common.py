"""Shared plumbing of the baselines: same keys, encoders and instruction handling as DISCPolicy."""

from __future__ import annotations

from pathlib import Path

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
        action_dim: A, the action width.
        horizon: H, the action chunk length.

    Examples:
        A subclass supplies :meth:`predict`; the base reads the instruction and the
        observation, runs the text encoder once per distinct instruction and writes
        the chunk and its first action.

        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.baselines.common import EntangledPolicy, masked_mean
        >>> from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY
        >>> from disc_modules.language import FrozenTextEncoder
        >>> from disc_modules.presets import metaworld_obs_config
        >>> from disc_modules.vision import ObservationEncoder
        >>> class LinearPolicy(EntangledPolicy):
        ...     def __init__(self, obs_encoder, text_encoder, action_dim, horizon):
        ...         super().__init__(obs_encoder, text_encoder, action_dim, horizon)
        ...         width = obs_encoder.feature_dim + self.task_dim
        ...         self.head = nn.Linear(width, horizon * action_dim)
        ...
        ...     def predict(self, tokens, mask, features):
        ...         x = torch.cat([features, masked_mean(tokens, mask)], -1)
        ...         return self.head(x).unflatten(-1, (self.horizon, self.action_dim))
        >>> obs_encoder = ObservationEncoder(metaworld_obs_config())
        >>> policy = LinearPolicy(obs_encoder, FrozenTextEncoder.from_config(), 4, horizon=2)
        >>> policy.in_keys, policy.out_keys
        (['language_instruction', ('observation', 'state')], [('vla_action', 'chunk'), 'action'])
        >>> td = TensorDict(
        ...     {
        ...         INSTRUCTION_KEY: ["open the drawer", "push the puck", "open the drawer"],
        ...         STATE_KEY: torch.zeros(3, 39),
        ...     },
        ...     batch_size=[3],
        ... )
        >>> tokens, mask, inverse, features = policy.distinct_inputs(td)
        >>> tokens.shape, inverse.tolist(), features.shape
        (torch.Size([2, 32, 384]), [0, 1, 0], torch.Size([3, 39]))
        >>> with torch.no_grad():
        ...     td = policy(td)
        >>> td[ACTION_CHUNK_KEY].shape, td[ACTION_KEY].shape
        (torch.Size([3, 2, 4]), torch.Size([3, 4]))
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
        #: the registered config that rebuilds this policy (disc_modules.policy_configs;
        #: None when assembled from parts)
        self.policy_config = None

    # ------------------------------------------------------ save / load
    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` (the policy's registered config) and ``model.safetensors``.

        The same format and guarantees as :meth:`DISCPolicy.save_pretrained
        <disc_modules.policy.DISCPolicy.save_pretrained>` (atomic writes, the text
        encoder's fingerprint in the weights' metadata).

        Raises:
            ValueError: the policy was not built from a registered config
                (:func:`disc_modules.policy_configs.policy_from_config`), or it has
                LoRA-parametrized weights.
        """
        from disc_modules.pretrained import write_pretrained

        return write_pretrained(self, directory, _build_baseline)

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, text_encoder: FrozenTextEncoder | None = None
    ) -> EntangledPolicy:
        """Load a policy of this class saved by :meth:`save_pretrained`, in eval mode.

        Args:
            directory: the save_pretrained directory.
            text_encoder: the encoder it was trained with (``None``: the packaged
                MiniLM, allowed only when it was trained with it).

        Raises:
            disc_modules.io.PolicyFileError: an invalid directory, another policy than
                ``cls``, another text encoder, or tensors that do not fit the config.
        """
        from disc_modules.policy_file import PolicyFileError
        from disc_modules.pretrained import read_pretrained

        policy = read_pretrained(Path(directory), text_encoder, _build_baseline)
        if not isinstance(policy, cls):
            raise PolicyFileError(
                f"{directory} holds a {type(policy).__name__}, not a {cls.__name__}; load it "
                "with disc_modules.load_pretrained."
            )
        return policy.eval()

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


def _build_baseline(config, text_encoder: FrozenTextEncoder):
    """A new policy of a baseline config (each has ``build``); DISC's config has none."""
    if not hasattr(config, "build"):
        from disc_modules.policy_file import PolicyFileError

        raise PolicyFileError(
            f"the directory holds a {config.policy!r} policy; load it with "
            "disc_modules.load_pretrained or DISCPolicy.from_pretrained."
        )
    return config.build(text_encoder)
