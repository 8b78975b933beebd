"""Few-shot grids paired cell by cell: the comparisons of ``recipes/fewshot_compare.py``
and of the ``ml45_fewshot`` study.

Two grids of ``recipes/fewshot_metaworld.py`` (``FILE:INIT``: a results file and one of its
starting points) must share tasks, K, adaptation steps and evaluation configurations, and
are paired on the adaptation seeds both have; each cell (task, K, seed) must have adapted on
the same demonstrations, so episode ``k`` of a cell is the same configuration in both. For
every (K, step): both success rates and the paired difference with 95% intervals of a
two-stage bootstrap (:func:`disc_modules.experiments.stats.run_interval`: adaptation runs
resampled within each task, then episodes within each run, the same draws for both sides).

:class:`FewShotTable` is a study table built on :func:`overview`: a chart per K, a JSON and
Markdown file, and a section of the study page.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from disc_modules.experiments.provenance import provenance, provenance_line
from disc_modules.experiments.report import (
    plot_success_curves,
    success_curve_chart,
    write_json_and_markdown,
)
from disc_modules.experiments.stats import excludes_zero, paired_run_difference, run_interval
from disc_modules.guards import UsageError

__all__ = [
    "FewShotTable",
    "compare",
    "difference_text",
    "markdown",
    "overview",
    "overview_charts",
    "overview_markdown",
    "read_side",
    "success_text",
]


def read_side(spec: str, root: Path | None = None) -> tuple[str, dict, str]:
    """``(label, record, init)`` of ``FILE:INIT`` (``FILE`` relative to ``root``, default
    the working directory).

    Raises:
        UsageError: not ``FILE:INIT``, no such file, a grid without per-episode outcomes or
            without that starting point.
    """
    path, sep, init = spec.rpartition(":")
    if not sep or not path:
        raise UsageError(f"{spec!r}: give FILE:INIT, e.g. results/x.json:generated.")
    file = (root or Path()) / path
    if not file.exists():
        raise UsageError(f"{path}: no such results file.")
    record = json.loads(file.read_text())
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
        sides: ``(read_side(first), read_side(second))`` when the caller has read them already.
    """
    (label_a, a, init_a), (label_b, b, init_b) = sides or (read_side(first), read_side(second))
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


def success_text(estimate: dict) -> str:
    """``mean [low, high]`` in % of a ``{"mean", "ci95"}`` estimate."""
    m, (lo, hi) = estimate["mean"], estimate["ci95"]
    return f"{100 * m:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def difference_text(difference: float, ci95: list[float]) -> str:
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
        text = difference_text(r["difference"], r["difference_ci95"])
        lines.append(
            f"| {r['shots']} | {r['step']} | {success_text(r['first'])} | "
            f"{success_text(r['second'])} | {text} | {r['episodes']} |"
        )
    lines += ["", provenance_line(record), ""]
    return "\n".join(lines)


