"""Robustness to wording on the shared scene (9 tasks, one scene, so only the instruction
tells the task): WIN-only DISC at 9,000 steps trained on the 12 training paraphrases per
task with mean-pooled sentence features, on canonical, same-style held-out and novel
wording, with the language-swap test on novel wording (``confusion_episodes``), against
the canonical-trained token-feature runs of the shared-scene study.
"""

from __future__ import annotations

from disc_modules.experiments.study import Comparison, RunSpec, Study

SEEDS = (0, 1, 2)
#: the canonical-trained WIN-only runs (token features) this study compares with: the
#: shared-scene study's
BASE = "results/shared_scene/runs/win_only_9k"

TRAIN = {
    "policy": "disc",
    "preset": "cpu",
    "num_steps": 0,
    "steps": 9000,
    "warmup_steps": 300,
    "batch_size": 256,
    "tasks_per_batch": 8,
    "lr": 0.0005,
    "eval_episodes": 50,
    "chunk_mode": "ensemble",
    "device": "cpu",
    "demos": 100,
    "progress": False,
    "threads": 1,
    "confusion_episodes": 0,
    "paraphrases": "train",
    "text_pooling": "mean",
}


def _cells():
    for seed in SEEDS:
        out = f"runs/shared_scene_robust/pm_seed{seed}"
        yield RunSpec(f"pm_seed{seed}", "bc_shared_scene", {**TRAIN, "seed": seed, "out_dir": out})
        for wording, swaps in (("heldout", 0), ("novel", 10)):
            yield RunSpec(
                f"pm_{wording}_seed{seed}",
                "bc_shared_scene",
                {
                    "eval_only": True,
                    "checkpoint": f"{out}/policy.safetensors",
                    "instructions": wording,
                    "eval_episodes": 50,
                    "chunk_mode": "ensemble",
                    "out_dir": f"{out}_{wording}",
                    "progress": False,
                    "confusion_episodes": swaps,  # the language-swap test on novel wording
                    "threads": 1,
                },
                needs=(f"pm_seed{seed}",),
            )


def _pm(wording: str) -> tuple[str, ...]:
    return tuple(
        f"pm_{wording}_seed{s}" if wording != "canonical" else f"pm_seed{s}" for s in SEEDS
    )


def _base(wording: str) -> tuple[str, ...]:
    suffix = "" if wording == "canonical" else f"_{wording}"
    return tuple(f"{BASE}{suffix}_seed{s}.json" for s in SEEDS)


STUDY = Study(
    name="shared_scene_robustness",
    question="On the shared scene, where only the instruction tells the task, does paraphrase "
    "training with mean-pooled sentence features keep DISC within 5 points of its canonical "
    "success on wording written in another style?",
    cells=tuple(_cells()),
    comparisons=(
        Comparison("pm_novel_vs_canonical", _pm("novel"), _pm("canonical"),
                   ("novel wording", "canonical"), headline=True),
        Comparison("pm_heldout_vs_canonical", _pm("heldout"), _pm("canonical"),
                   ("same-style held-out", "canonical")),
        Comparison("pm_vs_base_novel", _pm("novel"), _base("novel"),
                   ("paraphrases + mean pooling, novel wording",
                    "canonical training, token features, novel wording")),
        Comparison("pm_vs_base_canonical", _pm("canonical"), _base("canonical"),
                   ("paraphrases + mean pooling, canonical",
                    "canonical training, token features, canonical")),
    ),
)  # fmt: skip
