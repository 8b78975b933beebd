"""Policy files written by earlier revisions: read, load and convert them.

The library's policy files (:func:`disc_modules.io.save_policy`) record the registered
config that rebuilds the policy (format :data:`~disc_modules.policy_file.FILE_FORMAT`).
Files written before configs existed (format 1: no ``"format"`` entry) recorded how the
recipes *assembled* a policy instead: a preset name, ``hyper_overrides``, a baseline's
width, the observation-encoder settings. That history lives here, on the experiment side,
and nowhere in the core: :func:`migrate_build` is the one versioned migration
(:data:`MIGRATIONS`), from a format-1 record to the current one.

* :func:`read_any_build` -- the checked record of a file of either format (a format-1
  file gives its own fields, with ``"format": 1`` and its inferred ``policy_revision``);
* :func:`load_any_policy` -- the policy of a file of either format (what the recipes'
  ``--eval-only``, the benchmarks and the analyses load with);
* ``python -m disc_modules.experiments.migrate OLD NEW`` -- write a format-1 file in the
  current format once (``NEW`` is never overwritten without ``--overwrite``).

Loading stays what the core guarantees: no code from a file runs, the record is checked
against a schema, the policy is built on the ``meta`` device and its shapes compared with
the file's tensors first, no stored path is opened, another text encoder is refused.
"""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

from disc_modules import policy_file as pf
from disc_modules.configuration import PRESET_NAMES, DISCConfig, preset_sizes
from disc_modules.hyper.policy import HyperConfig
from disc_modules.language import TEXT_POOLINGS, FrozenTextEncoder, text_config_of
from disc_modules.vision import ObsEncoderConfig

__all__ = [
    "FORMAT_1_FIELDS",
    "MIGRATIONS",
    "read_format_1",
    "config_of_format_1",
    "migrate_build",
    "read_any_build",
    "hyper_setting",
    "load_any_policy",
    "convert_policy_file",
]

#: the keys a format-1 record may hold (anything else is refused)
FORMAT_1_FIELDS = frozenset({
    "policy", "preset", "width", "hyper_overrides", "action_dim", "horizon", "text_model",
    "obs_config", "instruction_style", "paraphrases", "text_encoder", "octo_attention",
    "text_pooling", "word_dropout", "policy_revision", "train_seed",
    "config",  # the registered config, in the files written after configs existed
})  # fmt: skip
#: format-1 fields that describe the run, not the policy: the labels of the current format
FORMAT_1_LABELS = (
    "preset",
    "width",
    "instruction_style",
    "paraphrases",
    "word_dropout",
    "train_seed",
)
#: no integer setting of a policy of this library comes near this; a larger one is crafted
_MAX_INT = 1 << 16


def _check_ints(value, where: str, path) -> None:
    if isinstance(value, bool) or value is None:
        return
    if isinstance(value, int) and not 0 <= value <= _MAX_INT:
        raise pf.PolicyFileError(f"{path}: {where} = {value} is out of range; the file is corrupt.")
    if isinstance(value, list | tuple):
        for v in value:
            _check_ints(v, where, path)
    if isinstance(value, dict):
        for k, v in value.items():
            _check_ints(v, f"{where}.{k}", path)


