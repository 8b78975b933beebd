"""DISC against the five baselines under one harness, one results table (ML45 or the shared scene).

    python recipes/compare_metaworld.py                      # ML45, all six, short CPU budget
    python recipes/compare_metaworld.py --steps 10000 --eval-episodes 20 --out-dir runs/compare_long \
        --results results/metaworld_ml45_state_compare_long.json
    python recipes/compare_metaworld.py --benchmark shared_scene --seeds 0 1 2 --steps 3000

Each (policy, training seed) is trained and evaluated by ``recipes/bc_metaworld.py``
(``--benchmark shared_scene``: ``recipes/bc_shared_scene.py``) in its own
subprocess with the same demos, steps, batch, learning-rate schedule and
evaluation configurations; only ``--policy``, ``--seed`` and ``--width`` (matched
to DISC's trainable count by :func:`disc_modules.policies.matched_sizes`) differ.
A run whose results file already exists with the same settings is not rerun, so
an interrupted comparison resumes; runs go seed by seed (every policy's first
seed before any second seed) and the table is rebuilt from the per-run files.

Per policy the table gives the mean over seeds with a 95% bootstrap interval
over the pooled episodes of all seeds, each seed's own success, and the paired
difference to DISC on the same (task, configuration, seed index) episodes
(TorchRL's ``bootstrap_estimate`` / ``paired_comparison``). The interval is over
episodes; with 3 seeds the seeds' spread is shown beside it rather than
bootstrapped.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402

from disc_modules.experiments.cli import arg, parse_dataclass, same_recipe_settings  # noqa: E402
from disc_modules.experiments.console import plain_logs  # noqa: E402
from disc_modules.experiments.envs.metaworld import ML45_CATEGORIES, metaworld_tasks  # noqa: E402
from disc_modules.experiments.envs.shared_scene import SHARED_SCENE_CATEGORIES  # noqa: E402
from disc_modules.experiments.migrate import read_any_build  # noqa: E402
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.records import (  # noqa: E402
    recorded_policy_file,
    recorded_preset,
    refinement_steps,
)
from disc_modules.experiments.report import train_minutes  # noqa: E402
from disc_modules.experiments.stats import excludes_zero  # noqa: E402
from disc_modules.guards import atomic_write_text  # noqa: E402
from disc_modules.io import PolicyFileError  # noqa: E402
from disc_modules.policies import (  # noqa: E402
    POLICIES,
    SIZE_KNOBS,
    matched_sizes,
    policy_revision,
    policy_size,
)
from disc_modules.presets import PRESETS, runner_device  # noqa: E402

RECIPES = {
    "ml45": Path(__file__).resolve().parent / "bc_metaworld.py",
    "shared_scene": Path(__file__).resolve().parent / "bc_shared_scene.py",
}
#: per benchmark: default task split, categories, results file, run directory, episodes
BENCHMARKS = {
    "ml45": ("ml45_train", ML45_CATEGORIES, "results/metaworld_ml45_state_compare.json",
             "runs/compare", 10),
    "shared_scene": ("shared_scene", SHARED_SCENE_CATEGORIES, "results/shared_scene_state.json",
                     "runs/compare_shared_scene", 50),
}  # fmt: skip
#: the observation layout sizes are matched with (python -m disc_modules.policies --obs)
SIZE_LAYOUTS = {"ml45": "metaworld_state", "shared_scene": "shared_scene_state"}


@dataclass
class Args:
    """Train and evaluate every policy on Meta-World ML45 or the shared scene (state) and tabulate."""

    benchmark: str = arg(
        "ml45", "ML45 train tasks or the shared scene", choices=["ml45", "shared_scene"]
    )
    policies: list[str] = arg(lambda: list(POLICIES), "policies to compare (DISC first)")
    tasks: list[str] = arg(list, "tasks (default: the benchmark's: 45 ML45 / 9 shared-scene)")
    demos: int = arg(100, "expert demos per task")
    post_success_steps: int = arg(
        0, "expert steps kept after each demo's first success (bc_metaworld.py's flag)"
    )
    steps: int = arg(1500, "training steps, the same for every policy")
    warmup_steps: int = arg(150, "linear warm-up steps")
    batch_size: int = arg(256, "transitions per step")
    tasks_per_batch: int = arg(8, "K tasks per grouped batch")
    lr: float = arg(5e-4, "AdamW learning rate")
    eval_episodes: int | None = arg(
        None,
        "evaluation episodes per task, configurations 0..N-1 (default: ML45 10, shared scene 50)",
    )
    chunk_mode: str = arg("ensemble", "chunk execution", choices=["ensemble", "first"])
    dp_inference_steps: int | None = arg(
        10, "DDIM steps when evaluating dp (none = the model's 100; 10 keeps a CPU run in hours)"
    )
    eval_envs_per_task: int = arg(
        1,
        "envs per task stepped together in each evaluation (the recipe's "
        "--eval-envs-per-task; 10 made a shared-scene DP evaluation 1.79x faster, "
        "results/eval_batch_cpu.md)",
    )
    seeds: list[int] = arg(lambda: [0], "training seeds, the same for every policy")
    confusion_episodes: int | None = arg(
        None, "shared scene: scenes of each run's language-swap matrix (default: the recipe's, 20)"
    )
    preset: str = arg(
        "cpu", "DISC preset whose trainable count every baseline matches", choices=sorted(PRESETS)
    )
    threads: int | None = arg(
        None, "torch CPU threads per run (1 when another job shares a small machine)"
    )
    table_only: bool = arg(
        False, "only tabulate finished results; policies without one are listed as not run"
    )
    reuse: list[str] = arg(
        list,
        "POLICY=RESULTS.json: take a policy's result from an earlier bc_metaworld.py run "
        "(its settings are checked against this comparison's)",
    )
    out_dir: str | None = arg(
        None, "per-run logs and checkpoints (default: runs/compare, runs/compare_shared_scene)"
    )
    overwrite: bool = arg(
        False, "rerun a policy whose results file exists with other settings, replacing it"
    )
    results: str | None = arg(
        None,
        "comparison JSON, a .md and .png are written beside (default: "
        "results/metaworld_ml45_state_compare.json, results/shared_scene_state.json)",
    )
    widths: list[str] = arg(
        list,
        "POLICY=WIDTH: use this size knob instead of the matched one (the table shows the "
        "resulting trainable count)",
    )
    progress: bool = arg(True, "one progress bar over the runs (runs done / total, current, ETA)")
    heldout_wording: bool = arg(
        False,
        "after each run, evaluate its policy file again on held-out wording (paraphrases no "
        "training string uses; --instructions heldout) on the same configurations, into "
        "<results stem>_heldout/; the table's held-out section pairs them with the runs",
    )
    checkpoints_from: str | None = arg(
        None,
        "COMPARISON.json of a finished comparison: evaluate its checkpoints (each run's "
        "recorded policy file, SHA-256 checked) with this command's evaluation settings "
        "(--eval-episodes, --chunk-mode, ...) instead of training; the training settings "
        "must be the ones that comparison used",
    )


def sizes_with_overrides(args: Args) -> dict[str, tuple[int | None, int]]:
    """Matched ``{policy: (width, trainable params)}``, with ``--widths`` overrides applied.

    Raises:
        SystemExit: a malformed ``--widths`` entry or an unknown policy in it.
    """
    layout = SIZE_LAYOUTS[args.benchmark]
    sizes = matched_sizes(args.preset, layout)
    for item in args.widths:
        name, _, width = item.partition("=")
        if name not in sizes or name == "disc" or not width.isdigit():
            raise SystemExit(f"--widths takes POLICY=WIDTH for a baseline; got {item!r}.")
        sizes[name] = (int(width), policy_size(name, int(width), args.preset, layout))
    return sizes


def fill_defaults(args: Args) -> Args:
    """Resolve the benchmark-dependent defaults (tasks, episodes, paths)."""
    split, _, results, out_dir, episodes = BENCHMARKS[args.benchmark]
    args.tasks = args.tasks or metaworld_tasks(split)
    args.eval_episodes = args.eval_episodes or episodes
    args.results = args.results or results
    args.out_dir = args.out_dir or out_dir
    return args


def run_name(name: str, seed: int) -> str:
    """``disc`` for seed 0 (the name single-seed comparisons used), ``disc_seed1`` otherwise."""
    return name if seed == 0 else f"{name}_seed{seed}"


def result_path(args: Args, name: str, seed: int) -> Path:
    return Path(args.results).with_suffix("") / f"{run_name(name, seed)}.json"


#: what a trained policy file depends on: ``--checkpoints-from`` must repeat these
TRAINING_SETTINGS = ("steps", "warmup_steps", "batch_size", "tasks_per_batch", "lr", "demos",
                     "post_success_steps", "preset", "benchmark")  # fmt: skip


def training_checkpoint(args: Args, name: str, seed: int, missing_ok: bool = False) -> Path:
    """The policy file that ``--checkpoints-from``'s comparison trained for (``name``, ``seed``).

    ``missing_ok``: a policy file that no longer exists (run directories do not
    outlive a machine) is named, not refused; a table can still be built from the
    results evaluated with it. A file that exists but differs is refused either way.

    Raises:
        SystemExit: the comparison has no such run, or its policy file is missing or changed.
    """
    source = Path(args.checkpoints_from)
    if not source.exists():
        raise SystemExit(f"--checkpoints-from {source}: no such comparison file.")
    comparison = json.loads(source.read_text())
    trained = comparison.get("settings", {})
    differ = [
        f"--{k.replace('_', '-')}: {trained[k]!r} there, {getattr(args, k)!r} here"
        for k in TRAINING_SETTINGS
        if k in trained and trained[k] != getattr(args, k)
    ]
    if differ:
        raise SystemExit(
            f"--checkpoints-from {source} trained with other settings ({'; '.join(differ)}); "
            "give this command the training settings of that comparison."
        )
    run = comparison.get("policies", {}).get(name, {}).get("runs", {}).get(str(seed))
    if run is None:
        raise SystemExit(
            f"--checkpoints-from {source} has no {name} seed {seed} run; run that comparison "
            "with this policy and seed first."
        )
    results_file = Path(run.get("results_file", ""))
    if not results_file.is_file():
        raise SystemExit(
            f"{name} seed {seed}: its results file {str(results_file)!r} (recorded in {source}, "
            "relative to the repository root) is missing; run from the repository root."
        )
    try:
        record = json.loads(results_file.read_text())
        return recorded_policy_file(record, results_file, missing_ok)
    except PolicyFileError as err:
        raise SystemExit(f"{name} seed {seed}: {err}") from None


def _task_flags(args: Args) -> list[str]:
    """``--tasks`` for a subset of the benchmark's tasks (none for all of them)."""
    if args.tasks and sorted(args.tasks) != sorted(metaworld_tasks(BENCHMARKS[args.benchmark][0])):
        return ["--tasks", *args.tasks]
    return []


