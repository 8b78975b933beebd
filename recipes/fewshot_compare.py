"""Paired comparison of two few-shot grids: one starting point against another, cell by cell.

    python recipes/fewshot_compare.py --first results/history/fewshot_metaworld_reduced.json:generated
        --second results/history/fewshot_metaworld_reduced_film_lora.json:lora
        --results results/history/fewshot_metaworld_reduced_disc_vs_film_lora.json

Each ``FILE:INIT`` names a results file of ``recipes/fewshot_metaworld.py`` and one of
its starting points (``generated``, ``random``, ``unrelated``, ``lora``). The two must
share tasks, K, adaptation steps and evaluation configurations, and are paired on the
adaptation seeds both have (a grid with a seed more than the other is compared on the
shared ones; the record's ``seeds_left_out`` and the Markdown name the rest), and each cell
(task, K, seed) must have adapted on the same demonstrations (their configuration
seeds are compared): episode ``k`` of a cell is then the same configuration in both,
which makes the difference paired (:mod:`disc_modules.experiments.fewshot_report`). For every (K, step): both success rates and the
paired difference ``first - second`` with 95% intervals of a two-stage bootstrap
(:func:`disc_modules.experiments.stats.run_interval`): adaptation runs (seeds) are resampled
within each task, then episodes within each run, the same draws for both sides.
Episodes of one run share an adapted policy, so resampling them as if independent
would leave out the spread between runs; with one seed that spread cannot be
estimated and the intervals hold episode noise only (the Markdown says so). Bold
where the difference's interval excludes 0. Writes JSON
+ Markdown; refuses to replace a file without ``--overwrite``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from disc_modules.experiments.cli import arg, parse_dataclass
from disc_modules.experiments.fewshot_report import (
    compare,
    markdown,
    overview,
    overview_charts,
    overview_markdown,
)
from disc_modules.experiments.provenance import provenance
from disc_modules.experiments.report import write_json_and_markdown
from disc_modules.guards import UsageError, check_results_path


@dataclass
class Args:
    """Paired comparison of two few-shot grids (recipes/fewshot_metaworld.py results)."""

    first: str = arg("", "FILE:INIT, e.g. results/history/fewshot_metaworld_reduced.json:generated")
    second: str = arg("", "FILE:INIT, e.g. results/history/fewshot_metaworld_reduced_film_lora.json:lora")
    lines: list[str] | None = arg(
        None,
        "FILE:INIT ... (at least two; instead of --first/--second): a chart per K with a line "
        "per entry, each later entry paired against the first",
    )
    results: str = arg("results/fewshot_compare.json", "output JSON (a .md is written beside)")
    overwrite: bool = arg(False, "replace an existing results file")
    threads: int | None = arg(None, "torch CPU threads for the bootstrap (default: all cores)")


def main(argv=None) -> dict:
    args = parse_dataclass(Args, argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        if args.lines is not None and (args.first or args.second):
            raise UsageError("give either --lines or --first/--second, not both.")
        if args.lines is None and (not args.first or not args.second):
            raise UsageError("give --first FILE:INIT and --second FILE:INIT (or --lines).")
        path = check_results_path(Path(args.results), args.overwrite)
        found = overview(args.lines) if args.lines is not None else compare(args.first, args.second)
        record = {**provenance(), "seeds": {"bootstrap": 0}, **found}
    except UsageError as err:
        raise SystemExit(f"error: {err}") from None
    if args.lines is not None:
        charts = overview_charts(record, path)
        record["charts"] = [str(c) for c in charts]
        text = overview_markdown(record, charts)
    else:
        text = markdown(record)
    write_json_and_markdown(path, record, text)
    print(text)
    return record


if __name__ == "__main__":
    main()
