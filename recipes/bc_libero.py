"""LIBERO end to end: import the official demos -> BC training -> evaluation in the simulator.

    python recipes/bc_libero.py --hdf5-dir /path/to/libero_90            # the HDF5 files of a suite
    python recipes/bc_libero.py --hdf5-dir DIR --suite libero_10 --preset paper --device cuda
    python recipes/bc_libero.py --smoke                                  # whole path on tiny written data

The demonstration files are not in any package: without ``--hdf5-dir`` the
recipe says how to obtain them and exits with status 2. Evaluation needs the
``libero`` extra (``pip install -e .[libero]``). Every stage resumes like the
Meta-World recipe (import is idempotent, training restarts from its checkpoint).
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")


import torch  # noqa: E402

from disc_modules.ensemble import TemporalEnsemble  # noqa: E402
from disc_modules.experiments.cli import arg, parse_dataclass  # noqa: E402
from disc_modules.experiments.console import plain_logs  # noqa: E402
from disc_modules.experiments.data.libero_demos import (  # noqa: E402
    LIBERO_SUITES,
    LiberoImportConfig,
    import_libero,
    libero90_category,
    load_libero,
)
from disc_modules.experiments.evaluate import (  # noqa: E402
    EvalConfig,
    evaluate_tasks,
    summarize,
)
from disc_modules.experiments.migrate import load_any_policy, read_any_build  # noqa: E402
from disc_modules.experiments.provenance import provenance  # noqa: E402
from disc_modules.experiments.report import write_report  # noqa: E402
from disc_modules.experiments.train.trainer import fit_and_save, resolve_device, train_config_from  # noqa: E402
from disc_modules.experiments.video import check_video_writer, record_episode  # noqa: E402
from disc_modules.guards import (  # noqa: E402
    UsageError,
    check_results_path,
    check_run_settings,
    check_writable_dir,
)
from disc_modules.io import PolicyFileError, file_sha256  # noqa: E402
from disc_modules.language import FrozenTextEncoder, TextEncoderConfig, text_config_of  # noqa: E402
from disc_modules.policies import policy_revision  # noqa: E402
from disc_modules.policy_configs import policy_config, policy_from_config  # noqa: E402
from disc_modules.presets import (  # noqa: E402
    PRESETS,
    default_num_steps,
    libero_obs_config,
    resolve_preset,
)

HOW_TO_GET_DATA = """No LIBERO demonstrations given (--hdf5-dir, or --dataset for a LeRobot dataset).
The demo HDF5 files are not shipped by any package. Download the suite you want
(libero_90, libero_10, libero_spatial, libero_object, libero_goal) from the LIBERO
release ('datasets'), or its no-op-filtered regeneration, unpack it, and run
    python recipes/bc_libero.py --hdf5-dir /path/to/libero_90 --suite libero_90
