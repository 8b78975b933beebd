"""Robustness to wording on the shared scene (9 tasks, one scene, so only the instruction
tells the task): WIN-only DISC at 9,000 steps trained on the 12 training paraphrases per
task with mean-pooled sentence features, on canonical, same-style held-out and novel
wording, with the language-swap test on novel wording (``confusion_episodes``), against
the canonical-trained token-feature runs of the shared-scene study, and against HyperZero
trained the same way at about DISC's training minutes (22,000 steps: the strongest
baseline of the shared-scene study at equal minutes, whose budget it keeps).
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


#: the baselines trained like DISC here (paraphrases, mean pooling): name -> (settings,
#: the wordings they are evaluated on besides canonical)
BASELINES = {
    "hz": ({"policy": "hyperzero", "width": 36, "steps": 22000, "num_steps": None}, ("novel",)),
}
LABELS = {"pm": "WIN-only DISC, 9,000 steps", "hz": "HyperZero, 22,000 steps"}


def _cells():
    trainings = {"pm": ({}, ("heldout", "novel")), **BASELINES}
    for seed in SEEDS:
        for name, (settings, wordings) in trainings.items():
            yield from _training(name, settings, wordings, seed)


def _training(name: str, settings: dict, wordings: tuple[str, ...], seed: int):
    """One training cell and its evaluation cells on ``wordings``."""
    out = f"runs/shared_scene_robust/{name}_seed{seed}"
    # ``None`` drops a DISC setting that does not apply to the baseline
    train = {k: v for k, v in {**TRAIN, **settings}.items() if v is not None}
    yield RunSpec(f"{name}_seed{seed}", "bc_shared_scene", {**train, "seed": seed, "out_dir": out})
    for wording in wordings:
        yield RunSpec(f"{name}_{wording}_seed{seed}", "bc_shared_scene", {
            "eval_only": True, "checkpoint": f"{out}/policy.safetensors",
            "instructions": wording, "eval_episodes": 50, "chunk_mode": "ensemble",
            "out_dir": f"{out}_{wording}", "progress": False, "threads": 1,
            # the language-swap test runs on novel wording (a policy that ignored the
            # instruction would pass for robust there), not on the held-out set
            "confusion_episodes": 10 if wording == "novel" else 0,
        }, needs=(f"{name}_seed{seed}",))  # fmt: skip


def runs(name: str, wording: str = "canonical") -> tuple[str, ...]:
    """One training's records, one per seed, on ``wording``."""
    suffix = "" if wording == "canonical" else f"_{wording}"
    return tuple(f"{name}{suffix}_seed{s}" for s in SEEDS)


def _base(wording: str) -> tuple[str, ...]:
    suffix = "" if wording == "canonical" else f"_{wording}"
    return tuple(f"{BASE}{suffix}_seed{s}.json" for s in SEEDS)


STUDY = Study(
    name="shared_scene_robustness",
    question="On the shared scene, where only the instruction tells the task, does paraphrase "
    "training with mean-pooled sentence features keep DISC within 5 points of its canonical "
    "success on wording written in another style, and level there with the strongest "
    "baseline trained the same way at equal training minutes?",
    cells=tuple(_cells()),
    comparisons=(
        Comparison("pm_novel_vs_canonical", runs("pm", "novel"), runs("pm"),
                   ("novel wording", "canonical"), headline=True),
        Comparison("pm_heldout_vs_canonical", runs("pm", "heldout"), runs("pm"),
                   ("same-style held-out", "canonical")),
        Comparison("pm_vs_hz_novel", runs("pm", "novel"), runs("hz", "novel"),
                   (f"{LABELS['pm']}, novel wording", f"{LABELS['hz']}, novel wording")),
        Comparison("pm_vs_hz_canonical", runs("pm"), runs("hz"),
                   (f"{LABELS['pm']}, canonical", f"{LABELS['hz']}, canonical")),
        Comparison("hz_novel_vs_canonical", runs("hz", "novel"), runs("hz"),
                   (f"{LABELS['hz']}: novel wording", "canonical")),
        Comparison("pm_vs_base_novel", runs("pm", "novel"), _base("novel"),
                   ("paraphrases + mean pooling, novel wording",
                    "canonical training, token features, novel wording")),
        Comparison("pm_vs_base_canonical", runs("pm"), _base("canonical"),
                   ("paraphrases + mean pooling, canonical",
                    "canonical training, token features, canonical")),
    ),
)  # fmt: skip
