"""Inference latency: "generate once, act many" against entangled baselines.

    python benchmarks/latency.py [--device cpu|cuda] [--preset paper|cpu] [--results PATH]

Measures, in inference mode, after warm-up, median and interquartile range over
``--runs`` repetitions:

(a) DISC weight generation for one instruction and for a batch of 90;
(b) the generated target policy's step at batch 1;
(c) the full control step at batch 1 (encode two 128 px cameras + proprio, then
    the action) for DISC (parameters cached), the Octo-style transformer and
    Diffusion Policy (``--dp-inference-steps`` DDIM steps, paper: 100), the baselines
    sized to DISC's trainable parameter count;
(d) that step split: the shared observation encoding alone, and each policy's
    action head on precomputed features (what the method changes).

Text encoding is cached per instruction in every policy and excluded from (a)
(reported separately). ``--compile`` wraps the control step in ``torch.compile``.
"""

from __future__ import annotations

import argparse
import os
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

from disc_modules.experiments.envs.metaworld import metaworld_tasks, task_instruction  # noqa: E402
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402
from disc_modules.keys import INSTRUCTION_KEY, STATE_KEY  # noqa: E402
from disc_modules.language import FrozenTextEncoder  # noqa: E402
from disc_modules.policies import build_policy, count_trainable, match_width  # noqa: E402
from disc_modules.presets import libero_obs_config  # noqa: E402

INSTRUCTIONS = [task_instruction(t) for t in metaworld_tasks("all")]


