"""Robustness to wording on ML45 state: WIN-only DISC trained on the 50 paraphrases per
task with mean-pooled sentence features, with and without word dropout, evaluated on
canonical, same-style held-out and novel wording (docs/wording.md), against the
token-feature DISC and the baselines of the paraphrase study on the same novel wording,
and Octo-style trained with the same pooled features.
"""

from __future__ import annotations

from disc_modules.experiments.studies import ml45_paraphrases
from disc_modules.experiments.study import Comparison, RunSpec, Study

SEEDS = (0, 1, 2)
#: the training cell: the paraphrase study's WIN-only DISC (cpu preset, 10,000 steps),
#: paraphrase-trained, with mean-pooled sentence features
TRAIN = {
    "preset": "cpu",
    "device": "cpu",
    "eval_episodes": 20,
    "progress": False,
    "steps": 10000,
    "warmup_steps": 500,
    "num_steps": 0,
    "threads": 1,
    "paraphrases": "train",
    "text_pooling": "mean",
}


#: Octo-style (the strongest baseline on novel wording with token features) trained the
#: same way, to see whether pooling helps a baseline as much: its paraphrase-study cell
#: (matched width 104) with mean-pooled features
OCTO_SEEDS = (0, 1, 2)
OCTO = {
    **TRAIN,
    "num_steps": None,
    "policy": "octo",
    "width": 104,
}


#: the control the word-dropout result needs: Octo-style trained with the same word dropout
#: (declared; about 75 minutes a seed on this 2-core CPU, not run yet)
OCTO_WD = {**OCTO, "word_dropout": 0.2}

#: the DISC cell with word dropout (every training string plus 4 variants with each word
#: dropped at 0.2: disc_modules/experiments/data/instruction_augment.py)
WORD_DROPOUT = {**TRAIN, "word_dropout": 0.2}
WD_SEEDS = (0, 1, 2)

#: the same DISC at Octo-style's training minutes. One Octo-style step (width 104, pooled
#: features) costs 2.27x a WIN-only DISC step in one run of ``python benchmarks/throughput.py
#: --device cpu --preset cpu --configs disc/grouped_k8 octo film --refinement-steps 0
#: --text-pooling mean --threads 1 --steps 30`` (``THROUGHPUT``; step times scaled by each
#: process's own matmul rate, since the shared machine's load differs between processes),
#: and the study's own training times give 2.0x (Octo-style 2,470-3,010 s, DISC 1,230-1,515
#: s for 10,000 steps). DISC gets the smaller, 2.0x: 20,000 steps against Octo-style's 10,000.
THROUGHPUT = "results/ml45_robustness/throughput_cpu_mean.json"
EQUAL_TIME_STEPS = 20000
WD_EQUAL_TIME = {**WORD_DROPOUT, "steps": EQUAL_TIME_STEPS}


def _cells():
    yield from _disc_cells()
    yield from _disc_cells("wd", WORD_DROPOUT, WD_SEEDS)
    yield from _disc_cells("wd20k", WD_EQUAL_TIME, WD_SEEDS)
    for prefix, train in (("octo_pm", OCTO), ("octo_wd", OCTO_WD)):
        yield from _octo_cells(prefix, train)


def _octo_cells(prefix: str, train: dict):
    for seed in OCTO_SEEDS:
        out = f"runs/ml45_robust/{prefix}_seed{seed}"
        yield RunSpec(
            f"{prefix}_seed{seed}", "bc_metaworld", {**train, "seed": seed, "out_dir": out}
        )
        yield RunSpec(
            f"{prefix}_novel_seed{seed}",
            "bc_metaworld",
            {
                "eval_only": True,
                "checkpoint": f"{out}/policy.safetensors",
                "instructions": "novel",
                "eval_episodes": 20,
                "progress": False,
                "out_dir": f"{out}_novel",
                "threads": 1,
            },
            needs=(f"{prefix}_seed{seed}",),
        )


