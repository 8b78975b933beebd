"""Checks every recipe and loader shares: atomic writes, no silent overwrite, no pickle.

Each check runs before the work it protects (a results path is checked at
start-up, not after hours of training) and fails with a message that says what
was wrong and how to go on.

* :func:`atomic_write_text` -- a file is either the old or the new version, never
  half-written (temp file in the same directory + ``os.replace``).
* :func:`check_writable_dir` -- the directory exists or can be made, and a file
  can be created in it.
* :func:`check_results_path` -- an existing results file is never replaced unless
  the user asked (``--overwrite``).
* :func:`check_pickle_free` -- a directory tree read by TensorDict / TorchRL holds
  only the JSON and memmap files those libraries write for tensors: no pickle
  payload (``pickle.pkl``, ``other.pickle``, ``*.pt``) that would run code on load.
* :func:`check_run_settings` -- an ``--out-dir`` is resumed only by a run with the
  same settings.
* :func:`file_sha256` -- the hash a results file or demo manifest records for the
  file it was made from, so a later run can tell the file was replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "UsageError",
    "UnsafeFileError",
    "atomic_write_text",
    "check_writable_dir",
    "check_results_path",
    "check_pickle_free",
    "check_run_settings",
    "RUN_SETTINGS_FILE",
    "file_sha256",
]

#: written in a run's ``--out-dir`` beside ``checkpoints/``
RUN_SETTINGS_FILE = "run_settings.json"

#: file suffixes TensorDict memmaps and TorchRL's checkpoint manifest consist of
_TENSOR_FILE_SUFFIXES = (".json", ".memmap")


class UsageError(ValueError):
    """Bad input or a refused action; the message says how to fix it (recipes exit with it).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from disc_modules.guards import UsageError, check_results_path
        >>> tmp = tempfile.TemporaryDirectory()
        >>> path = Path(tmp.name, "results.json")
        >>> check_results_path(path, overwrite=False).name  # a new file: fine
        'results.json'
        >>> _ = path.write_text("{}")
        >>> check_results_path(path, overwrite=False)
        Traceback (most recent call last):
          ...
        disc_modules.guards.UsageError: .../results.json already exists (an earlier or committed result). Pass --results OTHER.json to write elsewhere, or --overwrite to replace it.
        >>> check_results_path(path, overwrite=True).name  # replacing it, as asked
        'results.json'
        >>> tmp.cleanup()
    """


class UnsafeFileError(ValueError):
    """A data or checkpoint file that could execute code when loaded.

    Examples:
        >>> import pickle, tempfile
        >>> from pathlib import Path
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules.guards import UnsafeFileError, check_pickle_free
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     _ = TensorDict({"obs": torch.zeros(3, 2)}, batch_size=[3]).memmap(tmp)
        ...     check_pickle_free(tmp)  # JSON and memmap files only: passes
        ...     _ = Path(tmp, "other.pickle").write_bytes(pickle.dumps({"step": 1}))
        ...     check_pickle_free(tmp)
        Traceback (most recent call last):
          ...
        disc_modules.guards.UnsafeFileError: .../other.pickle is not a tensor or JSON file (it may be a pickle, which runs code when loaded); refusing to load .... Delete it and resume from an earlier checkpoint, or start the run afresh.
    """


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (readers see the old or the new file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _file_mode(path))  # mkstemp makes 0600; a results file is for everyone
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _file_mode(path: Path) -> int:
    """The existing file's mode, or what ``open()`` would give a new one (0666 & ~umask)."""
    if path.exists():
        return path.stat().st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def check_writable_dir(directory: str | Path, flag: str) -> Path:
    """Create ``directory`` if needed and make sure files can be written in it.

    Args:
        directory: the directory a run will write to.
        flag: the option that named it (for the message), e.g. ``"--out-dir"``.

    Raises:
        UsageError: it is a file, cannot be created, or is not writable.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise UsageError(f"{flag} {directory} is a file, not a directory; pass a directory.")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as err:
        raise UsageError(
            f"{flag} {directory} is not writable ({err.strerror}); pass a directory you can write to."
        ) from err
    return directory


def check_results_path(path: str | Path, overwrite: bool, flag: str = "--results") -> Path:
    """Refuse to replace an existing results file unless ``overwrite``; check its directory.

    Raises:
        UsageError: ``path`` exists and ``overwrite`` is false, or its directory is not writable.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise UsageError(
            f"{path} already exists (an earlier or committed result). Pass {flag} OTHER.json to "
            "write elsewhere, or --overwrite to replace it."
        )
    check_writable_dir(path.parent, f"the directory of {flag}")
    return path


