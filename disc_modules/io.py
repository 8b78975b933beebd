"""Save and load a trained policy as one safetensors file (weights + build settings).

Loading executes no code from the file and trusts nothing in it: the build
settings are checked against a schema, the model is first built on the
``meta`` device (no memory) and its parameter shapes compared with the file's
tensors before anything is allocated, and no path stored in the file is
opened (the text encoder and any pretrained vision weights come from the
caller; the encoder is checked against the one the policy was trained with).

DISC policies are also saved as a Hugging Face-style directory
(:meth:`disc_modules.policy.DISCPolicy.save_pretrained`: ``config.json`` +
``model.safetensors``), which reuses this module's checks;
:meth:`~disc_modules.policy.DISCPolicy.from_pretrained` reads both formats.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import asdict, fields
from pathlib import Path

import torch
from safetensors.torch import load_model, save_model

from disc_modules.baselines.octo import OCTO_ATTENTION
from disc_modules.guards import file_sha256
from disc_modules.language import TEXT_POOLINGS, FrozenTextEncoder, TextEncoderConfig
from disc_modules.vision import ObsEncoderConfig

__all__ = [
    "save_policy",
    "load_policy",
    "read_build",
    "file_sha256",
    "recorded_policy_file",
    "PolicyFileError",
]

_BUILD_KEY = "disc_build"
#: keys a build record may hold (anything else is refused)
_BUILD_FIELDS = {
    "policy", "preset", "width", "hyper_overrides", "action_dim", "horizon", "text_model",
    "obs_config", "instruction_style", "paraphrases", "text_encoder", "octo_attention",
    "text_pooling",
    "policy_revision", "train_seed",
}  # fmt: skip
#: no integer setting of a policy of this library comes near this; a larger one is crafted
_MAX_INT = 1 << 16


class PolicyFileError(ValueError):
    """A policy file that is not a valid :func:`save_policy` output, or does not match its input."""


def save_policy(policy, path: str | Path, build: dict) -> Path:
    """Write ``policy``'s weights and the settings that rebuild it, atomically.

    Args:
        policy: the trained policy (any policy of the library).
        path: ``.safetensors`` destination.
        build: ``{"policy", "preset", "width", "hyper_overrides", "action_dim", "horizon",
            "text_model", "instruction_style", "train_seed"}``; the observation-encoder config and
            the text encoder's fingerprint are taken from the policy.
    """
    from disc_modules.policies import policy_revision

    _refuse_parametrized(policy)
    path = Path(path)
    meta = dict(build, obs_config=asdict(policy.obs_encoder.config))
    if build.get("policy") == "octo":  # which attention rules the weights were trained under
        meta["octo_attention"] = policy.config.attention
    # the definition the weights were trained under (policies.POLICY_REVISIONS)
    meta["policy_revision"] = policy_revision(build.get("policy", "disc"), meta)
    if getattr(policy, "text_encoder", None) is not None:
        meta["text_encoder"] = policy.text_encoder.fingerprint
    tmp = path.with_name(f".{path.name}.tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(policy, str(tmp), metadata={_BUILD_KEY: json.dumps(meta)})
    os.replace(tmp, path)
    return path


def _refuse_parametrized(policy) -> None:
    from torch.nn.utils import parametrize

    if any(parametrize.is_parametrized(m) for m in policy.modules()):
        raise ValueError(
            "The policy has parametrized weights (LoRA adapters?); fold them in with "
            "disc_modules.baselines.merge_lora(policy) before saving it, so the file "
            "loads into the plain architecture."
        )


def recorded_policy_file(
    record: dict,
    results_file: str | Path,
    missing_ok: bool = False,
    committed: str | Path = "results",
) -> Path:
    """The policy file a results record was evaluated with, checked to be that same file.

    A recipe's results file records ``checkpoint`` (the policy file's path) and
    ``checkpoint_sha256``; a later run that evaluates or adapts "the policy of that
    result" must get the same bytes, not a file retrained or replaced since.

    Run directories (``runs/``) are not committed, so on a fresh clone the recorded path
    is usually gone while the repository keeps a copy of the policy under ``results/``.
    A missing file is then looked up there by its recorded SHA-256: the same bytes, so
    the same policy, under another name (a warning names both paths).

    Args:
        record: the parsed results file.
        results_file: where ``record`` was read from (named in the errors).
        missing_ok: return the recorded path of a file that no longer exists instead of
            raising (a changed file is still an error).
        committed: where copies of policy files are kept (``*.safetensors`` below it,
            relative to the repository root like the recorded paths).

    Returns:
        The policy file's path: the recorded one, or a committed copy with the recorded
        SHA-256. A record without a hash (older runs) is returned unchecked, with a
        warning.

    Raises:
        PolicyFileError: no ``checkpoint`` recorded, the file is missing (and no copy has
            its hash), or its SHA-256 differs from the recorded one.
    """
    if "checkpoint" not in record:
        raise PolicyFileError(f"{results_file} records no policy file ('checkpoint').")
    path = Path(record["checkpoint"])
    if not path.is_file() and missing_ok:
        return path  # nothing to check; the caller only names it (e.g. rebuilding a table)
    expected = record.get("checkpoint_sha256")
    if not path.is_file():
        copy = _copy_with_hash(Path(committed), expected) if expected else None
        if copy is None:
            raise PolicyFileError(
                f"the policy file {path} recorded in {results_file} is missing (paths are "
                f"relative to the repository root), and no file under {committed}/ has its "
                "SHA-256. Policy files are not kept in git (only the release checkpoints): "
                "rerun the record's command to retrain it, or restore a file committed before "
                "with git log --all -- 'results/*.safetensors' and git show COMMIT:PATH."
            )
        warnings.warn(
            f"the policy file {path} recorded in {results_file} is missing; using {copy}, "
            "which has the recorded SHA-256 (the same bytes).",
            stacklevel=2,
        )
        return copy
    if not expected:
        warnings.warn(
            f"{results_file} records no SHA-256 of {path}; its identity is not checked.",
            stacklevel=2,
        )
    elif file_sha256(path) != expected:
        raise PolicyFileError(
            f"{path} is not the file {results_file} was evaluated with (SHA-256 differs); "
            "it was retrained or replaced since."
        )
    return path


def _copy_with_hash(root: Path, sha256: str) -> Path | None:
    """The first ``*.safetensors`` file below ``root`` (sorted by path) whose SHA-256 is
    ``sha256``; ``None`` if there is none or ``root`` does not exist."""
    if not root.is_dir():
        return None
    for candidate in sorted(root.rglob("*.safetensors")):
        if candidate.is_file() and file_sha256(candidate) == sha256:
            return candidate
    return None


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
    """The validated build settings of a :func:`save_policy` file (reads only its header).

    Raises:
        PolicyFileError: not written by :func:`save_policy`, or settings outside the schema.
    """
    from disc_modules.hyper import HyperConfig
    from disc_modules.policies import POLICIES
    from disc_modules.presets import PRESETS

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
    if build.get("preset") not in PRESETS:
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


def _build(build: dict, text_encoder: FrozenTextEncoder):
    from disc_modules.policies import build_policy
    from disc_modules.presets import build_disc_policy

    name = build.get("policy", "disc")
    args = (text_encoder, _obs_config(build), build["action_dim"], build["horizon"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random-init backbones are overwritten by the file
        if name == "disc":
            return build_disc_policy(build["preset"], *args, **build.get("hyper_overrides", {}))
        policy = build_policy(name, *args, build["preset"], build.get("width"))
    if name == "octo":
        # a file from before Octo's block rules records none: it was trained with full attention
        policy.config.attention = build.get("octo_attention", "full")
    return policy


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


def load_policy(path: str | Path, text_encoder: FrozenTextEncoder | None = None):
    """Rebuild and load a policy written by :func:`save_policy` (no code is executed).

    Args:
        path: the ``.safetensors`` file.
        text_encoder: the frozen encoder the policy was trained with. ``None``: the
            packaged default, allowed only when the file says it was trained with it
            (a path recorded in the file is never opened).

    Raises:
        PolicyFileError: invalid settings, another text encoder than the one it was
            trained with, or tensors that do not fit the described architecture.
    """
    build = read_build(path)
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
        skeleton = _build(build, text_encoder)
    _check_shapes(skeleton, path)
    del skeleton
    policy = _build(build, text_encoder)
    load_model(policy, str(path))
    return policy
