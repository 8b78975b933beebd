"""What a recipe's results record ran with: its preset and its number of refinement
steps.

Experiment side (:mod:`disc_modules.layout`): these read this repository's results files
(``results/``, ``runs/``); the core's save / load (:mod:`disc_modules.io`) knows nothing
of them.
"""

from __future__ import annotations

__all__ = ["recorded_preset", "refinement_steps"]


def recorded_preset(record: dict) -> str:
    """The preset a recipe's results record ran with, resolved.

    Records name it at top level (``"preset"``, since ``auto`` became ``cpu_g4`` on
    CPU); an older record has only its ``args``, where ``auto`` meant ``paper`` on
    CUDA and ``cpu`` otherwise.
    """
    if "preset" in record:
        return record["preset"]
    run = record.get("args", {})
    preset = run.get("preset", "auto")
    if preset != "auto":
        return preset
    on_gpu = bool(record.get("machine", {}).get("cuda")) and run.get("device") != "cpu"
    return "paper" if on_gpu else "cpu"


def refinement_steps(settings: dict, *, recorded: bool, cpu_preset: str = "cpu_g4") -> int | None:
    """The refinement steps T of a DISC run's settings (``None`` for another policy).

    An explicit ``num_steps`` is that number. Without one, a results record (``recorded``)
    ran :data:`~disc_modules.presets.RECORDED_DEFAULT_NUM_STEPS` (T = 1: recipes record the
    resolved count since the CPU default became WIN only), and a run about to start gets
    :func:`~disc_modules.presets.default_num_steps` of the preset it resolves to
    (``cpu_preset``: the recipe's CPU default for ``--preset auto``).
    """
    from disc_modules.presets import (
        RECORDED_DEFAULT_NUM_STEPS,
        default_num_steps,
        resolve_preset,
    )

    if settings.get("policy", "disc") != "disc":
        return None
    if settings.get("num_steps") is not None:
        return settings["num_steps"]
    if recorded:
        return RECORDED_DEFAULT_NUM_STEPS
    from disc_modules.experiments.cli import device_type

    on_cuda = device_type(str(settings.get("device", "auto"))) == "cuda"
    return default_num_steps(resolve_preset(settings.get("preset", "auto"), on_cuda, cpu_preset))
