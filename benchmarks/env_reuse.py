"""What building Meta-World envs costs an evaluation, and what building them once saves.

    python benchmarks/env_reuse.py [--task door-lock] [--episodes 20] [--repeats 3]

Two measurements in one process, each on ``--episodes`` held-out configurations of
``--task`` (one env per configuration, stepped together, as the few-shot recipe
evaluates):

- **build**: constructing and resetting the batched env with TorchRL's ``SerialEnv``
  (it builds every sub-env once to read its specs, closes it and builds it again)
  against :class:`disc_modules.experiments.evaluate.BuiltOnceSerialEnv` (each sub-env built once).
- **repeat**: ``--repeats`` evaluations of one policy, interleaved: each with a fresh
  env (``evaluate_tasks`` builds and closes it) against one env built beforehand and
  passed as ``env=`` (the few-shot recipe's 21 evaluations per task and seed), both
  on what ``make_task_env`` builds (a ``MetaWorldBatchEnv`` since it exists;
  ``results/env_reuse_cpu.md`` was measured on the ``SerialEnv`` before it). The
  outcomes must be the same; the benchmark stops with an error if they are not.

Writes JSON + Markdown (command, commit, machine). Ratios, not seconds, carry over:
the machine is shared.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._cli import add_run_options, apply_run_options  # noqa: E402
from disc_modules.experiments.envs.metaworld import task_instruction  # noqa: E402
from disc_modules.experiments.envs.torchrl_metaworld import heldout_configuration_env_fns  # noqa: E402
from disc_modules.experiments.evaluate import (  # noqa: E402
    BuiltOnceSerialEnv,
    EvalConfig,
    evaluate_tasks,
    keep_thread_count,
    make_task_env,
)
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402


@keep_thread_count()
def time_build(env_class, fns: list) -> float:
    """Seconds to construct and reset one batched env of ``fns`` (then closed)."""
    t0 = time.perf_counter()
    env = env_class(len(fns), fns)
    env.reset()
    seconds = time.perf_counter() - t0
    env.close()
    return seconds


@keep_thread_count()
def time_repeats(policy, fns: list, repeats: int, config: EvalConfig) -> dict:
    """Interleaved fresh-env and reused-env evaluations: seconds and outcomes of each."""
    names = [str(k) for k in range(len(fns))]
    fresh, reused, outcomes = [], [], set()
    shared = make_task_env(fns, config.num_workers)
    try:
        for _ in range(repeats):
            for seconds, env in ((fresh, None), (reused, shared)):
                t0 = time.perf_counter()
                out = evaluate_tasks(policy, fns, names, config, progress=False, env=env)
                seconds.append(time.perf_counter() - t0)
                outcomes.add(tuple(out["per_task"][n]["outcomes"][0] for n in names))
    finally:
        shared.close()
    if len(outcomes) != 1:
        raise SystemExit("error: a reused env gave other outcomes than a fresh one.")
    return {"fresh_seconds": fresh, "reused_seconds": reused, "successes": sum(outcomes.pop())}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="door-lock", help="Meta-World task (default: door-lock)")
    parser.add_argument("--episodes", type=int, default=20, help="configurations (envs)")
    add_run_options(parser, results="results/env_reuse_cpu.json", repeats=3)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    apply_run_options(parser, args)
    from torchrl.envs import SerialEnv

    from disc_modules.experiments.migrate import load_any_policy

    started = provenance()
    fns = heldout_configuration_env_fns(args.task, args.episodes)
    build = {
        "torchrl_serial_env": [time_build(SerialEnv, fns) for _ in range(args.repeats)],
        "built_once_serial_env": [time_build(BuiltOnceSerialEnv, fns) for _ in range(args.repeats)],
    }
    policy = load_any_policy(args.checkpoint).eval()
    config = EvalConfig(episodes_per_task=1, chunk_mode="ensemble")
    repeat = time_repeats(policy, fns, args.repeats, config)
    median = {
        "build_torchrl": statistics.median(build["torchrl_serial_env"]),
        "build_once": statistics.median(build["built_once_serial_env"]),
        "eval_fresh": statistics.median(repeat["fresh_seconds"]),
        "eval_reused": statistics.median(repeat["reused_seconds"]),
    }
    record = {
        **started,
        "task": args.task,
        "instruction": task_instruction(args.task),
        "episodes": args.episodes,
        "repeats": args.repeats,
        "checkpoint": args.checkpoint,
        "threads": torch.get_num_threads(),
        "build_seconds": build,
        "repeat": repeat,
        "median_seconds": median,
        "build_ratio": median["build_torchrl"] / median["build_once"],
        "reuse_ratio": median["eval_fresh"] / median["eval_reused"],
    }
    md = "\n".join(
        [
            f"# Env building in an evaluation ({args.task}, {args.episodes} configurations)",
            "",
            provenance_line(record),
            "",
            f"Medians of {args.repeats}; {torch.get_num_threads()} torch thread(s).",
            "",
            "| measurement | seconds | ratio |",
            "|---|---|---|",
            f"| build + reset, TorchRL `SerialEnv` | {median['build_torchrl']:.2f} | "
            f"{record['build_ratio']:.2f}x |",
            f"| build + reset, `BuiltOnceSerialEnv` | {median['build_once']:.2f} | 1 |",
            f"| evaluation, fresh env each time | {median['eval_fresh']:.2f} | "
            f"{record['reuse_ratio']:.2f}x |",
            f"| evaluation, one env reused (`env=`) | {median['eval_reused']:.2f} | 1 |",
            "",
            f"Both evaluations gave the same outcomes ({repeat['successes']} of "
            f"{args.episodes} successes).",
            "",
        ]
    )
    write_json_and_markdown(Path(args.results), record, md)
    print(md)
    return record


if __name__ == "__main__":
    main()
