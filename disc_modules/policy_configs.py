"""One registered config per policy: DISC's and each baseline's, built, saved and loaded alike.

:class:`~disc_modules.configuration.DISCConfig` describes a DISC policy. Each baseline
has its own config here, the same way: plain data holding the frozen text encoder, the
observation encoder, the action chunk shape, the evaluation's ensembling decay and the
family's own architecture config (:class:`~disc_modules.baselines.FiLMConfig`, ...). All
of them

* validate in ``__post_init__`` and name the bad field (``film.hidden``) and the fix;
* round-trip exactly through :meth:`~PolicyConfig.to_dict` / ``from_dict`` and JSON;
* build a new policy with :func:`policy_from_config` (the registered class's
  :meth:`~PolicyConfig.build`);
* are registered by name in :data:`POLICY_CONFIGS` (``"disc"``, ``"film"``, ``"octo"``,
  ``"dp"``, ``"hyperzero"``, ``"hypogen"``), which is how ``config.json`` says which
  policy it describes (its ``"policy"`` entry; see :mod:`disc_modules.pretrained`);
* save and load alike: :func:`save_pretrained` / :func:`load_pretrained` (any policy,
  any file format, a release name), or the policy's own ``save_pretrained`` method.

:func:`policy_config` makes the config of a policy name at a preset and size knob, as the
recipes and :func:`disc_modules.policies.build_policy` do.

This module is core: it imports no data, environment, training or evaluation code.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import ClassVar

from torch import nn

from disc_modules import configuration as _cfg
from disc_modules import policy_file as pf
from disc_modules.baselines import (
    DiffusionConfig,
    DiffusionPolicy,
    FiLMConfig,
    FiLMPolicy,
    HyperZero,
    HyperZeroConfig,
    HyPoGen,
    HyPoGenConfig,
    OctoConfig,
    OctoStylePolicy,
)
from disc_modules.configuration import (
    POLICY_CONFIGS,
    ConfigError,
    DISCConfig,
    TargetMLPConfig,
    config_class,
    preset_sizes,
    register_policy_config,
)
from disc_modules.language import FrozenTextEncoder, TextEncoderConfig
from disc_modules.pretrained import (
    read_file_build,
    read_pretrained,
    resolve_pretrained,
    write_pretrained,
)
from disc_modules.vision import ObsEncoderConfig, ObservationEncoder

__all__ = [
    "PolicyConfig",
    "FiLMPolicyConfig",
    "OctoPolicyConfig",
    "DiffusionPolicyConfig",
    "HyperZeroPolicyConfig",
    "HyPoGenPolicyConfig",
    "POLICY_CONFIGS",
    "policy_config",
    "policy_from_config",
    "save_pretrained",
    "load_pretrained",
    "build_from_record",
]


@dataclass(kw_only=True)
class PolicyConfig:
    """What every baseline config holds besides its family's own architecture config.

    Subclasses add one field, the family config (e.g. ``film: FiLMConfig``), and are
    registered with :func:`register_policy_config`. The fields mean what
    :class:`~disc_modules.configuration.DISCConfig`'s of the same names mean.

    Attributes:
        text: the frozen text encoder (``model=None``: the packaged MiniLM).
        obs: the observation encoder.
        action_dim: A, the action width.
        horizon: H, the action chunk length.
        ensemble_decay: the temporal-ensembling exponent used at evaluation.
        name: a label (nothing is built from it).

    Raises:
        ConfigError: a field outside its range or of the wrong type (the message names
            the field by its dotted path and says how to fix it).

    Examples:
        >>> from disc_modules.policy_configs import POLICY_CONFIGS, PolicyConfig
        >>> sorted(n for n, c in POLICY_CONFIGS.items() if issubclass(c, PolicyConfig))
        ['dp', 'film', 'hyperzero', 'hypogen', 'octo']
        >>> POLICY_CONFIGS["film"].from_dict({"action_dim": 4, "film": {"hiden": 8}})
        Traceback (most recent call last):
          ...
        disc_modules.configuration.ConfigError: film.hiden: unknown field (did you mean film.hidden?); remove it: FiLMConfig has no such setting.
    """

    #: the registered policy name (set by :func:`register_policy_config`)
    policy: ClassVar[str] = ""
    #: the name of the family config field, and its class
    family_field: ClassVar[str] = ""
    family_class: ClassVar[type] = object

    text: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    obs: ObsEncoderConfig = field(default_factory=ObsEncoderConfig)
    action_dim: int
    horizon: int = 8
    ensemble_decay: float = -0.5
    name: str = ""

    def __post_init__(self):
        if not self.name:
            self.name = self.policy
        self.validate()

    # ---------------------------------------------------------------- validation
    def validate(self):
        """Check every field (call again after editing a nested config).

        Returns:
            ``self``.

        Raises:
            ConfigError: the first invalid field, named by its dotted path.
        """
        _cfg._string(self.name, "name", f"give the policy a label, e.g. name={self.policy!r}")
        _cfg._integer(
            self.action_dim,
            "action_dim",
            fix="set action_dim to the width of the environment's actions "
            "(4 on Meta-World, 7 on LIBERO)",
        )
        _cfg._integer(self.horizon, "horizon", fix="the action chunk length (paper: 8)")
        _cfg._real(self.ensemble_decay, "ensemble_decay", "e.g. -0.5 (the recipes') or 0.01")
        _cfg.validate_text_config(self.text, "text")
        _cfg.validate_obs_config(self.obs, "obs")
        family = _cfg._instance(
            getattr(self, self.family_field), self.family_class, self.family_field
        )
        _validate_plain(family, self.family_field)
        self._validate_family(family)
        return self

    def _validate_family(self, family) -> None:
        """Checks between the family's fields (subclasses add theirs)."""

    # ------------------------------------------------------------- serialization
    def to_dict(self) -> dict:
        """The config as JSON-ready nested dicts; ``from_dict`` of it equals ``self``."""
        self.validate()
        return _cfg._jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict):
        """Rebuild a config from :meth:`to_dict` output (a field left out takes its default).

        Raises:
            ConfigError: an unknown or missing field, or an invalid value.
        """
        return cls(**_cfg._read_fields(cls, data, ""))

    def to_json(self, indent: int | None = 2) -> str:
        """:meth:`to_dict` as JSON text."""
        return json.dumps(self.to_dict(), indent=indent) + "\n"

    @classmethod
    def from_json(cls, text: str):
        """Parse :meth:`to_json` output (plain ``json``; NaN is refused).

        Raises:
            ConfigError: not JSON, or not a valid config.
        """
        return cls.from_dict(_cfg._parse_json(text))

    # --------------------------------------------------------------------- build
    def build(self, text_encoder: FrozenTextEncoder) -> nn.Module:
        """A new, randomly initialised policy of this config (see :func:`policy_from_config`)."""
        raise NotImplementedError  # pragma: no cover - every registered subclass has one

    def _obs_encoder(self) -> ObservationEncoder:
        return ObservationEncoder(self.obs)


