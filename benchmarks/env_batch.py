"""What stepping Meta-World envs in one ``MetaWorldBatchEnv`` saves an evaluation.

    python benchmarks/env_batch.py [--tasks bin-picking] [--episodes 20] [--repeats 3]
        [--checkpoint metaworld-ml45-state] [--max-steps 500]

One process, ``--episodes`` held-out configurations of each of ``--tasks``, each its
own env (the few-shot recipe's layout with one task; ``--tasks`` many and
``--episodes 1`` is an ML45 evaluation round). Each repeat evaluates the policy
twice through :func:`disc_modules.experiments.evaluate.evaluate_tasks`, on a TorchRL
``SerialEnv`` of the per-env wrappers (``make_task_env(..., batched=False)``, the
path before the batch env) and on one
:class:`~disc_modules.experiments.envs.metaworld_batch.MetaWorldBatchEnv` (the default), in
alternating order; both envs are built before the clock starts. The outcomes and
episode lengths must be the same; the benchmark stops with an error if not.

The default task, bin-picking, is one the ML45 policy does not solve before
adapting, so every episode runs to the step limit: the few-shot controls' case.
Writes JSON + Markdown (command, commit, machine). Ratios, not seconds, carry
over: the machine is shared.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._cli import add_run_options, apply_run_options, load_any  # noqa: E402
from disc_modules.experiments.envs.metaworld import MetaWorldConfig, check_tasks  # noqa: E402
from disc_modules.experiments.envs.torchrl_metaworld import evaluation_env_fns  # noqa: E402
from disc_modules.experiments.evaluate import (  # noqa: E402
    EvalConfig,
    evaluate_tasks,
    keep_thread_count,
    make_task_env,
)
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402

VARIANTS = {"serial": False, "batch": True}  # name -> make_task_env(batched=...)


@keep_thread_count()
def time_variants(policy, tasks: list[str], fns: list, config: EvalConfig, repeats: int) -> dict:
    """``{variant: {"seconds": [...], "outcomes": ..., "lengths": ...}}`` over interleaved repeats."""
    runs = {name: {"seconds": []} for name in VARIANTS}
    envs = {name: make_task_env(fns, batched=batched) for name, batched in VARIANTS.items()}
    try:
        for r in range(repeats):
            order = list(VARIANTS) if r % 2 == 0 else list(reversed(VARIANTS))
            for name in order:
                t0 = time.perf_counter()
                out = evaluate_tasks(policy, fns, tasks, config, progress=False, env=envs[name])
                runs[name]["seconds"].append(time.perf_counter() - t0)
                runs[name]["outcomes"] = {t: r["outcomes"] for t, r in out["per_task"].items()}
                runs[name]["lengths"] = {t: r["mean_length"] for t, r in out["per_task"].items()}
    finally:
        for env in envs.values():
            env.close(raise_if_closed=False)
    for key in ("outcomes", "lengths"):
        if runs["serial"][key] != runs["batch"][key]:
            raise SystemExit(f"error: the batch env gave other {key} than the SerialEnv.")
    return runs


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=["bin-picking"], help="Meta-World tasks")
    parser.add_argument("--episodes", type=int, default=20, help="configurations (envs) per task")
    parser.add_argument("--max-steps", type=int, default=500, help="episode step limit")
    add_run_options(parser, results="results/env_batch_cpu.json", repeats=3)
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.max_steps < 1:
        parser.error("--episodes and --max-steps must be >= 1")
    try:
        check_tasks(args.tasks)
    except ValueError as err:
        parser.error(str(err))
    apply_run_options(parser, args)

    started = provenance()
    fns = evaluation_env_fns(
        args.tasks, args.episodes, MetaWorldConfig(max_steps=args.max_steps),
        envs_per_task=args.episodes,
    )  # fmt: skip
    config = EvalConfig(
        episodes_per_task=args.episodes, max_steps=args.max_steps, envs_per_task=args.episodes
    )
    policy = load_any(args.checkpoint).eval()
    runs = time_variants(policy, args.tasks, fns, config, args.repeats)
    median = {name: statistics.median(run["seconds"]) for name, run in runs.items()}
    episodes = args.episodes * len(args.tasks)
    successes = sum(sum(o) for o in runs["batch"]["outcomes"].values())
    steps = sum(runs["batch"]["lengths"].values()) * args.episodes
    record = {
        **started,
        "tasks": args.tasks,
        "episodes_per_task": args.episodes,
        "max_steps": args.max_steps,
        "repeats": args.repeats,
        "checkpoint": args.checkpoint,
        "threads": torch.get_num_threads(),
        "seconds": {name: run["seconds"] for name, run in runs.items()},
        "median_seconds": median,
        "ratio": median["serial"] / median["batch"],
        "env_steps": steps,
        "successes": successes,
        "outcomes": runs["batch"]["outcomes"],
    }
    per_step = {name: 1e3 * s / steps for name, s in median.items()}
    md = "\n".join(
        [
            f"# Batched Meta-World envs in an evaluation ({', '.join(args.tasks)}; "
            f"{episodes} envs)",
            "",
            provenance_line(record),
            "",
            f"Medians of {args.repeats}; {torch.get_num_threads()} torch thread(s); "
            f"{steps:,.0f} env steps per evaluation (step limit {args.max_steps}).",
            "",
            "| env | seconds | ms per env step | ratio |",
            "|---|---|---|---|",
            f"| TorchRL `SerialEnv` of per-env wrappers | {median['serial']:.2f} | "
            f"{per_step['serial']:.2f} | {record['ratio']:.2f}x |",
            f"| `MetaWorldBatchEnv` (default) | {median['batch']:.2f} | "
            f"{per_step['batch']:.2f} | 1 |",
            "",
            f"Both gave the same outcomes and episode lengths ({successes} of {episodes} "
            "successes).",
            "",
        ]
    )
    write_json_and_markdown(Path(args.results), record, md)
    print(md)
    return record


if __name__ == "__main__":
    main()