def _sampler_and_thread_flags(args: Args, name: str) -> list[str]:
    """DP's DDIM step count (DP runs only), the evaluation's envs per task (when not 1,
    so the commands of earlier runs stay as they were) and ``--threads``."""
    cmd = []
    if name == "dp" and args.dp_inference_steps is not None:
        cmd += ["--dp-inference-steps", str(args.dp_inference_steps)]
    if args.eval_envs_per_task != 1:
        cmd += ["--eval-envs-per-task", str(args.eval_envs_per_task)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    return cmd


def policy_command(
    args: Args,
    name: str,
    width: int | None,
    result: Path,
    seed: int | None = None,
    missing_ok: bool = False,
) -> list[str]:
    """The recipe command line that trains and evaluates one policy at one seed (with
    ``--checkpoints-from``: that evaluates the comparison's trained policy file;
    ``missing_ok`` as in :func:`training_checkpoint`)."""
    seed = args.seeds[0] if seed is None else seed
    cmd = [
        sys.executable,
        str(RECIPES[args.benchmark]),
        "--policy", name,
        "--preset", args.preset,
        "--steps", str(args.steps),
        "--warmup-steps", str(args.warmup_steps),
        "--batch-size", str(args.batch_size),
        "--tasks-per-batch", str(args.tasks_per_batch),
        "--lr", str(args.lr),
        "--eval-episodes", str(args.eval_episodes),
        "--chunk-mode", args.chunk_mode,
        "--seed", str(seed),
        "--device", runner_device(args.preset),
        "--out-dir", str(Path(args.out_dir) / run_name(name, seed)),
        "--results", str(result),
        "--demos", str(args.demos),
        *(["--post-success-steps", str(args.post_success_steps)]
          if args.post_success_steps else []),
        "--no-progress",
    ]  # fmt: skip
    cmd += _task_flags(args)
    if width is not None:
        cmd += ["--width", str(width)]
    if args.benchmark == "shared_scene" and args.confusion_episodes is not None:
        cmd += ["--confusion-episodes", str(args.confusion_episodes)]
    cmd += _sampler_and_thread_flags(args, name)
    if args.checkpoints_from:
        checkpoint = training_checkpoint(args, name, seed, missing_ok)
        cmd += ["--eval-only", "--checkpoint", str(checkpoint)]
    return cmd


# settings that change how fast a run goes or what it films, not what it computes
_SPEED_ONLY = (
    "threads", "progress", "logger", "videos", "video_tasks", "overwrite", "checkpoint_every",
)  # fmt: skip


def _comparison_command(record: dict) -> list[str] | None:
    """The recipe flags a run was started with: written by the runner after the run, else
    read from the run's own recorded command line (a runner stopped while its child
    finished never wrote them)."""
    if "comparison_command" in record:
        return record["comparison_command"]
    words = shlex.split(record.get("command", ""))
    if len(words) > 2 and Path(words[1]).name in {p.name for p in RECIPES.values()}:
        return words[2:]
    return None


def _expected_revision(name: str, cmd: list[str]) -> int | None:
    """The policy revision ``cmd``'s run records: the current one, or for an
    ``--eval-only --checkpoint FILE`` run, that of the policy file it evaluates
    (``None`` when that file no longer exists: the run's record is all there is)."""
    if "--checkpoint" in cmd:
        checkpoint = Path(cmd[cmd.index("--checkpoint") + 1])
        return policy_revision(name, read_any_build(checkpoint)) if checkpoint.is_file() else None
    return policy_revision(name)


def _same_run(args: Args, record: dict, cmd: list[str]) -> bool:
    """Whether ``record`` (a results file) came from ``cmd``'s settings; thread count aside."""
    done = record.get("args")
    if not done or _comparison_command(record) is None:
        return False
    # a policy whose definition changed since (policies.POLICY_REVISIONS) is another run
    expected = _expected_revision(done.get("policy", "disc"), cmd)
    if expected is not None and record.get("policy_revision", 1) != expected:
        return False
    return same_recipe_settings(RECIPES[args.benchmark], done, cmd[2:], _SPEED_ONLY)


SHARED_SETTINGS = (
    "steps",
    "warmup_steps",
    "batch_size",
    "tasks_per_batch",
    "lr",
    "eval_episodes",
    "chunk_mode",
    "demos",
    "post_success_steps",
)


def _reuse_entries(args: Args) -> dict[tuple[str, int], str]:
    """``--reuse POLICY=FILE`` (first seed) and ``POLICY@SEED=FILE`` as ``{(policy, seed): file}``."""
    out = {}
    for item in args.reuse:
        key, path = item.split("=", 1)
        name, _, seed = key.partition("@")
        out[(name, int(seed) if seed else args.seeds[0])] = path
    return out


# the recipes' hypernetwork flags (bc_metaworld.HYPER_OVERRIDE_FLAGS) at their defaults
_PRESET_HYPERNETWORK = {
    "num_steps": None, "share_steps": False, "step_gate": None, "rows_per_token": None,
    "win_layers": None,
}  # fmt: skip


def reused_record(args: Args, name: str, seed: int, path: Path) -> dict:
    """An earlier run's results, after checking it used this comparison's settings.

    Raises:
        SystemExit: the file is missing, is another policy, or differs in a shared setting.
    """
    if not path.exists():
        raise SystemExit(f"--reuse {name}={path}: no such results file.")
    record = json.loads(path.read_text())
    run = record.get("args", {})
    expected = {k: getattr(args, k) for k in SHARED_SETTINGS}
    expected.update(
        policy=name, seed=seed, tasks=sorted(args.tasks), obs="state", eval_seed_offset=0,
        policy_revision=policy_revision(name), preset=args.preset,
    )  # fmt: skip
    found = {
        **run,
        "preset": recorded_preset(record),  # resolved: a record's `auto` names no sizes
        "policy": run.get("policy", record.get("policy")),
        "tasks": sorted(run.get("tasks", [])),
        "post_success_steps": run.get("post_success_steps", 0),  # older runs: none kept
        "policy_revision": record.get("policy_revision", 1),  # policies.POLICY_REVISIONS
    }
    # the comparison runs every policy at its preset: a run with another hypernetwork
    # (an ablation's --num-steps, --rows-per-token, ...) is not its DISC
    for flag, default in _PRESET_HYPERNETWORK.items():
        expected[flag] = default
        found[flag] = run.get(flag, default)
    if name == "disc":  # T as run: a record's None ran T = 1, a new run's None today's default
        expected["num_steps"] = refinement_steps(
            {"preset": args.preset, "device": "cpu"}, recorded=False
        )
        found["num_steps"] = refinement_steps(run, recorded=True)
    wrong = {k: (found.get(k), v) for k, v in expected.items() if found.get(k) != v}
    if wrong:
        detail = ", ".join(f"{k}: {a!r} there, {b!r} here" for k, (a, b) in wrong.items())
        raise SystemExit(f"--reuse {name}={path} was run with other settings ({detail}).")
    record["reused_from"] = str(path)
    return record


def _finished_command(args: Args, name: str, seed: int, width: int | None) -> list[str] | None:
    """The command of (``name``, ``seed``)'s run when a results file for these settings holds it
    (``[]`` for a ``--reuse`` entry, which needs none); ``None`` when it has not run."""
    if (name, seed) in _reuse_entries(args):
        return []
    result = result_path(args, name, seed)
    if not result.exists():  # before the command: --checkpoints-from may lack its training run
        return None
    # checks its policy file, if any and if it still exists (the table needs only results)
    cmd = policy_command(args, name, width, result, seed, missing_ok=True)
    return cmd if _same_run(args, json.loads(result.read_text()), cmd) else None


def run_policy(
    args: Args, name: str, seed: int, width: int | None, cmd: list[str] | None = None
) -> dict:
    """Train + evaluate one policy at one seed (skipped when its results file matches).

    ``cmd`` is the run's :func:`policy_command`, when the caller has built it already
    (building it hashes a ``--checkpoints-from`` policy file).
    """
    reuse = _reuse_entries(args)
    if (name, seed) in reuse:
        print(f"[compare] {name} seed {seed}: reusing {reuse[name, seed]} (settings checked)")
        return reused_record(args, name, seed, Path(reuse[name, seed]))
    result = result_path(args, name, seed)
    cmd = cmd or policy_command(args, name, width, result, seed)
    if result.exists():
        record = json.loads(result.read_text())
        if _same_run(args, record, cmd):
            print(f"[compare] {name} seed {seed}: reusing {result}", flush=True)
            return record
        if not args.overwrite:
            raise SystemExit(
                f"{result} exists but was run with other settings; pass --overwrite to rerun "
                f"{name} and replace it, or --results elsewhere."
            )
        cmd.append("--overwrite")
    log = Path(args.out_dir) / f"{run_name(name, seed)}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"[compare] {name} seed {seed}: {' '.join(cmd[1:])} (log: {log})", flush=True)
    with open(log, "a") as out:
        done = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise SystemExit(f"{name} seed {seed} failed with exit code {done.returncode}; see {log}.")
    record = json.loads(result.read_text())
    record["comparison_command"] = cmd[2:]
    atomic_write_text(result, json.dumps(record, indent=2))
    return record


def heldout_path(args: Args, name: str, seed: int) -> Path:
    """Where (``name``, ``seed``)'s held-out wording results go (read by :func:`heldout_summary`)."""
    results = Path(args.results)
    return results.with_name(results.stem + "_heldout") / f"{run_name(name, seed)}.json"


def heldout_command(
    args: Args, name: str, seed: int, record: dict, policy: str | Path | None = None
) -> list[str]:
    """The ``--eval-only`` command that evaluates a finished run's policy file on the
    held-out wording, on the run's own configurations (``--eval-episodes``).

    ``policy``: the file to evaluate when it is not the recorded path (a committed copy
    with the recorded SHA-256, :func:`disc_modules.experiments.records.recorded_policy_file`)."""
    run = run_name(name, seed)
    cmd = [
        sys.executable,
        str(RECIPES[args.benchmark]),
        "--eval-only",
        "--checkpoint", str(policy or record["checkpoint"]),
        "--instructions", "heldout",
        "--eval-episodes", str(record["episodes_per_task"]),
        "--chunk-mode", args.chunk_mode,
        "--out-dir", str(Path(args.out_dir) / f"{run}_heldout"),
        "--results", str(heldout_path(args, name, seed)),
        "--no-progress",
    ]  # fmt: skip
    cmd += _task_flags(args)
    if args.benchmark == "shared_scene":
        cmd += ["--confusion-episodes", "0"]  # the swap pass is the canonical run's
    return cmd + _sampler_and_thread_flags(args, name)


def run_heldout(args: Args, name: str, seed: int, record: dict) -> Path:
    """Evaluate a finished run's policy file on held-out wording (kept when the results
    file there already evaluated that very file).

    Raises:
        SystemExit: the run's policy file is gone (and no committed copy has its SHA-256)
            or was changed since the run, a results file there evaluated another file
            (without ``--overwrite``), or the evaluation failed.
    """
    path = heldout_path(args, name, seed)
    if path.exists():
        done = json.loads(path.read_text())
        if done.get("checkpoint_sha256") == record.get("checkpoint_sha256"):
            print(f"[compare] {name} seed {seed} held-out wording: reusing {path}", flush=True)
            return path
        if not args.overwrite:
            raise SystemExit(
                f"{path} evaluated another policy file than {name} seed {seed}'s run; pass "
                "--overwrite to evaluate this one and replace it, or --results elsewhere."
            )
    try:  # the bytes the run evaluated, or a committed copy of them: never another policy
        policy = recorded_policy_file(record, result_path(args, name, seed))
    except PolicyFileError as err:
        raise SystemExit(
            f"{name} seed {seed}: {err} Its held-out wording cannot be evaluated; rerun the "
            "run (--overwrite) or drop --heldout-wording."
        ) from None
    cmd = heldout_command(args, name, seed, record, policy)
    if path.exists():
        cmd.append("--overwrite")
    log = Path(args.out_dir) / f"{run_name(name, seed)}_heldout.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"[compare] {name} seed {seed} held-out wording: {' '.join(cmd[1:])} (log: {log})",
          flush=True)  # fmt: skip
    with open(log, "a") as out:
        done = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise SystemExit(
            f"{name} seed {seed} held-out wording failed with exit code {done.returncode}; "
            f"see {log}."
        )
    return path


