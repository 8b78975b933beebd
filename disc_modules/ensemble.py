"""Temporal ensembling: executing a policy's action chunks one step at a time.

A core policy wrapper (it needs no environment): the evaluator, the recipes and the
LeRobot plugin wrap a policy in it. :mod:`disc_modules.evaluate` re-exports it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY

__all__ = ["TemporalEnsemble"]


class TemporalEnsemble(TensorDictModuleBase):
    """Executes action chunks by averaging every chunk's prediction for the current step.

    At each step the wrapped policy predicts a chunk ``(E, H, A)``; the action
    applied is the weighted mean over the last ``H`` chunks of their entry for
    this step, with ACT's weights ``exp(-decay * i)`` (``i = 0`` the oldest).
    History is cleared for sub-envs whose ``"is_init"`` flag (TorchRL's
    ``InitTracker``) is set. TorchRL's ``MultiStepActorWrapper`` executes
    chunks open-loop but does not ensemble, hence this module.

    Args:
        policy: writes ``("vla_action","chunk")``.
        decay: the weight exponent m (ACT / the authors: 0.01). A positive m
            weights the *oldest* prediction highest; a negative one the newest
            (``-0.5``: the newest chunk weighs ``e^3.5 ~ 33`` times the oldest at
            H = 8). Meta-World's handle tasks need the latter: their experts
            alternate lift and back-off every few steps, and near-uniform
            weights average the cycle to zero (docs/metaworld.md).

    Keyword Args:
        chunk_key, action_key, init_key: TensorDict keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from disc_modules.ensemble import TemporalEnsemble
        >>> from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, STATE_KEY
        >>> # a stand-in policy: every entry of its chunk (E, H=2, A=1) is the state
        >>> chunker = TensorDictModule(
        ...     lambda state: state.unsqueeze(-2).expand(-1, 2, -1),
        ...     in_keys=[STATE_KEY],
        ...     out_keys=[ACTION_CHUNK_KEY],
        ... )
        >>> actor = TemporalEnsemble(chunker, decay=0.0)  # decay 0: equal weights
        >>> def step(state, is_init=False):
        ...     td = TensorDict(
        ...         {STATE_KEY: torch.tensor([[state]]), "is_init": torch.tensor([[is_init]])},
        ...         batch_size=[1],
        ...     )
        ...     return actor(td)[ACTION_KEY]
        >>> step(1.0, is_init=True)
        tensor([[1.]])
        >>> step(3.0)  # the mean of both chunks' entries for this step
        tensor([[2.]])
        >>> step(5.0, is_init=True)  # a new episode clears the history
        tensor([[5.]])
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        decay: float = 0.01,
        *,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
        init_key: NestedKey = "is_init",
    ):
        super().__init__()
        self.policy = policy
        self.decay = decay
        self.chunk_key, self.action_key, self.init_key = chunk_key, action_key, init_key
        self.in_keys = list(policy.in_keys) + [init_key]
        self.out_keys = list(dict.fromkeys(list(policy.out_keys) + [action_key]))
        self._history: torch.Tensor | None = None  # (E, H, H, A): [env, age, step-in-chunk]
        self._valid: torch.Tensor | None = None  # (E, H)

    def reset_history(self) -> None:
        self._history = self._valid = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        chunk = tensordict.get(self.chunk_key)  # (*B, H, A)
        batch = chunk.shape[:-2]
        chunk = chunk.reshape(-1, *chunk.shape[-2:])  # (E, H, A)
        e, h, _ = chunk.shape
        if (
            self._history is None
            or self._history.shape[0] != e
            or self._history.device != chunk.device
        ):
            self._history = chunk.new_zeros(e, h, *chunk.shape[1:])
            self._valid = torch.zeros(e, h, dtype=torch.bool, device=chunk.device)
        init = tensordict.get(self.init_key, None)
        if init is not None:
            self._valid[init.reshape(e, -1).any(-1)] = False
        self._history = torch.cat([chunk.unsqueeze(1), self._history[:, :-1]], 1)  # age 0 = newest
        self._valid = torch.cat([torch.ones_like(self._valid[:, :1]), self._valid[:, :-1]], 1)
        ages = torch.arange(h, device=chunk.device)
        candidates = self._history[:, ages, ages]  # (E, H, A): chunk of age j, its entry j
        # ACT weights: oldest prediction i = 0; with ages counted from the newest, i = H - 1 - age
        weights = torch.exp(-self.decay * (h - 1 - ages).float()) * self._valid  # (E, H)
        action = (weights.unsqueeze(-1) * candidates).sum(1) / weights.sum(1, keepdim=True)
        tensordict.set(self.action_key, action.reshape(*batch, -1))
        return tensordict
