"""On-disk demo store shared by every data source: one memmap TensorDict per task.

Layout of a store ``root``::

    root/manifest.json       settings + one entry per finished task (written atomically)
    root/.lock               taken (``flock``) by the one process writing the store
    root/tasks/<task>/       one memmap TensorDict per finished task
    root/tasks/.<task>.<pid>-<token>.partial/
                             a task being written by process ``pid`` (never read)

A task directory appears only through an atomic rename once all of its data is
on disk, and its manifest entry is written after that, so an interrupted
collection or import never leaves a half-written task that reads as data.

Concurrency: every write of a task goes to a partial directory of its own
(named after the writing process and a random token), so two writers never mix
their files, and reopening a store removes only the partials whose writer is
gone. Collection and import hold :func:`store_lock` for their whole run: a
second process that wants to write the same store waits for the first to finish
(logging who holds the lock), then finds its tasks done and skips them. Under
``torchrun`` only rank 0 writes; the other ranks call :func:`wait_for_tasks`,
which polls the manifest until every task they need is finished.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import re
import secrets
import shutil
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from disc_modules.keys import DONE_KEYS, EPISODE_KEY, TASK_ID_KEY

try:  # POSIX only; elsewhere the store is not locked (see store_lock)
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

__all__ = [
    "open_store",
    "write_task",
    "record_task",
    "order_tasks",
    "finished_tasks",
    "read_store",
    "tasks_to_read",
    "open_task",
    "add_done_flags",
    "read_manifest",
    "check_task_name",
    "store_lock",
    "StoreLockedError",
    "distributed_rank",
    "wait_for_tasks",
]

logger = logging.getLogger(__name__)

_MANIFEST = "manifest.json"
_LOCK = ".lock"
# .<task>.<pid>-<token>.partial: a task being written by process <pid>
_PARTIAL_RE = re.compile(r"^\.(?P<task>.+)\.(?P<pid>\d+)-(?P<token>[0-9a-f]+)\.partial$")
# partial directories this process is writing now (its own pid is alive, so the
# pid alone cannot tell a live partial of this process from one it abandoned)
_ACTIVE: set[str] = set()
_ACTIVE_GUARD = threading.Lock()


class StoreLockedError(RuntimeError):
    """Another process holds a store's write lock (and the caller chose not to wait longer)."""


def _write_manifest(root: Path, manifest: dict) -> None:
    tmp = root / f".{_MANIFEST}.{os.getpid()}-{secrets.token_hex(4)}.tmp"
    try:
        tmp.write_text(json.dumps(manifest, indent=1))
        os.replace(tmp, root / _MANIFEST)
    finally:
        tmp.unlink(missing_ok=True)


def read_manifest(root: str | Path) -> dict | None:
    """The manifest of the store ``root``, or ``None`` if it has none yet.

    Raises:
        ValueError: the manifest is not valid JSON or lacks its ``settings`` / ``tasks``.
    """
    path = Path(root) / _MANIFEST
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path} is not valid JSON ({err}); delete the store directory {Path(root)} "
            "and collect / import the demos again."
        ) from err
    if not isinstance(manifest, dict) or not {"settings", "tasks"} <= manifest.keys():
        raise ValueError(
            f"{path} is not a demo-store manifest (no 'settings' / 'tasks'); use another "
            "directory or delete this one."
        )
    return manifest


def check_task_name(task: str) -> None:
    """Refuse a task name that is not a plain directory name of its own.

    Raises:
        ValueError: ``task`` is empty, has surrounding spaces, a path separator or
            a leading ``.`` (the prefix of partial directories).
    """
    if not task or task.strip() != task or task.startswith(".") or "/" in task or "\\" in task:
        raise ValueError(
            f"Invalid task name {task!r}: it must be non-empty, without surrounding spaces, "
            "path separators or a leading '.'; rename the task (or its source file)."
        )


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    except OverflowError:
        return False
    return True


