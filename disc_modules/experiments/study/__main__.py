"""``python -m disc_modules.experiments.study list | run STUDY | table STUDY``.

``run`` runs every cell of a study that has no matching record yet (finished cells are
reused, so an interrupted study resumes), one line per cell; ``table`` rebuilds the
study's comparisons and page from its records, and ``results/README.md``.
"""

from __future__ import annotations

import argparse
import sys

from disc_modules.experiments.studies import STUDIES, load_study
from disc_modules.experiments.study.run import LAUNCHERS, CellFailed
from disc_modules.experiments.study.spec import SpecError
from disc_modules.experiments.study.study import write_results_index


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m disc_modules.experiments.study",
        description="Run, resume and tabulate the repository's studies.",
    )
    sub = parser.add_subparsers(dest="action", required=True)
    sub.add_parser("list", help="name every study, its question, its cells and how many have run")
    run = sub.add_parser("run", help="run the cells of a study that have no record yet")
    run.add_argument("study", help=f"one of: {', '.join(STUDIES)}")
    run.add_argument("--cells", nargs="+", default=None, help="only these cells")
    run.add_argument("--overwrite", action="store_true", help="rerun cells whose record differs")
    run.add_argument("--launcher", choices=LAUNCHERS, default="local",
                     help="local: one at a time here; submitit: through submitit's AutoExecutor")  # fmt: skip
    run.add_argument("--dry-run", action="store_true", help="print what would run")
    run.add_argument("--keep-going", action="store_true",
                     help="after a failed cell, run the others (not those that need it); "
                     "the failures are listed at the end")  # fmt: skip
    table = sub.add_parser("table", help="rebuild a study's tables and results/README.md")
    table.add_argument("study", help=f"one of: {', '.join(STUDIES)}")
    args = parser.parse_args(argv)
    try:
        if args.action == "list":
            for name in STUDIES:
                study = load_study(name)
                done = sum(study.record_path(c.name).is_file() for c in study.cells)
                print(f"{name}: {study.question} ({len(study.cells)} cells, {done} with a record)")
            return 0
        study = load_study(args.study)
        if args.action == "run":
            study.run(
                overwrite=args.overwrite,
                launcher=args.launcher,
                dry_run=args.dry_run,
                only=args.cells,
                keep_going=args.keep_going,
            )
        else:
            study.table()
            print(f"wrote {write_results_index([load_study(n) for n in STUDIES])}")
    except (SpecError, CellFailed) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
