import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

import disc_modules.experiments.data.metaworld_demos as demos_mod
from disc_modules.experiments.data.chunks import add_action_chunks
from disc_modules.experiments.data.metaworld_demos import DemoConfig, collect_demos, load_demos
from disc_modules.experiments.data.sampler import TaskGroupedSampler
from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    EPISODE_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
)

pytestmark = pytest.mark.metaworld


def test_action_chunks_respect_episode_ends():
    actions = torch.arange(10, dtype=torch.float32).unsqueeze(-1)  # (10, 1)
    episode = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1, 1, 1])
    td = add_action_chunks(TensorDict({ACTION_KEY: actions, EPISODE_KEY: episode}, [10]), horizon=3)
    chunk, pad = td[ACTION_CHUNK_KEY][..., 0], td[ACTION_IS_PAD_KEY]
    assert chunk[0].tolist() == [0, 1, 2] and not pad[0].any()
    assert chunk[2].tolist() == [2, 3, 3] and pad[2].tolist() == [False, False, True]
    assert chunk[3].tolist() == [3, 3, 3] and pad[3].tolist() == [False, True, True]
    assert chunk[9].tolist() == [9, 9, 9] and pad[9].tolist() == [False, True, True]
    with pytest.raises(ValueError, match="contiguous"):
        add_action_chunks(
            TensorDict({ACTION_KEY: actions[:3], EPISODE_KEY: torch.tensor([0, 1, 0])}, [3])
        )


def test_task_grouped_sampler_groups_rows():
    task_ids = torch.tensor([0] * 5 + [1] * 7 + [2] * 3 + [3] * 9)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(24),
        sampler=TaskGroupedSampler(task_ids, tasks_per_batch=2),
        batch_size=8,
    )
    buffer.extend(TensorDict({TASK_ID_KEY: task_ids}, [24]))
    for _ in range(20):
        groups = buffer.sample()[TASK_ID_KEY].reshape(2, 4)
        assert (groups == groups[:, :1]).all() and groups[0, 0] != groups[1, 0]
    with pytest.raises(ValueError, match="multiple of tasks_per_batch"):
        buffer.sample(7)


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    collect_demos(
        root,
        DemoConfig(tasks=["reach", "drawer-open"], demos_per_task=2, workers=1),
        progress=False,
    )
    return root


def test_collect_and_read_back(demo_dir):
    demos = load_demos(demo_dir)
    data = demos.data
    assert demos.tasks == ["reach", "drawer-open"]
    assert data[STATE_KEY].shape[1:] == (39,) and data[STATE_KEY].dtype == torch.float32
    assert data[ACTION_KEY].shape[1:] == (4,)
    assert data[ACTION_KEY].abs().max() <= 1.0
    assert set(data[TASK_ID_KEY].tolist()) == {0, 1}
    assert data[EPISODE_KEY].unique().numel() == 4
    assert (data[STEP_KEY][data[STEP_KEY] > 0] > 0).all()
    manifest = json.loads((demo_dir / "manifest.json").read_text())
    assert len(manifest["tasks"]["reach"]["demo_seeds"]) == 2


def test_resume_keeps_finished_tasks_and_drops_partial(tmp_path, monkeypatch):
    root = tmp_path / "demos"
    collect_demos(root, DemoConfig(tasks=["reach"], demos_per_task=1, workers=1), progress=False)
    # a crash while writing drawer-open leaves a .partial directory and no manifest entry
    partial = root / "tasks" / ".drawer-open.partial"
    partial.mkdir()
    (partial / "junk").write_text("half written")
    with pytest.raises(FileNotFoundError, match="drawer-open"):
        load_demos(root, ["reach", "drawer-open"])
    collected = []
    original = demos_mod.collect_task
    monkeypatch.setattr(
        demos_mod, "collect_task", lambda task, *a: collected.append(task) or original(task, *a)
    )
    collect_demos(
        root,
        DemoConfig(tasks=["reach", "drawer-open"], demos_per_task=1, workers=1),
        progress=False,
    )
    assert collected == ["drawer-open"]
    assert not partial.exists()
    assert load_demos(root).tasks == ["reach", "drawer-open"]
    with pytest.raises(ValueError, match="written with"):
        collect_demos(
            root, DemoConfig(tasks=["reach"], demos_per_task=3, workers=1), progress=False
        )


def test_load_without_manifest_says_what_to_do(tmp_path):
    with pytest.raises(FileNotFoundError, match="collect or import demos first"):
        load_demos(tmp_path)


@pytest.mark.slow
def test_pixel_demos_have_upright_camera_images(tmp_path):
    from disc_modules.experiments.envs.metaworld import MetaWorldConfig
    from disc_modules.keys import IMAGE_KEY

    cfg = DemoConfig(
        tasks=["reach"],
        demos_per_task=1,
        workers=1,
        env=MetaWorldConfig(obs_mode="pixels", camera="corner2", image_size=32),
    )
    collect_demos(tmp_path, cfg, progress=False)
    data = load_demos(tmp_path).data
    images = data[IMAGE_KEY]
    assert images.shape == (data.batch_size[0], 32, 32, 3) and images.dtype == torch.uint8
    assert images.float().std() > 1  # a rendered scene


