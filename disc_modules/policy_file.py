"""The policy file format of :func:`disc_modules.io.save_policy`: its build record and the
checks every loader runs before it trusts a file.

The lowest layer of saving and loading: it builds no policy, so :mod:`disc_modules.policy`
(``DISCPolicy.save_pretrained`` / ``from_pretrained``) and :mod:`disc_modules.io` (every
policy of the registry) share it without importing each other's builders. Loading executes
no code from a file and trusts nothing in it: the build record is checked against a schema
(:func:`read_build`), the policy is first built on the ``meta`` device and its parameter
shapes compared with the file's tensors before anything is allocated
(:func:`load_checked`), no path stored in the file is opened, and a text encoder other
than the trained one is refused.

It also holds what a file records about the code that wrote it: the policy names
(:data:`POLICIES`) and each policy's definition revision (:data:`POLICY_REVISIONS`);
:mod:`disc_modules.policies` re-exports both.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import torch

from disc_modules.configuration import PRESET_NAMES, DISCConfig, preset_sizes
from disc_modules.hyper.policy import HyperConfig
from disc_modules.language import (
    TEXT_POOLINGS,
    FrozenTextEncoder,
    TextEncoderConfig,
    text_config_of,
)
from disc_modules.vision import ObsEncoderConfig

__all__ = [
    "POLICIES",
    "POLICY_REVISIONS",
    "policy_revision",
    "OCTO_ATTENTION",
    "PolicyFileError",
    "read_build",
    "load_checked",
    "disc_config_from_build",
]

POLICIES = ("disc", "hyperzero", "hypogen", "film", "octo", "dp")

#: Bumped when a policy's definition changes what a run computes at the same
#: settings; a results file records its policy's revision, and a runner reuses a
#: result only at the current one (a file without one is revision 1).
#: octo 2: Octo's block attention rules (``OctoConfig.attention="block_causal"``).
POLICY_REVISIONS = {"octo": 2}

#: ``OctoConfig.attention`` values (:mod:`disc_modules.baselines.octo`), checked in a
#: file's build record without building the model
OCTO_ATTENTION = ("block_causal", "full")


def policy_revision(name: str, build: dict | None = None) -> int:
    """The :data:`POLICY_REVISIONS` entry of policy ``name`` (1 when never bumped).

    Args:
        name: a :data:`POLICIES` name.
        build: the build record of the policy file that ran
            (:func:`disc_modules.io.read_build`): its ``policy_revision`` when recorded;
            a file written before that field was recorded is inferred from its settings
            (an Octo-style file trained with full attention, or from before the option,
            is revision 1).
    """
    if build is not None and "policy_revision" in build:
        return build["policy_revision"]
    if name == "octo" and build is not None and build.get("octo_attention", "full") == "full":
        return 1
    return POLICY_REVISIONS.get(name, 1)


_BUILD_KEY = "disc_build"
#: keys a build record may hold (anything else is refused)
_BUILD_FIELDS = {
    "policy", "preset", "width", "hyper_overrides", "action_dim", "horizon", "text_model",
    "obs_config", "instruction_style", "paraphrases", "text_encoder", "octo_attention",
    "text_pooling", "word_dropout",
    "policy_revision", "train_seed",
    "config",  # the policy's registered config (files written since it exists)
}  # fmt: skip
#: no integer setting of a policy of this library comes near this; a larger one is crafted
_MAX_INT = 1 << 16


class PolicyFileError(ValueError):
    """A policy file that is not a valid :func:`~disc_modules.io.save_policy` output (or
    ``save_pretrained`` directory), or does not match its input.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import torch
        >>> from safetensors.torch import save_file
        >>> from disc_modules.policy_file import PolicyFileError, read_build
        >>> tmp = tempfile.TemporaryDirectory()
        >>> path = Path(tmp.name, "weights.safetensors")
        >>> save_file({"w": torch.zeros(2)}, path)  # tensors, but no build record
        >>> read_build(path)
        Traceback (most recent call last):
          ...
        disc_modules.policy_file.PolicyFileError: .../weights.safetensors was not written by disc_modules.io.save_policy (no 'disc_build' metadata).
        >>> save_file({"w": torch.zeros(2)}, path, metadata={"disc_build": '{"preset": "huge"}'})
        >>> read_build(path)
        Traceback (most recent call last):
          ...
        disc_modules.policy_file.PolicyFileError: .../weights.safetensors: unknown preset 'huge'.
        >>> tmp.cleanup()
    """


def _refuse_parametrized(policy) -> None:
    from torch.nn.utils import parametrize

    if any(parametrize.is_parametrized(m) for m in policy.modules()):
        raise ValueError(
            "The policy has parametrized weights (LoRA adapters?); fold them in with "
            "disc_modules.baselines.merge_lora(policy) before saving it, so the file "
            "loads into the plain architecture."
        )


def _check_ints(value, where: str, path) -> None:
    if isinstance(value, bool) or value is None:
        return
    if isinstance(value, int) and not 0 <= value <= _MAX_INT:
        raise PolicyFileError(f"{path}: {where} = {value} is out of range; the file is corrupt.")
    if isinstance(value, list | tuple):
        for v in value:
            _check_ints(v, where, path)
    if isinstance(value, dict):
        for k, v in value.items():
            _check_ints(v, f"{where}.{k}", path)


def read_build(path: str | Path) -> dict:
    """The validated build settings of a :func:`~disc_modules.io.save_policy` file (reads only its header).

    Raises:
        PolicyFileError: not written by :func:`~disc_modules.io.save_policy`, or settings outside the schema.
    """
    path = Path(path)
    meta = _read_metadata(path)
    if _BUILD_KEY not in meta:
        raise PolicyFileError(
            f"{path} was not written by disc_modules.io.save_policy (no '{_BUILD_KEY}' metadata)."
        )
    build = json.loads(meta[_BUILD_KEY])
    if not isinstance(build, dict):
        raise PolicyFileError(f"{path}: the '{_BUILD_KEY}' metadata is not a JSON object.")
    unknown = set(build) - _BUILD_FIELDS
    if unknown:
        raise PolicyFileError(f"{path}: unknown build settings {sorted(unknown)}.")
    if build.get("policy", "disc") not in POLICIES:
        raise PolicyFileError(f"{path}: unknown policy {build.get('policy')!r}.")
    if "config" in build:
        _check_recorded_config(build, path)
    if build.get("preset") not in PRESET_NAMES:
        raise PolicyFileError(f"{path}: unknown preset {build.get('preset')!r}.")
    overrides = build.get("hyper_overrides") or {}
    bad = set(overrides) - {f.name for f in fields(HyperConfig)}
    if bad:
        raise PolicyFileError(f"{path}: hyper_overrides names no HyperConfig field: {sorted(bad)}.")
    obs = build.get("obs_config") or {}
    bad = set(obs) - {f.name for f in fields(ObsEncoderConfig)}
    if bad:
        raise PolicyFileError(f"{path}: obs_config names no ObsEncoderConfig field: {sorted(bad)}.")
    if build.get("text_pooling", "tokens") not in TEXT_POOLINGS:
        raise PolicyFileError(
            f"{path}: text_pooling must be one of {TEXT_POOLINGS}, not {build['text_pooling']!r}."
        )
    if build.get("octo_attention", "full") not in OCTO_ATTENTION:
        raise PolicyFileError(
            f"{path}: octo_attention must be one of {OCTO_ATTENTION}, not "
            f"{build['octo_attention']!r}."
        )
    for key in ("width", "hyper_overrides", "action_dim", "horizon", "obs_config"):
        _check_ints(build.get(key), key, path)
    seed = build.get("train_seed")  # files written before it was recorded have none
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise PolicyFileError(f"{path}: train_seed must be an integer, not {seed!r}.")
    _check_positive_int(build.get("policy_revision", 1), "policy_revision", path)
    for key in ("action_dim", "horizon"):
        _check_positive_int(build.get(key), key, path)
    return build


def _read_metadata(path: str | Path) -> dict:
    """The string metadata of a safetensors file (reads only its header).

    Raises:
        FileNotFoundError: no file at ``path``.
        PolicyFileError: not a safetensors file.
    """
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No policy file at {path}.")
    try:
        with safe_open(str(path), "pt") as f:
            return f.metadata() or {}
    except Exception as err:  # safetensors raises its own error types
        raise PolicyFileError(f"{path} is not a safetensors file: {err}") from err


def _check_positive_int(value, key: str, path: Path) -> None:
    # bool is an int subclass: a JSON ``true`` is not a count
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise PolicyFileError(f"{path}: {key} must be a positive integer, not {value!r}.")


def _obs_config(build: dict) -> ObsEncoderConfig:
    obs = dict(build["obs_config"])
    obs["image_keys"] = tuple(tuple(k) if isinstance(k, list) else k for k in obs["image_keys"])
    if isinstance(obs.get("state_key"), list):
        obs["state_key"] = tuple(obs["state_key"])
    if isinstance(obs.get("augment"), dict):
        from disc_modules.augment import AugmentConfig

        obs["augment"] = AugmentConfig(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in obs["augment"].items()}
        )
    # A path inside a file is never followed: every weight is in the file itself.
    obs["pretrained_weights"] = None
    return ObsEncoderConfig(**obs)


def _check_text_encoder(build: dict, text_encoder: FrozenTextEncoder, path) -> None:
    recorded = build.get("text_encoder")
    if recorded is None:  # written before fingerprints were recorded: the shapes still check
        return
    _check_fingerprint(recorded, text_encoder, path, build.get("text_model"))


def _check_fingerprint(
    recorded: dict, text_encoder: FrozenTextEncoder, path, text_model: str | None
) -> None:
    """Refuse ``text_encoder`` unless its fingerprint matches the ``recorded`` one.

    ``text_model``: what the file says it was trained with (``None``: the packaged MiniLM).
    """
    mine = text_encoder.fingerprint
    # both ways: a key only one side has (``pooling`` beside an older file) is a difference
    diff = [k for k in {**recorded, **mine} if recorded.get(k) != mine.get(k)]
    if diff:
        trained = text_model or "the packaged all-MiniLM-L6-v2"
        raise PolicyFileError(
            f"{path} was trained with another text encoder ({trained}); the one given differs in "
            f"{diff}. Pass the encoder it was trained with (--text-model PATH in the recipes)."
        )


def _shape_problems(state: dict, stored: dict) -> str:
    """What differs between a module's ``state_dict(keep_vars=True)`` and the tensor shapes
    ``stored`` in a file (``{name: shape}``); ``""`` when they fit."""
    expected = {k: tuple(v.shape) for k, v in state.items()}
    # save_model stores a tensor tied across modules (refinement steps sharing one set of
    # blocks, --share-steps) once, under one of its names: any of them counts
    names_of: dict[int, set[str]] = {}
    for k, v in state.items():
        names_of.setdefault(id(v), set()).add(k)
    missing = sorted(
        k for k in set(expected) - set(stored) if not names_of[id(state[k])] & set(stored)
    )
    extra = sorted(set(stored) - set(expected))
    wrong = sorted(k for k in set(expected) & set(stored) if expected[k] != stored[k])
    return "; ".join(
        part
        for part in (
            f"missing {missing[:3]}" if missing else "",
            f"unexpected {extra[:3]}" if extra else "",
            "shape of " + ", ".join(f"{k} {stored[k]} vs {expected[k]}" for k in wrong[:3])
            if wrong
            else "",
        )
        if part
    )


def _check_shapes(
    skeleton, path, described_by: str = "its settings describe", edited: str = "its metadata"
) -> None:
    """Refuse a file whose tensors do not fit ``skeleton`` (built on the meta device from
    the settings) before any real tensor is allocated."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        stored = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    detail = _shape_problems(skeleton.state_dict(keep_vars=True), stored)
    if detail:
        raise PolicyFileError(
            f"{path}: its tensors do not fit the architecture {described_by} ({detail}); "
            f"the file is corrupt or {edited} was edited."
        )