def _validate_plain(config, prefix: str) -> None:
    """Type and range checks of a family config's plain fields, by their declared type."""
    for f in fields(config):
        value, path = getattr(config, f.name), f"{prefix}.{f.name}"
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if kind == "bool":
            _cfg._boolean(value, path)
        elif kind == "int":
            _cfg._integer(value, path, fix=f"a positive integer (default {f.default!r})")
        elif kind == "float":
            _cfg._real(value, path, f"a finite number (default {f.default!r})", low=0.0)
        elif kind == "str":
            _cfg._string(value, path, f"e.g. {f.default!r}")
        elif kind.startswith("tuple[int"):
            if not isinstance(value, tuple) or not value:
                _cfg._fail(path, f"must be a non-empty tuple of integers, got {value!r}", "")
            for i, v in enumerate(value):
                _cfg._integer(v, f"{path}[{i}]", fix="a positive integer")


def _entangled_build(cls, config: PolicyConfig, text_encoder, family) -> nn.Module:
    return cls(config._obs_encoder(), text_encoder, config.action_dim, config.horizon, family)


@register_policy_config("film")
@dataclass(kw_only=True)
class FiLMPolicyConfig(PolicyConfig):
    """A FiLM policy (:class:`~disc_modules.baselines.FiLMPolicy`): the instruction
    modulates a shared MLP over the observation features.

    Attributes:
        film: the trunk (:class:`~disc_modules.baselines.FiLMConfig`).

    Examples:
        >>> from disc_modules.policy_configs import FiLMPolicyConfig
        >>> from disc_modules.baselines import FiLMConfig
        >>> cfg = FiLMPolicyConfig(action_dim=4, film=FiLMConfig(hidden=32, depth=2))
        >>> cfg.policy, cfg.name, FiLMPolicyConfig.from_json(cfg.to_json()) == cfg
        ('film', 'film', True)
        >>> FiLMPolicyConfig(action_dim=4, film=FiLMConfig(hidden=0))
        Traceback (most recent call last):
          ...
        disc_modules.configuration.ConfigError: film.hidden: must be >= 1, got 0; a positive integer (default 512).
    """

    family_field: ClassVar[str] = "film"
    family_class: ClassVar[type] = FiLMConfig
    film: FiLMConfig = field(default_factory=FiLMConfig)

    def build(self, text_encoder: FrozenTextEncoder) -> nn.Module:
        return _entangled_build(FiLMPolicy, self, text_encoder, self.film)


