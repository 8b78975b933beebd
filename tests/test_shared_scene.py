"""The shared-scene benchmark: env, layouts, success detection, expert, confusion, recipe."""

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from tensordict.nn import TensorDictModuleBase  # noqa: E402

from disc_modules.experiments.envs.shared_scene import (  # noqa: E402
    BLOCKS,
    BOWLS,
    INSIDE_HALF_WIDTH,
    SHARED_SCENE_TASKS,
    STATE_DIM,
    STATE_LAYOUT,
    SharedSceneEnv,
    SharedSceneExpert,
    _min_pair_distance,
    sample_layout,
    shared_scene_task,
    task_pair,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env():
    env = SharedSceneEnv("green-block-in-purple-bowl")
    yield env
    env.close()


def _reset(env, seed):
    env.seed(seed)
    obs, _ = env.reset()
    return obs


def _run_expert(task, seed, max_steps=300):
    env = SharedSceneEnv(task)
    expert = SharedSceneExpert(task)
    obs = _reset(env, seed)
    info = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(max_steps):
            obs, _, _, _, info = env.step(expert.get_action(obs))
            if info["success"]:
                break
    env.close()
    return info


def test_task_names_and_bad_names():
    assert len(SHARED_SCENE_TASKS) == 9 == len(set(SHARED_SCENE_TASKS))
    assert shared_scene_task("blue", "white") == "blue-block-in-white-bowl"
    assert task_pair("blue-block-in-white-bowl") == (2, 2)
    with pytest.raises(ValueError, match="red, green, blue"):
        shared_scene_task("orange", "white")
    with pytest.raises(ValueError, match="yellow, purple, white"):
        shared_scene_task("red", "pink")
    with pytest.raises(ValueError, match="red-block-in-yellow-bowl"):
        SharedSceneEnv("red-block-in-pink-bowl")


def test_recipe_task_checks_know_the_shared_scene():
    from disc_modules.experiments.envs.metaworld import (
        check_tasks,
        config_seed,
        metaworld_tasks,
        task_category,
        task_instruction,
    )

    check_tasks(metaworld_tasks("shared_scene"))
    with pytest.raises(ValueError, match="green-block-in-white-bowl"):
        check_tasks(["green-block-in-pink-bowl"])
    assert task_instruction("red-block-in-white-bowl") == "put the red block in the white bowl"
    assert task_category("green-block-in-yellow-bowl") == "green block"
    # one initial-state distribution: every task's k-th configuration is the same seed
    seeds = {config_seed(t, 7, "eval") for t in SHARED_SCENE_TASKS}
    assert len(seeds) == 1 and seeds != {config_seed(SHARED_SCENE_TASKS[0], 7, "demo")}


def test_layouts_never_overlap_and_are_deterministic():
    for seed in range(300):
        blocks, bowls = sample_layout(np.random.default_rng(seed))
        assert _min_pair_distance(bowls, bowls) >= 0.14
        assert _min_pair_distance(blocks, blocks) >= 0.07
        assert _min_pair_distance(bowls, blocks, same=False) >= 0.09
    a = sample_layout(np.random.default_rng(5))
    b = sample_layout(np.random.default_rng(5))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_reset_is_deterministic_per_seed_and_shared_by_tasks(env):
    obs = _reset(env, 11)
    assert obs.shape == (STATE_DIM,)
    assert np.array_equal(obs, _reset(env, 11))
    assert not np.allclose(obs[STATE_LAYOUT["blocks"]], _reset(env, 12)[STATE_LAYOUT["blocks"]])
    other = SharedSceneEnv("red-block-in-yellow-bowl")
    try:  # the task changes what counts as success, not the scene
        assert np.allclose(obs, _reset(other, 11))
    finally:
        other.close()
    # previous frame equals the current one at reset; no goal entry anywhere
    assert np.array_equal(obs[:25], obs[STATE_LAYOUT["previous"]])


def _put(env, block, xyz):
    qpos = env.data.joint(f"obj{block}joint").qpos
    qpos[:] = [*xyz, 1.0, 0.0, 0.0, 0.0]
    env.data.joint(f"obj{block}joint").qvel[:] = 0.0


def test_success_only_for_the_instructed_block_in_the_instructed_bowl(env):
    import mujoco

    obs = _reset(env, 3)
    bowls = obs[STATE_LAYOUT["bowls"]].reshape(3, 3)
    # green block (1) into the yellow bowl (0): placed, but the task wants the purple bowl
    _put(env, 1, [bowls[0, 0], bowls[0, 1], 0.03])
    for _ in range(20):
        obs, _, _, _, info = env.step(np.array([0, 0, 0, -1], np.float32))
    assert env.placed()[1, 0] and not info["success"]
    assert info["achieved"] == 3 * 1 + 0
    # now into the purple bowl (1): success, and "achieved" keeps the first pair
    _put(env, 1, [bowls[1, 0], bowls[1, 1], 0.03])
    mujoco.mj_forward(env.model, env.data)
    for _ in range(20):
        obs, _, _, _, info = env.step(np.array([0, 0, 0, -1], np.float32))
    assert info["success"] and info["achieved"] == 3
    # held high above the bowl, or beside it, is not "in" it
    _reset(env, 3)
    _put(env, 1, [bowls[1, 0], bowls[1, 1], 0.2])
    mujoco.mj_forward(env.model, env.data)
    assert not env.placed()[1, 1]
    _put(env, 1, [bowls[1, 0] + INSIDE_HALF_WIDTH + 0.03, bowls[1, 1], 0.02])
    mujoco.mj_forward(env.model, env.data)
    assert not env.placed()[1, 1]


@pytest.mark.parametrize("task", SHARED_SCENE_TASKS)
def test_expert_succeeds(task):
    for seed in (100, 101):
        info = _run_expert(task, seed)
        assert info["success"], (task, seed)
        assert info["achieved"] == SHARED_SCENE_TASKS.index(task)


def test_torchrl_env_keys_and_pixels():
    from disc_modules.experiments.envs.metaworld import MetaWorldConfig
    from disc_modules.experiments.envs.torchrl_metaworld import make_torchrl_env
    from disc_modules.keys import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY

    env = make_torchrl_env(
        "blue-block-in-yellow-bowl", [1, 2], MetaWorldConfig(obs_mode="pixels", image_size=32)
    )
    try:
        td = env.reset()
        assert td[STATE_KEY].shape == (STATE_DIM,)
        assert td[IMAGE_KEY].shape == (32, 32, 3) and td[IMAGE_KEY].float().std() > 1
        assert td[INSTRUCTION_KEY] == "put the blue block in the yellow bowl"
        assert td["achieved"].item() == -1 and td["lifted"].item() == -1
        td = env.rand_step(td)
        assert td["next", "achieved"].dtype == torch.int64
    finally:
        env.close()


class _ExpertByInstruction(TensorDictModuleBase):
    """A fake policy: the expert of the task its instruction (or a fixed task) names."""

    def __init__(self, fixed_task=None):
        super().__init__()
        from disc_modules.experiments.envs.metaworld import task_instruction
        from disc_modules.keys import ACTION_KEY, INSTRUCTION_KEY, STATE_KEY

        self.fixed = fixed_task
        self.by_text = {task_instruction(t): SharedSceneExpert(t) for t in SHARED_SCENE_TASKS}
        self.in_keys, self.out_keys = [STATE_KEY, INSTRUCTION_KEY], [ACTION_KEY]
        self.keys = (STATE_KEY, INSTRUCTION_KEY, ACTION_KEY)

    def forward(self, td):
        from disc_modules.policy import read_instructions

        state_key, text_key, action_key = self.keys
        states = td.get(state_key).reshape(-1, STATE_DIM).numpy()
        texts = read_instructions(td, text_key, len(states))
        experts = [SharedSceneExpert(self.fixed) if self.fixed else self.by_text[t] for t in texts]
        actions = np.stack([e.get_action(s) for e, s in zip(experts, states)])
        td.set(action_key, torch.from_numpy(actions).reshape(*td.batch_size, 4))
        return td


def test_confusion_diagonal_for_a_follower_and_stripes_for_a_scene_reader(tmp_path):
    from disc_modules.experiments.confusion import confusion_markdown, instruction_confusion
    from disc_modules.experiments.envs.metaworld import MetaWorldConfig

    def run(policy):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return instruction_confusion(
                policy, 1, MetaWorldConfig(max_steps=200), chunk_mode="first", progress=False
            )

    torch.set_num_threads(1)
    follower = run(_ExpertByInstruction())
    assert torch.get_num_threads() == 1  # closing its SerialEnv of 9 had made it 2
    assert follower["diagonal"] == 1.0
    assert follower["lifted_instructed"] == 1.0 and follower["lifted_other"] == 0.0
    assert np.array_equal(np.asarray(follower["counts"])[:, :9], np.eye(9, dtype=int))
    reader = run(_ExpertByInstruction(fixed_task="blue-block-in-white-bowl"))
    counts = np.asarray(reader["counts"])
    assert counts[:, 8].sum() == 9 and reader["diagonal"] == pytest.approx(1 / 9)  # one stripe
    # it always goes for the blue block: instructed for 3 of the 9 instructions
    assert np.asarray(reader["lifted_counts"])[:, 2].sum() == 9
    assert reader["lifted_instructed"] == pytest.approx(3 / 9)
    assert "picked up first" in confusion_markdown(reader)
    assert "| blue-block-in-white-bowl |" in confusion_markdown(reader)
    assert len(reader["labels"]) == len(BLOCKS) * len(BOWLS) + 1
    # pooled over runs (seeds): counts add, the diagonal is redone
    from disc_modules.experiments.confusion import mean_confusion, plot_confusions

    pooled = mean_confusion([follower, reader])
    assert np.asarray(pooled["counts"]).sum() == 18
    assert pooled["diagonal"] == pytest.approx((9 + 1) / 18)
    assert pooled["lifted_instructed"] == pytest.approx((9 + 3) / 18)
    plot_confusions({"follower": follower, "pooled": pooled}, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 0


def test_the_camera_flag_picks_the_camera():
    """gymnasium resolves a camera name only at construction: make_gym_env sets the id."""
    from disc_modules.experiments.envs.metaworld import MetaWorldConfig, make_gym_env, render_image

    frames = []
    for task in ("reach", "red-block-in-yellow-bowl"):
        for camera in ("corner", "corner3"):
            env = make_gym_env(
                task, MetaWorldConfig(obs_mode="pixels", camera=camera, image_size=32)
            )
            env.seed(1)
            env.reset()
            frames.append(render_image(env).astype(float))
            env.close()
    assert np.abs(frames[0] - frames[1]).mean() > 5 and np.abs(frames[2] - frames[3]).mean() > 5
    with pytest.raises(ValueError, match="corner2"):
        make_gym_env("reach", MetaWorldConfig(obs_mode="pixels", camera="front"))


def _run_recipe(tmp_path, *flags: str) -> dict:
    """Run bc_shared_scene.py with tiny budgets in a subprocess; its results record."""
    import json

    results = tmp_path / "results.json"
    cmd = [
        sys.executable, str(REPO / "recipes" / "bc_shared_scene.py"), *flags,
        "--steps", "4", "--warmup-steps", "1", "--eval-episodes", "1", "--max-steps", "150",
        "--data-dir", str(tmp_path / "demos"), "--out-dir", str(tmp_path / "run"),
        "--results", str(results), "--threads", "1", "--no-progress", "--logger", "none",
        "--device", "cpu",
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(results.read_text())


def test_recipe_smoke(tmp_path):
    """Collect -> train -> evaluate -> confusion on 2 tasks with tiny budgets, in a subprocess."""
    tasks = ["red-block-in-yellow-bowl", "green-block-in-white-bowl"]
    record = _run_recipe(
        tmp_path, "--tasks", *tasks, "--demos", "2", "--batch-size", "16",
        "--tasks-per-batch", "2", "--confusion-episodes", "1",
    )  # fmt: skip
    assert record["benchmark"].startswith("Shared scene")
    assert record["preset"] == "cpu"  # `auto` on a CPU: cpu_g4 scored below cpu here
    assert set(record["per_task"]) == set(tasks)
    assert len(record["confusion"]["counts"]) == 9
    assert (tmp_path / "results_confusion.png").stat().st_size > 0
    assert "Language swap" in (tmp_path / "results.md").read_text()
    # mixing the two families is refused before any work
    bad = subprocess.run(
        [sys.executable, str(REPO / "recipes" / "bc_shared_scene.py"),
         "--tasks", "reach", "red-block-in-yellow-bowl", "--out-dir", str(tmp_path / "x")],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )  # fmt: skip
    assert bad.returncode != 0 and "mixes tasks of several suites" in bad.stderr


def test_recipe_pixels_smoke(tmp_path):
    """--obs pixels at 32 px: images are collected, the ResNet policy trains and is evaluated."""
    record = _run_recipe(
        tmp_path, "--tasks", "blue-block-in-purple-bowl", "--obs", "pixels", "--image-size",
        "32", "--demos", "1", "--batch-size", "8", "--tasks-per-batch", "1",
        "--confusion-episodes", "0",
    )  # fmt: skip
    assert record["observation"] == "pixels" and record["args"]["image_size"] == 32
    assert record["per_task"]["blue-block-in-purple-bowl"]["mean_length"] <= 150
    assert "confusion" not in record


def test_registered_with_gymnasium_and_seeded_by_reset():
    import gymnasium as gym

    from disc_modules.experiments.envs.shared_scene import GYM_ID

    env = gym.make(GYM_ID, task="green-block-in-white-bowl")
    try:
        obs, _ = env.reset(seed=3)
        assert obs.shape == (STATE_DIM,) and env.spec.max_episode_steps == 500
        again, _ = env.reset(seed=3)
        assert np.array_equal(obs, again)
        raw = SharedSceneEnv("green-block-in-white-bowl")
        assert np.array_equal(obs, _reset(raw, 3))  # reset(seed=s) == seed(s) + reset()
        raw.close()
        _, _, _, _, info = env.step(env.action_space.sample())
        assert info["achieved"] == -1 and info["success"] == 0.0
    finally:
        env.close()
