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
from torch import Tensor

from .modeling_disc import LEROBOT_EPS, DISCPolicy

__all__ = ["export", "library_labels", "main", "preprocessor_stats"]

#: The preprocessor LeRobot saves beside the policy.
PREPROCESSOR_FILE = "policy_preprocessor.json"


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


def library_labels(policy: DISCPolicy) -> dict:
    """What the exported file records about the run that trained it (the labels of
    :func:`disc_modules.io.save_policy`): the plugin's preset name, natural instructions,
    no paraphrases. The file's config (:meth:`DISCPolicy.to_library`'s
    ``DISCConfig``, target-MLP overrides included) is what rebuilds the policy."""
    return {"preset": policy.config.preset, "instruction_style": "natural", "paraphrases": "none"}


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
        ValueError: a normalisation a library policy cannot hold
            (:meth:`DISCPolicy.to_library`).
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
    library = policy.to_library(stats, eps=eps)
    return save_policy(library, out, library_labels(policy))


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
