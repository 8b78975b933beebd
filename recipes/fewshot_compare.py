"""Paired comparison of two few-shot grids: one starting point against another, cell by cell.

    python recipes/fewshot_compare.py --first results/fewshot_metaworld_reduced.json:generated
        --second results/fewshot_metaworld_reduced_film_lora.json:lora
        --results results/fewshot_metaworld_reduced_disc_vs_film_lora.json

Each ``FILE:INIT`` names a results file of ``recipes/fewshot_metaworld.py`` and one of
its starting points (``generated``, ``random``, ``unrelated``, ``lora``). The two must
share tasks, K, adaptation steps and evaluation configurations, and are paired on the
adaptation seeds both have (a grid with a seed more than the other is compared on the
shared ones; the record's ``seeds_left_out`` and the Markdown name the rest), and each cell
(task, K, seed) must have adapted on the same demonstrations (their configuration
seeds are compared): episode ``k`` of a cell is then the same configuration in both,
which makes the difference paired. For every (K, step): both success rates and the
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

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from disc_modules.experiments.cli import arg, parse_dataclass
from disc_modules.experiments.provenance import provenance, provenance_line
from disc_modules.experiments.report import success_curve_chart, write_json_and_markdown
from disc_modules.experiments.stats import excludes_zero, paired_run_difference, run_interval
from disc_modules.guards import UsageError, check_results_path


@dataclass
class Args:
    """Paired comparison of two few-shot grids (recipes/fewshot_metaworld.py results)."""

    first: str = arg("", "FILE:INIT, e.g. results/fewshot_metaworld_reduced.json:generated")
    second: str = arg("", "FILE:INIT, e.g. results/fewshot_metaworld_reduced_film_lora.json:lora")
    lines: list[str] | None = arg(
        None,
        "FILE:INIT ... (at least two; instead of --first/--second): a chart per K with a line "
        "per entry, each later entry paired against the first",
    )
    results: str = arg("results/fewshot_compare.json", "output JSON (a .md is written beside)")
    overwrite: bool = arg(False, "replace an existing results file")
    threads: int | None = arg(None, "torch CPU threads for the bootstrap (default: all cores)")


def _side(spec: str) -> tuple[str, dict, str]:
    """``(label, record, init)`` of ``FILE:INIT``."""
    path, sep, init = spec.rpartition(":")
    if not sep or not path:
        raise UsageError(f"{spec!r}: give FILE:INIT, e.g. results/x.json:generated.")
    if not Path(path).exists():
        raise UsageError(f"{path}: no such results file.")
    record = json.loads(Path(path).read_text())
    if "outcomes" not in record:
        raise UsageError(
            f"{path} has no per-episode outcomes (written before they were recorded); rerun "
            "its command with --overwrite: the finished cells are reused, nothing is adapted."
        )
    if init not in record["grid"]["inits"]:
        raise UsageError(f"{path} has no {init!r} cells; it has {record['grid']['inits']}.")
    return f"{record.get('policy', 'disc')} {init}", record, init


def _shared_seeds(records: list[dict]) -> list[int]:
    """The adaptation seeds every grid in ``records`` has, in the first grid's order."""
    seeds = [
        s for s in records[0]["grid"]["seeds"] if all(s in r["grid"]["seeds"] for r in records)
    ]
    if not seeds:
        found = " against ".join(str(r["grid"]["seeds"]) for r in records)
        raise UsageError(f"the grids share no adaptation seed ({found}): nothing to pair.")
    return seeds


def _paired(a: dict, b: dict) -> list[int]:
    """The seeds both grids have; raise unless they share their other axes and evaluation
    configurations."""
    for key in ("tasks", "shots", "steps_at"):
        if a["grid"][key] != b["grid"][key]:
            raise UsageError(
                f"the grids differ in {key}: {a['grid'][key]} against {b['grid'][key]}."
            )
    if a["seeds"]["eval_configurations"] != b["seeds"]["eval_configurations"]:
        raise UsageError("the grids were evaluated on different configurations: not paired.")
    return _shared_seeds([a, b])


def _left_out(sides: list[tuple[str, dict]], seeds: list[int]) -> dict[str, list[int]]:
    """``{label: seeds}`` of each side's adaptation seeds that the comparison leaves out."""
    out = {label: [s for s in r["grid"]["seeds"] if s not in seeds] for label, r in sides}
    return {label: left for label, left in out.items() if left}


