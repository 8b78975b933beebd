"""DISCConfig (one serializable config per policy), save_pretrained / from_pretrained, and
the packaged release checkpoints."""

import json
import subprocess
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from disc_modules import AugmentConfig, ConfigError, DISCConfig, DISCPolicy
from disc_modules.configuration import PRESET_NAMES
from disc_modules.experiments.make_release import SOURCES
from disc_modules.io import PolicyFileError
from disc_modules.keys import ACTION_CHUNK_KEY, INSTRUCTION_KEY, STATE_KEY
from disc_modules.presets import (
    PRESETS,
    build_disc_policy,
    libero_obs_config,
    metaworld_obs_config,
)
from disc_modules.release import RELEASES, release_dir

ROOT = Path(__file__).resolve().parent.parent
OBS = {
    "metaworld_state": (metaworld_obs_config, 4),
    "metaworld_pixels": (lambda: metaworld_obs_config(pixels=True), 4),
    "libero": (libero_obs_config, 7),  # two cameras, a state projection, AugmentConfig
}
#: a policy that builds in a fraction of a second
SMALL = {"d_model": 16, "num_heads": 2, "win_layers": 1, "num_steps": 1}


def small_config(**changes) -> DISCConfig:
    cfg = DISCConfig.from_preset("cpu", action_dim=4, horizon=2, **SMALL)
    return replace(cfg, **changes)


def observations(config: DISCConfig, instructions=("open the drawer", "push the puck")):
    gen = torch.Generator().manual_seed(0)
    n = len(instructions)
    return TensorDict(
        {
            INSTRUCTION_KEY: list(instructions),
            STATE_KEY: torch.randn(n, config.obs.state_dim, generator=gen),
        },
        batch_size=[n],
    )


def chunk_of(policy, td):
    with torch.no_grad():
        return policy(td.clone())[ACTION_CHUNK_KEY]


# ------------------------------------------------------------------------ the config
@pytest.mark.parametrize("obs", sorted(OBS))
@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_every_preset_round_trips_exactly(preset, obs):
    make_obs, action_dim = OBS[obs]
    cfg = DISCConfig.from_preset(preset, obs=make_obs(), action_dim=action_dim)
    data = cfg.to_dict()
    json.dumps(data, allow_nan=False)  # plain JSON
    again = DISCConfig.from_dict(json.loads(json.dumps(data)))
    assert again == cfg and again.to_dict() == data
    assert DISCConfig.from_json(cfg.to_json()) == cfg
    assert isinstance(again.obs.state_key, tuple) and isinstance(again.obs.image_keys, tuple)
    assert all(isinstance(k, tuple) for k in again.obs.image_keys)
    if obs == "libero":
        assert isinstance(again.obs.augment, AugmentConfig)
        assert isinstance(again.obs.augment.crop_scale, tuple)
    else:
        assert again.obs.augment is None


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_presets_are_derived_from_the_named_configs(preset):
    cfg = DISCConfig.from_preset(preset, action_dim=4)
    assert cfg.name == preset
    assert PRESETS[preset].hyper == cfg.hyper and PRESETS[preset].target == cfg.target
    cfg.hyper.d_model += 4  # a config is a copy: editing it leaves the preset alone
    assert PRESETS[preset].hyper != cfg.hyper


@pytest.mark.parametrize(
    "path, expected",
    [
        ("hyper.d_modle", "hyper.d_modle: unknown field (did you mean hyper.d_model?)"),
        ("obs.augment.crop_scalee", "obs.augment.crop_scalee: unknown field"),
        ("horizn", "horizn: unknown field (did you mean horizon?)"),
    ],
)
def test_an_unknown_field_is_named_by_its_dotted_path(path, expected):
    data = DISCConfig.from_preset("paper", obs=libero_obs_config(), action_dim=7).to_dict()
    node = data
    *parents, leaf = path.split(".")
    for part in parents:
        node = node[part]
    node[leaf] = 1
    with pytest.raises(ConfigError) as err:
        DISCConfig.from_dict(data)
    assert str(err.value).startswith(expected)


