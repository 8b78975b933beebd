"""The demo store as one memory-mapped TensorDict, written task by task.

:func:`~disc_modules.experiments.data.storage.read_store` loads every task into RAM and
concatenates them, which is right for state observations (ML45: ~90 MB) and
wrong for image stores: LIBERO-90 at 128 px holds tens of GB. :func:`memmap_store`
writes the same transitions (plus the action chunks, ``task_id`` and the
store-wide ``episode``) into one memory-mapped TensorDict under a scratch
directory, reading each task in blocks of rows, so the process never holds
more than one block of private memory, whatever the store's size. Images stay
``uint8`` on disk and in every sampled batch; the observation encoder scales
them. A replay buffer then samples from the files without copying them
(:func:`disc_modules.experiments.train.trainer.make_replay_buffer` wraps a memory-mapped
TensorDict in TorchRL's ``TensorStorage`` as it is).

Why not TorchRL's ``LazyMemmapStorage`` + ``extend``: ``extend`` takes the
data already in memory (one task at a time would work) but writes through the
storage's own memory map, so every written page stays resident in this
process until the map is closed; writing through a file handle leaves them to
the page cache. Pages a sampled batch touches are mapped (and counted in RSS as
file-backed, reclaimable memory); ``benchmarks/data_scale.py`` reports the
private and the file-backed peaks apart.

The copy is reused while the store's tasks, their manifest entries and the
horizon are unchanged (a resumed run does not rewrite it), and is written into
a temporary directory renamed into place at the end, so an interrupted copy is
never read.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase

from disc_modules.experiments.data.chunks import add_action_chunks
from disc_modules.experiments.data.storage import open_task, tasks_to_read
from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    EPISODE_KEY,
    TASK_ID_KEY,
)

__all__ = ["memmap_store", "is_memory_mapped"]

#: bytes of one key read into memory at a time while copying a task
BLOCK_BYTES = 16 << 20


def memmap_store(
    root: str | Path,
    out_dir: str | Path,
    tasks: list[str] | None = None,
    horizon: int = 8,
    block_bytes: int = BLOCK_BYTES,
) -> tuple[TensorDict, list[str], dict]:
    """The transitions of ``tasks`` as one memory-mapped TensorDict with action chunks.

    The same entries and values as ``add_action_chunks(read_store(root, tasks)[0], horizon)``
    (``task_id`` = position in ``tasks``, ``episode`` unique over tasks), on disk.

    Args:
        root: the demo store.
        out_dir: scratch directory for the copy (e.g. ``<run dir>/buffer``).
        tasks: which tasks, in ``task_id`` order (default: every finished task).
        horizon: H of the action chunks.
        block_bytes: at most this many bytes of one entry are in memory at a time.

    Returns:
        ``(data [N] memory-mapped, tasks, manifest)``.

    Raises:
        FileNotFoundError: no manifest, or a requested task is not finished.
        ValueError: the tasks do not share one layout (the message names the task and entry).
    """
    root, out_dir = Path(root), Path(out_dir)
    tasks, manifest = tasks_to_read(root, tasks)
    # one task mapped at a time: the pages a copy touches leave with its map
    layout, sizes, action_row = None, [], None
    for task in tasks:
        td = open_task(root, task)  # a memory map: nothing read yet
        if layout is None:
            layout, action_row = _layout(td), td.get(ACTION_KEY)[0]
        else:
            _check_same_layout(layout, _layout(td), tasks[0], task)
        sizes.append(td.batch_size[0])
        del td
    final = out_dir / f"store-{_digest(manifest, tasks, horizon, layout)}"
    if (final / "meta.json").exists():
        return TensorDict.load_memmap(final), tasks, manifest
    total = sum(sizes)
    extra = {
        ACTION_CHUNK_KEY: ((horizon, *action_row.shape), action_row.dtype),
        ACTION_IS_PAD_KEY: ((horizon,), torch.bool),
        TASK_ID_KEY: ((), torch.int64),
    }
    template = {k: (shape, dtype) for k, (shape, dtype) in layout.items()}
    template.update(extra)
    out_dir.mkdir(parents=True, exist_ok=True)
    partial = out_dir / f".{final.name}.{uuid.uuid4().hex[:8]}.partial"
    try:
        # expanded one-row tensors: the files get their full size, nothing is allocated
        empty = TensorDict(
            {k: torch.empty((1, *shape), dtype=dtype).expand(total, *shape)
             for k, (shape, dtype) in template.items()},
            batch_size=[total],
        )  # fmt: skip
        files = {k: v.filename for k, v in empty.memmap_like(partial).items(True, True)}
        start, episode_offset = 0, 0
        for i, (task, n) in enumerate(zip(tasks, sizes)):
            td = open_task(root, task)
            episode = td.get(EPISODE_KEY)
            small = TensorDict(
                {ACTION_KEY: td.get(ACTION_KEY).clone(), EPISODE_KEY: episode.clone()}, [n]
            )
            add_action_chunks(small, horizon)
            derived = {
                ACTION_CHUNK_KEY: small.get(ACTION_CHUNK_KEY),
                ACTION_IS_PAD_KEY: small.get(ACTION_IS_PAD_KEY),
                TASK_ID_KEY: torch.full((n,), i, dtype=torch.int64),
                EPISODE_KEY: small.get(EPISODE_KEY) + episode_offset,
            }
            for key in template:
                value = derived[key] if key in derived else td.get(key)
                _write_rows(files[key], value, start, block_bytes)
            episode_offset = int(derived[EPISODE_KEY].max()) + 1
            start += n
            del td, small, derived  # unmaps this task's files
        del empty
        try:
            os.replace(partial, final)
        except OSError:  # another process (a DDP rank) finished the same copy first
            if not (final / "meta.json").exists():
                raise
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return TensorDict.load_memmap(final), tasks, manifest


def is_memory_mapped(data: TensorDictBase) -> bool:
    """Every entry is a file-backed ``MemoryMappedTensor`` (``TensorDict.is_memmap()`` is
    ``False`` for a TensorDict opened with ``load_memmap`` in tensordict 0.15, so it cannot
    tell)."""
    leaves = list(data.values(True, True))
    return bool(leaves) and all(isinstance(v, MemoryMappedTensor) and v.filename for v in leaves)


def _layout(td: TensorDict) -> dict:
    """``{key: (row shape, dtype)}`` of every tensor entry."""
    return {k: (tuple(v.shape[1:]), v.dtype) for k, v in td.items(True, True)}


def _check_same_layout(expected: dict, got: dict, first: str, task: str) -> None:
    for key in expected.keys() | got.keys():
        if expected.get(key) != got.get(key):
            raise ValueError(
                f"Task {task!r} stores {key!r} as {got.get(key)}, task {first!r} as "
                f"{expected.get(key)} (row shape, dtype): the tasks of one run must share a "
                "layout; re-import them with the same settings."
            )


def _digest(manifest: dict, tasks: list[str], horizon: int, layout: dict) -> str:
    """Names the copy after what it holds: the tasks' manifest entries, their order, H."""
    record = {
        "tasks": [[t, manifest["tasks"][t]] for t in tasks],
        "horizon": horizon,
        "layout": {str(k): [list(s), str(d)] for k, (s, d) in layout.items()},
        "version": 1,
    }
    blob = json.dumps(record, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _write_rows(filename: str, value: torch.Tensor, start: int, block_bytes: int) -> None:
    """Write ``value`` (rows ``start``...) into a memmap file through a file handle."""
    n = value.shape[0]
    row_bytes = max(1, value[0].numel() * value.element_size()) if n else 1
    rows = max(1, block_bytes // row_bytes)
    with open(filename, "r+b") as f:
        f.seek(start * row_bytes)
        for a in range(0, n, rows):
            f.write(value[a : a + rows].contiguous().view(torch.uint8).numpy().tobytes())