def _left_out_text(left_out: dict[str, list[int]]) -> str:
    """A sentence naming the seeds without a partner (empty when there are none)."""
    if not left_out:
        return ""
    named = "; ".join(f"{label}: {seeds}" for label, seeds in left_out.items())
    return f" Seeds without a partner in every grid are left out ({named})."


def _outcomes(record: dict, init: str, task: str, shots: int, seed: int, step: int) -> list:
    return record["outcomes"][f"{task}_K{shots}_seed{seed}_{init}"]["steps"][str(step)]


def compare(first: str, second: str, seeds: list[int] | None = None, sides=None) -> dict:
    """Both grids' success and their paired difference per (K, step).

    Args:
        first, second: ``FILE:INIT`` of each side.
        seeds: the adaptation seeds to pair on (default: every seed both grids have);
            each must be in both.
        sides: ``(_side(first), _side(second))`` when the caller has read them already.
    """
    (label_a, a, init_a), (label_b, b, init_b) = sides or (_side(first), _side(second))
    shared = _paired(a, b)
    if seeds is not None:
        missing = [s for s in seeds if s not in shared]
        if missing:
            raise UsageError(f"seeds {missing} are not in both grids (both have {shared}).")
        shared = list(seeds)
    grid = {**a["grid"], "seeds": shared}
    rows = []
    for shots in grid["shots"]:
        for task in grid["tasks"]:
            for seed in grid["seeds"]:
                demos = [
                    r["outcomes"][f"{task}_K{shots}_seed{seed}_{i}"]["demo_configuration_seeds"]
                    for r, i in ((a, init_a), (b, init_b))
                ]
                if demos[0] != demos[1]:
                    raise UsageError(
                        f"{task} K={shots} seed {seed} adapted on other demos ({demos[0]} "
                        f"against {demos[1]}): not paired."
                    )
        for step in grid["steps_at"]:
            wins = [
                [[_outcomes(r, i, t, shots, s, step) for s in grid["seeds"]] for t in grid["tasks"]]
                for r, i in ((a, init_a), (b, init_b))
            ]  # (tasks, seeds, episodes) per side
            est = [run_interval(w) for w in wins]
            diff = paired_run_difference(wins[0], wins[1])
            rows.append({
                "shots": shots, "step": step,
                "episodes": len(grid["tasks"]) * len(grid["seeds"]) * len(wins[0][0][0]),
                "first": {"mean": est[0]["mean"], "ci95": est[0]["ci95"]},
                "second": {"mean": est[1]["mean"], "ci95": est[1]["ci95"]},
                "difference": diff["difference"],
                "difference_ci95": diff["ci95"],
            })  # fmt: skip
    return {
        "first": {"label": label_a, "file": first.rpartition(":")[0], "init": init_a},
        "second": {"label": label_b, "file": second.rpartition(":")[0], "init": init_b},
        "grid": grid,
        "seeds_left_out": _left_out([(label_a, a), (label_b, b)], shared),
        "eval_configurations": a["seeds"]["eval_configurations"],
        "rows": rows,
    }


def _success_text(estimate: dict) -> str:
    """``mean [low, high]`` in % of a ``{"mean", "ci95"}`` estimate."""
    m, (lo, hi) = estimate["mean"], estimate["ci95"]
    return f"{100 * m:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _difference_text(difference: float, ci95: list[float]) -> str:
    """A signed difference in points with its interval, bold where the interval excludes 0."""
    d, (lo, hi) = 100 * difference, (100 * v for v in ci95)
    text = f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]"
    return f"**{text}**" if excludes_zero(ci95) else text


def markdown(record: dict) -> str:
    a, b = record["first"]["label"], record["second"]["label"]
    grid = record["grid"]
    lines = [
        f"# Few-shot adaptation, paired: {a} against {b}",
        "",
        f"`{record['first']['file']}` ({a}) and `{record['second']['file']}` ({b}): "
        f"{len(grid['tasks'])} ML45 test tasks, seeds {grid['seeds']}, the same K-demo "
        "subsets and evaluation configurations per cell. Success in % with 95% intervals of a "
        "two-stage bootstrap (adaptation runs resampled within each task, then episodes; "
        "tasks fixed); difference = first - second on the same episodes, bold where its "
        "interval excludes 0. "
        + (
            "There is one adaptation seed per task, so the spread between adaptation runs "
            "cannot be estimated: the intervals hold evaluation noise only and would widen "
            "with more seeds."
            if len(grid["seeds"]) == 1
            else f"{len(grid['seeds'])} adaptation seeds per task."
        )
        + _left_out_text(record["seeds_left_out"]),
        "",
        f"| K | step | {a} | {b} | difference [95% CI] | episodes |",
        "|---|---|---|---|---|---|",
    ]
    for r in record["rows"]:
        text = _difference_text(r["difference"], r["difference_ci95"])
        lines.append(
            f"| {r['shots']} | {r['step']} | {_success_text(r['first'])} | "
            f"{_success_text(r['second'])} | {text} | {r['episodes']} |"
        )
    lines += ["", provenance_line(record), ""]
    return "\n".join(lines)


