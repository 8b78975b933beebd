"""Save and load a trained policy as one safetensors file (weights + the config that
rebuilds them).

Loading executes no code from the file and trusts nothing in it: the record is checked
against a schema and its config validated, the model is first built on the ``meta``
device (no memory) and its parameter shapes compared with the file's tensors before
anything is allocated, and no path stored in the file is opened (the text encoder and any
pretrained vision weights come from the caller; the encoder is checked against the one the
policy was trained with).

The format and its checks live in :mod:`disc_modules.policy_file` (re-exported here:
:class:`PolicyFileError`, :func:`read_build`). Policies are also saved as a Hugging
Face-style directory (``policy.save_pretrained(dir)``: ``config.json`` +
``model.safetensors``), which reuses the same checks; ``from_pretrained`` reads both.

Files written by earlier revisions (format 1: a preset name and overrides instead of a
config) are converted on the experiment side, by :mod:`disc_modules.experiments.migrate`.
Which policy file a results record was evaluated with is an experiment-side question too:
a study cell names it by SHA-256 (:class:`disc_modules.experiments.study.RunSpec`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from safetensors.torch import save_model

from disc_modules.guards import file_sha256
from disc_modules.language import FrozenTextEncoder
from disc_modules.policy_file import (
    _BUILD_KEY,
    FILE_FORMAT,
    EarlierFormatError,
    PolicyFileError,
    _check_labels,
    _refuse_parametrized,
    config_revision,
    load_checked,
    read_build,
)
from disc_modules.pretrained import config_of

__all__ = [
    "save_policy",
    "load_policy",
    "read_build",
    "file_sha256",
    "PolicyFileError",
    "EarlierFormatError",
]


def save_policy(policy, path: str | Path, labels: dict | None = None) -> Path:
    """Write ``policy``'s weights and the config that rebuilds them, atomically.

    Args:
        policy: a trained policy built from a registered config
            (:func:`~disc_modules.policy_configs.policy_from_config`,
            ``DISCPolicy.from_config``, :func:`disc_modules.policies.build_policy`).
        path: ``.safetensors`` destination.
        labels: what the run that trained it records about itself, read back as entries
            of :func:`read_build` (e.g. ``{"preset": "cpu", "train_seed": 0}``): at most 32
            numbers, bools, nulls or short strings; they never change what is built.

    Returns:
        ``path``.

    Raises:
        ValueError: a policy without a registered config (assembled from parts), LoRA-
            parametrized weights, or labels outside the schema.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from disc_modules.baselines import FiLMConfig
        >>> from disc_modules.io import load_policy, read_build, save_policy
        >>> from disc_modules.policy_configs import FiLMPolicyConfig, policy_from_config
        >>> policy = policy_from_config(FiLMPolicyConfig(action_dim=4, film=FiLMConfig(hidden=32)))
        >>> path = save_policy(policy, Path(tempfile.mkdtemp(), "p.safetensors"), {"train_seed": 3})
        >>> build = read_build(path)
        >>> build["policy"], build["horizon"], build["train_seed"]
        ('film', 8, 3)
        >>> load_policy(path).policy_config == policy.policy_config
        True
    """
    _refuse_parametrized(policy)
    config = config_of(policy)
    if config is None:
        raise ValueError(
            f"This {type(policy).__name__} has no registered config (it was assembled from "
            "parts); build it from one (disc_modules.policy_configs.policy_from_config or "
            "DISCPolicy.from_config) so that its file can rebuild it."
        )
    path = Path(path)
    record = {
        "format": FILE_FORMAT,
        "policy": config.policy,
        "config": {"policy": config.policy, **config.to_dict()},
        # the definition the weights were trained under (policy_file.POLICY_REVISIONS)
        "policy_revision": config_revision(config),
        "labels": _check_labels(dict(labels or {}), "save_policy"),
    }
    if getattr(policy, "text_encoder", None) is not None:
        record["text_encoder"] = policy.text_encoder.fingerprint
    tmp = path.with_name(f".{path.name}.tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(policy, str(tmp), metadata={_BUILD_KEY: json.dumps(record)})
    os.replace(tmp, path)
    return path


def build_from_record(build: dict, text_encoder: FrozenTextEncoder):
    """A new, randomly initialised policy of a :func:`read_build` record's config
    (:func:`disc_modules.policy_configs.build_from_record`)."""
    from disc_modules.policy_configs import build_from_record as build_policy

    return build_policy(build, text_encoder)


def load_policy(path: str | Path, text_encoder: FrozenTextEncoder | None = None):
    """Rebuild and load a policy written by :func:`save_policy` (no code is executed).

    Args:
        path: the ``.safetensors`` file.
        text_encoder: the frozen encoder the policy was trained with. ``None``: the
            packaged default, allowed only when the file says it was trained with it
            (a path recorded in the file is never opened).

    Returns:
        The policy (train mode), with its config at ``policy.policy_config``.

    Raises:
        EarlierFormatError: a file of an earlier revision (format 1); load it with
            :func:`disc_modules.experiments.migrate.load_any_policy`.
        PolicyFileError: invalid settings, another text encoder than the one it was
            trained with, or tensors that do not fit the described architecture.
    """
    # build_from_record looked up at call time: tests watch which device each build runs on
    return load_checked(path, read_build(path), text_encoder, lambda b, t: build_from_record(b, t))
