"""MetaWorldBatchEnv: one TorchRL env over many Meta-World envs, equal to their SerialEnv."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from disc_modules.experiments.envs.metaworld import MetaWorldConfig, config_seed, metaworld_tasks
from disc_modules.experiments.envs.metaworld_batch import MetaWorldBatchEnv
from disc_modules.experiments.envs.torchrl_metaworld import (
    MetaWorldEnvFactory,
    SeededMetaWorld,
    evaluation_env_fns,
)
from disc_modules.experiments.evaluate import (
    BuiltOnceSerialEnv,
    EvalConfig,
    evaluate_tasks,
    make_task_env,
)
from disc_modules.keys import ACTION_KEY, INSTRUCTION_KEY, STATE_KEY
from tests.test_eval import ExpertChunkPolicy

pytestmark = pytest.mark.metaworld


def assert_same_rollouts(a, b):
    """Every key of two rollouts: equal values, dtypes and shapes (strings included)."""
    assert a.batch_size == b.batch_size
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        if isinstance(x, torch.Tensor):
            assert x.dtype == y.dtype and x.shape == y.shape, key
            assert torch.equal(x, y), key
        else:
            assert x.tolist() == y.tolist(), key


def test_batch_env_steps_each_episode_as_a_serial_env_of_the_same_factories():
    """The scripted expert finishes the envs at different steps (partial steps); a
    second episode moves each env to its next configuration and paraphrase."""
    tasks = ["drawer-open", "button-press", "reach"]
    fns = evaluation_env_fns(tasks, 2, envs_per_task=2, instructions="heldout")
    serial, batch = make_task_env(fns, batched=False), make_task_env(fns)
    assert isinstance(serial, BuiltOnceSerialEnv) and isinstance(batch, MetaWorldBatchEnv)
    check_env_specs(batch)  # consumes a reset of every env on each side
    serial.reset()
    policy = ExpertChunkPolicy([t for t in tasks for _ in range(2)])
    lengths = set()
    for _ in range(2):
        a = serial.rollout(200, policy, break_when_all_done=True)
        b = batch.rollout(200, policy, break_when_all_done=True)
        assert_same_rollouts(a, b)
        done = b.get(("next", "done")).squeeze(-1)
        assert done.any(-1).all()  # every env finished within the limit
        lengths |= set(done.int().argmax(-1).tolist())
    assert len(lengths) > 1  # so some envs waited while others were stepped
    serial.close()
    batch.close()
    assert batch.is_closed


def test_batch_env_reports_the_shared_scene_placements_and_resets_only_the_masked_envs():
    tasks = metaworld_tasks("shared_scene")[:2]
    fns = [MetaWorldEnvFactory(t, (config_seed(t, 0, "eval"), config_seed(t, 1, "eval")))
           for t in tasks]  # fmt: skip
    serial, batch = make_task_env(fns, batched=False), make_task_env(fns)
    assert isinstance(batch, MetaWorldBatchEnv)
    torch.manual_seed(0)
    actions = torch.rand(30, 2, 4) * 2 - 1
    mask = torch.tensor([[False], [True]])  # a partial reset: env 1 only

    def roll(env):
        td = env.reset()
        for step in actions:
            td = env.step(td.set(ACTION_KEY, step))["next"].clone()
        return td

    def roll_on(env, td, action):
        return env.step(env.reset(td.clone().set("_reset", mask)).set(ACTION_KEY, action))["next"]

    a, b = roll(serial), roll(batch)
    assert_same_rollouts(a, b)
    assert {"achieved", "lifted"} <= set(b.keys())
    again = batch.reset(b.clone().set("_reset", mask))
    assert_same_rollouts(serial.reset(a.clone().set("_reset", mask)), again)
    assert bool(again["is_init"][1]) and not torch.equal(again[STATE_KEY][1], b[STATE_KEY][1])
    b = batch.step(again.set(ACTION_KEY, actions[0]))["next"]  # env 0 goes on from step 30
    assert torch.equal(b[STATE_KEY][0], roll_on(serial, a, actions[0])[STATE_KEY][0])
    serial.close()
    batch.close()


@pytest.mark.parametrize("workers", [1, 2])  # 2: a ParallelEnv of batch envs, one padding
def test_evaluation_outcomes_do_not_depend_on_batching(workers):
    tasks = ["drawer-open", "button-press", "door-lock"]
    fns = evaluation_env_fns(tasks, 2)
    policy = ExpertChunkPolicy(tasks + tasks[-1:])  # the padding env runs the last task
    cfg = EvalConfig(episodes_per_task=2, max_steps=150, chunk_mode="first", num_workers=workers)
    runs = []
    for batched in (False, True):
        env = make_task_env(fns, workers, batched=batched)
        out = evaluate_tasks(policy, fns, tasks, cfg, progress=False, env=env)
        env.close()
        runs.append({t: (r["outcomes"], r["mean_length"]) for t, r in out["per_task"].items()})
    assert runs[0] == runs[1]
    assert any(o == [1, 1] for o, _ in runs[0].values())


def test_factories_the_batch_env_cannot_hold_get_a_serial_env():
    seeds = (config_seed("reach", 0, "eval"),)
    pixels = MetaWorldConfig(obs_mode="pixels", image_size=32)
    mixed = [MetaWorldEnvFactory("reach", seeds), MetaWorldEnvFactory(
        metaworld_tasks("shared_scene")[0], seeds)]  # fmt: skip
    for fns in (
        [MetaWorldEnvFactory("reach", seeds, pixels)],  # pixel observations
        mixed,  # two suites (state sizes 39 and 59)
        [MetaWorldEnvFactory("reach", seeds), lambda: MetaWorldEnvFactory("reach", seeds)()],
    ):
        env = make_task_env(fns)
        assert isinstance(env, BuiltOnceSerialEnv)
        env.close(raise_if_closed=False)
    gym_envs = [SeededMetaWorld("reach", list(seeds), MetaWorldConfig())]
    with pytest.raises(ValueError, match="a non-empty instruction list per env"):
        MetaWorldBatchEnv(gym_envs, [])
    with pytest.raises(ValueError, match="holds state-observation MetaWorldEnvFactory envs"):
        MetaWorldEnvFactory.batched_env(mixed)
    with pytest.raises(ValueError, match="steps envs of one suite"):
        MetaWorldBatchEnv(
            gym_envs + [SeededMetaWorld(mixed[1].task, list(seeds), MetaWorldConfig())],
            [["a"], ["b"]],
        )
    env = MetaWorldBatchEnv(gym_envs, [["reach the goal", "touch the goal"]])
    assert env.reset()[INSTRUCTION_KEY].tolist() == ["reach the goal"]
    assert env.reset()[INSTRUCTION_KEY].tolist() == ["touch the goal"]
    env.close()
