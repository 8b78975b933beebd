"""Success-rate evaluation through TorchRL's ``Evaluator`` over a batched env.

Every task gets one sub-env of a ``SerialEnv`` (or ``ParallelEnv``); each
rollout of ``Evaluator.evaluate_episodes`` yields exactly one episode per
sub-env, and a sub-env's ``k``-th reset uses its ``k``-th configuration seed,
so episode ``k`` of task ``t`` always starts from the same configuration.
Action chunks are executed by temporal ensembling (as the authors) or by
taking each chunk's first action.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv

from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY

__all__ = ["TemporalEnsemble", "EvalConfig", "evaluate_tasks", "summarize"]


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


@dataclass
class EvalConfig:
    """Evaluation settings.

    Attributes:
        episodes_per_task: episodes per task (paper: 20).
        max_steps: step limit of an episode (Meta-World: 500; LIBERO-90: 400).
        chunk_mode: ``"ensemble"`` (temporal ensembling, as the authors) or
            ``"first"`` (each step's first chunk action).
        ensemble_decay: the ensembling weight exponent (see :class:`TemporalEnsemble`).
        num_workers: ``1`` steps all tasks' envs in this process
            (``SerialEnv``); more uses a ``ParallelEnv`` with one process per task.
    """

    episodes_per_task: int = 20
    max_steps: int = 500
    chunk_mode: str = "ensemble"
    ensemble_decay: float = 0.01
    num_workers: int = 1


def evaluate_tasks(
    policy: TensorDictModuleBase,
    env_fns: list[Callable[[], EnvBase]],
    tasks: list[str],
    config: EvalConfig,
    progress: bool = True,
) -> dict:
    """Roll out ``policy`` on one env per task and count successes.

    Args:
        policy: a TensorDict actor writing ``("vla_action","chunk")`` and ``"action"``.
        env_fns: one factory per task; each env must end an episode at its
            first success (``terminated``) and cycle through its own seeds.
        tasks: task names, aligned with ``env_fns``.
        config: :class:`EvalConfig`.

    Returns:
        ``{"per_task": {task: {"success", "episodes", "mean_length", "outcomes"}}, "seconds"}``
        (``outcomes``: 1/0 per episode, in configuration order).
    """
    from torchrl.collectors import Evaluator
    from tqdm.auto import tqdm

    if config.chunk_mode not in ("ensemble", "first"):
        raise ValueError(f"chunk_mode must be 'ensemble' or 'first', got {config.chunk_mode!r}.")
    env_cls = ParallelEnv if config.num_workers > 1 else SerialEnv
    env = env_cls(len(env_fns), env_fns)
    actor = (
        TemporalEnsemble(policy, config.ensemble_decay)
        if config.chunk_mode == "ensemble"
        else policy
    )
    policy.eval()
    start = time.perf_counter()
    lengths: list[torch.Tensor] = []
    successes: list[torch.Tensor] = []
    evaluator = Evaluator(env, actor, num_trajectories=len(env_fns), max_steps=config.max_steps)
    try:
        with torch.inference_mode():
            for _ in tqdm(
                range(config.episodes_per_task), desc="eval", unit="round", disable=not progress
            ):
                if isinstance(actor, TemporalEnsemble):
                    actor.reset_history()
                episodes = evaluator.evaluate_episodes()
                order = torch.argsort(episodes["env_index"])
                length = episodes["episode_length"][order]
                # envs terminate at the first success; anything else runs to the limit (truncated)
                successes.append(~episodes["truncated"][order])
                lengths.append(length)
    finally:
        evaluator.shutdown()
        env.close()
    success = torch.stack(successes).float()  # (episodes, tasks)
    length = torch.stack(lengths).float()
    per_task = {
        task: {
            "success": float(success[:, i].mean()),
            "episodes": int(success.shape[0]),
            "mean_length": float(length[:, i].mean()),
            # per-episode outcome in configuration order: paired tests across policies
            "outcomes": success[:, i].int().tolist(),
        }
        for i, task in enumerate(tasks)
    }
    return {"per_task": per_task, "seconds": time.perf_counter() - start}


def summarize(per_task: dict, categories: dict[str, str]) -> dict:
    """Mean success per category (tasks weighted equally) and overall."""
    by_cat: dict[str, list[float]] = {}
    for task, row in per_task.items():
        by_cat.setdefault(categories[task], []).append(row["success"])
    return {
        "per_category": {
            c: {"success": sum(v) / len(v), "tasks": len(v)} for c, v in sorted(by_cat.items())
        },
        "overall": sum(r["success"] for r in per_task.values()) / max(1, len(per_task)),
    }
