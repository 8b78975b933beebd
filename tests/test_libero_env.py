"""LIBERO simulator tests (need the libero extra: pip install -e .[libero])."""

import pytest
import torch

pytest.importorskip("libero.libero", reason="needs the libero extra")
pytestmark = [pytest.mark.libero, pytest.mark.slow]

from disc_modules.experiments.envs.libero import (  # noqa: E402
    libero_task_names,
    make_libero_env,
    quat_to_axis_angle,
)
from disc_modules.keys import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY, WRIST_IMAGE_KEY  # noqa: E402


@pytest.fixture(scope="module")
def env():
    env = make_libero_env("libero_90", 0, image_size=64, max_steps=5)
    yield env
    env.close()


def test_one_libero90_task_resets_steps_and_renders(env):
    td = env.reset()
    assert td[IMAGE_KEY].shape == (3, 64, 64) and td[IMAGE_KEY].dtype == torch.uint8
    assert td[WRIST_IMAGE_KEY].shape == (3, 64, 64)
    assert td[IMAGE_KEY].float().std() > 0  # a rendered scene, not a blank frame
    assert td[STATE_KEY].shape == (8,)
    assert isinstance(td[INSTRUCTION_KEY], str) and td[INSTRUCTION_KEY]
    td["action"] = torch.zeros(7)
    out = env.step(td)["next"]
    assert not bool(out["success"].any())
    assert libero_task_names("libero_90")[0]


def test_random_policy_episode_through_the_harness():
    from tensordict.nn import TensorDictModuleBase

    from disc_modules.experiments.evaluate import EvalConfig, evaluate_tasks
    from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY

    class RandomChunks(TensorDictModuleBase):
        in_keys, out_keys = [STATE_KEY], [ACTION_CHUNK_KEY, ACTION_KEY]

        def forward(self, td):
            chunk = torch.rand(*td.batch_size, 8, 7) * 2 - 1
            td.set(ACTION_CHUNK_KEY, chunk)
            td.set(ACTION_KEY, chunk[..., 0, :])
            return td

    fns = [lambda: make_libero_env("libero_90", 0, image_size=32, max_steps=4)]
    result = evaluate_tasks(
        RandomChunks(), fns, ["t0"], EvalConfig(episodes_per_task=1, max_steps=4), progress=False
    )
    assert result["per_task"]["t0"]["episodes"] == 1 and result["per_task"]["t0"]["success"] == 0.0


def test_axis_angle_of_identity_and_half_turn():
    assert quat_to_axis_angle([0, 0, 0, 1]).tolist() == [0, 0, 0]
    assert abs(quat_to_axis_angle([1.0, 0, 0, 0])[0] - 3.14159265) < 1e-6


def test_recipe_smoke_runs_the_whole_path(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    out = tmp_path / "res.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(root / "recipes" / "bc_libero.py"),
            "--smoke",
            "--no-progress",
            "--results",
            str(out),
            "--out-dir",
            str(tmp_path / "run"),
            "--logger",
            "none",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
        env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(root)),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads(out.read_text())
    assert len(record["per_task"]) == 2 and record["episodes_per_task"] == 1
    assert set(record["per_category"]) <= {"easy", "medium", "long", "other"}
    import av

    (video,) = record["videos"]
    with av.open(video["path"]) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == video["steps"] + 1 and frames[0].shape == (32, 32, 3)
    # says what ran, and leaves no temporary data behind
    assert record["observation"] == "agentview + wrist 32px + proprio"
    (tmp,) = [
        line.split(" in ")[-1] for line in proc.stdout.splitlines() if "smoke: removed" in line
    ]
    assert not Path(tmp).exists()


def test_env_cost_benchmark_writes_every_field(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    out = tmp_path / "env.json"
    proc = subprocess.run(
        [sys.executable, str(root / "benchmarks" / "libero_env.py"), "--steps", "2", "--resets", "1",
         "--output", str(out)],
        capture_output=True, text=True, timeout=300, cwd=root,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["build_s"] > 0 and r["reset_median_s"] > 0 and r["step_median_ms"] > 0
    e = r["estimate"]
    assert e["total_hours_one_process"] == e["simulation_hours"] + e["policy_hours"] > 0
    assert {"command", "git_commit", "machine"} <= set(r) and out.with_suffix(".md").exists()