(or try the whole pipeline on tiny generated data: python recipes/bc_libero.py --smoke)."""


@dataclass
class Args:
    """LIBERO behaviour cloning with DISC or a baseline (import, train, evaluate, report)."""

    hdf5_dir: str | None = arg(None, "folder holding the suite's official *.hdf5 demo files")
    dataset: str | None = arg(
        None, "a local LeRobot v3.0 dataset of the suite (instead of --hdf5-dir; docs/libero.md)"
    )
    suite: str = arg("libero_90", "LIBERO suite", choices=list(LIBERO_SUITES))
    policy: str = arg(
        "disc", "policy family", choices=["disc", "hyperzero", "hypogen", "film", "octo", "dp"]
    )
    width: int | None = arg(None, "the baseline's size knob")
    preset: str = arg(
        "auto",
        "a preset of disc_modules.presets, or auto (paper on CUDA, cpu_g4 otherwise)",
        choices=["auto", *PRESETS],
    )
    image_size: int = arg(128, "stored / rendered image side")
    fast_render: bool = arg(
        False,
        "no shadows / reflections / multisampling at evaluation (faster, differs from the demos)",
    )
    flip: str = arg(
        "auto",
        "orientation fix applied at import; auto: rotate180 for --hdf5-dir (LIBERO's files are "
        "upside down), none for --dataset (LeRobot's LIBERO datasets are upright)",
        choices=["auto", "rotate180", "none", "vertical"],
    )
    pretrained_resnet: str | None = arg(
        None, "ImageNet ResNet-18 weights file (.pth / .safetensors)"
    )
    text_model: str | None = arg(
        None, "text encoder directory (default: packaged all-MiniLM-L6-v2)"
    )
    steps: int = arg(50_000, "training steps")
    batch_size: int = arg(256, "transitions per step")
    lr: float = arg(1e-4, "AdamW learning rate (paper: 1e-4)")
    warmup_steps: int = arg(1000, "linear warm-up steps")
    grad_clip: float | None = arg(1.0, "max grad norm (none = no clipping)")
    tasks_per_batch: int = arg(16, "K tasks per grouped batch")
    sampling: str = arg("grouped", "batch sampling", choices=["grouped", "uniform"])
    horizon: int = arg(8, "action chunk length")
    chunk_mode: str = arg(
        "ensemble", "chunk execution at evaluation", choices=["ensemble", "first"]
    )
    eval_episodes: int = arg(20, "evaluation episodes per task (fixed init states, cycled)")
    eval_tasks: list[str] = arg(list, "evaluate only these tasks (default: all imported)")
    eval_workers: int = arg(
        1, "evaluation processes: 1 = all envs in this process; N = N workers, tasks divided"
    )
    videos: int = arg(
        3, "episodes saved as MP4 (first init state of the first N tasks) in <out-dir>/videos"
    )
    seed: int = arg(0, "training seed")
    device: str = arg("auto", "auto, cpu or cuda")
    data_dir: str | None = arg(
        None, "demo store the HDF5 files are imported into (default: data/libero/<suite>_<size>px)"
    )
    out_dir: str = arg("runs/bc_libero", "logs and checkpoints")
    checkpoint_every: int = arg(1000, "training steps between checkpoints")
    results: str | None = arg(
        None,
        "results JSON, a .md is written beside (default: <out-dir>/results.json)",
    )
    overwrite: bool = arg(False, "replace an existing results file")
    eval_only: bool = arg(False, "skip import and training; evaluate --checkpoint")
    checkpoint: str | None = arg(None, "policy .safetensors for --eval-only")
    smoke: bool = arg(
        False,
        "run the whole path on tiny generated data (2 tasks, 32 px, few steps); its temporary "
        "data is removed at the end (name --results / --out-dir to keep the report / run)",
    )
    threads: int | None = arg(None, "torch CPU threads (default: all cores)")
    logger: str = arg("csv", "training logger", choices=["csv", "tensorboard", "wandb", "none"])
    compile: bool = arg(False, "torch.compile the policy modules")
    progress: bool = arg(True, "progress bars")


def smoke_data(folder: Path, suite: str, image_size: int) -> list[str]:
    """Write two tiny demo files named after the suite's first tasks (or generic names)."""
    import h5py
    import numpy as np

    try:
        from disc_modules.experiments.envs.libero import libero_task_names

        names = libero_task_names(suite)[:2]
    except ImportError:
        names = ["KITCHEN_SCENE3_turn_on_the_stove", "KITCHEN_SCENE7_open_the_microwave"]
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        with h5py.File(folder / f"{name}_demo.hdf5", "w") as f:
            for i in range(2):
                g = f.create_group(f"data/demo_{i}")
                g["actions"] = rng.uniform(-1, 1, (12, 7))
                g["obs/agentview_rgb"] = rng.integers(
                    0, 255, (12, image_size, image_size, 3), dtype=np.uint8
                )
                g["obs/eye_in_hand_rgb"] = rng.integers(
                    0, 255, (12, image_size, image_size, 3), dtype=np.uint8
                )
                g["obs/ee_states"] = rng.normal(size=(12, 6))
                g["obs/gripper_states"] = rng.normal(size=(12, 2))
    return names


