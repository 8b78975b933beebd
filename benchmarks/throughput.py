"""Training throughput: step time, FLOPs, achieved fraction of the matmul rate, peak memory.

    python benchmarks/throughput.py [--device cpu|cuda] [--preset cpu|paper] [--obs state|libero]
    python benchmarks/throughput.py --baseline-rev f2496fa     # adds the same step on older code
    python benchmarks/throughput.py --device cuda --preset paper --obs libero   # bf16 autocast

Same batch size (256) over the 45 ML45 instructions, synthetic observations,
one optimiser step per measurement (forward, backward, AdamW):

* ``disc/per_sample``  - one weight generation per sample (the authors' scheme);
* ``disc/unique``      - uniform batch, one generation per distinct instruction;
* ``disc/grouped_k8``  - K = 8 tasks x 32 samples (the recipe's default), one generation per task;
* ``disc/grouped_k4``  - K = 4 tasks x 64 samples (half the generations per step);
* ``disc/grouped_k16`` - K = 16 tasks x 16 samples;
* ``film``, ``octo``, ``dp``, ``hyperzero``, ``hypogen`` - the baselines sized to DISC's
  trainable count (at the preset's T = 1), on
  the recipe's batches (K = 8 tasks x 32: Octo-style runs its language stream once
  per task);
* ``octo/full``        - Octo-style with ``attention="full"`` (every token attends to
  every token, so each sample runs the language tokens too: the variant before Octo's
  block rules);
* ``octo/padded``      - ``octo/full`` over the text encoder's full padded length (before
  unused padding columns were dropped: the same output, the cost before that);
* ``NAME+compile`` (with ``--compile``) - each training configuration again with the
  trainer's ``torch.compile`` of the policy's child modules (``TrainConfig.compile``);
* ``target/functional_call`` and ``target/baddbmm`` - the generated target alone
  (K = 8 x 32, fwd + bwd, and forward without gradients), the two executors of
  :mod:`disc_modules.target.apply`.

Every configuration runs in its own process, so the peak resident memory
(``VmHWM``) is that configuration's. FLOPs per step: matmul FLOPs from
``torch.profiler(with_flops=True)`` plus attention (``scaled_dot_product_attention``,
which the profiler does not count: ``4 B H Q S d_h`` forward, twice that
backward). The matmul rate (2048^3; 512^3 with ``--tiny``, recorded as ``matmul_n``)
is measured in the same process just before the configuration, and ``fraction`` =
achieved FLOP/s / that rate.

Precision (``--dtype``, recorded per row as ``autocast``): on CUDA, ``bf16`` (the
default) runs every step under ``torch.autocast("cuda", dtype=torch.bfloat16)``, the
trainer's own setting (``TrainConfig.amp``), and the matmul rate is then the bf16 one
(``matmul_dtype``); ``fp32`` turns autocast off. On a CPU the steps run in fp32
whatever ``--dtype`` says, as the trainer does (bf16 autocast on CPU was slower
here: docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

# A baseline revision's code is put first on the path by the parent (--baseline-rev).
ROOT = Path(os.environ.get("DISC_BENCH_ROOT", Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

# Only what every revision that --baseline-rev may name has: the child of an older
# checkout imports this file against that checkout's package.
from disc_modules.presets import PRESETS  # noqa: E402

#: the baselines, each at the width that matches DISC's trainable count at the preset
BASELINES = ("film", "octo", "dp", "hyperzero", "hypogen")

CONFIGS = (
    "disc/per_sample",
    "disc/unique",
    "disc/grouped_k4",
    "disc/grouped_k8",
    "disc/grouped_k16",
    "film",
    "octo",
    "octo/full",
    "octo/padded",
    "dp",
    "hyperzero",
    "hypogen",
    "target/functional_call",
    "target/baddbmm",
)


# ----------------------------------------------------------------------------- child
def matmul_gflops(
    device: torch.device, n: int = 2048, reps: int = 5, dtype: torch.dtype = torch.float32
) -> float:
    """``n x n`` matmul rate of this process at ``dtype``, GFLOP/s."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    a @ a
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ a
    if device.type == "cuda":
        torch.cuda.synchronize()
    return 2 * n**3 * reps / (time.perf_counter() - t0) / 1e9