def _partial_is_live(name: str) -> bool:
    """Whether the partial directory ``name`` is being written by a live process."""
    match = _PARTIAL_RE.match(name)
    if match is None:  # an older layout's ``.<task>.partial``: no writer is recorded
        return False
    pid = int(match["pid"])
    if pid == os.getpid():
        with _ACTIVE_GUARD:
            return name in _ACTIVE
    return _pid_alive(pid)


def _claim_partial(tasks_dir: Path, task: str) -> Path:
    """A fresh partial directory name for ``task``, registered as written by this process."""
    name = f".{task}.{os.getpid()}-{secrets.token_hex(6)}.partial"
    with _ACTIVE_GUARD:
        _ACTIVE.add(name)
    return tasks_dir / name


def _release_partial(partial: Path) -> None:
    shutil.rmtree(partial, ignore_errors=True)
    with _ACTIVE_GUARD:
        _ACTIVE.discard(partial.name)


def open_store(root: str | Path, settings: dict) -> dict:
    """Create or reopen a store; refuses one written with other ``settings``.

    Partial task directories left by writers that are gone (a killed collection)
    are removed; those of live writers are kept. Call it while holding
    :func:`store_lock` when you are about to write the store.

    Returns:
        The manifest (``{"settings", "tasks"}``).

    Raises:
        ValueError: ``root`` holds data written with other ``settings``.
    """
    root = Path(root)
    (root / "tasks").mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(root) or {"settings": settings, "tasks": {}}
    _check_settings(root, manifest, settings)
    for stale in (root / "tasks").glob(".*.partial"):
        if not _partial_is_live(stale.name):
            shutil.rmtree(stale, ignore_errors=True)
    _write_manifest(root, manifest)
    return manifest


def _check_settings(root: Path, manifest: dict, settings: dict) -> None:
    if manifest["settings"] != settings:
        raise ValueError(
            f"{root} holds data written with {manifest['settings']}, not {settings}; "
            "use another directory or delete it."
        )


def finished_tasks(root: str | Path, manifest: dict) -> list[str]:
    """Tasks with a manifest entry and a complete directory, in manifest order."""
    return [t for t in manifest["tasks"] if (Path(root) / "tasks" / t).is_dir()]


def write_task(root: str | Path, task: str, data: TensorDict) -> None:
    """Write ``data`` as task ``task``, visible only once complete (atomic rename).

    Safe against concurrent writers of the same task (in threads or processes):
    each writes its own partial directory, and the task directory always holds
    the complete data of exactly one of them (the last to finish).

    Raises:
        ValueError: ``task`` is not a usable directory name.
    """
    check_task_name(task)
    tasks_dir = Path(root) / "tasks"
    tasks_dir.mkdir(parents=True, exist_ok=True)
    partial = _claim_partial(tasks_dir, task)
    try:
        data.memmap(partial)
        _install(partial, tasks_dir / task, tasks_dir, task)
    finally:
        _release_partial(partial)


def _install(partial: Path, final: Path, tasks_dir: Path, task: str, attempts: int = 20) -> None:
    """Rename ``partial`` to ``final``, first moving an older ``final`` aside."""
    for _ in range(attempts):
        if final.exists():  # a re-import replacing an older version of the task
            aside = _claim_partial(tasks_dir, task)
            try:
                os.replace(final, aside)
            except FileNotFoundError:  # another writer moved it first
                pass
            finally:
                _release_partial(aside)
        try:
            os.replace(partial, final)
            return
        except OSError as err:  # another writer installed its version in between: move it too
            if err.errno not in (errno.ENOTEMPTY, errno.EEXIST) or not partial.is_dir():
                raise
    raise RuntimeError(
        f"Could not install {final}: other writers kept replacing it; write this store "
        "from one process at a time (see store_lock)."
    )


def record_task(root: str | Path, manifest: dict, task: str, info: dict) -> None:
    """Add ``task``'s manifest entry (after :func:`write_task`)."""
    manifest["tasks"][task] = info
    _write_manifest(Path(root), manifest)