class _Payload:
    """Stands in for an object a hostile store would unpickle."""


def test_store_with_pickled_entry_is_refused(tmp_path):
    from tensordict import NonTensorData

    from disc_modules.experiments.data.storage import (
        open_store,
        read_store,
        record_task,
        write_task,
    )

    manifest = open_store(tmp_path, {"demos_per_task": 1})
    td = TensorDict(
        {STATE_KEY: torch.zeros(3, 39), EPISODE_KEY: torch.zeros(3, dtype=torch.long)}, [3]
    )
    td["payload"] = NonTensorData(_Payload(), batch_size=[3])
    write_task(tmp_path, "reach", td)
    record_task(tmp_path, manifest, "reach", {"instruction": "reach"})
    with pytest.raises(ValueError, match="pickled"):
        read_store(tmp_path)


def test_peg_insert_expert_is_versioned_and_store_recollects_it(tmp_path):
    from disc_modules.experiments.envs.metaworld import expert_policy, expert_version

    assert (
        expert_version("peg-insert-side") != "metaworld" and expert_version("reach") == "metaworld"
    )
    assert type(expert_policy("peg-insert-side")).__name__ == "PegInsertSideWithGraspHysteresis"
    root = tmp_path / "store"
    config = DemoConfig(tasks=["reach"], demos_per_task=1, workers=1)
    manifest = collect_demos(root, config, progress=False)
    assert manifest["tasks"]["reach"]["expert"] == "metaworld"
    manifest["tasks"]["reach"]["expert"] = "some-older-expert"  # as a store from another version
    (root / "manifest.json").write_text(json.dumps(manifest))
    again = collect_demos(root, config, progress=False)
    assert again["tasks"]["reach"]["expert"] == "metaworld"


@pytest.mark.slow
def test_peg_insert_expert_succeeds_on_demo_seeds():
    import numpy as np

    from disc_modules.experiments.envs.metaworld import config_seed, expert_policy, make_gym_env

    env, expert, wins = make_gym_env("peg-insert-side"), expert_policy("peg-insert-side"), 0
    for k in range(8):
        env.seed(config_seed("peg-insert-side", k, "demo"))
        obs, _ = env.reset()
        for _ in range(200):
            obs, _, _, _, info = env.step(np.clip(expert.get_action(obs), -1, 1))
            if info["success"]:
                wins += 1
                break
    assert wins == 8


def test_small_collections_skip_the_worker_pool(tmp_path, monkeypatch, demo_dir):
    """Under ``MIN_DEMOS_FOR_WORKERS`` demos no pool starts; at it the pool collects the
    same demos, in the same order even when the tasks finish in reverse (a thread pool
    stands in for the spawned one)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    started, finished = [], []
    second_done = threading.Event()

    class ReverseFinish(ThreadPoolExecutor):
        """Runs the first task's job only once the second one has finished."""

        def submit(self, fn, job):
            def run():
                if job[1] == config.tasks[0]:
                    assert second_done.wait(120)
                    out = fn(job)
                    finished.append(job[1])
                    return out
                try:
                    return fn(job)
                finally:
                    finished.append(job[1])
                    second_done.set()

            return super().submit(run)

    def thread_pool(workers, mp_context=None):
        started.append(workers)
        return ReverseFinish(workers)

    monkeypatch.setattr(demos_mod, "_make_pool", thread_pool)
    config = DemoConfig(tasks=["reach", "drawer-open"], demos_per_task=2, workers=2)
    collect_demos(tmp_path / "serial", config, progress=False)
    assert started == []  # 4 demos < MIN_DEMOS_FOR_WORKERS
    monkeypatch.setattr(demos_mod, "MIN_DEMOS_FOR_WORKERS", 4)
    collect_demos(tmp_path / "pooled", config, progress=False)
    assert started == [2]
    assert finished == ["drawer-open", "reach"]  # recorded in this order, listed as asked:
    assert list(load_demos(tmp_path / "pooled").manifest["tasks"]) == config.tasks
    serial, pooled, reference = (
        load_demos(root).data for root in (tmp_path / "serial", tmp_path / "pooled", demo_dir)
    )
    for data in (serial, pooled):
        assert torch.equal(data[STATE_KEY], reference[STATE_KEY])
        assert torch.equal(data[ACTION_KEY], reference[ACTION_KEY])


def test_collection_bar_writes_plain_lines_to_a_log_file(tmp_path, capsys):
    """Off a terminal the demo bar prints plain lines (here one, at the end), no tqdm updates."""
    collect_demos(tmp_path, DemoConfig(tasks=["reach"], demos_per_task=1, workers=1))
    err = capsys.readouterr().err
    assert "\r" not in err and "\x1b" not in err
    lines = [line for line in err.splitlines() if line.startswith("demos ")]
    assert len(lines) == 1 and lines[0].startswith("demos 1/1 (100%)")
    assert lines[0].endswith("task=reach, failed=0")
