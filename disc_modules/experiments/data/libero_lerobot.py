"""A local LeRobot v3.0 dataset of LIBERO demos into the demo store (``bc_libero --dataset``).

Most LIBERO users hold their demos as LeRobot datasets (``parquet`` + ``mp4`` +
``meta/info.json``) rather than the official HDF5 files. This reads one with
:func:`~disc_modules.experiments.data.lerobot_format.read_lerobot` (offline, a local
folder) and writes one store task per LeRobot ``task`` string, with the same
entries and checks as the HDF5 import (:mod:`disc_modules.experiments.data.libero_demos`):
images turned and resized by :class:`~disc_modules.experiments.data.libero_demos.LiberoImportConfig`
(``flip``, ``image_size``), actions checked against LIBERO's range,
``observation.state`` as the proprio.

Task names. A LeRobot dataset names tasks by their instruction only. The
store needs the suite's task names for evaluation (``make_libero_env``), so
each instruction is matched against ``suite_tasks`` the way the HDF5 import
derives instructions from file names (``KITCHEN_SCENE3_turn_on_the_stove`` ->
"turn on the stove"). An instruction that several suite tasks share (LIBERO-90
repeats some across scenes) is refused, since the demos cannot tell the scenes
apart; one that matches none keeps its own name (``turn_on_the_stove``) and can
be trained on but not evaluated.

The dataset is read one task at a time (``read_lerobot(..., task_indices=[i])``
decodes only that task's frames), so memory holds one task, not the dataset;
each task is written to the store as soon as it is read, and a re-run with the
same dataset (fingerprint of its metadata files) keeps the tasks already written
and decodes nothing for them.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import torch
from tensordict import TensorDict

from disc_modules.experiments.data.lerobot_format import EPISODES_PATH
from disc_modules.experiments.data.libero_demos import (
    LIBERO_ACTION_BOUND,
    LiberoDataError,
    LiberoImportConfig,
    _check_actions,
    _images,
)
from disc_modules.experiments.data.storage import (
    finished_tasks,
    open_store,
    record_task,
    store_lock,
    write_task,
)
from disc_modules.keys import (
    ACTION_KEY,
    EPISODE_KEY,
    IMAGE_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
    WRIST_IMAGE_KEY,
)

__all__ = ["import_lerobot_libero", "suite_task_for"]


def suite_task_for(instruction: str, suite_tasks: list[str] | None) -> str:
    """The suite task an instruction belongs to (see the module docstring).

    Raises:
        LiberoDataError: several suite tasks have this instruction.
    """
    slug = re.sub(r"[^a-z0-9]+", "_", instruction.lower()).strip("_")
    if not slug:
        raise LiberoDataError(f"The task string {instruction!r} has no letters or digits.")
    matches = [
        name for name in suite_tasks or [] if re.sub(r"^[A-Z_]+SCENE\d+_", "", name).lower() == slug
    ]
    if len(matches) > 1:
        raise LiberoDataError(
            f"The instruction {instruction!r} belongs to {len(matches)} tasks of the suite "
            f"({matches}); a LeRobot dataset cannot say which scene a demo is from. Import "
            "those tasks from the official HDF5 files (--hdf5-dir) instead."
        )
    return matches[0] if matches else slug


def _fingerprint(dataset: Path) -> str:
    """SHA-256 of the dataset's metadata files (they change whenever its data does)."""
    digest = hashlib.sha256()
    for part in ("meta/info.json", "meta/tasks.parquet", EPISODES_PATH):
        path = dataset / part
        digest.update(part.encode())
        digest.update(path.read_bytes() if path.exists() else b"missing")
    return digest.hexdigest()


def import_lerobot_libero(
    dataset: str | Path,
    root: str | Path,
    suite_tasks: list[str] | None = None,
    config: LiberoImportConfig | None = None,
    *,
    action_bound: float = LIBERO_ACTION_BOUND,
) -> dict:
    """Import a local LeRobot v3.0 LIBERO dataset into the store ``root`` (idempotent).

    Args:
        dataset: the dataset folder (``meta/info.json`` inside).
        root: the store directory.
        suite_tasks: the suite's task names (``libero_task_names(suite)``), to name the
            store's tasks after them; ``None`` names each after its instruction.
        config: image size and orientation (``proprio`` and ``cameras`` do not apply:
            the dataset's ``observation.state`` and ``observation.images.{image,wrist_image}``
            are used).
        action_bound: actions must lie in ``[-action_bound, action_bound]``.

    Returns:
        The store's manifest.

    Raises:
        LeRobotFormatError: the folder is not a readable LeRobot v3 dataset (names the file).
        LiberoDataError: bad actions or images, an instruction shared by several suite
            tasks, or two instructions that map to one task name.
    """
    from disc_modules.experiments.data.lerobot_format import read_lerobot, read_lerobot_tasks

    config = config or LiberoImportConfig()
    dataset, root = Path(dataset), Path(root)
    texts = read_lerobot_tasks(dataset)  # the task table only: nothing decoded yet
    names = [suite_task_for(text, suite_tasks) for text in texts]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        raise LiberoDataError(
            f"{dataset}: several task strings map to the task name(s) {clash}; the store "
            "keeps one task per name."
        )
    fingerprint = _fingerprint(dataset)
    settings = {"source": "lerobot", "image_size": config.image_size, "flip": config.flip}
    with store_lock(root):
        manifest = open_store(root, settings)
        done = {
            t
            for t in finished_tasks(root, manifest)
            if manifest["tasks"][t].get("source_sha256") == fingerprint
        }
        if all(name in done for name in names):
            return manifest  # this dataset is in already: decode nothing
        for i, (task, instruction) in enumerate(zip(names, texts)):
            if task in done:
                continue
            rows = read_lerobot(dataset, task_indices=[i]).data  # this task's frames only
            if rows.shape[0] == 0:
                continue
            where = f"task {i} ({instruction!r})"
            actions = rows.get(ACTION_KEY)
            _check_actions(actions.numpy(), dataset, f"{where}: action", action_bound)
            fields = {ACTION_KEY: actions.float(), STATE_KEY: rows.get(STATE_KEY).float()}
            for key in (IMAGE_KEY, WRIST_IMAGE_KEY):
                if key in rows.keys(True):
                    fields[key] = _images(rows.get(key).numpy(), config, dataset, f"{where}: {key}")
            episodes = torch.unique_consecutive(rows.get(EPISODE_KEY), return_inverse=True)[1]
            fields[EPISODE_KEY] = episodes
            fields[STEP_KEY] = rows.get(STEP_KEY)
            fields[TASK_ID_KEY] = torch.full_like(episodes, i)
            write_task(root, task, TensorDict(fields, batch_size=[rows.shape[0]]))
            info = {
                "instruction": instruction,
                "episodes": int(episodes.max()) + 1,
                "transitions": int(rows.shape[0]),
                "source": str(dataset),
                "source_sha256": fingerprint,
            }
            record_task(root, manifest, task, info)
    return manifest