def read_format_1(path: str | Path, record: dict | None = None) -> dict:
    """The checked record of a format-1 file (earlier revisions), its own fields.

    Args:
        path: the file.
        record: its raw record, when already read (:func:`disc_modules.policy_file.read_record`).

    Raises:
        PolicyFileError: a record outside the format-1 schema.
    """
    path = Path(path)
    build = dict(record if record is not None else pf.read_record(path))
    if "format" in build:
        raise pf.PolicyFileError(f"{path}: a format-{build['format']} record, not format 1.")
    unknown = set(build) - FORMAT_1_FIELDS
    if unknown:
        raise pf.PolicyFileError(f"{path}: unknown build settings {sorted(unknown)}.")
    if build.get("policy", "disc") not in pf.POLICIES:
        raise pf.PolicyFileError(f"{path}: unknown policy {build.get('policy')!r}.")
    if build.get("preset") not in PRESET_NAMES:
        raise pf.PolicyFileError(f"{path}: unknown preset {build.get('preset')!r}.")
    overrides = build.get("hyper_overrides") or {}
    bad = set(overrides) - {f.name for f in fields(HyperConfig)}
    if bad:
        raise pf.PolicyFileError(
            f"{path}: hyper_overrides names no HyperConfig field: {sorted(bad)}."
        )
    obs = build.get("obs_config") or {}
    bad = set(obs) - {f.name for f in fields(ObsEncoderConfig)}
    if bad:
        raise pf.PolicyFileError(
            f"{path}: obs_config names no ObsEncoderConfig field: {sorted(bad)}."
        )
    if build.get("text_pooling", "tokens") not in TEXT_POOLINGS:
        raise pf.PolicyFileError(
            f"{path}: text_pooling must be one of {TEXT_POOLINGS}, not {build['text_pooling']!r}."
        )
    if build.get("octo_attention", "full") not in pf.OCTO_ATTENTION:
        raise pf.PolicyFileError(
            f"{path}: octo_attention must be one of {pf.OCTO_ATTENTION}, not "
            f"{build['octo_attention']!r}."
        )
    for key in ("width", "hyper_overrides", "action_dim", "horizon", "obs_config"):
        _check_ints(build.get(key), key, path)
    seed = build.get("train_seed")  # files written before it was recorded have none
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise pf.PolicyFileError(f"{path}: train_seed must be an integer, not {seed!r}.")
    pf._check_positive_int(build.get("policy_revision", 1), "policy_revision", path)
    for key in ("action_dim", "horizon"):
        pf._check_positive_int(build.get(key), key, path)
    if "config" in build:  # must parse, and agree with the fields beside it
        config = _recorded_config(build, path)
        for key in ("action_dim", "horizon"):
            if getattr(config, key) != build[key]:
                raise pf.PolicyFileError(
                    f"{path}: its recorded config has {key} = {getattr(config, key)}, the "
                    f"file {build[key]}; the file is corrupt or was edited."
                )
    build["policy"] = build.get("policy", "disc")
    build["policy_revision"] = _revision_of_format_1(build)
    build["format"] = 1
    return build


def _recorded_config(build: dict, path):
    from disc_modules.configuration import ConfigError

    try:
        config = pf.recorded_config(build)
    except ConfigError as err:
        raise pf.PolicyFileError(f"{path}: its recorded config: {err}") from None
    if config.policy != build.get("policy", "disc"):
        raise pf.PolicyFileError(
            f"{path}: its recorded config describes a {config.policy!r} policy, the file a "
            f"{build.get('policy', 'disc')!r} one; the file is corrupt or was edited."
        )
    return config


def _revision_of_format_1(build: dict) -> int:
    """A format-1 file's policy revision: recorded, or inferred from its settings (an
    Octo-style file trained with full attention, or from before the option, is 1)."""
    if "policy_revision" in build:
        return build["policy_revision"]
    name = build.get("policy", "disc")
    if name == "octo" and build.get("octo_attention", "full") == "full":
        return 1
    return pf.POLICY_REVISIONS.get(name, 1)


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