def overview(specs: list[str], root: Path | None = None) -> dict:
    """Every entry's success per (K, step), and each later entry paired against the first.

    Args:
        specs: ``FILE:INIT`` per entry (at least two), the first the reference.
        root: the folder ``FILE`` is relative to (default: the working directory).
    """
    if len(specs) < 2:
        raise UsageError(f"--lines takes at least two FILE:INIT entries, got {len(specs)}.")
    sides = [read_side(spec, root) for spec in specs]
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
        cells += [success_text(e["rows"][i]) for e in entries]
        for o in record["against_first"]:
            cells.append(
                difference_text(o["rows"][i]["difference"], o["rows"][i]["difference_ci95"])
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


def overview_figure(record: dict, path: Path) -> Path:
    """One PNG of an :func:`overview`: a panel per K, success against adaptation steps, a
    line and 95% band per entry, one legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from disc_modules.experiments.report import save_png

    grid = record["grid"]
    shots = grid["shots"]
    fig, axes = plt.subplots(1, len(shots), figsize=(2.4 * len(shots) + 1.6, 2.8), sharey=True)
    for ax, k in zip(list(getattr(axes, "flat", [axes])), shots, strict=True):
        at = [i for i, key in enumerate(record["keys"]) if key["shots"] == k]
        steps = [record["keys"][i]["step"] for i in at]
        curves = {e["label"]: [e["rows"][i] for i in at] for e in record["entries"]}
        plot_success_curves(ax, steps, curves, ms=3, alpha=0.12)
        ax.set_title(f"K = {k}", fontsize=9)
        ax.set_xlabel("adaptation steps", fontsize=8)
        ax.set_ylim(-3, 103)
        ax.tick_params(labelsize=7)
    fig.axes[0].set_ylabel("success, % (95% CI)", fontsize=8)
    fig.legend(*fig.axes[0].get_legend_handles_labels(), fontsize=7, loc="center right")
    fig.tight_layout(rect=(0, 0, 1 - 1.5 / fig.get_figwidth(), 1))
    path = save_png(fig, path, dpi=100)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class FewShotTable:
    """A section of a study page: few-shot grids, each later entry paired against the first.

    :meth:`render` computes :func:`overview` from the grids' records; with ``write`` it
    also writes ``<name>.json`` / ``.md`` (with provenance) and ``<name>.png``
    (:func:`overview_figure`) into the study's folder.

    Attributes:
        name: the file stem of the table's outputs in the study folder.
        title: the section's heading.
        lines: ``(run, init)`` per entry: a cell of the study (or a repository path of a
            grid record) and one of its starting points; the first is the reference.
        headline: the first pairing gives the study's headline number.
    """

    name: str
    title: str
    lines: tuple[tuple[str, str], ...]
    headline: bool = False

    def render(self, study, write: bool = False) -> tuple[list[str], dict | None]:
        """``(page lines, headline or None)``; see the class docstring."""
        from disc_modules.experiments.study.spec import ROOT

        paths = [study.resolve(run) for run, _ in self.lines]
        missing = [p for p in paths if not p.is_file()]
        head = [f"## {self.title}", ""]
        if missing:
            return [*head, f"Not run yet ({len(missing)} of {len(paths)} grids missing).", ""], None
        specs = [
            f"{p.relative_to(ROOT)}:{init}" for p, (_, init) in zip(paths, self.lines, strict=True)
        ]
        record = overview(specs, root=ROOT)
        if write:
            out = study.folder / f"{self.name}.json"
            full = {**provenance(), "seeds": {"bootstrap": 0}, **record}
            figure = overview_figure(full, out.with_suffix(".png"))
            full["charts"] = [figure.name]
            write_json_and_markdown(out, full, overview_markdown(full, [figure]))
        return [*head, *self._page(record)], self._headline(record)

    @staticmethod
    def _columns(record: dict) -> tuple[int, list[tuple[int, int]]]:
        """The row of "before any update" (step 0 of the first K) and, per K, its last step's row."""
        keys = record["keys"]
        last = max(k["step"] for k in keys)
        per_k = [(k["shots"], i) for i, k in enumerate(keys) if k["step"] == last]
        return next(i for i, k in enumerate(keys) if k["step"] == 0), per_k

    def _page(self, record: dict) -> list[str]:
        before, per_k = self._columns(record)
        last = record["keys"][per_k[0][1]]["step"]
        ref = record["entries"][0]["label"]
        seeds = record["grid"]["seeds"]
        head = ["runs", "before any update", *(f"K = {k}, {last} steps" for k, _ in per_k)]
        rule = "|---" * len(head) + "|"
        lines = [
            f"{len(record['grid']['tasks'])} ML45 test tasks, adaptation seeds "
            f"{', '.join(map(str, seeds))}; success in % with 95% intervals of a two-stage "
            f"bootstrap, then each entry minus {ref} on the same episodes (bold: the interval "
            f"excludes 0). Every step and K: [{self.name}.md]({self.name}.md).",
            "",
            "| " + " | ".join(head) + " |", rule,
        ]  # fmt: skip
        for entry in record["entries"]:
            cells = [success_text(entry["rows"][i]) for i in (before, *(i for _, i in per_k))]
            lines.append(f"| {entry['label']} | " + " | ".join(cells) + " |")
        for other in record["against_first"]:
            cells = [
                difference_text(other["rows"][i]["difference"], other["rows"][i]["difference_ci95"])
                for i in (before, *(i for _, i in per_k))
            ]
            lines.append(f"| {other['label']} minus {ref} | " + " | ".join(cells) + " |")
        return [*lines, "", f"![{self.title}]({self.name}.png)", ""]

    def _headline(self, record: dict) -> dict | None:
        if not self.headline:
            return None
        before, per_k = self._columns(record)
        ref, other = record["entries"][0], record["against_first"][0]
        k, i = per_k[-1]
        step = record["keys"][i]["step"]

        def diff(j: int) -> str:
            return difference_text(
                other["rows"][j]["difference"], other["rows"][j]["difference_ci95"]
            ).strip("*")

        text = (
            f"{ref['label']} before any update {success_text(ref['rows'][before])}; "
            f"{other['label']} minus {ref['label']}: {diff(before)} points before any update, "
            f"{diff(i)} after {step} steps at K = {k} (adaptation seeds "
            f"{', '.join(map(str, record['grid']['seeds']))})"
        )
        return {"text": text, "comparison": self.name}
