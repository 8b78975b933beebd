"""What stepping several configurations of each task together saves an evaluation.

    python benchmarks/eval_batch.py [--policy dp] [--episodes 10] [--max-steps 100]
        [--envs-per-task 1 10] [--repeats 2]

One process, the shared-scene tasks (9, one scene), ``--episodes`` held-out
configurations per task, every episode to ``--max-steps`` or its first success.
Each ``--envs-per-task`` value E is one evaluation through
:func:`disc_modules.experiments.evaluate.evaluate_tasks` (E envs per task, copy j on
configurations j, j + E, ...: bc_metaworld.py's ``--eval-envs-per-task``); the values
are interleaved ``--repeats`` times and the medians compared with E = 1.

The policy is built at its matched size (``python -m disc_modules.policies``) and left
untrained unless ``--checkpoint`` names a policy file: the per-step cost of a policy
does not depend on its weights, and an untrained policy runs every episode to the step
limit, as Diffusion Policy's 0% shared-scene runs do. For a deterministic policy
(anything but ``dp``) every E must give the same outcomes; the benchmark stops with an
error if not.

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
from disc_modules.baselines.diffusion import DiffusionPolicy  # noqa: E402
from disc_modules.experiments.envs.metaworld import MetaWorldConfig, metaworld_tasks  # noqa: E402
from disc_modules.experiments.envs.torchrl_metaworld import evaluation_env_fns  # noqa: E402
from disc_modules.experiments.evaluate import (  # noqa: E402
    EvalConfig,
    evaluate_tasks,
    keep_thread_count,
)
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402
from disc_modules.policies import POLICIES  # noqa: E402


def build(policy: str, checkpoint: str | None, dp_steps: int):
    """The policy evaluated: a policy file, or ``policy`` untrained at its matched width."""
    from disc_modules.language import FrozenTextEncoder, TextEncoderConfig

    text = FrozenTextEncoder.from_config(TextEncoderConfig())
    if checkpoint:
        from disc_modules.experiments.migrate import load_any_policy

        model = load_any_policy(checkpoint, text)
    else:
        from disc_modules.experiments.envs.shared_scene import STATE_DIM
        from disc_modules.policies import build_policy, matched_sizes
        from disc_modules.presets import metaworld_obs_config

        width = matched_sizes("cpu", "shared_scene_state")[policy][0]
        torch.manual_seed(0)
        model = build_policy(
            policy, text, metaworld_obs_config(state_dim=STATE_DIM), 4, 8, "cpu", width
        )
    if hasattr(model, "config") and hasattr(model.config, "inference_steps"):
        model.config.inference_steps = dp_steps  # Diffusion Policy: the runners' 10
    return model.eval()


@keep_thread_count()
def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--policy", default="dp", choices=POLICIES, help="policy family (default: dp)"
    )
    parser.add_argument("--episodes", type=int, default=10, help="configurations per task")
    parser.add_argument("--max-steps", type=int, default=100, help="episode step limit")
    parser.add_argument(
        "--envs-per-task", type=int, nargs="+", default=[1, 10], help="E values (1 first)"
    )
    parser.add_argument("--dp-inference-steps", type=int, default=10, help="DDIM steps (dp)")
    parser.add_argument("--tasks", nargs="+", default=None, help="default: the 9 shared-scene")
    add_run_options(
        parser,
        results="results/eval_batch_cpu.json",
        repeats=2,
        checkpoint=None,
        checkpoint_help="a policy file instead of --policy's (optional)",
    )
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.max_steps < 1:
        parser.error("--episodes and --max-steps must be >= 1")
    if args.envs_per_task[0] != 1 or not all(1 <= e <= args.episodes for e in args.envs_per_task):
        parser.error(f"--envs-per-task: 1 first, each in [1, --episodes = {args.episodes}]")
    apply_run_options(parser, args)
    tasks = args.tasks or metaworld_tasks("shared_scene")
    started = provenance()
    policy = build(args.policy, args.checkpoint, args.dp_inference_steps)
    seconds = {e: [] for e in args.envs_per_task}
    outcomes = {e: None for e in args.envs_per_task}
    for _ in range(args.repeats):
        for e in args.envs_per_task:
            config = EvalConfig(
                episodes_per_task=args.episodes, max_steps=args.max_steps, envs_per_task=e
            )
            t0 = time.perf_counter()
            out = evaluate_tasks(
                policy,
                evaluation_env_fns(
                    tasks, args.episodes, MetaWorldConfig(max_steps=args.max_steps),
                    envs_per_task=e,
                ),
                tasks,
                config,
                progress=False,
            )  # fmt: skip
            seconds[e].append(time.perf_counter() - t0)
            outcomes[e] = {t: r["outcomes"] for t, r in out["per_task"].items()}
    stochastic = isinstance(policy, DiffusionPolicy)  # its initial noise is drawn per batch
    if not stochastic and any(o != outcomes[1] for o in outcomes.values()):
        raise SystemExit("error: a deterministic policy gave other outcomes at another E.")
    median = {e: statistics.median(s) for e, s in seconds.items()}
    record = {
        **started,
        "policy": args.policy,
        "checkpoint": args.checkpoint,
        "tasks": tasks,
        "episodes_per_task": args.episodes,
        "max_steps": args.max_steps,
        "dp_inference_steps": args.dp_inference_steps,
        "repeats": args.repeats,
        "threads": torch.get_num_threads(),
        "seconds": {str(e): s for e, s in seconds.items()},
        "median_seconds": {str(e): m for e, m in median.items()},
        "speedup_over_one": {str(e): median[1] / m for e, m in median.items()},
        "successes": {str(e): sum(map(sum, o.values())) for e, o in outcomes.items()},
        "outcomes_equal": all(o == outcomes[1] for o in outcomes.values()),
    }
    rows = [
        f"| {e} | {median[e]:.1f} | {median[1] / median[e]:.2f}x | {record['successes'][str(e)]} |"
        for e in args.envs_per_task
    ]
    name = args.checkpoint or f"{args.policy} (untrained, matched width)"
    md = "\n".join(
        [
            f"# Envs per task in one evaluation ({name}, {len(tasks)} tasks x "
            f"{args.episodes} configurations, {args.max_steps}-step limit)",
            "",
            provenance_line(record),
            "",
            f"Medians of {args.repeats} interleaved evaluations; {record['threads']} torch "
            "thread(s)"
            + (f"; {args.dp_inference_steps} DDIM steps" if args.policy == "dp" else "")
            + ". E envs per task, copy j on configurations j, j + E, ... (the same episodes "
            "for every E); outcomes "
            + ("equal for every E." if record["outcomes_equal"] else "differ (other noise).")
            + "",
            "",
            "| envs per task (E) | seconds | speed-up over E = 1 | successes |",
            "|---|---|---|---|",
            *rows,
            "",
        ]
    )
    write_json_and_markdown(args.results, record, md)
    print(md)
    return record


if __name__ == "__main__":
    main()
