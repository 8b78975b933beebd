"""Results files: a JSON record (with provenance) and a Markdown table beside it."""

from __future__ import annotations

import json
from pathlib import Path

from disc_modules.guards import atomic_write_text, check_results_path

__all__ = [
    "write_report",
    "write_json_and_markdown",
    "markdown_table",
    "plot_success_curves",
    "success_curve_chart",
    "train_minutes",
    "save_png",
]


def save_png(fig, path: str | Path, dpi: int) -> Path:
    """Write a matplotlib figure as an opaque RGB PNG, losslessly compressed.

    The figures here have an opaque background, so the alpha channel matplotlib writes
    holds nothing; dropping it and letting Pillow optimise the file keeps every pixel and
    makes the file smaller. Written atomically.
    """
    import io
    import os

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    image = Image.open(io.BytesIO(buf.getvalue()))
    if image.mode == "RGBA" and image.getchannel("A").getextrema() == (255, 255):
        image = image.convert("RGB")
    path = Path(path)
    part = path.with_name(f".{path.name}.part")
    image.save(part, format="PNG", optimize=True)
    os.replace(part, path)
    return path


def markdown_table(record: dict, category_order: tuple[str, ...], category_of) -> str:
    """Overall, per-category and per-task success of a results ``record``."""
    lines = [
        f"# {record['benchmark']}: {record['policy']}, {record['observation']} observations",
        "",
        f"Overall success: **{100 * record['overall']:.1f}%** over {len(record['per_task'])} tasks x "
        f"{record['episodes_per_task']} episodes (chunks: {record['chunk_mode']}).",
        "",
        "| category | tasks | success |",
        "|---|---|---|",
    ]
    for cat in category_order:
        if cat in record["per_category"]:
            row = record["per_category"][cat]
            lines.append(f"| {cat} | {row['tasks']} | {100 * row['success']:.1f}% |")
    lines += ["", "| task | category | success | mean episode length |", "|---|---|---|---|"]
    for task, row in sorted(record["per_task"].items()):
        lines.append(
            f"| {task} | {category_of(task)} | {100 * row['success']:.0f}% | {row['mean_length']:.0f} |"
        )
    times = [
        f"{label} {record[key] / 60:.1f} min"
        for key, label in (
            ("collect_seconds", "demos"),
            ("train_seconds", "demos + training"),
            ("eval_seconds", "evaluation"),
            ("wall_seconds", "whole run"),
        )
        if record.get(key) is not None
    ]
    m = record["machine"]
    lines += [
        "",
        *([f"Time: {', '.join(times)}  "] if times else []),
        f"Command: `{record['command']}`  ",
        f"Commit: `{record['git_commit']}`{' (dirty tree)' if record['git_dirty'] else ''}  ",
        f"Machine: {m['processor']}, {m['cpu_count']} CPUs, CUDA: {m['cuda']}  ",
        f"Seeds: {record['seeds']}",
        "",
    ]
    return "\n".join(lines)


def write_report(
    path: str | Path,
    record: dict,
    category_order: tuple[str, ...],
    category_of,
    overwrite: bool = False,
) -> Path:
    """Write ``record`` as JSON at ``path`` and its Markdown table at ``path.md``, atomically.

    Args:
        overwrite: replace an existing ``path``; without it an existing file is an
            error (recipes check this at start-up too, so it fails before the work).
    """
    path = check_results_path(path, overwrite)
    return write_json_and_markdown(
        path, record, markdown_table(record, category_order, category_of)
    )


def write_json_and_markdown(path: str | Path, record: dict, markdown: str) -> Path:
    """Write a results record as JSON and its Markdown beside it, each atomically.

    Args:
        path: the JSON file; the Markdown goes to ``path`` with suffix ``.md``, and the
            folder is created. The caller has checked whether ``path`` may be replaced.
        record: the results record (with its provenance).
        markdown: the rendered report.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(record, indent=1))
    atomic_write_text(path.with_suffix(".md"), markdown)
    return path


def plot_success_curves(ax, steps: list[int], curves: dict[str, list[dict]], **line) -> None:
    """Draw on ``ax`` a line and a 95% band per curve of success (%) against adaptation
    steps, on a symlog axis when the steps start at 0 and there are more than two.

    Args:
        ax: a matplotlib axis.
        steps, curves: as :func:`success_curve_chart`.
        line: extra ``ax.plot`` arguments (e.g. ``ms=3``); ``alpha`` sets the band's.
    """
    alpha = line.pop("alpha", 0.15)
    for label, rows in curves.items():
        ax.plot(steps, [100 * r["mean"] for r in rows], marker="o", label=label, **line)
        lows, highs = ([100 * r["ci95"][i] for r in rows] for i in (0, 1))
        ax.fill_between(steps, lows, highs, alpha=alpha)
    if steps[0] == 0 and len(steps) > 2:
        ax.set_xscale("symlog", linthresh=max(1, steps[1]))


def success_curve_chart(
    path: str | Path, steps: list[int], curves: dict[str, list[dict]], title: str
) -> Path:
    """A PNG of success against adaptation steps: a line and a 95% band per curve.

    Args:
        path: the PNG to write.
        steps: the x values (adaptation steps, ascending; a symlog axis when they start
            at 0 and there are more than two).
        curves: label -> one ``{"mean": m, "ci95": [lo, hi]}`` per step (fractions).
        title: the chart's title.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    many = len(curves) > 4  # then the legend goes beside the axes, off the lines
    fig, ax = plt.subplots(figsize=(7.6 if many else 5.6, 3.6))
    plot_success_curves(ax, steps, curves)
    ax.set_xlabel("adaptation steps")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-3, 103)  # lines at 0 and 100 % stay visible
    ax.set_title(title)
    if many:
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    else:
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = save_png(fig, path, dpi=120)
    plt.close(fig)
    return path


def train_minutes(record: dict) -> float | None:
    """Training time of a run: the trainer's own total, else summed from its training log.

    Runs recorded since the trainer checkpoints its loop time carry
    ``train_loop_seconds`` (every process of a resumed run). For older ones the
    recipe's ``train_seconds`` covers only the last process, so the CSV log's
    windows (``step``, samples/s) are summed: ``sum(steps x batch / rate)`` spans
    all segments (the one window cut by a resume is counted as full: at most one
    window off). Falls back to ``train_seconds`` without a CSV log, and is ``None``
    when the record has no training time at all (an ``--eval-only`` results file).
    """
    if record.get("train_loop_seconds") and record.get("train_loop_complete"):
        return record["train_loop_seconds"] / 60
    run = record.get("args", {})
    log = Path(run.get("out_dir", "")) / "train" / "scalars" / "samples_per_s.csv"
    if run.get("out_dir") and log.exists():
        seconds, previous = 0.0, 0
        for line in log.read_text().split():
            step, rate = (float(v) for v in line.split(","))
            seconds += (step - previous) * run.get("batch_size", 256) / max(rate, 1e-9)
            previous = step
        return seconds / 60
    seconds = record.get("train_seconds")
    return None if seconds is None else seconds / 60
