"""Demo collection through TorchRL rollouts: the same demos as a plain gym loop, done flags.

The reference below is the gym loop that collected every store before collection
went through ``env.rollout``; the TorchRL path must give the same transitions,
bit for bit, for the same seeds.
"""

import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from disc_modules.experiments.data.metaworld_demos import collect_task, load_demos
from disc_modules.experiments.data.storage import (
    add_done_flags,
    open_store,
    read_store,
    record_task,
    write_task,
)
from disc_modules.experiments.envs.expert_actor import ScriptedExpertActor
from disc_modules.experiments.envs.metaworld import (
    MetaWorldConfig,
    config_seed,
    expert_policy,
    make_gym_env,
    render_image,
)
from disc_modules.keys import (
    ACTION_KEY,
    DONE_KEYS,
    EPISODE_KEY,
    EXPERT_STATE_KEY,
    IMAGE_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
)

pytestmark = pytest.mark.metaworld


def gym_loop_demos(task: str, num_demos: int, config: MetaWorldConfig):
    """The plain gym loop of earlier versions: states, actions, images of the kept demos."""
    env = make_gym_env(task, config)
    expert = expert_policy(task)
    states, actions, images, attempt, kept = [], [], [], 0, 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while kept < num_demos:
            env.seed(config_seed(task, attempt, "demo"))
            attempt += 1
            state, _ = env.reset()
            ep_states, ep_actions, ep_images = [], [], []
            for _ in range(config.max_steps):
                action = np.clip(expert.get_action(state), -1.0, 1.0).astype(np.float32)
                ep_states.append(state.astype(np.float32))
                ep_actions.append(action)
                if config.obs_mode == "pixels":
                    ep_images.append(render_image(env))
                state, _, _, _, info = env.step(action)
                if info["success"]:
                    states += ep_states
                    actions += ep_actions
                    images += ep_images
                    kept += 1
                    break
    env.close()
    out = {STATE_KEY: np.stack(states), ACTION_KEY: np.stack(actions)}
    if images:
        out[IMAGE_KEY] = np.stack(images)
    return out, attempt


@pytest.mark.parametrize(
    "task, config",
    [
        ("reach", MetaWorldConfig()),
        ("peg-insert-side", MetaWorldConfig()),  # the library's replacement expert
        ("blue-block-in-white-bowl", MetaWorldConfig(max_steps=300)),  # shared scene
        pytest.param(
            "drawer-open", MetaWorldConfig(obs_mode="pixels", image_size=32), marks=pytest.mark.slow
        ),
    ],
)
def test_rollout_demos_equal_the_gym_loop(task, config):
    td, info = collect_task(task, 3, num_demos=2, max_attempts=50, env_config=config)
    reference, attempts = gym_loop_demos(task, 2, config)
    assert info["attempts"] == attempts
    for key, value in reference.items():
        assert torch.equal(td[key], torch.from_numpy(value)), key
    assert (td[TASK_ID_KEY] == 3).all()
    assert td[EPISODE_KEY].unique().tolist() == [0, 1]
    assert EXPERT_STATE_KEY not in td.keys()  # used by the expert only, never stored


def test_rollout_demos_carry_torchrl_done_flags():
    td, info = collect_task("reach", 0, num_demos=3, max_attempts=20, env_config=MetaWorldConfig())
    done, terminated, truncated = (td[k].squeeze(-1) for k in DONE_KEYS)
    last_step = torch.ones_like(done)
    last_step[:-1] = td[EPISODE_KEY][1:] != td[EPISODE_KEY][:-1]
    assert torch.equal(done, last_step) and torch.equal(terminated, last_step)
    assert not truncated.any()
    assert (td[STEP_KEY][last_step] + 1).sum() == info["transitions"] == td.shape[0]


