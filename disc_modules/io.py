"""Save and load a trained DISCPolicy as one safetensors file (weights + build settings)."""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import asdict
from pathlib import Path

from safetensors.torch import load_model, save_model

from disc_modules.language import FrozenTextEncoder, TextEncoderConfig
from disc_modules.policy import DISCPolicy
from disc_modules.presets import build_disc_policy
from disc_modules.vision import ObsEncoderConfig

__all__ = ["save_policy", "load_policy"]


def save_policy(policy: DISCPolicy, path: str | Path, build: dict) -> Path:
    """Write ``policy``'s weights and the settings that rebuild it, atomically.

    Args:
        policy: the trained policy.
        path: ``.safetensors`` destination.
        build: ``{"policy", "preset", "width", "hyper_overrides", "action_dim", "horizon",
            "text_model"}``; the observation-encoder config is taken from the policy.
    """
    from torch.nn.utils import parametrize

    if any(parametrize.is_parametrized(m) for m in policy.modules()):
        raise ValueError(
            "The policy has parametrized weights (LoRA adapters?); fold them in with "
            "disc_modules.baselines.merge_lora(policy) before save_policy, so the file "
            "loads into the plain architecture."
        )
    path = Path(path)
    meta = dict(build, obs_config=asdict(policy.obs_encoder.config))
    tmp = path.with_name(f".{path.name}.tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(policy, str(tmp), metadata={"disc_build": json.dumps(meta)})
    os.replace(tmp, path)
    return path


def load_policy(path: str | Path, text_encoder: FrozenTextEncoder | None = None):
    """Rebuild and load a policy written by :func:`save_policy` (no code is executed)."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
    if "disc_build" not in meta:
        raise ValueError(
            f"{path} was not written by disc_modules.io.save_policy (no 'disc_build' metadata)."
        )
    build = json.loads(meta["disc_build"])
    obs = build["obs_config"]
    obs["image_keys"] = tuple(tuple(k) if isinstance(k, list) else k for k in obs["image_keys"])
    if isinstance(obs.get("state_key"), list):
        obs["state_key"] = tuple(obs["state_key"])
    text_encoder = text_encoder or FrozenTextEncoder.from_config(
        TextEncoderConfig(model=build.get("text_model"))
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random-init backbones are overwritten right below
        name = build.get("policy", "disc")
        args = (text_encoder, ObsEncoderConfig(**obs), build["action_dim"], build["horizon"])
        if name == "disc":
            policy = build_disc_policy(build["preset"], *args, **build.get("hyper_overrides", {}))
        else:
            from disc_modules.policies import (
                build_policy,
            )  # the registry imports this module's users

            policy = build_policy(name, *args, build["preset"], build.get("width"))
    load_model(policy, str(path))
    return policy
