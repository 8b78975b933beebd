"""One registered config per policy: round trips, errors naming the field, building, and
save_pretrained / load_pretrained for every policy (disc_modules/policy_configs.py)."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from disc_modules import (
    POLICY_CONFIGS,
    ConfigError,
    DISCPolicy,
    load_pretrained,
    policy_config,
    policy_from_config,
    save_pretrained,
)
from disc_modules.baselines import FiLMPolicy, OctoConfig, OctoStylePolicy
from disc_modules.configuration import config_from_dict
from disc_modules.io import PolicyFileError, save_policy
from disc_modules.keys import ACTION_CHUNK_KEY, INSTRUCTION_KEY, STATE_KEY
from disc_modules.policies import build_policy
from disc_modules.policy_configs import OctoPolicyConfig
from disc_modules.presets import metaworld_obs_config

#: small widths, so every policy builds in a fraction of a second
WIDTHS = {"disc": 16, "film": 16, "octo": 16, "dp": 8, "hyperzero": 8, "hypogen": 4}
NAMES = sorted(WIDTHS)


def _config(name: str):
    return policy_config(name, action_dim=4, preset="cpu", width=WIDTHS[name])


def _batch() -> TensorDict:
    return TensorDict(
        {INSTRUCTION_KEY: ["open the drawer", "press the button"], STATE_KEY: torch.randn(2, 39)},
        batch_size=[2],
    )


def test_every_policy_of_the_registry_has_a_registered_config():
    assert set(POLICY_CONFIGS) == set(NAMES)
    for name, cls in POLICY_CONFIGS.items():
        assert cls.policy == name


@pytest.mark.parametrize("name", NAMES)
def test_config_round_trips_exactly(name):
    config = _config(name)
    data = config.to_dict()
    assert type(config).from_dict(data) == config
    assert type(config).from_json(config.to_json()) == config
    # what config.json holds: the policy name beside the fields
    assert config_from_dict(json.loads(json.dumps({"policy": name, **data}))) == config


@pytest.mark.parametrize("name", NAMES)
def test_save_and_load_give_the_same_policy(name, text_encoder, tmp_path):
    policy = policy_from_config(_config(name), text_encoder)
    save_pretrained(policy, tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["policy"] == name
    loaded = load_pretrained(tmp_path, text_encoder)
    assert type(loaded) is type(policy) and not loaded.training
    assert loaded.policy_config == policy.policy_config
    mine, theirs = policy.state_dict(), loaded.state_dict()
    assert mine.keys() == theirs.keys()
    assert all(torch.equal(mine[k], theirs[k]) for k in mine)
    if name != "dp":  # DP samples noise: its chunks differ between calls by design
        policy.eval()
        batch = _batch()
        with torch.no_grad():
            a, b = policy(batch.clone())[ACTION_CHUNK_KEY], loaded(batch.clone())[ACTION_CHUNK_KEY]
        assert a.shape == (2, 8, 4) and torch.equal(a, b)


def test_the_policys_own_methods_save_and_load(text_encoder, tmp_path):
    film = policy_from_config(_config("film"), text_encoder)
    film.save_pretrained(tmp_path / "film")
    assert isinstance(FiLMPolicy.from_pretrained(tmp_path / "film", text_encoder), FiLMPolicy)
    with pytest.raises(PolicyFileError, match="holds a FiLMPolicy, not a OctoStylePolicy"):
        OctoStylePolicy.from_pretrained(tmp_path / "film", text_encoder)
    with pytest.raises(PolicyFileError, match="not a DISCPolicy"):
        DISCPolicy.from_pretrained(tmp_path / "film", text_encoder)
    # HyperZero runs in a DISCPolicy: its own from_pretrained loads it
    hyperzero = policy_from_config(_config("hyperzero"), text_encoder)
    hyperzero.save_pretrained(tmp_path / "hz")
    assert DISCPolicy.from_pretrained(tmp_path / "hz", text_encoder).policy_config.policy == (
        "hyperzero"
    )


@pytest.mark.parametrize("name", [n for n in NAMES if n != "disc"])
def test_build_policy_goes_through_the_config(name, text_encoder):
    """The registry's builder and the config build the same modules at the same seed."""
    torch.manual_seed(3)
    built = build_policy(name, text_encoder, metaworld_obs_config(), 4, 8, "cpu", WIDTHS[name])
    torch.manual_seed(3)
    again = policy_from_config(built.policy_config, text_encoder)
    assert built.policy_config == _config(name)
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in built.state_dict().items())


