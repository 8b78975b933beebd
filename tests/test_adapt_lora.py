"""LoRA adaptation of the entangled baselines (disc_modules.experiments.adapt_lora)."""

import pytest
import torch
from tensordict import TensorDict

from disc_modules.baselines.lora import LoRAConfig, LoRAUpdate
from disc_modules.experiments.adapt import AdaptConfig
from disc_modules.experiments.adapt_lora import adapt_lora, lora_bc_loss, lora_copy
from disc_modules.keys import ACTION_CHUNK_KEY, INSTRUCTION_KEY, STATE_KEY
from disc_modules.policies import build_policy
from disc_modules.presets import metaworld_obs_config
from tests.test_adapt import INSTRUCTION, task_demos, tiny_policy


def baseline(name, text_encoder, width=32):
    torch.manual_seed(0)
    return build_policy(name, text_encoder, metaworld_obs_config(), 4, 2, "cpu", width)


def adapters(module):
    return {
        n: p for n, p in module.named_parameters() if ".parametrizations." in n and "lora_" in n
    }


def frozen(module):
    return {n: p for n, p in module.state_dict().items() if "lora_" not in n}


@pytest.mark.parametrize("name", ["film", "octo"])
def test_lora_adaptation_changes_only_adapter_weights(text_encoder, name):
    policy = baseline(name, text_encoder).train()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    adapted = adapt_lora(
        policy, INSTRUCTION, task_demos(), AdaptConfig(steps=5, eval_at=(), lr=1e-2),
        LoRAConfig(rank=2),
    )  # fmt: skip
    # the given policy is untouched: weights, gradients, mode
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())
    assert all(p.grad is None for p in policy.parameters()) and policy.training
    # the copy: every base weight as trained, every adapter B moved off zero
    base = {k.replace(".parametrizations.", ".").replace(".original", ""): v
            for k, v in frozen(adapted).items()}  # fmt: skip
    assert base.keys() == before.keys()
    assert all(torch.equal(before[k], v) for k, v in base.items()), "a base weight changed"
    lora_b = [p for n, p in adapters(adapted).items() if n.endswith("lora_b")]
    assert lora_b and all(p.abs().sum() > 0 for p in lora_b)
    trainable = {n for n, p in adapted.named_parameters() if p.requires_grad}
    assert trainable == set(adapters(adapted)) and not adapted.training
    assert adapted.text_encoder is policy.text_encoder  # shared, not copied


def test_step_zero_is_the_trained_policy_and_the_loss_falls(text_encoder):
    policy = baseline("film", text_encoder).eval()
    demos = task_demos()
    td = TensorDict({INSTRUCTION_KEY: [INSTRUCTION] * 6, STATE_KEY: demos[STATE_KEY][:6]}, [6])
    expected = policy(td.clone())[ACTION_CHUNK_KEY]
    seen = []

    def on_eval(step, adapted):
        if step == 0:
            assert torch.equal(adapted(td.clone())[ACTION_CHUNK_KEY], expected)
        seen.append((step, lora_bc_loss(adapted, demos, INSTRUCTION)))

    adapt_lora(
        policy, INSTRUCTION, demos, AdaptConfig(steps=60, eval_at=(0, 60), lr=1e-2),
        LoRAConfig(rank=4), on_eval,
    )  # fmt: skip
    assert [s for s, _ in seen] == [0, 60]
    assert seen[1][1] < 0.7 * seen[0][1], seen


def test_the_budget_sets_the_rank_and_diffusion_policy_adapts(text_encoder):
    policy = baseline("dp", text_encoder, width=8)
    adapted = adapt_lora(
        policy, INSTRUCTION, task_demos(), AdaptConfig(steps=2, eval_at=(), shots=2),
        LoRAConfig(budget=25_000),  # one rank costs 8,496 here
    )  # fmt: skip
    report = adapted.lora_report
    assert report.trainable == sum(p.numel() for p in adapters(adapted).values())
    assert report.rank == 3 and abs(report.trainable - 25_000) / 25_000 < 0.05
    assert any(isinstance(m, LoRAUpdate) for m in adapted.modules())


def test_a_lora_copy_acts_as_the_policy_and_leaves_it_without_adapters(text_encoder):
    policy = baseline("film", text_encoder).eval()
    td = TensorDict(
        {INSTRUCTION_KEY: [INSTRUCTION] * 3, STATE_KEY: task_demos()[STATE_KEY][:3]}, [3]
    )
    expected = policy(td.clone())[ACTION_CHUNK_KEY]
    adapted = lora_copy(policy, LoRAConfig(rank=2))
    assert adapters(adapted) and not adapters(policy)  # the adapters are on the copy only
    assert adapted.lora_report.rank == 2 and adapted.text_encoder is policy.text_encoder
    assert torch.equal(adapted(td.clone())[ACTION_CHUNK_KEY], expected)  # B = 0
    with pytest.raises(TypeError, match="not an entangled baseline"):
        lora_copy(tiny_policy(text_encoder))


def test_a_policy_with_a_hypernetwork_is_refused(text_encoder):
    with pytest.raises(TypeError, match="DISCPolicy is not an entangled baseline.*adapt.adapt"):
        adapt_lora(tiny_policy(text_encoder), INSTRUCTION, task_demos(), AdaptConfig(1, eval_at=()))


@pytest.mark.parametrize("name", ["film", "dp"])
def test_a_run_is_a_function_of_its_seed_not_of_the_process_state(text_encoder, name):
    policy = baseline(name, text_encoder, width=8 if name == "dp" else 32)
    config = AdaptConfig(steps=3, eval_at=(0, 3), lr=1e-2, seed=4)
    draws = []

    def eval_that_draws(step, adapted):  # an evaluation using the global RNG (DDIM noise)
        draws.append(torch.rand(()))

    def run(on_eval):
        adapted = adapt_lora(policy, INSTRUCTION, task_demos(), config, LoRAConfig(rank=2), on_eval)
        return {n: p.detach().clone() for n, p in adapters(adapted).items()}

    torch.manual_seed(1)
    first = run(None)
    torch.manual_seed(2)  # another process state before the run ...
    second = run(eval_that_draws)  # ... and a callback that draws from the global RNG
    assert first.keys() == second.keys()
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert len(draws) == 2
    other_seed = adapt_lora(
        policy, INSTRUCTION, task_demos(), AdaptConfig(steps=3, eval_at=(), lr=1e-2, seed=5),
        LoRAConfig(rank=2),
    )  # fmt: skip
    assert not all(torch.equal(first[k], p) for k, p in adapters(other_seed).items())
