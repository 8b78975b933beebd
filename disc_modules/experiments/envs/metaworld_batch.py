"""Many seeded Meta-World envs as one TorchRL env, stepped in one loop.

An evaluation steps 20 held-out configurations of a task together (the few-shot
recipe) or one env per task (ML45: 45). Through TorchRL's ``SerialEnv`` each
sub-env step goes through its own ``GymWrapper`` and ``TransformedEnv``
(renaming, instruction, init flag: a TensorDict built, cloned and stacked per
sub-env), which costs here about twice the simulation itself
(``python benchmarks/env_batch.py``). :class:`MetaWorldBatchEnv` is one
``EnvBase`` of batch ``[N]`` that steps the N gymnasium envs
(:class:`~disc_modules.experiments.envs.torchrl_metaworld.SeededMetaWorld`) in a Python loop
and writes each output key once, as a stacked tensor. Hand-written because
TorchRL's own batched path for gymnasium (``GymWrapper`` over a gymnasium
``VectorEnv``) resets finished envs automatically, and an evaluation must stop
each one at its first success and hold it until the round ends.

The envs, keys, dtypes, shapes and values are those of ``N`` envs built by
:func:`~disc_modules.experiments.envs.torchrl_metaworld.make_torchrl_env` in a ``SerialEnv``:
observations ``("observation", "state")``, ``"language_instruction"`` (episode
``k`` of env ``i`` takes its instruction ``k mod n``), ``"success"`` (and
``"achieved"`` / ``"lifted"`` on the shared scene), ``"is_init"``, ``"reward"``,
``"done"`` / ``"terminated"`` / ``"truncated"``; partial steps (``"_step"``) and
partial resets (``"_reset"``) leave the other envs as they are. A test rolls
both out on the same actions and compares every key.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from disc_modules.keys import ACTION_KEY, INSTRUCTION_KEY, STATE_KEY

__all__ = ["MetaWorldBatchEnv", "INFO_KEYS"]

#: info entries each env reports, by whether its suite reports placements (shared scene)
INFO_KEYS = {False: ("success",), True: ("success", "achieved", "lifted")}
_INFO_DTYPES = {"success": torch.float32, "achieved": torch.int64, "lifted": torch.int64}
_DONE_KEYS = ("done", "terminated", "truncated")


class MetaWorldBatchEnv(EnvBase):
    """``N`` gymnasium Meta-World envs stepped together as one TorchRL env ``[N]``.

    Args:
        gym_envs: the ``SeededMetaWorld`` envs (state observations, no video,
            expert state or diagnostics), all of one suite (one state size).
        instructions: per env, the instructions its episodes cycle through.
        device: device of the output tensors (the simulation runs on the CPU).

    Raises:
        ValueError: no envs, a count of instruction lists that does not match, an
            empty list, or envs of different state sizes or info entries.
    """

    def __init__(
        self,
        gym_envs: Sequence,
        instructions: Sequence[Sequence[str]],
        device: str | torch.device = "cpu",
    ):
        if not gym_envs:
            raise ValueError("MetaWorldBatchEnv needs at least one env.")
        if len(instructions) != len(gym_envs) or not all(instructions):
            raise ValueError(
                f"MetaWorldBatchEnv needs a non-empty instruction list per env: got "
                f"{len(instructions)} lists for {len(gym_envs)} envs."
            )
        dims = {e.observation_space["mw_state"].shape[0] for e in gym_envs}
        achieved = {e.reports_achieved for e in gym_envs}
        if len(dims) > 1 or len(achieved) > 1:
            raise ValueError(
                f"MetaWorldBatchEnv steps envs of one suite: got state sizes {sorted(dims)} "
                f"and {len(achieved)} kinds of info entries; batch each suite on its own."
            )
        n = len(gym_envs)
        super().__init__(batch_size=torch.Size([n]), device=device)
        self.gym_envs = list(gym_envs)
        self.instructions = [list(i) for i in instructions]
        self.info_keys = INFO_KEYS[achieved.pop()]
        self._episodes = [0] * n  # resets so far, per env: the instruction index
        self._current = [self.instructions[i][0] for i in range(n)]
        state_dim = dims.pop()
        self._make_specs(n, state_dim)
        # the latest per-env values, updated in place by resets and steps
        self._last: dict[str, np.ndarray] = {
            "state": np.zeros((n, state_dim), np.float32),
            **{k: torch.zeros(n, dtype=_INFO_DTYPES[k]).numpy() for k in self.info_keys},
            **{k: np.zeros(n, bool) for k in (*_DONE_KEYS, "is_init")},
        }

    def _make_specs(self, n: int, state_dim: int) -> None:
        observation = Composite(
            {
                STATE_KEY: Unbounded((n, state_dim), dtype=torch.float32),
                INSTRUCTION_KEY: NonTensor(shape=(n,), example_data=self._current[0]),
                "is_init": Categorical(2, (n, 1), dtype=torch.bool),
                **{k: Unbounded((n,), dtype=_INFO_DTYPES[k]) for k in self.info_keys},
            },
            shape=(n,),
        )
        self.observation_spec = observation
        self.action_spec = Bounded(-1.0, 1.0, (n, 4), dtype=torch.float32)
        self.reward_spec = Unbounded((n, 1), dtype=torch.float32)
        self.done_spec = Composite(
            {k: Categorical(2, (n, 1), dtype=torch.bool) for k in _DONE_KEYS}, shape=(n,)
        )

    def _output(self, extra: dict[str, np.ndarray]) -> TensorDictBase:
        """The TensorDict of the current per-env values (``self._last``) plus ``extra``."""
        # copies: self._last is updated in place by later steps (a few small arrays,
        # cheap next to the simulation)
        values = {k: v.copy() for k, v in {**self._last, **extra}.items()}
        out = TensorDict(
            {
                STATE_KEY: torch.from_numpy(values["state"]),
                **{k: torch.from_numpy(values[k]) for k in self.info_keys},
                **{k: torch.from_numpy(values[k]).unsqueeze(-1) for k in _DONE_KEYS},
                "is_init": torch.from_numpy(values["is_init"]).unsqueeze(-1),
            },
            batch_size=self.batch_size,
        )
        if "reward" in values:
            out.set("reward", torch.from_numpy(values["reward"]).unsqueeze(-1))
        out.set(INSTRUCTION_KEY, NonTensorStack.from_list(list(self._current)))
        return out.to(self.device) if self.device is not None else out

    def _record(self, i: int, obs: dict, info: dict) -> None:
        self._last["state"][i] = obs["mw_state"]
        for k in self.info_keys:
            self._last[k][i] = info[k]

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        mask = None if tensordict is None else tensordict.get("_reset", None)
        which = range(n) if mask is None else mask.reshape(n).nonzero().flatten().tolist()
        self._last["is_init"][:] = False
        for i in which:
            obs, info = self.gym_envs[i].reset()
            self._record(i, obs, info)
            texts = self.instructions[i]
            self._current[i] = texts[self._episodes[i] % len(texts)]
            self._episodes[i] += 1
            for k in _DONE_KEYS:
                self._last[k][i] = False
            self._last["is_init"][i] = True
        return self._output({})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.batch_size[0]
        running = tensordict.get("_step", None)
        which = range(n) if running is None else running.reshape(n).nonzero().flatten().tolist()
        actions = tensordict.get(ACTION_KEY).detach().cpu().numpy()
        reward = np.zeros(n, np.float32)
        self._last["is_init"][:] = False
        for i in which:
            obs, r, terminated, truncated, info = self.gym_envs[i].step(actions[i])
            self._record(i, obs, info)
            reward[i] = r
            self._last["terminated"][i] = terminated
            self._last["truncated"][i] = truncated
            self._last["done"][i] = terminated or truncated
        return self._output({"reward": reward})

    def _set_seed(self, seed: int | None) -> None:
        """Configurations come from each env's seed list; there is nothing else to seed."""

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the gymnasium envs (a closed env is not restarted: build a new one)."""
        if not self.is_closed:
            for env in self.gym_envs:
                env.close()
        super().close(raise_if_closed=raise_if_closed)