def _disc_cells(prefix: str = "pm", train: dict = TRAIN, seeds=SEEDS):
    for seed in seeds:
        out = f"runs/ml45_robust/{prefix}_seed{seed}"
        yield RunSpec(
            f"{prefix}_seed{seed}", "bc_metaworld", {**train, "seed": seed, "out_dir": out}
        )
        for wording in ("heldout", "novel"):
            yield RunSpec(
                f"{prefix}_{wording}_seed{seed}",
                "bc_metaworld",
                {
                    "eval_only": True,
                    "checkpoint": f"{out}/policy.safetensors",
                    "instructions": wording,
                    "eval_episodes": 20,
                    "progress": False,
                    "out_dir": f"{out}_{wording}",
                    "threads": 1,
                },
                needs=(f"{prefix}_seed{seed}",),
            )


def _paraphrase(variant: str, seeds=SEEDS, evaluated: str = "novel") -> tuple[str, ...]:
    """The paraphrase-trained runs of the paraphrase study (``ml45_paraphrases``)."""
    folder = "results/ml45_paraphrases/runs"
    cells = ml45_paraphrases.runs(variant, "paraphrases", evaluated, seeds)
    return tuple(f"{folder}/{c}.json" for c in cells)


def _pm(wording: str, seeds=SEEDS, prefix: str = "pm") -> tuple[str, ...]:
    return tuple(
        f"{prefix}_{wording}_seed{s}" if wording != "canonical" else f"{prefix}_seed{s}"
        for s in seeds
    )


def _wd(wording: str, seeds=WD_SEEDS) -> tuple[str, ...]:
    return _pm(wording, seeds, "wd")


def _wd20k(wording: str, seeds=WD_SEEDS) -> tuple[str, ...]:
    return _pm(wording, seeds, "wd20k")


def _octo_pm(wording: str, seeds=OCTO_SEEDS) -> tuple[str, ...]:
    return _pm(wording, seeds, "octo_pm")


def _octo_wd(wording: str, seeds=OCTO_SEEDS) -> tuple[str, ...]:
    return _pm(wording, seeds, "octo_wd")


_WORDINGS = (("canonical", "canonical"), ("same-style held-out", "heldout"), ("novel", "novel"))

