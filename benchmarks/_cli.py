"""Command-line options the evaluation benchmarks share.

``env_batch.py``, ``env_reuse.py`` and ``eval_batch.py`` each time a few variants of
one evaluation and write one results file; their ``--repeats``, ``--checkpoint``,
``--results``, ``--overwrite`` and ``--threads`` options mean the same in each and
are declared and checked here once.
"""

from __future__ import annotations

import argparse

import torch

from disc_modules.guards import UsageError, check_results_path

__all__ = ["DEFAULT_CHECKPOINT", "add_run_options", "apply_run_options", "load_any"]

#: the ML45 DISC policy the benchmarks evaluate unless told otherwise: the packaged release
#: (policy files are not kept in git; any path or release name loads through load_any)
DEFAULT_CHECKPOINT = "metaworld-ml45-state"


def add_run_options(
    parser: argparse.ArgumentParser,
    *,
    results: str,
    repeats: int,
    checkpoint: str | None = DEFAULT_CHECKPOINT,
    checkpoint_help: str = "policy evaluated: a file, a save_pretrained directory or a release "
    "name (default: the packaged ML45 DISC release)",
) -> None:
    """Add the shared options to ``parser``.

    Args:
        parser: the benchmark's parser.
        results: default results JSON path (a Markdown twin is written beside it).
        repeats: default number of timed evaluations per variant.
        checkpoint: default policy file (``None``: none unless given).
        checkpoint_help: the ``--checkpoint`` help text.
    """
    parser.add_argument("--repeats", type=int, default=repeats, help="evaluations per variant")
    parser.add_argument("--checkpoint", default=checkpoint, help=checkpoint_help)
    parser.add_argument("--results", default=results, help="results JSON")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --results")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def apply_run_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Check the shared options and set the thread count, before any work.

    Exits through ``parser.error`` (status 2, the reason on stderr) when
    ``--repeats`` is below 1 or ``--results`` exists without ``--overwrite``.
    """
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    try:
        check_results_path(args.results, args.overwrite)
    except UsageError as err:
        parser.error(str(err))
    if args.threads:
        torch.set_num_threads(args.threads)


def load_any(checkpoint: str):
    """A policy from a ``save_policy`` file (any policy of the library), or a DISC
    ``save_pretrained`` directory or release name (:meth:`DISCPolicy.from_pretrained`)."""
    from pathlib import Path

    from disc_modules.experiments.migrate import load_any_policy
    from disc_modules.policy import DISCPolicy

    if Path(checkpoint).is_file():
        return load_any_policy(checkpoint)
    return DISCPolicy.from_pretrained(checkpoint)
