import pytest
import torch

from disc_modules.experiments.envs.metaworld import config_seed
from disc_modules.experiments.envs.torchrl_metaworld import make_torchrl_env
from disc_modules.experiments.train.trainer import BCTrainer, TrainConfig, make_replay_buffer
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY
from disc_modules.policies import POLICIES, build_policy, count_trainable, match_width
from disc_modules.presets import metaworld_obs_config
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
    path = save_policy(policy, tmp_path / "p.safetensors", {"width": TINY_WIDTH[name]})
    again = load_policy(path, text_encoder).eval()
    td = TensorDict({INSTRUCTION_KEY: ["push the puck"], STATE_KEY: torch.randn(1, 39)}, [1])
    with torch.no_grad():
        torch.testing.assert_close(
            policy(td.clone())[ACTION_CHUNK_KEY], again(td.clone())[ACTION_CHUNK_KEY]
        )


@pytest.mark.parametrize("attention", ["full", "block_causal"])
def test_octo_drops_unused_padding_columns_without_changing_its_output(text_encoder, attention):
    policy = tiny("octo", text_encoder).eval()
    policy.config.attention = attention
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
    torch.testing.assert_close(again, out, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(single, out[:1], rtol=1e-5, atol=1e-6)  # fewer columns still
    if attention == "block_causal":  # its layers are applied by hand, not called as modules
        return
    used = int(mask.any(0).sum())
    assert seen["len"] == used + policy.config.obs_tokens + 1 < tokens.shape[1]
    policy.config.drop_unused_tokens = False  # the earlier behaviour: every padded column
    handle = layer.register_forward_pre_hook(record_length)
    with torch.no_grad():
        padded = policy.predict(tokens, mask, features)
    handle.remove()
    assert seen["len"] == tokens.shape[1] + policy.config.obs_tokens + 1
    torch.testing.assert_close(padded, out, rtol=1e-5, atol=1e-6)


def test_octo_block_causal_follows_octos_attention_rules_once_per_instruction(text_encoder):
    """The hand-applied layers equal nn.TransformerEncoder under an explicit block mask,
    and sharing the language stream across a batch's rows changes nothing."""
    from tensordict import TensorDict

    from disc_modules.keys import INSTRUCTION_KEY, STATE_KEY

    policy = tiny("octo", text_encoder).eval()
    assert policy.config.attention == "block_causal"  # the default
    texts = ["open the drawer", "press the red button on the wall", "open the drawer"]
    tokens, mask = text_encoder.encode(texts)
    tokens = tokens.masked_fill(~mask.unsqueeze(-1), 0.0)
    features = torch.randn(3, policy.obs_encoder.feature_dim)
    with torch.no_grad():
        out = policy.predict(tokens, mask, features)
        # reference: the whole sequence through the module, Octo's rules as a mask
        used = mask.any(0)
        t, m = tokens[:, used], mask[:, used]
        lang = policy.lang_proj(t) + policy.type_embed[0]
        x = torch.cat([lang, policy._rest_tokens(features)], 1)
        n_lang, n_all = t.shape[1], x.shape[1]
        blocked = torch.zeros(n_all, n_all, dtype=torch.bool)  # True: may not attend
        blocked[:n_lang, n_lang:] = True  # language sees language only
        blocked[:, -1] = True  # nobody sees the readout ...
        blocked[-1, -1] = False  # ... but the readout itself
        keep = torch.cat([m, m.new_ones(3, n_all - n_lang)], 1)
        ref = policy.transformer(x, mask=blocked, src_key_padding_mask=~keep)
        ref = policy.head(policy.norm(ref[:, -1])).unflatten(-1, (2, 4))
        torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
        td = TensorDict({INSTRUCTION_KEY: texts, STATE_KEY: torch.randn(3, 39)}, [3])
        batched = policy(td.clone())[ACTION_CHUNK_KEY]  # two distinct instructions, one pass
        per_row = torch.cat([policy(td[i : i + 1].clone())[ACTION_CHUNK_KEY] for i in range(3)])
        torch.testing.assert_close(batched, per_row, rtol=1e-4, atol=1e-5)
        policy.config.attention = "full"  # the earlier variant is another function
        assert not torch.allclose(policy.predict(tokens, mask, features), out, atol=1e-4)
    policy.config.attention = "block_causal"
    policy.train()
    policy(td.clone())[ACTION_CHUNK_KEY].square().sum().backward()
    assert policy.lang_proj.weight.grad.abs().sum() > 0  # the shared stream is trained


def test_octo_config_rejects_an_unknown_attention():
    from disc_modules.baselines.octo import OctoConfig

    with pytest.raises(ValueError, match="block_causal"):
        OctoConfig(attention="causal")


def test_octo_files_record_their_attention_and_older_files_load_as_full(text_encoder, tmp_path):
    import json

    from safetensors.torch import save_model

    from disc_modules.experiments.migrate import load_any_policy, read_any_build
    from disc_modules.io import PolicyFileError, load_policy, read_build, save_policy
    from disc_modules.policies import policy_revision

    policy = tiny("octo", text_encoder, horizon=8).eval()
    path = save_policy(policy, tmp_path / "new.safetensors")
    assert read_build(path)["config"]["octo"]["attention"] == "block_causal"
    assert load_policy(path, text_encoder).config.attention == "block_causal"
    assert policy_revision("octo", read_build(path)) == 2 == read_build(path)["policy_revision"]
    policy.config.attention = "full"  # a policy under the old rules is revision 1
    full = save_policy(policy, tmp_path / "full.safetensors")
    assert read_build(full)["policy_revision"] == 1
    policy.config.attention = "block_causal"
    # a file of an earlier revision (format 1) written before the option: no
    # octo_attention, trained with full attention
    meta = {"policy": "octo", "preset": "cpu", "width": TINY_WIDTH["octo"], "action_dim": 4,
            "horizon": 8, "obs_config": read_build(path)["obs_config"]}  # fmt: skip
    old = tmp_path / "old.safetensors"
    save_model(policy, str(old), metadata={"disc_build": json.dumps(meta)})
    assert load_any_policy(old, text_encoder).config.attention == "full"
    assert policy_revision("octo", read_any_build(old)) == 1 and policy_revision("film") == 1
    save_model(
        policy, str(old), metadata={"disc_build": json.dumps(dict(meta, octo_attention="x"))}
    )
    with pytest.raises(PolicyFileError, match="octo_attention"):
        load_any_policy(old, text_encoder)
    for bad in (0, "2", True):
        save_model(
            policy, str(old), metadata={"disc_build": json.dumps(dict(meta, policy_revision=bad))}
        )
        with pytest.raises(PolicyFileError, match="policy_revision must be a positive integer"):
            read_any_build(old)
    for key in ("action_dim", "horizon"):  # a JSON true is not a count
        save_model(policy, str(old), metadata={"disc_build": json.dumps(dict(meta, **{key: True}))})
        with pytest.raises(PolicyFileError, match=f"{key} must be a positive integer"):
            read_any_build(old)
