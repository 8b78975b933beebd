"""The policy file format of :func:`disc_modules.io.save_policy`: its record (the
policy's registered config, its definition revision, the text encoder's fingerprint and
the labels of the run that wrote it, in the ``disc_build`` metadata, format
:data:`FILE_FORMAT`) and the checks every loader runs before it trusts a file.

The lowest layer of saving and loading: it builds no policy, so :mod:`disc_modules.policy`
(``DISCPolicy.save_pretrained`` / ``from_pretrained``) and :mod:`disc_modules.io` (every
policy of the registry) share it without importing each other's builders. Loading executes
no code from a file and trusts nothing in it: the record is checked against a schema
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
from dataclasses import asdict
from pathlib import Path

import torch

from disc_modules.language import FrozenTextEncoder, TextEncoderConfig

__all__ = [
    "POLICIES",
    "POLICY_REVISIONS",
    "policy_revision",
    "config_revision",
    "OCTO_ATTENTION",
    "FILE_FORMAT",
    "DERIVED_FIELDS",
    "PolicyFileError",
    "EarlierFormatError",
    "read_record",
    "read_build",
    "check_record",
    "recorded_config",
    "load_checked",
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
    """The :data:`POLICY_REVISIONS` entry of policy ``name`` (1 when never bumped), or the
    revision a policy file's record carries.

    Args:
        name: a :data:`POLICIES` name.
        build: the record of the policy file that ran (:func:`read_build`, or
            :func:`disc_modules.experiments.migrate.read_any_build` for an earlier file,
            which infers it): its ``policy_revision``.
    """
    if build is not None and "policy_revision" in build:
        return build["policy_revision"]
    return POLICY_REVISIONS.get(name, 1)


def config_revision(config) -> int:
    """The revision of the definition a registered config builds: the current one
    (:data:`POLICY_REVISIONS`), except an Octo-style config with ``attention="full"``,
    which builds the definition of before the block attention rules (revision 1)."""
    if config.policy == "octo" and config.octo.attention == "full":
        return 1
    return POLICY_REVISIONS.get(config.policy, 1)


_BUILD_KEY = "disc_build"
#: the record format :func:`disc_modules.io.save_policy` writes (its ``"format"`` entry).
#: A record without one is format 1, written by earlier revisions (the preset name,
#: ``hyper_overrides`` and width the recipes assembled a policy from): the core does not
#: read it; :mod:`disc_modules.experiments.migrate` converts it.
FILE_FORMAT = 2
#: what a format-2 record holds (anything else is refused)
_RECORD_FIELDS = {"format", "policy", "config", "policy_revision", "text_encoder", "labels"}
#: what :func:`read_build` derives from the config; a label may not take these names
DERIVED_FIELDS = ("action_dim", "horizon", "text_model", "text_pooling", "obs_config")
_MAX_LABELS, _MAX_LABEL_CHARS = 32, 200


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
        >>> save_file({"w": torch.zeros(2)}, path, metadata={"disc_build": '{"format": 3}'})
        >>> read_build(path)
        Traceback (most recent call last):
          ...
        disc_modules.policy_file.PolicyFileError: .../weights.safetensors: policy file format 3; this library reads format 2 (and converts format 1: disc_modules.experiments.migrate).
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


class EarlierFormatError(PolicyFileError):
    """A policy file written by an earlier revision (record format 1): convert it with
    :mod:`disc_modules.experiments.migrate` (the recipes and benchmarks load such files
    through it).

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> import torch
        >>> from safetensors.torch import save_file
        >>> from disc_modules.policy_file import EarlierFormatError, read_build
        >>> path = Path(tempfile.mkdtemp(), "old.safetensors")
        >>> record = {"policy": "disc", "preset": "cpu", "hyper_overrides": {}}  # no "format"
        >>> save_file({"w": torch.zeros(2)}, path, metadata={"disc_build": json.dumps(record)})
        >>> try:
        ...     read_build(path)
        ... except EarlierFormatError as err:
        ...     print("python -m disc_modules.experiments.migrate" in str(err))
        True
    """


def _check_labels(labels, where) -> dict:
    """``labels`` (a record's run labels): a JSON object of at most 32 scalars."""
    if not isinstance(labels, dict) or len(labels) > _MAX_LABELS:
        raise PolicyFileError(
            f"{where}: labels must be a JSON object of at most {_MAX_LABELS} entries."
        )
    for key, value in labels.items():
        if key in DERIVED_FIELDS or key in _RECORD_FIELDS or len(key) > 64:
            raise PolicyFileError(
                f"{where}: label {key!r} is reserved or too long (reserved: "
                f"{', '.join(sorted({*DERIVED_FIELDS, *_RECORD_FIELDS}))})."
            )
        scalar = value is None or isinstance(value, bool | int | float)
        if not scalar and not (isinstance(value, str) and len(value) <= _MAX_LABEL_CHARS):
            raise PolicyFileError(
                f"{where}: label {key!r} must be a number, a bool, null or a string of at "
                f"most {_MAX_LABEL_CHARS} characters, not {value!r:.80}."
            )
    return labels


def read_record(path: str | Path) -> dict:
    """The raw JSON record of a :func:`~disc_modules.io.save_policy` file, any format
    (reads only its header; nothing in it is checked but that it is a JSON object).

    Raises:
        PolicyFileError: not written by :func:`~disc_modules.io.save_policy`.
    """
    path = Path(path)
    meta = _read_metadata(path)
    if _BUILD_KEY not in meta:
        raise PolicyFileError(
            f"{path} was not written by disc_modules.io.save_policy (no '{_BUILD_KEY}' metadata)."
        )
    try:
        record = json.loads(meta[_BUILD_KEY])
    except json.JSONDecodeError:
        record = None
    if not isinstance(record, dict):
        raise PolicyFileError(f"{path}: the '{_BUILD_KEY}' metadata is not a JSON object.")
    return record


def read_build(path: str | Path) -> dict:
    """The validated record of a :func:`~disc_modules.io.save_policy` file (reads only
    its header), as one flat view.

    Returns:
        ``{"format", "policy", "config", "policy_revision", "text_encoder", "action_dim",
        "horizon", "text_model", "text_pooling", "obs_config", **labels}``: ``config`` is
        the policy's registered config as a dict (:func:`recorded_config` parses it), the
        derived entries (:data:`DERIVED_FIELDS`) are read from it, and the labels are what
        the run that wrote the file recorded about itself (e.g. ``preset``,
        ``train_seed``, ``instruction_style``).

    Raises:
        EarlierFormatError: a format-1 file (earlier revisions):
            :func:`disc_modules.experiments.migrate.read_any_build` reads it.
        PolicyFileError: not written by :func:`~disc_modules.io.save_policy`, another
            format, or a record outside the schema.
    """
    path = Path(path)
    return check_record(read_record(path), path)


def check_record(record: dict, path) -> dict:
    """:func:`read_build`'s checks and view of a raw ``record`` (``path``: named in errors)."""
    from disc_modules.configuration import ConfigError, config_from_dict

    version = record.get("format", 1)
    if version == 1:
        raise EarlierFormatError(
            f"{path} was written by an earlier revision of disc_modules (policy file format "
            f"1); convert it once with python -m disc_modules.experiments.migrate {path} NEW, "
            "or load it with disc_modules.experiments.migrate.load_any_policy."
        )
    if version != FILE_FORMAT:
        raise PolicyFileError(
            f"{path}: policy file format {version!r}; this library reads format {FILE_FORMAT} "
            "(and converts format 1: disc_modules.experiments.migrate)."
        )
    unknown = set(record) - _RECORD_FIELDS
    if unknown:
        raise PolicyFileError(f"{path}: unknown record entries {sorted(unknown)}.")
    if record.get("policy") not in POLICIES:
        raise PolicyFileError(f"{path}: unknown policy {record.get('policy')!r}.")
    if not isinstance(record.get("config"), dict):
        raise PolicyFileError(f"{path}: no config recorded; the file is corrupt.")
    try:
        config = config_from_dict(record["config"])
    except ConfigError as err:
        raise PolicyFileError(f"{path}: its recorded config: {err}") from None
    if config.policy != record["policy"]:
        raise PolicyFileError(
            f"{path}: its recorded config describes a {config.policy!r} policy, the file a "
            f"{record['policy']!r} one; the file is corrupt or was edited."
        )
    _check_positive_int(record.get("policy_revision"), "policy_revision", path)
    if "text_encoder" in record and not isinstance(record["text_encoder"], dict):
        raise PolicyFileError(f"{path}: text_encoder must be a JSON object.")
    labels = _check_labels(record.get("labels", {}), path)
    return {
        **labels,
        "format": FILE_FORMAT,
        "policy": record["policy"],
        "config": record["config"],
        "policy_revision": record["policy_revision"],
        **({"text_encoder": record["text_encoder"]} if "text_encoder" in record else {}),
        "action_dim": config.action_dim,
        "horizon": config.horizon,
        "text_model": config.text.model,
        "text_pooling": config.text.pooling,
        "obs_config": asdict(config.obs),
    }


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


def recorded_config(build: dict):
    """The registered config of a :func:`read_build` record, its
    ``obs.pretrained_weights`` cleared: every weight is in the file, and a path stored in
    a file is never opened."""
    from dataclasses import replace

    from disc_modules.configuration import config_from_dict

    config = config_from_dict(build["config"])
    return replace(config, obs=replace(config.obs, pretrained_weights=None))