#: arguments that do not change what a run trains (a run directory resumes with other values)
RUN_INDEPENDENT = (
    "progress", "out_dir", "results", "overwrite", "logger", "videos", "eval_only", "checkpoint",
    "checkpoint_every", "chunk_mode", "eval_episodes", "eval_tasks", "eval_workers", "compile",
    "fast_render", "smoke", "threads",
)  # fmt: skip


def results_path(args: Args) -> Path:
    """``--results``, or ``<out-dir>/results.json``: a committed result is written only by name."""
    return Path(args.results) if args.results else Path(args.out_dir) / "results.json"


def check_args(args: Args) -> None:
    """Checks that can fail before any work.

    Raises:
        UsageError: naming the flag and how to fix it.
    """
    for flag in ("steps", "batch_size", "tasks_per_batch", "horizon", "eval_episodes"):
        if getattr(args, flag) < 1:
            raise UsageError(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}.")
    if args.checkpoint_every < 1 or args.eval_workers < 1 or args.image_size < 8:
        raise UsageError("--checkpoint-every and --eval-workers must be >= 1, --image-size >= 8.")
    if args.hdf5_dir and args.dataset:
        raise UsageError("Pass --hdf5-dir (official HDF5 files) or --dataset (LeRobot), not both.")
    if args.dataset and not (Path(args.dataset) / "meta" / "info.json").exists():
        raise UsageError(
            f"--dataset {args.dataset} has no meta/info.json: it is not a LeRobot v3.0 dataset "
            "folder (for the official *.hdf5 files use --hdf5-dir)."
        )
    if args.flip == "auto":  # resolved here, so run settings record what was applied
        args.flip = "none" if args.dataset else "rotate180"
    if args.hdf5_dir and Path(args.hdf5_dir).exists() and not Path(args.hdf5_dir).is_dir():
        raise UsageError(f"--hdf5-dir {args.hdf5_dir} is a file; pass the folder of *.hdf5 files.")
    if args.data_dir and any(Path(args.data_dir).glob("*.hdf5")):
        raise UsageError(
            f"--data-dir {args.data_dir} holds *.hdf5 files: --data-dir is the imported demo store "
            "(as in bc_metaworld.py); pass the folder of official demos as --hdf5-dir."
        )
    if args.eval_only:
        if not args.checkpoint:
            raise UsageError("--eval-only needs --checkpoint PATH (a policy .safetensors).")
        try:
            args.policy = read_any_build(args.checkpoint).get(
                "policy", "disc"
            )  # label from the file
        except (FileNotFoundError, PolicyFileError) as err:
            raise UsageError(f"--checkpoint: {err}") from err
    check_results_path(results_path(args), args.overwrite)
    check_writable_dir(args.out_dir, "--out-dir")
    if not args.eval_only:
        settings = {k: v for k, v in asdict(args).items() if k not in RUN_INDEPENDENT}
        # a run directory of an earlier definition of the policy is not resumed
        settings["policy_revision"] = policy_revision(args.policy)
        # the sizes, not the word: `auto` meant `cpu` on a CPU before `cpu_g4`
        on_cuda = resolve_device(args.device).type == "cuda"
        settings["preset"] = resolve_preset(args.preset, on_cuda=on_cuda)
        if args.policy == "disc":  # a run directory from before the CPU default became WIN
            settings["num_steps"] = default_num_steps(settings["preset"])  # only ran T = 1
        defaults = {**asdict(Args()), "policy_revision": 1, "num_steps": 1}
        check_run_settings(args.out_dir, settings, defaults)


