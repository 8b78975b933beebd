"""Studies as data: run specs, one run-or-reuse rule, and one command per study.

``python -m disc_modules.experiments.study list`` names the studies;
``... run STUDY`` runs (or resumes: finished cells are reused) every cell of one;
``... table STUDY`` rebuilds its tables from the records and ``results/README.md``.
A study is one file in :mod:`disc_modules.experiments.studies`: its question, its cells
(:class:`~disc_modules.experiments.study.spec.RunSpec`) and its comparisons.
"""

from disc_modules.experiments.study.run import CellFailed, run_or_reuse
from disc_modules.experiments.study.spec import NOT_RESULT_SETTINGS, RunSpec, SpecError
from disc_modules.experiments.study.study import Comparison, Study

__all__ = [
    "RunSpec",
    "SpecError",
    "NOT_RESULT_SETTINGS",
    "run_or_reuse",
    "CellFailed",
    "Study",
    "Comparison",
]
