"""Import LIBERO demonstration HDF5 files into the library's demo store.

Two layouts are read, both ``data/demo_<i>/...`` groups:

* the original LIBERO release (``<TASK>_demo.hdf5``): ``obs/agentview_rgb``,
  ``obs/eye_in_hand_rgb``, ``obs/ee_states`` (6), ``obs/gripper_states`` (2),
  ``obs/joint_states`` (7), ``actions`` (7); the instruction in the
  ``problem_info`` JSON attribute of ``data`` (``language_instruction``);
* the widely used no-op-filtered regeneration (``<task>_demo.hdf5`` or
  ``<task>.hdf5``): the same groups, with ``ee_pos`` (3) + ``ee_ori`` (3) in
  place of ``ee_states`` in some releases, and often no ``problem_info``
  (the instruction is then read from the file name).

Both store images as the simulator renders them (upside down). The LIBERO
envs of this library return upright images (TorchRL's ``LiberoEnv`` turns the
render by 180 degrees), so the import does the same by default
(``flip="rotate180"``); use ``flip="none"`` for files whose images were
already turned upright, so that training and evaluation agree.

Transitions get the TorchRL VLA keys: ``("observation","image")`` (agentview),
``("observation","wrist_image")`` (eye-in-hand), both ``(S, S, 3)`` uint8,
``("observation","state")`` (proprio, default ``ee_states + gripper_states`` =
8), ``"action"`` (7), ``"task_id"``, ``"episode"``, ``"step"``.

Files are checked before anything is stored, and a :class:`LiberoDataError`
naming the file, demo and key is raised for: non-numeric datasets, NaN / inf
actions or states, actions outside ``[-LIBERO_ACTION_BOUND, LIBERO_ACTION_BOUND]``
(``[-1, 1]``, the range of LIBERO's controllers), images that are neither
``uint8`` nor numbers in ``[0, 1]`` or ``[0, 255]``, empty instructions, and two
files that map to one task. Images are always stored as ``uint8``: float images
whose values all lie in ``[0, 1]`` are scaled by 255, other float images are
read as ``[0, 255]``.

Re-importing is idempotent: a task is skipped when its file's SHA-256 matches
the one recorded at import time (a store imported before hashes were recorded
is re-imported once). The import holds the store's write lock; under
``torchrun`` only rank 0 imports and the other ranks wait for its tasks.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from disc_modules.experiments.data.storage import (
    check_task_name,
    distributed_rank,
    finished_tasks,
    open_store,
    read_store,
    record_task,
    store_lock,
    wait_for_tasks,
    write_task,
)
from disc_modules.guards import file_sha256
from disc_modules.keys import (
    ACTION_KEY,
    EPISODE_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
)

__all__ = [
    "LiberoImportConfig",
    "import_libero",
    "load_libero",
    "instruction_from_filename",
    "LIBERO_SUITES",
    "libero90_category",
    "LiberoDataError",
    "LIBERO_ACTION_BOUND",
]

LIBERO_SUITES = ("libero_90", "libero_10", "libero_spatial", "libero_object", "libero_goal")

#: LIBERO's controllers take actions in [-1, 1]; larger ones (up to a rounding
#: slack of 1e-3) mark a corrupt file. Pass ``action_bound`` to :func:`import_libero`
#: for files recorded with another action scale.
LIBERO_ACTION_BOUND = 1.0
_ACTION_SLACK = 1e-3

_OBTAIN = (
    "LIBERO demonstrations are not in any package: download the suite's HDF5 files (the LIBERO "
    "release's 'datasets' for libero_90 / libero_10 / libero_spatial / libero_object / libero_goal, or "
    "their no-op-filtered regeneration) and pass the folder holding the *.hdf5 files."
)


class LiberoDataError(ValueError):
    """A LIBERO file is missing, truncated or malformed; the message names the file and key."""


@dataclass
class LiberoImportConfig:
    """How LIBERO files are turned into transitions.

    Attributes:
        image_size: side of the stored square images (resized with antialiasing).
        proprio: obs keys concatenated into the state; ``"ee_states"`` falls back
            to ``ee_pos + ee_ori`` for files that store those instead.
        flip: ``"rotate180"`` (upright, as the envs return them), ``"none"`` or ``"vertical"``.
        max_demos_per_task: keep at most this many demos per file (``None`` = all).
    """

    image_size: int = 128
    proprio: tuple[str, ...] = ("ee_states", "gripper_states")
    flip: str = "rotate180"
    max_demos_per_task: int | None = None
    cameras: dict = field(
        default_factory=lambda: {"agentview_rgb": "image", "eye_in_hand_rgb": "wrist_image"}
    )


def instruction_from_filename(path: str | Path) -> str:
    """``KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5`` -> ``"turn on the stove"``."""
    stem = Path(path).stem.removesuffix("_demo")
    stem = re.sub(r"^[A-Z_]+SCENE\d+_", "", stem)
    return stem.replace("_", " ").strip()


def task_name_from_filename(path: str | Path) -> str:
    return Path(path).stem.removesuffix("_demo")


def _require(group, key: str, path: Path, where: str):
    if key not in group:
        raise LiberoDataError(
            f"{path}: missing key '{where}/{key}' (found {sorted(group.keys())[:8]})."
        )
    return group[key]


def _instruction(f, path: Path) -> str:
    """The file's instruction: ``problem_info``'s ``language_instruction``, else the file name."""
    info = f["data"].attrs.get("problem_info")
    if info is not None:
        if isinstance(info, bytes):
            info = info.decode()
        try:
            parsed = json.loads(info)
        except (json.JSONDecodeError, TypeError) as err:
            raise LiberoDataError(
                f"{path}: attribute 'data.problem_info' is not valid JSON ({err})."
            ) from err
        if isinstance(parsed, dict) and "language_instruction" in parsed:
            text = parsed["language_instruction"]
            if isinstance(text, list) and all(isinstance(t, str) for t in text):
                text = " ".join(text)
            if not isinstance(text, str):
                raise LiberoDataError(
                    f"{path}: 'data.problem_info' has a language_instruction of type "
                    f"{type(text).__name__}, not a string."
                )
            if not text.strip():
                raise LiberoDataError(
                    f"{path}: 'data.problem_info' has an empty language_instruction; write the "
                    "instruction there, or delete the attribute to use the one in the file "
                    f"name ({instruction_from_filename(path)!r})."
                )
            return " ".join(text.split())
        if not isinstance(parsed, dict):
            raise LiberoDataError(
                f"{path}: attribute 'data.problem_info' should be a JSON object, got {info!r:.80}."
            )
    text = instruction_from_filename(path)
    if not text:
        raise LiberoDataError(
            f"{path}: no instruction: 'data.problem_info' has none and the file name gives an "
            "empty one; rename the file after its task (e.g. 'turn_on_the_stove_demo.hdf5')."
        )
    return text


def _numeric(value, path: Path, where: str) -> np.ndarray:
    """``value`` as an array, refusing non-numeric (string, object, compound) datasets."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise LiberoDataError(
            f"{path}: '{where}' should hold numbers, got dtype {arr.dtype}; "
            "the file is not a LIBERO demo file or is corrupt."
        )
    return arr


