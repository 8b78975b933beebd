"""The save_pretrained directory format, shared by every policy of the library.

:func:`write_pretrained` writes ``config.json`` (the policy's registered
config, :mod:`disc_modules.policy_configs`, with a ``"policy"`` entry naming it) and
``model.safetensors`` (the weights; its metadata records the format version, the policy
name and definition revision, and the text encoder's fingerprint).
:func:`read_pretrained` reads it back. Loading
executes no code from the files: the config is plain JSON, validated; the policy is
built on the ``meta`` device and its shapes compared with the weights before anything is
allocated; no path stored in a file is opened; a text encoder other than the trained one
is refused.

This is the lowest layer of the format: it builds no policy itself (the caller passes
``build(config, text_encoder) -> policy``), so :class:`~disc_modules.policy.DISCPolicy`,
the baselines (``save_pretrained`` / ``from_pretrained`` methods) and
:func:`disc_modules.policy_configs.load_pretrained` (any policy, any format) share it
without importing each other.

This module is core: it imports no data, environment, training or evaluation code.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import torch
from torch import nn

from disc_modules import policy_file as pf
from disc_modules.configuration import ConfigError, config_from_json
from disc_modules.guards import _file_mode, atomic_write_text
from disc_modules.language import FrozenTextEncoder

__all__ = [
    "CONFIG_NAME",
    "WEIGHTS_NAME",
    "PRETRAINED_FORMAT_KEY",
    "PRETRAINED_FORMAT_VERSION",
    "Build",
    "config_of",
    "write_pretrained",
    "read_pretrained",
    "read_pretrained_config",
    "resolve_pretrained",
    "read_file_build",
]

#: ``build(config, text_encoder) -> policy``: a new, randomly initialised policy
Build = Callable[[object, FrozenTextEncoder], nn.Module]

#: file names of a save_pretrained directory (as Hugging Face's)
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
#: metadata entry marking a save_pretrained weights file, and its format version
PRETRAINED_FORMAT_KEY = "disc_pretrained"
PRETRAINED_FORMAT_VERSION = 1
_MAX_CONFIG_BYTES = 1 << 20


def config_of(policy: nn.Module):
    """The registered config that rebuilds ``policy`` (``None``: assembled from parts).

    ``DISCPolicy.policy_config`` is its ``config`` for DISC; the baselines hold theirs.
    """
    return getattr(policy, "policy_config", None)


def write_pretrained(policy: nn.Module, directory: str | Path, build: Build) -> Path:
    """Write ``config.json`` and ``model.safetensors`` of ``policy`` into ``directory``.

    Each file is written under a temporary name and moved into place (``os.replace``),
    so a reader sees an old or a new file, never a partial one; the weights are replaced
    first, the config last. The text encoder's own weights are not saved (its
    fingerprint is).

    Args:
        policy: a policy built from a registered config
            (:func:`~disc_modules.policy_configs.policy_from_config`,
            ``DISCPolicy.from_config``, :func:`disc_modules.policies.build_policy`).
        directory: where to write (created if missing).
        build: builds a policy of the config (run on the ``meta`` device to check that
            the config still describes the policy's modules).

    Returns:
        ``directory``.

    Raises:
        ValueError: the policy has no config (assembled from parts: use
            :func:`disc_modules.io.save_policy`), or LoRA-parametrized weights.
        ConfigError: its config no longer describes its modules (edited after the build).
    """
    from safetensors.torch import save_model

    config = config_of(policy)
    if config is None:
        raise ValueError(
            f"This {type(policy).__name__} has no registered config (it was assembled from "
            "parts); build it with disc_modules.policy_configs.policy_from_config, or save it "
            "with disc_modules.io.save_policy."
        )
    pf._refuse_parametrized(policy)
    config_text = json.dumps({"policy": config.policy, **config.to_dict()}, indent=2) + "\n"
    with torch.device("meta"), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="ObservationEncoder: no pretrained")
        skeleton = build(config, policy.text_encoder)
    mine = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    problems = pf._shape_problems(skeleton.state_dict(keep_vars=True), mine)
    if problems:
        raise ConfigError(
            f"config: it no longer describes this policy's modules ({problems}); "
            "was the policy's config edited after the build?"
        )
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    # one metadata entry: safetensors writes several in a random order, and a release
    # rewritten from the same tensors should be the same bytes
    record = {
        "version": PRETRAINED_FORMAT_VERSION,
        "policy_revision": pf.config_revision(config),
        "text_encoder": policy.text_encoder.fingerprint,
    }
    if config.policy != "disc":  # absent means DISC: the release files of format 1 have none
        record["policy"] = config.policy
    metadata = {PRETRAINED_FORMAT_KEY: json.dumps(record, sort_keys=True)}
    tmp, target = directory / f".{WEIGHTS_NAME}.tmp", directory / WEIGHTS_NAME
    try:
        save_model(policy, str(tmp), metadata=metadata)
        os.chmod(tmp, _file_mode(target))  # safetensors writes 0600; weights are for all
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    atomic_write_text(directory / CONFIG_NAME, config_text)
    return directory


def read_pretrained_config(directory: str | Path):
    """The validated config of a save_pretrained directory (nothing is built).

    Raises:
        PolicyFileError: no ``config.json``, an oversized one, or an invalid config.
    """
    config_path = Path(directory) / CONFIG_NAME
    if not config_path.is_file():
        raise pf.PolicyFileError(
            f"{directory} holds no {CONFIG_NAME}: not a save_pretrained directory."
        )
    if config_path.stat().st_size > _MAX_CONFIG_BYTES:
        raise pf.PolicyFileError(
            f"{config_path} is {config_path.stat().st_size:,} bytes; a config is a few KB: "
            "the file is corrupt or crafted."
        )
    try:
        return config_from_json(config_path.read_text(encoding="utf-8"))
    except (ConfigError, UnicodeDecodeError) as err:
        raise pf.PolicyFileError(f"{config_path}: {err}") from None


def resolve_pretrained(path_or_name: str | Path) -> Path:
    """Where a ``from_pretrained`` argument points: the path itself, or a release's
    directory when no such path exists and it names a release.

    Raises:
        FileNotFoundError: neither (the message lists what is accepted).
    """
    from disc_modules.release import RELEASES, release_dir

    path = Path(path_or_name)
    if not path.exists() and str(path_or_name) in RELEASES:
        path = release_dir(str(path_or_name))
    if not path.exists():
        raise FileNotFoundError(
            f"No policy at {path_or_name}: give a directory written by save_pretrained, "
            "a .safetensors file written by disc_modules.io.save_policy, or a release "
            f"name ({', '.join(RELEASES)})."
        )
    return path


def read_file_build(path: Path) -> dict:
    """The checked record of a single-file policy (:func:`disc_modules.io.save_policy`).

    Raises:
        PolicyFileError: the file is the weights of a save_pretrained directory (pass the
            directory), or its record is invalid (an earlier revision's file:
            :class:`~disc_modules.policy_file.EarlierFormatError`).
    """
    if PRETRAINED_FORMAT_KEY in pf._read_metadata(path):
        raise pf.PolicyFileError(
            f"{path} is the weights file of a save_pretrained directory; pass the "
            f"directory ({path.parent}), which holds its {CONFIG_NAME}."
        )
    return pf.read_build(path)


def _pretrained_record(path: Path, config) -> dict:
    """The validated ``disc_pretrained`` metadata of a save_pretrained weights file.

    Raises:
        PolicyFileError: not a save_pretrained file, an unreadable record, another policy
            than ``config.json`` names, or weights trained under another definition of
            the policy (``policy_file.POLICY_REVISIONS``).
    """
    raw = pf._read_metadata(path).get(PRETRAINED_FORMAT_KEY)
    if raw is None:
        raise pf.PolicyFileError(
            f"{path} was not written by save_pretrained (no '{PRETRAINED_FORMAT_KEY}' metadata)."
        )
    try:
        record = json.loads(raw)
    except json.JSONDecodeError:
        record = None
    if not isinstance(record, dict) or not isinstance(record.get("text_encoder"), dict):
        raise pf.PolicyFileError(f"{path}: its '{PRETRAINED_FORMAT_KEY}' metadata is unreadable.")
    if record.get("version") != PRETRAINED_FORMAT_VERSION:
        raise pf.PolicyFileError(
            f"{path}: save_pretrained format {record.get('version')!r}; this library reads "
            f"{PRETRAINED_FORMAT_VERSION!r}."
        )
    stored, policy = record.get("policy", "disc"), config.policy
    if stored != policy:
        raise pf.PolicyFileError(
            f"{path} holds {stored!r} weights but {CONFIG_NAME} describes a {policy!r} policy; "
            "the directory mixes two policies' files."
        )
    recorded, current = record.get("policy_revision"), pf.config_revision(config)
    if recorded != current:
        raise pf.PolicyFileError(
            f"{path} was trained under revision {recorded!r} of the {policy} policy; this "
            f"library builds revision {current} (disc_modules.policy_file.POLICY_REVISIONS)."
        )
    return record


def read_pretrained(
    path: str | Path, text_encoder: FrozenTextEncoder | None, build: Build
) -> nn.Module:
    """The policy of a save_pretrained directory, built by ``build`` and loaded (train mode).

    Args:
        path: the directory.
        text_encoder: the encoder the policy was trained with; ``None``: the packaged
            MiniLM, allowed only when the config names it.
        build: ``(config, text_encoder) -> policy``.

    Raises:
        PolicyFileError: an invalid config or weights file, another text encoder than
            the trained one, or tensors that do not fit the config.
    """
    from safetensors.torch import load_model

    path = Path(path)

    weights = path / WEIGHTS_NAME
    config = read_pretrained_config(path)
    if not weights.is_file():
        raise pf.PolicyFileError(
            f"{path} holds no {WEIGHTS_NAME}: not a save_pretrained directory."
        )
    record = _pretrained_record(weights, config)
    if text_encoder is None:
        if config.text.model is not None:
            raise pf.PolicyFileError(
                f"{path} was trained with the text encoder {config.text.model!r}; pass it "
                "(from_pretrained(path, FrozenTextEncoder.from_config(TextEncoderConfig("
                "model=...)))): a path or name stored in a file is never opened."
            )
        text_encoder = FrozenTextEncoder.from_config(config.text)
    pf._check_fingerprint(record["text_encoder"], text_encoder, weights, config.text.model)
    # a path inside a file is never followed: every weight is in the weights file
    clean_config = replace(config, obs=replace(config.obs, pretrained_weights=None))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="ObservationEncoder: no pretrained")
        try:
            with torch.device("meta"):  # shapes only: a crafted size allocates nothing
                skeleton = build(clean_config, text_encoder)
        except ConfigError as err:
            raise pf.PolicyFileError(f"{path / CONFIG_NAME}: {err}") from None
        pf._check_shapes(skeleton, weights, f"{path / CONFIG_NAME} describes", CONFIG_NAME)
        del skeleton
        policy = build(clean_config, text_encoder)
    load_model(policy, str(weights))
    policy.policy_config = config  # a DISCPolicy's setter files a DISCConfig as .config
    return policy
