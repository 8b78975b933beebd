"""Reliability of the data path: concurrent writers, dying parents, malformed LIBERO files.

Everything here runs on tiny fake data: the Meta-World rollout is replaced by a
fake ``collect_task`` and LIBERO files are the small ones ``write_demo_file``
writes.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensordict import NonTensorData, TensorDict

import disc_modules.experiments.data.metaworld_demos as demos_mod
from disc_modules.experiments.data import storage
from disc_modules.experiments.data.libero_demos import (
    LiberoDataError,
    LiberoImportConfig,
    import_libero,
    load_libero,
)
from disc_modules.experiments.data.metaworld_demos import DemoConfig, collect_demos, load_demos
from disc_modules.experiments.data.storage import (
    StoreLockedError,
    open_store,
    read_store,
    record_task,
    store_lock,
    wait_for_tasks,
    write_task,
)
from disc_modules.keys import (
    ACTION_KEY,
    DONE_KEYS,
    EPISODE_KEY,
    IMAGE_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
    WRIST_IMAGE_KEY,
)
from tests.test_libero_import import write_demo_file

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- helpers


def marked_task(marker: float, n: int = 6, keys: int = 1) -> TensorDict:
    """A small task whose every value is ``marker`` (plus episode / step bookkeeping)."""
    fields = {STATE_KEY: torch.full((n, 39), marker), ACTION_KEY: torch.full((n, 4), marker)}
    for k in range(keys):
        fields[f"extra{k}"] = torch.full((n, 64), marker)
    fields[TASK_ID_KEY] = torch.zeros(n, dtype=torch.long)
    fields[EPISODE_KEY] = torch.arange(n) // 3
    fields[STEP_KEY] = torch.arange(n) % 3
    return TensorDict(fields, batch_size=[n])


def markers_of(td: TensorDict) -> set[float]:
    """The distinct values of the marker entries of ``td`` (one value: a single writer)."""
    derived = (TASK_ID_KEY, EPISODE_KEY, STEP_KEY, *DONE_KEYS)  # not written from the marker
    keys = [k for k in td.keys(True, True) if k not in derived]
    return {float(v) for k in keys for v in td.get(k).unique()}


def fake_collect(calls: list, delay: float = 0.0):
    """A ``collect_task`` stand-in: the marker is the name of the calling thread."""

    def collect(task, task_id, num_demos, max_attempts, env_config, post_success_steps=0):
        name = threading.current_thread().name
        marker = float(name.removeprefix("writer-")) if name.startswith("writer-") else 0.0
        calls.append((task, marker))
        time.sleep(delay)
        info = {"demo_seeds": [marker], "failed_seeds": [], "attempts": 1, "transitions": 6}
        return marked_task(marker), info

    return collect


def run_threads(targets: dict) -> dict:
    """Run ``{name: fn}`` in threads named ``name``; returns ``{name: result or exception}``."""
    results = {}

    def run(name, fn):
        try:
            results[name] = fn()
        except BaseException as err:  # noqa: BLE001 - reported to the test
            results[name] = err

    threads = [threading.Thread(target=run, args=(n, f), name=n) for n, f in targets.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    return results


def partials(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "tasks").glob(".*.partial"))


# ------------------------------------------------------------------ concurrent writers


def test_concurrent_write_task_never_mixes_writers(tmp_path, monkeypatch):
    """Two writers of one task, both inside ``memmap`` at once: the task is one writer's."""
    barrier = threading.Barrier(2, timeout=10)
    real_memmap = TensorDict.memmap

    def memmap_together(self, *args, **kwargs):
        barrier.wait()  # both writers are now writing their partial directory
        return real_memmap(self, *args, **kwargs)

    monkeypatch.setattr(TensorDict, "memmap", memmap_together)
    open_store(tmp_path, {"s": 1})
    results = run_threads(
        {
            f"writer-{m}": (lambda m=m: write_task(tmp_path, "reach", marked_task(m, 200, 8)))
            for m in (1, 2)
        }
    )
    assert all(r is None for r in results.values()), results
    monkeypatch.setattr(TensorDict, "memmap", real_memmap)
    td = TensorDict.load_memmap(tmp_path / "tasks" / "reach", allow_pickle=False)
    assert len(markers_of(td)) == 1 and td.batch_size == (200,)
    assert partials(tmp_path) == []


