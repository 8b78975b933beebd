"""Demo stores to and from LeRobot datasets (format v3.0), offline, from local folders.

    python -m disc_modules.experiments.data.export_lerobot data/metaworld/state_d100 exports/metaworld_d100

Layout written and read (LeRobot's ``codebase_version`` v3.0; one data file and
one video file per camera, ``chunk-000/file-000``)::

    meta/info.json                         features, fps, totals, path templates
    meta/stats.json                        per feature: mean, std, min, max, count
    meta/tasks.parquet                     task (the instruction) -> task_index
    meta/episodes/chunk-000/file-000.parquet
                                           per episode: index, tasks, length, frame range,
                                           and per camera the video file and time range
    data/chunk-000/file-000.parquet        per frame: observation.state, action, timestamp,
                                           frame_index, episode_index, index, task_index
    videos/observation.images.<camera>/chunk-000/file-000.mp4
                                           all episodes of one camera, back to back

Keys: ``("observation","state")`` <-> ``observation.state``, ``"action"`` <->
``action``, ``("observation","image")`` <-> ``observation.images.image`` and
``("observation","wrist_image")`` <-> ``observation.images.wrist_image`` (the
names of LeRobot's LIBERO datasets), ``task_id`` <-> ``task_index``,
``episode`` <-> ``episode_index``, ``step`` <-> ``frame_index``; the instruction
is the LeRobot ``task`` string.

Videos are H.264 in RGB at constant quality 0 (``libx264rgb``, lossless), so a
round trip returns the same pixels; ``lossless=False`` writes ordinary
``yuv420p`` H.264, a tenth of the size, and changes pixel values by a few levels.

TorchRL 0.15 ships ``LeRobotExperienceReplay`` and ``LeRobotDatasetAdapter``:
both load through Hugging Face ``datasets`` / the hub (a repo id or its cache),
neither reads a bare local v3 folder without the ``lerobot`` and ``datasets``
packages, and neither writes one; hence this module, which needs only
``pyarrow`` and ``av``. Reading reuses TorchRL's column-name convention
(:func:`torchrl.data.datasets.lerobot.lerobot_columns_to_tensordict` maps the
same names to its VLA keys).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from disc_modules.guards import atomic_write_text
from disc_modules.keys import (
    ACTION_KEY,
    EPISODE_KEY,
    IMAGE_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
    WRIST_IMAGE_KEY,
)

__all__ = [
    "CODEBASE_VERSION",
    "LEROBOT_NAMES",
    "LeRobotFormatError",
    "LeRobotData",
    "export_lerobot",
    "read_lerobot",
    "read_lerobot_tasks",
]

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"

#: library key -> LeRobot feature name (vectors and cameras)
LEROBOT_NAMES = {
    STATE_KEY: "observation.state",
    ACTION_KEY: "action",
    IMAGE_KEY: "observation.images.image",
    WRIST_IMAGE_KEY: "observation.images.wrist_image",
}
_VECTORS = (STATE_KEY, ACTION_KEY)
_CAMERAS = (IMAGE_KEY, WRIST_IMAGE_KEY)


class LeRobotFormatError(ValueError):
    """A LeRobot dataset that cannot be read, naming the file and what is wrong."""


@dataclass
class LeRobotData:
    """A LeRobot dataset read into the library's layout.

    Attributes:
        data: every frame, TensorDict ``[N]`` with the demo store's keys.
        tasks: the dataset's task strings, indexed by ``task_id``.
        info: ``meta/info.json``.
    """

    data: TensorDict
    tasks: list[str]
    info: dict


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:  # pragma: no cover - an install problem, said clearly
        raise ImportError(
            "LeRobot datasets need pyarrow: pip install pyarrow (or the [lerobot] extra)."
        ) from err
    return pa, pq


def _pandas_index_metadata(index: str, columns: list[tuple[str, str]]) -> bytes:
    """The schema metadata pandas writes, so ``pd.read_parquet`` restores ``index`` as the index.

    LeRobot reads ``meta/tasks.parquet`` with pandas and expects the task strings
    as the frame's index; pyarrow alone does not mark a column as one.
    """
    entry = [{"name": n, "field_name": n, "pandas_type": t, "numpy_type": "object" if t ==
              "unicode" else t, "metadata": None} for n, t in columns]  # fmt: skip
    return json.dumps(
        {
            "index_columns": [index],
            "column_indexes": [],
            "columns": entry,
            "creator": {"library": "disc_modules"},
            "pandas_version": "2.2.0",
        }
    ).encode()


def _stats(values: np.ndarray) -> dict:
    flat = values.reshape(values.shape[0], -1).astype(np.float64)
    return {
        "mean": flat.mean(0).tolist(),
        "std": flat.std(0).tolist(),
        "min": flat.min(0).tolist(),
        "max": flat.max(0).tolist(),
        "count": [int(values.shape[0])],
    }


def _image_stats(frames: np.ndarray) -> dict:
    """Per-channel stats in [0, 1], shaped (3, 1, 1) as LeRobot stores them for cameras."""
    x = frames.reshape(-1, 3).astype(np.float64) / 255.0
    per = {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0)}
    out = {k: v.reshape(3, 1, 1).tolist() for k, v in per.items()}
    out["count"] = [int(frames.shape[0])]
    return out


#: frames between key frames of exported videos: a reader seeking to an episode decodes
#: at most this many frames before it (LeRobot's own encoder uses 2, at a larger file)
_GOP = 10


def _encode_video(frames: np.ndarray, path: Path, fps: int, lossless: bool) -> dict:
    """Write ``frames`` (T, H, W, 3) uint8 as one MP4; returns LeRobot's video info."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    codec, pix_fmt, options = (
        ("libx264rgb", "rgb24", {"crf": "0", "preset": "veryfast", "g": str(_GOP)})
        if lossless
        else ("libx264", "yuv420p", {"crf": "18", "preset": "veryfast", "g": str(_GOP)})
    )
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps, options=options)
        stream.height, stream.width = frames.shape[1], frames.shape[2]
        stream.pix_fmt = pix_fmt
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return {
        "video.height": int(frames.shape[1]),
        "video.width": int(frames.shape[2]),
        "video.codec": "h264",
        "video.pix_fmt": pix_fmt,
        "video.is_depth_map": False,
        "video.fps": fps,
        "video.channels": 3,
        "has_audio": False,
    }