def _check_actions(actions: np.ndarray, path: Path, where: str, bound: float) -> None:
    """Refuse actions that are not ``(T, D)``, empty, NaN / inf or outside ``[-bound, bound]``."""
    if actions.ndim != 2 or actions.shape[0] == 0:
        raise LiberoDataError(f"{path}: '{where}' should be (T, 7), got shape {actions.shape}.")
    bad, what = ~np.isfinite(actions), "NaN / inf"
    if not bad.any():
        bad, what = np.abs(actions) > bound + _ACTION_SLACK, "out-of-range"
    if bad.any():
        t, d = (int(i) for i in np.argwhere(bad)[0])
        raise LiberoDataError(
            f"{path}: '{where}' holds {int(bad.sum())} {what} value(s), the first "
            f"{float(actions[t, d]):g} at step {t}, dim {d}; LIBERO actions lie in "
            f"[-{bound:g}, {bound:g}]. Fix or drop this demo (or pass action_bound= to "
            "import_libero for files recorded with another action scale)."
        )


def _proprio(obs, keys: tuple[str, ...], path: Path, where: str, n: int) -> np.ndarray:
    parts = []  # (dataset name, values)
    for key in keys:
        if key == "ee_states" and key not in obs and "ee_pos" in obs and "ee_ori" in obs:
            parts += [(k, obs[k][()]) for k in ("ee_pos", "ee_ori")]
        else:
            parts.append((key, _require(obs, key, path, where)[()]))
    parts = [_numeric(value, path, f"{where}/{key}") for key, value in parts]
    if any(len(p) != n for p in parts):
        lengths = [len(p) for p in parts]
        raise LiberoDataError(
            f"{path}: '{where}' has {n} actions but {lengths} steps of {list(keys)}."
        )
    state = np.concatenate([np.asarray(p, np.float32).reshape(len(p), -1) for p in parts], -1)
    if not np.isfinite(state).all():
        t = int(np.argwhere(~np.isfinite(state))[0][0])
        raise LiberoDataError(
            f"{path}: '{where}' has a NaN / inf value in {list(keys)} at step {t}; "
            "fix or drop this demo."
        )
    return state


