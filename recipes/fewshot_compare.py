"""Paired comparison of two few-shot grids: one starting point against another, cell by cell.

    python recipes/fewshot_compare.py --first results/fewshot_metaworld_reduced.json:generated
        --second results/fewshot_metaworld_reduced_film_lora.json:lora
        --results results/fewshot_metaworld_reduced_disc_vs_film_lora.json

Each ``FILE:INIT`` names a results file of ``recipes/fewshot_metaworld.py`` and one of
its starting points (``generated``, ``random``, ``unrelated``, ``lora``). The two must
share tasks, K, seeds, adaptation steps and evaluation configurations, and each cell
(task, K, seed) must have adapted on the same demonstrations (their configuration
seeds are compared): episode ``k`` of a cell is then the same configuration in both,
which makes the difference paired. For every (K, step): both success rates with 95%
bootstrap intervals and the paired difference ``first - second`` (TorchRL's
``bootstrap_estimate`` / ``paired_comparison``), in bold where its interval
excludes 0. The bootstrap resamples episodes pooled over cells: episodes of one cell
share an adapted policy, so with few adaptation seeds the intervals cover evaluation
noise and not the spread between adaptation runs (the Markdown says so). Writes JSON
+ Markdown; refuses to replace a file without ``--overwrite``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from disc_modules.cli import arg, parse_dataclass
from disc_modules.guards import UsageError, atomic_write_text, check_results_path
from disc_modules.provenance import provenance, provenance_line


@dataclass
class Args:
    """Paired comparison of two few-shot grids (recipes/fewshot_metaworld.py results)."""

    first: str = arg("", "FILE:INIT, e.g. results/fewshot_metaworld_reduced.json:generated")
    second: str = arg("", "FILE:INIT, e.g. results/fewshot_metaworld_reduced_film_lora.json:lora")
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


def _paired(a: dict, b: dict) -> None:
    """Raise unless the two grids share their axes and evaluation configurations."""
    for key in ("tasks", "shots", "seeds", "steps_at"):
        if a["grid"][key] != b["grid"][key]:
            raise UsageError(
                f"the grids differ in {key}: {a['grid'][key]} against {b['grid'][key]}."
            )
    if a["seeds"]["eval_configurations"] != b["seeds"]["eval_configurations"]:
        raise UsageError("the grids were evaluated on different configurations: not paired.")


def _outcomes(record: dict, init: str, task: str, shots: int, seed: int, step: int) -> list:
    return record["outcomes"][f"{task}_K{shots}_seed{seed}_{init}"]["steps"][str(step)]


def compare(first: str, second: str) -> dict:
    """Both grids' success and their paired difference per (K, step)."""
    from torchrl.collectors import bootstrap_estimate, paired_comparison

    label_a, a, init_a = _side(first)
    label_b, b, init_b = _side(second)
    _paired(a, b)
    grid = a["grid"]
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
            cells = [(t, s) for t in grid["tasks"] for s in grid["seeds"]]
            wins = [
                torch.tensor([float(x) for t, s in cells
                              for x in _outcomes(r, i, t, shots, s, step)])
                for r, i in ((a, init_a), (b, init_b))
            ]  # fmt: skip
            gen = torch.Generator().manual_seed(0)
            est = [bootstrap_estimate(w, statistic="mean", generator=gen) for w in wins]
            diff = paired_comparison(wins[0], wins[1], generator=torch.Generator().manual_seed(0))
            rows.append({
                "shots": shots, "step": step, "episodes": int(wins[0].numel()),
                "first": {"mean": float(est[0]["estimate"]),
                          "ci95": [float(est[0]["ci_low"]), float(est[0]["ci_high"])]},
                "second": {"mean": float(est[1]["estimate"]),
                           "ci95": [float(est[1]["ci_low"]), float(est[1]["ci_high"])]},
                "difference": float(diff["estimate"]),
                "difference_ci95": [float(diff["ci_low"]), float(diff["ci_high"])],
            })  # fmt: skip
    return {
        "first": {"label": label_a, "file": first.rpartition(":")[0], "init": init_a},
        "second": {"label": label_b, "file": second.rpartition(":")[0], "init": init_b},
        "grid": grid,
        "eval_configurations": a["seeds"]["eval_configurations"],
        "rows": rows,
    }


def markdown(record: dict) -> str:
    a, b = record["first"]["label"], record["second"]["label"]
    grid = record["grid"]

    def pct(m, ci):
        return f"{100 * m:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"

    lines = [
        f"# Few-shot adaptation, paired: {a} against {b}",
        "",
        f"`{record['first']['file']}` ({a}) and `{record['second']['file']}` ({b}): "
        f"{len(grid['tasks'])} ML45 test tasks, seeds {grid['seeds']}, the same K-demo "
        "subsets and evaluation configurations per cell. Success in % with 95% bootstrap "
        "intervals over episodes; difference = first - second on the same episodes, bold "
        "where its interval excludes 0. The episodes of one cell share one adapted policy, "
        f"and there {'is one adaptation seed' if len(grid['seeds']) == 1 else 'are few seeds'}: "
        "the intervals cover evaluation noise, not the spread between adaptation runs, "
        "so they are narrower than an interval over runs would be.",
        "",
        f"| K | step | {a} | {b} | difference [95% CI] | episodes |",
        "|---|---|---|---|---|---|",
    ]
    for r in record["rows"]:
        d, (lo, hi) = 100 * r["difference"], (100 * v for v in r["difference_ci95"])
        text = f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]"
        if lo > 0 or hi < 0:
            text = f"**{text}**"
        lines.append(
            f"| {r['shots']} | {r['step']} | {pct(r['first']['mean'], r['first']['ci95'])} | "
            f"{pct(r['second']['mean'], r['second']['ci95'])} | {text} | {r['episodes']} |"
        )
    lines += ["", provenance_line(record), ""]
    return "\n".join(lines)


def main(argv=None) -> dict:
    args = parse_dataclass(Args, argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        if not args.first or not args.second:
            raise UsageError("give --first FILE:INIT and --second FILE:INIT.")
        path = check_results_path(Path(args.results), args.overwrite)
        record = {**provenance(), "seeds": {"bootstrap": 0}, **compare(args.first, args.second)}
    except UsageError as err:
        raise SystemExit(f"error: {err}") from None
    text = markdown(record)
    atomic_write_text(path, json.dumps(record, indent=1))
    atomic_write_text(path.with_suffix(".md"), text)
    print(text)
    return record


if __name__ == "__main__":
    main()