def test_a_bad_field_is_named_with_its_fix():
    with pytest.raises(ConfigError, match=r"^film\.hidden: must be >= 1, got 0"):
        config_from_dict({"policy": "film", "action_dim": 4, "film": {"hidden": 0}})
    with pytest.raises(ConfigError, match=r"did you mean octo\.d_model\?"):
        config_from_dict({"policy": "octo", "action_dim": 4, "octo": {"d_modle": 64}})
    with pytest.raises(ConfigError, match=r"^octo\.num_heads: 3 does not divide"):
        OctoPolicyConfig(action_dim=4, octo=OctoConfig(d_model=64, num_heads=3))
    with pytest.raises(ConfigError, match=r"^policy: unknown policy 'flim'"):
        config_from_dict({"policy": "flim", "action_dim": 4})
    with pytest.raises(ConfigError, match=r"^action_dim: missing"):
        config_from_dict({"policy": "dp"})
    with pytest.raises(ConfigError, match=r"^hyperzero\.rank: must be an integer"):
        config_from_dict({"policy": "hyperzero", "action_dim": 4, "hyperzero": {"rank": 2.5}})
    with pytest.raises(ConfigError, match="a DISC hypernetwork setting"):
        policy_config("film", action_dim=4, num_steps=0)
    with pytest.raises(ConfigError, match="describes a 'film' policy, not DISC"):
        from disc_modules import DISCConfig

        DISCConfig.from_dict({"policy": "film", "action_dim": 4})


def test_a_directory_mixing_two_policies_is_refused(text_encoder, tmp_path):
    save_pretrained(policy_from_config(_config("film"), text_encoder), tmp_path / "film")
    save_pretrained(policy_from_config(_config("octo"), text_encoder), tmp_path / "octo")
    (tmp_path / "octo" / "config.json").write_text((tmp_path / "film" / "config.json").read_text())
    with pytest.raises(PolicyFileError, match="holds 'octo' weights but config.json describes"):
        load_pretrained(tmp_path / "octo", text_encoder)


@pytest.mark.parametrize("name", NAMES)
def test_a_single_policy_file_loads_as_every_policy(name, text_encoder, tmp_path):
    """A save_policy file (what the recipes write) rebuilds any policy from its config."""
    policy = build_policy(name, text_encoder, metaworld_obs_config(), 4, 8, "cpu", WIDTHS[name])
    path = save_policy(policy, tmp_path / "policy.safetensors", {"preset": "cpu"})
    loaded = load_pretrained(path, text_encoder)
    assert type(loaded) is type(policy)
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in policy.state_dict().items())
    assert loaded.policy_config == policy.policy_config
    # and it saves as a save_pretrained directory too
    save_pretrained(loaded, tmp_path / "new")
    assert load_pretrained(tmp_path / "new", text_encoder).policy_config == policy.policy_config


def test_a_policy_file_carries_the_config_that_rebuilds_it(text_encoder, tmp_path):
    """save_policy records the policy's config; loading builds from it, so a policy no
    preset describes (a target other than the preset's) round-trips too."""
    from dataclasses import replace

    from safetensors import safe_open
    from safetensors.torch import save_file

    from disc_modules.io import read_build

    config = _config("disc")
    config = replace(config, target=replace(config.target, hidden=48))
    policy = policy_from_config(config, text_encoder)
    path = save_policy(policy, tmp_path / "policy.safetensors", {"preset": "cpu"})
    assert read_build(path)["config"]["target"]["hidden"] == 48
    loaded = load_pretrained(path, text_encoder)
    assert loaded.policy_config == config
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in policy.state_dict().items())
    # a recorded config naming another policy than the file is refused
    with safe_open(str(path), "pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    record = json.loads(meta["disc_build"])
    record["config"] = {"policy": "film", "action_dim": 4}
    save_file(tensors, str(tmp_path / "edited.safetensors"), {"disc_build": json.dumps(record)})
    with pytest.raises(PolicyFileError, match="describes a 'film' policy, the file a 'disc' one"):
        read_build(tmp_path / "edited.safetensors")
    record["config"] = {"policy": "disc", "action_dim": 0}
    save_file(tensors, str(tmp_path / "bad.safetensors"), {"disc_build": json.dumps(record)})
    with pytest.raises(PolicyFileError, match="its recorded config: action_dim: must be >= 1"):
        read_build(tmp_path / "bad.safetensors")
