"""What a recipe's results record ran with: its policy file, its preset and its number
of refinement steps.

Experiment side (:mod:`disc_modules.layout`): these read this repository's results files
(``results/``, ``runs/``); the core's save / load (:mod:`disc_modules.io`) knows nothing
of them.
"""

from __future__ import annotations

import warnings
from pathlib import Path

from disc_modules.guards import file_sha256

__all__ = ["recorded_policy_file", "recorded_preset", "refinement_steps"]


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


def recorded_policy_file(
    record: dict,
    results_file: str | Path,
    missing_ok: bool = False,
    committed: str | Path = "results",
) -> Path:
    """The policy file a results record was evaluated with, checked to be that same file.

    A recipe's results file records ``checkpoint`` (the policy file's path) and
    ``checkpoint_sha256``; a later run that evaluates or adapts "the policy of that
    result" must get the same bytes, not a file retrained or replaced since.

    Run directories (``runs/``) are not committed, so on a fresh clone the recorded path
    is usually gone while the repository keeps a copy of the policy under ``results/``.
    A missing file is then looked up there by its recorded SHA-256: the same bytes, so
    the same policy, under another name (a warning names both paths).

    Args:
        record: the parsed results file.
        results_file: where ``record`` was read from (named in the errors).
        missing_ok: return the recorded path of a file that no longer exists instead of
            raising (a changed file is still an error).
        committed: where copies of policy files are kept (``*.safetensors`` below it,
            relative to the repository root like the recorded paths).

    Returns:
        The policy file's path: the recorded one, or a committed copy with the recorded
        SHA-256. A record without a hash (older runs) is returned unchecked, with a
        warning.

    Raises:
        PolicyFileError: no ``checkpoint`` recorded, the file is missing (and no copy has
            its hash), or its SHA-256 differs from the recorded one.
    """
    from disc_modules.policy_file import PolicyFileError  # torch: only when asked

    if "checkpoint" not in record:
        raise PolicyFileError(f"{results_file} records no policy file ('checkpoint').")
    path = Path(record["checkpoint"])
    if not path.is_file() and missing_ok:
        return path  # nothing to check; the caller only names it (e.g. rebuilding a table)
    expected = record.get("checkpoint_sha256")
    if not path.is_file():
        copy = _copy_with_hash(Path(committed), expected) if expected else None
        if copy is None:
            raise PolicyFileError(
                f"the policy file {path} recorded in {results_file} is missing (paths are "
                f"relative to the repository root), and no file under {committed}/ has its "
                "SHA-256. Policy files are not kept in git (only the release checkpoints): "
                "rerun the record's command to retrain it, or restore a file committed before "
                "with git log --all -- 'results/*.safetensors' and git show COMMIT:PATH."
            )
        warnings.warn(
            f"the policy file {path} recorded in {results_file} is missing; using {copy}, "
            "which has the recorded SHA-256 (the same bytes).",
            stacklevel=2,
        )
        return copy
    if not expected:
        warnings.warn(
            f"{results_file} records no SHA-256 of {path}; its identity is not checked.",
            stacklevel=2,
        )
    elif file_sha256(path) != expected:
        raise PolicyFileError(
            f"{path} is not the file {results_file} was evaluated with (SHA-256 differs); "
            "it was retrained or replaced since."
        )
    return path


def _copy_with_hash(root: Path, sha256: str) -> Path | None:
    """The first ``*.safetensors`` file below ``root`` (sorted by path) whose SHA-256 is
    ``sha256``; ``None`` if there is none or ``root`` does not exist."""
    if not root.is_dir():
        return None
    for candidate in sorted(root.rglob("*.safetensors")):
        if candidate.is_file() and file_sha256(candidate) == sha256:
            return candidate
    return None