def export_lerobot(
    store: str | Path,
    out: str | Path,
    *,
    fps: int = 80,
    robot_type: str = "sawyer",
    tasks: list[str] | None = None,
    lossless: bool = True,
    overwrite: bool = False,
) -> Path:
    """Write a demo store as a LeRobot v3.0 dataset (made visible atomically).

    Args:
        store: a demo store (Meta-World, shared scene or LIBERO import).
        out: the dataset folder to create.
        fps: frames per second recorded in the dataset (Meta-World's control rate:
            80 Hz, 5 MuJoCo steps of 2.5 ms; LIBERO's: 20 Hz).
        robot_type: LeRobot's ``robot_type`` field.
        tasks: which tasks of the store (default: all finished ones).
        lossless: lossless RGB video (exact round trip) or ordinary H.264.
        overwrite: replace an existing ``out``.

    Returns:
        ``out``.

    Raises:
        FileExistsError: ``out`` exists and ``overwrite`` is not set.
    """
    from disc_modules.experiments.data.storage import read_store

    pa, pq = _pyarrow()
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it.")
    data, names, manifest = read_store(store, tasks)
    instructions = [manifest["tasks"][t].get("instruction", t) for t in names]
    n = data.shape[0]
    episode = data[EPISODE_KEY].numpy()
    order = np.argsort(episode, kind="stable")  # episodes contiguous, frames in order
    if not np.array_equal(order, np.arange(n)):
        data = data[torch.from_numpy(order)]
        episode = episode[order]
    frame = data[STEP_KEY].numpy().astype(np.int64)
    task_index = data[TASK_ID_KEY].numpy().astype(np.int64)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    ends = np.r_[starts[1:], n]
    episode_index = np.repeat(np.arange(len(starts)), ends - starts)  # 0..E-1

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        columns, features, stats = {}, {}, {}
        for key in _VECTORS:
            values = data[key].numpy().astype(np.float32)
            name = LEROBOT_NAMES[key]
            columns[name] = pa.FixedSizeListArray.from_arrays(
                pa.array(values.reshape(-1)), values.shape[1]
            )
            features[name] = {"dtype": "float32", "shape": [values.shape[1]], "names": None}
            stats[name] = _stats(values)
        timestamp = (frame / fps).astype(np.float32)
        for name, values, dtype in (
            ("timestamp", timestamp, "float32"),
            ("frame_index", frame, "int64"),
            ("episode_index", episode_index, "int64"),
            ("index", np.arange(n, dtype=np.int64), "int64"),
            ("task_index", task_index, "int64"),
        ):
            columns[name] = pa.array(values)
            features[name] = {"dtype": dtype, "shape": [1], "names": None}
            stats[name] = _stats(values[:, None])
        data_file = staging / DATA_PATH.format(chunk_index=0, file_index=0)
        data_file.parent.mkdir(parents=True)
        pq.write_table(pa.table(columns), data_file)

        episodes = {
            "episode_index": pa.array(np.arange(len(starts), dtype=np.int64)),
            "tasks": pa.array([[instructions[task_index[s]]] for s in starts]),
            "length": pa.array((ends - starts).astype(np.int64)),
            "data/chunk_index": pa.array(np.zeros(len(starts), np.int64)),
            "data/file_index": pa.array(np.zeros(len(starts), np.int64)),
            "dataset_from_index": pa.array(starts.astype(np.int64)),
            "dataset_to_index": pa.array(ends.astype(np.int64)),
            "meta/episodes/chunk_index": pa.array(np.zeros(len(starts), np.int64)),
            "meta/episodes/file_index": pa.array(np.zeros(len(starts), np.int64)),
        }
        video_keys = []
        for key in _CAMERAS:
            if key not in data.keys(True):
                continue
            name = LEROBOT_NAMES[key]
            frames = data[key].numpy()
            if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
                raise ValueError(f"{key} must be (N, H, W, 3) uint8 images, got {frames.shape}.")
            path = staging / VIDEO_PATH.format(video_key=name, chunk_index=0, file_index=0)
            info = _encode_video(frames, path, fps, lossless)
            h, w = frames.shape[1:3]
            features[name] = {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": info,
            }
            stats[name] = _image_stats(frames)
            episodes[f"videos/{name}/chunk_index"] = pa.array(np.zeros(len(starts), np.int64))
            episodes[f"videos/{name}/file_index"] = pa.array(np.zeros(len(starts), np.int64))
            episodes[f"videos/{name}/from_timestamp"] = pa.array(starts / fps)
            episodes[f"videos/{name}/to_timestamp"] = pa.array(ends / fps)
            video_keys.append(name)
        (staging / EPISODES_PATH).parent.mkdir(parents=True)
        pq.write_table(pa.table(episodes), staging / EPISODES_PATH)

        task_table = pa.table(
            {"task": pa.array(instructions), "task_index": pa.array(np.arange(len(names)))}
        ).replace_schema_metadata(
            {
                b"pandas": _pandas_index_metadata(
                    "task", [("task", "unicode"), ("task_index", "int64")]
                )
            }  # fmt: skip
        )
        pq.write_table(task_table, staging / "meta" / "tasks.parquet")
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": len(starts),
            "total_frames": int(n),
            "total_tasks": len(names),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": fps,
            "splits": {"train": f"0:{len(starts)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video_keys else None,
            "features": features,
            "disc_modules": {"source_store": str(store), "store_tasks": names},
        }
        atomic_write_text(staging / "meta" / "info.json", json.dumps(info, indent=2))
        atomic_write_text(staging / "meta" / "stats.json", json.dumps(stats, indent=2))
        if out.exists():
            shutil.rmtree(out)
        staging.rename(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def _read_table(path: Path, pq):
    if not path.exists():
        raise LeRobotFormatError(f"{path} is missing; the dataset is incomplete.")
    try:
        return pq.read_table(path)
    except Exception as err:  # pyarrow raises ArrowInvalid / OSError for damaged files
        raise LeRobotFormatError(
            f"{path} cannot be read as parquet ({type(err).__name__}: {err}); the file is "
            "truncated or damaged: copy or export it again."
        ) from err


#: a clip starting at most this many frames after the decoder's position is reached by
#: decoding on rather than by a seek (which restarts at the key frame before it)
_DECODE_ON = 64


def _decode_clips(path: Path, clips: list[tuple[int, int]], fps: float):
    """Yield ``((first, length), frames)`` for each clip of one video, ``frames`` ``(n, H, W, 3)``.

    A clip is reached by decoding on from the previous one when it starts shortly
    after it (clips of consecutive episodes), else by a seek to the key frame before
    it: a video holding many episodes is decoded about once in all, not from its
    start for every episode, and one clip's frames are in memory at a time. A clip
    the video is too short for comes back shorter (``None`` when empty).

    Args:
        path: the MP4 file.
        clips: ``(first frame, length)`` per clip, in the order they are wanted.
        fps: the dataset's frame rate (frame index = round(timestamp x fps)).

    Raises:
        LeRobotFormatError: the video is missing, has no timestamps, or cannot be decoded.
    """
    import av

    if not path.exists():
        raise LeRobotFormatError(f"{path} is missing; the dataset's videos are incomplete.")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            frames_in, pending, position = None, None, None
            for first, length in clips:
                if frames_in is None or first < position or first - position > _DECODE_ON:
                    target = int(first / fps / stream.time_base)
                    container.seek(target, stream=stream, backward=True, any_frame=False)
                    frames_in, pending = iter(container.decode(stream)), None
                kept = []
                while True:
                    frame = pending if pending is not None else next(frames_in, None)
                    pending = None
                    if frame is None:  # end of the video
                        position = float("inf")
                        break
                    if frame.time is None:
                        raise LeRobotFormatError(f"{path} has frames without timestamps.")
                    position = round(frame.time * fps)
                    if position >= first + length:
                        pending = frame  # the next clip may start here
                        break
                    if position >= first:
                        kept.append(frame.to_ndarray(format="rgb24"))  # (H, W, 3) uint8
                yield (first, length), (np.stack(kept) if kept else None)
    except (av.error.FFmpegError, ValueError) as err:
        raise LeRobotFormatError(
            f"{path} cannot be decoded ({err}); the video is damaged."
        ) from err


def read_lerobot_tasks(root: str | Path) -> list[str]:
    """The task strings of a local LeRobot v3 dataset, by ``task_index`` (reads only
    ``meta/tasks.parquet``).

    Raises:
        LeRobotFormatError: the file is missing or damaged (names it).
    """
    _, pq = _pyarrow()
    path = Path(root) / "meta" / "tasks.parquet"
    table = _read_table(path, pq).to_pydict()
    column = "task" if "task" in table else "__index_level_0__"
    if column not in table or "task_index" not in table:
        raise LeRobotFormatError(f"{path} has no task / task_index.")
    return [t for _, t in sorted(zip(table["task_index"], table[column]))]


def read_lerobot(root: str | Path, task_indices: list[int] | None = None) -> LeRobotData:
    """Read a local LeRobot v3.0 dataset into the demo store's layout.

    Frames of a camera are taken from its video by each episode's
    ``from_timestamp`` (rounded to frames at the dataset's fps). Only the frames
    of the episodes read are decoded (each from the key frame before it) and kept:
    an import of a large dataset reads it a few tasks at a time (``task_indices``)
    with memory for those tasks only. A task index with no frames gives no rows.

    Args:
        root: the dataset folder.
        task_indices: read only the frames of these ``task_index`` values (``None``:
            every frame). ``task_id`` keeps the dataset's indices.

    Raises:
        LeRobotFormatError: a missing ``meta/info.json``, another codebase version,
            a missing or damaged parquet or video file, or an unknown feature
            layout; each names the file.
    """
    pa, pq = _pyarrow()
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        raise LeRobotFormatError(
            f"{info_path} is missing: {root} is not a LeRobot dataset (v3.0 keeps its "
            "features and paths there)."
        )
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as err:
        raise LeRobotFormatError(f"{info_path} is not valid JSON ({err}).") from err
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise LeRobotFormatError(
            f"{info_path} says codebase_version {version!r}; this reader handles v3.x "
            "(convert older datasets with LeRobot's convert_dataset_v21_to_v30)."
        )
    features, fps = info.get("features", {}), info.get("fps")
    if not fps:
        raise LeRobotFormatError(f"{info_path} has no fps.")
    episodes = _read_table(root / EPISODES_PATH, pq).to_pydict()
    tasks = read_lerobot_tasks(root)

    data_files = sorted({
        (c, f) for c, f in zip(episodes["data/chunk_index"], episodes["data/file_index"])
    })  # fmt: skip
    tables = [
        _read_table(root / info["data_path"].format(chunk_index=c, file_index=f), pq)
        for c, f in data_files
    ]
    table = pa.concat_tables(tables)
    for name in ("task_index", "episode_index", "frame_index"):
        if name not in table.column_names:
            raise LeRobotFormatError(f"{root}: no {name!r} column in the data files.")
    selected = np.ones(table.num_rows, bool)  # (N_dataset,) rows that are read
    if task_indices is not None:
        selected = np.isin(np.asarray(table.column("task_index")), task_indices)
        rows = np.flatnonzero(selected)
        table = table.take(pa.array(rows))
        position = np.cumsum(selected) - 1  # dataset row -> row of the table read
    wanted = {v: k for k, v in LEROBOT_NAMES.items() if k in _VECTORS}
    out = {}
    for name, key in wanted.items():
        if name not in table.column_names:
            raise LeRobotFormatError(f"{root}: no {name!r} column in the data files.")
        out[key] = torch.from_numpy(
            np.array(table.column(name).combine_chunks().flatten()).reshape(table.num_rows, -1)
        ).float()
    for name, key in (("task_index", TASK_ID_KEY), ("episode_index", EPISODE_KEY),
                      ("frame_index", STEP_KEY)):  # fmt: skip
        out[key] = torch.from_numpy(np.asarray(table.column(name)).astype(np.int64))
    # episodes read: (episode, first dataset row, length); their rows are contiguous
    starts = np.asarray(episodes["dataset_from_index"], np.int64)
    read = [
        (e, int(start), int(length))
        for e, (start, length) in enumerate(zip(starts, episodes["length"]))
        if start < len(selected) and selected[start]
    ]
    for key in _CAMERAS:
        name = LEROBOT_NAMES[key]
        if name not in features:
            continue
        frames = np.zeros((table.num_rows, *features[name]["shape"]), np.uint8)
        by_file: dict[Path, list[tuple[int, int, int, int]]] = {}
        for e, start, length in read:
            path = root / info["video_path"].format(
                video_key=name,
                chunk_index=episodes[f"videos/{name}/chunk_index"][e],
                file_index=episodes[f"videos/{name}/file_index"][e],
            )
            first = round(episodes[f"videos/{name}/from_timestamp"][e] * fps)
            by_file.setdefault(path, []).append((e, start, first, length))
        for path, clips in by_file.items():
            decoded = _decode_clips(path, [(first, n) for _, _, first, n in clips], fps)
            for (e, start, first, length), (_, clip) in zip(clips, decoded):
                if clip is None or len(clip) != length:
                    raise LeRobotFormatError(
                        f"{path} is too short for episode {e}, which needs frames {first} "
                        f"to {first + length}: the video is shorter than its metadata says."
                    )
                row = start if task_indices is None else int(position[start])
                frames[row : row + length] = clip  # written at once: one clip in memory
        out[key] = torch.from_numpy(frames)
    return LeRobotData(TensorDict(out, batch_size=[table.num_rows]), tasks, info)
