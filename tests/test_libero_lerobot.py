"""LeRobot v3.0 LIBERO datasets into the demo store (bc_libero --dataset)."""

import pytest
import torch

pytest.importorskip("pyarrow")
pytest.importorskip("av")

import disc_modules.experiments.data.lerobot_format as lerobot_format  # noqa: E402
from disc_modules.experiments.data.lerobot_format import export_lerobot  # noqa: E402
from disc_modules.experiments.data.libero_demos import LiberoDataError, LiberoImportConfig  # noqa: E402
from disc_modules.experiments.data.libero_lerobot import import_lerobot_libero, suite_task_for  # noqa: E402
from disc_modules.experiments.data.storage import read_store  # noqa: E402
from disc_modules.keys import ACTION_KEY, EPISODE_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY  # noqa: E402
from tests.test_lerobot_format import make_store  # noqa: E402

SUITE = ["KITCHEN_SCENE1_do_drawer_open_now", "LIVING_ROOM_SCENE2_do_button_press_now", "OTHER"]


def test_instructions_map_to_the_suites_task_names():
    assert suite_task_for("Do drawer-open now", SUITE) == "KITCHEN_SCENE1_do_drawer_open_now"
    assert suite_task_for("turn on the stove", SUITE) == "turn_on_the_stove"  # kept, named
    shared = ["KITCHEN_SCENE1_open_it", "KITCHEN_SCENE2_open_it"]
    with pytest.raises(LiberoDataError, match="belongs to 2 tasks of the suite"):
        suite_task_for("open it", shared)


def test_a_lerobot_dataset_imports_as_the_store_it_was_exported_from(tmp_path, monkeypatch):
    source = make_store(tmp_path / "source", images=True)
    dataset = export_lerobot(source, tmp_path / "ds", fps=20)
    config = LiberoImportConfig(image_size=16, flip="none")
    manifest = import_lerobot_libero(dataset, tmp_path / "store", SUITE, config)
    assert sorted(manifest["tasks"]) == sorted(SUITE[:2])
    assert manifest["tasks"][SUITE[0]]["instruction"] == "do drawer-open now"
    original, _, _ = read_store(source)
    imported, names, _ = read_store(tmp_path / "store", SUITE[:2])
    for key in (STATE_KEY, ACTION_KEY, IMAGE_KEY, WRIST_IMAGE_KEY, EPISODE_KEY):
        assert torch.equal(imported[key], original[key].to(imported[key].dtype)), key

    def no_decoding(root, task_indices=None):
        raise AssertionError("the dataset was decoded again")

    monkeypatch.setattr(lerobot_format, "read_lerobot", no_decoding)
    import_lerobot_libero(dataset, tmp_path / "store", SUITE, config)  # all done: no decode


def test_an_interrupted_import_keeps_its_tasks_and_reads_only_the_rest(tmp_path, monkeypatch):
    dataset = export_lerobot(make_store(tmp_path / "source", images=True), tmp_path / "ds", fps=20)
    config = LiberoImportConfig(image_size=16, flip="none")
    real, reads = lerobot_format.read_lerobot, []

    def killed_on_task_1(root, task_indices=None):
        reads.append(task_indices)
        if task_indices == [1]:
            raise KeyboardInterrupt  # the import is stopped while reading the second task
        return real(root, task_indices)

    monkeypatch.setattr(lerobot_format, "read_lerobot", killed_on_task_1)
    with pytest.raises(KeyboardInterrupt):
        import_lerobot_libero(dataset, tmp_path / "store", SUITE, config)
    assert reads == [[0], [1]]  # one task at a time, never the whole dataset
    assert read_store(tmp_path / "store")[1] == SUITE[:1]  # the first task is kept
    monkeypatch.setattr(lerobot_format, "read_lerobot", real)
    reads.clear()
    monkeypatch.setattr(
        lerobot_format,
        "read_lerobot",
        lambda root, task_indices=None: reads.append(task_indices) or real(root, task_indices),
    )
    manifest = import_lerobot_libero(dataset, tmp_path / "store", SUITE, config)
    assert reads == [[1]] and sorted(manifest["tasks"]) == sorted(SUITE[:2])


def test_bad_actions_in_a_dataset_are_refused_with_the_task_named(tmp_path):
    source = make_store(tmp_path / "source", images=True)  # actions in [-1, 1]
    dataset = export_lerobot(source, tmp_path / "ds", fps=20)
    with pytest.raises(LiberoDataError, match=r"task 0 .*action"):
        import_lerobot_libero(
            dataset, tmp_path / "store", SUITE, LiberoImportConfig(16, flip="none"),
            action_bound=0.01,
        )  # fmt: skip


def test_the_recipe_checks_the_dataset_flag_before_any_work(tmp_path):
    import importlib.util
    from pathlib import Path

    from disc_modules.experiments.cli import parse_dataclass
    from disc_modules.guards import UsageError

    path = Path(__file__).resolve().parents[1] / "recipes" / "bc_libero.py"
    spec = importlib.util.spec_from_file_location("_bc_libero_dataset", path)
    recipe = importlib.util.module_from_spec(spec)
    import sys

    sys.modules[spec.name] = recipe
    spec.loader.exec_module(recipe)
    common = ["--out-dir", str(tmp_path / "run"), "--results", str(tmp_path / "r.json")]
    args = parse_dataclass(recipe.Args, ["--dataset", str(tmp_path), *common])
    with pytest.raises(UsageError, match="no meta/info.json: it is not a LeRobot"):
        recipe.check_args(args)
    both = parse_dataclass(recipe.Args, ["--dataset", "x", "--hdf5-dir", "y", *common])
    with pytest.raises(UsageError, match="not both"):
        recipe.check_args(both)
    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "info.json").write_text("{}")
    ok = parse_dataclass(recipe.Args, ["--dataset", str(tmp_path / "ds"), *common])
    recipe.check_args(ok)
    assert ok.flip == "none"  # auto: LeRobot's LIBERO images are upright
    other = ["--out-dir", str(tmp_path / "run2"), "--results", str(tmp_path / "r2.json")]
    hdf5 = parse_dataclass(recipe.Args, ["--hdf5-dir", str(tmp_path), *other])
    recipe.check_args(hdf5)
    assert hdf5.flip == "rotate180"