def test_post_success_steps_extend_each_demo_past_its_first_success():
    plain, plain_info = collect_task("reach", 0, 2, 20, MetaWorldConfig())
    held, held_info = collect_task("reach", 0, 2, 20, MetaWorldConfig(), post_success_steps=5)
    assert held_info["demo_seeds"] == plain_info["demo_seeds"]
    assert held.shape[0] == plain.shape[0] + 2 * 5  # 5 more steps per demo
    for episode in (0, 1):
        a = plain[plain[EPISODE_KEY] == episode]
        b = held[held[EPISODE_KEY] == episode]
        assert torch.equal(b[STATE_KEY][: a.shape[0]], a[STATE_KEY])  # the same demo up to success
        terminated = b[DONE_KEYS[1]].squeeze(-1)
        assert terminated.tolist() == [False] * (b.shape[0] - 1) + [True]
    # a success too close to the step limit ends the demo at the limit, still kept
    limit = int(plain[STEP_KEY].max()) + 3
    short, info = collect_task(
        "reach", 0, 2, 20, MetaWorldConfig(max_steps=limit), post_success_steps=50
    )
    assert int(short[STEP_KEY].max()) == limit - 1 and not short[DONE_KEYS[2]].any()
    assert len(info["demo_seeds"]) == 2


def test_failed_attempts_are_dropped_and_their_seeds_recorded():
    # at a 45-step limit some reach attempts time out: they are dropped, the next seed tried
    config = MetaWorldConfig(max_steps=45)
    td, info = collect_task("reach", 0, num_demos=3, max_attempts=30, env_config=config)
    seeds = [config_seed("reach", a, "demo") for a in range(info["attempts"])]
    assert info["failed_seeds"] and sorted(info["demo_seeds"] + info["failed_seeds"]) == seeds
    assert len(info["demo_seeds"]) == 3 and info["demo_seeds"][-1] == seeds[-1]
    assert td[EPISODE_KEY].unique().numel() == 3 and int(td[STEP_KEY].max()) < 45
    reference, attempts = gym_loop_demos("reach", 3, config)  # the same seeds kept
    assert attempts == info["attempts"] and torch.equal(
        td[ACTION_KEY], torch.from_numpy(reference[ACTION_KEY])
    )
    # 5 steps are too few for the expert to reach: every attempt fails, none is kept
    with pytest.raises(RuntimeError, match="0/1 expert demos succeeded in 3 attempts"):
        collect_task("reach", 0, 1, 3, MetaWorldConfig(max_steps=5))


def _old_task(n_episodes: int, length: int) -> TensorDict:
    """A task as stores written before the done flags hold it."""
    n = n_episodes * length
    return TensorDict(
        {
            STATE_KEY: torch.randn(n, 39),
            ACTION_KEY: torch.rand(n, 4) * 2 - 1,
            EPISODE_KEY: torch.arange(n_episodes).repeat_interleave(length),
            STEP_KEY: torch.arange(length).repeat(n_episodes),
            TASK_ID_KEY: torch.zeros(n, dtype=torch.long),
        },
        [n],
    )


def test_tasks_of_older_stores_read_with_the_flags_a_rollout_records(tmp_path):
    manifest = open_store(tmp_path, {"demos_per_task": 2})
    write_task(tmp_path, "reach", _old_task(2, 4))  # no done flags
    record_task(tmp_path, manifest, "reach", {})
    new, _ = collect_task("drawer-open", 1, 2, 20, MetaWorldConfig())
    write_task(tmp_path, "drawer-open", new)
    record_task(tmp_path, manifest, "drawer-open", {})
    data, tasks, _ = read_store(tmp_path)  # one layout for old and new tasks
    old = data[data[TASK_ID_KEY] == 0]
    assert old[DONE_KEYS[0]].squeeze(-1).tolist() == [False, False, False, True] * 2
    assert not old[DONE_KEYS[2]].any()
    memmapped = load_demos(tmp_path, memmap_dir=tmp_path / "buffer").data
    for key in DONE_KEYS:
        assert torch.equal(memmapped[key], data[key])


def test_half_flagged_task_is_refused():
    td = _old_task(1, 3)
    td.set(DONE_KEYS[0], torch.zeros(3, 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="only some of"):
        add_done_flags(td)


def test_expert_actor_acts_on_batches_like_the_expert():
    expert = expert_policy("reach")
    env = make_gym_env("reach")
    states = []
    for attempt in range(3):
        env.seed(config_seed("reach", attempt, "demo"))
        states.append(env.reset()[0])
    batch = TensorDict({EXPERT_STATE_KEY: torch.from_numpy(np.stack(states))}, [3])
    actions = ScriptedExpertActor("reach")(batch)[ACTION_KEY]
    assert actions.shape == (3, 4) and actions.dtype == torch.float32
    for state, action in zip(states, actions):
        expected = np.clip(expert.get_action(state), -1, 1).astype(np.float32)
        assert torch.equal(action, torch.from_numpy(expected))