def timeit(fn, runs: int, warmup: int, device: torch.device) -> dict:
    """Median and IQR of ``fn()`` in milliseconds."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(1e3 * (time.perf_counter() - t0))
    q = statistics.quantiles(times, n=4) if len(times) > 1 else [times[0]] * 3
    return {"median_ms": statistics.median(times), "iqr_ms": q[2] - q[0], "runs": runs}


def observation(instruction: str, device: torch.device, image_size: int) -> TensorDict:
    cfg = libero_obs_config()
    return TensorDict(
        {
            INSTRUCTION_KEY: [instruction],
            cfg.image_keys[0]: torch.randint(
                0, 255, (1, image_size, image_size, 3), dtype=torch.uint8
            ),
            cfg.image_keys[1]: torch.randint(
                0, 255, (1, image_size, image_size, 3), dtype=torch.uint8
            ),
            STATE_KEY: torch.randn(1, 8),
        },
        batch_size=[1],
    ).to(device)


def _report(name: str, row: dict) -> None:
    """A line per measured row, as it lands (a long CPU run shows where it is)."""
    print(f"[latency] {name}: median {row['median_ms']:.3f} ms", flush=True)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--device",
        default="cuda" if torch.cuda.is_available() else "cpu",
        help="where to time (default: cuda if available)",
    )
    parser.add_argument(
        "--preset", default="paper", choices=["paper", "cpu"], help="DISC preset (default: paper)"
    )
    parser.add_argument("--runs", type=int, default=50, help="timed runs per row (default: 50)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed runs first (default: 5)")
    parser.add_argument(
        "--dp-inference-steps",
        "--dp-steps",
        dest="dp_steps",
        type=int,
        default=100,
        help="Diffusion Policy DDIM steps (paper: 100; --dp-steps: the old spelling)",
    )
    parser.add_argument("--dp-runs", type=int, default=None, help="runs for DP (default: --runs)")
    parser.add_argument(
        "--image-size", type=int, default=128, help="camera image side (default: 128)"
    )
    parser.add_argument("--compile", action="store_true", help="torch.compile the control steps")
    parser.add_argument(
        "--generation-only",
        action="store_true",
        help="only DISC weight generation for 90 instructions (10 with --tiny): one at a time, "
        "in chunks (the default) and in one batch",
    )
    parser.add_argument("--tiny", action="store_true", help="tiny models and 3 runs (tests)")
    parser.add_argument(
        "--results",
        "--output",
        dest="output",
        default=None,
        help="results JSON, a .md beside (default: results/latency_<device>.json; --output: "
        "the old spelling)",
    )
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: all)"
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.tiny:
        args.runs, args.warmup, args.dp_steps, args.image_size = 3, 1, 2, 32
    text = FrozenTextEncoder.from_config()
    text.encode(INSTRUCTIONS)  # fill the per-instruction cache; (a) times generation only
    obs_cfg = libero_obs_config()

    def build(name: str, width: int | None = None):
        with warnings.catch_warnings():
            warnings.simplefilter(
                "ignore"
            )  # random-init ResNets: latency does not depend on the weights
            width = width if width is not None else (16 if args.tiny and name == "disc" else None)
            return build_policy(name, text, obs_cfg, 7, 8, args.preset, width).to(device).eval()

    disc = build("disc")
    if args.generation_only:
        return generation_only(args, disc, device)
    budget = count_trainable(disc)
    widths = {}
    if args.tiny:
        widths = {"octo": 32, "dp": 8}
    else:
        for name, step in (("octo", 8), ("dp", 8)):
            widths[name] = match_width(name, budget, lambda n, w: build(n, w).cpu(), step=step)
    octo, dp = build("octo", widths["octo"]), build("dp", widths["dp"])
    dp.config.inference_steps = args.dp_steps
    results: dict = {
        "sizes": {"disc": budget, "octo": count_trainable(octo), "dp": count_trainable(dp)},
        "widths": widths,
        "octo_attention": octo.config.attention,  # the rules Octo-style runs under
    }

    print(f"[latency] sizes {results['sizes']}", flush=True)
    with torch.inference_mode():
        one, many = INSTRUCTIONS[:1], (INSTRUCTIONS * 2)[:90]
        results["text_encoding_1_ms"] = timeit(
            lambda: FrozenTextEncoder.encode(_uncached(text), one),
            max(3, args.runs // 10),
            1,
            device,
        )
        _report("text_encoding_1_ms", results["text_encoding_1_ms"])
        results["generation_1"] = timeit(lambda: disc.generate(one), args.runs, args.warmup, device)
        _report("generation_1", results["generation_1"])
        results["generation_90"] = timeit(
            lambda: disc.generate(many), max(3, args.runs // 5), args.warmup, device
        )
        _report("generation_90", results["generation_90"])
        params = disc.generate(one)
        feats = disc.obs_encoder(observation(one[0], device, args.image_size))
        results["target_step_b1"] = timeit(
            lambda: disc.spec.apply(params, feats), args.runs, args.warmup, device
        )
        _report("target_step_b1", results["target_step_b1"])
        results["obs_encoding_b1"] = timeit(
            lambda: disc.obs_encoder(observation(one[0], device, args.image_size)),
            args.runs,
            args.warmup,
            device,
        )
        _report("obs_encoding_b1", results["obs_encoding_b1"])
        results["head_disc"] = results["target_step_b1"]
        tokens, mask = (t.to(device) for t in text.encode(one))
        for name, policy in (("octo", octo), ("dp", dp)):
            f = policy.obs_encoder(observation(one[0], device, args.image_size))
            results[f"head_{name}"] = timeit(
                lambda p=policy, f=f: p.predict(tokens, mask, f),
                args.dp_runs or args.runs if name == "dp" else args.runs,
                args.warmup,
                device,
            )
            _report(f"head_{name}", results[f"head_{name}"])
        for name, policy in (("disc", disc), ("octo", octo), ("dp", dp)):
            td = observation(one[0], device, args.image_size)
            step = torch.compile(policy) if args.compile else policy
            runs = args.dp_runs or args.runs if name == "dp" else args.runs
            results[f"control_step_{name}"] = timeit(
                lambda s=step, t=td: s(t.clone()), runs, args.warmup, device
            )
            _report(f"control_step_{name}", results[f"control_step_{name}"])
    c = results
    results["ratios"] = {
        "disc_over_octo": c["control_step_disc"]["median_ms"] / c["control_step_octo"]["median_ms"],
        "disc_over_dp": c["control_step_disc"]["median_ms"] / c["control_step_dp"]["median_ms"],
        "head_disc_over_octo": c["head_disc"]["median_ms"] / c["head_octo"]["median_ms"],
        "head_disc_over_dp": c["head_disc"]["median_ms"] / c["head_dp"]["median_ms"],
    }
    record = {
        **provenance(),
        "device": str(device),
        "preset": args.preset,
        "image_size": args.image_size,
        "dp_inference_steps": args.dp_steps,
        "compile": args.compile,
        "seed": None,
        **results,
    }
    out = Path(args.output or f"results/latency_{device.type}.json")
    write_json_and_markdown(out, record, markdown(record))
    print(markdown(record))
    return record


def generation_only(args, disc, device: torch.device) -> dict:
    """Weight generation per instruction for 90 instructions (10 with ``--tiny``): one at a
    time, in chunks of ``disc.generation_chunk`` (the default) and in one batch.

    The three are timed in interleaved rounds (each round generates the instructions
    each way in turn), so load that drifts on a shared machine reaches all three alike
    and their ratio holds within one run. Median over ``max(3, --runs // 10)`` rounds.
    ``--tiny`` generates 10 instructions (one full chunk and a short one), not 90: the
    tests check the three ways and the record, not the 90-instruction figure.
    """
    count = 10 if args.tiny else 90
    many = (INSTRUCTIONS * 2)[:count]
    chunk = disc.generation_chunk
    ways = {
        "per_instruction_one_at_a_time": 1,
        "per_instruction_chunked": chunk,
        "per_instruction_one_batch": len(many),
    }

    def generate(size: int) -> None:
        disc.generation_chunk = size
        if size == 1:
            for instruction in many:
                disc.generate([instruction])
        else:
            disc.generate(many)

    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times: dict[str, list[float]] = {name: [] for name in ways}
    rounds = max(3, args.runs // 10)
    with torch.inference_mode():
        for size in ways.values():  # warm-up, untimed
            generate(size)
        for r in range(rounds):
            for name, size in ways.items():
                sync()
                t0 = time.perf_counter()
                generate(size)
                sync()
                times[name].append(1e3 * (time.perf_counter() - t0) / len(many))
            print(f"[latency] generation round {r + 1}/{rounds}", flush=True)
    disc.generation_chunk = chunk
    results = {}
    for name, values in times.items():
        q = statistics.quantiles(values, n=4)
        results[name] = {"median_ms": statistics.median(values), "iqr_ms": q[2] - q[0],
                         "runs": rounds, "unit": f"ms per instruction, {count} instructions"}  # fmt: skip
    alone = results["per_instruction_one_at_a_time"]["median_ms"]
    record = {
        **provenance(),
        "device": str(device),
        "preset": args.preset,
        "generation_chunk": chunk,
        "instructions": count,
        "seed": None,
        **results,
        "per_instruction_ms": {
            "one at a time": alone,
            f"in chunks of {chunk}": results["per_instruction_chunked"]["median_ms"],
            "in one batch": results["per_instruction_one_batch"]["median_ms"],
        },
        "chunked_over_alone": results["per_instruction_chunked"]["median_ms"] / alone,
        "one_batch_over_alone": results["per_instruction_one_batch"]["median_ms"] / alone,
    }
    out = Path(args.output or f"results/latency_{device.type}_generation.json")
    rows = [("one at a time", "per_instruction_one_at_a_time"),
            (f"in chunks of {chunk} (default)", "per_instruction_chunked"),
            ("in one batch", "per_instruction_one_batch")]  # fmt: skip
    lines = [
        f"# DISC weight generation for {count} instructions ({device}, preset {args.preset})",
        "",
        f"Interleaved rounds ({rounds}): each round generates the {count} instructions each way.",
        "",
        "| how | ms per instruction (median) | IQR | relative to one at a time |",
        "|---|---|---|---|",
        *(f"| {label} | {results[k]['median_ms']:.1f} | {results[k]['iqr_ms']:.1f} | "
          f"{results[k]['median_ms'] / alone:.2f} |" for label, k in rows),
        "",
        provenance_line(record),
        "",
    ]  # fmt: skip
    write_json_and_markdown(out, record, "\n".join(lines))
    print("\n".join(lines))
    return record


def _uncached(text: FrozenTextEncoder) -> FrozenTextEncoder:
    text._cache.clear()
    return text


def markdown(r: dict) -> str:
    def row(label, key):
        m = r[key]
        return f"| {label} | {m['median_ms']:.2f} | {m['iqr_ms']:.2f} | {m['runs']} |"

    lines = [
        f"# Inference latency ({r['device']}, preset {r['preset']}, {r['image_size']} px, compile={r['compile']})",
        "",
        "| measurement | median ms | IQR ms | runs |",
        "|---|---|---|---|",
        row("text encoding, 1 instruction (uncached)", "text_encoding_1_ms"),
        row("DISC weight generation, 1 instruction", "generation_1"),
        row("DISC weight generation, 90 instructions", "generation_90"),
        row("DISC target policy step, batch 1", "target_step_b1"),
        row("control step DISC (2 cameras + proprio -> action)", "control_step_disc"),
        row(
            f"control step Octo-style ({r['sizes']['octo']:,} params, "
            f"{r.get('octo_attention', 'full')} attention)",
            "control_step_octo",
        ),
        row(
            f"control step Diffusion Policy ({r['dp_inference_steps']} DDIM steps, {r['sizes']['dp']:,} params)",
            "control_step_dp",
        ),
        row("  of which: observation encoding (2 ResNet-18 + proprio, shared)", "obs_encoding_b1"),
        row("  action head on features: DISC target MLP", "head_disc"),
        row("  action head on features: Octo-style transformer", "head_octo"),
        row("  action head on features: Diffusion Policy", "head_dp"),
        "",
        f"Weight generation per instruction: {r['generation_1']['median_ms']:.1f} ms alone, "
        f"{r['generation_90']['median_ms'] / 90:.1f} ms in a batch of 90.",
        "",
        f"DISC trainable params: {r['sizes']['disc']:,}. Control-step ratios: DISC/Octo = "
        f"{r['ratios']['disc_over_octo']:.3f}, DISC/DP = {r['ratios']['disc_over_dp']:.4f}. "
        f"Action-head ratios: DISC/Octo = {r['ratios']['head_disc_over_octo']:.4f}, "
        f"DISC/DP = {r['ratios']['head_disc_over_dp']:.5f}.",
        "",
        provenance_line(r),
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
