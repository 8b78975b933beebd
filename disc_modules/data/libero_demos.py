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
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from disc_modules.data.storage import (
    finished_tasks,
    open_store,
    read_store,
    record_task,
    write_task,
)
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
]

LIBERO_SUITES = ("libero_90", "libero_10", "libero_spatial", "libero_object", "libero_goal")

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
    info = f["data"].attrs.get("problem_info")
    if info is not None:
        if isinstance(info, bytes):
            info = info.decode()
        try:
            text = json.loads(info).get("language_instruction", "")
        except (json.JSONDecodeError, AttributeError) as err:
            raise LiberoDataError(
                f"{path}: attribute 'data.problem_info' is not valid JSON ({err})."
            ) from err
        if isinstance(text, list):
            text = " ".join(text)
        if text.strip():
            return text.strip()
    return instruction_from_filename(path)


def _proprio(obs, keys: tuple[str, ...], path: Path, where: str, n: int) -> np.ndarray:
    parts = []
    for key in keys:
        if key == "ee_states" and key not in obs and "ee_pos" in obs and "ee_ori" in obs:
            parts += [obs["ee_pos"][()], obs["ee_ori"][()]]
        else:
            parts.append(_require(obs, key, path, where)[()])
    if any(len(p) != n for p in parts):
        lengths = [len(p) for p in parts]
        raise LiberoDataError(
            f"{path}: '{where}' has {n} actions but {lengths} steps of {list(keys)}."
        )
    return np.concatenate([np.asarray(p, np.float32).reshape(len(p), -1) for p in parts], -1)


def _images(raw: np.ndarray, config: LiberoImportConfig, path: Path, where: str) -> torch.Tensor:
    if raw.ndim != 4 or raw.shape[-1] != 3:
        raise LiberoDataError(
            f"{path}: '{where}' should be (T, H, W, 3) images, got shape {raw.shape}."
        )
    img = torch.from_numpy(np.ascontiguousarray(raw))
    if config.flip == "rotate180":
        img = img.flip(1, 2)
    elif config.flip == "vertical":
        img = img.flip(1)
    elif config.flip != "none":
        raise ValueError(f"flip must be 'none', 'rotate180' or 'vertical', got {config.flip!r}.")
    if img.shape[1] != config.image_size or img.shape[2] != config.image_size:
        x = img.permute(0, 3, 1, 2).float()
        x = torch.nn.functional.interpolate(
            x, size=(config.image_size,) * 2, mode="bilinear", antialias=True, align_corners=False
        )
        img = x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()
    return img


def read_libero_file(
    path: str | Path, task_id: int, config: LiberoImportConfig
) -> tuple[TensorDict, dict]:
    """All demos of one LIBERO HDF5 file as transitions ``[N]`` plus an info dict."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"LIBERO file not found: {path}. {_OBTAIN}")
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
                actions = np.asarray(_require(demo, "actions", path, where)[()], np.float32)
                obs = _require(demo, "obs", path, where)
                fields = {ACTION_KEY: torch.from_numpy(actions)}
                for src, dst in config.cameras.items():
                    raw = _require(obs, src, path, f"{where}/obs")[()]
                    fields[("observation", dst)] = _images(raw, config, path, f"{where}/obs/{src}")
                fields[STATE_KEY] = torch.from_numpy(
                    _proprio(obs, config.proprio, path, f"{where}/obs", len(actions))
                )
            except OSError as err:  # h5py raises OSError on truncated datasets
                raise LiberoDataError(
                    f"{path}: cannot read '{where}' (truncated file?): {err}"
                ) from err
            n = actions.shape[0]
            if actions.ndim != 2 or n == 0:
                raise LiberoDataError(
                    f"{path}: '{where}/actions' should be (T, 7), got shape {actions.shape}."
                )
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
    }


def import_libero(
    source: str | Path,
    root: str | Path,
    suite: str = "libero_90",
    config: LiberoImportConfig | None = None,
    progress: bool = True,
) -> dict:
    """Import every ``*.hdf5`` of ``source`` into the store ``root`` (idempotent).

    A task already imported from a file of the same size is skipped; a changed
    file is re-imported. Each task becomes readable only once complete.

    Returns:
        The manifest.
    """
    from tqdm.auto import tqdm

    if suite not in LIBERO_SUITES:
        raise ValueError(f"suite must be one of {LIBERO_SUITES}, got {suite!r}.")
    config = config or LiberoImportConfig()
    source = Path(source)
    if not source.is_dir():
        raise FileNotFoundError(f"LIBERO data folder not found: {source}. {_OBTAIN}")
    files = sorted(source.glob("*.hdf5"))
    if not files:
        raise FileNotFoundError(f"No *.hdf5 files in {source}. {_OBTAIN}")
    settings = {"suite": suite, **{k: v for k, v in asdict(config).items()}}
    settings["proprio"] = list(settings["proprio"])
    manifest = open_store(root, settings)
    done = set(finished_tasks(root, manifest))
    for i, path in enumerate(
        tqdm(files, desc=f"import {suite}", unit="file", disable=not progress)
    ):
        task = task_name_from_filename(path)
        entry = manifest["tasks"].get(task)
        if task in done and entry and entry.get("source_size") == path.stat().st_size:
            continue
        td, info = read_libero_file(path, i, config)
        write_task(root, task, td)
        record_task(root, manifest, task, info)
    return manifest


def load_libero(root: str | Path, tasks: list[str] | None = None):
    """Imported transitions plus per-task instructions (a :class:`~disc_modules.data.metaworld_demos.DemoSet`)."""
    from disc_modules.data.metaworld_demos import DemoSet

    data, tasks, manifest = read_store(root, tasks)
    return DemoSet(data, tasks, [manifest["tasks"][t]["instruction"] for t in tasks], manifest)


def libero90_category(task: str) -> str:
    """``easy`` / ``medium`` / ``long`` (the paper's split), or ``"other"`` for tasks outside LIBERO-90."""
    from importlib import resources

    table = json.loads(
        resources.files("disc_modules.data").joinpath("libero90_categories.json").read_text()
    )
    return table["tasks"].get(task, "other")
