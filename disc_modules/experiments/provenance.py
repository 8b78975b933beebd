"""What every results file records: command, git commit, machine, time."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

import torch

__all__ = ["provenance", "provenance_line"]


#: the checkout this code runs from (disc_modules/experiments/provenance.py -> the root)
REPO = Path(__file__).resolve().parents[2]


def provenance() -> dict:
    """The command line (as :func:`_invocation` writes it), git commit, machine and time.

    ``git_dirty`` says whether tracked files differed from the commit when the run
    started, and ``git_dirty_files`` names them (so a reader can tell a results file
    edited beside the run from changed code).
    """
    repo = REPO  # the checkout this code runs from

    def git(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=10
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    dirty = git("diff", "--name-only", "HEAD").splitlines()  # tracked files, staged or not
    return {
        "command": " ".join(
            shlex.quote(a) for a in ["python", *_invocation(sys.argv, repo, Path.cwd())]
        ),
        "git_commit": git("rev-parse", "HEAD") or "unknown",
        "git_dirty": bool(dirty),
        "git_dirty_files": dirty,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
        "utc_time": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def _invocation(argv: list[str], repo: Path, cwd: Path) -> list[str]:
    """``argv`` as a command to retype, when it ran from the checkout's root ``cwd == repo``:
    a script of the checkout by its path from there (``recipes/bc_metaworld.py``, not
    ``/work/jobs1/recipes/...``), a module of the package as ``-m disc_modules.experiments.stats`` (how
    ``python -m`` was called, which ``sys.argv[0]`` shows as a file path). Anything else,
    and any command run from another directory (whose other arguments are relative to
    it), as given."""
    if not argv or not argv[0].endswith(".py") or cwd.resolve() != repo.resolve():
        return list(argv)
    try:
        where = Path(argv[0]).resolve().relative_to(repo)
    except ValueError:  # a script outside the checkout
        return list(argv)
    if where.parts[0] == "disc_modules":
        parts = where.with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] == "__main__" else parts)
        return ["-m", module, *argv[1:]]
    return [where.as_posix(), *argv[1:]]


def provenance_line(record: dict) -> str:
    """One Markdown line naming the command, commit and machine of a :func:`provenance` record."""
    m = record["machine"]
    cuda = f", CUDA {m['cuda']}" if m.get("cuda") else ""
    dirty = record.get("git_dirty_files") or []
    changed = f" with uncommitted changes to {', '.join(dirty)}" if dirty else ""
    return (
        f"Command: `{record['command']}`; commit `{record['git_commit']}`{changed}; "
        f"machine: {m['processor']}, {m['cpu_count']} CPUs{cuda}."
    )