@register_policy_config("octo")
@dataclass(kw_only=True)
class OctoPolicyConfig(PolicyConfig):
    """An Octo-style transformer policy (:class:`~disc_modules.baselines.OctoStylePolicy`).

    Attributes:
        octo: the transformer (:class:`~disc_modules.baselines.OctoConfig`);
            ``num_heads`` must divide ``d_model``.

    Examples:
        >>> from disc_modules.policy_configs import OctoPolicyConfig
        >>> from disc_modules.baselines import OctoConfig
        >>> OctoPolicyConfig(action_dim=4, octo=OctoConfig(d_model=48, num_heads=5))
        Traceback (most recent call last):
          ...
        disc_modules.configuration.ConfigError: octo.num_heads: 5 does not divide octo.d_model (48); choose a divisor, e.g. 8.
    """

    family_field: ClassVar[str] = "octo"
    family_class: ClassVar[type] = OctoConfig
    octo: OctoConfig = field(default_factory=OctoConfig)

    def _validate_family(self, family: OctoConfig) -> None:
        if family.d_model % family.num_heads:
            divisor = next(h for h in (8, 4, 2, 1) if family.d_model % h == 0)
            _cfg._fail(
                "octo.num_heads",
                f"{family.num_heads} does not divide octo.d_model ({family.d_model})",
                f"choose a divisor, e.g. {divisor}",
            )
        if family.attention not in ("block_causal", "full"):
            _cfg._fail("octo.attention", f"is {family.attention!r}", "use 'block_causal' or 'full'")

    def build(self, text_encoder: FrozenTextEncoder) -> nn.Module:
        return _entangled_build(OctoStylePolicy, self, text_encoder, self.octo)


@register_policy_config("dp")
@dataclass(kw_only=True)
class DiffusionPolicyConfig(PolicyConfig):
    """A language-conditioned Diffusion Policy (:class:`~disc_modules.baselines.DiffusionPolicy`).

    Attributes:
        diffusion: the 1-D U-Net and the noise schedule
            (:class:`~disc_modules.baselines.DiffusionConfig`).

    Examples:
        >>> from disc_modules.baselines import DiffusionConfig
        >>> from disc_modules.policy_configs import DiffusionPolicyConfig
        >>> DiffusionPolicyConfig(action_dim=4).diffusion.down_dims
        (128, 256, 512)
        >>> DiffusionPolicyConfig(action_dim=4, diffusion=DiffusionConfig(inference_steps=200))
        Traceback (most recent call last):
          ...
        disc_modules.configuration.ConfigError: diffusion.inference_steps: 200 exceeds diffusion.train_steps (100); use at most train_steps denoising steps.
    """

    family_field: ClassVar[str] = "diffusion"
    family_class: ClassVar[type] = DiffusionConfig
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def _validate_family(self, family: DiffusionConfig) -> None:
        if family.inference_steps > family.train_steps:
            _cfg._fail(
                "diffusion.inference_steps",
                f"{family.inference_steps} exceeds diffusion.train_steps ({family.train_steps})",
                "use at most train_steps denoising steps",
            )

    def build(self, text_encoder: FrozenTextEncoder) -> nn.Module:
        return _entangled_build(DiffusionPolicy, self, text_encoder, self.diffusion)


