"""On-disk demo store shared by every data source: one memmap TensorDict per task.

Layout of a store ``root``::

    root/manifest.json          settings + one entry per finished task (written atomically)
    root/tasks/<task>/          one memmap TensorDict per finished task
    root/tasks/.<task>.partial/ a task being written (never read, removed on reopen)

A task directory appears only through an atomic rename once all of its data is
on disk, and its manifest entry is written after that, so an interrupted
collection or import never leaves a half-written task that reads as data.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict

from disc_modules.keys import EPISODE_KEY, TASK_ID_KEY

__all__ = ["open_store", "write_task", "record_task", "finished_tasks", "read_store"]

_MANIFEST = "manifest.json"


def _write_manifest(root: Path, manifest: dict) -> None:
    tmp = root / f".{_MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, root / _MANIFEST)


def read_manifest(root: str | Path) -> dict | None:
    path = Path(root) / _MANIFEST
    return json.loads(path.read_text()) if path.exists() else None


def open_store(root: str | Path, settings: dict) -> dict:
    """Create or reopen a store; refuses one written with other ``settings``.

    Returns:
        The manifest (``{"settings", "tasks"}``).
    """
    root = Path(root)
    (root / "tasks").mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(root) or {"settings": settings, "tasks": {}}
    if manifest["settings"] != settings:
        raise ValueError(
            f"{root} holds data written with {manifest['settings']}, not {settings}; "
            "use another directory or delete it."
        )
    for stale in (root / "tasks").glob(".*.partial"):
        shutil.rmtree(stale, ignore_errors=True)
    _write_manifest(root, manifest)
    return manifest


def finished_tasks(root: str | Path, manifest: dict) -> list[str]:
    """Tasks with a manifest entry and a complete directory, in manifest order."""
    return [t for t in manifest["tasks"] if (Path(root) / "tasks" / t).is_dir()]


def write_task(root: str | Path, task: str, data: TensorDict) -> None:
    """Write ``data`` as task ``task``, visible only once complete (atomic rename)."""
    tasks_dir = Path(root) / "tasks"
    partial = tasks_dir / f".{task}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    data.memmap(partial)
    final = tasks_dir / task
    if final.exists():  # a re-import replacing an older version of the task
        shutil.rmtree(final)
    os.replace(partial, final)


def record_task(root: str | Path, manifest: dict, task: str, info: dict) -> None:
    """Add ``task``'s manifest entry (after :func:`write_task`)."""
    manifest["tasks"][task] = info
    _write_manifest(Path(root), manifest)


def read_store(
    root: str | Path, tasks: list[str] | None = None
) -> tuple[TensorDict, list[str], dict]:
    """All transitions of ``tasks`` (default: every finished task), in RAM.

    ``task_id`` is remapped to the position in ``tasks`` and ``episode`` made
    unique over tasks.

    Returns:
        ``(data [N], tasks, manifest)``.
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
    parts, offset = [], 0
    for i, task in enumerate(tasks):
        path = root / "tasks" / task
        try:  # never unpickle: a pickled entry in a store could run code on load
            td = TensorDict.load_memmap(path, allow_pickle=False)
        except RuntimeError as err:
            raise ValueError(
                f"{path} holds a pickled (non-tensor) entry, which this library never writes; "
                "refusing to load it. Re-collect or re-import this task."
            ) from err
        unknown = [k for k in td.keys(True, True) if not isinstance(td.get(k), torch.Tensor)]
        if unknown:
            raise ValueError(f"{path} holds non-tensor entries {unknown}; re-collect this task.")
        td = td.clone()  # into RAM, detached from the files
        td[TASK_ID_KEY] = torch.full_like(td[EPISODE_KEY], i)
        td[EPISODE_KEY] = td[EPISODE_KEY] + offset
        offset = int(td[EPISODE_KEY].max()) + 1
        parts.append(td)
    return torch.cat(parts), tasks, manifest