def main(argv=None) -> dict | None:
    plain_logs()  # no ANSI colour codes in log files
    started = provenance()  # the commit and command of the code that runs, not of a later HEAD
    args = parse_dataclass(Args, argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.smoke:
        tmp = Path(tempfile.mkdtemp(prefix="disc_libero_smoke_"))
        args.hdf5_dir = args.hdf5_dir or str(tmp / "hdf5")
        smoke_data(Path(args.hdf5_dir), args.suite, 32)
        args.image_size, args.steps, args.batch_size, args.tasks_per_batch = 32, 2, 8, 2
        args.eval_episodes, args.warmup_steps, args.preset = 1, 1, "cpu"
        args.videos = min(args.videos, 1)
        args.data_dir = args.data_dir or str(tmp / "store")
        if args.out_dir == Args.out_dir:  # not named: checkpoints and videos go with the rest
            args.out_dir = str(tmp / "run")
        args.results = args.results or str(tmp / "results.json")
        try:
            return run(args, started)
        finally:  # the imported store, checkpoints and videos take ~375 MB per smoke run
            shutil.rmtree(tmp, ignore_errors=True)
            print(f"smoke: removed the temporary data in {tmp}", flush=True)
    return run(args, started)


def _suite_tasks(suite: str) -> list[str] | None:
    """The suite's task names (to name a LeRobot dataset's tasks), or ``None`` without LIBERO."""
    try:  # without the libero extra, tasks keep their instructions as names
        from disc_modules.experiments.envs.libero import libero_task_names

        return libero_task_names(suite)
    except ImportError:
        return None


def run(args: Args, started: dict) -> dict | None:
    """Import, train, evaluate and report (``main`` after the smoke set-up)."""
    if not args.eval_only and not (args.hdf5_dir or args.dataset):
        print(HOW_TO_GET_DATA, file=sys.stderr)
        sys.exit(2)
    try:
        check_args(args)
    except UsageError as err:
        raise SystemExit(f"error: {err}") from None
    if args.videos:
        check_video_writer()  # fail before training, not after
    try:
        device = resolve_device(args.device)
    except UsageError as err:
        raise SystemExit(f"error: {err}") from None
    preset = resolve_preset(args.preset, on_cuda=device.type == "cuda")
    text = FrozenTextEncoder.from_config(TextEncoderConfig(model=args.text_model))
    if args.dataset:
        default_store = (
            f"data/libero/lerobot_{Path(args.dataset).resolve().name}_{args.image_size}px"
        )
    else:
        default_store = f"data/libero/{args.suite}_{args.image_size}px"
    store = args.data_dir or default_store
    train_seconds = None
    if args.eval_only:
        checkpoint = Path(args.checkpoint)
        tasks = args.eval_tasks
    else:
        t0 = time.perf_counter()
        import_config = LiberoImportConfig(image_size=args.image_size, flip=args.flip)
        if args.dataset:
            from disc_modules.experiments.data.libero_lerobot import import_lerobot_libero

            import_lerobot_libero(args.dataset, store, _suite_tasks(args.suite), import_config)
        else:
            import_libero(args.hdf5_dir, store, args.suite, import_config, progress=args.progress)
        # one memory-mapped copy with the chunks, sampled from disk: images never all in RAM
        demos = load_libero(store, memmap_dir=Path(args.out_dir) / "buffer", horizon=args.horizon)
        data = demos.data
        torch.manual_seed(args.seed)  # the initial weights are part of what --seed fixes
        with warnings.catch_warnings():
            if args.smoke:
                warnings.simplefilter("ignore")
            # the policy is built from its registered config (saved in its file)
            policy_cfg = policy_config(
                args.policy,
                action_dim=7,
                obs=libero_obs_config(args.pretrained_resnet),
                horizon=args.horizon,
                preset=preset,
                width=args.width,
                text=text_config_of(text),
                # DISC: the entry points' default T (0 = WIN only at the CPU presets)
                **(
                    {"task_dim": text.feature_dim, "num_steps": default_num_steps(preset)}
                    if args.policy == "disc"
                    else {}
                ),
            )
            policy = policy_from_config(policy_cfg, text)
        config = train_config_from(args, device)
        # what the run records about itself in the policy file (never what builds it)
        labels = {"preset": preset, "width": args.width, "train_seed": args.seed}
        checkpoint = fit_and_save(
            policy,
            data,
            demos.instructions,
            config,
            args.out_dir,
            labels,
        )
        if checkpoint is None:  # a DDP rank other than 0
            return None
        train_seconds = time.perf_counter() - t0
        tasks = args.eval_tasks or demos.tasks
    try:
        from disc_modules.experiments.envs.libero import (
            LIBERO_MAX_STEPS,
            libero_task_names,
            make_libero_env,
        )
    except ImportError as err:
        print(
            f"Trained {checkpoint}; evaluation needs the libero extra (pip install -e .[libero]): {err}",
            file=sys.stderr,
        )
        return None
    names = libero_task_names(args.suite)
    unknown = [t for t in tasks if t not in names]
    if unknown:
        raise SystemExit(f"Tasks {unknown} are not in {args.suite}; its tasks: {names[:5]}...")
    try:
        policy = load_any_policy(checkpoint, text).to(device)
    except PolicyFileError as err:
        raise SystemExit(f"error: {err}") from None
    # smoke: 12 steps, past one 8-step chunk, so the ensemble runs; each step renders two
    # cameras in software (~0.1 s a frame here)
    max_steps = 12 if args.smoke else LIBERO_MAX_STEPS[args.suite]
    env_fns = [
        lambda t=t: make_libero_env(
            args.suite,
            names.index(t),
            args.image_size,
            max_steps=max_steps,
            fast_render=args.fast_render,
            device=device,
        )
        for t in tasks
    ]
    result = evaluate_tasks(
        policy,
        env_fns,
        tasks,
        EvalConfig(
            episodes_per_task=args.eval_episodes,
            max_steps=max_steps,
            chunk_mode=args.chunk_mode,
            num_workers=args.eval_workers,
        ),
        progress=args.progress,
    )
    videos = []
    for t in tasks[: args.videos]:
        env = make_libero_env(
            args.suite, names.index(t), args.image_size, max_steps=max_steps, video=True,
            fast_render=args.fast_render, device=device,
        )  # fmt: skip
        actor = TemporalEnsemble(policy) if args.chunk_mode == "ensemble" else policy
        try:
            videos.append(
                record_episode(actor, env, Path(args.out_dir) / "videos" / f"{t}.mp4", max_steps)
            )
        finally:
            env.close()
        print(f"video: {videos[-1]}", flush=True)
    category = libero90_category if args.suite == "libero_90" else (lambda t: "all")
    record = {
        **started,
        "benchmark": f"LIBERO {args.suite}",
        "policy": args.policy,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": file_sha256(Path(checkpoint)),
        "policy_revision": policy_revision(args.policy, read_any_build(checkpoint)),
        "observation": f"agentview + wrist {args.image_size}px + proprio",
        "episodes_per_task": args.eval_episodes,
        "chunk_mode": args.chunk_mode,
        "seeds": {
            # the file's, not --seed (which trains): None for files that predate the record
            "train_seed": read_any_build(checkpoint).get("train_seed")
            if args.eval_only
            else args.seed,
            "eval_init_states": f"fixed init states 0..{args.eval_episodes - 1}",
        },
        "args": asdict(args),
        "eval_seconds": result["seconds"],
        "train_seconds": train_seconds,
        "videos": videos,
        **summarize(result["per_task"], {t: category(t) for t in tasks}),
        "per_task": result["per_task"],
    }
    path = write_report(
        results_path(args), record, ("easy", "medium", "long", "all"), category, args.overwrite
    )
    print(path.with_suffix(".md").read_text())
    return record


if __name__ == "__main__":
    main()
