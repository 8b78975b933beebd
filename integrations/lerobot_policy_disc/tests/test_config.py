"""The config is registered as "disc", LeRobot's factories find the plugin, bad layouts fail clearly."""

import pytest
from conftest import TINY, tiny_config
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors

from lerobot_policy_disc import DISCConfig
from lerobot_policy_disc.modeling_disc import DISCPolicy


def test_registered_and_found_by_lerobot_factories():
    assert PreTrainedConfig.get_choice_class("disc") is DISCConfig
    config = make_policy_config("disc", device="cpu")
    assert isinstance(config, DISCConfig) and config.type == "disc"
    assert get_policy_class("disc") is DISCPolicy
    pre, post = make_pre_post_processors(tiny_config(), dataset_stats=None)
    assert pre.name == "policy_preprocessor" and post.name == "policy_postprocessor"


def test_chunk_and_presets():
    config = tiny_config(horizon=5)
    assert config.action_delta_indices == [0, 1, 2, 3, 4]
    assert config.observation_delta_indices is None and config.reward_delta_indices is None
    optim = config.get_optimizer_preset()
    assert optim.lr == 5e-4 and optim.weight_decay == 1e-4 and optim.grad_clip_norm == 1.0
    assert config.get_scheduler_preset().num_warmup_steps == 500
    config.validate_features()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"inputs": {"observation.environment_state": PolicyFeature(FeatureType.ENV, (4,))}},
            "observation.environment_state",
        ),
        (
            {"inputs": {"observation.images.top": PolicyFeature(FeatureType.VISUAL, (1, 8, 8))}},
            r"\(3, H, W\)",
        ),
        ({"inputs": {"observation.velocity": PolicyFeature(FeatureType.STATE, (2,))}}, "velocity"),
        ({"state": PolicyFeature(FeatureType.STATE, (2, 3))}, "vector"),
        (
            {"inputs": {"observation.pixels": PolicyFeature(FeatureType.VISUAL, (3, 8, 8))}},
            "observation.pixels",
        ),
        (
            {
                "inputs": {
                    "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 8, 8)),
                    "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 8, 8)),
                }
            },
            "same camera",
        ),
        ({"no_inputs": True}, "at least one input"),
        ({"outputs": {"action.gripper": PolicyFeature(FeatureType.ACTION, (1,))}}, "exactly one"),
    ],
    ids=[
        "env_state",
        "grey_image",
        "extra_state",
        "matrix_state",
        "odd_camera_name",
        "camera_twice",
        "no_input",
        "two_outputs",
    ],
)
def test_unsupported_layouts_raise_clear_errors(change, message):
    config = tiny_config()
    if "state" in change:
        config.input_features["observation.state"] = change["state"]
    if change.get("no_inputs"):
        config.input_features = {}
    config.input_features.update(change.get("inputs", {}))
    config.output_features.update(change.get("outputs", {}))
    with pytest.raises(ValueError, match=message):
        config.validate_features()
    with pytest.raises(ValueError, match=message):
        DISCPolicy(config)


@pytest.mark.parametrize(
    ("field", "value"),
    [("preset", "huge"), ("horizon", 0), ("n_obs_steps", 2), ("chunk_mode", "x")],
)
def test_bad_settings_raise(field, value):
    with pytest.raises(ValueError, match=field):
        tiny_config(**{field: value})


def test_the_plugin_config_is_a_view_of_the_library_config():
    """The policy is built from the library's DISCConfig; a bad value is refused by it."""
    from disc_modules import ConfigError

    from lerobot_policy_disc.modeling_disc import library_config

    config = tiny_config(num_steps=0, ensemble_decay=-0.5)
    library = library_config(config)
    assert library.hyper.num_steps == 0 and library.hyper.d_model == config.d_model
    assert (library.action_dim, library.horizon, library.ensemble_decay) == (
        3,
        config.horizon,
        -0.5,
    )
    assert library.obs.state_dim == 6 and library.target.hidden == config.target_hidden
    assert DISCPolicy(config).model.config == library
    with pytest.raises(
        ConfigError, match=r"^hyper\.d_model: 30 is not divisible by hyper\.num_heads"
    ):
        library_config(tiny_config(d_model=30, num_heads=4))


