"""Meta-World ML45 end to end: expert demos -> BC training -> evaluation -> results table.

    python recipes/bc_metaworld.py                       # 45 tasks, state obs, CPU preset (~53 min)
    python recipes/bc_metaworld.py --preset paper --device cuda --obs pixels
    python recipes/bc_metaworld.py --eval-only --checkpoint results/metaworld_ml45_state.safetensors \
        --eval-seed-offset 20 --results results/reeval.json

Every stage resumes: finished demo tasks are kept, training restarts from the
last checkpoint in ``--out-dir`` (Ctrl-C and SIGTERM write one), evaluation
reruns. An ``--out-dir`` is resumed only with the settings it was started with.
Results go to ``<out-dir>/results.json`` unless ``--results`` names a file, and
never replace an existing file unless ``--overwrite`` is given.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from disc_modules.experiments.cli import arg, device_type, parse_dataclass  # noqa: E402
from disc_modules.experiments.console import plain_logs  # noqa: E402
from disc_modules.experiments.data.chunks import add_action_chunks  # noqa: E402
from disc_modules.experiments.data.instruction_augment import augment_pool  # noqa: E402
from disc_modules.experiments.data.metaworld_demos import DemoConfig, collect_demos, load_demos  # noqa: E402
from disc_modules.experiments.data.paraphrases import INSTRUCTION_SETS, instruction_set  # noqa: E402
from disc_modules.experiments.envs.metaworld import (  # noqa: E402
    MetaWorldConfig,
    check_tasks,
    config_seed,
    metaworld_tasks,
    suite_of,
    task_category,
)
from disc_modules.experiments.envs.torchrl_metaworld import evaluation_env_fns, make_torchrl_env  # noqa: E402
from disc_modules.experiments.evaluate import (  # noqa: E402
    EvalConfig,
    evaluate_tasks,
    summarize,
)
from disc_modules.experiments.migrate import hyper_setting, load_any_policy, read_any_build  # noqa: E402
from disc_modules.experiments.provenance import provenance  # noqa: E402
from disc_modules.experiments.report import write_report  # noqa: E402
from disc_modules.experiments.train.trainer import (  # noqa: E402
    capped_warmup,
    fit_and_save,
    resolve_device,
    train_config_from,
)
from disc_modules.guards import (  # noqa: E402
    UsageError,
    check_results_path,
    check_run_settings,
    check_writable_dir,
)
from disc_modules.io import PolicyFileError, file_sha256  # noqa: E402
from disc_modules.language import (  # noqa: E402
    TEXT_POOLINGS,
    FrozenTextEncoder,
    TextEncoderConfig,
    text_config_of,  # noqa: E402
)
from disc_modules.policies import policy_revision  # noqa: E402
from disc_modules.policy_configs import policy_config, policy_from_config  # noqa: E402
from disc_modules.presets import (  # noqa: E402
    PRESETS,
    default_num_steps,
    metaworld_obs_config,
    resolve_preset,
)


@dataclass
class Args:
    """Meta-World behaviour cloning with DISC (collect, train, evaluate, report)."""

    #: the preset ``--preset auto`` names on a CPU: cpu_g4's step is 2.5x faster than cpu's at
    #: the same trainable size (results/throughput_cpu_g4.md) and it scored +0.9 [-0.1, +1.9]
    #: against it on ML45 state, seeds 0-1 (results/history/metaworld_ml45_state_g4_vs_cpu.md);
    #: a subclass for another benchmark may choose otherwise (docs/architecture.md)
    cpu_preset: ClassVar[str] = "cpu_g4"

    tasks: list[str] = arg(
        lambda: metaworld_tasks("ml45_train"), "Meta-World tasks (default: the 45 ML45 train tasks)"
    )
    demos: int = arg(100, "successful expert demos per task")
    post_success_steps: int = arg(
        0,
        "expert steps kept after each demo's first success (0: demos end at it; n > 0: "
        "default data dir <obs>_d<demos>_post<n>)",
    )
    obs: str = arg("state", "observation mode", choices=["state", "pixels"])
    camera: str = arg("corner2", "camera for --obs pixels")
    image_size: int = arg(128, "image side in pixels for --obs pixels (small values: smoke runs)")
    max_steps: int = arg(
        500, "episode step limit for demos and evaluation (Meta-World: 500; smaller: smoke runs)"
    )
    policy: str = arg(
        "disc", "policy family", choices=["disc", "hyperzero", "hypogen", "film", "octo", "dp"]
    )
    width: int | None = arg(None, "the baseline's size knob (see python -m disc_modules.policies)")
    preset: str = arg(
        "auto",
        "model size: a preset of disc_modules.presets, or auto (paper on CUDA, cpu_g4 otherwise)",
        choices=["auto", *PRESETS],
    )
    num_steps: int | None = arg(
        None,
        "DISC refinement steps T (default: 0, WIN only, at the CPU presets; the preset's "
        "T = 1 at paper: disc_modules.presets.default_num_steps); recorded as resolved",
    )
    share_steps: bool = arg(False, "share one set of refinement blocks over the T steps")
    step_gate: str | None = arg(
        None, "refinement step-size gate (default: the preset's)", choices=["sigmoid", "exp"]
    )
    rows_per_token: int | None = arg(
        None, "DISC: parameter rows per token g (default: the preset's; an ablation knob)"
    )
    win_layers: int | None = arg(
        None, "DISC: weight-initialization network layers (default: the preset's)"
    )
    instruction_style: str = arg(
        "natural", "natural instructions or plain task names", choices=["natural", "name"]
    )
    text_model: str | None = arg(
        None, "text encoder directory (default: packaged all-MiniLM-L6-v2)"
    )
    text_pooling: str = arg(
        "tokens",
        "what the policy reads of the instruction: the text encoder's token features (the "
        "paper's) or one mean-pooled, normalised sentence embedding",
        choices=list(TEXT_POOLINGS),
    )
    paraphrases: str = arg(
        "none",
        "train on the canonical instruction only, or on the 50 training paraphrases per task "
        "(one drawn per task and batch; disc_modules/experiments/data/metaworld_paraphrases.json)",
        choices=["none", "train"],
    )
    word_dropout: float = arg(
        0.0,
        "instruction augmentation: every training string gets 4 seeded variants with each "
        "word dropped at this rate, added to the pool a batch draws from "
        "(disc_modules/experiments/data/instruction_augment.py); 0 = off",
    )
    instructions: str = arg(
        "canonical",
        "instructions at evaluation: canonical, the training paraphrases, the 10 held-out "
        "ones in the training style (episode k uses string k mod 10), or the 8 novel ones "
        "that differ by construction (k mod 8; disc_modules/experiments/data/novel_wording.py)",
        choices=list(INSTRUCTION_SETS),
    )
    #: 20,000 since seeds 0-2 at cpu_g4 pooled 96.1% against 93.8% at 10,000, and the whole
    #: default run took 52.5 min on a quiet 2-core CPU (docs/metaworld.md)
    steps: int = arg(
        30_000,
        "training steps (30,000 WIN-only steps train in 0.29x the minutes of the earlier "
        "default, T = 1 at 20,000, and score level with it on ML45)",
    )
    batch_size: int = arg(256, "transitions per step")
    lr: float = arg(
        5e-4,
        "AdamW learning rate (paper: 1e-4 over 50 epochs on 4 GPUs; higher for short CPU runs)",
    )
    warmup_steps: int = arg(500, "linear warm-up steps")
    grad_clip: float | None = arg(1.0, "max grad norm (none = no clipping)")
    sampling: str = arg("grouped", "batch sampling", choices=["grouped", "uniform"])
    tasks_per_batch: int = arg(8, "K tasks per grouped batch")
    horizon: int = arg(8, "action chunk length H")
    chunk_mode: str = arg(
        "ensemble", "chunk execution at evaluation", choices=["ensemble", "first"]
    )
    ensemble_decay: float = arg(
        -0.5,
        "temporal-ensembling weight exponent: > 0 weights old chunks (ACT, the authors: 0.01), "
        "< 0 the newest (Meta-World's cyclic experts need it; docs/metaworld.md)",
    )
    dp_inference_steps: int | None = arg(
        None, "DDIM steps at evaluation for --policy dp (default: the model's, 100 as the paper)"
    )
    eval_episodes: int = arg(20, "evaluation episodes per task")
    eval_seed_offset: int = arg(
        0, "first evaluation configuration index (use another to re-evaluate on new seeds)"
    )
    videos: int = arg(
        0, "episodes saved as MP4 in <out-dir>/videos: one per task, the first N tasks"
    )
    video_tasks: list[str] = arg(
        list, "film these tasks instead of the first --videos ones (e.g. the failing ones)"
    )
    eval_workers: int = arg(
        1, "evaluation processes: 1 = all envs in this process; N = N workers, tasks divided"
    )
    eval_envs_per_task: int = arg(
        1,
        "E envs per task stepped together, copy j on configurations j, j + E, ...: E times "
        "fewer rounds of E times bigger policy calls (pays where the policy's per-call cost "
        "dominates, e.g. Diffusion Policy's denoising loop); the same configurations, "
        "DP draws other noise",
    )
    confusion_episodes: int = arg(
        0,
        "shared-scene tasks only: scenes of the language-swap confusion matrix (every "
        "instruction run from each scene; 0 = none)",
    )
    seed: int = arg(0, "training seed")
    device: str = arg("auto", "auto, cpu or cuda")
    threads: int | None = arg(None, "torch CPU threads (default: all cores)")
    data_dir: str | None = arg(
        None,
        "demo directory (default: data/metaworld/<obs>_d<demos>; shared scene: data/shared_scene/...)",
    )
    out_dir: str = arg("runs/bc_metaworld", "logs and checkpoints")
    checkpoint_every: int = arg(1000, "training steps between checkpoints")
    results: str | None = arg(
        None,
        "results JSON, a .md is written beside (default: <out-dir>/results.json; the "
        "committed results/ files are written only when named here)",
    )
    overwrite: bool = arg(False, "replace an existing results file")
    eval_only: bool = arg(False, "skip collection and training; evaluate --checkpoint")
    checkpoint: str | None = arg(None, "policy .safetensors to evaluate with --eval-only")
    logger: str = arg("csv", "training logger", choices=["csv", "tensorboard", "wandb", "none"])
    compile: bool = arg(False, "torch.compile the policy modules")
    progress: bool = arg(True, "progress bars")

    def __post_init__(self):
        # a warm-up of --steps or more never reaches --lr: capped to 10% of --steps (main
        # says so), and the records hold the warm-up that ran
        self.warmup_given = self.warmup_steps
        self.warmup_steps = capped_warmup(self.steps, self.warmup_steps)


# Args fields that change DISC's hypernetwork from its preset (HyperConfig fields); an
# --eval-only run takes them from the policy file
#: word-dropout variants per training string (``--word-dropout``)
WORD_DROPOUT_COPIES = 4
HYPER_OVERRIDE_FLAGS = ("num_steps", "share_steps", "step_gate", "rows_per_token", "win_layers")


def run_preset(args: Args, device: torch.device) -> str:
    """The preset the run builds: ``--preset``, with ``auto`` resolved for ``device`` and the
    recipe's :attr:`Args.cpu_preset`."""
    return resolve_preset(args.preset, device.type == "cuda", type(args).cpu_preset)


