"""How well trained policies fit their own demos: action-chunk error on demo states.

    python benchmarks/demo_fit.py --data-dir data/shared_scene/state_d100 \
        --checkpoints disc=runs/compare_shared_scene/disc/policy.safetensors \
                      dp=runs/compare_shared_scene/dp/policy.safetensors

Closed-loop success mixes two failures: a policy that never learned the demos
and one that learned them but drifts off them. This separates the first: it
draws ``--samples`` transitions of the demo store (seeded, the same for every
checkpoint), runs each policy in eval mode on them with the task's instruction,
and reports the mean squared error of the predicted chunk against the demo's
(valid steps only), of the first action alone, and the demo actions' variance
(the error of predicting the mean action). For Diffusion Policy the error is
also given at each of ``--dp-inference-steps`` DDIM step counts, which tells
an undertrained denoiser (error flat in the step count) from a sampler that
needs more steps. Writes JSON + Markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402
from disc_modules.guards import check_results_path  # noqa: E402


def chunk_errors(policy, batch, instructions: list[str]) -> dict:
    """MSE of ``policy``'s chunk and first action against ``batch``'s demo chunk."""
    from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, INSTRUCTION_KEY

    td = batch.exclude(ACTION_CHUNK_KEY).clone()
    td[INSTRUCTION_KEY] = instructions
    with torch.no_grad():
        pred = policy(td).get(ACTION_CHUNK_KEY)  # (N, H, A)
    target = batch.get(ACTION_CHUNK_KEY)
    valid = ~batch.get(ACTION_IS_PAD_KEY)
    return {
        "chunk_mse": float(((pred - target) ** 2).mean(-1)[valid].mean()),
        "first_action_mse": float(((pred[:, 0] - target[:, 0]) ** 2).mean()),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data-dir", required=True, help="the demo store the policies trained on")
    parser.add_argument(
        "--checkpoints", nargs="+", required=True, help="NAME=policy.safetensors, one per policy"
    )
    parser.add_argument("--samples", type=int, default=512, help="demo transitions drawn")
    parser.add_argument("--horizon", type=int, default=8, help="action chunk length H")
    parser.add_argument(
        "--dp-inference-steps",
        type=int,
        nargs="+",
        default=[10, 100],
        help="DDIM step counts tried for Diffusion Policy checkpoints",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the drawn transitions")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument(
        "--results", default="results/demo_fit.json", help="results JSON (a .md is written beside)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing results file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    checkpoints = dict(item.split("=", 1) for item in args.checkpoints if "=" in item)
    if len(checkpoints) != len(args.checkpoints):
        raise SystemExit(
            "error: --checkpoints takes NAME=PATH items, e.g. disc=runs/x/policy.safetensors"
        )
    missing = [p for p in checkpoints.values() if not Path(p).exists()]
    if missing:
        raise SystemExit(f"error: no policy file at {missing}")
    results = check_results_path(args.results, args.overwrite)
    started = provenance()

    from disc_modules.baselines.diffusion import DiffusionPolicy
    from disc_modules.experiments.data.chunks import add_action_chunks
    from disc_modules.experiments.data.metaworld_demos import load_demos
    from disc_modules.experiments.migrate import load_any_policy
    from disc_modules.keys import ACTION_CHUNK_KEY, TASK_ID_KEY
    from disc_modules.language import FrozenTextEncoder, TextEncoderConfig

    text = FrozenTextEncoder.from_config(TextEncoderConfig())
    demos = load_demos(args.data_dir)
    data = add_action_chunks(demos.data, args.horizon)
    g = torch.Generator().manual_seed(args.seed)
    batch = data[torch.randperm(data.shape[0], generator=g)[: args.samples]]
    instructions = [demos.instructions[i] for i in batch.get(TASK_ID_KEY).tolist()]
    first = batch.get(ACTION_CHUNK_KEY)[:, 0]
    rows = {}
    for name, path in checkpoints.items():
        policy = load_any_policy(path, text).eval()
        torch.manual_seed(args.seed)  # Diffusion Policy's initial noise
        row = {"checkpoint": path, **chunk_errors(policy, batch, instructions)}
        if isinstance(policy, DiffusionPolicy):
            row["by_ddim_steps"] = {}
            for steps in args.dp_inference_steps:
                policy.config.inference_steps = steps
                torch.manual_seed(args.seed)
                row["by_ddim_steps"][steps] = chunk_errors(policy, batch, instructions)
        rows[name] = row
        print(f"[demo_fit] {name}: {json.dumps(row)}")
    record = {
        **started,
        "args": vars(args),
        "demo_action_variance": float(first.var(0).mean()),
        "policies": rows,
    }
    write_json_and_markdown(results, record, markdown(record))
    print(markdown(record))
    return record


def markdown(record: dict) -> str:
    a = record["args"]
    lines = [
        "# How well each policy fits its demos (action-chunk error on demo states)",
        "",
        f"{a['samples']} transitions of `{a['data_dir']}` (seed {a['seed']}), each policy in eval "
        "mode with its task's instruction; mean squared error over valid chunk steps and "
        f"action dimensions. Variance of the demos' first actions (the error of always "
        f"predicting the mean): {record['demo_action_variance']:.3f}.",
        "",
        "| policy | chunk MSE | first-action MSE | checkpoint |",
        "|---|---|---|---|",
    ]
    for name, row in record["policies"].items():
        lines.append(
            f"| {name} | {row['chunk_mse']:.4f} | {row['first_action_mse']:.4f} | `{row['checkpoint']}` |"
        )
        for steps, sub in row.get("by_ddim_steps", {}).items():
            lines.append(
                f"| {name}, {steps} DDIM steps | {sub['chunk_mse']:.4f} | "
                f"{sub['first_action_mse']:.4f} | |"
            )
    lines += ["", provenance_line(record), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
