"""The demo store as one memory-mapped TensorDict (image stores larger than RAM)."""

import pytest
import torch
from tensordict import TensorDict

from disc_modules.experiments.data.chunks import add_action_chunks
from disc_modules.experiments.data.memmap_store import is_memory_mapped, memmap_store
from disc_modules.experiments.data.storage import open_store, read_store, record_task, write_task
from disc_modules.experiments.train.trainer import make_replay_buffer
from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    EPISODE_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    TASK_ID_KEY,
)


def _task(n_episodes: int, length: int, seed: int, image_side: int = 8) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    n = n_episodes * length
    return TensorDict(
        {
            IMAGE_KEY: torch.randint(0, 256, (n, 3, image_side, image_side), generator=g).to(
                torch.uint8
            ),
            STATE_KEY: torch.randn(n, 9, generator=g),
            ACTION_KEY: torch.rand(n, 4, generator=g) * 2 - 1,
            EPISODE_KEY: torch.arange(n_episodes).repeat_interleave(length),
        },
        [n],
    )


@pytest.fixture
def store(tmp_path):
    root = tmp_path / "store"
    manifest = open_store(root, {"demos_per_task": 2})
    for i, (task, length) in enumerate([("a", 5), ("b", 7), ("c", 3)]):
        write_task(root, task, _task(2, length, seed=i))
        record_task(root, manifest, task, {"instruction": f"do {task}", "episodes": 2})
    return root


def test_the_memmap_copy_holds_what_reading_into_ram_holds(store, tmp_path):
    expected = add_action_chunks(read_store(store, ["c", "a", "b"])[0], horizon=4)
    # a block of 100 bytes: every entry is written in several pieces
    data, tasks, _ = memmap_store(store, tmp_path / "buf", ["c", "a", "b"], 4, block_bytes=100)
    assert tasks == ["c", "a", "b"] and is_memory_mapped(data)
    assert set(data.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert data.get(key).dtype == expected.get(key).dtype, key
        assert torch.equal(data.get(key).clone(), expected.get(key)), key
    assert data.get(IMAGE_KEY).dtype == torch.uint8  # images stay uint8 until the batch


def test_the_copy_is_reused_until_the_store_changes(store, tmp_path):
    first, _, manifest = memmap_store(store, tmp_path / "buf", horizon=4)
    path = first.get(STATE_KEY).filename
    again, _, _ = memmap_store(store, tmp_path / "buf", horizon=4)
    assert again.get(STATE_KEY).filename == path  # same files, not rewritten
    write_task(store, "b", _task(2, 6, seed=9))  # a re-collected task
    record_task(store, manifest, "b", {"instruction": "do b", "episodes": 2, "seeds": [9]})
    changed, _, _ = memmap_store(store, tmp_path / "buf", horizon=4)
    assert changed.get(STATE_KEY).filename != path
    assert changed.batch_size[0] == first.batch_size[0] - 2
    other_h, _, _ = memmap_store(store, tmp_path / "buf", horizon=2)
    assert other_h.get(ACTION_CHUNK_KEY).shape[1] == 2


def test_tasks_of_another_layout_are_refused_by_name(store, tmp_path):
    manifest = open_store(store, {"demos_per_task": 2})
    odd = _task(1, 4, seed=3, image_side=16)
    write_task(store, "d", odd)
    record_task(store, manifest, "d", {"instruction": "do d", "episodes": 1})
    with pytest.raises(ValueError, match=r"Task 'd' stores .*image.* share a layout"):
        memmap_store(store, tmp_path / "buf", ["a", "d"])


def test_an_interrupted_copy_leaves_nothing_that_reads_as_data(store, tmp_path, monkeypatch):
    import disc_modules.experiments.data.memmap_store as mod

    calls = []

    def fail_late(*args):
        calls.append(args)
        if len(calls) > 5:
            raise OSError("disk full")
        return real(*args)

    real = mod._write_rows
    monkeypatch.setattr(mod, "_write_rows", fail_late)
    with pytest.raises(OSError, match="disk full"):
        memmap_store(store, tmp_path / "buf")
    assert list((tmp_path / "buf").iterdir()) == []
    monkeypatch.setattr(mod, "_write_rows", real)
    data, _, _ = memmap_store(store, tmp_path / "buf")
    assert torch.equal(data.get(STATE_KEY).clone(), read_store(store)[0].get(STATE_KEY))


def test_the_replay_buffer_samples_the_files_without_copying_them(store, tmp_path):
    data, _, _ = memmap_store(store, tmp_path / "buf", horizon=4)
    buffer = make_replay_buffer(data, batch_size=6, sampling="grouped", tasks_per_batch=2)
    held = buffer.storage._storage
    assert held.get(IMAGE_KEY).filename == data.get(IMAGE_KEY).filename  # the same files
    assert INSTRUCTION_KEY not in held.keys()
    assert len(buffer) == data.batch_size[0]
    batch = buffer.sample()
    assert batch.get(IMAGE_KEY).dtype == torch.uint8 and batch.batch_size[0] == 6
    assert batch.get(TASK_ID_KEY).unique().numel() <= 2
