"""The studies, one file each: ``python -m disc_modules.experiments.study list``.

A study file defines ``STUDY``, a :class:`~disc_modules.experiments.study.Study`: its
question, its cells and its comparisons. Add a study by adding a file and its name to
:data:`STUDIES`.
"""

from __future__ import annotations

import importlib

__all__ = ["STUDIES", "load_study"]

#: every study, by name (the module of the same name in this package)
STUDIES = (
    "equal_minutes",
    "ml45_comparison",
    "ml45_fewshot",
    "ml45_language_swap",
    "ml45_paraphrases",
    "ml45_refinement",
    "ml45_robustness",
    "shared_scene",
    "shared_scene_robustness",
)


def load_study(name: str):
    """The :class:`~disc_modules.experiments.study.Study` named ``name``.

    Raises:
        SpecError: no such study (the message lists them).
    """
    from disc_modules.experiments.study.spec import SpecError

    if name not in STUDIES:
        raise SpecError(f"unknown study {name!r}; the studies are: {', '.join(STUDIES)}.")
    return importlib.import_module(f"{__name__}.{name}").STUDY
