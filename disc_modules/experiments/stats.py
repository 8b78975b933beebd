"""Success rates with bootstrap intervals, and paired comparisons of two results files.

    python -m disc_modules.experiments.stats results/a.json results/b.json
    python -m disc_modules.experiments.stats --runs a_seed0.json a_seed1.json --against b_seed0.json \
        b_seed1.json --labels A B --results results/a_vs_b.json    # seed by seed, pooled

Both files must come from ``recipes/bc_metaworld.py`` (or share its ``per_task``
layout with per-episode ``outcomes``) and cover the same tasks and evaluation
configurations: episode ``i`` of a task is then the same configuration in both,
which is what makes the comparison paired. Intervals over episodes are TorchRL's
percentile bootstrap (``torchrl.collectors.bootstrap_estimate`` /
``paired_comparison``). For grids of several runs per task (few-shot adaptation
seeds), :func:`run_interval` / :func:`paired_run_difference` resample runs within
each task, then episodes within each run, which TorchRL's one-level bootstrap
cannot.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from disc_modules.experiments.report import train_minutes

__all__ = [
    "excludes_zero",
    "episode_outcomes",
    "success_interval",
    "pooled_interval",
    "paired_difference",
    "paired_seeds_difference",
    "seeds_report",
    "run_interval",
    "paired_run_difference",
]


def excludes_zero(ci95) -> bool:
    """Whether an interval ``[low, high]`` of a difference lies wholly on one side of 0:
    the rule for bolding a difference in every table the library writes."""
    return ci95[0] > 0 or ci95[1] < 0


def episode_outcomes(record: dict) -> tuple[list[str], torch.Tensor]:
    """``(tasks, outcomes)``: tasks sorted by name, outcomes ``(episodes * tasks,)`` in that order.

    Raises:
        ValueError: a task has no per-episode ``outcomes`` (results written before they were).
    """
    per_task = record["per_task"]
    tasks = sorted(per_task)
    missing = [t for t in tasks if "outcomes" not in per_task[t]]
    if missing:
        raise ValueError(
            f"no per-episode outcomes for {missing[:3]}...: re-evaluate with this version "
            "(recipes/bc_metaworld.py --eval-only --checkpoint ...)."
        )
    return tasks, torch.tensor([o for t in tasks for o in per_task[t]["outcomes"]]).float()


def pooled_interval(records: list[dict], seed: int = 0) -> dict:
    """Mean success of the records' episodes pooled (several training seeds, say), with a
    95% bootstrap interval over those episodes."""
    from torchrl.collectors import bootstrap_estimate

    wins = torch.cat([episode_outcomes(r)[1] for r in records])
    est = bootstrap_estimate(wins, statistic="mean", generator=torch.Generator().manual_seed(seed))
    return {"mean": float(est["estimate"]), "ci95": [float(est["ci_low"]), float(est["ci_high"])]}


def success_interval(record: dict, seed: int = 0) -> dict:
    """Mean success with a 95% bootstrap interval over episodes."""
    return pooled_interval([record], seed)


def paired_difference(first: dict, second: dict, seed: int = 0) -> dict:
    """``first - second`` success on shared configurations, with a 95% bootstrap interval.

    Raises:
        ValueError: the two records do not cover the same tasks and episodes.
    """
    from torchrl.collectors import paired_comparison

    tasks_a, a = episode_outcomes(first)
    tasks_b, b = episode_outcomes(second)
    seeds_a, seeds_b = first.get("seeds", {}), second.get("seeds", {})
    if tasks_a != tasks_b or a.shape != b.shape:
        raise ValueError("the two results cover different tasks or episode counts: not paired.")
    if seeds_a.get("eval_configurations") != seeds_b.get("eval_configurations"):
        raise ValueError("the two results were evaluated on different configurations: not paired.")
    out = paired_comparison(a, b, generator=torch.Generator().manual_seed(seed))
    return {
        "difference": float(out["estimate"]),
        "ci95": [float(out["ci_low"]), float(out["ci_high"])],
        "probability_of_improvement": float(out["probability_of_improvement"]),
    }


def paired_seeds_difference(first: list[dict], second: list[dict], seed: int = 0) -> dict:
    """``first - second`` over several training seeds: run ``k`` of each side is paired.

    Each pair must cover the same tasks, episodes and configurations (as
    :func:`paired_difference` checks) and, where both record it, the same training
    seed; the episodes of all pairs are pooled into one paired bootstrap, as the
    study pages do (:mod:`disc_modules.experiments.study`). The interval
    therefore covers evaluation noise, and the seeds' spread only through the pooled
    episodes.

    Raises:
        ValueError: the sides hold different numbers of runs, or a pair is not paired.
    """
    from torchrl.collectors import paired_comparison

    if len(first) != len(second) or not first:
        raise ValueError(
            f"pair the runs seed by seed: got {len(first)} against {len(second)} results files."
        )
    for k, (a, b) in enumerate(zip(first, second)):
        paired_difference(a, b)  # raises if this pair is not on the same configurations
        seeds = [r.get("seeds", {}).get("train_seed") for r in (a, b)]
        if None not in seeds and seeds[0] != seeds[1]:
            raise ValueError(
                f"run {k} pairs training seed {seeds[0]} with {seeds[1]}: give both sides' "
                "files in the same seed order."
            )
    mine = torch.cat([episode_outcomes(r)[1] for r in first])
    theirs = torch.cat([episode_outcomes(r)[1] for r in second])
    out = paired_comparison(mine, theirs, generator=torch.Generator().manual_seed(seed))
    return {
        "difference": float(out["estimate"]),
        "ci95": [float(out["ci_low"]), float(out["ci_high"])],
        "probability_of_improvement": float(out["probability_of_improvement"]),
        "episodes": int(mine.numel()),
    }


def _seeds_report(ns) -> None:
    """``--runs ... --against ...``: per-run and pooled success, the paired difference."""
    from disc_modules.guards import UsageError, check_results_path

    if ns.results:
        try:
            check_results_path(ns.results, ns.overwrite)
        except UsageError as err:
            raise SystemExit(f"error: {err}") from None
    paths = [ns.runs] if ns.against is None else [ns.runs, ns.against]
    labels = ns.labels or ["runs", "against"][: len(paths)]
    if len(labels) != len(paths):
        raise SystemExit(f"error: --labels takes {len(paths)} name(s), one per side.")
    try:
        _, text = seeds_report(ns.runs, ns.against, labels, ns.results)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    print(text)


def seeds_report(
    runs: list[str], against: list[str] | None, labels: list[str], results: str | None = None
) -> tuple[dict, str]:
    """Per-run and pooled success of ``runs`` (and ``against``), and their paired difference.

    What ``python -m disc_modules.experiments.stats --runs ... --against ...`` writes.

    Args:
        runs: results JSONs, one per training seed.
        against: the other side's, in the same seed order (``None``: one side only).
        labels: one name per side.
        results: write the record there (JSON, and a Markdown beside it); ``None``: don't.

    Returns:
        ``(record, markdown)``.

    Raises:
        ValueError: the sides are not paired seed by seed on the same configurations.
    """
    from disc_modules.experiments.provenance import provenance, provenance_line
    from disc_modules.experiments.report import write_json_and_markdown

    paths = [runs] if against is None else [runs, against]
    sides = {
        label: [(path, json.loads(Path(path).read_text())) for path in group]
        for label, group in zip(labels, paths)
    }
    diff = None
    if against is not None:
        diff = paired_seeds_difference(*[[r for _, r in runs] for runs in sides.values()])
    record = {**provenance(), "sides": {}, "difference": diff}
    title = (
        f"{labels[0]}, seeds pooled"
        if diff is None
        else (f"{labels[0]} against {labels[1]}, paired seed by seed")
    )
    lines = [
        f"# {title}",
        "",
        "| side | success [95% CI] | per run | train seeds | train min (mean) |",
        "|---|---|---|---|---|",
    ]
    for label, runs in sides.items():
        pooled = pooled_interval([r for _, r in runs])
        train_seeds = [r.get("seeds", {}).get("train_seed") for _, r in runs]
        # training time only where every run trained (an --eval-only record has none),
        # the whole run's for a resumed one
        minutes = [train_minutes(r) for _, r in runs]
        train_min = sum(minutes) / len(minutes) if None not in minutes else None
        record["sides"][label] = {
            "files": [p for p, _ in runs],
            "per_run": [r["overall"] for _, r in runs],
            "train_seeds": train_seeds,
            "train_minutes_mean": train_min,
            **pooled,
        }
        per_run = ", ".join(f"{100 * r['overall']:.1f}" for _, r in runs)
        lines.append(
            f"| {label} | {100 * pooled['mean']:.1f} [{100 * pooled['ci95'][0]:.1f}, "
            f"{100 * pooled['ci95'][1]:.1f}] | {per_run} | {train_seeds} | "
            + (f"{train_min:.1f} |" if train_min is not None else "n/a |")
        )
    if diff is not None:
        lo, hi = diff["ci95"]
        text = f"{100 * diff['difference']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}]"
        lines += [
            "",
            f"Paired difference ({labels[0]} - {labels[1]}) over {diff['episodes']} episodes: "
            + (
                f"**{text}**"
                if excludes_zero(diff["ci95"])
                else f"{text} (the interval includes 0)"
            )
            + f", P({labels[0]} better on a configuration) "
            f"{diff['probability_of_improvement']:.2f}.",
        ]
    lines += [
        "",
        "Files: " + "; ".join(f"{k}: {', '.join(v['files'])}" for k, v in record["sides"].items()),
        "",
        provenance_line(record),
        "",
    ]
    text = "\n".join(lines)
    if results:
        write_json_and_markdown(Path(results), record, text)
    return record, text


def _two_stage_means(values: torch.Tensor, num_resamples: int, seed: int) -> torch.Tensor:
    """``(num_resamples,)`` means of a two-stage bootstrap of ``values`` ``(S, R, E)``.

    Strata (tasks) stay fixed; within each, runs are drawn with replacement, then
    episodes within each drawn run. TorchRL's ``bootstrap_estimate`` resamples one
    flat dimension, which treats episodes of one adapted policy as independent.
    """
    s, r, e = values.shape
    gen = torch.Generator().manual_seed(seed)
    runs = torch.randint(r, (num_resamples, s, r), generator=gen)  # (N, S, R)
    drawn = values[torch.arange(s).view(1, s, 1), runs]  # (N, S, R, E)
    episodes = torch.randint(e, (num_resamples, s, r, e), generator=gen)
    return drawn.gather(-1, episodes).mean(dim=(1, 2, 3))


def _as_runs(outcomes) -> torch.Tensor:
    problem = "outcomes must be (tasks, runs, episodes), every task with the same runs and "
    problem += "every run with the same number of episodes"
    try:
        values = torch.as_tensor(outcomes, dtype=torch.float32)
    except (ValueError, TypeError) as err:  # ragged nested lists
        raise ValueError(f"{problem} ({err}).") from None
    if values.dim() != 3 or 0 in values.shape:
        raise ValueError(f"{problem}; got shape {tuple(values.shape)}.")
    return values


def _percentile(means: torch.Tensor, confidence: float = 0.95) -> list[float]:
    tail = (1 - confidence) / 2
    return [float(means.quantile(tail)), float(means.quantile(1 - tail))]


def run_interval(outcomes, seed: int = 0, num_resamples: int = 2000) -> dict:
    """Mean success with a 95% interval for fixed tasks and random runs.

    Episodes that share an adapted (or trained) policy are not independent draws:
    resampling them one by one gives intervals that are too narrow when runs of one
    task differ. This two-stage bootstrap resamples runs within each task, then
    episodes within each run (tasks are the evaluated set, not a sample).

    Args:
        outcomes: ``(tasks, runs, episodes)`` 0/1 outcomes (nested lists or a tensor).

    Returns:
        ``{"mean", "ci95", "runs"}``: the pooled success, its interval, runs per task.
    """
    values = _as_runs(outcomes)
    means = _two_stage_means(values, num_resamples, seed)
    return {"mean": float(values.mean()), "ci95": _percentile(means), "runs": values.shape[1]}


def paired_run_difference(first, second, seed: int = 0, num_resamples: int = 2000) -> dict:
    """``first - second`` with :func:`run_interval`'s interval, paired episode by episode.

    Args:
        first, second: ``(tasks, runs, episodes)`` outcomes; entry ``[t, r, e]`` of both
            is the same task, demos (run) and evaluation configuration.
    """
    a, b = _as_runs(first), _as_runs(second)
    if a.shape != b.shape:
        raise ValueError(
            f"outcomes of shape {tuple(a.shape)} against {tuple(b.shape)}: not paired."
        )
    means = _two_stage_means(a - b, num_resamples, seed)
    return {"difference": float((a - b).mean()), "ci95": _percentile(means), "runs": a.shape[1]}


def main(argv=None) -> None:
    import argparse

    parser = argparse.ArgumentParser(
        description="Success with a 95%% bootstrap interval of two results files, and their "
        "paired difference on the configurations both evaluated; or, with --runs and "
        "--against, of two sets of training seeds paired run by run."
    )
    parser.add_argument("first", nargs="?", help="a results JSON (with per-episode outcomes)")
    parser.add_argument("second", nargs="?", help="another results JSON on the same configurations")
    parser.add_argument("--runs", nargs="+", default=None, help="results JSONs, one per seed")
    parser.add_argument(
        "--against", nargs="+", default=None, help="the other side's JSONs, in the same seed order"
    )
    parser.add_argument(
        "--labels", nargs="+", default=None, help="names of the sides (one per --runs/--against)"
    )
    parser.add_argument(
        "--results", default=None, help="with --runs: write this JSON and a Markdown beside it"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --results")
    ns = parser.parse_args(argv)
    if ns.runs or ns.against:
        if not ns.runs or ns.first:
            parser.error("give --runs (and optionally --against), without positional files.")
        _seeds_report(ns)
        return
    if not (ns.first and ns.second):
        parser.error("give two results files, or --runs ... --against ....")
    args = [ns.first, ns.second]
    first, second = (json.loads(Path(p).read_text()) for p in args)
    for path, rec in zip(args, (first, second)):
        s = success_interval(rec)
        print(
            f"{path}: {100 * s['mean']:.1f}% [{100 * s['ci95'][0]:.1f}, {100 * s['ci95'][1]:.1f}]"
        )
    d = paired_difference(first, second)
    print(
        f"paired difference (first - second): {100 * d['difference']:+.1f} points "
        f"[{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}], "
        f"P(first better on a configuration) {d['probability_of_improvement']:.2f}"
    )


if __name__ == "__main__":
    main()