def config_of_format_1(build: dict, text_encoder: FrozenTextEncoder):
    """The registered config that builds the same modules as a format-1 record did.

    Args:
        build: a :func:`read_format_1` record.
        text_encoder: the encoder the policy is loaded with (its width is DISC's
            ``hyper.task_dim``; the config's ``text`` names it).

    Returns:
        The config the record carries, when it has one; else DISC: the preset's sizes
        with the recorded ``hyper_overrides``; a baseline: its family config at the
        recorded width. An Octo file from before Octo's block attention rules (no
        ``octo_attention`` entry) was trained with full attention and gets
        ``octo.attention="full"``.

    Raises:
        ConfigError: a record whose settings make no valid config.
    """
    from disc_modules.policy_configs import policy_config

    if "config" in build:
        return pf.recorded_config(build)
    name = build.get("policy", "disc")
    text = text_config_of(text_encoder)
    obs = _obs_config(build)
    if name == "disc":
        hyper, target = preset_sizes(build["preset"])
        hyper = replace(hyper, **(build.get("hyper_overrides") or {}))
        return DISCConfig(
            text=text,
            obs=obs,
            hyper=replace(hyper, task_dim=text_encoder.feature_dim),
            target=target,
            action_dim=build["action_dim"],
            horizon=build["horizon"],
        )
    config = policy_config(
        name,
        action_dim=build["action_dim"],
        obs=obs,
        horizon=build["horizon"],
        preset=build["preset"],
        width=build.get("width"),
        text=text,
    )
    if name == "octo":
        config.octo.attention = build.get("octo_attention", "full")
        config.validate()
    return config


def _migrate_format_1(build: dict, text_encoder: FrozenTextEncoder) -> dict:
    config = config_of_format_1(build, text_encoder)
    record = {
        "format": pf.FILE_FORMAT,
        "policy": config.policy,
        "config": {"policy": config.policy, **config.to_dict()},
        "policy_revision": build["policy_revision"],
        "labels": {k: build[k] for k in FORMAT_1_LABELS if k in build},
    }
    if "text_encoder" in build:
        record["text_encoder"] = build["text_encoder"]
    return record


#: record format -> the function that lifts a record of it by one format:
#: ``(build, text_encoder) -> record of the next format``
MIGRATIONS = {1: _migrate_format_1}


def migrate_build(build: dict, text_encoder: FrozenTextEncoder) -> dict:
    """The current-format record (:data:`~disc_modules.policy_file.FILE_FORMAT`) of a
    checked record of any earlier format, through :data:`MIGRATIONS` one format at a time.

    Args:
        build: a :func:`read_format_1` record (``"format": 1``).
        text_encoder: the encoder the policy is loaded with.

    Returns:
        ``{"format", "policy", "config", "policy_revision", "labels"[, "text_encoder"]}``,
        what :func:`disc_modules.io.save_policy` would write for the same policy.
    """
    record, version = dict(build), build.get("format", 1)
    while version != pf.FILE_FORMAT:
        if version not in MIGRATIONS:
            raise pf.PolicyFileError(f"No migration from policy file format {version!r}.")
        record = MIGRATIONS[version](record, text_encoder)
        version = record["format"]
    return record


def read_any_build(path: str | Path) -> dict:
    """The checked record of a policy file of either format.

    Returns:
        :func:`disc_modules.policy_file.read_build`'s view of a current file; for a
        format-1 file its own fields (:func:`read_format_1`: ``preset``,
        ``hyper_overrides``, ``width``, ... with ``"format": 1`` and its
        ``policy_revision``).

    Raises:
        PolicyFileError: neither format, or a record outside its schema.
    """
    try:
        return pf.read_build(path)
    except pf.EarlierFormatError:
        return read_format_1(path)


def hyper_setting(build: dict, name: str, default=None):
    """DISC's hypernetwork setting ``name`` (e.g. ``"num_steps"``) of a
    :func:`read_any_build` record, as the recipes' flags state it: an override of the
    recorded preset, ``default`` where the file keeps the preset's value (the flag's
    "default: the preset's").

    A current file gives its config's value where it differs from the preset its labels
    name (every value when it names none); a format-1 file its recorded override.
    """
    if build.get("format", 1) == 1:
        return (build.get("hyper_overrides") or {}).get(name, default)
    hyper = build["config"].get("hyper") if build["policy"] == "disc" else None
    if not isinstance(hyper, dict) or name not in hyper:
        return default
    preset = build.get("preset")
    if preset in PRESET_NAMES and getattr(preset_sizes(preset)[0], name) == hyper[name]:
        return default
    return hyper[name]


