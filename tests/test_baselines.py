import pytest
import torch

from disc_modules.envs.metaworld import config_seed
from disc_modules.envs.torchrl_metaworld import make_torchrl_env
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY
from disc_modules.policies import POLICIES, build_policy, count_trainable, match_width
from disc_modules.presets import metaworld_obs_config
from disc_modules.train.trainer import BCTrainer, TrainConfig, make_replay_buffer
from tests.test_train import toy_data

TINY_WIDTH = {"disc": 16, "hyperzero": 16, "hypogen": 8, "film": 32, "octo": 32, "dp": 8}


def tiny(name, text_encoder, horizon=2):
    torch.manual_seed(0)
    return build_policy(
        name, text_encoder, metaworld_obs_config(), 4, horizon, "cpu", TINY_WIDTH[name]
    )


@pytest.mark.parametrize("name", POLICIES)
def test_every_policy_learns_on_toy_data(name, text_encoder, tmp_path):
    policy = tiny(name, text_encoder)
    buffer = make_replay_buffer(toy_data(), 16, "grouped", 2)
    # the noise-prediction loss of DP is noisy (random diffusion steps): longer run, wider window
    steps, window = (200, 50) if name == "dp" else (40, 5)
    cfg = TrainConfig(
        steps=steps, batch_size=16, lr=3e-3, log_every=window, logger="none", progress=False
    )
    trainer = BCTrainer(policy, buffer, ["open the drawer", "push the puck"], cfg, tmp_path)
    first = float(torch.stack([trainer.train_step(trainer.sample()) for _ in range(window)]).mean())
    last = trainer.train()["loss"]
    assert last < first, (name, first, last)


@pytest.mark.metaworld
@pytest.mark.parametrize("name", POLICIES)
def test_every_policy_acts_through_a_torchrl_rollout(name, text_encoder):
    policy = tiny(name, text_encoder, horizon=8).eval()
    env = make_torchrl_env("reach", [config_seed("reach", 0, "eval")])
    with torch.no_grad():
        rollout = env.rollout(5, policy)
    assert rollout[ACTION_CHUNK_KEY].shape == (5, 8, 4)
    assert rollout[ACTION_KEY].shape == (5, 4)


def test_diffusion_sampling_is_deterministic_under_a_seed(text_encoder):
    from tensordict import TensorDict

    from disc_modules.keys import INSTRUCTION_KEY, STATE_KEY

    policy = tiny("dp", text_encoder).eval()
    policy.config.inference_steps = 5
    td = TensorDict({INSTRUCTION_KEY: ["push the puck"] * 2, STATE_KEY: torch.randn(2, 39)}, [2])
    with torch.no_grad():
        torch.manual_seed(7)
        a = policy(td.clone())[ACTION_CHUNK_KEY]
        torch.manual_seed(7)
        b = policy(td.clone())[ACTION_CHUNK_KEY]
        torch.manual_seed(8)
        c = policy(td.clone())[ACTION_CHUNK_KEY]
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("name", ["hyperzero", "film", "octo"])
def test_size_matching_within_ten_percent(name, text_encoder):
    def build(n, w=None):
        return build_policy(n, text_encoder, metaworld_obs_config(), 4, 8, "cpu", w)

    budget = count_trainable(build("disc"))
    width = match_width(name, budget, build, step=8)
    assert abs(count_trainable(build(name, width)) - budget) <= 0.1 * budget


@pytest.mark.parametrize("name", ["disc", "octo"])
def test_save_and_load_policy_round_trip(name, text_encoder, tmp_path):
    from tensordict import TensorDict

    from disc_modules.io import load_policy, save_policy
    from disc_modules.keys import INSTRUCTION_KEY, STATE_KEY

    policy = tiny(name, text_encoder, horizon=8).eval()
    build = {
        "policy": name,
        "preset": "cpu",
        "width": TINY_WIDTH[name],
        "hyper_overrides": {"d_model": 16} if name == "disc" else {},
        "action_dim": 4,
        "horizon": 8,
        "text_model": None,
    }
    path = save_policy(policy, tmp_path / "p.safetensors", build)
    again = load_policy(path, text_encoder).eval()
    td = TensorDict({INSTRUCTION_KEY: ["push the puck"], STATE_KEY: torch.randn(1, 39)}, [1])
    with torch.no_grad():
        torch.testing.assert_close(
            policy(td.clone())[ACTION_CHUNK_KEY], again(td.clone())[ACTION_CHUNK_KEY]
        )


def test_octo_drops_unused_padding_columns_without_changing_its_output(text_encoder):
    policy = tiny("octo", text_encoder).eval()
    tokens, mask = text_encoder.encode(["open the drawer", "press the red button on the wall"])
    assert not bool(mask.all())  # the encoder pads: there are columns to drop
    features = torch.randn(2, policy.obs_encoder.feature_dim)
    seen = {}
    layer = policy.transformer.layers[0]

    def record_length(module, args):  # returns None: the input is left as it is
        seen["len"] = args[0].shape[1]

    handle = layer.register_forward_pre_hook(record_length)
    with torch.no_grad():
        out = policy.predict(tokens, mask, features)
        handle.remove()
        # the same rows with 12 more padded columns, and in the other order
        wide = torch.cat([tokens, torch.randn(2, 12, tokens.shape[-1])], 1)
        wide_mask = torch.cat([mask, torch.zeros(2, 12, dtype=torch.bool)], 1)
        again = policy.predict(wide, wide_mask, features)
        single = policy.predict(tokens[:1], mask[:1], features[:1])
    used = int(mask.any(0).sum())
    assert seen["len"] == used + policy.config.obs_tokens + 1 < tokens.shape[1]
    torch.testing.assert_close(again, out, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(single, out[:1], rtol=1e-5, atol=1e-6)  # fewer columns still
    policy.config.drop_unused_tokens = False  # the earlier behaviour: every padded column
    handle = layer.register_forward_pre_hook(record_length)
    with torch.no_grad():
        padded = policy.predict(tokens, mask, features)
    handle.remove()
    assert seen["len"] == tokens.shape[1] + policy.config.obs_tokens + 1
    torch.testing.assert_close(padded, out, rtol=1e-5, atol=1e-6)