def _pixels(raw: np.ndarray, path: Path, where: str) -> torch.Tensor:
    """``raw`` as a uint8 tensor, or a float32 one with values in ``[0, 255]``.

    ``uint8`` is kept as is; integers must lie in ``[0, 255]``; floats must be
    finite and lie in ``[0, 1]`` (scaled by 255) or ``[0, 255]``.
    """
    if raw.dtype == np.uint8:
        return torch.from_numpy(np.ascontiguousarray(raw))
    kind = raw.dtype.kind
    if kind not in "iuf":
        raise LiberoDataError(
            f"{path}: '{where}' should hold uint8 or float pixels, got dtype {raw.dtype}."
        )
    if raw.size == 0:
        return torch.zeros(raw.shape, dtype=torch.uint8)
    if kind == "f" and not np.isfinite(raw).all():
        raise LiberoDataError(f"{path}: '{where}' holds NaN / inf pixels; fix or drop this demo.")
    lo, hi = float(raw.min()), float(raw.max())
    if lo < 0 or hi > 255:
        expected = "[0, 1] or [0, 255]" if kind == "f" else "[0, 255]"
        raise LiberoDataError(
            f"{path}: '{where}' holds {raw.dtype} pixels in [{lo:g}, {hi:g}], expected "
            f"{expected}; convert the images to uint8 first."
        )
    if kind in "iu":
        return torch.from_numpy(raw.astype(np.uint8))
    scale = 255.0 if hi <= 1.0 else 1.0  # floats in [0, 1] are the usual normalized images
    return torch.from_numpy(raw.astype(np.float32)) * scale


def _images(raw: np.ndarray, config: LiberoImportConfig, path: Path, where: str) -> torch.Tensor:
    """``(T, S, S, 3)`` uint8 images of ``raw``, turned as ``config.flip`` says and resized."""
    if raw.ndim != 4 or raw.shape[-1] != 3:
        raise LiberoDataError(
            f"{path}: '{where}' should be (T, H, W, 3) images, got shape {raw.shape}."
        )
    if config.flip not in ("none", "rotate180", "vertical"):
        raise ValueError(f"flip must be 'none', 'rotate180' or 'vertical', got {config.flip!r}.")
    img = _pixels(raw, path, where)
    if config.flip == "rotate180":
        img = img.flip(1, 2)
    elif config.flip == "vertical":
        img = img.flip(1)
    if img.shape[1] != config.image_size or img.shape[2] != config.image_size:
        x = img.permute(0, 3, 1, 2).float()
        x = torch.nn.functional.interpolate(
            x, size=(config.image_size,) * 2, mode="bilinear", antialias=True, align_corners=False
        )
        img = x.permute(0, 2, 3, 1)
    if img.dtype != torch.uint8:
        img = img.round().clamp(0, 255).to(torch.uint8)
    return img.contiguous()


