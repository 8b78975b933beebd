"""Run a cell or reuse its record: :func:`run_or_reuse`, the one place that decides it.

A cell's results file is ``results/<study>/runs/<cell>.json``. When it exists and
:meth:`~disc_modules.experiments.study.spec.RunSpec.matches` it, it is reused; when it
exists and differs, nothing is overwritten unless asked (``overwrite=True`` passes the
recipe's own ``--overwrite``). Otherwise the recipe runs in a subprocess (its log beside
the run's other outputs), one line per cell on the console. A cell that evaluates another
cell's policy (``needs``) is reused only while the policy file it evaluated is the one
that cell's record names (same SHA-256); a cell that reads a policy file trained elsewhere
(``policy_sha256``) runs only once the file at its ``checkpoint`` has that SHA-256.

Cells run one at a time in this process by default. ``launcher="submitit"`` hands each
command to `submitit <https://github.com/facebookincubator/submitit>`_ instead (its
``AutoExecutor``: SLURM when there is one, else a local process), so a study runs
unchanged on a cluster; no scheduler of our own.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

from disc_modules.experiments.study.spec import ROOT, RunSpec, SpecError

__all__ = ["CellFailed", "run_or_reuse", "reusable_record", "LAUNCHERS"]

#: how cells are run: in this process, one at a time, or through submitit
LAUNCHERS = ("local", "submitit")


class CellFailed(RuntimeError):
    """A cell's recipe exited with an error (the message names its log)."""


def reusable_record(spec: RunSpec, path: Path, needed: dict[str, dict] | None = None):
    """``(record, differences)`` of the results file at ``path`` (``(None, [])`` if absent)."""
    if not path.is_file():
        return None, []
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        return None, [f"unreadable JSON ({err})"]
    differences = spec.differences(record)
    for name in spec.needs:
        sha = (needed or {}).get(name, {}).get("checkpoint_sha256")
        if sha and record.get("checkpoint_sha256") != sha:
            differences.append(f"it evaluated another policy file than cell {name!r} trained")
    return record, differences


def run_or_reuse(
    spec: RunSpec,
    path: Path,
    *,
    log_dir: Path,
    needed: dict[str, dict] | None = None,
    overwrite: bool = False,
    launcher: str = "local",
    dry_run: bool = False,
    say=print,
) -> dict | None:
    """The record of ``spec``: the one at ``path`` if it is this run, else a fresh run's.

    Args:
        spec: the cell.
        path: its results file.
        log_dir: where the recipe's log goes (``<cell>.log``).
        needed: records of the cells ``spec.needs``, by name.
        overwrite: replace a results file that exists but is another run.
        launcher: one of :data:`LAUNCHERS`.
        dry_run: print what would run; run nothing (returns ``None`` for such a cell).
        say: where the one line per cell goes.

    Raises:
        SpecError: the results file exists, is another run, and ``overwrite`` is off
            (the message lists the differences).
        CellFailed: the recipe failed.
    """
    record, differences = reusable_record(spec, path, needed)
    if record is not None and not differences:
        say(f"[{spec.name}] reused {path}")
        return record
    extra = {}
    if path.exists():
        if not overwrite:
            raise SpecError(
                f"{path} exists but is another run ({'; '.join(differences[:4])}); pass "
                "--overwrite to rerun the cell and replace it."
            )
        extra["overwrite"] = True
    if spec.policy_sha256 is not None and not dry_run:
        _check_policy_file(spec)
    shown = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path  # as records write it
    cmd = spec.command(shown, extra)
    if dry_run:
        say(f"[{spec.name}] would run: {spec.shell(shown)}")
        return None
    log_dir.mkdir(parents=True, exist_ok=True)
    log = log_dir / f"{spec.name}.log"
    path.parent.mkdir(parents=True, exist_ok=True)
    say(f"[{spec.name}] running (log: {log})")
    start = time.monotonic()
    if launcher == "local":
        with open(log, "a") as out:
            code = subprocess.run(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT).returncode
    elif launcher == "submitit":
        code = _submitit(cmd, log_dir, spec.name)
    else:
        raise SpecError(f"unknown launcher {launcher!r}; choose one of {', '.join(LAUNCHERS)}.")
    if code != 0:
        raise CellFailed(f"cell {spec.name} failed (exit code {code}); see {log}.")
    record = json.loads(path.read_text())
    say(f"[{spec.name}] done in {(time.monotonic() - start) / 60:.1f} min -> {path.name}")
    return record


def _check_policy_file(spec: RunSpec) -> None:
    """Raise :class:`SpecError` unless the cell's ``checkpoint`` is the file it reads."""
    from disc_modules.io import file_sha256

    checkpoint = spec.settings.get("checkpoint") or spec.defaults().get("checkpoint")
    file = ROOT / str(checkpoint)
    found = file_sha256(file) if file.is_file() else None
    if found == spec.policy_sha256:
        return
    made_by = sorted(
        str(p.relative_to(ROOT))
        for p in (ROOT / "results").rglob("*.json")
        if f'"checkpoint_sha256": "{spec.policy_sha256}"' in p.read_text(errors="replace")
    )[:3]
    where = f"; records that name it: {', '.join(made_by)}" if made_by else ""
    state = "is missing" if found is None else f"is another file (SHA-256 {found[:12]}...)"
    raise SpecError(
        f"{spec.name} reads the policy file with SHA-256 {spec.policy_sha256[:12]}..., and "
        f"{checkpoint} {state}. Policy files are not tracked: retrain it with its record's "
        f"command, or put that file at {checkpoint}{where}."
    )


def _submitit(cmd: list[str], log_dir: Path, name: str) -> int:
    """Run ``cmd`` as a submitit job and wait for it (SLURM if available, else local)."""
    try:
        import submitit
    except ImportError:
        raise SpecError(
            "--launcher submitit needs the submitit package: pip install submitit."
        ) from None
    executor = submitit.AutoExecutor(folder=str(log_dir / "submitit"))
    executor.update_parameters(name=name, timeout_min=24 * 60)
    job = executor.submit(submitit.helpers.CommandFunction(cmd, cwd=str(ROOT)))
    try:
        job.result()
    except Exception as err:  # submitit re-raises the command's failure
        (log_dir / f"{name}.log").write_text(str(err))
        return 1
    return 0