def order_tasks(root: str | Path, manifest: dict, order: list[str]) -> None:
    """List the manifest's tasks in ``order`` and write it (``order``: all of them, once each).

    Workers record tasks as they finish; a collection puts them back in the order it
    was asked for, so that reading the store (task ids, sampling) never depends on
    which worker finished first.

    Raises:
        ValueError: ``order`` is not the manifest's tasks, each once.
    """
    if sorted(order) != sorted(manifest["tasks"]):
        raise ValueError(
            f"order {order} must name each of the manifest's tasks {list(manifest['tasks'])} once."
        )
    manifest["tasks"] = {t: manifest["tasks"][t] for t in order}
    _write_manifest(Path(root), manifest)


@contextlib.contextmanager
def store_lock(
    root: str | Path, timeout: float | None = None, poll_s: float = 1.0
) -> Iterator[None]:
    """Hold the exclusive write lock of the store ``root`` (``flock`` on ``root/.lock``).

    The lock is tried without blocking first. If another process holds it, this
    logs one warning naming the holder and **waits** for it (polling every
    ``poll_s`` seconds): once the other writer is done, the caller reopens the
    store and finds the other writer's tasks finished. The lock is released when
    its holder exits, even if it is killed.

    Args:
        root: the store directory (created if needed).
        timeout: seconds to wait for another writer; ``None`` waits as long as it
            takes, ``0`` does not wait.
        poll_s: seconds between two tries.

    Raises:
        StoreLockedError: the lock is still held after ``timeout`` seconds.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / _LOCK
    if fcntl is None:  # pragma: no cover - no flock on this platform
        logger.warning(
            "%s: cannot lock the store on this platform; write it from one process.", root
        )
        yield
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        _acquire(fd, path, timeout, poll_s)
        os.ftruncate(fd, 0)
        os.pwrite(fd, _holder_text().encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)  # an empty lock file: nobody is writing
    finally:
        os.close(fd)  # releases the lock


def _holder_text() -> str:
    return json.dumps(
        {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%FT%T")}
    )


def _lock_holder(root: Path) -> str | None:
    """Who holds the lock of ``root``, as its holder wrote it; ``None`` if nobody does.

    A holder killed before it could clear the file leaves its text behind: that
    text is ignored when it names a process of this host that is gone.
    """
    try:
        text = (root / _LOCK).read_text().strip()
    except (FileNotFoundError, UnicodeDecodeError):
        return None
    if not text:
        return None
    try:
        holder = json.loads(text)
        pid, host = int(holder["pid"]), holder["host"]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        return text
    if host == socket.gethostname() and not _pid_alive(pid):
        return None
    return text


def _acquire(fd: int, path: Path, timeout: float | None, poll_s: float) -> None:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return
    except BlockingIOError:
        pass
    holder = _lock_holder(path.parent) or "unknown process"
    advice = (
        f"another process ({holder}) is writing to the demo store {path.parent}. Let it "
        "finish (its tasks are then reused), stop it, or use another directory."
    )
    if timeout is not None and timeout <= 0:
        raise StoreLockedError(f"Cannot lock {path}: {advice}")
    limit = "as long as it takes" if timeout is None else f"up to {timeout:g} s"
    logger.warning("Waiting (%s) for the lock %s: %s", limit, path, advice)
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        time.sleep(
            poll_s if deadline is None else max(0.0, min(poll_s, deadline - time.monotonic()))
        )
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if deadline is not None and time.monotonic() >= deadline:
                raise StoreLockedError(
                    f"Waited {timeout:g} s for the lock {path}: {advice}"
                ) from None


def distributed_rank() -> tuple[int, int]:
    """``(rank, world_size)`` of this process: from ``torch.distributed`` once it is
    initialized, else from the ``RANK`` / ``WORLD_SIZE`` variables ``torchrun`` sets,
    else ``(0, 1)``.

    Raises:
        ValueError: ``RANK`` or ``WORLD_SIZE`` is not an integer.
    """
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    if "RANK" not in os.environ:
        return 0, 1
    try:
        rank = int(os.environ["RANK"])
        world = int(os.environ.get("WORLD_SIZE", rank + 1))
    except ValueError as err:
        raise ValueError(
            f"RANK={os.environ.get('RANK')!r} / WORLD_SIZE={os.environ.get('WORLD_SIZE')!r} "
            "are not integers; unset them or launch with torchrun."
        ) from err
    return rank, max(world, rank + 1)


def wait_for_tasks(
    root: str | Path,
    settings: dict,
    pending: Callable[[dict], list[str]],
    timeout: float,
    poll_s: float = 2.0,
    stopped_grace_s: float = 10.0,
) -> dict:
    """Wait until another process (rank 0) has written every task this one needs.

    Args:
        root: the store rank 0 writes.
        settings: the settings this process would write the store with.
        pending: ``manifest -> tasks still to be written`` (empty once done).
        timeout: seconds to wait at most.
        poll_s: seconds between two reads of the manifest.
        stopped_grace_s: once a writer was seen holding the store's lock, how long
            the lock may stay free with tasks still missing before the writer is
            taken to have stopped short (a failed rank 0).

    Returns:
        The manifest, once ``pending`` returns nothing.

    Raises:
        ValueError: the store holds data written with other settings.
        RuntimeError: the writer released the store without writing every task.
        TimeoutError: the tasks are still missing after ``timeout`` seconds.
    """
    root = Path(root)
    rank = distributed_rank()[0]
    start = time.monotonic()
    saw_writer, free_since, logged = False, None, False
    while True:
        # The lock is read before the manifest: a writer that is gone by then had
        # written all it would write.
        writing = _lock_holder(root) is not None
        now = time.monotonic()
        manifest = read_manifest(root)
        if manifest is not None:
            _check_settings(root, manifest, settings)
            missing = list(pending(manifest))
            if not missing:
                return manifest
        else:
            missing = ["<every task: no manifest yet>"]
        saw_writer = saw_writer or writing
        free_since = None if writing else (free_since if free_since is not None else now)
        if saw_writer and free_since is not None and now - free_since >= stopped_grace_s:
            raise RuntimeError(
                f"Rank {rank}: the process writing {root} (rank 0) stopped without writing "
                f"{missing}; see rank 0's error, fix it and relaunch."
            )
        if now - start >= timeout:
            raise TimeoutError(
                f"Rank {rank}: waited {timeout:g} s for rank 0 to write {missing} into {root}. "
                "Check that rank 0 writes the same directory (a path every rank sees), or "
                "collect / import the data once before launching torchrun."
            )
        if not logged:
            logger.warning(
                "Rank %d: waiting (up to %g s) for rank 0 to write %s into %s.",
                rank,
                timeout,
                missing,
                root,
            )
            logged = True
        time.sleep(max(0.0, min(poll_s, start + timeout - time.monotonic())))


def read_store(
    root: str | Path, tasks: list[str] | None = None
) -> tuple[TensorDict, list[str], dict]:
    """All transitions of ``tasks`` (default: every finished task), in RAM.

    ``task_id`` is remapped to the position in ``tasks`` and ``episode`` made
    unique over tasks. Nothing is ever unpickled: a task holding a pickled or
    other non-tensor entry (which this library never writes) is refused. For
    image stores larger than RAM, :func:`disc_modules.experiments.data.memmap_store.memmap_store`
    gives the same transitions as one memory-mapped TensorDict instead.

    Returns:
        ``(data [N], tasks, manifest)``.

    Raises:
        FileNotFoundError: no manifest, or a requested task is not finished.
        ValueError: a task directory holds non-tensor entries or cannot be read.
    """
    root = Path(root)
    tasks, manifest = tasks_to_read(root, tasks)
    parts, offset = [], 0
    for i, task in enumerate(tasks):
        td = open_task(root, task).clone()  # into RAM, detached from the files
        td[TASK_ID_KEY] = torch.full_like(td[EPISODE_KEY], i)
        td[EPISODE_KEY] = td[EPISODE_KEY] + offset
        offset = int(td[EPISODE_KEY].max()) + 1
        parts.append(td)
    return torch.cat(parts), tasks, manifest


def tasks_to_read(root: str | Path, tasks: list[str] | None = None) -> tuple[list[str], dict]:
    """``tasks`` (default: every finished one) checked against the store, and its manifest.

    Raises:
        FileNotFoundError: no manifest, no finished task, or a requested task is not finished.
    """
    root = Path(root)
    manifest = read_manifest(root)
    if manifest is None:
        raise FileNotFoundError(f"No {_MANIFEST} in {root}: collect or import demos first.")
    finished = finished_tasks(root, manifest)
    tasks = list(tasks) if tasks is not None else finished
    if not tasks:
        raise FileNotFoundError(
            f"{root} holds no finished task yet; rerun the collection / import."
        )
    missing = [t for t in tasks if t not in finished]
    if missing:
        raise FileNotFoundError(
            f"{root} has no finished data for {missing}; rerun the collection / import."
        )
    return tasks, manifest


def open_task(root: str | Path, task: str) -> TensorDict:
    """One finished task, memory-mapped from its files (nothing read yet; see :func:`read_store`)."""
    return _load_task(Path(root) / "tasks" / task)


def _load_task(path: Path) -> TensorDict:
    """One task directory, memory-mapped, refusing pickled and other non-tensor entries."""
    if (path / "other.pickle").exists() or any(path.rglob("*.pickle")):
        raise ValueError(
            f"{path} holds a pickled (non-tensor) entry, which this library never writes; "
            "refusing to load it. Re-collect or re-import this task."
        )
    try:  # never unpickle: a pickled entry in a store could run code on load
        td = TensorDict.load_memmap(path, allow_pickle=False)
    except RuntimeError as err:
        if "pickle" in str(err).lower():
            raise ValueError(
                f"{path} holds a pickled (non-tensor) entry, which this library never writes; "
                "refusing to load it. Re-collect or re-import this task."
            ) from err
        raise ValueError(
            f"{path} cannot be read as a memmap TensorDict ({err}); re-collect or re-import "
            "this task."
        ) from err
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(
            f"{path} cannot be read as a memmap TensorDict ({type(err).__name__}: {err}); "
            "re-collect or re-import this task."
        ) from err
    # every node, not only the leaves: non-tensor data (a tensorclass) is no leaf of keys()
    unknown = [
        k for k in td.keys(True) if not isinstance(td.get(k), (torch.Tensor, TensorDictBase))
    ]
    if unknown:
        raise ValueError(
            f"{path} holds non-tensor entries {unknown}, which this library never writes; "
            "re-collect or re-import this task."
        )
    if EPISODE_KEY not in td.keys(True):
        raise ValueError(
            f"{path} has no {EPISODE_KEY!r} entry, which every task this library writes has; "
            "re-collect or re-import this task."
        )
    return add_done_flags(td)


def add_done_flags(td: TensorDictBase) -> TensorDictBase:
    """Give a task written without TorchRL's done flags (an older store, an import) them.

    Every stored episode is a finished demonstration, so its last step is ``done``
    and ``terminated`` and no step is ``truncated``: the flags a TorchRL rollout of
    the demo would have recorded. Tasks that hold them already are left alone, so
    old and new tasks of one store read with the same entries.
    """
    present = [key in td.keys(True, True) for key in DONE_KEYS]
    if all(present):
        return td
    if any(present):
        raise ValueError(f"Task holds only some of {DONE_KEYS}; re-collect or re-import this task.")
    episode = td.get(EPISODE_KEY)  # (N,)
    last = torch.ones_like(episode, dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    td.set(DONE_KEYS[0], last.unsqueeze(-1))
    td.set(DONE_KEYS[1], last.unsqueeze(-1).clone())
    td.set(DONE_KEYS[2], torch.zeros_like(last).unsqueeze(-1))
    return td
