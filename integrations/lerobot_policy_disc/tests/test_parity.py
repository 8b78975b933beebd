"""Same weights, same actions: the plugin (LeRobot processors + policy) against disc_modules."""

import torch
from conftest import ACTION_DIM, HORIZON, STATE_DIM, TINY, tiny_config
from disc_modules.ensemble import TemporalEnsemble
from disc_modules.hyper.policy import HyperConfig
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY
from disc_modules.policy import TargetMLPConfig
from disc_modules.presets import Preset, build_disc_policy, metaworld_obs_config
from tensordict import TensorDict

from lerobot_policy_disc.modeling_disc import DISCPolicy, load_text_encoder
from lerobot_policy_disc.processor_disc import make_disc_pre_post_processors

TASKS = ["open the drawer", "press the button", "open the drawer"]


def library_policy():
    """A library-built policy of the tiny sizes, weights moved off their init, state stats set."""
    hyper = {k: TINY[k] for k in ("d_model", "num_heads", "win_layers", "num_steps")}
    preset = Preset(
        HyperConfig(**hyper, win_self_attention=TINY["win_self_attention"]),
        TargetMLPConfig(TINY["target_hidden"], TINY["target_depth"]),
    )
    obs = metaworld_obs_config(state_dim=STATE_DIM)
    policy = build_disc_policy(preset, load_text_encoder(), obs, ACTION_DIM, HORIZON)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    g = torch.Generator().manual_seed(1)
    mean, std = torch.randn(STATE_DIM, generator=g), torch.rand(STATE_DIM, generator=g) + 0.5
    policy.obs_encoder.set_state_stats(mean, std)
    return policy.eval(), mean, std


def test_same_weights_give_the_same_actions():
    library, mean, std = library_policy()
    config = tiny_config()
    plugin, stats = DISCPolicy.from_library(library, config)
    assert torch.equal(
        plugin.model.obs_encoder.state_std, torch.ones(STATE_DIM)
    )  # normalised outside
    pre, post = make_disc_pre_post_processors(config, dataset_stats=stats)
    plugin.eval().reset()
    actor = TemporalEnsemble(library, config.ensemble_decay)
    g = torch.Generator().manual_seed(2)
    for _ in range(2 * HORIZON):
        raw = torch.randn(len(TASKS), STATE_DIM, generator=g) * std + mean  # environment units
        td = TensorDict({INSTRUCTION_KEY: list(TASKS), STATE_KEY: raw}, batch_size=[len(TASKS)])
        with torch.no_grad():
            expected = actor(td)
        batch = pre({"observation.state": raw, "task": list(TASKS)})
        chunk = post(plugin.predict_action_chunk(batch))
        torch.testing.assert_close(chunk, expected.get(ACTION_CHUNK_KEY), rtol=1e-5, atol=1e-6)
        action = post(plugin.select_action(batch))
        torch.testing.assert_close(action, expected.get(ACTION_KEY), rtol=1e-5, atol=1e-6)


def test_processors_normalise_states_and_unnormalise_actions(tmp_path):
    from lerobot.configs import NormalizationMode
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import (
        policy_action_to_transition,
        transition_to_policy_action,
    )

    config = tiny_config()
    config.normalization_mapping["ACTION"] = NormalizationMode.MEAN_STD
    stats = {
        "observation.state": {
            "mean": torch.full((STATE_DIM,), 2.0),
            "std": torch.full((STATE_DIM,), 4.0),
        },
        "action": {"mean": torch.full((ACTION_DIM,), -1.0), "std": torch.full((ACTION_DIM,), 0.5)},
    }
    pre, post = make_disc_pre_post_processors(config, dataset_stats=stats)
    out = pre({"observation.state": torch.full((STATE_DIM,), 6.0), "task": "open the drawer"})
    assert out["task"] == ["open the drawer"]  # batched, as the policy reads it
    torch.testing.assert_close(out["observation.state"], torch.ones(1, STATE_DIM))
    torch.testing.assert_close(post(torch.ones(1, ACTION_DIM)), torch.full((1, ACTION_DIM), -0.5))
    post.save_pretrained(tmp_path)
    back = PolicyProcessorPipeline.from_pretrained(
        tmp_path,
        config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    torch.testing.assert_close(back(torch.ones(1, ACTION_DIM)), torch.full((1, ACTION_DIM), -0.5))
