import pytest
import torch
from tensordict import TensorDict

from disc_modules.baselines.lora import LoRAConfig, add_lora, lora_targets, merge_lora
from disc_modules.keys import INSTRUCTION_KEY, STATE_KEY
from disc_modules.policies import build_policy
from disc_modules.presets import metaworld_obs_config

# widths printed by `python -m disc_modules.policies` (CPU preset, Meta-World state)
MATCHED = {"film": 272, "octo": 104, "dp": 12}


def batch(n=3):
    td = TensorDict({STATE_KEY: torch.randn(n, 39)}, [n])
    td[INSTRUCTION_KEY] = ["open the drawer", "push the puck", "press the button"][:n]
    return td


def chunk(policy, td):
    torch.manual_seed(1)  # DP draws its initial noise
    with torch.inference_mode():
        return policy(td.clone()).get(policy.out_keys[0])


@pytest.fixture(scope="module")
def disc_target_size(text_encoder):
    return build_policy("disc", text_encoder, metaworld_obs_config(), 4, 8, "cpu").spec.num_params


@pytest.mark.parametrize("name", sorted(MATCHED))
def test_lora_matches_disc_target_and_starts_as_the_base(name, text_encoder, disc_target_size):
    torch.manual_seed(0)
    policy = build_policy(name, text_encoder, metaworld_obs_config(), 4, 8, "cpu", MATCHED[name])
    policy.eval()
    td = batch()
    base = chunk(policy, td)
    report = add_lora(policy, LoRAConfig(budget=disc_target_size))
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert trainable and all("lora_a" in n or "lora_b" in n for n in trainable)
    assert report.trainable == sum(p.numel() for p in policy.parameters() if p.requires_grad)
    assert abs(report.trainable / disc_target_size - 1) < 0.10, report
    assert not any(t.startswith("obs_encoder") for t in report.targets)
    torch.testing.assert_close(chunk(policy, td), base)  # B = 0: the base policy exactly


@pytest.mark.parametrize("attention", ["full", "block_causal"])
def test_lora_update_reaches_attention_and_the_inference_fast_path(text_encoder, attention):
    torch.manual_seed(0)
    policy = build_policy("octo", text_encoder, metaworld_obs_config(), 4, 8, "cpu", 32).eval()
    # full: nn.TransformerEncoderLayer's fast path; block_causal: the layers applied by hand
    policy.config.attention = attention
    td = batch()
    base = chunk(policy, td)
    report = add_lora(policy, LoRAConfig(rank=2))
    assert any(t.endswith("self_attn.in_proj_weight") for t in report.targets)
    # perturb only the attention adapters: a wrapped nn.Linear.forward would never see them
    for name, p in policy.named_parameters():
        if "lora_b" in name and "self_attn" in name:
            p.data.normal_(std=0.05)
    adapted = chunk(policy, td)  # eval + inference mode: TransformerEncoderLayer's fast path
    assert (adapted - base).abs().max() > 1e-4
    merge_lora(policy)
    assert not any("lora" in n for n, _ in policy.named_parameters())
    torch.testing.assert_close(chunk(policy, td), adapted)


def test_training_moves_only_the_adapters(text_encoder):
    torch.manual_seed(0)
    policy = build_policy("dp", text_encoder, metaworld_obs_config(), 4, 8, "cpu", 8)
    frozen = {n: p.detach().clone() for n, p in policy.named_parameters()}
    add_lora(policy, LoRAConfig(rank=2))
    opt = torch.optim.SGD([p for p in policy.parameters() if p.requires_grad], lr=0.1)
    out = policy(batch()).get(policy.out_keys[0])
    out.square().mean().backward()
    opt.step()
    for name, value in policy.named_parameters():
        if "lora" in name:
            continue
        original = name.replace(".parametrizations.", ".").replace(".original", "")
        torch.testing.assert_close(value, frozen[original])
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())


def test_lora_errors_say_what_to_change(text_encoder):
    policy = build_policy("film", text_encoder, metaworld_obs_config(), 4, 8, "cpu", 32)
    with pytest.raises(ValueError, match="exactly one of budget"):
        add_lora(policy, LoRAConfig())
    with pytest.raises(ValueError, match="below one rank's cost"):
        add_lora(policy, LoRAConfig(budget=10))
    with pytest.raises(ValueError, match="No Linear"):
        add_lora(policy, LoRAConfig(rank=1, exclude=tuple(n for n, _ in policy.named_children())))
    assert lora_targets(policy, exclude=("obs_encoder",))


def test_adapted_policy_saves_after_merge_and_loads_back(text_encoder, tmp_path):
    from disc_modules.io import load_policy, save_policy

    torch.manual_seed(0)
    policy = build_policy("film", text_encoder, metaworld_obs_config(), 4, 8, "cpu", 32).eval()
    add_lora(policy, LoRAConfig(rank=2))
    for name, p in policy.named_parameters():
        if "lora_b" in name:
            p.data.normal_(std=0.05)
    build = {"preset": "cpu", "width": 32}  # the labels of the file
    with pytest.raises(ValueError, match="merge_lora"):
        save_policy(policy, tmp_path / "p.safetensors", build)
    td = batch()
    adapted = chunk(policy, td)
    save_policy(merge_lora(policy), tmp_path / "p.safetensors", build)
    loaded = load_policy(tmp_path / "p.safetensors", text_encoder).eval()
    torch.testing.assert_close(chunk(loaded, td), adapted)