def test_a_missing_required_field_is_named():
    data = small_config().to_dict()
    del data["action_dim"]
    with pytest.raises(ConfigError, match="^action_dim: missing"):
        DISCConfig.from_dict(data)
    data = small_config().to_dict()
    del data["hyper"]["d_model"]  # a field with a default may be left out
    assert DISCConfig.from_dict(data).hyper.d_model == 128


@pytest.mark.parametrize(
    "path, value, message",
    [
        ("action_dim", 0, "action_dim: must be >= 1"),
        ("horizon", True, "horizon: must be an integer"),
        ("ensemble_decay", "-0.5", "ensemble_decay: must be a finite number"),
        ("hyper.d_model", 17, "hyper.d_model: 17 is not divisible by hyper.num_heads=2"),
        ("hyper.step_gate", "tanh", "hyper.step_gate: unknown gate 'tanh'; use one of"),
        ("hyper.task_dim", 512, "hyper.task_dim: 512 but the packaged text encoder"),
        ("hyper.win_layers", 10**9, "hyper.win_layers: 1000000000 is out of range"),
        ("hyper.share_steps", 1, "hyper.share_steps: must be true or false"),
        ("hyper.dropout", 1.0, "hyper.dropout: must be < 1"),
        ("target.activation", "tanh", "target.activation: unknown activation 'tanh'"),
        ("obs.groups", 3, "obs.groups: 3 does not divide"),
        ("obs.state_key", [], "obs.state_key: must be a TensorDict key"),
        ("obs.augment", {"hue": 0.9}, "obs.augment.hue: 0.9 is out of range"),
        ("text.max_length", -1, "text.max_length: must be >= 1"),
    ],
)
def test_a_bad_value_is_refused_naming_the_field(path, value, message):
    data = small_config().to_dict()
    *parents, leaf = path.split(".")
    node = data
    for part in parents:
        node = node[part]
    node[leaf] = value
    with pytest.raises(ConfigError) as err:
        DISCConfig.from_dict(data)
    assert str(err.value).startswith(message), err.value


def test_json_with_nan_or_garbage_is_refused():
    text = small_config().to_json().replace('"ensemble_decay": -0.5', '"ensemble_decay": NaN')
    with pytest.raises(ConfigError, match="NaN"):
        DISCConfig.from_json(text)
    with pytest.raises(ConfigError, match="not valid JSON"):
        DISCConfig.from_json("{")
    with pytest.raises(ConfigError, match="unknown preset|Unknown preset"):
        DISCConfig.from_preset("huge", action_dim=4)
    with pytest.raises(ConfigError, match=r"hyper\.num_step: unknown field"):
        DISCConfig.from_preset("cpu", action_dim=4, num_step=0)