@pytest.mark.metaworld
def test_concurrent_collectors_never_mix_a_task(tmp_path, monkeypatch):
    """Two collectors of one store: the lock makes the second reuse the first's task."""
    calls = []
    monkeypatch.setattr(demos_mod, "collect_task", fake_collect(calls, delay=0.3))
    config = DemoConfig(tasks=["reach"], demos_per_task=1, workers=1)
    results = run_threads(
        {f"writer-{m}": (lambda: collect_demos(tmp_path, config, progress=False)) for m in (1, 2)}
    )
    assert not [r for r in results.values() if isinstance(r, BaseException)], results
    assert len(calls) == 1, f"both collectors collected: {calls}"
    demos = load_demos(tmp_path)
    (marker,) = markers_of(demos.data)
    assert demos.manifest["tasks"]["reach"]["demo_seeds"] == [marker] == [calls[0][1]]
    assert partials(tmp_path) == []


def hold_lock(root: Path, release: threading.Event, held: threading.Event) -> threading.Thread:
    def hold():
        with store_lock(root):
            held.set()
            release.wait(10)

    thread = threading.Thread(target=hold, daemon=True)
    thread.start()
    assert held.wait(10)
    return thread


def test_second_locker_waits_with_a_log_line_or_raises_after_timeout(tmp_path, caplog):
    release, held = threading.Event(), threading.Event()
    holder = hold_lock(tmp_path, release, held)
    lock_text = json.loads((tmp_path / ".lock").read_text())
    assert lock_text["pid"] == os.getpid()
    with pytest.raises(StoreLockedError, match=f"another process .*pid.*{os.getpid()}"):
        with store_lock(tmp_path, timeout=0):
            pass
    t0 = time.monotonic()
    with pytest.raises(StoreLockedError, match="Waited 0.3 s"):
        with store_lock(tmp_path, timeout=0.3, poll_s=0.05):
            pass
    assert time.monotonic() - t0 >= 0.3
    # the default: wait (logging who holds the lock) until the other writer is done
    threading.Timer(0.3, release.set).start()
    with caplog.at_level("WARNING", logger="disc_modules.experiments.data.storage"):
        with store_lock(tmp_path, poll_s=0.05):
            holder.join(5)
            assert not holder.is_alive()
    assert "Waiting" in caplog.text and "another process" in caplog.text
    assert (tmp_path / ".lock").read_text() == ""  # released: nobody is writing


