"""Does DISC's refinement earn its cost? WIN only (T = 0) against T refinement steps on
ML45 (state), at equal steps and at a budget of WIN-only steps that trains in no more
minutes than T = 1's; and whether the WIN-only cell trained with ``--compile``
(:func:`~disc_modules.experiments.train.trainer.compile_policy`) succeeds as often.

The 30,000-step WIN-only budget is 3x T = 1's 10,000 steps: a T = 1 step costs 4.4x a
WIN-only one in one run of ``benchmarks/throughput.py`` (cpu preset, pooled features,
step times scaled by each process's matmul rate: results/ml45_robustness/
throughput_cpu_mean.json). Measured, the 30,000 WIN-only steps trained in 20.6 min
against 44.6 (T = 1, 10,000 steps) and 71.0 (T = 1, 20,000 steps), seeds 0-2.

Every cell is one ``bc_metaworld`` run (100 demos per task, 45 tasks x 20 evaluation
configurations); only the hypernetwork's refinement settings and the step budget differ.
The T = 1 runs at ``cpu_g4`` (10,000 and 20,000 steps, seeds 0-2) are the ML45 default
study's records (:data:`T1`), read here, not rerun. This study decided the CPU default,
WIN only at 30,000 steps (:func:`disc_modules.presets.default_num_steps`).
"""

from __future__ import annotations

from disc_modules.experiments.study import Comparison, RunSpec, Study

SEEDS = (0, 1, 2)
G4 = {"preset": "cpu_g4", "steps": 10000, "device": "cpu", "progress": False, "threads": 1}

#: T = 1 (the preset's own refinement) at cpu_g4, per step budget and seed: records of the
#: ML45 default study
T1 = {
    10000: tuple(f"results/history/metaworld_ml45_state_g4/seed{s}.json" for s in SEEDS),
    20000: tuple(f"results/history/metaworld_ml45_state_g4_20k/seed{s}.json" for s in SEEDS),
}
#: T = 1 at the cpu preset, seed 0 (the ML45 comparison's DISC)
T1_CPU_SEED0 = "results/history/metaworld_ml45_state.json"

#: the refinement variants: settings beside the preset's
VARIANTS = {
    "t3_separate": {"num_steps": 3, "step_gate": "exp"},  # own blocks per step
    "t3_shared": {"num_steps": 3, "step_gate": "exp", "share_steps": True},  # one set
}


def _cells():
    for seed in SEEDS:
        name = f"win_only_seed{seed}"
        yield RunSpec(name, "bc_metaworld", {**G4, "num_steps": 0, "seed": seed,
                                             "out_dir": f"runs/ml45_refinement/{name}"})  # fmt: skip
    for variant, settings in VARIANTS.items():
        name = f"{variant}_seed0"
        yield RunSpec(name, "bc_metaworld",
                      {**G4, **settings, "out_dir": f"runs/ml45_refinement/{name}"})  # fmt: skip
    for seed in SEEDS:  # equal training minutes: WIN only at 30,000 steps
        name = f"win_only_30k_seed{seed}"
        yield RunSpec(name, "bc_metaworld", {**G4, "num_steps": 0, "steps": 30000, "seed": seed,
                                             "out_dir": f"runs/ml45_refinement/{name}"})  # fmt: skip
    for seed in SEEDS:  # the same WIN-only cell trained with TrainConfig.compile
        name = f"win_only_compiled_seed{seed}"
        yield RunSpec(name, "bc_metaworld", {**G4, "num_steps": 0, "compile": True, "seed": seed,
                                             "out_dir": f"runs/ml45_refinement/{name}"})  # fmt: skip
    # the cpu preset, seed 0: WIN only and T = 1 with the uncapped exp gate
    cpu = {**G4, "preset": "cpu"}
    yield RunSpec("cpu_win_only_seed0", "bc_metaworld",
                  {**cpu, "num_steps": 0, "out_dir": "runs/ml45_refinement/cpu_win_only_seed0"})  # fmt: skip
    yield RunSpec("cpu_t1_exp_seed0", "bc_metaworld",
                  {**cpu, "num_steps": 1, "step_gate": "exp",
                   "out_dir": "runs/ml45_refinement/cpu_t1_exp_seed0"})  # fmt: skip
    yield RunSpec(
        "cpu_win_only_decay001_seed0", "bc_metaworld",
        {"eval_only": True, "checkpoint": "runs/ml45_refinement/cpu_win_only_seed0/policy.safetensors",
         "ensemble_decay": 0.01, "eval_episodes": 20, "progress": False, "threads": 1,
         "out_dir": "runs/ml45_refinement/cpu_win_only_decay001_seed0"},
        needs=("cpu_win_only_seed0",),
    )  # fmt: skip


def _win(steps: int = 10000) -> tuple[str, ...]:
    return tuple(f"win_only{'_30k' if steps == 30000 else ''}_seed{s}" for s in SEEDS)


#: WIN only with ``--compile`` (the trainer's torch.compile of the hypernetwork's tensor
#: core): does the faster step (python benchmarks/throughput.py --compile) train as well?
COMPILED = tuple(f"win_only_compiled_seed{s}" for s in SEEDS)


STUDY = Study(
    name="ml45_refinement",
    question="On ML45 (state), does DISC's refinement (T >= 1) beat the WIN alone (T = 0) "
    "at equal steps, and does WIN only catch up with more steps in fewer training minutes?",
    cells=tuple(_cells()),
    comparisons=(
        Comparison("win_only_30k_vs_t1_20k", _win(30000), T1[20000],
                   ("WIN only, 30,000 steps", "T = 1, 20,000 steps"), headline=True),
        Comparison("win_only_30k_vs_t1_10k", _win(30000), T1[10000],
                   ("WIN only, 30,000 steps", "T = 1, 10,000 steps")),
        Comparison("t1_vs_win_only_10k", T1[10000], _win(),
                   ("T = 1, 10,000 steps", "WIN only, 10,000 steps")),
        Comparison("win_only_30k_vs_10k", _win(30000), _win(),
                   ("WIN only, 30,000 steps", "WIN only, 10,000 steps")),
        Comparison("t3_separate_vs_win_only", ("t3_separate_seed0",), _win()[:1],
                   ("T = 3, own blocks per step", "WIN only")),
        Comparison("t3_shared_vs_win_only", ("t3_shared_seed0",), _win()[:1],
                   ("T = 3, one shared block", "WIN only")),
        Comparison("cpu_t1_vs_win_only", (T1_CPU_SEED0,), ("cpu_win_only_seed0",),
                   ("cpu preset: T = 1", "WIN only")),
        Comparison("cpu_t1_exp_vs_win_only", ("cpu_t1_exp_seed0",), ("cpu_win_only_seed0",),
                   ("cpu preset: T = 1, exp gate", "WIN only")),
        Comparison("win_only_compiled_vs_eager", COMPILED, _win(),
                   ("WIN only, compiled", "WIN only, eager")),
        Comparison("cpu_win_only_decay001_vs_default", ("cpu_win_only_decay001_seed0",),
                   ("cpu_win_only_seed0",),
                   ("WIN only, ensemble decay 0.01", "decay -0.5 (the default)")),
    ),
    bars=(
        ("10,000 steps", (("WIN only", _win()), ("T = 1", T1[10000]))),
        ("equal minutes: WIN only 30,000, T = 1 20,000 steps",
         (("WIN only", _win(30000)), ("T = 1", T1[20000]))),
    ),
)  # fmt: skip
