"""The project's headline: every policy at the same training minutes, on both benchmarks.

No cells of its own: it reads the records of two studies.

* **ML45 (state)**, each scene telling its task (``ml45_comparison``): the default DISC
  (``cpu_g4``, WIN only, 30,000 steps) against each baseline at the steps it trains in the
  same minutes (from one ``benchmarks/throughput.py`` run, scaled by each process's matmul
  rate). Canonical instructions; held-out wording at these budgets is not measured on ML45.
* **The shared scene** (``shared_scene``), where only the instruction tells the task:
  WIN-only DISC at 9,000 steps against HyPoGen at 11,000, FiLM at 20,000 and HyperZero at
  22,000 steps (about DISC's minutes), on canonical and on same-style held-out wording.
  Octo-style and Diffusion Policy have no equal-minutes run there.

Seeds 0-2 on every side, paired seed by seed; a comparison whose runs are missing is
listed as not run yet, and the figure leaves those bars out.
"""

from __future__ import annotations

from disc_modules.experiments.studies import ml45_comparison
from disc_modules.experiments.study import Comparison, Study

SEEDS = (0, 1, 2)
LABELS = {"film": "FiLM", "hyperzero": "HyperZero", "hypogen": "HyPoGen", "octo": "Octo-style",
          "dp": "Diffusion Policy"}  # fmt: skip
#: ML45: the default DISC and each baseline at its equal-minutes steps
ML45_DISC = ml45_comparison.DEFAULT_DISC
ML45_STEPS = ml45_comparison.EQUAL_MINUTES_STEPS
#: the shared scene: each baseline's steps at about DISC's 9,000-step minutes
SHARED_STEPS = {"film": 20000, "hyperzero": 22000, "hypogen": 11000}


def _ml45(policy: str) -> tuple[str, ...]:
    return tuple(f"results/ml45_comparison/runs/{policy}_equal_minutes_seed{s}.json" for s in SEEDS)


def _shared(cell: str, heldout: bool = False) -> tuple[str, ...]:
    part = "_heldout" if heldout else ""
    return tuple(f"results/shared_scene/runs/{cell}{part}_seed{s}.json" for s in SEEDS)


def _comparisons():
    disc = "default DISC, 30,000 steps"
    for policy, steps in ML45_STEPS.items():
        yield Comparison(f"ml45_disc_vs_{policy}", ML45_DISC, _ml45(policy),
                         (f"ML45: {disc}", f"{LABELS[policy]}, {steps:,} steps"),
                         headline=policy == "film")  # fmt: skip
    for heldout, where in ((False, "shared scene"), (True, "shared scene, held-out wording")):
        suffix = "_heldout" if heldout else ""
        for policy, steps in SHARED_STEPS.items():
            yield Comparison(
                f"shared_disc_vs_{policy}{suffix}", _shared("win_only_9k", heldout),
                _shared(f"{policy}_{steps // 1000}k", heldout),
                (f"{where}: WIN-only DISC, 9,000 steps", f"{LABELS[policy]}, {steps:,} steps"),
            )  # fmt: skip


def _bars():
    yield ("DISC", (("ML45", ML45_DISC), ("shared scene", _shared("win_only_9k")),
                    ("shared scene, held-out", _shared("win_only_9k", True))))  # fmt: skip
    for policy, label in LABELS.items():
        bars = [("ML45", _ml45(policy))]
        if policy in SHARED_STEPS:
            cell = f"{policy}_{SHARED_STEPS[policy] // 1000}k"
            bars += [("shared scene", _shared(cell)), ("shared scene, held-out", _shared(cell, True))]
        yield (label, tuple(bars))


STUDY = Study(
    name="equal_minutes",
    question="At the same training minutes, which policy succeeds most on ML45 (each scene "
    "telling its task) and on the shared scene (only the instruction telling it), on "
    "canonical and on held-out wording?",
    cells=(),
    comparisons=tuple(_comparisons()),
    bars=tuple(_bars()),
)  # fmt: skip
