"""Training throughput: samples/s and peak memory of one BC step, by generation scheme.

    python benchmarks/throughput.py [--device cpu|cuda] [--preset cpu|paper] [--obs state|libero]

Same batch size (256) over 45 tasks, synthetic observations, one optimiser step
per measurement (forward, backward, AdamW):

* ``disc/per_sample``  - one weight generation per sample (the authors' scheme);
* ``disc/unique``      - uniform batch, one generation per distinct instruction;
* ``disc/grouped``     - K tasks x M samples, one generation per task, grouped apply;
* ``film``, ``octo``, ``dp`` - entangled baselines sized to DISC's trainable count.

Memory: ``torch.cuda.max_memory_allocated`` on CUDA; on CPU the process's
peak-RSS growth, which only the first configuration can show (the peak never
falls), so every row also reports the bytes autograd saves for backward in one
step (activation memory, measured with ``saved_tensors_hooks`` on any device).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from disc_modules.envs.metaworld import metaworld_tasks, task_instruction  # noqa: E402
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, INSTRUCTION_KEY, STATE_KEY  # noqa: E402
from disc_modules.language import FrozenTextEncoder  # noqa: E402
from disc_modules.policies import build_policy, count_trainable, match_width  # noqa: E402
from disc_modules.presets import libero_obs_config, metaworld_obs_config  # noqa: E402
from disc_modules.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.train.trainer import BCTrainer, TrainConfig  # noqa: E402

TASKS = [task_instruction(t) for t in metaworld_tasks("ml45_train")]


def batch(args, grouped: bool, obs_cfg, action_dim: int) -> TensorDict:
    n = args.batch_size
    if grouped:
        k = args.tasks_per_batch
        chosen = torch.randperm(len(TASKS))[:k]
        ids = chosen.repeat_interleave(n // k)
    else:
        ids = torch.randint(0, len(TASKS), (n,))
    data = {
        INSTRUCTION_KEY: [TASKS[i] for i in ids.tolist()],
        STATE_KEY: torch.randn(n, obs_cfg.state_dim),
        ACTION_CHUNK_KEY: torch.rand(n, 8, action_dim) * 2 - 1,
        ACTION_IS_PAD_KEY: torch.zeros(n, 8, dtype=torch.bool),
    }
    for key in obs_cfg.image_keys:
        data[key] = torch.randint(
            0, 255, (n, args.image_size, args.image_size, 3), dtype=torch.uint8
        )
    return TensorDict(data, batch_size=[n])


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(policy, args, grouped: bool, obs_cfg, action_dim: int, steps: int, tmp: Path) -> dict:
    device = torch.device(args.device)
    cfg = TrainConfig(
        steps=steps, batch_size=args.batch_size, device=str(device), logger="none", progress=False
    )
    trainer = BCTrainer(policy, buffer=None, instructions=TASKS, config=cfg, out_dir=tmp)
    policy.train()
    batches = [batch(args, grouped, obs_cfg, action_dim).to(device) for _ in range(2)]
    trainer.train_step(batches[0])  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    rss0 = peak_rss_mb()
    times = []
    for i in range(steps):
        t0 = time.perf_counter()
        trainer.train_step(batches[i % 2])
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    peak = (
        torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else peak_rss_mb() - rss0
    )
    saved = [0]

    def pack(t: torch.Tensor) -> torch.Tensor:  # bytes autograd keeps for backward, any device
        saved[0] += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        trainer.train_step(batches[0])
    return {
        "samples_per_s": args.batch_size / step_s,
        "step_ms": 1e3 * step_s,
        "steps": steps,
        "peak_memory_mb": peak,
        "saved_for_backward_mb": saved[0] / 2**20,
        "trainable_params": count_trainable(policy),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--preset", default="cpu", choices=["paper", "cpu"])
    parser.add_argument("--obs", default="state", choices=["state", "libero"])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--tasks-per-batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=5, help="measured steps per configuration")
    parser.add_argument(
        "--per-sample-steps", type=int, default=2, help="measured steps of the slow per-sample mode"
    )
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--tiny", action="store_true", help="tiny models, batch 32 (tests)")
    parser.add_argument("--output", default=None)
    args = parser.parse_args(argv)
    if args.tiny:
        (
            args.batch_size,
            args.tasks_per_batch,
            args.steps,
            args.per_sample_steps,
            args.image_size,
        ) = 32, 4, 1, 1, 32
    torch.manual_seed(0)
    text = FrozenTextEncoder.from_config()
    text.encode(TASKS)
    obs_cfg, action_dim = (
        (metaworld_obs_config(), 4) if args.obs == "state" else (libero_obs_config(), 7)
    )

    def build(name, width=None):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            width = width if width is not None else (16 if args.tiny and name == "disc" else None)
            return build_policy(name, text, obs_cfg, action_dim, 8, args.preset, width).to(
                args.device
            )

    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / "disc_throughput"
    rows: dict = {}
    for mode in ("per_sample", "unique", "grouped"):
        policy = build("disc")
        policy.per_sample_generation = mode == "per_sample"
        steps = args.per_sample_steps if mode == "per_sample" else args.steps
        rows[f"disc/{mode}"] = measure(
            policy, args, mode == "grouped", obs_cfg, action_dim, steps, tmp
        )
    budget = rows["disc/grouped"]["trainable_params"]
    for name in ("film", "octo", "dp"):
        width = (
            {"film": 32, "octo": 32, "dp": 8}[name]
            if args.tiny
            else match_width(name, budget, build, step=8)
        )
        rows[name] = {
            **measure(build(name, width), args, False, obs_cfg, action_dim, args.steps, tmp),
            "width": width,
        }
    speedup = rows["disc/grouped"]["samples_per_s"] / rows["disc/per_sample"]["samples_per_s"]
    record = {
        **provenance(),
        "device": args.device,
        "preset": args.preset,
        "obs": args.obs,
        "batch_size": args.batch_size,
        "tasks_per_batch": args.tasks_per_batch,
        "num_tasks": len(TASKS),
        "seed": 0,
        "rows": rows,
        "grouped_over_per_sample": speedup,
    }
    out = Path(
        args.output or f"results/throughput_{torch.device(args.device).type}_{args.obs}.json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1))
    lines = [
        f"# Training throughput ({args.device}, preset {args.preset}, obs {args.obs}, batch {args.batch_size})",
        "",
        "| configuration | samples/s | step ms | peak memory MB | saved for backward MB | trainable params |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['samples_per_s']:.0f} | {r['step_ms']:.0f} | {r['peak_memory_mb']:.0f} | "
            f"{r['saved_for_backward_mb']:.0f} | "
            f"{r['trainable_params']:,} |"
        )
    lines += [
        "",
        f"Task-grouped / per-sample generation: {speedup:.1f}x samples/s.",
        "",
        provenance_line(record),
        "",
    ]
    out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))
    return record


if __name__ == "__main__":
    main()
