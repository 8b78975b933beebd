"""Per-task grouping: pack a flat batch into a padded ``(K, M, D)`` block and back."""

from __future__ import annotations

import torch

__all__ = ["group_by_task", "pack_by_task", "check_task_index"]


def group_by_task(
    task_index: torch.Tensor, num_tasks: int
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Slot positions that pack rows into a padded per-task block.

    Args:
        task_index: ``(N,)`` int64, task of each row, values in ``[0, num_tasks)``.
        num_tasks: K, the number of parameter sets.

    Returns:
        ``(task, slot, max_rows)``: row ``n`` goes to ``block[task[n], slot[n]]``
        of a ``(K, max_rows, ...)`` block (``task`` is ``task_index`` itself).
    """
    counts = torch.bincount(task_index, minlength=num_tasks)  # (K,)
    order = torch.argsort(task_index, stable=True)  # (N,)
    starts = torch.cumsum(counts, 0) - counts  # (K,)
    slot_sorted = (
        torch.arange(task_index.numel(), device=task_index.device) - starts[task_index[order]]
    )
    slot = torch.empty_like(slot_sorted)
    slot[order] = slot_sorted
    return task_index, slot, int(counts.max().item()) if task_index.numel() else 0


def check_task_index(task_index: torch.Tensor, num_rows: int, num_tasks: int) -> torch.Tensor:
    """``task_index`` as a flat int64 tensor, with a clear error when it does not fit.

    Args:
        task_index: ``(N,)`` ints.
        num_rows: N, the observation rows.
        num_tasks: K, the parameter sets.
    """
    task_index = task_index.to(dtype=torch.long).reshape(-1)
    if task_index.numel() != num_rows:
        raise ValueError(
            f"task_index has {task_index.numel()} entries for {num_rows} observation rows."
        )
    if num_rows and (int(task_index.min()) < 0 or int(task_index.max()) >= num_tasks):
        raise IndexError(
            f"task_index values must lie in [0, {num_tasks}), got {task_index.tolist()[:8]}..."
        )
    return task_index


def pack_by_task(
    obs: torch.Tensor, task_index: torch.Tensor, num_tasks: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(N, D)`` rows -> zero-padded ``(K, M, D)`` block plus the positions to unpack.

    Returns:
        ``(block, task, slot)``; ``block[task, slot]`` gives ``obs`` back.
    """
    task, slot, max_rows = group_by_task(task_index, num_tasks)
    block = obs.new_zeros(num_tasks, max_rows, obs.shape[-1])  # (K, M, D)
    block[task, slot] = obs
    return block, task, slot
