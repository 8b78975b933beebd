"""LIBERO HDF5 import on small files the tests write, in both layouts."""

import json

import h5py
import numpy as np
import pytest
import torch

from disc_modules.experiments.data.chunks import add_action_chunks
from disc_modules.experiments.data.libero_demos import (
    LiberoDataError,
    LiberoImportConfig,
    import_libero,
    instruction_from_filename,
    libero90_category,
    load_libero,
)
from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    EPISODE_KEY,
    IMAGE_KEY,
    STATE_KEY,
    WRIST_IMAGE_KEY,
)


def write_demo_file(
    path, layout="original", demos=(5, 3), size=16, instruction="turn on the stove"
):
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if layout == "original":
            data.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
        for i, t in enumerate(demos):
            g = data.create_group(f"demo_{i}")
            g["actions"] = rng.uniform(-1, 1, (t, 7)).astype(np.float64)
            obs = g.create_group("obs")
            img = np.zeros((t, size, size, 3), np.uint8)
            img[:, 0, 0] = 255  # marker: top-left pixel of the stored image
            obs["agentview_rgb"] = img
            obs["eye_in_hand_rgb"] = img[:, ::-1].copy()  # marker bottom-left
            if layout == "original":
                obs["ee_states"] = np.arange(t * 6, dtype=np.float64).reshape(t, 6)
            else:
                obs["ee_pos"] = np.arange(t * 3, dtype=np.float64).reshape(t, 3)
                obs["ee_ori"] = -np.arange(t * 3, dtype=np.float64).reshape(t, 3)
            obs["gripper_states"] = np.full((t, 2), 0.04)
            obs["joint_states"] = np.zeros((t, 7))
    return path


@pytest.mark.parametrize("layout", ["original", "noops"])
def test_import_both_layouts_key_by_key(tmp_path, layout):
    src = tmp_path / "src"
    src.mkdir()
    name = (
        "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
        if layout == "original"
        else "turn_on_the_stove_demo.hdf5"
    )
    write_demo_file(src / name, layout)
    cfg = LiberoImportConfig(image_size=16, flip="none")  # keep the stored orientation
    import_libero(src, tmp_path / "store", config=cfg, progress=False)
    demos = load_libero(tmp_path / "store")
    data = demos.data
    assert demos.instructions == ["turn on the stove"]
    assert data.batch_size == (8,)
    assert data[IMAGE_KEY].shape == (8, 16, 16, 3) and data[IMAGE_KEY].dtype == torch.uint8
    assert data[WRIST_IMAGE_KEY].shape == (8, 16, 16, 3)
    assert data[IMAGE_KEY][:, 0, 0].eq(255).all() and data[WRIST_IMAGE_KEY][:, -1, 0].eq(255).all()
    assert data[STATE_KEY].shape == (8, 8) and data[STATE_KEY].dtype == torch.float32
    assert data[ACTION_KEY].shape == (8, 7) and data[ACTION_KEY].dtype == torch.float32
    if layout == "noops":  # ee_pos + ee_ori stand in for ee_states
        torch.testing.assert_close(data[STATE_KEY][1, 3:6], -torch.tensor([3.0, 4.0, 5.0]))
    assert data[EPISODE_KEY].tolist() == [0] * 5 + [1] * 3
    chunks = add_action_chunks(data, horizon=4)
    torch.testing.assert_close(chunks[ACTION_CHUNK_KEY][0], data[ACTION_KEY][0:4])
    assert chunks[ACTION_IS_PAD_KEY][3].tolist() == [False, False, True, True]