def check_pickle_free(root: str | Path) -> None:
    """Refuse a TensorDict / TorchRL-checkpoint tree holding anything but tensors and JSON.

    TensorDict (0.15) writes non-tensor entries as ``pickle.pkl`` / ``other.pickle``
    and unpickles them on load unless told not to; TorchRL's ``Checkpoint.load``
    offers no way to tell it, so the tree is checked before it is read.

    Raises:
        UnsafeFileError: naming the first file that is neither ``.json`` nor ``.memmap``.
    """
    root = Path(root)
    for path in sorted(root.rglob("*")):
        if path.is_symlink():
            raise UnsafeFileError(f"{path} is a symbolic link; checkpoints hold plain files only.")
        if path.is_file() and path.suffix not in _TENSOR_FILE_SUFFIXES:
            raise UnsafeFileError(
                f"{path} is not a tensor or JSON file (it may be a pickle, which runs code when "
                f"loaded); refusing to load {root}. Delete it and resume from an earlier "
                "checkpoint, or start the run afresh."
            )


def check_run_settings(
    out_dir: str | Path,
    settings: dict,
    defaults: dict | None = None,
    recorded_as: Callable[[dict], dict] | None = None,
) -> None:
    """Resume ``out_dir`` only with the settings it was started with; record them if new.

    Args:
        out_dir: the run directory (checkpoints, logs, exported policy).
        settings: everything that changes what the run computes (JSON values).
        defaults: values of settings added after a run was started (absent from its
            record): such a run is resumed when the setting is at this default.
        recorded_as: reads an older record in today's terms before comparing (e.g. a
            recorded ``--device auto`` as the device type it resolves to here).

    Raises:
        UsageError: ``out_dir`` holds a run with other settings; lists each difference.
    """
    out_dir = Path(out_dir)
    path = out_dir / RUN_SETTINGS_FILE
    settings = json.loads(json.dumps(settings))  # tuples -> lists, as they read back
    if path.exists():
        recorded = json.loads(path.read_text())
        if recorded_as is not None:
            recorded = recorded_as(recorded)
        fill = json.loads(json.dumps(defaults or {}))
        before = {**{k: v for k, v in fill.items() if k in settings}, **recorded}
        changed = sorted(set(before) | set(settings))
        changed = [k for k in changed if before.get(k) != settings.get(k)]
        if changed:
            diff = "; ".join(f"{k}: {before.get(k)!r} -> {settings.get(k)!r}" for k in changed)
            raise UsageError(
                f"{out_dir} holds a run started with other settings ({diff}). Resuming it would "
                f"mix the two. Pass another --out-dir, or delete {out_dir} to start afresh."
            )
        return
    if (out_dir / "checkpoints").exists():
        raise UsageError(
            f"{out_dir} holds checkpoints but no {RUN_SETTINGS_FILE} (written by an older "
            f"version), so its settings cannot be checked. Pass another --out-dir, or delete "
            f"{out_dir}/checkpoints to start afresh."
        )
    atomic_write_text(path, json.dumps(settings, indent=1, sort_keys=True))


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file, read in ``chunk``-byte blocks.

    Args:
        path: the file to hash.
        chunk: bytes read at a time (the file is never held whole in memory).

    Returns:
        The hex digest (64 characters).
    """
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()
