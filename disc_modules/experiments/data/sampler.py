"""Task-grouped sampling: K tasks x M transitions, so the hypernetwork runs K times per step."""

from __future__ import annotations

from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import Sampler

__all__ = ["TaskGroupedSampler"]


class TaskGroupedSampler(Sampler):
    """Samples ``tasks_per_batch`` distinct tasks, then ``batch_size / tasks_per_batch``
    transitions uniformly within each.

    One weight generation per task per step needs batches grouped by task.
    TorchRL 0.15's ``PromptGroupSampler(num_groups=K, group_key="task_id")`` draws
    the same layout (K distinct groups, batch / K items each; within a group without
    replacement, here with), but it builds its group index from ``storage[:]``
    (``data/replay_buffers/samplers/llm.py``, ``_maybe_build_index``), which reads
    every entry of the storage, images included, into memory: that defeats the
    memory-mapped store (:mod:`disc_modules.experiments.data.memmap_store`). This sampler is
    given the ``task_id`` column alone. Draws use the global torch RNG, so a
    checkpointed RNG state resumes the same batches.

    Args:
        task_ids: ``(N,)`` task of each stored transition (storage order).
        tasks_per_batch: K; capped at the number of tasks present.

    The returned indices are grouped: rows ``[k*M, (k+1)*M)`` share a task.
    """

    def __init__(self, task_ids: torch.Tensor, tasks_per_batch: int):
        super().__init__()
        if tasks_per_batch < 1:
            raise ValueError(f"tasks_per_batch must be >= 1, got {tasks_per_batch}.")
        task_ids = task_ids.reshape(-1).long().cpu()
        order = torch.argsort(task_ids, stable=True)
        present, counts = torch.unique(task_ids, return_counts=True)
        self._order = order
        self._present = present
        self._counts = counts
        self._starts = torch.cumsum(counts, 0) - counts
        self.tasks_per_batch = min(tasks_per_batch, present.numel())

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        k = self.tasks_per_batch
        if batch_size % k:
            raise ValueError(f"batch_size={batch_size} must be a multiple of tasks_per_batch={k}.")
        if len(storage) != self._order.numel():
            raise RuntimeError(
                f"TaskGroupedSampler was built for {self._order.numel()} transitions, storage holds {len(storage)}."
            )
        m = batch_size // k
        chosen = torch.randperm(self._present.numel())[:k]  # (K,)
        offsets = (torch.rand(k, m) * self._counts[chosen].unsqueeze(1)).long()  # (K, M)
        index = self._order[self._starts[chosen].unsqueeze(1) + offsets].reshape(-1)
        return index, {}

    def _empty(self) -> None:
        pass

    def dumps(self, path) -> None:  # stateless between draws: nothing to write
        ...

    def loads(self, path) -> None: ...

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return None
