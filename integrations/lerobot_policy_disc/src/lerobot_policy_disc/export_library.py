"""``python -m lerobot_policy_disc.export_library PRETRAINED_DIR OUT.safetensors``.

Turns a checkpoint of ``lerobot-train --policy.type=disc``
(``checkpoints/<step>/pretrained_model``: ``config.json``, ``model.safetensors``
and the processor files) into a policy file of :mod:`disc_modules`
(:func:`disc_modules.io.save_policy`), which the library's own harness
evaluates, e.g. ``python recipes/bc_metaworld.py --eval-only --checkpoint OUT``.
The state statistics of the saved preprocessor are folded into the model
(:meth:`DISCPolicy.to_library`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from disc_modules.io import save_policy
from disc_modules.presets import PRESETS
from torch import Tensor

from .modeling_disc import LEROBOT_EPS, DISCPolicy

__all__ = ["export", "library_build", "main", "preprocessor_stats"]

#: The preprocessor LeRobot saves beside the policy.
PREPROCESSOR_FILE = "policy_preprocessor.json"
_HYPER_FIELDS = ("d_model", "num_heads", "win_layers", "num_steps", "win_self_attention")
_TARGET_FIELDS = (
    ("target_hidden", "hidden"),
    ("target_depth", "depth"),
    ("target_activation", "activation"),
)


def preprocessor_stats(pretrained_dir: str | Path) -> tuple[dict[str, dict[str, Tensor]], float]:
    """The normaliser statistics and ``eps`` of a saved LeRobot preprocessor.

    Args:
        pretrained_dir: a ``pretrained_model`` folder holding ``policy_preprocessor.json``.

    Returns:
        ``({feature: {stat: tensor}}, eps)``; ``({}, 1e-8)`` when the pipeline has
        no normaliser step.
    """
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.normalize_processor import NormalizerProcessorStep

    pipeline = PolicyProcessorPipeline.from_pretrained(
        str(pretrained_dir), config_filename=PREPROCESSOR_FILE, local_files_only=True
    )
    for step in pipeline.steps:
        if isinstance(step, NormalizerProcessorStep):
            stats = {
                key: {
                    name: torch.as_tensor(np.asarray(value), dtype=torch.float32)
                    for name, value in group.items()
                }
                for key, group in (step.stats or {}).items()
            }
            return stats, float(step.eps)
    return {}, LEROBOT_EPS


def library_build(policy: DISCPolicy) -> dict:
    """The ``build`` record :func:`disc_modules.io.load_policy` rebuilds ``policy.to_library()`` from.

    The hypernetwork overrides of the config become ``hyper_overrides``; the
    observation-encoder settings and the text encoder's fingerprint are added by
    :func:`~disc_modules.io.save_policy` from the model itself.

    Raises:
        ValueError: target-MLP overrides that differ from the preset's (a library
            policy file rebuilds the target from the preset name alone).
    """
    config = policy.config
    target = PRESETS[config.preset].target
    differ = [
        f"{name}={getattr(config, name)} (preset {config.preset!r}: {getattr(target, field)})"
        for name, field in _TARGET_FIELDS
        if getattr(config, name) is not None and getattr(config, name) != getattr(target, field)
    ]
    if differ:
        raise ValueError(
            "A disc_modules policy file rebuilds the generated target MLP from the preset "
            f"alone, so the target overrides {', '.join(differ)} cannot be exported. "
            "Train with the preset's target (drop --policy.target_*)."
        )
    return {
        "policy": "disc",
        "preset": config.preset,
        "width": None,
        "hyper_overrides": {
            name: getattr(config, name)
            for name in _HYPER_FIELDS
            if getattr(config, name) is not None
        },
        "action_dim": config.action_dim,
        "horizon": config.horizon,
        "text_model": config.text_encoder_path,
        "instruction_style": "natural",
        "paraphrases": "none",
    }


def export(pretrained_dir: str | Path, out: str | Path) -> Path:
    """Load a LeRobot DISC checkpoint folder and write it as a library policy file.

    Args:
        pretrained_dir: ``checkpoints/<step>/pretrained_model``.
        out: the ``.safetensors`` file to write.

    Returns:
        The path written.

    Raises:
        FileNotFoundError: the folder lacks ``config.json``, ``model.safetensors`` or
            the preprocessor.
        ValueError: settings a library policy file cannot hold (see
            :func:`library_build` and :meth:`DISCPolicy.to_library`).
    """
    pretrained_dir = Path(pretrained_dir)
    for name in ("config.json", "model.safetensors", PREPROCESSOR_FILE):
        if not (pretrained_dir / name).is_file():
            raise FileNotFoundError(
                f"{pretrained_dir} holds no {name}: pass a LeRobot checkpoint folder "
                "(checkpoints/<step>/pretrained_model)."
            )
    policy = DISCPolicy.from_pretrained(str(pretrained_dir), local_files_only=True)
    policy.config.device = "cpu"
    policy = policy.to("cpu")
    stats, eps = preprocessor_stats(pretrained_dir)
    build = library_build(policy)
    library = policy.to_library(stats, eps=eps)
    return save_policy(library, out, build)


def main(argv: list[str] | None = None) -> None:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog="python -m lerobot_policy_disc.export_library",
        description="A lerobot-train --policy.type=disc checkpoint as a disc_modules policy "
        "file (state statistics folded into the model).",
    )
    parser.add_argument("pretrained_dir", help="checkpoints/<step>/pretrained_model folder")
    parser.add_argument("out", help="the .safetensors policy file to write")
    args = parser.parse_args(argv)
    try:
        path = export(args.pretrained_dir, args.out)
    except (ValueError, FileNotFoundError) as err:
        parser.exit(2, f"error: {err}\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