@dataclass(kw_only=True)
class _GeneratedTargetConfig(PolicyConfig):
    """A baseline hypernetwork that writes DISC's target MLP (run by a ``DISCPolicy``)."""

    target: TargetMLPConfig = field(default_factory=TargetMLPConfig)

    def validate(self):
        super().validate()
        target = _cfg._instance(self.target, TargetMLPConfig, "target")
        _validate_plain(target, "target")
        if target.activation not in _cfg.ACTIVATIONS:
            _cfg._fail(
                "target.activation",
                f"is {target.activation!r}",
                f"use one of {sorted(_cfg.ACTIVATIONS)}",
            )
        return self

    def _hyper(self, spec, task_dim: int) -> nn.Module:
        raise NotImplementedError  # pragma: no cover

    def build(self, text_encoder: FrozenTextEncoder) -> nn.Module:
        from disc_modules.policy import DISCPolicy, make_target_mlp
        from disc_modules.target import TargetSpec

        obs = self._obs_encoder()
        mlp = make_target_mlp(obs.feature_dim, self.action_dim * self.horizon, self.target)
        hyper = self._hyper(TargetSpec.from_module(mlp), text_encoder.feature_dim)
        return DISCPolicy(hyper, obs, text_encoder, self.action_dim, self.horizon)


@register_policy_config("hyperzero")
@dataclass(kw_only=True)
class HyperZeroPolicyConfig(_GeneratedTargetConfig):
    """HyperZero (:class:`~disc_modules.baselines.HyperZero`): an MLP of the pooled
    instruction writes DISC's target MLP.

    Attributes:
        hyperzero: the MLP and its low-rank heads.
        target: the generated MLP (as ``DISCConfig.target``).

    Examples:
        >>> from disc_modules.policy_configs import HyperZeroPolicyConfig, policy_from_config
        >>> cfg = HyperZeroPolicyConfig.from_dict(
        ...     {"action_dim": 4, "hyperzero": {"hidden": 16}, "target": {"hidden": 32, "depth": 2}}
        ... )
        >>> policy = policy_from_config(cfg)  # a DISCPolicy running HyperZero
        >>> type(policy).__name__, policy.spec.num_params
        ('DISCPolicy', 2336)
    """

    family_field: ClassVar[str] = "hyperzero"
    family_class: ClassVar[type] = HyperZeroConfig
    hyperzero: HyperZeroConfig = field(default_factory=HyperZeroConfig)

    def _hyper(self, spec, task_dim: int) -> nn.Module:
        return HyperZero(spec, task_dim, self.hyperzero)


@register_policy_config("hypogen")
@dataclass(kw_only=True)
class HyPoGenPolicyConfig(_GeneratedTargetConfig):
    """HyPoGen (:class:`~disc_modules.baselines.HyPoGen`): latent refinement blocks write
    DISC's target MLP.

    Attributes:
        hypogen: the latent width, blocks and rank.
        target: the generated MLP (as ``DISCConfig.target``).

    Examples:
        >>> from disc_modules.policy_configs import policy_config
        >>> cfg = policy_config("hypogen", action_dim=4, preset="cpu_g4", width=8)
        >>> cfg.hypogen.latent, cfg.target.hidden
        (8, 256)
    """

    family_field: ClassVar[str] = "hypogen"
    family_class: ClassVar[type] = HyPoGenConfig
    hypogen: HyPoGenConfig = field(default_factory=HyPoGenConfig)

    def _hyper(self, spec, task_dim: int) -> nn.Module:
        return HyPoGen(spec, task_dim, self.hypogen)


for _cls in (FiLMPolicyConfig, OctoPolicyConfig, DiffusionPolicyConfig):
    _cfg.register_nested(_cls, _cls.family_field, _cls.family_class)
for _cls in (HyperZeroPolicyConfig, HyPoGenPolicyConfig):
    _cfg.register_nested(_cls, _cls.family_field, _cls.family_class)
    _cfg.register_nested(_cls, "target", TargetMLPConfig)
