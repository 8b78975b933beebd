"""DISCConfig: one serializable description of a DISC policy.

A :class:`DISCConfig` holds everything that fixes a DISC policy's architecture and how
it is run: the frozen text encoder, the observation encoder, the hypernetwork, the
generated target MLP, the action chunk shape and the temporal-ensembling decay used at
evaluation. It is plain data (nested dataclasses of numbers, strings and tuples), turns
into JSON and back exactly (:meth:`DISCConfig.to_json` / :meth:`DISCConfig.from_json`),
and is what :meth:`disc_modules.policy.DISCPolicy.from_config` builds and
``save_pretrained`` writes as ``config.json``.

The named presets (``paper``, ``cpu``, ``cpu_g4``) are defined here
(:data:`PRESET_NAMES`, :func:`preset_sizes`) and become configs with
:meth:`DISCConfig.from_preset`; :data:`disc_modules.presets.PRESETS` is derived from
them.

This module is core: it imports no data, environment, training or evaluation code.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import json
import math
from dataclasses import MISSING, dataclass, field, fields

from torch import nn

from disc_modules.augment import AugmentConfig
from disc_modules.hyper.meta_update import STEP_GATES
from disc_modules.hyper.policy import HyperConfig
from disc_modules.language import TEXT_POOLINGS, TextEncoderConfig
from disc_modules.vision import ObsEncoderConfig

__all__ = [
    "ConfigError",
    "DISCConfig",
    "TargetMLPConfig",
    "ACTIVATIONS",
    "PRESET_NAMES",
    "preset_sizes",
    "PACKAGED_TEXT_DIM",
    "POLICY_CONFIGS",
    "register_policy_config",
    "config_class",
    "config_from_dict",
    "config_from_json",
    "register_nested",
    "validate_text_config",
    "validate_obs_config",
    "check_text_encoder",
]

#: width of the packaged all-MiniLM-L6-v2 token features (``TextEncoderConfig.model=None``)
PACKAGED_TEXT_DIM = 384
#: no integer setting of a policy of this library comes near this; a larger one is a
#: corrupt or crafted config (the same bound as :mod:`disc_modules.io`'s build records)
_MAX_INT = 1 << 16
#: ResNet-18's narrowest GroupNorm has 64 channels: ``obs.groups`` must divide them
_RESNET_MIN_CHANNELS = 64


class ConfigError(ValueError):
    """A :class:`DISCConfig` (or a dict / JSON of one) that does not describe a valid policy.

    The message starts with the field's dotted path (``hyper.d_model``) and says how to
    fix it.

    Examples:
        >>> from disc_modules.configuration import ConfigError, DISCConfig
        >>> DISCConfig.from_preset("cpu", action_dim=4, d_model=62)
        Traceback (most recent call last):
          ...
        disc_modules.configuration.ConfigError: hyper.d_model: 62 is not divisible by hyper.num_heads=4; choose a multiple of num_heads.
        >>> try:
        ...     DISCConfig.from_preset("gpu", action_dim=4)
        ... except ValueError as err:  # a ConfigError is a ValueError
        ...     print(type(err).__name__, err)
        ConfigError Unknown preset 'gpu'; choose one of ['paper', 'cpu', 'cpu_g4'].
    """


@dataclass
class TargetMLPConfig:
    """The generated target policy: a plain MLP.

    Attributes:
        hidden: width of every hidden layer (paper: 320).
        depth: number of Linear layers (paper: 5, i.e. 4 hidden layers).
        activation: ``"relu"`` (paper), ``"gelu"`` or ``"silu"``.

    Examples:
        >>> from disc_modules.configuration import DISCConfig, TargetMLPConfig
        >>> from disc_modules.policy import make_target_mlp
        >>> small = TargetMLPConfig(hidden=32, depth=3, activation="gelu")
        >>> DISCConfig.from_preset("cpu_g4", action_dim=4, target=small).target
        TargetMLPConfig(hidden=32, depth=3, activation='gelu')
        >>> make_target_mlp(39, 4 * 8, small)  # 39 state features -> a chunk of 8 x 4 actions
        Sequential(
          (0): Linear(in_features=39, out_features=32, bias=True)
          (1): GELU(approximate='none')
          (2): Linear(in_features=32, out_features=32, bias=True)
          (3): GELU(approximate='none')
          (4): Linear(in_features=32, out_features=32, bias=True)
        )
        >>> DISCConfig.from_preset("cpu", action_dim=4, target=TargetMLPConfig(activation="tanh"))
        Traceback (most recent call last):
          ...
        disc_modules.configuration.ConfigError: target.activation: unknown activation 'tanh'; use one of ['gelu', 'relu', 'silu'].
    """

    hidden: int = 320
    depth: int = 5
    activation: str = "relu"


#: the activations a :class:`TargetMLPConfig` may name
ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "gelu": nn.GELU, "silu": nn.SiLU}


# ------------------------------------------------------------------------ presets
_PRESETS: dict[str, tuple[HyperConfig, TargetMLPConfig]] = {
    # The authors' released configuration: d = 128, 4 heads, WIN = 4-layer
    # transformer decoder, T = 1, target 5 x Linear with hidden 320.
    "paper": (
        HyperConfig(d_model=128, num_heads=4, win_layers=4, num_steps=1),
        TargetMLPConfig(320, 5),
    ),
    # Runs BC on Meta-World states on 2 CPU cores: narrower tokens, a 2-layer
    # cross-attention-only WIN (no self-attention over the ~800 row queries).
    "cpu": (
        HyperConfig(d_model=64, num_heads=4, win_layers=2, num_steps=1, win_self_attention=False),
        TargetMLPConfig(256, 4),
    ),
    # `cpu` with four parameter rows per token: the simulators attend over a
    # quarter of the row tokens (1/16 of the attention between hidden layers,
    # 1/4 over the 39 input tokens). d = 60 and a 1-layer WIN
    # pay for the slot projections: 1,164,834 trainable against `cpu`'s
    # 1,161,274, and every baseline's matched width is the same for both
    # (python -m disc_modules.policies --preset cpu_g4; docs/architecture.md).
    "cpu_g4": (
        HyperConfig(
            d_model=60,
            num_heads=4,
            win_layers=1,
            num_steps=1,
            win_self_attention=False,
            rows_per_token=4,
        ),
        TargetMLPConfig(256, 4),
    ),
}

#: the preset names, in the order the docs list them
PRESET_NAMES: tuple[str, ...] = tuple(_PRESETS)


def preset_sizes(name: str) -> tuple[HyperConfig, TargetMLPConfig]:
    """Copies of the hypernetwork and target settings of preset ``name``.

    Raises:
        ConfigError: ``name`` is not one of :data:`PRESET_NAMES`.
    """
    if name not in _PRESETS:
        raise ConfigError(f"Unknown preset {name!r}; choose one of {list(PRESET_NAMES)}.")
    hyper, target = _PRESETS[name]
    return copy.deepcopy(hyper), copy.deepcopy(target)


# --------------------------------------------------------------------- the config
@dataclass(kw_only=True)
class DISCConfig:
    """Everything that rebuilds a DISC policy, as plain data.

    All fields are keyword-only. With only ``action_dim`` given, the config is the
    ``paper`` preset on Meta-World states (the defaults of the nested configs); most
    configs start from a preset instead (:meth:`from_preset`).

    Attributes:
        text: the frozen text encoder (``model=None``: the packaged all-MiniLM-L6-v2,
            384-dim tokens, offline).
        obs: the observation encoder (cameras, state key and width). Its
            ``pretrained_weights`` path only says where a backbone started from:
            loading a saved policy never opens it (every weight is in the weights file).
        hyper: the hypernetwork. ``hyper.task_dim`` must equal the text encoder's token
            width: checked here for the packaged encoder (384), and by
            :meth:`~disc_modules.policy.DISCPolicy.from_config` against the loaded
            encoder for any other (e.g. 512 for t5-small).
        target: the generated MLP.
        action_dim: A, the action width (4 on Meta-World, 7 on LIBERO).
        horizon: H, the action chunk length (paper: 8).
        ensemble_decay: the temporal-ensembling weight exponent used at evaluation
            (:class:`disc_modules.ensemble.TemporalEnsemble`: weights
            ``exp(-decay * i)``, ``i = 0`` the oldest prediction). ``-0.5`` (weight the
            newest chunk) is what the recipes use and what every committed result was
            evaluated with; ACT's and the authors' ``0.01``, still ``TemporalEnsemble``'s
            and ``EvalConfig``'s own default, averages Meta-World's cyclic handle experts
            to zero (docs/metaworld.md). It changes no weight.
        name: a label for the policy (:meth:`from_preset`: the preset's name; a
            release: its release name). Nothing is built from it.

    Raises:
        ConfigError: a field outside its range, of the wrong type, or inconsistent
            with another (the message names the field and the fix).

    Examples:
        >>> from disc_modules import DISCConfig
        >>> from disc_modules.presets import metaworld_obs_config
        >>> cfg = DISCConfig.from_preset("cpu_g4", obs=metaworld_obs_config(), action_dim=4)
        >>> cfg.hyper.rows_per_token, cfg.target.hidden, cfg.ensemble_decay
        (4, 256, -0.5)
        >>> cfg.to_dict()["obs"]["state_key"]
        ['observation', 'state']
        >>> DISCConfig.from_json(cfg.to_json()) == cfg
        True
        >>> bad = cfg.to_dict()
        >>> bad["hyper"]["d_modle"] = 64
        >>> DISCConfig.from_dict(bad)
        Traceback (most recent call last):
          ...
        disc_modules.configuration.ConfigError: hyper.d_modle: unknown field (did you mean hyper.d_model?); remove it: HyperConfig has no such setting.
        >>> DISCConfig.from_preset("cpu", action_dim=0)
        Traceback (most recent call last):
          ...
        disc_modules.configuration.ConfigError: action_dim: must be >= 1, got 0; set action_dim to the width of the environment's actions (4 on Meta-World, 7 on LIBERO).
    """

    text: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    obs: ObsEncoderConfig = field(default_factory=ObsEncoderConfig)
    hyper: HyperConfig = field(default_factory=HyperConfig)
    target: TargetMLPConfig = field(default_factory=TargetMLPConfig)
    action_dim: int
    horizon: int = 8
    ensemble_decay: float = -0.5
    name: str = "disc"

    def __post_init__(self):
        self.validate()

    # ---------------------------------------------------------------- validation
    def validate(self) -> DISCConfig:
        """Check every field (the nested configs are mutable: call again after editing).

        Returns:
            ``self``.

        Raises:
            ConfigError: the first invalid field, named by its dotted path.
        """
        _string(self.name, "name", "give the policy a non-empty label, e.g. name='disc'")
        _integer(
            self.action_dim,
            "action_dim",
            fix="set action_dim to the width of the environment's actions "
            "(4 on Meta-World, 7 on LIBERO)",
        )
        _integer(self.horizon, "horizon", fix="set horizon to the action chunk length (paper: 8)")
        _real(self.ensemble_decay, "ensemble_decay", "e.g. -0.5 (the recipes') or 0.01 (ACT's)")
        self._validate_text()
        self._validate_obs()
        self._validate_hyper()
        self._validate_target()
        return self

    def _validate_text(self) -> None:
        validate_text_config(self.text, "text")

    def _validate_obs(self) -> None:
        validate_obs_config(self.obs, "obs")

    def _validate_hyper(self) -> None:
        h = _instance(self.hyper, HyperConfig, "hyper")
        _integer(h.task_dim, "hyper.task_dim", fix="the text encoder's token width")
        _integer(h.d_model, "hyper.d_model", fix="token width (paper: 128)")
        _integer(h.num_heads, "hyper.num_heads", fix="attention heads (paper: 4)")
        _integer(h.win_layers, "hyper.win_layers", fix="WIN layers (paper: 4)")
        _integer(h.num_steps, "hyper.num_steps", low=0, fix="refinement steps T (0 = WIN only)")
        _integer(h.ffn_mult, "hyper.ffn_mult", fix="feed-forward width in multiples of d (2)")
        _integer(h.rows_per_token, "hyper.rows_per_token", fix="1 (paper) or 4 (cpu_g4)")
        if h.d_model % h.num_heads:
            _fail(
                "hyper.d_model",
                f"{h.d_model} is not divisible by hyper.num_heads={h.num_heads}",
                "choose a multiple of num_heads",
            )
        _boolean(h.share_steps, "hyper.share_steps")
        _boolean(h.win_self_attention, "hyper.win_self_attention")
        for name in ("step_size_max", "step_size_min"):
            value = _real(getattr(h, name), f"hyper.{name}", "a positive step size (1e-2, 1e-4)")
            if value <= 0:
                _fail(f"hyper.{name}", f"must be > 0, got {value}", "e.g. 1e-2 and 1e-4")
        if h.step_gate not in STEP_GATES:
            _fail(
                "hyper.step_gate",
                f"unknown gate {h.step_gate!r}",
                f"use one of {list(STEP_GATES)}",
            )
        _real(h.win_init_scale, "hyper.win_init_scale", "0 or more (0.1)", low=0.0)
        dropout = _real(h.dropout, "hyper.dropout", "in [0, 1)", low=0.0)
        if dropout >= 1:
            _fail("hyper.dropout", f"must be < 1, got {dropout}", "use a value in [0, 1)")
        if self.text.model is None and h.task_dim != PACKAGED_TEXT_DIM:
            _fail(
                "hyper.task_dim",
                f"{h.task_dim} but the packaged text encoder (text.model=None, "
                f"all-MiniLM-L6-v2) gives {PACKAGED_TEXT_DIM}-dim tokens",
                f"set hyper.task_dim={PACKAGED_TEXT_DIM}, or name another encoder in "
                "text.model with its width in hyper.task_dim",
            )

    def _validate_target(self) -> None:
        t = _instance(self.target, TargetMLPConfig, "target")
        _integer(t.hidden, "target.hidden", fix="hidden width (paper: 320)")
        _integer(t.depth, "target.depth", fix="Linear layers (paper: 5)")
        if t.activation not in ACTIVATIONS:
            _fail(
                "target.activation",
                f"unknown activation {t.activation!r}",
                f"use one of {sorted(ACTIVATIONS)}",
            )

    # ------------------------------------------------------------- serialization
    def to_dict(self) -> dict:
        """The config as JSON-ready nested dicts (tuples become lists).

        :meth:`from_dict` of the result equals ``self``.
        """
        self.validate()
        return _jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict) -> DISCConfig:
        """Rebuild a config from :meth:`to_dict` output (or parsed JSON of it).

        Lists become tuples again (every sequence in a config is a tuple), nested dicts
        become their dataclasses (``obs.augment`` may be ``null``). A field left out
        takes its default (configs stay readable when a field is added); a field
        without a default (``action_dim``) must be there.

        A ``"policy"`` entry (what ``save_pretrained`` writes into config.json) must
        say ``"disc"``; a baseline's config is read by
        :func:`disc_modules.policy_configs.config_from_dict`.

        Raises:
            ConfigError: an unknown field (named by its dotted path, e.g.
                ``hyper.d_modle``), a missing required field, or an invalid value.
        """
        if isinstance(data, dict) and "policy" in data:
            data = dict(data)
            name = data.pop("policy")
            if name != "disc":
                _fail(
                    "policy",
                    f"this config describes a {name!r} policy, not DISC",
                    "load it with disc_modules.load_pretrained, or read it with config_from_dict",
                )
        return cls(**_read_fields(cls, data, ""))

    def to_json(self, indent: int | None = 2) -> str:
        """:meth:`to_dict` as JSON text (what ``save_pretrained`` writes as config.json)."""
        return json.dumps(self.to_dict(), indent=indent) + "\n"

    @classmethod
    def from_json(cls, text: str) -> DISCConfig:
        """Parse :meth:`to_json` output (plain ``json``, no code runs; NaN is refused).

        Raises:
            ConfigError: not JSON, or not a valid config (see :meth:`from_dict`).
        """
        return cls.from_dict(_parse_json(text))

    # ------------------------------------------------------------------- presets
    @classmethod
    def from_preset(
        cls,
        preset: str,
        *,
        action_dim: int,
        obs: ObsEncoderConfig | None = None,
        horizon: int = 8,
        text: TextEncoderConfig | None = None,
        target: TargetMLPConfig | None = None,
        ensemble_decay: float = -0.5,
        name: str | None = None,
        **hyper_overrides,
    ) -> DISCConfig:
        """The config of a named preset (``paper``, ``cpu``, ``cpu_g4``).

        Args:
            preset: one of :data:`PRESET_NAMES`.
            action_dim: the action width.
            obs: the observation encoder (default: Meta-World states, 39 wide); see
                :func:`disc_modules.presets.metaworld_obs_config` and
                :func:`~disc_modules.presets.libero_obs_config`.
            horizon: the chunk length.
            text: the text encoder (default: the packaged MiniLM). Another encoder's
                width goes in ``task_dim=`` (e.g. 512 for t5-small).
            target: replaces the preset's target MLP.
            ensemble_decay: see the class attributes.
            name: the config's label (default: the preset's name).
            **hyper_overrides: :class:`~disc_modules.hyper.policy.HyperConfig` fields to
                change (e.g. ``num_steps=0`` for WIN only, as ``build_disc_policy``).

        Raises:
            ConfigError: an unknown preset or override, or an invalid result.
        """
        hyper, preset_target = preset_sizes(preset)
        known = {f.name for f in fields(HyperConfig)}
        for key in hyper_overrides:
            if key not in known:
                _unknown(f"hyper.{key}", key, known, "HyperConfig")
        return cls(
            text=text if text is not None else TextEncoderConfig(),
            obs=obs if obs is not None else ObsEncoderConfig(),
            hyper=dataclasses.replace(hyper, **hyper_overrides),
            target=target if target is not None else preset_target,
            action_dim=action_dim,
            horizon=horizon,
            ensemble_decay=ensemble_decay,
            name=preset if name is None else name,
        )


# ------------------------------------------------------------- the registry
#: every registered config class, by policy name (:func:`register_policy_config`)
POLICY_CONFIGS: dict[str, type] = {}


def register_policy_config(name: str):
    """Class decorator: register a policy config under ``name`` (its ``policy`` attribute).

    Raises:
        ValueError: ``name`` is registered already.
    """

    def register(cls):
        if name in POLICY_CONFIGS:
            raise ValueError(f"A policy config named {name!r} is registered already.")
        cls.policy = name
        POLICY_CONFIGS[name] = cls
        return cls

    return register


def config_class(name: str) -> type:
    """The registered config class of policy ``name``.

    Raises:
        ConfigError: no policy of that name.
    """
    if name not in POLICY_CONFIGS:
        raise ConfigError(
            f"policy: unknown policy {name!r}; choose one of {', '.join(POLICY_CONFIGS)} "
            "(or register a config with register_policy_config)."
        )
    return POLICY_CONFIGS[name]


def config_from_dict(data: dict):
    """A config of any registered policy from a dict with its ``"policy"`` name.

    ``data`` is what ``save_pretrained`` writes as
    ``config.json``: the config's :meth:`to_dict` plus ``"policy": name``. Without a
    ``"policy"`` entry it is a DISC config (the release files of the first format).

    Raises:
        ConfigError: an unknown policy name, or an invalid config.
    """
    if not isinstance(data, dict):
        _fail("the config", f"must be a JSON object, got {type(data).__name__}", "")
    data = dict(data)
    name = data.pop("policy", "disc")
    return config_class(name).from_dict(data)


def config_from_json(text: str):
    """:func:`config_from_dict` of JSON text (plain ``json``; NaN is refused)."""
    return config_from_dict(_parse_json(text))


# ------------------------------------------------------ shared validation
def validate_text_config(t, path: str = "text") -> None:
    """Check a :class:`~disc_modules.language.TextEncoderConfig` (``path``: its field name)."""
    t = _instance(t, TextEncoderConfig, path)
    if t.model is not None:
        _string(t.model, f"{path}.model", "a local directory or Hub name, or None (MiniLM)")
    _integer(t.max_length, f"{path}.max_length", fix="tokens per instruction (paper: 32)")
    if t.pooling not in TEXT_POOLINGS:
        _fail(f"{path}.pooling", f"is {t.pooling!r}", f"choose one of {TEXT_POOLINGS}")


def validate_obs_config(o, path: str = "obs") -> None:
    """Check an :class:`~disc_modules.vision.ObsEncoderConfig` (``path``: its field name)."""
    o = _instance(o, ObsEncoderConfig, path)
    if not isinstance(o.image_keys, tuple):
        _fail(
            f"{path}.image_keys",
            f"must be a tuple of keys, got {type(o.image_keys).__name__}",
            'write e.g. image_keys=(("pixels", "image"),), or () for states only',
        )
    for i, key in enumerate(o.image_keys):
        _nested_key(key, f"{path}.image_keys[{i}]")
    if o.state_key is not None:
        _nested_key(o.state_key, f"{path}.state_key")
    if not o.image_keys and o.state_key is None:
        _fail(
            "obs",
            "selects no input (no image_keys and no state_key)",
            "give camera keys and/or a state_key",
        )
    _integer(o.state_dim, f"{path}.state_dim", fix="39 on Meta-World, 59 in the shared scene")
    if o.state_proj_dim is not None:
        _integer(o.state_proj_dim, f"{path}.state_proj_dim", fix="a width, or None to pass through")
    if o.pretrained_weights is not None:
        _string(o.pretrained_weights, f"{path}.pretrained_weights", "a file path, or None")
    _integer(o.groups, f"{path}.groups", fix="GroupNorm groups (16)")
    if _RESNET_MIN_CHANNELS % o.groups:
        _fail(
            f"{path}.groups",
            f"{o.groups} does not divide ResNet-18's {_RESNET_MIN_CHANNELS} channels",
            "use 1, 2, 4, 8, 16, 32 or 64",
        )
    if o.augment is not None:
        _validate_augment(
            _instance(o.augment, AugmentConfig, f"{path}.augment", none=True), f"{path}.augment"
        )


def _validate_augment(a: AugmentConfig, path: str = "obs.augment") -> None:
    for name, upper in (("crop_scale", 1.0), ("crop_ratio", None)):
        value, where = getattr(a, name), f"{path}.{name}"
        if not (isinstance(value, tuple) and len(value) == 2):
            _fail(where, f"must be a (low, high) tuple, got {value!r}", "e.g. (0.8, 1.0)")
        low, high = (_real(v, f"{where}[{i}]", "a positive number") for i, v in enumerate(value))
        if not 0 < low <= high or (upper is not None and high > upper):
            bound = f" <= {upper}" if upper is not None else ""
            _fail(where, f"needs 0 < low <= high{bound}, got {value!r}", "e.g. (0.8, 1.0)")
    for name in ("brightness", "contrast", "saturation"):
        _real(getattr(a, name), f"{path}.{name}", "0 (off) or more", low=0.0)
    _real(a.hue, f"{path}.hue", "between 0 and 0.5", low=0.0, high=0.5)
    _real(a.jitter_p, f"{path}.jitter_p", "a probability", low=0.0, high=1.0)


def check_text_encoder(text: TextEncoderConfig, text_encoder, path: str = "text") -> None:
    """Refuse a loaded text encoder whose pooling or token count is not the config's.

    Raises:
        ConfigError: naming ``text.pooling`` or ``text.max_length`` and the fix.
    """
    pooling = getattr(text_encoder, "pooling", "tokens")
    if pooling != text.pooling:
        raise ConfigError(
            f"{path}.pooling: {text.pooling!r} but the text encoder gives {pooling!r} "
            f"features; set {path}.pooling={pooling!r} or load the encoder from the config."
        )
    length = getattr(text_encoder, "max_length", text.max_length)
    if length != text.max_length:
        raise ConfigError(
            f"{path}.max_length: {text.max_length} but the text encoder reads "
            f"{length} tokens; set {path}.max_length={length} or load the encoder with "
            f"FrozenTextEncoder.from_config(config.{path})."
        )


register_policy_config("disc")(DISCConfig)

# ----------------------------------------------------------------------- helpers
#: the fields holding a nested config: (owner, field) -> (class, may be None)
_NESTED: dict[tuple[type, str], tuple[type, bool]] = {
    (DISCConfig, "text"): (TextEncoderConfig, False),
    (DISCConfig, "obs"): (ObsEncoderConfig, False),
    (DISCConfig, "hyper"): (HyperConfig, False),
    (DISCConfig, "target"): (TargetMLPConfig, False),
    (ObsEncoderConfig, "augment"): (AugmentConfig, True),
}


def register_nested(owner: type, name: str, cls: type, optional: bool = False) -> None:
    """Declare that field ``name`` of config class ``owner`` holds a ``cls`` dataclass, so
    ``from_dict`` turns its dict back into one (``optional``: it may be ``None``)."""
    _NESTED[(owner, name)] = (cls, optional)


def _parse_json(text: str):
    """Plain ``json`` of a config file; NaN and infinities are refused."""

    def refuse(constant):
        raise ConfigError(f"config JSON holds {constant}; every number must be finite.")

    try:
        return json.loads(text, parse_constant=refuse)
    except json.JSONDecodeError as err:
        raise ConfigError(f"not valid JSON: {err}") from None


def _fail(path: str, problem: str, fix: str):
    raise ConfigError(f"{path}: {problem}; {fix}.")


def _unknown(path: str, key: str, known, owner: str):
    close = difflib.get_close_matches(key, sorted(known), n=1)
    prefix = path.rsplit(".", 1)[0] + "." if "." in path else ""
    hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
    _fail(path, f"unknown field{hint}", f"remove it: {owner} has no such setting")


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def _tuples(value):
    """JSON lists back to tuples, recursively (no config field is a list)."""
    if isinstance(value, list | tuple):
        return tuple(_tuples(v) for v in value)
    return value


def _read_fields(cls: type, data, prefix: str) -> dict:
    where = prefix[:-1] if prefix else "the config"
    if not isinstance(data, dict):
        _fail(where, f"must be a JSON object, got {type(data).__name__}", "see DISCConfig.to_dict")
    known = {f.name: f for f in fields(cls)}
    for key in data:
        if key not in known:
            _unknown(f"{prefix}{key}", str(key), known, cls.__name__)
    out = {}
    for name, f in known.items():
        path = f"{prefix}{name}"
        if name not in data:
            if f.default is MISSING and f.default_factory is MISSING:
                _fail(path, "missing", f"every {cls.__name__} needs {path}")
            continue
        value = data[name]
        nested = _NESTED.get((cls, name))
        if nested is None:
            out[name] = _tuples(value)
        elif value is None and nested[1]:
            out[name] = None
        else:
            out[name] = nested[0](**_read_fields(nested[0], value, f"{path}."))
    return out


def _instance(value, cls: type, path: str, none: bool = False):
    if not isinstance(value, cls):
        fix = f"pass a {cls.__name__}" + (" or None" if none else "")
        if isinstance(value, dict):
            fix += " (DISCConfig.from_dict reads nested dicts)"
        _fail(path, f"must be a {cls.__name__}, got {type(value).__name__}", fix)
    return value


def _integer(value, path: str, low: int = 1, fix: str = "") -> int:
    # bool is an int subclass: a JSON ``true`` is not a count
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(path, f"must be an integer, got {value!r}", fix or f"an integer >= {low}")
    if value < low:
        _fail(path, f"must be >= {low}, got {value}", fix or f"an integer >= {low}")
    if value > _MAX_INT:
        _fail(
            path,
            f"{value} is out of range (at most {_MAX_INT})",
            "no policy of this library comes near it: the config is corrupt",
        )
    return value


def _real(value, path: str, fix: str, low: float | None = None, high: float | None = None):
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        _fail(path, f"must be a finite number, got {value!r}", fix)
    if (low is not None and value < low) or (high is not None and value > high):
        _fail(path, f"{value} is out of range", fix)
    return value


def _boolean(value, path: str) -> None:
    if not isinstance(value, bool):
        _fail(path, f"must be true or false, got {value!r}", "use a boolean")


def _string(value, path: str, fix: str) -> None:
    if not isinstance(value, str) or not value.strip():
        _fail(path, f"must be a non-empty string, got {value!r}", fix)


def _nested_key(value, path: str) -> None:
    ok = (isinstance(value, str) and value) or (
        isinstance(value, tuple) and value and all(isinstance(part, str) and part for part in value)
    )
    if not ok:
        _fail(
            path,
            f"must be a TensorDict key (a string or a tuple of strings), got {value!r}",
            'e.g. ("observation", "state")',
        )
