"""Demo stores to LeRobot v3.0 datasets and back (disc_modules.experiments.data.lerobot_format)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("pyarrow")
pytest.importorskip("av")

from disc_modules.experiments.data.lerobot_format import (  # noqa: E402
    LeRobotFormatError,
    export_lerobot,
    read_lerobot,
)
from disc_modules.experiments.data.storage import open_store, read_store, record_task, write_task  # noqa: E402
from disc_modules.keys import (  # noqa: E402
    ACTION_KEY,
    EPISODE_KEY,
    IMAGE_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
    WRIST_IMAGE_KEY,
)

ROOT = Path(__file__).resolve().parents[1]


def make_store(root: Path, images: bool = False, episodes: tuple[int, int] = (2, 3)) -> Path:
    """Two tasks, 2 and 3 episodes (or ``episodes``) of 4-6 steps, 39-dim states (and two
    16 px cameras)."""
    manifest = open_store(root, {"demos_per_task": 3})
    gen = torch.Generator().manual_seed(0)
    counts = zip(("drawer-open", "button-press"), episodes)
    for t, (task, episodes) in enumerate(counts):
        lengths = [4 + (e % 3) for e in range(episodes)]
        n = sum(lengths)
        fields = {
            STATE_KEY: torch.randn(n, 39, generator=gen),
            ACTION_KEY: torch.rand(n, 4, generator=gen) * 2 - 1,
            TASK_ID_KEY: torch.full((n,), t),
            EPISODE_KEY: torch.repeat_interleave(torch.arange(episodes), torch.tensor(lengths)),
            STEP_KEY: torch.cat([torch.arange(k) for k in lengths]),
        }
        if images:
            for key in (IMAGE_KEY, WRIST_IMAGE_KEY):
                fields[key] = torch.randint(
                    0, 256, (n, 16, 16, 3), generator=gen, dtype=torch.uint8
                )
        write_task(root, task, TensorDict(fields, batch_size=[n]))
        record_task(root, manifest, task, {"instruction": f"do {task} now"})
    return root


def test_reading_some_tasks_decodes_only_their_frames(tmp_path, monkeypatch):
    import av

    # 12 episodes of 4-6 frames in one video per camera, with a key frame every 5 frames
    out = export_lerobot(make_store(tmp_path / "store", images=True, episodes=(6, 6)),
                         tmp_path / "ds", fps=80)  # fmt: skip
    full = read_lerobot(out).data
    decoded = []
    real_open = av.open

    class Counting:  # the container, counting the frames it decodes
        def __init__(self, *a, **kw):
            self.container = real_open(*a, **kw)

        def __enter__(self):
            self.container.__enter__()
            return self

        def __exit__(self, *exc):
            return self.container.__exit__(*exc)

        def __getattr__(self, name):
            return getattr(self.container, name)

        def decode(self, *a, **kw):
            for frame in self.container.decode(*a, **kw):
                decoded.append(1)
                yield frame

    monkeypatch.setattr(av, "open", Counting)
    for task in (1, 0):
        decoded.clear()
        part = read_lerobot(out, task_indices=[task]).data
        expected = full[full[TASK_ID_KEY] == task]
        assert part.shape == expected.shape
        for key in expected.keys(True, True):
            assert torch.equal(part[key], expected[key]), (task, key)
        # the task's frames, from the key frame before them (every 10 frames) and one frame
        # past them, per camera: not both whole videos (2 x len(full) frames)
        assert len(decoded) <= 2 * (expected.shape[0] + 10 + 1), len(decoded)
        assert len(decoded) < 2 * full.shape[0] * 0.75


@pytest.mark.parametrize("images", [False, True], ids=["state", "two_cameras"])
def test_round_trip_is_key_by_key_equal(tmp_path, images):
    store = make_store(tmp_path / "store", images)
    out = export_lerobot(store, tmp_path / "ds", fps=80)
    back = read_lerobot(out)
    original, names, _ = read_store(store)
    assert back.tasks == [f"do {t} now" for t in names]
    keys = [STATE_KEY, ACTION_KEY, TASK_ID_KEY, STEP_KEY] + (
        [IMAGE_KEY, WRIST_IMAGE_KEY] if images else []
    )
    for key in keys:
        assert torch.equal(back.data[key], original[key].to(back.data[key].dtype)), key
    # episodes renumbered 0..E-1 in order, same boundaries
    renumbered = torch.unique_consecutive(original[EPISODE_KEY], return_inverse=True)[1]
    assert torch.equal(back.data[EPISODE_KEY], renumbered)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 5
    assert info["total_frames"] == original.shape[0] and info["fps"] == 80
    assert ("observation.images.image" in info["features"]) == images
    stats = json.loads((out / "meta" / "stats.json").read_text())
    mean = original[STATE_KEY].double().mean(0)
    assert torch.allclose(torch.tensor(stats["observation.state"]["mean"]).double(), mean)


def test_refuses_to_replace_an_existing_dataset(tmp_path):
    store = make_store(tmp_path / "store")
    export_lerobot(store, tmp_path / "ds")
    with pytest.raises(FileExistsError, match="overwrite"):
        export_lerobot(store, tmp_path / "ds")
    export_lerobot(store, tmp_path / "ds", overwrite=True)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ds.")]  # no staging left


def test_tasks_file_reads_as_pandas_index_when_pandas_is_there(tmp_path):
    pd = pytest.importorskip("pandas")
    out = export_lerobot(make_store(tmp_path / "store"), tmp_path / "ds")
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")  # as LeRobot's load_tasks reads it
    assert list(tasks.index) == ["do drawer-open now", "do button-press now"]
    assert list(tasks["task_index"]) == [0, 1]


def test_damaged_datasets_name_the_file(tmp_path):
    out = export_lerobot(make_store(tmp_path / "store", images=True), tmp_path / "ds")
    data = out / "data" / "chunk-000" / "file-000.parquet"
    video = out / "videos" / "observation.images.wrist_image" / "chunk-000" / "file-000.mp4"
    info = out / "meta" / "info.json"

    blob = data.read_bytes()
    data.write_bytes(blob[: len(blob) // 2])  # truncated
    with pytest.raises(LeRobotFormatError, match="file-000.parquet.*truncated or damaged"):
        read_lerobot(out)
    data.write_bytes(blob)
    video.unlink()
    with pytest.raises(LeRobotFormatError, match="wrist_image.*file-000.mp4 is missing"):
        read_lerobot(out)
    info.unlink()
    with pytest.raises(LeRobotFormatError, match="meta/info.json is missing"):
        read_lerobot(out)


def test_export_command(tmp_path):
    store = make_store(tmp_path / "store")
    cmd = [
        sys.executable,
        "-m",
        "disc_modules.experiments.data.export_lerobot",
        str(store),
        str(tmp_path / "ds"),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert again.returncode != 0 and "exists; pass overwrite" in again.stderr