def read_libero_file(
    path: str | Path,
    task_id: int,
    config: LiberoImportConfig,
    *,
    action_bound: float = LIBERO_ACTION_BOUND,
    sha256: str | None = None,
) -> tuple[TensorDict, dict]:
    """All demos of one LIBERO HDF5 file as transitions ``[N]`` plus an info dict.

    Args:
        path: the HDF5 file.
        task_id: the ``task_id`` of its transitions.
        config: how the file is turned into transitions.
        action_bound: actions must lie in ``[-action_bound, action_bound]``.
        sha256: the file's SHA-256 if already computed (recorded in the info dict).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        LiberoDataError: the file is unreadable or malformed (the message names the key).
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"LIBERO file not found: {path}. {_OBTAIN}")
    sha256 = sha256 or file_sha256(path)
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise LiberoDataError(
            f"{path}: not a readable HDF5 file (truncated or corrupt download?): {err}"
        ) from err
    with f:
        data = _require(f, "data", path, "")
        demos = sorted(
            (k for k in data.keys() if k.startswith("demo_")), key=lambda k: int(k.split("_")[1])
        )
        if not demos:
            raise LiberoDataError(f"{path}: group 'data' holds no 'demo_<i>' groups.")
        if config.max_demos_per_task is not None:
            demos = demos[: config.max_demos_per_task]
        instruction = _instruction(f, path)
        parts = []
        for e, name in enumerate(demos):
            demo = data[name]
            where = f"data/{name}"
            try:
                raw_actions = _numeric(
                    _require(demo, "actions", path, where)[()], path, f"{where}/actions"
                )
                _check_actions(raw_actions, path, f"{where}/actions", action_bound)
                actions = raw_actions.astype(np.float32)
                obs = _require(demo, "obs", path, where)
                fields = {ACTION_KEY: torch.from_numpy(actions)}
                for src, dst in config.cameras.items():
                    raw = np.asarray(_require(obs, src, path, f"{where}/obs")[()])
                    fields[("observation", dst)] = _images(raw, config, path, f"{where}/obs/{src}")
                fields[STATE_KEY] = torch.from_numpy(
                    _proprio(obs, config.proprio, path, f"{where}/obs", len(actions))
                )
            except OSError as err:  # h5py raises OSError on truncated datasets
                raise LiberoDataError(
                    f"{path}: cannot read '{where}' (truncated file?): {err}"
                ) from err
            n = actions.shape[0]
            for key, value in fields.items():
                if value.shape[0] != n:
                    raise LiberoDataError(
                        f"{path}: '{where}' has {n} actions but {value.shape[0]} steps of {key}."
                    )
            fields[TASK_ID_KEY] = torch.full((n,), task_id, dtype=torch.long)
            fields[EPISODE_KEY] = torch.full((n,), e, dtype=torch.long)
            fields[STEP_KEY] = torch.arange(n)
            parts.append(TensorDict(fields, batch_size=[n]))
    td = torch.cat(parts)
    return td, {
        "instruction": instruction,
        "source": str(path),
        "demos": len(parts),
        "transitions": td.shape[0],
        "source_size": path.stat().st_size,
        "source_sha256": sha256,
    }


def import_libero(
    source: str | Path,
    root: str | Path,
    suite: str = "libero_90",
    config: LiberoImportConfig | None = None,
    progress: bool = True,
    *,
    action_bound: float = LIBERO_ACTION_BOUND,
    lock_timeout: float | None = None,
    rank_wait_timeout: float = 24 * 3600.0,
) -> dict:
    """Import every ``*.hdf5`` of ``source`` into the store ``root`` (idempotent).

    A task already imported from a file with the same content (SHA-256) is
    skipped; a changed file is re-imported. Each task becomes readable only once
    complete. Two files that map to one task name are refused before anything
    is imported.

    The store's write lock is held during the import (another importer into
    ``root`` is waited for). Under ``torchrun`` only rank 0 imports; the other
    ranks wait until the manifest lists every file's task with its current hash.

    Args:
        source: the folder holding the suite's ``*.hdf5`` files.
        root: the store directory.
        suite: one of :data:`LIBERO_SUITES`.
        config: how files are turned into transitions.
        progress: show a progress bar.
        action_bound: actions must lie in ``[-action_bound, action_bound]``.
        lock_timeout: seconds to wait for another importer holding the lock
            (``None``: as long as it takes; ``0``: raise at once).
        rank_wait_timeout: seconds a rank other than 0 waits for rank 0's tasks.

    Returns:
        The manifest.

    Raises:
        FileNotFoundError: ``source`` is missing or holds no ``*.hdf5``.
        LiberoDataError: a file is malformed, or two files map to one task.
        StoreLockedError: another process still holds the lock after ``lock_timeout``.
        TimeoutError: (ranks other than 0) rank 0's tasks did not appear in time.
    """
    if suite not in LIBERO_SUITES:
        raise ValueError(f"suite must be one of {LIBERO_SUITES}, got {suite!r}.")
    config = config or LiberoImportConfig()
    source = Path(source)
    if not source.is_dir():
        raise FileNotFoundError(f"LIBERO data folder not found: {source}. {_OBTAIN}")
    files = sorted(source.glob("*.hdf5"))
    if not files:
        raise FileNotFoundError(f"No *.hdf5 files in {source}. {_OBTAIN}")
    tasks = _tasks_of(files)
    settings = {"suite": suite, **{k: v for k, v in asdict(config).items()}}
    settings["proprio"] = list(settings["proprio"])
    rank, world = distributed_rank()
    if world > 1 and rank != 0:
        hashes = {task: file_sha256(path) for task, path in zip(tasks, files)}
        return wait_for_tasks(
            root,
            settings,
            lambda manifest: _pending(root, manifest, hashes),
            timeout=rank_wait_timeout,
            poll_s=min(2.0, max(0.05, rank_wait_timeout / 100)),
        )
    with store_lock(root, timeout=lock_timeout):
        manifest = open_store(root, settings)
        from disc_modules.experiments.console import progress_bar

        bar = progress_bar(tasks, desc=f"import {suite}", unit="file", disable=not progress)
        for i, (task, path) in enumerate(zip(bar, files)):
            sha = file_sha256(path)
            if not _pending(root, manifest, {task: sha}):
                continue
            td, info = read_libero_file(path, i, config, action_bound=action_bound, sha256=sha)
            write_task(root, task, td)
            record_task(root, manifest, task, info)
    return manifest


def _tasks_of(files: list[Path]) -> list[str]:
    """The task name of each file; refuses unusable names and two files of one task."""
    seen: dict[str, Path] = {}
    for path in files:
        task = task_name_from_filename(path)
        try:
            check_task_name(task)
        except ValueError as err:
            raise LiberoDataError(
                f"{path}: its file name gives the task name {task!r}, which cannot be stored "
                f"({err}); rename the file after its task (e.g. 'turn_on_the_stove_demo.hdf5')."
            ) from None
        if task in seen:
            raise LiberoDataError(
                f"{seen[task]} and {path} both map to the task {task!r} (the file name without "
                "'_demo' / '.hdf5'); nothing was imported. Keep one of them in the folder."
            )
        seen[task] = path
    return list(seen)


def _pending(root: str | Path, manifest: dict, hashes: dict[str, str]) -> list[str]:
    """Tasks of ``hashes`` not finished in ``root`` from a file with that SHA-256."""
    done = set(finished_tasks(root, manifest))
    return [
        t
        for t, sha in hashes.items()
        if t not in done or manifest["tasks"][t].get("source_sha256") != sha
    ]


def load_libero(
    root: str | Path,
    tasks: list[str] | None = None,
    memmap_dir: str | Path | None = None,
    horizon: int = 8,
):
    """Imported transitions plus per-task instructions (a :class:`~disc_modules.experiments.data.metaworld_demos.DemoSet`).

    Args:
        root: the store :func:`import_libero` wrote.
        tasks: which tasks (default: every finished one).
        memmap_dir: ``None`` reads every task into RAM; a directory gets one memory-mapped
            copy with the action chunks of ``horizon`` already added (:func:`memmap_store`),
            which a replay buffer samples without loading it (LIBERO-90's images exceed RAM).
        horizon: H of the chunks (only with ``memmap_dir``).
    """
    from disc_modules.experiments.data.memmap_store import memmap_store
    from disc_modules.experiments.data.metaworld_demos import DemoSet

    if memmap_dir is not None:
        data, tasks, manifest = memmap_store(root, memmap_dir, tasks, horizon)
    else:
        data, tasks, manifest = read_store(root, tasks)
    return DemoSet(data, tasks, [manifest["tasks"][t]["instruction"] for t in tasks], manifest)


def libero90_category(task: str) -> str:
    """``easy`` / ``medium`` / ``long`` (the paper's split), or ``"other"`` for tasks outside LIBERO-90."""
    from importlib import resources

    table = json.loads(
        resources.files("disc_modules.experiments.data")
        .joinpath("libero90_categories.json")
        .read_text()
    )
    return table["tasks"].get(task, "other")