for _cls in POLICY_CONFIGS.values():
    _cfg.register_nested(_cls, "text", TextEncoderConfig)
    _cfg.register_nested(_cls, "obs", ObsEncoderConfig)


# ------------------------------------------------------------------ build
def policy_from_config(config, text_encoder: FrozenTextEncoder | None = None) -> nn.Module:
    """A new, randomly initialised policy of any registered config.

    Args:
        config: a :class:`~disc_modules.configuration.DISCConfig` or a baseline config.
        text_encoder: the frozen encoder; ``None`` loads the one ``config.text`` names.

    Returns:
        The policy, with the config at ``policy.policy_config``.

    Raises:
        ConfigError: an invalid config, or an encoder whose features do not fit it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules.baselines import FiLMConfig
        >>> from disc_modules.keys import ACTION_CHUNK_KEY, INSTRUCTION_KEY, STATE_KEY
        >>> from disc_modules.policy_configs import FiLMPolicyConfig, policy_from_config
        >>> policy = policy_from_config(FiLMPolicyConfig(action_dim=4, film=FiLMConfig(hidden=32)))
        >>> obs = TensorDict({INSTRUCTION_KEY: ["open the drawer"], STATE_KEY: torch.zeros(1, 39)}, [1])
        >>> policy(obs)[ACTION_CHUNK_KEY].shape
        torch.Size([1, 8, 4])
    """
    if isinstance(config, DISCConfig):
        from disc_modules.policy import DISCPolicy

        return DISCPolicy.from_config(config, text_encoder)
    if not isinstance(config, PolicyConfig) or config.policy not in POLICY_CONFIGS:
        raise ConfigError(
            f"config: {type(config).__name__} is not a registered policy config; use one of "
            f"{', '.join(c.__name__ for c in POLICY_CONFIGS.values())}."
        )
    config = type(config).from_dict(config.to_dict())  # validated, and a copy of its own
    if text_encoder is None:
        text_encoder = FrozenTextEncoder.from_config(config.text)
    _cfg.check_text_encoder(config.text, text_encoder)
    policy = config.build(text_encoder)
    policy.policy_config = config
    return policy