def load_any_policy(path: str | Path, text_encoder: FrozenTextEncoder | None = None):
    """The policy of a :func:`disc_modules.io.save_policy` file of either format.

    Args:
        path: the ``.safetensors`` file.
        text_encoder: the encoder it was trained with; ``None``: the packaged MiniLM,
            allowed only when the file says it was trained with it.

    Returns:
        The policy (train mode), with its config at ``policy.policy_config``.

    Raises:
        PolicyFileError: as :func:`disc_modules.io.load_policy`.
    """
    from disc_modules.io import build_from_record, load_policy

    path = Path(path)
    build = read_any_build(path)
    if build["format"] != 1:
        return load_policy(path, text_encoder)
    if text_encoder is None:  # the checks of disc_modules.policy_file.load_checked
        if build.get("text_model") is not None:
            raise pf.PolicyFileError(
                f"{path} was trained with the text encoder {build['text_model']!r}; pass it "
                "(--text-model in the recipes): a path stored in a file is never opened."
            )
        from disc_modules.language import TextEncoderConfig

        text_encoder = FrozenTextEncoder.from_config(
            TextEncoderConfig(pooling=build.get("text_pooling", "tokens"))
        )
    # the core's checks of the current format run on the migrated record too
    view = pf.check_record(migrate_build(build, text_encoder), path)
    return pf.load_checked(path, view, text_encoder, build_from_record)


def convert_policy_file(
    old: str | Path, new: str | Path, text_encoder=None, overwrite: bool = False
) -> Path:
    """Write the policy of a format-1 file ``old`` as a current-format file ``new``.

    The policy is loaded with every check (:func:`load_any_policy`) and saved with
    :func:`disc_modules.io.save_policy`, so ``new`` holds the same tensors and the labels
    of ``old`` (preset, width, instruction style, paraphrases, training seed).

    Raises:
        FileExistsError: ``new`` exists and ``overwrite`` is false.
        PolicyFileError: ``old`` is invalid, or already of the current format.
    """
    from disc_modules.io import save_policy

    old, new = Path(old), Path(new)
    build = read_any_build(old)
    if build["format"] != 1:
        raise pf.PolicyFileError(f"{old} is already of the current format; nothing to convert.")
    if new.exists() and not overwrite:
        raise FileExistsError(f"{new} exists; pass --overwrite to replace it.")
    policy = load_any_policy(old, text_encoder)
    labels = {k: build[k] for k in FORMAT_1_LABELS if k in build}
    return save_policy(policy, new, labels)


def main(argv: list[str] | None = None) -> None:  # pragma: no cover - thin CLI
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m disc_modules.experiments.migrate",
        description="Write a policy file of an earlier revision (format 1) in the current format.",
    )
    parser.add_argument("old", help="the format-1 .safetensors file")
    parser.add_argument("new", help="where to write the current-format file")
    parser.add_argument("--text-model", default=None, help="the text encoder it was trained with")
    parser.add_argument("--overwrite", action="store_true", help="replace NEW if it exists")
    args = parser.parse_args(argv)
    text = None
    if args.text_model is not None:
        from disc_modules.language import TextEncoderConfig

        pooling = read_any_build(args.old).get("text_pooling", "tokens")
        text = FrozenTextEncoder.from_config(
            TextEncoderConfig(model=args.text_model, pooling=pooling)
        )
    try:
        out = convert_policy_file(args.old, args.new, text, args.overwrite)
    except (FileExistsError, pf.PolicyFileError) as err:
        raise SystemExit(f"error: {err}") from None
    print(f"wrote {out}")


if __name__ == "__main__":  # pragma: no cover
    main()