def test_resize_and_rotation(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_demo_file(src / "open_the_microwave_demo.hdf5", size=32)
    cfg = LiberoImportConfig(image_size=16)  # default: rotate180, upright like the envs
    import_libero(src, tmp_path / "store", config=cfg, progress=False)
    img = load_libero(tmp_path / "store").data[IMAGE_KEY]
    assert img.shape[1:] == (16, 16, 3)
    assert img[0, -1, -1].sum() > 0 and img[0, 0, 0].sum() == 0  # marker moved to bottom-right


def test_reimport_is_idempotent(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_demo_file(src / "a_demo.hdf5")
    write_demo_file(src / "b_demo.hdf5", instruction="open the drawer")
    store = tmp_path / "store"
    import_libero(src, store, config=LiberoImportConfig(image_size=16), progress=False)
    before = {p.name: p.stat().st_mtime_ns for p in (store / "tasks").iterdir()}
    import_libero(src, store, config=LiberoImportConfig(image_size=16), progress=False)
    after = {p.name: p.stat().st_mtime_ns for p in (store / "tasks").iterdir()}
    assert before == after
    assert load_libero(store).instructions == ["turn on the stove", "open the drawer"]


def test_malformed_inputs_name_file_and_key(tmp_path):
    cfg = LiberoImportConfig(image_size=16)
    with pytest.raises(FileNotFoundError, match="download"):
        import_libero(tmp_path / "missing", tmp_path / "s0", config=cfg, progress=False)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="No \\*.hdf5"):
        import_libero(empty, tmp_path / "s1", config=cfg, progress=False)

    bad = tmp_path / "bad"
    bad.mkdir()
    path = write_demo_file(bad / "x_demo.hdf5")
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 3])  # truncated download
    with pytest.raises(LiberoDataError, match="x_demo.hdf5.*(truncated|corrupt)"):
        import_libero(bad, tmp_path / "s2", config=cfg, progress=False)
    assert not load_or_empty(tmp_path / "s2")

    path.unlink()
    write_demo_file(path)
    with h5py.File(path, "a") as f:
        del f["data/demo_1/actions"]
    with pytest.raises(LiberoDataError, match="data/demo_1/actions"):
        import_libero(bad, tmp_path / "s3", config=cfg, progress=False)

    path.unlink()
    write_demo_file(path)
    with h5py.File(path, "a") as f:
        del f["data/demo_0/obs/gripper_states"]
        f["data/demo_0/obs/gripper_states"] = np.zeros((2, 2))
    with pytest.raises(LiberoDataError, match="5 actions but .*2.* steps"):
        import_libero(bad, tmp_path / "s4", config=cfg, progress=False)


def load_or_empty(store):
    try:
        return load_libero(store).tasks
    except FileNotFoundError:
        return []


def test_instruction_from_filename_and_categories():
    assert instruction_from_filename(
        "LIVING_ROOM_SCENE2_pick_up_the_milk_and_put_it_in_the_basket_demo.hdf5"
    ) == ("pick up the milk and put it in the basket")
    assert libero90_category("KITCHEN_SCENE3_turn_on_the_stove") == "easy"
    assert (
        libero90_category("KITCHEN_SCENE3_turn_on_the_stove_and_put_the_frying_pan_on_it") == "long"
    )


def test_recipe_without_data_says_how_to_get_it():
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run(
        [sys.executable, str(root / "recipes" / "bc_libero.py")],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=root,
    )
    assert proc.returncode == 2
    assert "--hdf5-dir" in proc.stderr and "not shipped by any package" in proc.stderr


def test_import_bar_writes_plain_lines_to_a_log_file(tmp_path, capsys):
    """Off a terminal the import bar prints plain lines (here one, at the end)."""
    src = tmp_path / "src"
    src.mkdir()
    write_demo_file(src / "a_demo.hdf5")
    write_demo_file(src / "b_demo.hdf5", instruction="open the drawer")
    import_libero(src, tmp_path / "store", config=LiberoImportConfig(image_size=16))
    err = capsys.readouterr().err
    assert "\r" not in err and "\x1b" not in err
    lines = [line for line in err.splitlines() if line.startswith("import libero_90")]
    assert len(lines) == 1 and lines[0].startswith("import libero_90 2/2 (100%)")