def resolve_num_steps(args: Args, device: torch.device) -> None:
    """Set a DISC training run's ``--num-steps`` when not given: the entry points' default
    T at the preset it builds (:func:`disc_modules.presets.default_num_steps`: 0, WIN only,
    at the CPU presets). Resolved before anything is recorded, so the record and the run
    directory hold the number itself (a record's ``None`` ran T = 1)."""
    if args.policy == "disc" and args.num_steps is None and not args.eval_only:
        args.num_steps = default_num_steps(run_preset(args, device))


def make_policy(args: Args, text: FrozenTextEncoder, device: torch.device):
    torch.manual_seed(args.seed)  # the initial weights are part of what --seed fixes
    preset = run_preset(args, device)
    overrides = {
        name: getattr(args, name)
        for name in HYPER_OVERRIDE_FLAGS
        # `is` tests: num_steps=0 (WIN only) is a setting, though 0 == False
        if getattr(args, name) is not None and getattr(args, name) is not False
    }
    obs_config = metaworld_obs_config(args.obs == "pixels", state_dim=suite(args).state_dim)
    if args.obs == "pixels":
        warnings.warn(
            "pixels: the ResNet-18 starts from random init (no ImageNet weights offline).",
            stacklevel=2,
        )
    if args.policy == "disc":  # the text encoder's width is what the hypernetwork reads
        overrides["task_dim"] = text.feature_dim
    # the policy is built from its registered config (saved in its file, which rebuilds it)
    config = policy_config(
        args.policy,
        action_dim=4,
        obs=obs_config,
        horizon=args.horizon,
        preset=preset,
        width=args.width if args.policy != "disc" else None,  # DISC's size is the preset's
        text=text_config_of(text),
        **overrides,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policy = policy_from_config(config, text)
    # what the run records about itself in the policy file (never what builds it)
    labels = {
        "preset": preset,
        "width": args.width,
        "instruction_style": args.instruction_style,
        "paraphrases": args.paraphrases,
        "word_dropout": args.word_dropout,
        "train_seed": args.seed,  # an --eval-only run of the file records this seed
    }
    return policy, labels


def train(
    args: Args,
    env_config: MetaWorldConfig,
    text: FrozenTextEncoder,
    device: torch.device,
    timings: dict | None = None,
) -> Path:
    """Collect the demos (once; a finished store is reused), train, save the policy file.

    ``timings``: gets ``collect_seconds`` (near 0 when the store was already complete).
    """
    import time

    t0 = time.perf_counter()
    data_dir = args.data_dir or f"data/{suite(args).name}/{args.obs}_d{args.demos}"
    if args.post_success_steps and not args.data_dir:
        data_dir += f"_post{args.post_success_steps}"
    collect_demos(
        data_dir,
        DemoConfig(
            tasks=args.tasks, demos_per_task=args.demos, env=env_config,
            post_success_steps=args.post_success_steps,
        ),
        progress=args.progress,
    )  # fmt: skip
    if timings is not None:
        timings["collect_seconds"] = time.perf_counter() - t0
    if args.obs == "pixels":  # one memory-mapped copy with the chunks, sampled from disk
        memmap_dir = Path(args.out_dir) / "buffer"
        demos = load_demos(data_dir, args.tasks, args.instruction_style, memmap_dir, args.horizon)
        data = demos.data
    else:  # states fit in RAM (ML45: ~90 MB), which samples faster
        demos = load_demos(data_dir, args.tasks, args.instruction_style)
        data = add_action_chunks(demos.data, args.horizon)
    instructions = demos.instructions
    if args.paraphrases == "train":
        instructions = [instruction_set(t, "train") for t in demos.tasks]
    if args.word_dropout:
        pools = [[p] if isinstance(p, str) else p for p in instructions]
        instructions = [
            augment_pool(p, args.word_dropout, WORD_DROPOUT_COPIES, args.seed) for p in pools
        ]
    policy, labels = make_policy(args, text, device)
    config = train_config_from(args, device)
    path = fit_and_save(policy, data, instructions, config, args.out_dir, labels)
    if path is None:  # a DDP rank other than 0
        sys.exit(0)
    return path


def _train_stats(args: Args) -> dict:
    """What the trainer wrote: diagnostics (WIN spread, refinement update ratios), loop time."""
    stats = Path(args.out_dir) / "train_stats.json"
    return json.loads(stats.read_text()) if stats.exists() else {}


def write_results(
    args: Args,
    result: dict,
    checkpoint: Path,
    train_seconds: float | None,
    started: dict,
    timings: dict | None = None,
) -> Path:
    """``started``: :func:`provenance` taken when the run began (the code that trained).

    ``timings``: ``collect_seconds`` and ``wall_seconds`` (the whole run, this process).
    """
    results = results_path(args)
    build = read_any_build(checkpoint)
    trained = _train_stats(args) if train_seconds else {}  # read once; eval-only runs: none
    summary = summarize(result["per_task"], {t: task_category(t) for t in args.tasks})
    if shared_scene(args):
        benchmark = "Shared scene (3 blocks x 3 bowls, Meta-World Sawyer)"
        demo_rule = "config_seed(task, attempt, 'demo') = 500000 + attempt (every task)"
        eval_rule = "config_seed(task, k, 'eval') = 1500000 + k (the same scenes for every task), "
    else:
        benchmark = (
            "Meta-World ML45 (train tasks)"
            if sorted(args.tasks) == sorted(metaworld_tasks())
            else "Meta-World"
        )
        demo_rule = "config_seed(task, attempt, 'demo') = 10000 * task_index + attempt"
        eval_rule = "config_seed(task, k, 'eval') = 1000000 + 10000 * task_index + k, "
    record = {
        **started,
        "benchmark": benchmark,
        "policy": args.policy,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": file_sha256(Path(checkpoint)),
        "policy_revision": policy_revision(args.policy, build),
        "preset": build.get("preset"),  # resolved (--preset auto names no sizes)
        "observation": args.obs,
        "episodes_per_task": args.eval_episodes,
        "seeds": {
            # the file's, not --seed (which trains): None for files that predate the record
            "train_seed": build.get("train_seed") if args.eval_only else args.seed,
            "demo_configurations": demo_rule,
            "eval_configurations": eval_rule
            + f"k in [{args.eval_seed_offset}, {args.eval_seed_offset + args.eval_episodes})",
        },
        "chunk_mode": args.chunk_mode,
        "instructions": {
            "trained_on": "training paraphrases" if args.paraphrases == "train" else "canonical",
            "evaluated_on": args.instructions,
            "word_dropout": args.word_dropout,
        },
        "args": asdict(args),
        "eval_seconds": result["seconds"],
        "train_seconds": train_seconds,  # collection included
        **(timings or {}),
        "train_diagnostics": trained.get("diagnostics"),
        # the step loop over every process of a resumed run (train_seconds: this process,
        # demo collection included)
        "train_loop_seconds": trained.get("train_loop_seconds"),
        "train_loop_complete": trained.get("train_loop_complete"),
        **summary,
        "per_task": result["per_task"],
        "videos": result.get("videos", []),
    }
    if result.get("confusion") is not None:
        record["confusion"] = result["confusion"]
    categories = suite(args).categories
    path = write_report(results, record, categories, task_category, overwrite=args.overwrite)
    if result.get("confusion") is not None:
        write_confusion(path, record)
    return path


def write_confusion(path: Path, record: dict) -> None:
    """The confusion matrix beside the results: appended to the .md, plotted to ``<stem>_confusion.png``."""
    from disc_modules.experiments.confusion import confusion_markdown, plot_confusion
    from disc_modules.guards import atomic_write_text

    confusion = record["confusion"]
    png = path.with_name(path.stem + "_confusion.png")
    plot_confusion(
        confusion,
        png,
        f"{record['policy']}: instruction followed in {100 * confusion['diagonal']:.1f}% "
        f"of {sum(map(sum, confusion['counts']))} episodes",
    )
    md = path.with_suffix(".md")
    text = md.read_text() + (
        f"\n## Language swap: instructed x achieved ({len(confusion['per_episode'])} scenes, "
        f"each run with all 9 instructions)\n\n"
        f"Instruction followed in **{100 * confusion['diagonal']:.1f}%** of episodes. "
        f"Rows: the instruction; columns: the first block to come to rest in a bowl "
        f"(percent of the row's episodes). A policy that ignores the instruction has "
        f"alike rows.\n\n{confusion_markdown(confusion)}\n\n![confusion]({png.name})\n"
    )
    atomic_write_text(md, text)


def suite(args: Args):
    """The :class:`~disc_modules.experiments.envs.suites.TaskSuite` of the run's tasks (one, by check_args)."""
    return suite_of(args.tasks[0])


def shared_scene(args: Args) -> bool:
    """Whether the run's tasks are the shared-scene ones."""
    return bool(args.tasks) and suite(args).name == "shared_scene"


def results_path(args: Args) -> Path:
    """``--results``, or ``<out-dir>/results.json``: a committed result is written only by name."""
    return Path(args.results) if args.results else Path(args.out_dir) / "results.json"


#: arguments that change where a run writes, how fast it goes, or how it is evaluated,
#: not what it trains: a run directory may be resumed with other values of these
RUN_INDEPENDENT = (
    "threads", "progress", "out_dir", "results", "overwrite", "logger", "videos", "video_tasks",
    "eval_only", "checkpoint", "checkpoint_every", "chunk_mode", "ensemble_decay",
    "dp_inference_steps", "eval_episodes", "eval_seed_offset", "eval_workers", "compile",
    "eval_envs_per_task",
    "instructions", "confusion_episodes",
)  # fmt: skip


def _device_as_type(recorded: dict) -> dict:
    """A run directory's recorded settings with ``device`` as a device type (records
    before it was one hold the flag as given, e.g. ``auto``)."""
    if "device" not in recorded:
        return recorded
    return {**recorded, "device": device_type(recorded["device"])}


def _given(flag: str, argv) -> bool:
    """Whether ``--flag`` was passed explicitly (not left at its default)."""
    argv = sys.argv[1:] if argv is None else argv
    return any(a == flag or a.startswith(flag + "=") for a in argv)


def check_args(args: Args, argv=None) -> None:
    """Every check that can fail before any work (collection, training, evaluation).

    Raises:
        UsageError: naming the flag and how to fix it.
    """
    try:
        check_tasks(args.tasks)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if not args.tasks:
        raise UsageError("--tasks is empty; name at least one task (or omit it for the 45).")
    suites = {suite_of(t) for t in args.tasks}
    if len(suites) > 1:
        sizes = " and ".join(f"{s.name}: {s.state_dim}" for s in suites)
        raise UsageError(
            f"--tasks mixes tasks of several suites (their states differ, {sizes} values); "
            "train them in separate runs."
        )
    if args.confusion_episodes < 0:
        raise UsageError(f"--confusion-episodes must be >= 0, got {args.confusion_episodes}.")
    if args.confusion_episodes and not shared_scene(args):
        raise UsageError("--confusion-episodes needs the shared-scene tasks (bc_shared_scene.py).")
    dupes = sorted({t for t in args.tasks if args.tasks.count(t) > 1})
    if dupes:
        raise UsageError(f"--tasks names {dupes} more than once; name each task once.")
    for flag in (
        "demos", "steps", "batch_size", "tasks_per_batch", "horizon", "eval_episodes",
        "image_size", "max_steps",
    ):  # fmt: skip
        if getattr(args, flag) < 1:
            raise UsageError(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}.")
    if args.post_success_steps < 0:
        raise UsageError(f"--post-success-steps must be >= 0, got {args.post_success_steps}.")
    if args.checkpoint_every < 1 or args.eval_workers < 1:
        raise UsageError("--checkpoint-every and --eval-workers must be >= 1.")
    if not 1 <= args.eval_envs_per_task <= args.eval_episodes:
        raise UsageError(
            f"--eval-envs-per-task must be in [1, --eval-episodes = {args.eval_episodes}], got "
            f"{args.eval_envs_per_task}."
        )
    bad_video = [t for t in args.video_tasks if t not in args.tasks]
    if bad_video:
        raise UsageError(f"--video-tasks {bad_video} are not among --tasks.")
    if args.data_dir and Path(args.data_dir).exists() and not Path(args.data_dir).is_dir():
        raise UsageError(f"--data-dir {args.data_dir} is a file; pass a directory for the demos.")
    if not 0.0 <= args.word_dropout < 1.0:
        raise UsageError(f"--word-dropout must be in [0, 1), got {args.word_dropout}.")
    if args.dp_inference_steps is not None and args.dp_inference_steps < 1:
        raise UsageError("--dp-inference-steps must be >= 1.")
    if args.eval_only:
        if not args.checkpoint:
            raise UsageError("--eval-only needs --checkpoint PATH (a policy .safetensors).")
        try:
            build = read_any_build(args.checkpoint)
        except (FileNotFoundError, PolicyFileError) as err:
            raise UsageError(f"--checkpoint: {err}") from err
        # Labels come from the checkpoint: a flag that contradicts it is an error.
        for flag, key, default in (
            ("policy", "policy", "disc"),
            ("instruction_style", "instruction_style", "natural"),
            ("paraphrases", "paraphrases", "none"),
            ("text_model", "text_model", None),
            ("text_pooling", "text_pooling", "tokens"),
            ("word_dropout", "word_dropout", 0.0),
        ):
            stored = build.get(key, default)
            if _given("--" + flag.replace("_", "-"), argv) and getattr(args, flag) != stored:
                raise UsageError(
                    f"--{flag.replace('_', '-')} {getattr(args, flag)} contradicts the checkpoint, "
                    f"which was trained with {key} = {stored!r}; omit the flag."
                )
            if flag != "text_model":
                setattr(args, flag, stored)
        defaults = type(args)()
        for flag in HYPER_OVERRIDE_FLAGS:
            stored = hyper_setting(build, flag, getattr(defaults, flag))
            if _given("--" + flag.replace("_", "-"), argv) and getattr(args, flag) != stored:
                raise UsageError(
                    f"--{flag.replace('_', '-')} {getattr(args, flag)} contradicts the checkpoint, "
                    f"whose hypernetwork has {flag} = {stored!r}; omit the flag."
                )
            setattr(args, flag, stored)  # the results record the evaluated file's settings
        stored_seed = build.get("train_seed")
        if _given("--seed", argv) and stored_seed is not None and args.seed != stored_seed:
            raise UsageError(
                f"--seed {args.seed} contradicts the checkpoint, which was trained with seed "
                f"{stored_seed}; omit the flag (an evaluation records the file's seed)."
            )
    if args.instruction_style == "name" and (
        args.paraphrases != "none" or args.instructions != "canonical"
    ):
        raise UsageError(
            "Paraphrases exist for natural instructions only: drop --instruction-style name."
        )
    if args.dp_inference_steps is not None and args.policy != "dp":
        raise UsageError("--dp-inference-steps applies to --policy dp only.")
    for flag in ("rows_per_token", "win_layers"):
        value = getattr(args, flag)
        if value is not None and (args.policy != "disc" or value < 1):
            raise UsageError(
                f"--{flag.replace('_', '-')} sets DISC's hypernetwork: it needs --policy disc and "
                f"a value >= 1, got {value} with --policy {args.policy}."
            )
    check_results_path(results_path(args), args.overwrite)
    check_writable_dir(args.out_dir, "--out-dir")


def record_videos(args: Args, policy, env_config: MetaWorldConfig, device) -> list[dict]:
    """One filmed episode per chosen task, on its first evaluation configuration."""
    from disc_modules.ensemble import TemporalEnsemble
    from disc_modules.experiments.video import record_episode

    videos = []
    for task in args.video_tasks or args.tasks[: args.videos]:
        seed = config_seed(task, args.eval_seed_offset, "eval")
        env = make_torchrl_env(task, [seed], env_config, args.instruction_style, device, video=True)
        actor = (
            TemporalEnsemble(policy, args.ensemble_decay)
            if args.chunk_mode == "ensemble"
            else policy
        )
        try:
            path = Path(args.out_dir) / "videos" / f"{task}.mp4"
            videos.append({"task": task, **record_episode(actor, env, path, env_config.max_steps)})
        finally:
            env.close()
        print(f"video: {videos[-1]}", flush=True)
    return videos


def eval_env_fns(args: Args, env_config: MetaWorldConfig, device) -> list:
    """The evaluation's env factories: ``--eval-envs-per-task`` (E) per task, task-major.

    Task ``t``'s copy ``j`` runs its configurations ``j, j + E, ...`` of
    ``[--eval-seed-offset, --eval-seed-offset + --eval-episodes)`` with the
    ``--instructions`` set (see :func:`evaluation_env_fns`), so the episodes are the
    same for any E.
    """
    return evaluation_env_fns(
        args.tasks,
        args.eval_episodes,
        env_config,
        args.instruction_style,
        envs_per_task=args.eval_envs_per_task,
        seed_offset=args.eval_seed_offset,
        instructions=args.instructions,
        device=device,
    )


def main(argv=None, args_class: type = Args) -> dict:
    """Run the recipe; ``args_class``: the options dataclass (bc_shared_scene.py passes its own)."""
    plain_logs()  # no ANSI colour codes in log files
    import time

    wall0 = time.perf_counter()
    timings: dict = {}
    started = provenance()  # the commit and command of the code that runs, not of a later HEAD
    args = parse_dataclass(args_class, argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.warmup_steps != args.warmup_given and not args.eval_only:
        print(
            f"warning: --warmup-steps {args.warmup_given} is not below --steps {args.steps}: "
            f"warm-up capped to {args.warmup_steps} steps (10% of --steps) so the learning "
            "rate reaches --lr",
            file=sys.stderr,
            flush=True,
        )
    try:
        check_args(args, argv)
        device = resolve_device(args.device)
        resolve_num_steps(args, device)
        if not args.eval_only:
            settings = {k: v for k, v in asdict(args).items() if k not in RUN_INDEPENDENT}
            # a run directory of an earlier definition of the policy is not resumed
            settings["policy_revision"] = policy_revision(args.policy)
            # the sizes, not the word: `auto` meant `cpu` on a CPU before `cpu_g4`
            # (a shared-scene run directory from while `auto` was cpu_g4 there too is refused;
            # `--preset cpu_g4` resumes it)
            settings["preset"] = run_preset(args, device)
            # the device type, not the word: `--device auto` and the device it picks are one
            # setting (as for a study cell's reuse, RunSpec.differences)
            settings["device"] = device.type
            defaults = asdict(args_class())  # values of settings newer than a run's record
            defaults["policy_revision"] = 1
            check_run_settings(args.out_dir, settings, defaults, recorded_as=_device_as_type)
    except UsageError as err:
        raise SystemExit(f"error: {err}") from None
    if args.videos or args.video_tasks:
        from disc_modules.experiments.video import check_video_writer

        check_video_writer()  # fail before training, not after
    env_config = MetaWorldConfig(
        obs_mode=args.obs, camera=args.camera, image_size=args.image_size, max_steps=args.max_steps
    )
    text = FrozenTextEncoder.from_config(
        TextEncoderConfig(model=args.text_model, pooling=args.text_pooling)
    )
    train_seconds = None
    if args.eval_only:
        checkpoint = Path(args.checkpoint)
    else:
        t0 = time.perf_counter()
        checkpoint = train(args, env_config, text, device, timings)
        train_seconds = time.perf_counter() - t0
    try:
        policy = load_any_policy(checkpoint, text).to(device)
    except PolicyFileError as err:
        raise SystemExit(f"error: {err}") from None
    if args.dp_inference_steps is not None:
        policy.config.inference_steps = args.dp_inference_steps
    env_fns = eval_env_fns(args, env_config, device)
    result = evaluate_tasks(
        policy,
        env_fns,
        args.tasks,
        EvalConfig(
            episodes_per_task=args.eval_episodes,
            max_steps=args.max_steps,
            chunk_mode=args.chunk_mode,
            ensemble_decay=args.ensemble_decay,
            num_workers=args.eval_workers,
            envs_per_task=args.eval_envs_per_task,
        ),
        progress=args.progress,
    )
    result["videos"] = record_videos(args, policy, env_config, device)
    if args.confusion_episodes:
        from disc_modules.experiments.confusion import instruction_confusion

        result["confusion"] = instruction_confusion(
            policy,
            args.confusion_episodes,
            env_config,
            instructions=None
            if args.instructions == "canonical"
            else {t: instruction_set(t, args.instructions) for t in args.tasks},
            seed_offset=args.eval_seed_offset,
            chunk_mode=args.chunk_mode,
            ensemble_decay=args.ensemble_decay,
            device=device,
            progress=args.progress,
        )
    timings["wall_seconds"] = time.perf_counter() - wall0
    path = write_results(args, result, checkpoint, train_seconds, started, timings)
    summary = json.loads(path.read_text())
    print(path.with_suffix(".md").read_text())
    return summary


if __name__ == "__main__":
    main()
