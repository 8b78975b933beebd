"""Paraphrase robustness on ML45 (state): every policy trained on the canonical
instructions or on the 50 paraphrases per task, evaluated on the canonical instructions,
the 10 same-style held-out paraphrases and the 8 novel strings per task (written in
another style by construction: docs/wording.md), 3 training seeds.

Each policy runs at the width that matches DISC's trainable count (``cpu`` preset) for
10,000 steps; Diffusion Policy samples with 10 DDIM steps. Seed 0's canonical-trained
runs are the ML45 comparison's (their records lie in that study's files, listed in
:data:`SEED0_CANONICAL`); their held-out and novel cells evaluate those policy files.
"""

from __future__ import annotations

from disc_modules.experiments.studies.ml45_baselines import ML45_BASELINES
from disc_modules.experiments.study import Comparison, RunSpec, Study

SEEDS = (0, 1, 2)

#: policy -> the settings that define it (baselines at DISC's trainable count)
VARIANTS = {"win_only": {"num_steps": 0}, **ML45_BASELINES}
LABELS = {
    "win_only": "DISC, WIN only", "film": "FiLM", "hyperzero": "HyperZero",
    "hypogen": "HyPoGen", "octo": "Octo-style", "dp": "Diffusion Policy",
}  # fmt: skip

COMMON = {"preset": "cpu", "steps": 10000, "device": "cpu", "progress": False, "threads": 1}
TRAININGS = {"canonical": {}, "paraphrases": {"paraphrases": "train"}}
WORDINGS = ("heldout", "novel")

#: seed 0's canonical-trained runs: (the record of its canonical evaluation, the policy
#: file its held-out and novel cells evaluate)
SEED0_CANONICAL = {
    "win_only": ("results/ml45_refinement/runs/cpu_win_only_seed0.json",
                 "runs/ablation/win_only/policy.safetensors"),
    "film": ("results/ml45_comparison/runs/film_10k_seed0.json",
             "runs/compare_ml45_main/film/policy.safetensors"),
    "hyperzero": ("results/history/metaworld_ml45_state_hyperzero_seed0.json",
                  "results/metaworld_ml45_state_hyperzero.safetensors"),
    "hypogen": ("results/history/metaworld_ml45_state_hypogen_seed0.json",
                "results/metaworld_ml45_state_hypogen.safetensors"),
    "octo": ("results/ml45_comparison/runs/octo_10k_seed0.json",
             "results/metaworld_ml45_state_octo.safetensors"),
    "dp": (None, "results/metaworld_ml45_state_dp.safetensors"),
}  # fmt: skip


def _dp_envs(variant: str, seed: int, wording: str | None, training: str) -> dict:
    """Diffusion Policy's later runs evaluated 10 environments per task at once."""
    if variant != "dp":
        return {}
    if seed > 0 or (wording == "novel" and training == "paraphrases"):
        return {"eval_envs_per_task": 10}
    return {}


def _eval(name, checkpoint, wording, variant, seed, training, needs=()):
    settings = {
        "eval_only": True,
        "checkpoint": checkpoint,
        "instructions": wording,
        "eval_episodes": 20,
        "progress": False,
        "threads": 1,
        "out_dir": f"runs/ml45_paraphrases/{name}",
        **({"dp_inference_steps": 10} if variant == "dp" else {}),
        **_dp_envs(variant, seed, wording, training),
    }
    return RunSpec(name, "bc_metaworld", settings, needs=needs)


