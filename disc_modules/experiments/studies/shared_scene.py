"""The shared scene (9 tasks, one scene, so only the instruction tells the task): every
policy at equal training steps and at equal training minutes, trained on the canonical
instructions and evaluated on them (50 scenes per task, with the language-swap test over
10 scenes) and on the same-style held-out wording; WIN-only DISC also on novel wording.

Budgets (``cpu`` preset, 100 demos per task, 300 warm-up steps): every policy at 3,000
steps, the budget of the T = 1 DISC runs; WIN-only DISC at 9,000 steps (the recipe's
default now) and FiLM (20,000), HyPoGen (11,000) and HyperZero (22,000) at about T = 1
DISC's 3,000-step training minutes, from their measured step times
(docs/shared_scene/win_only.md). The language-swap test runs over 10 scenes (20 for
the WIN-only runs) on canonical and novel wording.
"""

from __future__ import annotations

from disc_modules.experiments.study import Comparison, RunSpec, Study

SEEDS = (0, 1, 2)
BASE = {"preset": "cpu", "device": "cpu", "confusion_episodes": 10, "progress": False,
        "threads": 1}  # fmt: skip

#: name -> (settings, seeds with a held-out evaluation)
TRAININGS = {
    "disc_t1_3k": ({"num_steps": 1, "steps": 3000}, SEEDS),
    # the WIN-only runs ran the recipe's 20 language-swap scenes
    "win_only_3k": ({"num_steps": 0, "steps": 3000, "confusion_episodes": 20}, ()),
    "win_only_9k": ({"num_steps": 0, "steps": 9000, "confusion_episodes": 20}, SEEDS),
    "film_3k": ({"policy": "film", "width": 272, "steps": 3000}, SEEDS),
    "hyperzero_3k": ({"policy": "hyperzero", "width": 36, "steps": 3000}, ()),
    "hypogen_3k": ({"policy": "hypogen", "width": 64, "steps": 3000}, SEEDS),
    "dp_3k": ({"policy": "dp", "width": 28, "steps": 3000, "dp_inference_steps": 10}, ()),
    "film_20k": ({"policy": "film", "width": 272, "steps": 20000}, SEEDS),
    "hypogen_11k": ({"policy": "hypogen", "width": 64, "steps": 11000}, SEEDS),
    "hyperzero_22k": ({"policy": "hyperzero", "width": 36, "steps": 22000}, SEEDS),
}
LABELS = {
    "disc_t1_3k": "DISC T = 1, 3,000 steps", "win_only_3k": "WIN-only DISC, 3,000 steps",
    "win_only_9k": "WIN-only DISC, 9,000 steps", "film_3k": "FiLM, 3,000 steps",
    "hyperzero_3k": "HyperZero, 3,000 steps", "hypogen_3k": "HyPoGen, 3,000 steps",
    "dp_3k": "Diffusion Policy, 3,000 steps", "film_20k": "FiLM, 20,000 steps",
    "hypogen_11k": "HyPoGen, 11,000 steps", "hyperzero_22k": "HyperZero, 22,000 steps",
}  # fmt: skip


def _eval(name: str, trained: str, wording: str, settings: dict) -> RunSpec:
    out = f"runs/shared_scene/{name}"
    return RunSpec(name, "bc_shared_scene", {
        "eval_only": True, "checkpoint": f"runs/shared_scene/{trained}/policy.safetensors",
        "instructions": wording, "progress": False, "threads": 1, "out_dir": out,
        **({"dp_inference_steps": 10} if settings.get("policy") == "dp" else {}),
        # the language-swap test runs on novel wording (a policy that ignored the
        # instruction would pass for robust there), not on the held-out set
        **({"confusion_episodes": 0} if wording == "heldout" else {}),
    }, needs=(trained,))  # fmt: skip


def _cells():
    for name, (settings, heldout_seeds) in TRAININGS.items():
        for seed in SEEDS:
            cell = f"{name}_seed{seed}"
            yield RunSpec(cell, "bc_shared_scene", {**BASE, **settings, "seed": seed,
                                                    "out_dir": f"runs/shared_scene/{cell}"})  # fmt: skip
            if seed in heldout_seeds:
                yield _eval(f"{name}_heldout_seed{seed}", cell, "heldout", settings)
            if name == "win_only_9k":
                yield _eval(f"{name}_novel_seed{seed}", cell, "novel", settings)


def runs(name: str, wording: str = "canonical") -> tuple[str, ...]:
    """One training's records, one per seed, on ``wording``."""
    suffix = "" if wording == "canonical" else f"_{wording}"
    return tuple(f"{name}{suffix}_seed{s}" for s in SEEDS)


def _comparisons():
    yield Comparison("win_only_9k_vs_hypogen_11k", runs("win_only_9k"), runs("hypogen_11k"),
                     (LABELS["win_only_9k"], LABELS["hypogen_11k"]), headline=True)  # fmt: skip
    for other in ("disc_t1_3k", "win_only_3k", "film_20k", "hyperzero_22k", "film_3k",
                  "hypogen_3k", "hyperzero_3k", "dp_3k"):  # fmt: skip
        yield Comparison(f"win_only_9k_vs_{other}", runs("win_only_9k"), runs(other),
                         (LABELS["win_only_9k"], LABELS[other]))  # fmt: skip
    yield Comparison("win_only_3k_vs_disc_t1_3k", runs("win_only_3k"), runs("disc_t1_3k"),
                     (LABELS["win_only_3k"], LABELS["disc_t1_3k"]))  # fmt: skip
    for name, (_, heldout_seeds) in TRAININGS.items():
        if heldout_seeds == SEEDS:
            yield Comparison(f"{name}_heldout_vs_canonical", runs(name, "heldout"), runs(name),
                             (f"{LABELS[name]}: same-style held-out", "canonical"))  # fmt: skip
    for other in ("disc_t1_3k", "hypogen_11k", "film_20k", "hyperzero_22k"):
        yield Comparison(f"win_only_9k_vs_{other}_heldout", runs("win_only_9k", "heldout"),
                         runs(other, "heldout"),
                         (f"{LABELS['win_only_9k']}, held-out", f"{LABELS[other]}, held-out"))  # fmt: skip
    yield Comparison("win_only_9k_novel_vs_canonical", runs("win_only_9k", "novel"),
                     runs("win_only_9k"), ("WIN-only DISC, 9,000 steps: novel", "canonical"))  # fmt: skip
    yield Comparison("win_only_9k_novel_vs_heldout", runs("win_only_9k", "novel"),
                     runs("win_only_9k", "heldout"), ("WIN-only DISC: novel", "same-style held-out"))  # fmt: skip


STUDY = Study(
    name="shared_scene",
    question="On the shared scene, where only the instruction tells the task, which policy "
    "succeeds most at equal training minutes, on canonical and on held-out wording?",
    cells=tuple(_cells()),
    comparisons=tuple(_comparisons()),
    bars=tuple(
        (
            LABELS[n],
            tuple(
                (w, runs(n, w))
                for w in ("canonical", "heldout")
                if w == "canonical" or TRAININGS[n][1] == SEEDS
            ),
        )
        for n in ("disc_t1_3k", "win_only_9k", "film_20k", "hypogen_11k", "hyperzero_22k")
    ),  # fmt: skip
    wording=(("WIN-only DISC, 9,000 steps, canonical training", runs("win_only_9k", "novel")),),
)
