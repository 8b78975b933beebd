"""Shared-scene benchmark end to end: expert demos -> BC training -> evaluation -> confusion matrix.

    python recipes/bc_shared_scene.py                      # DISC, state observations
    python recipes/bc_shared_scene.py --policy film --seed 1
    python recipes/bc_shared_scene.py --eval-only --checkpoint runs/bc_shared_scene/policy.safetensors \
        --instructions heldout --results runs/bc_shared_scene/heldout.json

Nine tasks, "put the <red|green|blue> block in the <yellow|purple|white> bowl",
in one scene (:mod:`disc_modules.experiments.envs.shared_scene`): all blocks and bowls are
present in every episode and placed at random, so only the instruction says
what to do. This is ``recipes/bc_metaworld.py`` on those tasks, with the same
trainer, flags and guarantees (resume, no overwrite, recorded provenance) and one
other default size (``--preset auto`` is ``cpu`` on a CPU: ``cpu_g4`` scored below
it here), plus a language-swap pass: ``--confusion-episodes`` scenes, each
run with all 9 instructions, give an instructed x achieved matrix that is
appended to the results Markdown and plotted to ``<results stem>_confusion.png``.

Demos go to ``data/shared_scene/<obs>_d<demos>``, runs to ``runs/bc_shared_scene``;
evaluation episode k of every task starts from the same scene.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bc_metaworld  # noqa: E402

from disc_modules.experiments.cli import arg  # noqa: E402
from disc_modules.experiments.envs.metaworld import metaworld_tasks  # noqa: E402
from disc_modules.presets import PRESETS  # noqa: E402


@dataclass
class Args(bc_metaworld.Args):
    """Shared-scene behaviour cloning (collect, train, evaluate, language-swap confusion, report)."""

    # cpu_g4 (the Meta-World default) scored far below cpu here at 3,000 steps, at the same
    # code over three seeds (results/history/shared_scene_state_g4_vs_cpu_current.md)
    cpu_preset: ClassVar[str] = "cpu"

    tasks: list[str] = arg(
        lambda: metaworld_tasks("shared_scene"), "shared-scene tasks (default: all 9)"
    )
    out_dir: str = arg("runs/bc_shared_scene", "logs and checkpoints")
    eval_episodes: int = arg(50, "evaluation episodes (scenes) per task")
    confusion_episodes: int = arg(
        20, "scenes of the language-swap confusion matrix, each run with all 9 instructions"
    )
    preset: str = arg(
        "auto",
        "model size: a preset of disc_modules.presets, or auto (paper on CUDA, cpu otherwise: "
        "cpu_g4 scored below cpu on this benchmark)",
        choices=["auto", *PRESETS],
    )
    # WIN only (the default T at the CPU presets) at 9,000 steps: 94.7% over seeds 0-2, +23.7
    # points over T = 1 at 3,000 steps in about the same minutes (docs/shared_scene/win_only.md)
    steps: int = arg(9_000, "training steps")
    warmup_steps: int = arg(300, "linear warm-up steps")


def main(argv=None) -> dict:
    return bc_metaworld.main(argv, args_class=Args)


if __name__ == "__main__":
    main()