def _cells():
    for seed in SEEDS:
        for variant, defines in VARIANTS.items():
            for training, trained_on in TRAININGS.items():
                name = f"{variant}_{training}_seed{seed}"
                out = f"runs/ml45_paraphrases/{name}"
                needs: tuple[str, ...] = (name,)
                if seed == 0 and training == "canonical":
                    record, checkpoint = SEED0_CANONICAL[variant]
                    needs = ()
                    if record is None:  # Diffusion Policy: its DDIM-10 evaluation is a cell
                        yield _eval(name, checkpoint, "canonical", variant, 0, training)
                else:
                    checkpoint = f"{out}/policy.safetensors"
                    settings = {**COMMON, **defines, **trained_on, "seed": seed, "out_dir": out}
                    yield RunSpec(
                        name,
                        "bc_metaworld",
                        {**settings, **_dp_envs(variant, seed, None, training)},
                    )
                for wording in WORDINGS:
                    yield _eval(f"{variant}_{training}_{wording}_seed{seed}", checkpoint,
                                wording, variant, seed, training, needs)  # fmt: skip


def runs(variant: str, training: str, wording: str = "canonical", seeds=SEEDS) -> tuple[str, ...]:
    """The records of one policy, training and wording, one per seed."""
    out = []
    for s in seeds:
        if wording == "canonical" and s == 0 and training == "canonical":
            record = SEED0_CANONICAL[variant][0]
            out.append(record or f"{variant}_canonical_seed0")
        elif wording == "canonical":
            out.append(f"{variant}_{training}_seed{s}")
        else:
            out.append(f"{variant}_{training}_{wording}_seed{s}")
    return tuple(out)


def _comparisons():
    for v, label in LABELS.items():
        for training in TRAININGS:
            yield Comparison(
                f"{v}_{training}_heldout_vs_canonical",
                runs(v, training, "heldout"), runs(v, training),
                (f"{label}, {training}-trained: held-out", "canonical"),
                headline=(v == "win_only" and training == "paraphrases"),
            )  # fmt: skip
        yield Comparison(
            f"{v}_paraphrase_gain_heldout", runs(v, "paraphrases", "heldout"),
            runs(v, "canonical", "heldout"),
            (f"{label}: paraphrase-trained, held-out", "canonical-trained, held-out"),
        )  # fmt: skip
        yield Comparison(
            f"{v}_paraphrases_novel_vs_canonical", runs(v, "paraphrases", "novel"),
            runs(v, "paraphrases"), (f"{label}, paraphrase-trained: novel", "canonical"),
        )  # fmt: skip
        yield Comparison(
            f"{v}_canonical_novel_vs_canonical", runs(v, "canonical", "novel"),
            runs(v, "canonical"), (f"{label}, canonical-trained: novel", "canonical"),
        )  # fmt: skip
        yield Comparison(
            f"{v}_paraphrase_gain_novel", runs(v, "paraphrases", "novel"),
            runs(v, "canonical", "novel"),
            (f"{label}: paraphrase-trained, novel", "canonical-trained, novel"),
        )  # fmt: skip
    for v, label in LABELS.items():
        if v == "win_only":
            continue
        for training in TRAININGS:
            for wording in ("canonical", "heldout", "novel"):
                yield Comparison(
                    f"win_only_vs_{v}_{training}_{wording}",
                    runs("win_only", training, wording), runs(v, training, wording),
                    (f"DISC WIN only, {training}-trained, {wording}",
                     f"{label}, {training}-trained, {wording}"),
                )  # fmt: skip


STUDY = Study(
    name="ml45_paraphrases",
    question="On ML45 (state), how much success does each policy lose on held-out "
    "paraphrases and on wording written in another style, after canonical or paraphrase "
    "training, and which policy keeps the most?",
    cells=tuple(_cells()),
    comparisons=tuple(_comparisons()),
    bars=tuple(
        (
            LABELS[v],
            tuple(
                (f"{t}-trained, {w}", runs(v, t, w))
                for t in TRAININGS
                for w in ("canonical", "heldout", "novel")
            ),
        )
        for v in VARIANTS
    ),  # fmt: skip
    wording=tuple(
        (f"{LABELS[v]}, paraphrase-trained", runs(v, "paraphrases", "novel")) for v in VARIANTS
    ),  # fmt: skip
)
