"""Does DISC's refinement do anything? WIN only against T refinement steps, on ML45 state.

    python recipes/ablate_refinement.py                       # the main budget, ~4 h on 2 CPU cores
    python recipes/ablate_refinement.py --variants win_only t1_sigmoid --table-only

Each variant is one ``recipes/bc_metaworld.py`` run (own subprocess, same demos,
seed, steps, schedule and evaluation configurations); only the hypernetwork's
refinement settings differ:

============  ===  ===========  =============================================
variant       T    step gate    blocks
============  ===  ===========  =============================================
win_only      0    -            the WIN alone
t1_sigmoid    1    sigmoid      the authors' gate: update <= eta_t x decoded
t1_exp        1    exp          uncapped learned scale, starts at eta_t
t3_shared     3    exp          one set of blocks for the three steps
t3_separate   3    exp          own blocks per step
============  ===  ===========  =============================================

A variant whose results file exists with the same settings is not rerun. The
table gives success with a 95% bootstrap interval over the 900 episodes,
paired differences against ``--reference`` (``win_only``) on the shared configurations
(``torchrl.collectors.paired_comparison``), the training time, and the
refinement's last logged ``||delta theta|| / ||theta||`` per layer with the
WIN's per-task spread (``disc_modules.hyper.diagnostics``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from disc_modules.experiments.cli import arg, parse_dataclass, recipe_args, same_recipe_settings  # noqa: E402
from disc_modules.experiments.console import plain_logs  # noqa: E402
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.records import TRAINING_SETTINGS, recorded_preset  # noqa: E402
from disc_modules.experiments.report import train_minutes, write_json_and_markdown  # noqa: E402
from disc_modules.experiments.stats import excludes_zero, paired_difference, success_interval  # noqa: E402
from disc_modules.guards import atomic_write_text  # noqa: E402
from disc_modules.presets import PRESETS, runner_device  # noqa: E402

RECIPE = Path(__file__).resolve().parent / "bc_metaworld.py"

#: variant -> bc_metaworld.py flags that define it
VARIANTS: dict[str, list[str]] = {
    "win_only": ["--num-steps", "0"],
    # the preset's own hypernetwork, T = 1 named (bc_metaworld.py's default is WIN only now)
    "t1_sigmoid": ["--num-steps", "1"],
    "t1_exp": ["--num-steps", "1", "--step-gate", "exp"],
    "t3_shared": ["--num-steps", "3", "--step-gate", "exp", "--share-steps"],
    "t3_separate": ["--num-steps", "3", "--step-gate", "exp"],
}


@dataclass
class Args:
    """Train and evaluate DISC with and without refinement on ML45 (state); tabulate."""

    variants: list[str] = arg(lambda: list(VARIANTS), f"variants to run, from {list(VARIANTS)}")
    reference: str = arg(
        "win_only", "the variant the table's paired column compares each other variant with"
    )
    steps: int = arg(10_000, "training steps (the comparisons' budget; the ML45 default is 20,000)")
    warmup_steps: int = arg(500, "linear warm-up steps")
    eval_episodes: int = arg(20, "evaluation configurations per task")
    seed: int = arg(0, "training seed")
    preset: str = arg("cpu", "DISC preset of every variant", choices=sorted(PRESETS))
    threads: int | None = arg(None, "torch CPU threads per run (1 when two jobs share 2 cores)")
    table_only: bool = arg(False, "only tabulate finished variants")
    curves: bool = arg(
        False,
        "only tabulate training curves (loss, update ratio) at equal steps from each variant's CSV "
        "logs, finished or not (also for an interrupted variant)",
    )
    reuse: list[str] = arg(
        list,
        "VARIANT=RESULTS.json: take a variant from an earlier bc_metaworld.py run (e.g. the "
        "default run for t1_sigmoid) after checking its settings; with --curves, "
        "VARIANT=RUN_DIR reads that run's logs",
    )
    out_dir: str = arg("runs/ablation", "per-variant logs and checkpoints")
    overwrite: bool = arg(
        False, "rerun a variant whose results file exists with other settings, replacing it"
    )
    results: str = arg(
        "results/metaworld_ml45_state_refinement.json", "summary JSON (a .md is written beside)"
    )


def variant_command(args: Args, name: str) -> list[str]:
    """The ``bc_metaworld.py`` argument list of one variant."""
    cmd = [
        "--steps", str(args.steps),
        "--warmup-steps", str(args.warmup_steps),
        "--eval-episodes", str(args.eval_episodes),
        "--seed", str(args.seed),
        "--preset", args.preset,
        "--device", runner_device(args.preset),
        "--no-progress",
        "--out-dir", str(Path(args.out_dir) / name),
        "--results", str(result_path(args, name)),
        *VARIANTS[name],
    ]  # fmt: skip
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    return cmd


def result_path(args: Args, name: str) -> Path:
    return Path(args.results).with_suffix("") / f"{name}.json"


#: settings that say where a run writes or how fast it goes, not what it computes
_NOT_SETTINGS = (
    "threads", "progress", "out_dir", "results", "logger", "videos", "video_tasks", "overwrite",
    "checkpoint_every",
)  # fmt: skip


def _same_settings(record: dict, cmd: list[str], results_file: str | None = None) -> bool:
    """Whether ``record`` came from ``cmd``'s settings.

    An ``--eval-only`` result (a checkpoint evaluated apart from its training run)
    matches when its evaluation settings do and the training run's own
    ``<stem>_train_stats.json`` beside it records the same training settings.
    """
    wanted = recipe_args(RECIPE, cmd)
    # the preset it resolved to (a record's `auto` meant `cpu` on a CPU before `cpu_g4`)
    done = {**record.get("args", {}), "preset": recorded_preset(record)}
    skip = set(_NOT_SETTINGS)
    if done.get("eval_only") and results_file:
        stats = Path(results_file).with_name(Path(results_file).stem + "_train_stats.json")
        if not stats.exists():
            return False
        config = json.loads(stats.read_text())["config"]
        if any(config.get(k) != wanted[k] for k in TRAINING_SETTINGS):
            return False
        skip |= {"eval_only", "checkpoint", *TRAINING_SETTINGS}
    # `--device auto` matches the device it resolves to (same_recipe_settings' rule)
    return same_recipe_settings(RECIPE, done, cmd, skip)


def run_variant(args: Args, name: str) -> dict | None:
    """Run (or reuse) one variant; ``None`` when ``--table-only`` and it has not run."""
    path, cmd = result_path(args, name), variant_command(args, name)
    reuse = dict(item.split("=", 1) for item in args.reuse)
    if name in reuse:
        record = json.loads(Path(reuse[name]).read_text())
        if not _same_settings(record, cmd, reuse[name]):
            raise SystemExit(f"--reuse {name}={reuse[name]} was run with other settings.")
        return {**record, "reused_from": reuse[name]}
    if path.exists() and _same_settings(json.loads(path.read_text()), cmd):
        return json.loads(path.read_text())
    if args.table_only:
        return None
    if path.exists():
        if not args.overwrite:
            raise SystemExit(
                f"{path} exists but was run with other settings; pass --overwrite to rerun "
                f"{name} and replace it, or --results elsewhere."
            )
        cmd = [*cmd, "--overwrite"]
    log = Path(args.out_dir) / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"[ablation] {name}: python {RECIPE.name} {' '.join(cmd)} (log: {log})", flush=True)
    with open(log, "a") as out:
        done = subprocess.run([sys.executable, str(RECIPE), *cmd], stdout=out, stderr=out)
    if done.returncode != 0:
        raise SystemExit(f"{name} failed with exit code {done.returncode}; see {log}.")
    return json.loads(path.read_text())


def diagnostics(record: dict, results_file: str) -> dict:
    """The last logged refinement/WIN diagnostics of a variant's training run.

    A result evaluated apart from its training (``--eval-only``) has none of its own;
    the training run's ``train_stats.json`` is then read from beside the results file
    (``<stem>_train_stats.json``) or from the run's out-dir. A run resumed at its last
    step by a trainer from before the diagnostics were checkpointed has an empty list:
    then the last row of each of the run's CSV logs is read.
    """
    history = record.get("train_diagnostics")
    if not history:
        path = Path(results_file)
        for stats in (
            path.with_name(path.stem + "_train_stats.json"),
            Path(record["args"]["out_dir"]) / "train_stats.json",
        ):
            if stats.exists():
                history = json.loads(stats.read_text()).get("diagnostics")
                break
    if not history:
        return _last_logged(Path(record["args"]["out_dir"]) / "train" / "scalars")
    return history[-1]


def _last_logged(scalars: Path) -> dict[str, float]:
    """``{name: last value}`` of a run's refinement/WIN CSV logs (``update_ratio/step0/layer0``)."""
    last = {}
    for group in ("update_ratio", "win_spread"):
        for csv_file in sorted((scalars / group).rglob("*.csv")):
            rows = csv_file.read_text().split()
            if rows:
                last[csv_file.relative_to(scalars).with_suffix("").as_posix()] = float(
                    rows[-1].split(",")[1]
                )
    return last