def test_configuration_imports_only_core_modules():
    code = (
        "import sys, disc_modules.configuration; "
        "print(' '.join(m for m in sys.modules if m.startswith('disc_modules')))"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    banned = ("data", "envs", "train", "evaluate", "adapt", "stats", "report", "provenance")
    bad = [m for m in loaded if m.split(".")[1:2] and m.split(".")[1].startswith(banned)]
    assert "disc_modules.configuration" in loaded and not bad, bad
    assert not any(m.startswith(("disc_modules.experiments.cli", "recipes")) for m in loaded)


# -------------------------------------------------------------------- from_config
@pytest.mark.parametrize(
    "preset, obs, overrides",
    [
        ("paper", "libero", {}),
        ("cpu", "metaworld_state", {}),
        ("cpu", "metaworld_state", {"num_steps": 0}),
        ("cpu_g4", "metaworld_pixels", {}),
    ],
)
def test_from_config_builds_what_build_disc_policy_builds(text_encoder, preset, obs, overrides):
    make_obs, action_dim = OBS[obs]
    cfg = DISCConfig.from_preset(preset, obs=make_obs(), action_dim=action_dim, **overrides)
    with torch.device("meta"), warnings.catch_warnings():  # shapes only: nothing allocated
        warnings.simplefilter("ignore")
        mine = DISCPolicy.from_config(cfg, text_encoder)
        theirs = build_disc_policy(preset, text_encoder, make_obs(), action_dim, **overrides)

    def count(p):
        return sum(t.numel() for t in p.parameters())

    assert count(mine) == count(theirs) > 0
    shapes = {k: v.shape for k, v in mine.state_dict().items()}
    assert shapes == {k: v.shape for k, v in theirs.state_dict().items()}
    assert mine.config == cfg
    assert theirs.config == replace(cfg, name="disc")  # build records its config too


def test_the_text_encoder_must_fit_the_config(text_encoder):
    class Narrow:  # stands in for another encoder; from_config refuses it before using it
        feature_dim, max_length, name = 32, 32, "narrow"

    cfg = small_config(text=replace(small_config().text, model="narrow"))
    with pytest.raises(ConfigError, match=r"^hyper\.task_dim: 384 .* 32-dim tokens"):
        DISCPolicy.from_config(cfg, Narrow())
    cfg = small_config(text=replace(small_config().text, max_length=16))
    with pytest.raises(ConfigError, match=r"^text\.max_length: 16"):
        DISCPolicy.from_config(cfg, text_encoder)


# ------------------------------------------------------ save_pretrained / from_pretrained
@pytest.fixture()
def saved(text_encoder, tmp_path):
    policy = DISCPolicy.from_config(small_config(name="tiny"), text_encoder)
    policy.obs_encoder.set_state_stats(torch.randn(39), torch.rand(39) + 0.5)
    out = policy.save_pretrained(tmp_path / "tiny")
    return policy, out


def test_save_pretrained_then_from_pretrained_acts_identically(text_encoder, saved):
    policy, out = saved
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "model.safetensors"]
    again = DISCPolicy.from_pretrained(out, text_encoder)
    assert not again.training and again.config == policy.config
    td = observations(policy.config)
    policy.eval()
    assert torch.equal(chunk_of(again, td), chunk_of(policy, td))
    for key, value in policy.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key


def test_a_tampered_config_is_refused_before_anything_is_allocated(
    text_encoder, saved, monkeypatch
):
    _, out = saved
    data = json.loads((out / "config.json").read_text())
    data["target"]["hidden"] = 4096
    (out / "config.json").write_text(json.dumps(data))
    built_on = []
    real = DISCPolicy.from_config.__func__

    def spy(cls, config, text=None):
        built_on.append(torch.empty(0).device.type)
        return real(cls, config, text)

    monkeypatch.setattr(DISCPolicy, "from_config", classmethod(spy))
    with pytest.raises(
        PolicyFileError, match=r"do not fit the architecture .*config\.json describes"
    ):
        DISCPolicy.from_pretrained(out, text_encoder)
    assert built_on == ["meta"]  # only the shape-checking skeleton was built
    data["target"]["hidden"] = 10**9
    (out / "config.json").write_text(json.dumps(data))
    with pytest.raises(PolicyFileError, match=r"target\.hidden: .* out of range"):
        DISCPolicy.from_pretrained(out, text_encoder)
    data["target"] = {"hidden": 256, "depth": 4, "activation": "relu", "evil": 1}
    (out / "config.json").write_text(json.dumps(data))
    with pytest.raises(PolicyFileError, match=r"target\.evil: unknown field"):
        DISCPolicy.from_pretrained(out, text_encoder)
    assert built_on == ["meta"]


def test_another_text_encoder_than_the_trained_one_is_refused(text_encoder, saved):
    _, out = saved

    class Other:
        feature_dim, max_length, name = 384, 32, "other"
        fingerprint = dict(text_encoder.fingerprint, weights_sha256="0" * 64)

    with pytest.raises(PolicyFileError, match="another text encoder"):
        DISCPolicy.from_pretrained(out, Other())