def peak_rss_mb() -> float:
    """This process's peak resident memory, MB.

    ``VmHWM`` belongs to the process's own address space, which ``exec`` starts
    afresh; ``ru_maxrss`` (the fallback off Linux) is carried over from the parent
    across ``fork`` + ``exec`` and would report the parent's peak.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _sdpa_flops(event) -> float:
    """FLOPs of one attention op from its recorded input shapes.

    Forward inputs are ``(query, key, ...)``; backward ones ``(grad_out, query, key, ...)``,
    all ``(B, H, L, d_h)``.
    """
    backward = "backward" in event.name
    shapes = event.input_shapes[1:] if backward else event.input_shapes
    if len(shapes) < 2 or len(shapes[0]) != 4 or len(shapes[1]) != 4:
        return 0.0
    b, h, q, d = shapes[0]
    s = shapes[1][2]
    forward = 4.0 * b * h * q * s * d
    return 2 * forward if backward else forward


def step_flops(fn, top: int = 0) -> tuple[float, list[dict]]:
    """FLOPs of one call of ``fn`` (profiler matmul FLOPs + attention), and its ``top``
    ops by self time."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], with_flops=True, record_shapes=True) as prof:
        fn()
    ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:top]
    top_ops = [{"op": e.key, "self_ms": e.self_cpu_time_total / 1e3, "calls": e.count} for e in ops]
    events = prof.events()
    matmul = sum(e.flops or 0 for e in events)
    attention = sum(
        _sdpa_flops(e)
        for e in events
        if e.name.startswith("aten::_scaled_dot_product") and "attention" in e.name
    )
    return float(matmul + attention), top_ops


def _timed(fn, steps: int, device: torch.device) -> float:
    fn()  # warm-up
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _timed_pair(fn, other, steps: int, device: torch.device) -> tuple[float, float, float]:
    """``fn`` and ``other`` timed alternately (which goes first alternates too): their median
    seconds and the median of the per-pair ratios ``fn / other``."""
    fn(), other()  # warm-up
    times: tuple[list, list] = ([], [])
    for i in range(steps):
        for j in ((0, 1) if i % 2 else (1, 0)):
            t0 = time.perf_counter()
            (fn, other)[j]()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times[j].append(time.perf_counter() - t0)
    ratios = [a / b for a, b in zip(*times)]
    return statistics.median(times[0]), statistics.median(times[1]), statistics.median(ratios)


def step_ratios(rows: dict, reference: str) -> dict:
    """Each training row's step time over ``reference``'s: as measured, and with each
    step scaled by its process's matmul rate (``step_ms x matmul_gflops``: the work in
    units of that process's own speed), which cancels the load differences of a shared
    machine between processes. The studies derive "equal training minutes" from these."""
    ref = rows[reference]
    out = {}
    for name, r in rows.items():
        if name == reference or "step_ms" not in r or "matmul_gflops" not in r:
            continue
        out[name] = {
            "measured": r["step_ms"] / ref["step_ms"],
            "rate_scaled": r["step_ms"] * r["matmul_gflops"] / (ref["step_ms"] * ref["matmul_gflops"]),
        }
    return out


def disc_num_steps(args) -> int:
    """DISC's refinement steps in a row: ``--refinement-steps``' T for those rows, else the
    default of every entry point at the preset (0, WIN only, at the CPU presets; 1 at paper:
    :func:`disc_modules.presets.default_num_steps`)."""
    from disc_modules.presets import default_num_steps

    return args.num_steps if args.num_steps is not None else default_num_steps(args.preset)


def autocast_dtype(args, device: torch.device) -> torch.dtype:
    """The dtype the training steps run at: bf16 autocast on CUDA with ``--dtype bf16``
    (the trainer's ``TrainConfig.amp``), fp32 otherwise (the trainer autocasts on CUDA only)."""
    return torch.bfloat16 if args.dtype == "bf16" and device.type == "cuda" else torch.float32