def _scalars(run_dir: Path, name: str) -> dict[int, float]:
    import csv

    path = run_dir / "train" / "scalars" / f"{name}.csv"
    if not path.exists():
        return {}
    with open(path) as f:
        return {int(row[0]): float(row[1]) for row in csv.reader(f)}


def training_curves(args: Args, started: dict) -> dict:
    """Loss and update ratio of every variant at equal steps, from the CSV logs."""
    reuse = dict(item.split("=", 1) for item in args.reuse)
    dirs = {}
    for name in args.variants:
        if name in reuse and Path(reuse[name]).is_dir():  # VARIANT=RUN_DIR: its logs
            dirs[name] = Path(reuse[name])
        elif name in reuse:
            dirs[name] = Path(json.loads(Path(reuse[name]).read_text())["args"]["out_dir"])
        else:
            dirs[name] = Path(args.out_dir) / name
    loss = {n: _scalars(d, "loss_bc") for n, d in dirs.items()}
    loss = {n: v for n, v in loss.items() if v}
    if not loss:
        raise SystemExit("No training logs found under the variants' out-dirs.")
    last = {n: max(v) for n, v in loss.items()}
    steps = [s for s in range(1000, args.steps + 1, 1000) if all(s <= m for m in last.values())]

    def window(series: dict[int, float], step: int) -> float:  # mean of 5 logged windows
        values = [series[t] for t in range(step - 400, step + 1, 100) if t in series]
        return sum(values) / len(values)

    rows = []
    for step in steps:
        row = {"step": step}
        for n, d in dirs.items():
            if n not in loss:
                continue
            row[f"loss/{n}"] = window(loss[n], step)
            ratios = [_scalars(d, f"update_ratio/step0/layer{i}").get(step) for i in range(8)]
            row[f"update_ratio/{n}"] = [r for r in ratios if r is not None]
        rows.append(row)
    record = {**started, "settings": asdict(args), "last_logged_step": last, "rows": rows}
    out = Path(args.results).with_name(Path(args.results).stem + "_curves.json")
    names = list(loss)
    md = [
        "# Refinement ablation: training curves at equal steps",
        "",
        "Training loss (mean of the 5 logged 100-step windows ending at the step) and "
        "the first refinement step's `||delta theta|| / ||theta||` per layer (%). Last "
        "logged step: " + ", ".join(f"{n} {s}" for n, s in last.items()) + ".",
        "",
        "| step | "
        + " | ".join(f"loss {n}" for n in names)
        + " | "
        + " | ".join(f"update ratio {n}" for n in names if n != "win_only")
        + " |",
        "|---|" + "---|" * (2 * len(names) - ("win_only" in names)),
    ]
    for row in rows:
        cells = [f"{row[f'loss/{n}']:.4f}" for n in names]
        cells += [
            " ".join(f"{100 * r:.1f}" for r in row[f"update_ratio/{n}"]) or "-"
            for n in names
            if n != "win_only"
        ]
        md.append(f"| {row['step']} | " + " | ".join(cells) + " |")
    md += ["", provenance_line(started), ""]
    write_json_and_markdown(out, record, "\n".join(md))
    print("\n".join(md))
    return record