# ------------------------------------------------------------------ presets
def policy_config(
    name: str,
    *,
    action_dim: int,
    obs: ObsEncoderConfig | None = None,
    horizon: int = 8,
    preset: str = "cpu",
    width: int | None = None,
    text: TextEncoderConfig | None = None,
    **hyper_overrides,
):
    """The config of policy ``name`` at a DISC preset and a size knob.

    Args:
        name: a registered policy (:data:`POLICY_CONFIGS`).
        action_dim: the action width.
        obs: the observation encoder (default: Meta-World states).
        horizon: the chunk length.
        preset: the DISC preset (``paper``, ``cpu``, ``cpu_g4``): DISC's sizes, and the
            target MLP the hypernetwork baselines write.
        width: the family's size knob (``None``: its default; see
            :data:`disc_modules.policies.SIZE_KNOBS`).
        text: the text encoder (default: the packaged MiniLM).
        **hyper_overrides: DISC only: :class:`~disc_modules.hyper.policy.HyperConfig`
            fields to change (e.g. ``num_steps=0`` for WIN only).

    Raises:
        ConfigError: an unknown policy, or a DISC setting given to a baseline.

    Examples:
        >>> from disc_modules.policy_configs import policy_config
        >>> policy_config("disc", action_dim=4, preset="cpu", num_steps=0).hyper.num_steps
        0
        >>> policy_config("dp", action_dim=4, width=32).diffusion.down_dims
        (32, 64, 128)
        >>> policy_config("octo", action_dim=4, width=40).octo.num_heads  # >= 8 wide per head
        4
    """
    cls = config_class(name)
    common = {
        "action_dim": action_dim,
        "obs": obs if obs is not None else ObsEncoderConfig(),
        "horizon": horizon,
        "text": text if text is not None else TextEncoderConfig(),
    }
    if name == "disc":
        if width:
            hyper_overrides = {"d_model": width, **hyper_overrides}
        return DISCConfig.from_preset(preset, **common, **hyper_overrides)
    if hyper_overrides:
        raise ConfigError(
            f"{sorted(hyper_overrides)[0]}: a DISC hypernetwork setting, but the policy is "
            f"{name!r}; drop it, or use the {name} config's {cls.family_field} field."
        )
    if name == "film":
        family = FiLMConfig(**({"hidden": width} if width else {}))
    elif name == "octo":
        heads = next(h for h in (8, 4, 2, 1) if width % h == 0 and width // h >= 8) if width else 8
        family = OctoConfig(d_model=width, num_heads=heads) if width else OctoConfig()
    elif name == "dp":
        # the knob scales the step embedding with the U-Net: left at the paper's 256 it
        # held half of a matched-size DP's parameters (docs/baselines.md)
        family = (
            DiffusionConfig(
                down_dims=(width, 2 * width, 4 * width), time_embed_dim=max(32, 2 * width)
            )
            if width
            else DiffusionConfig()
        )
    elif name == "hyperzero":
        family = HyperZeroConfig(**({"hidden": width} if width else {}))
    elif name == "hypogen":
        family = HyPoGenConfig(**({"latent": width} if width else {}))
    else:  # a config registered from outside: its defaults
        return cls(**common)
    extra = {"target": preset_sizes(preset)[1]} if name in ("hyperzero", "hypogen") else {}
    return cls(**common, **{cls.family_field: family}, **extra)


# ------------------------------------------------------------------ save / load
def build_from_record(build: dict, text_encoder: FrozenTextEncoder) -> nn.Module:
    """A new, randomly initialised policy of a policy file's record
    (:func:`disc_modules.policy_file.read_build`): its recorded config, built."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random-init backbones are overwritten by the file
        return policy_from_config(pf.recorded_config(build), text_encoder)


def _build(config, text_encoder: FrozenTextEncoder) -> nn.Module:
    return policy_from_config(config, text_encoder)


def save_pretrained(policy: nn.Module, directory) -> Path:
    """Write any policy built from a registered config as ``config.json`` + ``model.safetensors``.

    The same as the policy's own ``save_pretrained`` method
    (:func:`disc_modules.pretrained.write_pretrained` has the details).

    Raises:
        ValueError: the policy has no registered config, or LoRA-parametrized weights.
    """
    return write_pretrained(policy, directory, _build)


def load_pretrained(path_or_name, text_encoder: FrozenTextEncoder | None = None) -> nn.Module:
    """Load any trained policy of the library, in eval mode; no code from the files runs.

    Args:
        path_or_name: a directory written by ``save_pretrained`` (any policy); a
            ``.safetensors`` file written by :func:`disc_modules.io.save_policy` (what
            the recipes write); or a release name
            (:data:`disc_modules.release.RELEASES`), when no such path exists.
        text_encoder: the frozen encoder the policy was trained with. ``None``: the
            packaged MiniLM, allowed only when the policy was trained with it (a path or
            Hub name stored in a file is never opened).

    Returns:
        The policy (a ``DISCPolicy`` for DISC, HyperZero and HyPoGen, the baseline's own
        class otherwise), with its config at ``policy.policy_config``.

    Raises:
        FileNotFoundError: nothing at ``path_or_name`` and no such release.
        disc_modules.io.PolicyFileError: an invalid config or weights file, another text
            encoder than the trained one, or tensors that do not fit the config.

    Examples:
        >>> import tempfile
        >>> from disc_modules import load_pretrained, save_pretrained
        >>> from disc_modules.baselines import FiLMConfig
        >>> from disc_modules.policy_configs import FiLMPolicyConfig, policy_from_config
        >>> policy = policy_from_config(FiLMPolicyConfig(action_dim=4, film=FiLMConfig(hidden=32)))
        >>> folder = tempfile.mkdtemp()
        >>> loaded = load_pretrained(save_pretrained(policy, folder))
        >>> type(loaded).__name__, loaded.policy_config == policy.policy_config, loaded.training
        ('FiLMPolicy', True, False)
        >>> load_pretrained("metaworld-ml45-state").policy_config.name
        'metaworld-ml45-state'
    """
    path = resolve_pretrained(path_or_name)
    if path.is_dir():
        policy = read_pretrained(path, text_encoder, _build)
    else:  # a single file (disc_modules.io.save_policy, what the recipes write)
        policy = pf.load_checked(path, read_file_build(path), text_encoder, build_from_record)
    return policy.eval()
