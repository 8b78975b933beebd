"""FiLM baseline: an observation MLP whose hidden layers are modulated by the instruction."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from disc_modules.baselines.common import EntangledPolicy, masked_mean

__all__ = ["FiLMConfig", "FiLMPolicy"]


@dataclass
class FiLMConfig:
    """Attributes:
    hidden: trunk width (the size knob).
    depth: FiLM-modulated hidden layers.

    Examples:
        >>> from disc_modules.baselines import FiLMConfig
        >>> FiLMConfig()
        FiLMConfig(hidden=512, depth=4)
        >>> FiLMConfig(hidden=32, depth=2).hidden
        32
    """

    hidden: int = 512
    depth: int = 4


class FiLMPolicy(EntangledPolicy):
    """``h <- relu(W h) * (1 + gamma_l(e)) + beta_l(e)``; shared trunk, language only scales/shifts.

    ``e`` is the masked mean of the frozen text tokens.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules.baselines import FiLMConfig, FiLMPolicy
        >>> from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY
        >>> from disc_modules.language import FrozenTextEncoder
        >>> from disc_modules.presets import metaworld_obs_config
        >>> from disc_modules.vision import ObservationEncoder
        >>> policy = FiLMPolicy(
        ...     ObservationEncoder(metaworld_obs_config()),
        ...     FrozenTextEncoder.from_config(),
        ...     action_dim=4,
        ...     horizon=2,
        ...     config=FiLMConfig(hidden=32, depth=2),
        ... )
        >>> instructions = ["open the drawer", "push the puck"]
        >>> td = TensorDict(
        ...     {INSTRUCTION_KEY: instructions, STATE_KEY: torch.ones(2, 39)}, batch_size=[2]
        ... )
        >>> with torch.no_grad():
        ...     td = policy(td)
        >>> td[ACTION_CHUNK_KEY].shape, td[ACTION_KEY].shape
        (torch.Size([2, 2, 4]), torch.Size([2, 4]))

        The FiLM heads start at zero: before training, the instruction changes nothing.

        >>> chunk = td[ACTION_CHUNK_KEY]
        >>> torch.allclose(chunk[0], chunk[1], atol=1e-6)  # equal up to rounding
        True
    """

    def __init__(
        self, obs_encoder, text_encoder, action_dim, horizon=8, config: FiLMConfig | None = None
    ):
        super().__init__(obs_encoder, text_encoder, action_dim, horizon)
        c = self.config = config or FiLMConfig()
        self.inp = nn.Linear(obs_encoder.feature_dim, c.hidden)
        self.layers = nn.ModuleList([nn.Linear(c.hidden, c.hidden) for _ in range(c.depth)])
        self.film = nn.Linear(self.task_dim, 2 * c.hidden * c.depth)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.head = nn.Linear(c.hidden, horizon * action_dim)

    def predict(self, tokens, mask, features):
        gamma, beta = self.film(masked_mean(tokens, mask)).chunk(2, -1)  # (N, hidden*depth) each
        h = torch.relu(self.inp(features))
        for i, layer in enumerate(self.layers):
            sl = slice(i * self.config.hidden, (i + 1) * self.config.hidden)
            h = torch.relu(layer(h)) * (1 + gamma[:, sl]) + beta[:, sl]
        return self.head(h).unflatten(-1, (self.horizon, self.action_dim))
