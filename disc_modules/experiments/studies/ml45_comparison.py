"""Every policy on Meta-World ML45 (state), one harness: the same 45 x 100 expert demos,
batch, learning-rate schedule and 45 x 20 evaluation configurations, with temporal
ensembling; each baseline's width matched to the trainable count of DISC at the ``cpu``
preset (``python -m disc_modules.policies``).

Two budgets:

* **Equal steps**: every policy at 10,000 steps and the ``cpu`` preset, DISC with one
  refinement step (T = 1, the authors' config and the recipe's default when these ran).
* **Equal minutes**: the default DISC (``cpu_g4``, WIN only, 30,000 steps; the records
  of ``ml45_refinement``) against each baseline at the steps it trains in the same
  minutes, from the step-time ratios of one ``benchmarks/throughput.py`` run
  (:data:`THROUGHPUT`, scaled by each process's matmul rate): ``steps = 30,000 / ratio``
  rounded to 100 (:data:`EQUAL_MINUTES_STEPS`). Octo-style and Diffusion Policy at
  10,000 steps already train longer than that (10,000 x 9.08 and x 3.49 DISC steps), so
  the default DISC against their 10,000-step runs is a comparison at fewer minutes for DISC.

The runs were made by the former ``recipes/compare_metaworld.py``; their records moved here
unchanged (each names its ``bc_metaworld`` command, commit, machine and seed).
"""

from __future__ import annotations

from disc_modules.experiments.studies.ml45_baselines import ML45_BASELINES
from disc_modules.experiments.study import Comparison, RunSpec, Study

SEEDS = (0, 1, 2)
#: the settings of every cell (those the recipe defaults to differently today are named)
COMMON = {
    "preset": "cpu", "steps": 10000, "warmup_steps": 500, "batch_size": 256,
    "tasks_per_batch": 8, "lr": 0.0005, "eval_episodes": 20, "chunk_mode": "ensemble",
    "device": "cpu", "demos": 100, "progress": False, "threads": 1,
}  # fmt: skip
#: each policy's size knob, matched to DISC's trainable count at the cpu preset
BASELINES = ML45_BASELINES
LABELS = {
    "disc_t1": "DISC T = 1", "film": "FiLM", "hyperzero": "HyperZero", "hypogen": "HyPoGen",
    "octo": "Octo-style", "dp": "Diffusion Policy",
}  # fmt: skip
#: the one-run step times these budgets come from, and the default DISC's steps
THROUGHPUT = "results/ml45_refinement/throughput_cpu.json"
DEFAULT_DISC_STEPS = 30000
#: steps per baseline at the default DISC's training minutes (30,000 / the rate-scaled
#: step ratio of :data:`THROUGHPUT`, rounded to 100; tests/test_study.py rederives them)
EQUAL_MINUTES_STEPS = {"film": 41300, "hyperzero": 47900, "hypogen": 15700, "octo": 3300,
                       "dp": 8600}  # fmt: skip
#: the default DISC, 30,000 steps, seeds 0-2 (ml45_refinement's records)
DEFAULT_DISC = tuple(f"results/ml45_refinement/runs/win_only_30k_seed{s}.json" for s in SEEDS)
#: T = 1 DISC at 10,000 steps, seed 0: the evaluation of the first committed ML45 policy
DISC_T1_SEED0 = "results/history/metaworld_ml45_state.json"
#: seeds run so far at 10,000 steps, where not all three
SEEDS_RUN = {"disc_t1": (0, 1), "dp": (0, 1)}


def _cells():
    for seed in SEEDS:
        if seed > 0:
            name = f"disc_t1_10k_seed{seed}"
            yield RunSpec(name, "bc_metaworld", {**COMMON, "policy": "disc", "num_steps": 1,
                                                 "seed": seed, "out_dir": _out(name)})  # fmt: skip
        for policy, settings in BASELINES.items():
            name = f"{policy}_10k_seed{seed}"
            # seed 0's policy files keep the folder the paraphrase study evaluates
            out = f"runs/compare_ml45_main/{policy}" if seed == 0 else _out(name)
            yield RunSpec(name, "bc_metaworld",
                          {**COMMON, **settings, "seed": seed, "out_dir": out})  # fmt: skip
    for policy, steps in EQUAL_MINUTES_STEPS.items():
        for seed in SEEDS:
            name = f"{policy}_equal_minutes_seed{seed}"
            yield RunSpec(name, "bc_metaworld", {**COMMON, **BASELINES[policy], "steps": steps,
                                                 "seed": seed, "out_dir": _out(name)})  # fmt: skip


def _out(name: str) -> str:
    return f"runs/ml45_comparison/{name}"


def runs(name: str, budget: str = "10k", seeds=SEEDS) -> tuple[str, ...]:
    """One policy's records at one budget (``10k`` or ``equal_minutes``), one per seed."""
    if name == "disc_t1":
        return tuple(DISC_T1_SEED0 if s == 0 else f"disc_t1_10k_seed{s}" for s in seeds)
    return tuple(f"{name}_{budget}_seed{s}" for s in seeds)


def _default_disc(seeds=SEEDS) -> tuple[str, ...]:
    return tuple(DEFAULT_DISC[s] for s in seeds)


def _label_10k(policy: str) -> str:
    """A baseline's 10,000-step side, marked where it trains longer than the default DISC."""
    more = EQUAL_MINUTES_STEPS[policy] < 10000
    return f"{LABELS[policy]}, 10,000 steps{' (more minutes)' if more else ''}"


def _comparisons():
    default = "default DISC (WIN only, cpu_g4), 30,000 steps"
    yield Comparison("default_disc_vs_octo_10k", _default_disc(),
                     runs("octo"),
                     (default, _label_10k("octo")), headline=True)  # fmt: skip
    for policy in ("dp", "hypogen", "film", "hyperzero"):
        seeds = SEEDS_RUN.get(policy, SEEDS)
        yield Comparison(f"default_disc_vs_{policy}_10k", _default_disc(seeds),
                         runs(policy, seeds=seeds), (default, _label_10k(policy)))  # fmt: skip
    for policy, steps in EQUAL_MINUTES_STEPS.items():
        yield Comparison(f"default_disc_vs_{policy}_equal_minutes", _default_disc(),
                         runs(policy, "equal_minutes"),
                         (default, f"{LABELS[policy]}, {steps:,} steps (equal minutes)"))  # fmt: skip
    for policy in BASELINES:  # equal steps against T = 1 DISC (seed 2 of DISC not run)
        seeds = SEEDS_RUN["disc_t1"]
        yield Comparison(f"{policy}_vs_disc_t1_10k", runs(policy, seeds=seeds),
                         runs("disc_t1", seeds=seeds),
                         (f"{LABELS[policy]}, 10,000 steps", "DISC T = 1, 10,000 steps"))  # fmt: skip


STUDY = Study(
    name="ml45_comparison",
    question="On ML45 (state), each scene telling its task, does the default DISC match every "
    "baseline at no more training minutes, and how do they rank at equal steps?",
    cells=tuple(_cells()),
    comparisons=tuple(_comparisons()),
    # per policy: at 10,000 steps (DISC: T = 1) and at the default DISC's minutes (DISC: the
    # default itself), over the seeds both budgets have
    bars=tuple(
        (LABELS[p].replace("DISC T = 1", "DISC"),
         (("10,000 steps", runs(p, seeds=SEEDS_RUN.get(p, SEEDS))),
          ("the default DISC's minutes",
           _default_disc() if p == "disc_t1" else runs(p, "equal_minutes"))))
        for p in ("disc_t1", *BASELINES)
    ),
)  # fmt: skip