@pytest.mark.metaworld
def test_collect_refuses_a_locked_store_when_told_not_to_wait(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(demos_mod, "collect_task", fake_collect(calls))
    release, held = threading.Event(), threading.Event()
    hold_lock(tmp_path, release, held)
    try:
        with pytest.raises(StoreLockedError, match="another process"):
            collect_demos(
                tmp_path, DemoConfig(tasks=["reach"], workers=1), progress=False, lock_timeout=0
            )
    finally:
        release.set()
    assert calls == []


def test_reopen_removes_only_partials_of_gone_writers(tmp_path):
    open_store(tmp_path, {"s": 1})
    tasks = tmp_path / "tasks"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live_other = os.getppid()  # a live process other than this one
    own_active = storage._claim_partial(tasks, "reach")  # this process is writing it
    names = {
        "legacy": ".reach.partial",
        "dead": f".reach.{dead.pid}-ab12.partial",
        "own_abandoned": f".reach.{os.getpid()}-cd34.partial",
        "live_other": f".drawer-open.{live_other}-ef56.partial",
        "own_active": own_active.name,
    }
    for name in names.values():
        (tasks / name).mkdir()
    try:
        open_store(tmp_path, {"s": 1})
        left = set(partials(tmp_path))
    finally:
        storage._release_partial(own_active)
    assert left == {names["live_other"], names["own_active"]}


def test_write_task_refuses_names_that_are_not_a_directory_of_their_own(tmp_path):
    manifest = open_store(tmp_path, {"s": 1})
    write_task(tmp_path, "reach", marked_task(1.0))
    record_task(tmp_path, manifest, "reach", {})
    for bad in ("", ".hidden", "a/b", " padded"):
        with pytest.raises(ValueError, match="Invalid task name"):
            write_task(tmp_path, bad, marked_task(2.0))
    assert read_store(tmp_path)[1] == ["reach"]  # the store is intact


# ---------------------------------------------------------------------------- torchrun


@pytest.mark.metaworld
def test_rank_other_than_zero_waits_for_rank_zero_and_never_collects(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(demos_mod, "collect_task", fake_collect(calls))
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    config = DemoConfig(tasks=["reach"], demos_per_task=1, workers=1)

    def rank0_writes_later():  # what rank 0's collection does, without the simulator
        time.sleep(0.3)
        with store_lock(tmp_path):
            manifest = open_store(tmp_path, demos_mod._settings(config))
            time.sleep(0.2)
            write_task(tmp_path, "reach", marked_task(7.0))
            record_task(
                tmp_path, manifest, "reach", {"instruction": "reach", "expert": "metaworld"}
            )

    results = run_threads(
        {
            "writer-1": lambda: collect_demos(tmp_path, config, False, rank_wait_timeout=20),
            "rank0": rank0_writes_later,
        }
    )
    assert calls == [], "a rank other than 0 collected"
    assert not isinstance(results["writer-1"], BaseException), results
    assert list(results["writer-1"]["tasks"]) == ["reach"]
    assert markers_of(load_demos(tmp_path).data) == {7.0}

    with pytest.raises(TimeoutError, match="Rank 1: waited 0.3 s for rank 0 to write"):
        collect_demos(
            tmp_path,
            DemoConfig(tasks=["push"], demos_per_task=1, workers=1),
            False,
            rank_wait_timeout=0.3,
        )
    with pytest.raises(ValueError, match="written with"):  # rank 0 will refuse it too
        collect_demos(tmp_path, DemoConfig(tasks=["reach"], demos_per_task=5), False)
    assert calls == []

    monkeypatch.setenv("RANK", "0")  # rank 0 collects
    collect_demos(tmp_path, DemoConfig(tasks=["reach", "push"], demos_per_task=1, workers=1), False)
    assert [task for task, _ in calls] == ["push"]


def test_waiting_rank_fails_fast_when_the_writer_stops_short(tmp_path, monkeypatch):
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("WORLD_SIZE", "4")
    open_store(tmp_path, {"s": 1})
    release, held = threading.Event(), threading.Event()
    hold_lock(tmp_path, release, held)  # rank 0 at work ...
    threading.Timer(0.2, release.set).start()  # ... then gone without writing "reach"
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="Rank 2: .*stopped without writing \\['reach'\\]"):
        wait_for_tasks(
            tmp_path,
            {"s": 1},
            lambda m: [t for t in ["reach"] if t not in m["tasks"]],
            timeout=30,
            poll_s=0.05,
            stopped_grace_s=0.3,
        )
    assert time.monotonic() - t0 < 10


# ------------------------------------------------------------------- dying parent process

_PARENT_MAIN = """
pool = _make_pool(1, get_context("fork"))
print(pool.submit(os.getpid).result(), flush=True)
pool.submit(time.sleep, 3600)
time.sleep(3600)
"""


def parent_script() -> str:
    """A parent opening the library's pool, from the library's own source of its functions.

    The functions are copied out of the module so that the parent needs neither
    torch nor the simulator (seconds of imports), and the worker is forked for
    the same reason. The watchdog thread is disabled, so that the worker can only
    be ended by ``prctl(PR_SET_PDEATHSIG)`` (the watchdog is tested on its own).
    """
    import inspect

    return "\n".join(
        [
            "import ctypes, os, signal, sys, threading, time",
            "from concurrent.futures import ProcessPoolExecutor",
            "from multiprocessing import get_context",
            f"_PR_SET_PDEATHSIG = {demos_mod._PR_SET_PDEATHSIG}",
            inspect.getsource(demos_mod._exit_with_parent),
            inspect.getsource(demos_mod._make_pool),
            "def _watch_parent(*args, **kwargs): pass",
            _PARENT_MAIN,
        ]
    )


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")  # exited, waiting to be reaped by init


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_exit_when_the_parent_is_killed():
    parent = subprocess.Popen(
        [sys.executable, "-c", parent_script()], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    worker = None
    try:
        worker = int(parent.stdout.readline())
        assert not _gone(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 5
        while not _gone(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(worker), "the pool worker outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if worker is not None and not _gone(worker):
            os.kill(worker, signal.SIGKILL)


def test_pool_uses_the_exit_with_parent_initializer_and_watchdog():
    import pickle

    pool = demos_mod._make_pool(2)
    try:
        assert pool._initializer is demos_mod._exit_with_parent
        assert pool._initargs == (os.getpid(),)
        assert pool._mp_context.get_start_method() == "spawn"
        pickle.dumps(pool._initializer)  # spawned workers import it by name
    finally:
        pool.shutdown()
    # the portable watchdog: once the parent pid changes, the process is ended
    ended = []
    demos_mod._watch_parent(os.getppid() + 1, poll_s=0.01, on_orphaned=lambda: ended.append(1))
    assert ended == [1]


# ---------------------------------------------------------------------- LIBERO import

CFG = LiberoImportConfig(image_size=16)


def stored_tasks(store: Path) -> list[str]:
    try:
        return load_libero(store).tasks
    except FileNotFoundError:
        return []


def one_file(tmp_path: Path, name: str = "x_demo.hdf5", **kwargs) -> Path:
    src = tmp_path / "src"
    src.mkdir(parents=True, exist_ok=True)
    write_demo_file(src / name, **kwargs)
    return src / name


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e30, -5.0])
def test_nan_inf_and_absurd_actions_are_refused(tmp_path, bad):
    path = one_file(tmp_path)
    with h5py.File(path, "a") as f:
        f["data/demo_1/actions"][1, 3] = bad
    match = "x_demo.hdf5: 'data/demo_1/actions' holds 1 .* at step 1, dim 3"
    with pytest.raises(LiberoDataError, match=match) as err:
        import_libero(path.parent, tmp_path / "store", config=CFG, progress=False)
    if np.isfinite(bad):
        assert "[-1, 1]" in str(err.value)
    assert stored_tasks(tmp_path / "store") == []
    # files recorded with another action scale can say so
    if np.isfinite(bad) and abs(bad) < 10:
        import_libero(path.parent, tmp_path / "s2", config=CFG, progress=False, action_bound=10)
        assert stored_tasks(tmp_path / "s2") == ["x"]


def test_non_numeric_datasets_are_refused(tmp_path):
    path = one_file(tmp_path)
    with h5py.File(path, "a") as f:
        del f["data/demo_0/actions"]
        f["data/demo_0/actions"] = np.array([b"up"] * 5)
    with pytest.raises(LiberoDataError, match="x_demo.hdf5: 'data/demo_0/actions' .*numbers"):
        import_libero(path.parent, tmp_path / "store", config=CFG, progress=False)


def _set_images(path: Path, fn) -> np.ndarray:
    """Write random agentview images (as ``fn(uint8 images)``) into every demo of ``path``."""
    rng = np.random.default_rng(1)
    with h5py.File(path, "a") as f:
        for name in f["data"]:
            ds = f[f"data/{name}/obs/agentview_rgb"]
            t, h, w, c = ds.shape  # 4x4-pixel blocks: content that survives a resize
            img = rng.integers(0, 256, (t, h // 4, w // 4, c), dtype=np.uint8)
            img = img.repeat(4, axis=1).repeat(4, axis=2)
            del f[f"data/{name}/obs/agentview_rgb"]
            f[f"data/{name}/obs/agentview_rgb"] = fn(img)


@pytest.mark.parametrize("size", [32, 16])  # resized, and kept at its size
def test_float_images_import_like_their_uint8_version(tmp_path, size):
    stores = {}
    for kind, fn in {
        "uint8": lambda img: img,
        "unit": lambda img: img.astype(np.float32) / 255,
        "unit64": lambda img: img.astype(np.float64) / 255,
        "bytes_range": lambda img: img.astype(np.float32),
    }.items():
        path = one_file(tmp_path / kind, size=size)
        _set_images(path, fn)
        import_libero(path.parent, tmp_path / kind / "store", config=CFG, progress=False)
        stores[kind] = load_libero(tmp_path / kind / "store").data
    ref = stores["uint8"][IMAGE_KEY]
    assert ref.float().std() > 30  # random content, not a black frame
    for kind, data in stores.items():
        img = data[IMAGE_KEY]
        assert img.dtype == torch.uint8 and img.shape == ref.shape, kind
        assert (img.int() - ref.int()).abs().max() <= 1, kind
        assert data[WRIST_IMAGE_KEY].dtype == torch.uint8


@pytest.mark.parametrize(
    "bad, match",
    [(-0.5, r"in \[-0.5, .*\], expected \[0, 1\] or \[0, 255\]"), (300.0, r"\[0, 300\]")],
)
def test_float_images_out_of_range_are_refused(tmp_path, bad, match):
    path = one_file(tmp_path)
    with h5py.File(path, "a") as f:
        img = f["data/demo_1/obs/agentview_rgb"][()].astype(np.float32) / 255
        img[0, 1, 1, 0] = bad
        del f["data/demo_1/obs/agentview_rgb"]
        f["data/demo_1/obs/agentview_rgb"] = img
    with pytest.raises(
        LiberoDataError, match="'data/demo_1/obs/agentview_rgb' holds float32 .*" + match
    ):
        import_libero(path.parent, tmp_path / "store", config=CFG, progress=False)


@pytest.mark.parametrize("instruction", ["", "   \t"])
def test_empty_instruction_is_refused(tmp_path, instruction):
    path = one_file(tmp_path, instruction=instruction)
    with pytest.raises(LiberoDataError, match="x_demo.hdf5: .*empty language_instruction"):
        import_libero(path.parent, tmp_path / "store", config=CFG, progress=False)
    assert stored_tasks(tmp_path / "store") == []


def test_file_name_without_instruction_is_refused(tmp_path):
    path = one_file(tmp_path, name="__demo.hdf5", layout="noops")  # no problem_info
    with pytest.raises(LiberoDataError, match="__demo.hdf5: no instruction"):
        import_libero(path.parent, tmp_path / "store", config=CFG, progress=False)
    path.rename(path.with_name("_demo.hdf5"))  # the task name would be empty
    with pytest.raises(LiberoDataError, match="_demo.hdf5: its file name gives the task name ''"):
        import_libero(path.parent, tmp_path / "store", config=CFG, progress=False)


def test_two_files_of_one_task_are_refused_before_importing(tmp_path):
    first = one_file(tmp_path, name="a_demo.hdf5")
    second = one_file(tmp_path, name="a.hdf5", instruction="open the drawer")
    one_file(tmp_path, name="b_demo.hdf5")
    with pytest.raises(LiberoDataError, match="both map to the task 'a'") as err:
        import_libero(first.parent, tmp_path / "store", config=CFG, progress=False)
    assert str(first) in str(err.value) and str(second) in str(err.value)
    assert stored_tasks(tmp_path / "store") == []  # not even b was imported


def test_changed_file_of_the_same_size_is_reimported(tmp_path):
    changed = one_file(tmp_path, name="a_demo.hdf5")
    kept = one_file(tmp_path, name="b_demo.hdf5")
    store = tmp_path / "store"
    import_libero(changed.parent, store, config=CFG, progress=False)
    before = {t: (store / "tasks" / t).stat().st_mtime_ns for t in ("a", "b")}
    stat = changed.stat()
    with h5py.File(changed, "r+") as f:
        f["data/demo_0/actions"][0] = np.full(7, 0.5)
    os.utime(changed, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # even with the old mtime
    assert changed.stat().st_size == stat.st_size
    time.sleep(0.01)
    manifest = import_libero(changed.parent, store, config=CFG, progress=False)
    after = {t: (store / "tasks" / t).stat().st_mtime_ns for t in ("a", "b")}
    assert after["b"] == before["b"], "an unchanged file was re-imported"
    assert after["a"] != before["a"], "a changed file of the same size was not re-imported"
    demos = load_libero(store)
    first = demos.data[(demos.data[TASK_ID_KEY] == 0) & (demos.data[STEP_KEY] == 0)]
    torch.testing.assert_close(first[ACTION_KEY][0], torch.full((7,), 0.5))
    assert len(manifest["tasks"]["a"]["source_sha256"]) == 64
    assert kept.exists()


# ----------------------------------------------------------------- reading, never unpickling


def test_foreign_or_corrupt_entries_are_refused_naming_the_file(tmp_path):
    manifest = open_store(tmp_path, {"s": 1})
    td = marked_task(1.0)
    td["note"] = NonTensorData("written by another tool", batch_size=[6])  # JSON, no pickle
    write_task(tmp_path, "reach", td)
    record_task(tmp_path, manifest, "reach", {})
    with pytest.raises(ValueError, match=f"{tmp_path / 'tasks' / 'reach'} holds non-tensor"):
        read_store(tmp_path)

    write_task(tmp_path, "reach", marked_task(1.0))
    (tmp_path / "tasks" / "reach" / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match=f"{tmp_path / 'tasks' / 'reach'} cannot be read"):
        read_store(tmp_path)

    (tmp_path / "manifest.json").write_text("{half a manifest")
    with pytest.raises(ValueError, match="manifest.json is not valid JSON"):
        read_store(tmp_path)


def test_no_load_path_of_the_data_package_unpickles():
    for name in ("storage.py", "metaworld_demos.py", "libero_demos.py"):
        text = (ROOT / "disc_modules" / "experiments" / "data" / name).read_text()
        assert "torch.load(" not in text and "np.load(" not in text and "pickle.load" not in text
        assert "allow_pickle=True" not in text
        for line in text.splitlines():
            if "load_memmap(" in line:
                assert "allow_pickle=False" in line, (name, line)