def overview(specs: list[str]) -> dict:
    """Every entry's success per (K, step), and each later entry paired against the first."""
    if len(specs) < 2:
        raise UsageError(f"--lines takes at least two FILE:INIT entries, got {len(specs)}.")
    sides = [_side(spec) for spec in specs]
    seeds = _shared_seeds([record for _, record, _ in sides])  # one seed set for every line
    # each later entry first, so the difference reads "entry minus reference"
    pairs = [  # each checks the pairing; every file is read once, above
        compare(spec, specs[0], seeds, (side, sides[0]))
        for spec, side in zip(specs[1:], sides[1:], strict=True)
    ]
    first = pairs[0]
    entries = [dict(first["second"], rows=[r["second"] for r in first["rows"]])]
    for pair in pairs:
        entries.append(dict(pair["first"], rows=[r["first"] for r in pair["rows"]]))
    labels = [e["label"] for e in entries]
    if len(set(labels)) != len(labels):
        raise UsageError(f"two entries share a label ({labels}): give each policy/init once.")
    keys = [
        {"shots": r["shots"], "step": r["step"], "episodes": r["episodes"]} for r in first["rows"]
    ]
    return {
        "grid": first["grid"],
        "seeds_left_out": _left_out([(label, record) for label, record, _ in sides], seeds),
        "eval_configurations": first["eval_configurations"],
        "keys": keys,
        "entries": entries,
        "against_first": [
            {
                "label": pair["first"]["label"],
                "rows": [
                    {"difference": r["difference"], "difference_ci95": r["difference_ci95"]}
                    for r in pair["rows"]
                ],
            }
            for pair in pairs
        ],
    }


def overview_markdown(record: dict, charts: list[Path]) -> str:
    grid, entries = record["grid"], record["entries"]
    ref = entries[0]["label"]
    seeds = len(grid["seeds"])
    lines = [
        f"# Few-shot adaptation: {', '.join(e['label'] for e in entries)}",
        "",
        "Files: " + "; ".join(f"{e['label']}: `{e['file']}`" for e in entries) + ". "
        f"{len(grid['tasks'])} ML45 test tasks, seeds {grid['seeds']}, the same K-demo subsets "
        "and evaluation configurations per cell. Success in % with 95% intervals of a "
        "two-stage bootstrap (adaptation runs resampled within each task, then episodes; "
        f"tasks fixed); 'minus {ref}': paired difference on the same episodes, bold where its "
        "interval excludes 0. "
        + (
            "One adaptation seed per task: the intervals hold evaluation noise only."
            if seeds == 1
            else f"{seeds} adaptation seeds per task."
        )
        + _left_out_text(record["seeds_left_out"]),
        "",
    ]
    for chart in charts:
        lines += [f"![success vs steps]({chart.name})", ""]
    header = ["K", "step", *(e["label"] for e in entries)]
    header += [f"{o['label']} minus {ref}" for o in record["against_first"]]
    lines += ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for i, key in enumerate(record["keys"]):
        cells = [str(key["shots"]), str(key["step"])]
        cells += [_success_text(e["rows"][i]) for e in entries]
        for o in record["against_first"]:
            cells.append(
                _difference_text(o["rows"][i]["difference"], o["rows"][i]["difference_ci95"])
            )
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", provenance_line(record), ""]
    return "\n".join(lines)


def overview_charts(record: dict, path: Path) -> list[Path]:
    """One PNG per K beside ``path``: success against adaptation steps, a line and band per entry."""
    grid, charts = record["grid"], []
    n = len(grid["seeds"])
    for shots in grid["shots"]:
        at = [i for i, key in enumerate(record["keys"]) if key["shots"] == shots]
        charts.append(
            success_curve_chart(
                path.with_name(f"{path.stem}_K{shots}.png"),
                [record["keys"][i]["step"] for i in at],
                {e["label"]: [e["rows"][i] for i in at] for e in record["entries"]},
                f"K = {shots} demos, {len(grid['tasks'])} tasks x {n} seed{'s' * (n > 1)}",
            )
        )
    return charts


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
