"""Plugin -> library: ``DISCPolicy.to_library`` and the ``export_library`` command."""

import pytest
import torch
from conftest import HORIZON, STATE_DIM, tiny_config
from disc_modules.ensemble import TemporalEnsemble
from disc_modules.io import load_policy, read_build
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY
from tensordict import TensorDict

from lerobot_policy_disc.export_library import main
from lerobot_policy_disc.modeling_disc import DISCPolicy, load_text_encoder
from lerobot_policy_disc.processor_disc import make_disc_pre_post_processors

TASKS = ["open the drawer", "press the button", "open the drawer"]


def trained_plugin(**overrides):
    """A plugin policy of the tiny sizes (the preset's target), weights off their init, stats."""
    config = tiny_config(**{"target_hidden": None, "target_depth": None, **overrides})
    policy = DISCPolicy(config)
    with torch.no_grad():
        for p in policy.model.hyper.parameters():
            p.add_(0.05 * torch.randn_like(p))
    g = torch.Generator().manual_seed(1)
    mean, std = torch.randn(STATE_DIM, generator=g), torch.rand(STATE_DIM, generator=g) + 0.5
    std[0] = 0.0  # a constant state dimension: LeRobot divides by 1e-8 there
    stats = {"observation.state": {"mean": mean, "std": std}}
    return policy.eval(), stats


def rollout(library, plugin, pre, post, stats, steps: int = HORIZON + 2):
    """Compare chunks and ensembled actions over a few steps of raw states."""
    mean, std = stats["observation.state"]["mean"], stats["observation.state"]["std"]
    actor = TemporalEnsemble(library, plugin.config.ensemble_decay)
    plugin.reset()
    g = torch.Generator().manual_seed(2)
    for _ in range(steps):
        raw = torch.randn(len(TASKS), STATE_DIM, generator=g) * std + mean
        td = TensorDict({INSTRUCTION_KEY: list(TASKS), STATE_KEY: raw}, batch_size=[len(TASKS)])
        with torch.no_grad():
            expected = actor(td)
        batch = pre({"observation.state": raw, "task": list(TASKS)})
        chunk = post(plugin.predict_action_chunk(batch))
        torch.testing.assert_close(chunk, expected.get(ACTION_CHUNK_KEY), rtol=1e-5, atol=1e-6)
        action = post(plugin.select_action(batch))
        torch.testing.assert_close(action, expected.get(ACTION_KEY), rtol=1e-5, atol=1e-6)


def test_to_library_gives_the_plugins_actions():
    plugin, stats = trained_plugin()
    pre, post = make_disc_pre_post_processors(plugin.config, dataset_stats=stats)
    library = plugin.to_library(stats)
    std = stats["observation.state"]["std"]
    torch.testing.assert_close(library.obs_encoder.state_std, std + 1e-8, rtol=0, atol=0)
    rollout(library, plugin, pre, post, stats)


def test_export_library_round_trip(tmp_path, capsys):
    plugin, stats = trained_plugin()
    pre, post = make_disc_pre_post_processors(plugin.config, dataset_stats=stats)
    ckpt = tmp_path / "pretrained_model"
    plugin.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    out = tmp_path / "policy.safetensors"
    main([str(ckpt), str(out)])
    assert "wrote" in capsys.readouterr().out
    build = read_build(out)
    assert build["config"]["hyper"]["d_model"] == plugin.config.d_model
    assert (build["action_dim"], build["horizon"], build["text_model"]) == (3, HORIZON, None)
    assert build["preset"] == plugin.config.preset
    library = load_policy(out, load_text_encoder()).eval()
    rollout(library, plugin, pre, post, stats)


def test_export_keeps_target_overrides(tmp_path):
    """The file records the config, so a target other than the preset's exports too."""
    plugin, stats = trained_plugin(target_hidden=32)
    pre, post = make_disc_pre_post_processors(plugin.config, dataset_stats=stats)
    ckpt = tmp_path / "pretrained_model"
    for part in (plugin, pre, post):
        part.save_pretrained(ckpt)
    out = tmp_path / "policy.safetensors"
    main([str(ckpt), str(out)])
    assert read_build(out)["config"]["target"]["hidden"] == 32
    rollout(load_policy(out, load_text_encoder()).eval(), plugin, pre, post, stats)


def test_export_refuses_what_a_library_policy_cannot_hold(tmp_path, capsys):
    plugin, stats = trained_plugin()
    plugin.config.normalization_mapping["ACTION"] = "MEAN_STD"
    with pytest.raises(ValueError, match="ACTION normalisation"):
        plugin.to_library(stats)
    plugin.config.normalization_mapping["ACTION"] = "IDENTITY"
    with pytest.raises(ValueError, match="dataset_stats"):
        plugin.to_library(None)
    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing"), str(tmp_path / "out.safetensors")])
    assert "holds no config.json" in capsys.readouterr().err