def test_the_defaults_are_the_librarys():
    """One rule for every entry point: the plugin trains and acts with the library's
    measured defaults (TrainConfig's optimiser and schedule, DISCConfig's ensembling)."""
    from disc_modules import DISCConfig as LibraryConfig
    from disc_modules.experiments.train.trainer import TrainConfig

    config = tiny_config()
    library = TrainConfig()
    assert config.optimizer_lr == library.lr
    assert config.optimizer_weight_decay == library.weight_decay
    assert config.optimizer_grad_clip_norm == library.grad_clip
    assert config.scheduler_warmup_steps == library.warmup_steps
    assert config.ensemble_decay == LibraryConfig.from_preset("cpu", action_dim=3).ensemble_decay


def test_a_whole_library_config_is_the_model(tmp_path):
    """--policy.library_config wraps a library DISCConfig: it is the model (features give
    the observation keys and action width), and checkpoints carry it."""
    from disc_modules import DISCConfig as LibraryConfig
    from disc_modules.presets import metaworld_obs_config

    from lerobot_policy_disc.modeling_disc import library_config

    library = LibraryConfig.from_preset(
        "cpu", action_dim=4, obs=metaworld_obs_config(), horizon=4, ensemble_decay=0.1,
        d_model=16, num_heads=2, win_layers=1, num_steps=0,
    )  # fmt: skip
    path = tmp_path / "config.json"
    path.write_text(library.to_json())
    no_shortcuts = {name: None for name in TINY}
    config = tiny_config(library_config=str(path), **no_shortcuts)
    assert (config.horizon, config.ensemble_decay, config.library_config) == (4, 0.1, None)
    built = library_config(config)
    assert built.hyper == library.hyper and built.target == library.target
    assert (built.action_dim, built.obs.state_dim) == (3, 6)  # from the features
    policy = DISCPolicy(config)
    assert policy.model.config == built and policy.model.hyper.num_steps == 0
    # a checkpoint's config.json carries the library config, not the path
    policy.save_pretrained(tmp_path / "ckpt")
    again = DISCPolicy.from_pretrained(str(tmp_path / "ckpt"), local_files_only=True)
    assert again.config.library == config.library and again.model.config == built
    # a release's config by name
    release = tiny_config(library_config="metaworld-ml45-state", **no_shortcuts)
    assert release.library["hyper"]["rows_per_token"] == 4
    with pytest.raises(ValueError, match=r"drop --policy\.d_model"):
        tiny_config(library_config=str(path), **{**no_shortcuts, "d_model": 16})


def test_the_refinement_default_is_the_librarys_rule(tmp_path):
    """Unset, T is the library's one rule (WIN only at the CPU presets, the authors' T = 1
    at paper), saved as a number; a checkpoint saved before the rule (``None``) still
    builds the preset's T = 1 it trained."""
    import json

    from disc_modules.presets import PRESETS, default_num_steps

    from lerobot_policy_disc.configuration_disc import LIBRARY_DEFAULT_NUM_STEPS
    from lerobot_policy_disc.modeling_disc import library_config

    assert DISCConfig().num_steps == default_num_steps("cpu") == 0
    assert DISCConfig(preset="paper").num_steps == default_num_steps("paper") == 1
    config = tiny_config(num_steps=LIBRARY_DEFAULT_NUM_STEPS)
    assert config.num_steps == 0 and library_config(config).hyper.num_steps == 0
    policy = DISCPolicy(config)
    policy.save_pretrained(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["num_steps"] == 0
    old = tiny_config(num_steps=None)  # how an unset field was saved before the rule
    assert library_config(old).hyper.num_steps == PRESETS["cpu"].hyper.num_steps == 1
