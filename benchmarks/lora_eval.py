"""What a LoRA-adapted baseline's action step costs, with its adapted weights cached or not.

    python benchmarks/lora_eval.py --checkpoint runs/compare/dp_seed0/policy.safetensors
                                   [--batch 20] [--repeats 20]

A LoRA adapter is a parametrization: every read of an adapted weight computes
``W + (alpha / r) B A`` again. Diffusion Policy reads each U-Net weight once per
DDIM step, so an evaluation step of the few-shot recipe's DP + LoRA grid recomputes
every adapted weight ``--inference-steps`` times. ``evaluate_tasks`` rolls out under
``torch.nn.utils.parametrize.cached()``, which computes them once per call.

Three variants of one action step on a batch of ``--batch`` observations (the
recipe steps 20 held-out configurations together), timed interleaved:

- **trained**: the checkpoint as trained (no adapters);
- **lora**: with LoRA adapters at the recipe's budget (``--lora-budget``), uncached;
- **lora_cached**: the same adapted copy inside ``parametrize.cached()``.

The adapters' ``B`` are set off zero so that they change the actions; the cached and
uncached actions must be equal (same noise), or the benchmark stops with an error.
Writes JSON + Markdown (command, commit, machine). Ratios, not milliseconds, carry
over: the machine is shared.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torch.nn.utils import parametrize

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._cli import add_run_options, apply_run_options  # noqa: E402
from disc_modules.baselines.lora import LoRAConfig  # noqa: E402
from disc_modules.experiments.envs.metaworld import task_instruction  # noqa: E402
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402
from disc_modules.keys import ACTION_CHUNK_KEY, INSTRUCTION_KEY, STATE_KEY  # noqa: E402

VARIANTS = ("trained", "lora", "lora_cached")


def observations(task: str, batch: int, state_dim: int) -> TensorDict:
    """``batch`` random states with ``task``'s instruction (timing does not need real ones)."""
    generator = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            STATE_KEY: torch.randn(batch, state_dim, generator=generator),  # (B, S)
            INSTRUCTION_KEY: [task_instruction(task)] * batch,
        },
        [batch],
    )


def act(policy, td: TensorDict, cached: bool) -> torch.Tensor:
    """One action step of ``policy`` on ``td`` (fixed noise); its chunk ``(B, H, A)``."""
    torch.manual_seed(0)  # Diffusion Policy draws its initial noise here
    with torch.inference_mode(), parametrize.cached() if cached else contextlib.nullcontext():
        return policy(td.clone())[ACTION_CHUNK_KEY]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--task", default="door-lock", help="instruction's task (default: door-lock)"
    )
    parser.add_argument("--batch", type=int, default=20, help="observations per step")
    parser.add_argument(
        "--inference-steps", type=int, default=10,
        help="DDIM steps of a Diffusion Policy checkpoint (the few-shot grid's 10)",
    )  # fmt: skip
    parser.add_argument(
        "--lora-budget", type=int, default=150_048,
        help="trainable LoRA values (DISC's cpu generated-target size, as the recipe)",
    )  # fmt: skip
    add_run_options(
        parser,
        results="results/lora_eval_cpu.json",
        repeats=20,
        checkpoint=None,
        checkpoint_help="an entangled baseline's policy file (required: policy files are not "
        "kept in git; train one with recipes/bc_metaworld.py --policy dp)",
    )
    args = parser.parse_args(argv)
    if args.checkpoint is None:
        parser.error(
            "--checkpoint is required: an entangled baseline's policy file, e.g. "
            "runs/bc_metaworld/policy.safetensors after recipes/bc_metaworld.py --policy dp"
        )
    if args.batch < 1 or args.inference_steps < 1 or args.lora_budget < 1:
        parser.error("--batch, --inference-steps and --lora-budget must be >= 1")
    apply_run_options(parser, args)
    from disc_modules.experiments.adapt_lora import check_lora_adaptable, lora_copy
    from disc_modules.experiments.migrate import load_any_policy

    started = provenance()
    trained = check_lora_adaptable(load_any_policy(args.checkpoint).eval())
    diffusion = hasattr(trained.config, "inference_steps")
    if diffusion:
        trained.config.inference_steps = args.inference_steps
    adapted = lora_copy(trained, LoRAConfig(budget=args.lora_budget))
    report = adapted.lora_report
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in adapted.named_parameters():
            if name.endswith("lora_b"):
                p.copy_(0.01 * torch.randn(p.shape, generator=generator))
    td = observations(args.task, args.batch, trained.obs_encoder.config.state_dim)
    runs = {"trained": (trained, False), "lora": (adapted, False), "lora_cached": (adapted, True)}
    chunks = {name: act(policy, td, cached) for name, (policy, cached) in runs.items()}  # warm-up
    if not torch.equal(chunks["lora"], chunks["lora_cached"]):
        raise SystemExit("error: cached LoRA weights gave other actions than uncached ones.")
    if torch.equal(chunks["lora"], chunks["trained"]):
        raise SystemExit("error: the adapters did not change the actions; nothing is measured.")
    ms = {name: [] for name in VARIANTS}
    for _ in range(args.repeats):
        for name, (policy, cached) in runs.items():
            t0 = time.perf_counter()
            act(policy, td, cached)
            ms[name].append(1000 * (time.perf_counter() - t0))
    median = {name: statistics.median(v) for name, v in ms.items()}
    record = {
        **started,
        "checkpoint": args.checkpoint,
        "policy": type(trained).__name__,
        "task": args.task,
        "batch": args.batch,
        "inference_steps": args.inference_steps if diffusion else None,
        "lora_rank": report.rank,
        "lora_trainable": report.trainable,
        "repeats": args.repeats,
        "threads": torch.get_num_threads(),
        "step_ms": ms,
        "median_ms": median,
        "uncached_over_cached": median["lora"] / median["lora_cached"],
        "cached_over_trained": median["lora_cached"] / median["trained"],
    }
    denoising = f", {args.inference_steps} DDIM steps" if diffusion else ""
    md = "\n".join(
        [
            f"# LoRA adapters at evaluation: one action step of {record['policy']}",
            "",
            provenance_line(record),
            "",
            f"Batch {args.batch}{denoising}, LoRA rank {report.rank} "
            f"({report.trainable:,} values); medians of {args.repeats}, "
            f"{torch.get_num_threads()} torch thread(s).",
            "",
            "| variant | ms per step | ratio to cached |",
            "|---|---|---|",
            *(
                f"| {name} | {median[name]:.1f} | {median[name] / median['lora_cached']:.2f}x |"
                for name in VARIANTS
            ),
            "",
            "Cached and uncached adapters gave the same actions.",
            "",
        ]
    )
    write_json_and_markdown(Path(args.results), record, md)
    print(md)
    return record


if __name__ == "__main__":
    main()