def _mean_known(values: list[float | None]) -> float | None:
    """The mean of the known values (``None``: none known)."""
    known = [v for v in values if v is not None]
    return sum(known) / len(known) if known else None


def _minutes(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"


def policy_summary(runs: dict[int, dict], disc_runs: dict[int, dict] | None) -> dict:
    """Mean over seeds, 95% interval over pooled episodes, per-seed success, paired gap to DISC.

    ``runs``: ``{seed: results record}`` of one policy. The paired difference uses
    the seeds both policies have, episode ``i`` of task ``t`` at seed ``s``
    against the same in DISC's run (same configuration, same seed index).
    """
    from disc_modules.experiments.stats import paired_seeds_difference, pooled_interval

    seeds = sorted(runs)
    pooled = pooled_interval([runs[s] for s in seeds])
    out = {
        "seeds": seeds,
        "success": pooled["mean"],
        "ci95": pooled["ci95"],
        "per_seed": {s: runs[s]["overall"] for s in seeds},
        "per_category": {
            c: sum(runs[s]["per_category"][c]["success"] for s in seeds) / len(seeds)
            for c in runs[seeds[0]]["per_category"]
        },
        "train_minutes": _mean_known([train_minutes(runs[s]) for s in seeds]),
        "eval_minutes": sum(runs[s]["eval_seconds"] for s in seeds) / 60 / len(seeds),
    }
    diag = [runs[s]["confusion"]["diagonal"] for s in seeds if "confusion" in runs[s]]
    if diag:
        out["instruction_followed"] = sum(diag) / len(diag)
    went = [
        runs[s]["confusion"]["lifted_instructed"]
        for s in seeds
        if "lifted_instructed" in runs[s].get("confusion", {})
    ]
    if went:  # the first block picked up was the instructed one (runs that record it)
        out["picked_instructed_block"] = sum(went) / len(went)
        out["picked_instructed_block_seeds"] = len(went)
    if disc_runs:
        both = [s for s in seeds if s in disc_runs]
        if both:
            # raises if a pair was evaluated on other configurations: not a paired gap
            cmp = paired_seeds_difference([runs[s] for s in both], [disc_runs[s] for s in both])
            out["vs_disc"] = {"seeds": both, "difference": cmp["difference"], "ci95": cmp["ci95"]}
    return out


def _check_heldout_pair(path: Path, heldout: dict, canonical: dict) -> None:
    """A held-out run pairs with a canonical run only if it evaluated that run's policy
    file (same SHA-256) on the same tasks, episodes and configurations.

    Raises:
        SystemExit: naming the file and what differs.
    """
    from disc_modules.experiments.stats import paired_difference

    mine, theirs = heldout.get("checkpoint_sha256"), canonical.get("checkpoint_sha256")
    if mine and theirs and mine != theirs:
        raise SystemExit(
            f"{path} evaluated {heldout.get('checkpoint')!r}, not the policy file of its "
            f"canonical run ({canonical.get('checkpoint')!r}, another SHA-256); rerun it with "
            "--eval-only --checkpoint on that file."
        )
    try:
        paired_difference(heldout, canonical)
    except ValueError as err:
        raise SystemExit(
            f"{path} does not pair with its canonical run: {err} Rerun it with the same "
            "--eval-episodes and tasks."
        ) from None


def heldout_summary(args: Args, runs: dict[str, dict[int, dict]]) -> dict[str, dict]:
    """Held-out wording per policy, from ``<results>_heldout/<policy>[_seed<k>].json``.

    Those files are evaluation-only runs of a run's checkpoint with
    ``--instructions heldout`` on the same configurations: ``--heldout-wording``
    makes them (:func:`run_heldout`), or a ``--eval-only`` command run by hand.
    Per policy: success pooled over the seeds that have one, 95% interval, and the
    paired difference to the same seeds' canonical episodes. Each held-out file must
    have evaluated its canonical run's policy file on the same configurations
    (:func:`_check_heldout_pair`); the files' recorded training seed is not compared,
    as ``--eval-only`` recorded ``--seed`` (0) there before it recorded the file's.
    """
    from torchrl.collectors import paired_comparison

    from disc_modules.experiments.stats import episode_outcomes, pooled_interval

    out = {}
    for name, by_seed in runs.items():
        paths = {seed: heldout_path(args, name, seed) for seed in sorted(by_seed)}
        found = {seed: json.loads(p.read_text()) for seed, p in paths.items() if p.exists()}
        if not found:
            continue
        for seed, record in found.items():
            _check_heldout_pair(paths[seed], record, by_seed[seed])
        held = torch.cat([episode_outcomes(found[s])[1] for s in found])
        canon = torch.cat([episode_outcomes(by_seed[s])[1] for s in found])
        interval = pooled_interval(list(found.values()))
        cmp = paired_comparison(held, canon, generator=torch.Generator().manual_seed(0))
        out[name] = {
            "seeds": list(found),
            "heldout": interval["mean"],
            "ci95": interval["ci95"],
            "canonical": float(canon.mean()),
            "difference": float(cmp["estimate"]),
            "difference_ci95": [float(cmp["ci_low"]), float(cmp["ci_high"])],
            "files": [str(paths[s]) for s in found],
            "outcomes": {s: episode_outcomes(found[s])[1] for s in found},
        }
    disc = out.get("disc")
    for name, row in out.items():
        shared = [s for s in row["seeds"] if disc and s in disc["seeds"]]
        if name == "disc" or not shared:
            continue
        # held-out wording, this policy minus DISC on the same seeds' configurations
        mine = torch.cat([row["outcomes"][s] for s in shared])
        theirs = torch.cat([disc["outcomes"][s] for s in shared])
        cmp = paired_comparison(mine, theirs, generator=torch.Generator().manual_seed(0))
        row["vs_disc"] = {
            "seeds": shared,
            "difference": float(cmp["estimate"]),
            "ci95": [float(cmp["ci_low"]), float(cmp["ci_high"])],
        }
    for row in out.values():
        del row["outcomes"]
    return out


def heldout_table(rows: dict[str, dict]) -> list[str]:
    """Markdown rows of :func:`heldout_summary`."""
    if not rows:
        return []
    lines = [
        "Held-out wording (3 paraphrases per task that no training string uses; checkpoints "
        "trained on the canonical instruction only; the same configurations):",
        "",
        "| policy | seeds | held-out [95% CI] | canonical, same seeds | held-out minus canonical (paired) | held-out minus DISC's held-out (paired, shared seeds) |",
        "|---|---|---|---|---|---|",
    ]  # fmt: skip

    def paired(value: float, ci: list[float]) -> str:
        text = f"{100 * value:+.1f} {_interval(ci)}"
        return f"**{text}**" if excludes_zero(ci) else text

    for name, r in rows.items():
        vs = r.get("vs_disc")
        lines.append(
            f"| {name} | {', '.join(map(str, r['seeds']))} | {100 * r['heldout']:.1f} "
            f"{_interval(r['ci95'])} | {100 * r['canonical']:.1f} | "
            f"{paired(r['difference'], r['difference_ci95'])} | "
            + ("-" if vs is None else f"{paired(vs['difference'], vs['ci95'])} (seeds "
               f"{', '.join(map(str, vs['seeds']))})")
            + " |"
        )  # fmt: skip
    return [*lines, ""]


def _picked(row: dict) -> str:
    """`` (picked the instructed block first: x%)`` where the runs record it."""
    if "picked_instructed_block" not in row:
        return ""
    n, of = row["picked_instructed_block_seeds"], len(row["seeds"])
    runs = "" if n == of else f", {n} of {of} runs record it"
    return (
        f" (picked the instructed block first: {100 * row['picked_instructed_block']:.0f}%{runs})"
    )


def _interval(ci: list[float], scale: float = 100) -> str:
    return f"[{scale * ci[0]:.1f}, {scale * ci[1]:.1f}]"


def table(
    summaries: dict[str, dict], sizes: dict[str, tuple[int | None, int]], categories
) -> list[str]:
    """Markdown rows: policy, size, per-category, overall with interval, seeds, paired gap to DISC."""
    disc_params = sizes["disc"][1]
    confusion = any("instruction_followed" in v for v in summaries.values())
    lines = [
        "| policy | size knob | trainable params | vs DISC size | "
        + " | ".join(categories)
        + " | overall [95% CI] | per seed | minus DISC [95% CI] |"
        + (" instruction followed |" if confusion else "")
        + " train min | eval min |",
        "|---|---|---|---|" + "---|" * (len(categories) + 5 + confusion),
    ]
    for name, row in summaries.items():
        width, n = sizes[name]
        knob = "default" if width is None else f"{SIZE_KNOBS[name]}={width}"
        per_cat = [
            "-" if c not in row["per_category"] else f"{100 * row['per_category'][c]:.1f}"
            for c in categories
        ]
        seeds = ", ".join(f"{100 * v:.1f}" for v in row["per_seed"].values())
        gap = "-"
        if "vs_disc" in row and name != "disc":
            d = row["vs_disc"]
            text = f"{100 * d['difference']:+.1f} {_interval(d['ci95'])}"
            gap = f"**{text}**" if excludes_zero(d["ci95"]) else text
        lines.append(
            f"| {name} | {knob} | {n:,} | {n / disc_params:.2f} | "
            + " | ".join(per_cat)
            + f" | {100 * row['success']:.1f} {_interval(row['ci95'])} | {seeds} | {gap} |"
            + (
                f" {100 * row['instruction_followed']:.1f}{_picked(row)} |"
                if "instruction_followed" in row
                else (" - |" if confusion else "")
            )
            + f" {_minutes(row['train_minutes'])} | {row['eval_minutes']:.1f} |"
        )
    return lines


def plot(summaries: dict[str, dict], path: Path, categories) -> Path:
    """Grouped bars: success per category and overall (with its 95% interval), one colour per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [*categories, "overall"]
    fig, ax = plt.subplots(figsize=(9, 3.6))
    width = 0.8 / len(summaries)
    for i, (name, row) in enumerate(summaries.items()):
        values = [100 * row["per_category"].get(c, 0.0) for c in categories]
        xs = [g + (i - (len(summaries) - 1) / 2) * width for g in range(len(groups))]
        bars = ax.bar(xs, [*values, 100 * row["success"]], width, label=name)
        low, high = (100 * v for v in row["ci95"])
        ax.errorbar(
            xs[-1],
            100 * row["success"],
            yerr=[[100 * row["success"] - low], [high - 100 * row["success"]]],
            color="black",
            capsize=2,
            lw=1,
        )
        del bars
    ax.set_xticks(range(len(groups)), groups)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(ncol=len(summaries), fontsize=8, loc="upper center", bbox_to_anchor=(0.5, 1.16))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def wording_bars(rows: dict[str, dict]) -> list[tuple[str, float, float, float, float]]:
    """``(policy, canonical %, held-out %, held-out low %, held-out high %)`` per policy
    of :func:`heldout_summary`, canonical on the same seeds as the held-out runs."""
    return [
        (name, 100 * r["canonical"], 100 * r["heldout"], 100 * r["ci95"][0], 100 * r["ci95"][1])
        for name, r in rows.items()
    ]


def plot_wording(rows: dict[str, dict], path: Path) -> Path:
    """Per policy, canonical against held-out wording (with its 95% interval) side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bars = wording_bars(rows)
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(bars), 3.2))
    xs = range(len(bars))
    canonical = [b[1] for b in bars]
    heldout = [b[2] for b in bars]
    ax.bar([x - 0.2 for x in xs], canonical, 0.4, label="canonical instruction", color="0.7")
    ax.bar([x + 0.2 for x in xs], heldout, 0.4, label="held-out wording", color="tab:blue")
    ax.errorbar(
        [x + 0.2 for x in xs], heldout,
        yerr=[[h - b[3] for h, b in zip(heldout, bars)], [b[4] - h for h, b in zip(heldout, bars)]],
        fmt="none", color="black", capsize=3, lw=1,
    )  # fmt: skip
    for x, (_, c, h, _, high) in zip(xs, bars):  # labels above the bar / its interval
        ax.text(x - 0.2, c + 1.5, f"{c:.0f}", ha="center", fontsize=8)
        ax.text(x + 0.2, high + 1.5, f"{h:.0f}", ha="center", fontsize=8)
    ax.set_xticks(list(xs), [b[0] for b in bars])
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_policy_confusions(runs: dict[str, dict[int, dict]], out: Path) -> Path | None:
    """Each policy's language-swap matrix (seeds pooled), side by side: ``<out>_confusion.png``."""
    from disc_modules.experiments.confusion import mean_confusion, plot_confusions

    pooled = {}
    for name, by_seed in runs.items():
        matrices = [rec["confusion"] for rec in by_seed.values() if "confusion" in rec]
        if matrices:
            m = mean_confusion(matrices)
            pooled[f"{name}: instruction followed {100 * m['diagonal']:.1f}%"] = m
    if not pooled:
        return None
    path = out.with_name(out.stem + "_confusion.png")
    plot_confusions(pooled, path)
    return path