def load_checked(
    path: str | Path,
    build: dict,
    text_encoder: FrozenTextEncoder | None,
    build_policy: Callable[[dict, FrozenTextEncoder], torch.nn.Module],
):
    """Build the policy ``build`` describes with ``build_policy`` and load ``path`` into it.

    The policy is built on the ``meta`` device first and its shapes compared with the
    file's tensors, so a crafted size allocates nothing; then built for real and loaded.

    Args:
        path: the ``.safetensors`` file.
        build: its :func:`read_build` record.
        text_encoder: the frozen encoder the policy was trained with. ``None``: the
            packaged default, allowed only when the file says it was trained with it
            (a path recorded in the file is never opened).
        build_policy: ``(build, text_encoder) -> policy`` (randomly initialised).

    Raises:
        PolicyFileError: another text encoder than the one it was trained with, or
            tensors that do not fit the described architecture.
    """
    from safetensors.torch import load_model

    if text_encoder is None:
        if build.get("text_model") is not None:
            raise PolicyFileError(
                f"{path} was trained with the text encoder {build['text_model']!r}; pass it "
                "(load_policy(path, FrozenTextEncoder.from_config(TextEncoderConfig(model=...))), "
                "--text-model in the recipes): a path stored in a file is never opened."
            )
        text_encoder = FrozenTextEncoder.from_config(
            TextEncoderConfig(pooling=build.get("text_pooling", "tokens"))
        )
    _check_text_encoder(build, text_encoder, path)
    with torch.device("meta"):  # shapes only: a crafted size allocates nothing
        skeleton = build_policy(build, text_encoder)
    _check_shapes(skeleton, path)
    del skeleton
    policy = build_policy(build, text_encoder)
    load_model(policy, str(path))
    return policy


