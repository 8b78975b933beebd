"""Save and load a trained policy as one safetensors file (weights + build settings).

Loading executes no code from the file and trusts nothing in it: the build
settings are checked against a schema, the model is first built on the
``meta`` device (no memory) and its parameter shapes compared with the file's
tensors before anything is allocated, and no path stored in the file is
opened (the text encoder and any pretrained vision weights come from the
caller; the encoder is checked against the one the policy was trained with).

The format and its checks live in :mod:`disc_modules.policy_file` (re-exported here:
:class:`PolicyFileError`, :func:`read_build`); this module adds the builders of every
policy of the registry. DISC policies are also saved as a Hugging Face-style directory
(:meth:`disc_modules.policy.DISCPolicy.save_pretrained`: ``config.json`` +
``model.safetensors``), which reuses the same checks;
:meth:`~disc_modules.policy.DISCPolicy.from_pretrained` reads both formats.

Which policy file a results record was evaluated with is an experiment-side question:
:func:`disc_modules.experiments.records.recorded_policy_file`.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

from safetensors.torch import save_model

from disc_modules.guards import file_sha256
from disc_modules.language import FrozenTextEncoder
from disc_modules.policy_file import (
    _BUILD_KEY,
    PolicyFileError,
    _refuse_parametrized,
    load_checked,
    policy_revision,
    read_build,
)
from disc_modules.pretrained import config_of

__all__ = [
    "save_policy",
    "load_policy",
    "read_build",
    "file_sha256",
    "PolicyFileError",
]


def save_policy(policy, path: str | Path, build: dict) -> Path:
    """Write ``policy``'s weights and the settings that rebuild it, atomically.

    Args:
        policy: the trained policy (any policy of the library).
        path: ``.safetensors`` destination.
        build: ``{"policy", "preset", "width", "hyper_overrides", "action_dim", "horizon",
            "text_model", "instruction_style", "train_seed"}``; the observation-encoder config and
            the text encoder's fingerprint are taken from the policy.
    """
    _refuse_parametrized(policy)
    path = Path(path)
    meta = dict(build, obs_config=asdict(policy.obs_encoder.config))
    if build.get("policy") == "octo":  # which attention rules the weights were trained under
        meta["octo_attention"] = policy.config.attention
    # the definition the weights were trained under (policies.POLICY_REVISIONS)
    meta["policy_revision"] = policy_revision(build.get("policy", "disc"), meta)
    if getattr(policy, "text_encoder", None) is not None:
        meta["text_encoder"] = policy.text_encoder.fingerprint
    config = config_of(policy)
    if config is not None:  # the config that rebuilds it; loading prefers it to the fields
        meta["config"] = {"policy": config.policy, **config.to_dict()}
    tmp = path.with_name(f".{path.name}.tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(policy, str(tmp), metadata={_BUILD_KEY: json.dumps(meta)})
    os.replace(tmp, path)
    return path


def _build(build: dict, text_encoder: FrozenTextEncoder):
    from disc_modules.policy_configs import _policy_of_build

    # the record becomes the policy's registered config (config_from_build), so a loaded
    # policy carries the config save_pretrained writes
    return _policy_of_build(build, text_encoder)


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
    # _build looked up at call time: tests watch which device each build runs on
    return load_checked(path, read_build(path), text_encoder, lambda b, t: _build(b, t))
