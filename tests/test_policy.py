import warnings

import pytest
import torch
from tensordict import TensorDict

from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY
from disc_modules.language import FrozenTextEncoder, TextEncoderConfig
from disc_modules.presets import build_disc_policy, libero_obs_config, metaworld_obs_config


def state_batch(instructions, dim=39):
    return TensorDict(
        {INSTRUCTION_KEY: list(instructions), STATE_KEY: torch.randn(len(instructions), dim)},
        batch_size=[len(instructions)],
    )


@pytest.fixture()
def cpu_policy(text_encoder):
    return build_disc_policy("cpu", text_encoder, metaworld_obs_config(), action_dim=4)


def test_generates_once_per_distinct_instruction(cpu_policy):
    sizes = []
    cpu_policy.hyper.register_forward_hook(lambda m, args, out: sizes.append(out.batch_size[0]))
    td = state_batch(["open the drawer", "push the puck", "open the drawer", "open the drawer"])
    out = cpu_policy(td)
    assert sizes == [2]
    assert out[ACTION_CHUNK_KEY].shape == (4, 8, 4)
    torch.testing.assert_close(out[ACTION_KEY], out[ACTION_CHUNK_KEY][:, 0])


def test_eval_cache_reused_and_invalidated(cpu_policy):
    calls = []
    cpu_policy.hyper.register_forward_hook(lambda m, args, out: calls.append(1))
    cpu_policy.eval()
    with torch.no_grad():
        cpu_policy(state_batch(["open the drawer"] * 3))
        cpu_policy(state_batch(["open the drawer"] * 3))
        assert len(calls) == 1
        cpu_policy(state_batch(["close the drawer"] * 3))
        assert len(calls) == 2
    cpu_policy.train()
    cpu_policy(state_batch(["close the drawer"] * 3))
    cpu_policy(state_batch(["close the drawer"] * 3))
    assert len(calls) == 4