def _check_recorded_config(build: dict, path) -> None:
    """A file's recorded config must parse (validated, as config.json is) and name the
    file's policy."""
    from disc_modules.configuration import ConfigError, config_from_dict

    try:
        config = config_from_dict(build["config"])
    except ConfigError as err:
        raise PolicyFileError(f"{path}: its recorded config: {err}") from None
    if config.policy != build.get("policy", "disc"):
        raise PolicyFileError(
            f"{path}: its recorded config describes a {config.policy!r} policy, the file a "
            f"{build.get('policy', 'disc')!r} one; the file is corrupt or was edited."
        )
    for key in ("action_dim", "horizon"):
        if key in build and getattr(config, key) != build[key]:
            raise PolicyFileError(
                f"{path}: its recorded config has {key} = {getattr(config, key)}, the file "
                f"{build[key]}; the file is corrupt or was edited."
            )


def recorded_config(build: dict):
    """The registered config a build record carries (``None``: written before configs
    were recorded), its ``obs.pretrained_weights`` cleared: every weight is in the file."""
    from dataclasses import replace

    from disc_modules.configuration import config_from_dict

    if "config" not in build:
        return None
    config = config_from_dict(build["config"])
    return replace(config, obs=replace(config.obs, pretrained_weights=None))


def disc_config_from_build(build: dict, text_encoder: FrozenTextEncoder) -> DISCConfig:
    """The :class:`~disc_modules.configuration.DISCConfig` of a DISC build record: the
    preset's sizes with the recorded ``hyper_overrides``, ``hyper.task_dim`` the
    encoder's token width (the DISC branch of
    :func:`disc_modules.policy_configs.config_from_build`).
    """
    from dataclasses import replace

    config = recorded_config(build)
    if config is not None:
        return config
    hyper, target = preset_sizes(build["preset"])
    overrides = dict(build.get("hyper_overrides") or {})
    hyper = replace(hyper, **overrides, task_dim=text_encoder.feature_dim)
    return DISCConfig(
        text=text_config_of(text_encoder),
        obs=_obs_config(build),
        hyper=hyper,
        target=target,
        action_dim=build["action_dim"],
        horizon=build["horizon"],
    )
