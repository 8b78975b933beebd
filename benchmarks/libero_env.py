"""LIBERO simulator cost: env build, reset, step with both cameras; full-evaluation estimate.

    python benchmarks/libero_env.py [--suite libero_90] [--task 0] [--steps 50] [--fast-render]

Needs the ``libero`` extra. Times one task's TorchRL env (``make_libero_env``):
construction, ``reset()`` (init state + 10 settle steps) and ``step()`` with zero
actions (agentview + eye-in-hand rendered at ``--image-size``), then estimates a
full evaluation of ``--num-eval-tasks`` x ``--eval-episodes`` episodes from the
measured times, ``--mean-steps`` steps per episode (an assumption: successes end
early) and ``--policy-ms`` of policy time per step (the two ResNet-18s at batch 1 on
this CPU, from ``benchmarks/latency.py``). Writes JSON + Markdown.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suite", default="libero_90", help="LIBERO suite (default: libero_90)")
    parser.add_argument("--task", type=int, default=0, help="task index in the suite (default: 0)")
    parser.add_argument(
        "--image-size", type=int, default=128, help="rendered image side (default: 128)"
    )
    parser.add_argument("--steps", type=int, default=50, help="timed env steps")
    parser.add_argument("--resets", type=int, default=3, help="timed resets")
    parser.add_argument(
        "--fast-render", action="store_true", help="no shadows / reflections / multisampling"
    )
    parser.add_argument(
        "--num-eval-tasks",
        "--eval-tasks",
        dest="eval_tasks",
        type=int,
        default=90,
        help="number of tasks of the extrapolated full evaluation (--eval-tasks: the old spelling)",
    )
    parser.add_argument(
        "--eval-episodes", type=int, default=20, help="episodes per task of that evaluation"
    )
    parser.add_argument(
        "--mean-steps", type=float, default=300.0, help="assumed mean episode length (steps)"
    )
    parser.add_argument(
        "--policy-ms", type=float, default=45.0, help="assumed policy time per step (ms)"
    )
    parser.add_argument(
        "--results",
        "--output",
        dest="output",
        default="results/libero_env_cpu.json",
        help="results JSON, a .md beside (--output: the old spelling)",
    )
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: all)"
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from disc_modules.experiments.envs.libero import make_libero_env

    t0 = time.perf_counter()
    env = make_libero_env(
        args.suite, args.task, args.image_size, fast_render=args.fast_render, max_steps=10_000
    )
    build_s = time.perf_counter() - t0
    print(f"[libero_env] env built in {build_s:.1f} s; timing resets and steps", flush=True)
    resets, steps = [], []
    try:
        for _ in range(args.resets):
            t0 = time.perf_counter()
            td = env.reset()
            resets.append(time.perf_counter() - t0)
        print(
            f"[libero_env] {args.resets} resets, median {statistics.median(resets):.2f} s",
            flush=True,
        )
        zero = torch.zeros(env.action_spec.shape)
        for _ in range(args.steps):
            td["action"] = zero
            t0 = time.perf_counter()
            td = env.step(td)["next"]
            steps.append(time.perf_counter() - t0)
    finally:
        env.close()
    reset_s, step_s = statistics.median(resets), statistics.median(steps)
    quart = statistics.quantiles(steps, n=4) if len(steps) > 1 else [step_s] * 3
    episodes = args.eval_tasks * args.eval_episodes
    sim_h = episodes * (reset_s + args.mean_steps * step_s) / 3600
    policy_h = episodes * args.mean_steps * args.policy_ms / 1e3 / 3600
    record = {
        **provenance(),
        "suite": args.suite,
        "task": args.task,
        "image_size": args.image_size,
        "fast_render": args.fast_render,
        "build_s": build_s,
        "reset_median_s": reset_s,
        "step_median_ms": 1e3 * step_s,
        "step_iqr_ms": 1e3 * (quart[2] - quart[0]),
        "estimate": {
            "episodes": episodes,
            "mean_steps_assumed": args.mean_steps,
            "policy_ms_assumed": args.policy_ms,
            "simulation_hours": sim_h,
            "policy_hours": policy_h,
            "total_hours_one_process": sim_h + policy_h,
        },
        "seed": None,
    }
    out = Path(args.output)
    e = record["estimate"]
    md = "\n".join(
        [
            f"# LIBERO simulator cost ({args.suite} task {args.task}, {args.image_size} px, "
            f"fast_render={args.fast_render})",
            "",
            "| measurement | value |",
            "|---|---|",
            f"| env build | {build_s:.1f} s |",
            f"| reset (init state + 10 settle steps), median of {args.resets} | {reset_s:.2f} s |",
            f"| step, both cameras rendered, median of {args.steps} | {1e3 * step_s:.0f} ms |",
            "",
            f"Estimated full evaluation, {args.eval_tasks} tasks x {args.eval_episodes} episodes, "
            f"{args.mean_steps:.0f} steps per episode assumed, {args.policy_ms:.0f} ms policy per "
            f"step assumed: simulation {e['simulation_hours']:.1f} h + policy "
            f"{e['policy_hours']:.1f} h = **{e['total_hours_one_process']:.1f} h in one process**; "
            f"divide the simulation part by the number of `--eval-workers` processes a machine "
            f"can run at once.",
            "",
            provenance_line(record),
            "",
        ]
    )
    write_json_and_markdown(out, record, md)
    print(md)
    return record


if __name__ == "__main__":
    main()