def test_rows_follow_their_own_instruction(cpu_policy):
    cpu_policy.eval()
    td = state_batch(["open the drawer", "push the puck"])
    with torch.no_grad():
        both = cpu_policy(td.clone())[ACTION_CHUNK_KEY]
        alone = cpu_policy(td[1:].clone())[ACTION_CHUNK_KEY]
    torch.testing.assert_close(both[1:], alone, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(both[0], both[1])


def test_nested_batch_and_single_string(cpu_policy):
    td = TensorDict(
        {INSTRUCTION_KEY: "reach the goal", STATE_KEY: torch.randn(2, 3, 39)}, batch_size=[2, 3]
    )
    assert cpu_policy(td)[ACTION_CHUNK_KEY].shape == (2, 3, 8, 4)


def test_empty_instruction_and_wrong_state(cpu_policy):
    with pytest.raises(ValueError, match="Empty instruction"):
        cpu_policy(state_batch(["open the drawer", "  "]))
    with pytest.raises(ValueError, match="state_dim=39"):
        cpu_policy(state_batch(["open the drawer"], dim=12))


def test_paper_preset_one_forward_on_cpu(text_encoder):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policy = build_disc_policy("paper", text_encoder, libero_obs_config(), action_dim=7)
    assert policy.spec.num_params == 736_056
    cfg = libero_obs_config()
    td = TensorDict(
        {
            INSTRUCTION_KEY: ["turn on the stove", "open the microwave"],
            cfg.image_keys[0]: torch.randint(0, 255, (2, 128, 128, 3), dtype=torch.uint8),
            cfg.image_keys[1]: torch.randint(0, 255, (2, 128, 128, 3), dtype=torch.uint8),
            STATE_KEY: torch.randn(2, 8),
        },
        batch_size=[2],
    )
    with torch.no_grad():
        out = policy(td)
    assert out[ACTION_CHUNK_KEY].shape == (2, 8, 7)
    assert torch.isfinite(out[ACTION_CHUNK_KEY]).all()


def test_text_encoder_cache_and_mask(text_encoder):
    tokens, mask = text_encoder.encode(
        ["open the drawer", "pick up the red mug and put it on the plate"]
    )
    assert tokens.shape == (2, 32, 384) and mask.dtype == torch.bool
    assert mask[0].sum() < mask[1].sum()
    again, _ = text_encoder.encode(["open the drawer"])
    assert torch.equal(again[0], tokens[0])


def test_text_encoder_loads_a_local_t5_directory(tmp_path, text_encoder):
    from transformers import T5Config, T5EncoderModel

    cfg = T5Config(
        vocab_size=text_encoder.tokenizer.vocab_size,
        d_model=32,
        d_kv=8,
        d_ff=64,
        num_layers=1,
        num_heads=4,
    )
    T5EncoderModel(cfg).save_pretrained(tmp_path)
    text_encoder.tokenizer.save_pretrained(tmp_path)
    enc = FrozenTextEncoder.from_config(TextEncoderConfig(model=str(tmp_path), max_length=16))
    tokens, mask = enc.encode(["turn on the stove"])
    assert enc.feature_dim == 32 and tokens.shape == (1, 16, 32)


def test_text_encoder_missing_model_message(tmp_path):
    with pytest.raises(OSError, match="local directory"):
        FrozenTextEncoder.from_config(TextEncoderConfig(model=str(tmp_path / "nope")))


def test_resnet_weights_file_loads_without_pickle(tmp_path):
    from safetensors.torch import save_file
    from torchvision.models import resnet18

    from disc_modules.vision import resnet18_groupnorm

    reference = resnet18(weights=None)
    torch.save(reference.state_dict(), tmp_path / "r18.pth")
    save_file(
        {k: v.contiguous() for k, v in reference.state_dict().items()},
        str(tmp_path / "r18.safetensors"),
    )
    for name in ("r18.pth", "r18.safetensors"):
        net = resnet18_groupnorm(weights_path=str(tmp_path / name))
        torch.testing.assert_close(net.conv1.weight, reference.conv1.weight)
        torch.testing.assert_close(net.layer1[0].bn1.weight, reference.layer1[0].bn1.weight)
    torch.save({"foo": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a ResNet-18"):
        resnet18_groupnorm(weights_path=str(tmp_path / "bad.pth"))


def _eval_actions(policy, text="open the drawer"):
    policy.eval()
    torch.manual_seed(1)
    with torch.no_grad():
        return policy(state_batch([text] * 2))[ACTION_CHUNK_KEY]


def test_eval_cache_invalidated_by_load_state_dict(cpu_policy, text_encoder):
    other = build_disc_policy("cpu", text_encoder, metaworld_obs_config(), action_dim=4)
    before = _eval_actions(cpu_policy)
    cpu_policy.load_state_dict(other.state_dict())
    after = _eval_actions(cpu_policy)
    torch.testing.assert_close(after, _eval_actions(other))
    assert not torch.allclose(before, after)


def test_eval_cache_invalidated_by_optimizer_step(cpu_policy):
    before = _eval_actions(cpu_policy)
    opt = torch.optim.SGD(cpu_policy.hyper.parameters(), lr=1.0)
    for p in cpu_policy.hyper.parameters():
        p.grad = torch.ones_like(p) * 1e-2
    opt.step()  # in eval mode: no train() call resets the cache
    after = _eval_actions(cpu_policy)
    fresh = cpu_policy.generate(["open the drawer"])
    assert not torch.allclose(before, after)
    with torch.no_grad():
        cached = cpu_policy.params_for(["open the drawer"])
    for key, value in fresh.items(True, True):
        torch.testing.assert_close(cached.get(key), value.detach())


def test_eval_cache_follows_tensor_swaps_as_done_by_to(cpu_policy):
    """``module.to(device)`` replaces each parameter's ``.data`` without bumping its
    version; the cache must notice (emulated on CPU by the same swap)."""
    before = _eval_actions(cpu_policy)
    for p in cpu_policy.hyper.parameters():
        p.data = p.data.clone() * 1.5
    after = _eval_actions(cpu_policy)
    assert not torch.allclose(before, after)
    with torch.no_grad():
        fresh = cpu_policy.generate(["open the drawer"])
        cached = cpu_policy.params_for(["open the drawer"])
    for key, value in fresh.items(True, True):
        torch.testing.assert_close(cached.get(key), value)


def test_image_augmentation_per_sample_in_train_only():
    from disc_modules.augment import AugmentConfig, ImageAugmentation
    from disc_modules.vision import ObsEncoderConfig, ObservationEncoder

    aug = ImageAugmentation(AugmentConfig(crop_scale=(0.5, 0.6)))
    images = torch.rand(1, 3, 24, 24).expand(6, -1, -1, -1).contiguous()
    out = aug.train()(images)
    assert out.shape == images.shape and 0 <= out.min() and out.max() <= 1
    # the same image gets different crops / colours per sample
    assert not torch.allclose(out[0], out[1])
    assert torch.equal(aug.eval()(images), images)
    assert libero_obs_config().augment is not None and metaworld_obs_config().augment is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        enc = ObservationEncoder(
            ObsEncoderConfig(
                image_keys=(("observation", "image"),), state_key=None, augment=AugmentConfig()
            )
        )
    frame = torch.randint(0, 255, (1, 24, 24, 3), dtype=torch.uint8).expand(2, -1, -1, -1)
    enc.eval()
    with torch.no_grad():
        a, b = enc.encode_image(0, frame), enc.encode_image(0, frame)
    torch.testing.assert_close(a, b)
    enc.train()
    with torch.no_grad():
        c = enc.encode_image(0, frame)
    assert not torch.allclose(c[0], c[1])


def test_chunked_generation_matches_one_batch(cpu_policy):
    texts = [f"task number {i}" for i in range(11)]
    cpu_policy.eval()
    with torch.no_grad():
        cpu_policy.generation_chunk = 4
        chunked = cpu_policy.generate(texts)
        cpu_policy.generation_chunk = 64
        whole = cpu_policy.generate(texts)
    assert chunked.batch_size == torch.Size([11])
    for key, value in whole.items(True, True):
        torch.testing.assert_close(chunked.get(key), value, atol=1e-5, rtol=1e-4)


def test_auto_preset_is_paper_on_cuda_and_cpu_g4_otherwise():
    from disc_modules.presets import resolve_preset

    assert resolve_preset("auto", on_cuda=True) == "paper"
    assert resolve_preset("auto", on_cuda=False) == "cpu_g4"
    # a recipe's own CPU choice (the shared scene's is cpu), and never on CUDA
    assert resolve_preset("auto", False, cpu_default="cpu") == "cpu"
    assert resolve_preset("auto", True, cpu_default="cpu") == "paper"
    assert resolve_preset("cpu", on_cuda=True) == "cpu"  # a named preset is kept
    with pytest.raises(ValueError, match="Unknown preset 'gpu'"):
        resolve_preset("gpu", on_cuda=True)


def test_grouped_cpu_preset_keeps_the_trainable_budget_of_cpu(text_encoder):
    """cpu_g4 may replace cpu only at the same budget: within 1% of its trainable count,
    and every baseline's matched width (the comparison's runs) the same at both presets."""
    from disc_modules.policies import matched_sizes, policy_size
    from disc_modules.presets import PRESETS

    assert PRESETS["cpu_g4"].hyper.rows_per_token == 4
    assert PRESETS["cpu_g4"].target == PRESETS["cpu"].target  # the same generated policy
    cpu = matched_sizes("cpu", "metaworld_state")  # the packaged encoder: cached per process
    budget = policy_size("disc", None, "cpu_g4", text_encoder=text_encoder)
    assert abs(budget / cpu["disc"][1] - 1) < 0.01, (budget, cpu["disc"])
    for name, (width, _) in cpu.items():
        if name == "disc":
            continue
        step = 8 if name == "octo" else 4  # match_width's grid (policies.matched_sizes)
        miss = {
            w: abs(policy_size(name, w, "cpu_g4", text_encoder=text_encoder) - budget)
            for w in (width - step, width, width + step)
        }
        assert min(miss, key=miss.get) == width, (name, miss)  # the same width is matched


def test_matched_sizes_are_computed_once_and_handed_out_as_copies():
    from disc_modules.policies import _default_matched_sizes, matched_sizes

    first = matched_sizes("cpu", "metaworld_state")
    first["film"] = (1, 1)  # a caller editing its dict
    hits = _default_matched_sizes.cache_info().hits
    again = matched_sizes("cpu", "metaworld_state")
    assert _default_matched_sizes.cache_info().hits == hits + 1  # not computed again
    assert again is not first and again["film"] != (1, 1)


def test_a_record_names_its_resolved_preset_and_older_ones_meant_cpu_by_auto():
    from disc_modules.experiments.records import recorded_preset

    assert recorded_preset({"preset": "cpu_g4", "args": {"preset": "auto"}}) == "cpu_g4"
    legacy = {"args": {"preset": "auto", "device": "auto"}, "machine": {"cuda": None}}
    assert recorded_preset(legacy) == "cpu"  # before cpu_g4, auto on a CPU was cpu
    assert recorded_preset({**legacy, "machine": {"cuda": "H100"}}) == "paper"
    assert recorded_preset({"args": {"preset": "cpu"}}) == "cpu"


def test_mean_pooling_gives_one_normalised_token_and_a_distinct_fingerprint():
    tokens = FrozenTextEncoder.from_config(TextEncoderConfig())
    pooled = FrozenTextEncoder.from_config(TextEncoderConfig(pooling="mean"))
    feats, mask = tokens.encode(["open the drawer", "press the red button now"])
    one, one_mask = pooled.encode(["open the drawer", "press the red button now"])
    assert feats.shape[1] == 32 and one.shape == (2, 1, tokens.feature_dim)
    assert one_mask.all() and torch.allclose(one.norm(dim=-1), torch.ones(2, 1))
    m = mask.unsqueeze(-1).float()
    expected = torch.nn.functional.normalize((feats * m).sum(1) / m.sum(1), dim=-1)
    assert torch.allclose(one[:, 0], expected, atol=1e-5)  # the masked mean, not the pad tokens
    assert "pooling" not in tokens.fingerprint  # older files' fingerprints still match
    assert pooled.fingerprint["pooling"] == "mean"
    with pytest.raises(ValueError, match="pooling must be one of"):
        FrozenTextEncoder.from_config(TextEncoderConfig(pooling="max"))


def test_a_policy_trained_on_pooled_features_refuses_a_token_encoder(tmp_path):
    from disc_modules.io import PolicyFileError, load_policy, save_policy

    pooled = FrozenTextEncoder.from_config(TextEncoderConfig(pooling="mean"))
    policy = build_disc_policy("cpu", pooled, metaworld_obs_config(), 4, 2, d_model=16)
    path = save_policy(policy, tmp_path / "p.safetensors", {"preset": "cpu"})
    assert load_policy(path).hyper is not None  # rebuilt with the pooling the file records
    with pytest.raises(PolicyFileError, match="differs in \\['pooling'\\]"):
        load_policy(path, FrozenTextEncoder.from_config(TextEncoderConfig()))
    assert policy.config.text.pooling == "mean"