def main(argv=None) -> dict:
    plain_logs()  # no ANSI colour codes in log files
    started = provenance()
    args = fill_defaults(parse_dataclass(Args, argv))
    unknown = [p for p in args.policies if p not in POLICIES]
    if unknown:
        raise SystemExit(f"Unknown policies {unknown}; choose from {list(POLICIES)}.")
    bad = [
        r
        for r in args.reuse
        if "=" not in r or r.split("=", 1)[0].partition("@")[0] not in args.policies
    ]
    if bad:
        raise SystemExit(
            f"--reuse takes POLICY=RESULTS.json or POLICY@SEED=RESULTS.json with POLICY among "
            f"--policies; got {bad}."
        )
    if args.confusion_episodes is not None and args.benchmark != "shared_scene":
        raise SystemExit("--confusion-episodes applies to --benchmark shared_scene only.")
    if not args.seeds or len(set(args.seeds)) != len(args.seeds):
        raise SystemExit(f"--seeds must name distinct seeds, got {args.seeds}.")
    _, categories, _, _, _ = BENCHMARKS[args.benchmark]
    sizes = sizes_with_overrides(args)
    runs: dict[str, dict[int, dict]] = {name: {} for name in args.policies}
    missing = []
    plan = [(name, seed) for seed in args.seeds for name in args.policies]  # seed-major
    from tqdm.auto import tqdm

    bar = tqdm(total=len(plan), desc="compare", unit="run", disable=not args.progress)
    try:
        for name, seed in plan:
            bar.set_postfix_str(f"{name} seed {seed}")
            cmd = None
            if args.table_only:
                cmd = _finished_command(args, name, seed, sizes[name][0])
                if cmd is None:
                    missing.append(f"{name} seed {seed}")
                    bar.update()
                    continue
            runs[name][seed] = run_policy(args, name, seed, sizes[name][0], cmd)
            if args.heldout_wording and not args.table_only:
                run_heldout(args, name, seed, runs[name][seed])
            bar.update()
    finally:
        bar.close()
    runs = {name: r for name, r in runs.items() if r}
    if not runs:
        raise SystemExit(f"No finished results under {Path(args.results).with_suffix('')}/ yet.")
    summaries = {}
    for name, by_seed in runs.items():
        try:
            summaries[name] = policy_summary(by_seed, runs.get("disc"))
        except ValueError as err:  # a gap to DISC on other configurations is no paired gap
            raise SystemExit(
                f"{name} against disc: {err} Rerun one of them with the same "
                "--eval-episodes and tasks."
            ) from None
    heldout = heldout_summary(args, runs)
    out = Path(args.results)
    benchmark = (
        "Meta-World ML45 (train tasks), state observations"
        if args.benchmark == "ml45"
        else "Shared scene (3 blocks x 3 bowls), state observations"
    )
    record = {
        **started,
        "benchmark": benchmark,
        "settings": asdict(args),
        "not_run": missing,
        "heldout_wording": heldout,
        "seeds": {"train_seeds": args.seeds, "eval_configurations": f"0..{args.eval_episodes - 1}"},
        "policies": {
            name: {
                "width": sizes[name][0],
                "trainable_params": sizes[name][1],
                **summaries[name],
                "runs": {
                    seed: {
                        "overall_success": rec["overall"],
                        "git_commit": rec["git_commit"],
                        "command": rec["command"]
                        if "reused_from" in rec
                        else f"python recipes/{RECIPES[args.benchmark].name} "
                        + " ".join(_comparison_command(rec)),
                        "results_file": rec.get("reused_from", str(result_path(args, name, seed))),
                    }
                    for seed, rec in sorted(runs[name].items())
                },
            }
            for name in runs
        },
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(record, indent=2))
    chart = plot(summaries, out.with_suffix(".png"), categories)
    confusion_chart = plot_policy_confusions(runs, out)
    wording_chart = (
        plot_wording(heldout, out.with_name(out.stem + "_wording.png")) if heldout else None
    )
    md = [
        f"# {benchmark}: DISC against the baselines, one harness",
        "",
        f"{args.steps} training steps x {args.batch_size} transitions for every policy (seeds "
        f"asked: {', '.join(map(str, args.seeds))}, the ones run per policy under 'per seed'; "
        f"AdamW lr {args.lr}, {args.warmup_steps} warm-up, "
        f"cosine), the same {len(args.tasks)} x {args.demos} expert demos, {args.eval_episodes} "
        f"novel configurations per task (0..{args.eval_episodes - 1}), chunks: {args.chunk_mode}"
        + (
            f"; dp samples with {args.dp_inference_steps} DDIM steps."
            if "dp" in runs and args.dp_inference_steps
            else "."
        ),
        "Success in %. Widths matched to DISC's trainable count (`python -m disc_modules.policies`). "
        "Overall: mean over the seeds run, 95% bootstrap interval over their pooled episodes; "
        "minus DISC: paired difference on the same episodes (bold where the interval excludes 0). "
        "Train min: mean per run, summed from each run's training log (across resumes); "
        "eval min: evaluation (and language-swap pass) per run.",
        "",
        f"![success per category]({chart.name})",
        "",
        *(
            [
                "Language swap (every instruction from the same scenes; rows: instructed, "
                "columns: the first block to rest in a bowl; all seeds pooled):",
                "",
                f"![instructed x achieved]({confusion_chart.name})",
                "",
            ]
            if confusion_chart
            else []
        ),
        *table(summaries, sizes, categories),
        "",
        *(
            [f"![canonical against held-out wording]({wording_chart.name})", ""]
            if wording_chart
            else []
        ),
        *heldout_table(heldout),
        *([f"Not run under these settings: {', '.join(missing)}.", ""] if missing else []),
        provenance_line(started),
        "Per-run commands and per-task results: "
        f"`{out.with_suffix('')}/<policy>[_seed<k>].json` (each records its own commit).",
        "",
    ]
    atomic_write_text(out.with_suffix(".md"), "\n".join(md))
    print("\n".join(md))
    return record


if __name__ == "__main__":
    main()