def test_save_pretrained_refuses_a_config_that_no_longer_fits(saved, tmp_path):
    policy, _ = saved
    policy.config.target.hidden = 128
    with pytest.raises(ConfigError, match="no longer describes"):
        policy.save_pretrained(tmp_path / "edited")
    policy.config = None
    with pytest.raises(ValueError, match="io.save_policy"):
        policy.save_pretrained(tmp_path / "none")
    assert not (tmp_path / "edited").exists() and not (tmp_path / "none").exists()


def test_from_pretrained_names_what_it_accepts(tmp_path, saved):
    with pytest.raises(FileNotFoundError, match="release name"):
        DISCPolicy.from_pretrained("no-such-release")
    _, out = saved
    with pytest.raises(PolicyFileError, match="pass the directory"):
        DISCPolicy.from_pretrained(out / "model.safetensors")


# ------------------------------------------------------------------------- releases
@pytest.mark.parametrize("name", sorted(RELEASES))
def test_a_release_loads_by_name_and_gives_finite_actions(text_encoder, name):
    policy = DISCPolicy.from_pretrained(name, text_encoder)
    assert policy.config.name == name and not policy.training
    assert (release_dir(name) / "README.md").is_file()
    # a state near the training data's (its normalisation statistics are in the weights)
    enc = policy.obs_encoder
    td = observations(policy.config)
    td[STATE_KEY] = enc.state_mean + 0.5 * enc.state_std * td[STATE_KEY]
    chunk = chunk_of(policy, td)
    assert chunk.shape == (2, policy.config.horizon, 4) and torch.isfinite(chunk).all()
    assert chunk.abs().max() < 3  # the experts' actions lie in [-1, 1]


def test_a_release_loads_with_the_packaged_text_encoder_by_default():
    policy = DISCPolicy.from_pretrained("shared-scene-state")
    assert policy.config.obs.state_dim == 59 and policy.config.hyper.num_steps == 0


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_an_old_format_file_loads_as_its_release(text_encoder, name):
    source = ROOT / SOURCES[name].policy
    if not source.is_file():
        pytest.skip(f"{SOURCES[name].policy} is not in this checkout")
    old = DISCPolicy.from_pretrained(source, text_encoder)
    new = DISCPolicy.from_pretrained(name, text_encoder)
    assert old.config == replace(new.config, name="disc")
    for key, value in new.state_dict().items():
        assert torch.equal(old.state_dict()[key], value), key
    td = observations(new.config)
    assert torch.equal(chunk_of(old, td), chunk_of(new, td))


def test_the_releases_are_package_data_within_budget():
    size = sum(f.stat().st_size for name in RELEASES for f in release_dir(name).iterdir())
    assert size <= 15e6, size
    for name in RELEASES:
        assert sorted(f.name for f in release_dir(name).iterdir()) == [
            "README.md",
            "config.json",
            "model.safetensors",
        ]
    package_data = [
        line
        for line in (ROOT / "pyproject.toml").read_text().splitlines()
        if line.startswith("disc_modules = [")
    ]
    assert len(package_data) == 1 and '"release/*/*"' in package_data[0]


def test_a_save_policy_file_written_now_loads_as_the_release(text_encoder, tmp_path):
    """The single-file format (io.save_policy, what the recipes write) of a release."""
    from disc_modules.io import read_build, save_policy

    new = DISCPolicy.from_pretrained("shared-scene-state", text_encoder)
    labels = {"preset": "cpu", "instruction_style": "natural", "train_seed": 1}
    path = save_policy(new, tmp_path / "policy.safetensors", labels)
    old = DISCPolicy.from_pretrained(path, text_encoder)
    assert old.config == new.config and not old.training  # the file records its config
    td = observations(new.config)
    assert torch.equal(chunk_of(old, td), chunk_of(new, td))
    build = read_build(path)
    assert build["train_seed"] == 1 and build["text_pooling"] == new.config.text.pooling