def measure_one(name: str, args) -> dict:
    """One configuration in this process (the child side of the benchmark)."""
    from tensordict import TensorDict

    from disc_modules.experiments.envs.metaworld import metaworld_tasks, task_instruction
    from disc_modules.experiments.train.trainer import BCTrainer, TrainConfig
    from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, INSTRUCTION_KEY, STATE_KEY
    from disc_modules.language import FrozenTextEncoder, TextEncoderConfig
    from disc_modules.policies import build_policy, count_trainable
    from disc_modules.presets import libero_obs_config, metaworld_obs_config

    torch.manual_seed(0)
    device = torch.device(args.device)
    tasks = [task_instruction(t) for t in metaworld_tasks("ml45_train")]
    text = FrozenTextEncoder.from_config(TextEncoderConfig(pooling=args.text_pooling))
    text.encode(tasks)
    obs_cfg, action_dim = (
        (metaworld_obs_config(), 4) if args.obs == "state" else (libero_obs_config(), 7)
    )
    n = args.batch_size
    # --tiny: a 512 matmul (~1 ms), not 2048 (~2 s on one core in each of the ~11 processes)
    matmul_n = 512 if args.tiny else 2048
    dtype = autocast_dtype(args, device)
    rate = matmul_gflops(device, n=matmul_n, dtype=dtype)

    def batch(grouped_k: int | None) -> TensorDict:
        if grouped_k:
            ids = torch.randperm(len(tasks))[:grouped_k].repeat_interleave(n // grouped_k)
        else:
            ids = torch.randint(0, len(tasks), (n,))
        data = {
            INSTRUCTION_KEY: [tasks[i] for i in ids.tolist()],
            STATE_KEY: torch.randn(n, obs_cfg.state_dim),
            ACTION_CHUNK_KEY: torch.rand(n, 8, action_dim) * 2 - 1,
            ACTION_IS_PAD_KEY: torch.zeros(n, 8, dtype=torch.bool),
        }
        for key in obs_cfg.image_keys:
            data[key] = torch.randint(
                0, 255, (n, args.image_size, args.image_size, 3), dtype=torch.uint8
            )
        return TensorDict(data, batch_size=[n]).to(device)

    family = name.split("/")[0]
    width = args.widths.get(family)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if family == "disc":  # T: a --refinement-steps row's, else the entry points' default
            from disc_modules.policy_configs import policy_config, policy_from_config

            config = policy_config(
                "disc", action_dim=action_dim, obs=obs_cfg, preset=args.preset, width=width,
                num_steps=disc_num_steps(args), text=TextEncoderConfig(pooling=args.text_pooling),
            )  # fmt: skip
            policy = policy_from_config(config, text).to(device)
        else:
            policy = build_policy(
                "disc" if family == "target" else family,
                text,
                obs_cfg,
                action_dim,
                8,
                args.preset,
                width,
            ).to(device)
    row: dict = {
        "trainable_params": count_trainable(policy),
        "matmul_n": matmul_n,
        "autocast": str(dtype).removeprefix("torch."),
        "matmul_dtype": str(dtype).removeprefix("torch."),
    }
    if family == "disc":
        row["num_steps"] = disc_num_steps(args)
    if family == "target":
        return {**row, **_measure_target(name, policy, args, device, rate)}
    if family == "disc":
        policy.per_sample_generation = name == "disc/per_sample"
    if name in ("octo/full", "octo/padded"):
        policy.config.attention = "full"
    if name == "octo/padded":
        policy.config.drop_unused_tokens = False
    grouped_k = {"disc/grouped_k4": 4, "disc/grouped_k8": 8, "disc/grouped_k16": 16}.get(name)
    if family in BASELINES:
        grouped_k = 8  # the recipe's default batches (bc_metaworld --tasks-per-batch 8)
    if args.tiny and grouped_k:
        grouped_k = 4
    # amp only when off: a --baseline-rev checkout's TrainConfig gets no argument it may lack
    amp = {} if dtype == torch.bfloat16 or device.type != "cuda" else {"amp": False}
    cfg = TrainConfig(
        steps=1, batch_size=n, device=str(device), logger="none", progress=False, **amp
    )
    trainer = BCTrainer(policy, buffer=None, instructions=tasks, config=cfg, out_dir=args.scratch)
    policy.train()
    batches = [batch(grouped_k) for _ in range(2)]
    counter = iter(range(10**9))
    step = lambda: trainer.train_step(batches[next(counter) % 2])  # noqa: E731
    steps = args.per_sample_steps if name == "disc/per_sample" else args.steps
    compile_s = eager = None
    if args.compiled:  # FLOPs of the eager step (the same math), then the trainer's compile
        import copy

        from disc_modules.experiments.train.trainer import compile_policy

        flops, _ = step_flops(step)
        # an eager twin with the same weights, timed interleaved with the compiled step in
        # this process: the ratio then holds under a shared machine's changing load
        twin = copy.deepcopy(policy, memo={id(text): text})
        twin_trainer = BCTrainer(twin, None, instructions=tasks, config=cfg, out_dir=args.scratch)
        twin_counter = iter(range(10**9))
        eager = lambda: twin_trainer.train_step(batches[next(twin_counter) % 2])  # noqa: E731
        compile_policy(policy)
        t0 = time.perf_counter()
        for _ in range(3):  # the first calls compile (and may recompile once)
            step()
        compile_s = time.perf_counter() - t0
        step_s, eager_s, over_eager = _timed_pair(step, eager, steps, device)
        _, top_ops = step_flops(step, top=12 if args.profile else 0)
    else:
        step_s = _timed(step, steps, device)
        flops, top_ops = step_flops(step, top=12 if args.profile else 0)
    saved = [0]

    def pack(t: torch.Tensor) -> torch.Tensor:  # bytes autograd keeps for backward
        saved[0] += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        step()
    peak = torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else peak_rss_mb()
    return {
        **row,
        "samples_per_s": n / step_s,
        "step_ms": 1e3 * step_s,
        "steps": steps,
        "gflop_per_step": flops / 1e9,
        "matmul_gflops": rate,
        "fraction_of_matmul_rate": flops / step_s / 1e9 / rate,
        "peak_memory_mb": peak,
        "saved_for_backward_mb": saved[0] / 2**20,
        **({"width": width} if width is not None else {}),
        **({"tasks_per_batch": grouped_k} if grouped_k else {}),
        **(
            {"compiled": True, "compile_s": compile_s, "eager_step_ms": 1e3 * eager_s,
             "over_eager": over_eager}
            if args.compiled
            else {}
        ),  # fmt: skip
        **({"top_ops": top_ops} if top_ops else {}),
    }


def _measure_target(name: str, policy, args, device: torch.device, rate: float) -> dict:
    """The generated target alone: both executors, K = 8 x 32, train step and inference."""
    from disc_modules.target import apply_grouped

    spec = policy.spec
    k, m = 8, args.batch_size // 8
    params = spec.init_params(k).to(device).apply(lambda t: t.requires_grad_())
    obs = torch.randn(k, m, spec.in_features, device=device)
    fast = name == "target/baddbmm"

    autocast = autocast_dtype(args, device) == torch.bfloat16

    def train_step():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
            out = apply_grouped(spec, params, obs, fast=fast)
        out.float().pow(2).mean().backward()

    def inference():
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
            apply_grouped(spec, params, obs, fast=fast)

    step_s = _timed(train_step, max(args.steps, 20), device)
    infer_s = _timed(inference, max(args.steps, 20), device)
    flops, _ = step_flops(train_step)
    return {
        "samples_per_s": args.batch_size / step_s,
        "step_ms": 1e3 * step_s,
        "inference_ms": 1e3 * infer_s,
        "steps": max(args.steps, 20),
        "gflop_per_step": flops / 1e9,
        "matmul_gflops": rate,
        "fraction_of_matmul_rate": flops / step_s / 1e9 / rate,
        "peak_memory_mb": peak_rss_mb(),
        "saved_for_backward_mb": 0.0,
    }


# ---------------------------------------------------------------------------- parent
def run_child(name: str, args, argv: list[str], root: Path | None = None) -> dict:
    """Measure ``name`` in a fresh process (optionally on another checkout's code)."""
    env = dict(os.environ)
    if root is not None:
        env["DISC_BENCH_ROOT"] = str(root)
        env["PYTHONPATH"] = str(root)
    cmd = [sys.executable, str(Path(__file__).resolve()), *argv, "--one", name]
    cmd += ["--widths-json", json.dumps(args.widths)]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"{name} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def baseline_checkout(rev: str) -> Path:
    """A temporary worktree of ``rev`` (removed by the caller)."""
    path = Path(tempfile.mkdtemp(prefix="disc_bench_")) / "tree"
    subprocess.run(
        ["git", "worktree", "add", "--detach", str(path), rev],
        check=True,
        cwd=ROOT,
        capture_output=True,
    )
    return path


def matched_widths(args) -> dict:
    """Baseline widths matched to DISC's trainable count (fixed small ones in tiny mode)."""
    if args.tiny:
        return {"disc": 16, "film": 32, "octo": 32, "dp": 8, "hyperzero": 8, "hypogen": 16}
    from disc_modules.policies import matched_sizes

    sizes = matched_sizes(args.preset, "metaworld_state" if args.obs == "state" else "libero")
    return {name: width for name, (width, _) in sizes.items() if name in BASELINES}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda"
    )
    parser.add_argument(
        "--preset", default="cpu_g4", choices=sorted(PRESETS),
        help="DISC size preset (default: cpu_g4, the ML45 recipe's on a CPU); DISC rows run "
        "its default T (0 at the CPU presets, 1 at paper) unless --refinement-steps names one",
    )  # fmt: skip
    parser.add_argument(
        "--obs", default="state", choices=["state", "libero"], help="observation layout"
    )
    parser.add_argument("--batch-size", type=int, default=256, help="transitions per step")
    parser.add_argument("--steps", type=int, default=5, help="measured steps per configuration")
    parser.add_argument(
        "--per-sample-steps", type=int, default=2, help="measured steps of the slow per-sample mode"
    )
    parser.add_argument("--image-size", type=int, default=128, help="camera size for --obs libero")
    parser.add_argument(
        "--configs",
        nargs="*",
        default=[c for c in CONFIGS if c != "octo/padded"],
        help=f"subset of {list(CONFIGS)} (default: all but octo/padded)",
    )
    parser.add_argument(
        "--baseline-rev", default=None,
        help="also measure disc/grouped_k8 on this git revision's code (e.g. the previous release)",
    )  # fmt: skip
    parser.add_argument(
        "--baseline-preset", default=None,
        help="preset of the --baseline-rev row (default: --preset; e.g. cpu when --preset names "
        "a preset the older code does not have)",
    )  # fmt: skip
    parser.add_argument(
        "--compare-presets", nargs="*", default=[], choices=sorted(PRESETS), metavar="PRESET",
        help="also measure disc/grouped_k8 at these presets, as rows disc/grouped_k8[PRESET]",
    )  # fmt: skip
    parser.add_argument(
        "--refinement-steps", nargs="*", type=int, default=[], metavar="T",
        help="also measure disc/grouped_k8 with T refinement steps (0 = WIN only) at --preset "
        "and at each --compare-presets, as rows disc/grouped_k8[PRESET,T=T]",
    )  # fmt: skip
    parser.add_argument(
        "--profile", action="store_true", help="record each training row's top ops by self time"
    )
    parser.add_argument(
        "--dtype",
        default="bf16",
        choices=["bf16", "fp32"],
        help="training-step precision on CUDA: bf16 autocast (the trainer's default) or fp32; "
        "CPU steps run fp32 either way, as in the trainer",
    )
    parser.add_argument(
        "--text-pooling", default="tokens", choices=["tokens", "mean"],
        help="instruction features: the encoder's token features (the recipes' default) or "
        "one mean-pooled sentence vector (--text-pooling mean, as the robustness studies train)",
    )  # fmt: skip
    parser.add_argument(
        "--compile", action="store_true",
        help="also measure each training configuration with the trainer's torch.compile "
        "(TrainConfig.compile), as rows NAME+compile, timed alternately with an eager twin "
        "in the same process; their FLOPs are the eager step's and the compile time (first "
        "3 steps) is reported, not timed",
    )  # fmt: skip
    parser.add_argument("--tiny", action="store_true", help="tiny models, batch 32 (tests)")
    parser.add_argument(
        "--results",
        "--output",
        dest="output",
        default=None,
        help="results JSON, a .md is written beside (default: "
        "results/throughput_<device>_<obs>.json; --output: the old spelling)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads per configuration (default: all)",
    )
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--compiled", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--num-steps", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--widths-json", default=None, help=argparse.SUPPRESS)
    raw = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(raw)
    if args.threads:  # the per-configuration processes get the same flag
        torch.set_num_threads(args.threads)
    if args.tiny:
        args.batch_size, args.steps, args.per_sample_steps, args.image_size = 32, 1, 1, 32
    args.scratch = Path(tempfile.gettempdir()) / "disc_throughput"
    if args.one:  # child: one configuration, JSON on the last stdout line
        args.widths = json.loads(args.widths_json)
        print(json.dumps(measure_one(args.one, args)))
        return {}
    unknown = [c for c in args.configs if c not in CONFIGS]
    if unknown:
        raise SystemExit(f"Unknown configurations {unknown}; choose from {list(CONFIGS)}.")
    from disc_modules.experiments.provenance import provenance, provenance_line
    from disc_modules.experiments.report import write_json_and_markdown

    args.widths = matched_widths(args)
    child_argv = [
        "--device", args.device, "--preset", args.preset, "--obs", args.obs,
        "--batch-size", str(args.batch_size), "--steps", str(args.steps),
        "--per-sample-steps", str(args.per_sample_steps), "--image-size", str(args.image_size),
        "--dtype", args.dtype, "--text-pooling", args.text_pooling,
    ]  # fmt: skip
    if args.tiny:
        child_argv.append("--tiny")
    if args.threads:
        child_argv += ["--threads", str(args.threads)]
    if args.profile:
        child_argv.append("--profile")
    rows: dict = {}
    for name in args.configs:
        print(f"[throughput] {name}", flush=True)
        rows[name] = run_child(name, args, child_argv)
        if args.compile and not name.startswith("target/"):
            print(f"[throughput] {name}, compiled", flush=True)
            rows[f"{name}+compile"] = run_child(name, args, [*child_argv, "--compiled"])

    def with_preset(preset: str) -> list[str]:
        at = child_argv.index("--preset") + 1
        return [*child_argv[:at], preset, *child_argv[at + 1 :]]

    for preset in args.compare_presets:
        print(f"[throughput] disc/grouped_k8 at preset {preset}", flush=True)
        rows[f"disc/grouped_k8[{preset}]"] = {
            **run_child("disc/grouped_k8", args, with_preset(preset)),
            "preset": preset,
        }
    for preset in [args.preset, *args.compare_presets]:
        for steps in args.refinement_steps:
            print(f"[throughput] disc/grouped_k8 at preset {preset}, T = {steps}", flush=True)
            argv_t = [*with_preset(preset), "--num-steps", str(steps)]
            name = f"disc/grouped_k8[{preset},T={steps}]"
            rows[name] = {
                **run_child("disc/grouped_k8", args, argv_t),
                "preset": preset,
                "num_steps": steps,
            }
            if args.compile:
                print(f"[throughput] {name}, compiled", flush=True)
                rows[f"{name}+compile"] = {
                    **run_child("disc/grouped_k8", args, [*argv_t, "--compiled"]),
                    "preset": preset,
                    "num_steps": steps,
                }
    if args.baseline_rev:
        tree = baseline_checkout(args.baseline_rev)
        base_preset = args.baseline_preset or args.preset
        try:
            print(f"[throughput] disc/grouped_k8 at {args.baseline_rev}", flush=True)
            rows[f"disc/grouped_k8@{args.baseline_rev}"] = {
                **run_child("disc/grouped_k8", args, with_preset(base_preset), tree),
                "preset": base_preset,
            }
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True
            )
    record = {
        **provenance(),
        "device": args.device,
        "preset": args.preset,
        "obs": args.obs,
        "batch_size": args.batch_size,
        "dtype": args.dtype,
        "text_pooling": args.text_pooling,
        "compile": args.compile,
        "num_tasks": 45,
        "seed": 0,
        "rows": rows,
    }
    if "disc/grouped_k8" in rows and "disc/per_sample" in rows:
        record["grouped_over_per_sample"] = (
            rows["disc/grouped_k8"]["samples_per_s"] / rows["disc/per_sample"]["samples_per_s"]
        )
    out = Path(
        args.output or f"results/throughput_{torch.device(args.device).type}_{args.obs}.json"
    )
    lines = [
        f"# Training throughput ({args.device}, preset {args.preset}, obs {args.obs}, batch {args.batch_size}, "
        f"{'bf16 autocast' if args.dtype == 'bf16' and torch.device(args.device).type == 'cuda' else 'fp32'})",
        "",
        "| configuration | T | samples/s | step ms | GFLOP / step | matmul GFLOP/s | fraction | peak RSS MB | saved for backward MB | trainable params |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r.get('num_steps', '-')} | {r['samples_per_s']:.0f} | {r['step_ms']:.1f} | {r['gflop_per_step']:.2f} | "
            f"{r['matmul_gflops']:.0f} | {100 * r['fraction_of_matmul_rate']:.0f}% | {r['peak_memory_mb']:.0f} | "
            f"{r['saved_for_backward_mb']:.0f} | {r['trainable_params']:,} |"
        )
    notes = []
    if "disc/grouped_k8" in rows:
        record["step_over_disc"] = step_ratios(rows, "disc/grouped_k8")
        notes.append(
            "Step time over DISC's (`disc/grouped_k8`, T = "
            f"{rows['disc/grouped_k8'].get('num_steps', '-')}), as measured and scaled by each "
            "process's own matmul rate (the load of a shared machine differs between them): "
            + "; ".join(f"{n} {r['measured']:.2f}x ({r['rate_scaled']:.2f}x)"
                        for n, r in record["step_over_disc"].items())  # fmt: skip
            + "."
        )
    compiled = {n.removesuffix("+compile"): r for n, r in rows.items() if n.endswith("+compile")}
    if compiled:
        record["compiled_over_eager"] = {
            n: {"step": r["over_eager"], "compile_s": r["compile_s"]} for n, r in compiled.items()
        }
        notes.append(
            "With the trainer's `torch.compile` (`TrainConfig.compile`), step time over the "
            "eager step of the same configuration, timed alternately in the same process "
            "(median of the per-pair ratios; the compile time of the first 3 steps): "
            + "; ".join(f"{n} {c['step']:.2f}x ({c['compile_s']:.0f} s)"
                        for n, c in record["compiled_over_eager"].items())  # fmt: skip
            + "."
        )
    if "grouped_over_per_sample" in record:
        notes.append(
            f"Task-grouped (K = 8) / per-sample generation: {record['grouped_over_per_sample']:.1f}x samples/s."
        )
    if "target/functional_call" in rows and "target/baddbmm" in rows:
        fc, bm = rows["target/functional_call"], rows["target/baddbmm"]
        notes.append(
            f"Target executors (K = 8 x {args.batch_size // 8}): baddbmm / vmap(functional_call) speed-up "
            f"{fc['step_ms'] / bm['step_ms']:.2f}x for a training step, "
            f"{fc['inference_ms'] / bm['inference_ms']:.2f}x for a forward pass without gradients."
        )
    for preset in args.compare_presets:
        if "disc/grouped_k8" in rows:
            other, here = rows[f"disc/grouped_k8[{preset}]"], rows["disc/grouped_k8"]
            notes.append(
                f"disc/grouped_k8 at preset {args.preset} against {preset}: "
                f"{other['step_ms'] / here['step_ms']:.2f}x faster "
                f"({other['step_ms']:.0f} -> {here['step_ms']:.0f} ms)."
            )
    if args.baseline_rev and "disc/grouped_k8" in rows:
        old = rows[f"disc/grouped_k8@{args.baseline_rev}"]
        notes.append(
            f"disc/grouped_k8 against {args.baseline_rev}: {old['step_ms'] / rows['disc/grouped_k8']['step_ms']:.2f}x faster "
            f"({old['step_ms']:.0f} -> {rows['disc/grouped_k8']['step_ms']:.0f} ms)."
        )
    for name, r in rows.items():
        if r.get("top_ops"):
            notes += ["", f"Top ops of `{name}` by self time (one step):", "",
                      "| op | self ms | calls |", "|---|---|---|"]  # fmt: skip
            notes += [f"| `{o['op']}` | {o['self_ms']:.1f} | {o['calls']} |" for o in r["top_ops"]]
    lines += ["", *notes, "", provenance_line(record), ""]
    write_json_and_markdown(out, record, "\n".join(lines))
    print("\n".join(lines))
    return record


if __name__ == "__main__":
    main()