def _minutes(minutes: float | None) -> str:
    """Training minutes (:func:`~disc_modules.experiments.report.train_minutes`: the whole run's, over
    resumes); ``-`` for a result evaluated apart from its training run."""
    return "-" if minutes is None else f"{minutes:.0f}"


def main(argv=None) -> dict:
    plain_logs()  # no ANSI colour codes in log files
    started = provenance()
    args = parse_dataclass(Args, argv)
    if args.curves:
        return training_curves(args, started)
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"Unknown variants {unknown}; choose from {list(VARIANTS)}.")
    if args.reference not in VARIANTS:
        raise SystemExit(f"Unknown --reference {args.reference!r}; choose from {list(VARIANTS)}.")
    records = {n: r for n in args.variants if (r := run_variant(args, n)) is not None}
    if not records:
        raise SystemExit(f"No finished variant under {Path(args.results).with_suffix('')}/ yet.")
    base = args.reference if args.reference in records else None
    rows, summary = [], {}
    for name, rec in records.items():
        entry = {
            "overall": rec["overall"],
            "ci95": success_interval(rec)["ci95"],
            "train_seconds": None if (minutes := train_minutes(rec)) is None else 60 * minutes,
            "command": rec["command"],
            "results_file": rec.get("reused_from", str(result_path(args, name))),
            "git_commit": rec["git_commit"],
            "diagnostics": diagnostics(rec, rec.get("reused_from", str(result_path(args, name)))),
        }
        diff = ""
        if base and name != base:
            paired = entry[f"vs_{base}"] = paired_difference(rec, records[base])
            diff = (
                f"{100 * paired['difference']:+.1f} "
                f"[{100 * paired['ci95'][0]:+.1f}, {100 * paired['ci95'][1]:+.1f}]"
            )
            if excludes_zero(paired["ci95"]):
                diff = f"**{diff}**"
        ratios = [
            v for k, v in sorted(entry["diagnostics"].items()) if k.startswith("update_ratio")
        ]
        spread = [v for k, v in sorted(entry["diagnostics"].items()) if k.startswith("win_spread")]
        rows.append(
            f"| {name} | {100 * rec['overall']:.1f} [{100 * entry['ci95'][0]:.1f}, "
            f"{100 * entry['ci95'][1]:.1f}] | {diff or '-'} | {_minutes(minutes)} | "
            + (" ".join(f"{100 * r:.1f}" for r in ratios) or "-")
            + " | "
            + (" ".join(f"{100 * s:.0f}" for s in spread) or "-")
            + " |"
        )
        summary[name] = entry
    out = Path(args.results)
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {
        **started,
        "settings": asdict(args),
        "seeds": {"train_seed": args.seed},
        "variants": summary,
    }
    atomic_write_text(out, json.dumps(record, indent=2))
    md = [
        "# Meta-World ML45 (state): does the refinement help?",
        "",
        f"DISC `{args.preset}` preset, {args.steps} steps x 256, seed {args.seed}, 45 x 100 demos, "
        f"{args.eval_episodes} novel configurations per task, temporal ensembling. Success in % "
        "with a 95% bootstrap interval over episodes (one training seed: the interval covers "
        f"evaluation noise only). Paired difference against `{args.reference}` on the same "
        "configurations, bold where its interval excludes 0. Update ratio: last logged `||delta theta|| / ||theta||` of each "
        "refinement step, per layer (%); WIN spread: per-task distance of theta^(0) from the "
        "task mean, relative to the mean's norm, per layer (%).",
        "",
        f"| variant | success | vs {args.reference} | train min | update ratio per layer "
        "| WIN spread per layer |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
        provenance_line(started),
        f"Per-variant commands and per-task results: `{out.with_suffix('')}/<variant>.json`.",
        "",
    ]
    atomic_write_text(out.with_suffix(".md"), "\n".join(md))
    print("\n".join(md))
    return record


if __name__ == "__main__":
    main()