STUDY = Study(
    name="ml45_robustness",
    question="On ML45 (state), does paraphrase training with mean-pooled sentence features "
    "and word dropout keep DISC within 5 points of its canonical success on wording written "
    "in another style, and level with the baselines there at equal training minutes?",
    cells=tuple(_cells()),
    comparisons=(
        # the best DISC: paraphrases + mean pooling + word dropout
        Comparison("wd_novel_vs_canonical", _wd("novel"), _wd("canonical"),
                   ("novel wording", "canonical")),
        Comparison("wd_heldout_vs_canonical", _wd("heldout"), _wd("canonical"),
                   ("same-style held-out", "canonical")),
        # at equal training minutes (Octo-style's 10,000 steps = DISC's 20,000)
        Comparison("wd20k_vs_octo_pooled_novel", _wd20k("novel"), _octo_pm("novel"),
                   ("DISC + word dropout, 20,000 steps, novel", "Octo-style mean pooling, novel")),
        Comparison("wd20k_vs_octo_pooled_canonical", _wd20k("canonical"), _octo_pm("canonical"),
                   ("DISC + word dropout, 20,000 steps, canonical",
                    "Octo-style mean pooling, canonical")),
        # the control: Octo-style with the same word dropout (not run yet)
        Comparison("wd20k_vs_octo_wd_novel", _wd20k("novel"), _octo_wd("novel"),
                   ("DISC + word dropout, 20,000 steps, novel",
                    "Octo-style mean pooling + word dropout, novel")),
        Comparison("octo_wd_vs_pm_novel", _octo_wd("novel"), _octo_pm("novel"),
                   ("Octo-style + word dropout, novel", "Octo-style mean pooling, novel")),
        Comparison("wd20k_novel_vs_canonical", _wd20k("novel"), _wd20k("canonical"),
                   ("20,000 steps: novel wording", "canonical"), headline=True),
        Comparison("wd20k_vs_wd_novel", _wd20k("novel"), _wd("novel"),
                   ("DISC + word dropout, 20,000 steps, novel", "10,000 steps, novel")),
        # which change bought what (novel wording, then canonical)
        Comparison("vs_tokens_novel", _pm("novel"), _paraphrase("win_only"),
                   ("mean pooling, novel", "token features, novel")),
        Comparison("vs_tokens_canonical", _pm("canonical"), _paraphrase("win_only", evaluated="canonical"),
                   ("mean pooling, canonical", "token features, canonical")),
        Comparison("wd_vs_pm_novel", _wd("novel"), _pm("novel"),
                   ("+ word dropout, novel", "mean pooling, novel")),
        Comparison("wd_vs_pm_canonical", _wd("canonical"), _pm("canonical"),
                   ("+ word dropout, canonical", "mean pooling, canonical")),
        Comparison("novel_vs_canonical", _pm("novel"), _pm("canonical"),
                   ("mean pooling: novel wording", "canonical")),
        Comparison("heldout_vs_canonical", _pm("heldout"), _pm("canonical"),
                   ("mean pooling: same-style held-out", "canonical")),
        # DISC against the baselines on novel wording
        Comparison("wd_vs_octo_pooled_novel", _wd("novel"), _octo_pm("novel"),
                   ("DISC + word dropout, novel", "Octo-style mean pooling, novel")),
        Comparison("wd_vs_octo_pooled_canonical", _wd("canonical"), _octo_pm("canonical"),
                   ("DISC + word dropout, canonical", "Octo-style mean pooling, canonical")),
        Comparison("wd_vs_octo_novel", _wd("novel"), _paraphrase("octo"),
                   ("DISC + word dropout, novel", "Octo-style token features, novel")),
        Comparison("wd_vs_hypogen_novel", _wd("novel"), _paraphrase("hypogen"),
                   ("DISC + word dropout, novel", "HyPoGen, novel")),
        Comparison("wd_vs_film_novel", _wd("novel", (1,)), _paraphrase("film", (1,)),
                   ("DISC + word dropout, novel", "FiLM, novel")),
        Comparison("vs_octo_pooled_novel", _pm("novel", OCTO_SEEDS), _octo_pm("novel"),
                   ("DISC mean pooling, novel", "Octo-style mean pooling, novel")),
        Comparison("vs_hypogen_novel", _pm("novel"), _paraphrase("hypogen"),
                   ("DISC mean pooling, novel", "HyPoGen, novel")),
        Comparison("vs_octo_novel", _pm("novel"), _paraphrase("octo"),
                   ("DISC mean pooling, novel", "Octo-style, novel")),
        Comparison("vs_film_novel", _pm("novel", (1,)), _paraphrase("film", (1,)),
                   ("DISC mean pooling, novel", "FiLM, novel")),
        Comparison("octo_pooled_vs_tokens_novel", _octo_pm("novel"), _paraphrase("octo", OCTO_SEEDS),
                   ("Octo-style mean pooling, novel", "Octo-style token features, novel")),
        Comparison("octo_pooled_vs_tokens_canonical", _octo_pm("canonical"),
                   _paraphrase("octo", OCTO_SEEDS, evaluated="canonical"),
                   ("Octo-style mean pooling, canonical", "Octo-style token features, canonical")),
    ),
    bars=(
        ("DISC, token features", (("canonical", _paraphrase("win_only", evaluated="canonical")),
                                  ("same-style held-out", _paraphrase("win_only", evaluated="heldout")),
                                  ("novel", _paraphrase("win_only")))),
        ("DISC, mean pooling", tuple((w, _pm(k)) for w, k in _WORDINGS)),
        ("DISC, + word dropout", tuple((w, _wd(k)) for w, k in _WORDINGS)),
        ("DISC, + word dropout, 20,000 steps", tuple((w, _wd20k(k)) for w, k in _WORDINGS)),
        ("Octo-style, token features", (("canonical", _paraphrase("octo", evaluated="canonical")),
                                        ("same-style held-out", _paraphrase("octo", evaluated="heldout")),
                                        ("novel", _paraphrase("octo")))),
        ("Octo-style, mean pooling", (("canonical", _octo_pm("canonical")),
                                      ("novel", _octo_pm("novel")))),
    ),
    wording=(
        ("DISC, mean pooling", _pm("novel")),
        ("DISC, mean pooling + word dropout", _wd("novel")),
        ("DISC, mean pooling + word dropout, 20,000 steps", _wd20k("novel")),
        ("Octo-style, mean pooling", _octo_pm("novel")),
        ("DISC, token features (paraphrase study)", _paraphrase("win_only")),
        ("Octo-style, token features (paraphrase study)", _paraphrase("octo")),
    ),
)  # fmt: skip
