"""Few-shot adaptation on Meta-World ML45's test tasks (the paper's Algorithm 2).

    python recipes/fewshot_metaworld.py                  # the full grid: hours on a CPU
    python recipes/fewshot_metaworld.py --shots 1 5 --seeds 0 --eval-episodes 10 --threads 1

For every test task, K (``--shots``), seed (``--seeds``) and starting point
(``--inits``), the recipe picks K expert demonstrations (a seeded subset of
``--demos-pool`` collected per task: the subsets of a seed are nested over K),
fine-tunes the target parameters of the trained DISC checkpoint on them
(:func:`disc_modules.experiments.adapt.adapt`; the hypernetwork and encoder stay frozen) and
evaluates the target at each step of ``--steps-at`` on ``--eval-episodes``
held-out configurations (``config_seed(task, k, "eval")``, never a demo's), with
the temporal ensembling of ``recipes/bc_metaworld.py`` (decay -0.5).

Starting points: ``generated`` (the hypernetwork's parameters for the task's
instruction), ``random`` (the target MLP's default initialisation) and
``unrelated`` (generated for the ML45 training task whose instruction embedding,
the mean text token, is least similar by cosine).

Resuming: each finished grid cell is written to ``<out-dir>/cells/`` and skipped
when the command is rerun; an evaluation of parameters already evaluated (step 0
of ``generated`` and ``unrelated`` is the same for every K and seed) is read from
``<out-dir>/evals/``. An ``--out-dir`` is resumed only with the settings it was
started with (the grid axes ``--tasks --shots --seeds --inits`` may grow).
Results go to ``<out-dir>/results.json`` (+ ``.md`` and one ``<stem>_K<k>.png``
per K) unless ``--results`` names a file, and never replace an existing file
unless ``--overwrite`` is given (checked before any work).

Policies with a hypernetwork (DISC, HyperZero, HyPoGen) adapt their generated
parameters this way. An entangled baseline's checkpoint (FiLM, Octo-style,
Diffusion Policy) adapts with LoRA adapters instead (``--inits lora``, its only
starting point: the trained policy with zero-initialised adapters;
:func:`disc_modules.experiments.adapt_lora.adapt_lora`), on the same demo subsets, batches,
Adam rate and evaluation, with as many trainable values as DISC generates per task
(``--lora-budget``, default: the generated-target size of DISC at the checkpoint's
preset).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from disc_modules.baselines.lora import LoRAConfig  # noqa: E402
from disc_modules.experiments.adapt import (  # noqa: E402
    INITS,
    AdaptConfig,
    AdaptedPolicy,
    adapt,
    bc_loss,
    least_similar_instruction,
    select_demos,
)
from disc_modules.experiments.adapt_lora import LORA_INIT, adapt_lora, lora_bc_loss  # noqa: E402
from disc_modules.experiments.cli import arg, parse_dataclass  # noqa: E402
from disc_modules.experiments.console import plain_logs  # noqa: E402
from disc_modules.experiments.data.chunks import add_action_chunks  # noqa: E402
from disc_modules.experiments.data.metaworld_demos import DemoConfig, collect_demos, load_demos  # noqa: E402
from disc_modules.experiments.envs.metaworld import (  # noqa: E402
    MetaWorldConfig,
    check_tasks,
    metaworld_tasks,
    task_instruction,
)
from disc_modules.experiments.envs.torchrl_metaworld import heldout_configuration_env_fns  # noqa: E402
from disc_modules.experiments.evaluate import (  # noqa: E402
    EvalConfig,
    evaluate_tasks,
    keep_thread_count,
    make_task_env,
)
from disc_modules.experiments.migrate import load_any_policy, read_any_build  # noqa: E402
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import success_curve_chart, write_json_and_markdown  # noqa: E402
from disc_modules.experiments.stats import run_interval, success_interval  # noqa: E402
from disc_modules.guards import (  # noqa: E402
    UsageError,
    atomic_write_text,
    check_results_path,
    check_run_settings,
    check_writable_dir,
)
from disc_modules.io import PolicyFileError, file_sha256  # noqa: E402
from disc_modules.keys import EPISODE_KEY  # noqa: E402
from disc_modules.language import FrozenTextEncoder, TextEncoderConfig  # noqa: E402
from disc_modules.policies import HYPERNETWORK_POLICIES  # noqa: E402


@dataclass
class Args:
    """Few-shot adaptation of a trained policy on Meta-World's ML45 test tasks."""

    checkpoint: str = arg(
        "results/metaworld_ml45_state.safetensors",
        "trained policy (.safetensors from recipes/bc_metaworld.py): with a hypernetwork, or "
        "an entangled baseline (adapted with LoRA)",
    )
    tasks: list[str] = arg(
        lambda: metaworld_tasks("ml45_test"), "tasks to adapt to (default: the 5 ML45 test tasks)"
    )
    shots: list[int] = arg(lambda: [1, 3, 5, 10, 20], "K: demonstrations adapted on")
    steps_at: list[int] = arg(
        lambda: [0, 50, 200, 500, 1000],
        "evaluate after these adaptation steps (0 = before any update; the last is the number of steps)",
    )
    seeds: list[int] = arg(
        lambda: [0, 1, 2],
        "adaptation seeds: each draws its own demo subset, random init and batch order",
    )
    inits: list[str] | None = arg(
        None,
        f"starting points: any of {', '.join(INITS)} for a policy with a hypernetwork "
        f"(default: all), {LORA_INIT} for an entangled baseline (its only one)",
    )
    lora_budget: int | None = arg(
        None,
        "entangled baselines: trainable LoRA values (default: the generated-target size of "
        "DISC at the checkpoint's preset, e.g. 150,048 for cpu)",
    )
    eval_episodes: int = arg(20, "held-out evaluation configurations per task and step")
    dp_inference_steps: int | None = arg(
        None,
        "DDIM steps at evaluation for a Diffusion Policy checkpoint (default: the model's, 100 "
        "as the paper; the main ML45 comparison sampled with 10)",
    )
    demos_pool: int = arg(20, "expert demos collected per test task, the pool K is drawn from")
    data_dir: str | None = arg(
        None, "demo directory (default: data/metaworld/state_test_d<demos-pool>)"
    )
    lr: float = arg(
        AdaptConfig.lr, "Adam learning rate of the target parameters (or LoRA adapters)"
    )
    batch_size: int = arg(AdaptConfig.batch_size, "transitions per update (at most)")
    chunk_mode: str = arg(
        "ensemble", "chunk execution at evaluation", choices=["ensemble", "first"]
    )
    ensemble_decay: float = arg(
        -0.5,
        "temporal-ensembling weight exponent, < 0 weights the newest chunk (as bc_metaworld.py)",
    )
    text_model: str | None = arg(
        None, "text encoder directory the checkpoint was trained with (default: packaged MiniLM)"
    )
    threads: int | None = arg(
        None, "torch CPU threads (default: all cores; the small target runs fastest on 1)"
    )
    out_dir: str = arg(
        "runs/fewshot_metaworld",
        "run directory: run_settings.json, cells/ (one JSON per grid cell), evals/ (cache)",
    )
    results: str | None = arg(
        None,
        "results JSON; a .md and one PNG per K are written beside (default: <out-dir>/results.json)",
    )
    overwrite: bool = arg(False, "replace an existing results file")
    progress: bool = arg(True, "progress bar over grid cells")


#: arguments that do not change what a grid cell computes: an --out-dir may be resumed
#: with other values (the grid axes select which cells to run, not what a cell holds)
RUN_INDEPENDENT = (
    "checkpoint", "tasks", "shots", "seeds", "inits", "data_dir", "threads", "out_dir",
    "results", "overwrite", "progress",
)  # fmt: skip


def results_path(args: Args) -> Path:
    """``--results``, or ``<out-dir>/results.json``."""
    return Path(args.results) if args.results else Path(args.out_dir) / "results.json"


def data_dir(args: Args) -> Path:
    return Path(args.data_dir or f"data/metaworld/state_test_d{args.demos_pool}")


def check_args(args: Args) -> dict:
    """Every check that can fail before any work; returns the checkpoint's build settings.

    Raises:
        UsageError: naming the flag and how to fix it.
    """
    try:
        check_tasks(args.tasks)
    except ValueError as err:
        raise UsageError(str(err)) from None
    try:
        build = read_any_build(args.checkpoint)
    except (FileNotFoundError, PolicyFileError) as err:
        raise UsageError(f"--checkpoint: {err}") from err
    policy = build.get("policy", "disc")
    allowed = INITS if policy in HYPERNETWORK_POLICIES else (LORA_INIT,)
    if args.inits is None:
        args.inits = list(allowed)
    for flag in ("tasks", "shots", "steps_at", "seeds", "inits"):
        values = getattr(args, flag)
        name = "--" + flag.replace("_", "-")
        if not values:
            raise UsageError(f"{name} is empty; give at least one value (or omit it).")
        if len(set(values)) != len(values):
            raise UsageError(f"{name} repeats a value ({values}); name each once.")
    bad = [i for i in args.inits if i not in allowed]
    if bad:
        kind = "has a hypernetwork" if policy in HYPERNETWORK_POLICIES else "is entangled"
        raise UsageError(
            f"--inits {bad}: the {policy!r} checkpoint {kind}; choose from {', '.join(allowed)}."
        )
    if args.lora_budget is not None and (policy in HYPERNETWORK_POLICIES or args.lora_budget < 1):
        raise UsageError(
            f"--lora-budget {args.lora_budget}: give a positive count, and only with an "
            "entangled baseline's checkpoint (a hypernetwork policy adapts its generated target)."
        )
    if args.dp_inference_steps is not None and (policy != "dp" or args.dp_inference_steps < 1):
        raise UsageError(
            f"--dp-inference-steps {args.dp_inference_steps}: give a positive count, and only "
            f"with a Diffusion Policy checkpoint (this one is {policy!r})."
        )
    if min(args.shots) < 1:
        raise UsageError(f"--shots must be >= 1, got {args.shots}.")
    if max(args.shots) > args.demos_pool:
        raise UsageError(
            f"--shots {max(args.shots)} is more than the {args.demos_pool} demos collected per "
            f"task (--demos-pool); raise --demos-pool to at least {max(args.shots)}."
        )
    if min(args.steps_at) < 0 or max(args.steps_at) < 1:
        raise UsageError(
            f"--steps-at must be >= 0 with at least one update (largest >= 1), got {args.steps_at}."
        )
    if min(args.seeds) < 0:
        raise UsageError(f"--seeds must be >= 0, got {args.seeds}.")
    for flag in ("eval_episodes", "demos_pool", "batch_size"):
        if getattr(args, flag) < 1:
            raise UsageError(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}.")
    if not args.lr > 0:
        raise UsageError(f"--lr must be positive, got {args.lr}.")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}.")
    if (build.get("obs_config") or {}).get("image_keys"):
        raise UsageError(
            f"--checkpoint {args.checkpoint} reads images; this recipe collects state demos "
            "only. Pass a state-observation checkpoint."
        )
    if data_dir(args).exists() and not data_dir(args).is_dir():
        raise UsageError(f"--data-dir {data_dir(args)} is a file; pass a directory for the demos.")
    check_results_path(results_path(args), args.overwrite)
    check_writable_dir(args.out_dir, "--out-dir")
    return build


def run_settings(args: Args, checkpoint_sha256: str) -> dict:
    """What a grid cell's numbers depend on, besides its own (task, K, seed, init)."""
    values = {k: v for k, v in asdict(args).items() if k not in RUN_INDEPENDENT}
    return {**values, "checkpoint_sha256": checkpoint_sha256}


# ------------------------------------------------------------------- cells
def cell_name(task: str, shots: int, seed: int, init: str) -> str:
    return f"{task}_K{shots}_seed{seed}_{init}"


def grid(args: Args) -> list[tuple[str, int, int, str]]:
    """Every (task, K, seed, init) cell, task-major."""
    return [
        (t, k, s, i) for t in args.tasks for k in args.shots for s in args.seeds for i in args.inits
    ]


def params_digest(task: str, params) -> str:
    """SHA-256 of a task and the bytes of its adapted tensors (the evaluation cache key):
    the target parameters (a TensorDict), or a LoRA-adapted policy's adapter weights."""
    h = hashlib.sha256(task.encode())
    if isinstance(params, torch.nn.Module):
        items = [(n, p) for n, p in params.named_parameters() if p.requires_grad]
    else:
        items = list(params.flatten_keys(".").items())
    for key, value in sorted(items, key=lambda kv: kv[0]):
        h.update(key.encode())
        h.update(str((value.dtype, tuple(value.shape))).encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:24]


class Evaluator:
    """Evaluates target parameters on one task's held-out configurations, with a disk cache.

    The envs of the task last evaluated stay open for the next call (the grid is
    task-major: a task's 21 evaluations per seed share them, each starting from the
    same configurations); :meth:`close` closes them.
    """

    def __init__(self, args: Args, policy, instruction_style: str):
        self.args, self.policy, self.style = args, policy, instruction_style
        self.cache = Path(args.out_dir) / "evals"
        self.config = EvalConfig(
            episodes_per_task=1,  # each configuration is its own env (see __call__)
            chunk_mode=args.chunk_mode,
            ensemble_decay=args.ensemble_decay,
        )
        self._task: str | None = None
        self._env = None

    def env_fns(self, task: str) -> list:
        """One env per held-out configuration, all stepped together (one round)."""
        return heldout_configuration_env_fns(task, self.args.eval_episodes, self.style)

    def _task_env(self, task: str, env_fns: list):
        """The open envs of ``task``, built from ``env_fns`` when another task's are open."""
        if task != self._task:
            self.close()
            self._env = make_task_env(env_fns, self.config.num_workers)
            self._task = task
        return self._env

    @keep_thread_count()  # closing a batched env changes the thread count
    def close(self) -> None:
        """Close the open task's envs (a later call builds them again)."""
        if self._env is not None and not self._env.is_closed:
            self._env.close()
        self._task, self._env = None, None

    def __call__(self, task: str, params) -> dict:
        """``{"success", "outcomes", "mean_length", "seconds", "reused"}`` on ``task`` of target
        ``params``, or of a LoRA-adapted policy (an ``nn.Module``)."""
        path = self.cache / f"{params_digest(task, params)}.json"
        if path.exists():
            return {**json.loads(path.read_text()), "reused": True}
        env_fns = self.env_fns(task)
        names = [f"{task}#{k}" for k in range(len(env_fns))]
        actor = (
            params if isinstance(params, torch.nn.Module) else AdaptedPolicy(self.policy, params)
        )
        out = evaluate_tasks(
            actor, env_fns, names, self.config, progress=False, env=self._task_env(task, env_fns)
        )
        rows = [out["per_task"][name] for name in names]
        outcomes = [row["outcomes"][0] for row in rows]
        record = {
            "success": sum(outcomes) / len(outcomes),
            "outcomes": outcomes,
            "mean_length": sum(row["mean_length"] for row in rows) / len(rows),
            "seconds": out["seconds"],
        }
        atomic_write_text(path, json.dumps(record))
        return {**record, "reused": False}


def load_pool(args: Args, task: str, horizon: int):
    """``(transitions with chunks, demo configuration seed per episode id)`` of one test task."""
    demos = load_demos(data_dir(args), [task])
    seeds = demos.manifest["tasks"][task]["demo_seeds"]
    episodes = list(dict.fromkeys(demos.data.get(EPISODE_KEY).tolist()))
    return add_action_chunks(demos.data, horizon), dict(zip(episodes, seeds))


def run_cell(
    args: Args,
    policy,
    evaluator: Evaluator,
    cell: tuple[str, int, int, str],
    pool,
    demo_seeds: dict,
    unrelated: dict,
    settings: dict,
) -> dict:
    """Adapt and evaluate one grid cell; returns its record (written by the caller)."""
    task, shots, seed, init = cell
    instruction = task_instruction(task, evaluator.style)
    subset = select_demos(pool, shots, seed)
    episodes = list(dict.fromkeys(subset.get(EPISODE_KEY).tolist()))
    lora = init == LORA_INIT
    config = AdaptConfig(
        steps=max(args.steps_at),
        lr=args.lr,
        batch_size=args.batch_size,
        eval_at=tuple(sorted(args.steps_at)),
        init="generated" if lora else init,  # a LoRA run starts from the trained policy
        seed=seed,
    )
    steps: dict[str, dict] = {}
    eval_seconds = 0.0

    def on_eval(step: int, adapted) -> None:
        nonlocal eval_seconds
        t0 = time.perf_counter()
        result = evaluator(task, adapted)
        eval_seconds += time.perf_counter() - t0
        loss = (
            lora_bc_loss(adapted, subset, instruction) if lora else bc_loss(policy, adapted, subset)
        )
        steps[str(step)] = {**result, "bc_loss": loss}

    t0 = time.perf_counter()
    if lora:
        adapted = adapt_lora(
            policy, instruction, subset, config, LoRAConfig(budget=args.lora_budget), on_eval
        )
        adapters = {"rank": adapted.lora_report.rank, "trainable": adapted.lora_report.trainable}
    else:
        adapt(
            policy,
            instruction,
            subset,
            config,
            on_eval,
            unrelated_instruction=unrelated[task]["instruction"],
        )
        adapters = None
    total = time.perf_counter() - t0
    return {
        "task": task,
        "shots": shots,
        "seed": seed,
        "init": init,
        "instruction": instruction,
        "generated_from": {
            "generated": instruction,
            "unrelated": unrelated[task]["instruction"],
            "random": None,
            LORA_INIT: None,
        }[init],
        "lora": adapters,
        "demo_episodes": episodes,
        "demo_configuration_seeds": [demo_seeds[e] for e in episodes],
        "transitions": subset.batch_size[0],
        "steps": steps,
        "adapt_seconds": total - eval_seconds,
        "eval_seconds": eval_seconds,
        "settings": settings,
    }


# ----------------------------------------------------------------- summary
def summarize_cells(args: Args, cells: dict[tuple, dict]) -> dict:
    """Mean success per init, K and step with 95% intervals.

    ``ci95`` resamples adaptation runs (seeds) within each task, then episodes within
    each run (:func:`disc_modules.experiments.stats.run_interval`); ``ci95_episodes`` resamples the
    pooled episodes as if they were independent (narrower when runs differ).
    """
    summary: dict = {}
    per_task: dict = {}
    for init in args.inits:
        for k in args.shots:
            for step in sorted(args.steps_at):
                record = {
                    "per_task": {
                        f"{t}/seed{s}": {
                            "outcomes": cells[(t, k, s, init)]["steps"][str(step)]["outcomes"]
                        }
                        for t in args.tasks
                        for s in args.seeds
                    }
                }
                pooled = success_interval(record)
                runs = run_interval([
                    [cells[(t, k, s, init)]["steps"][str(step)]["outcomes"] for s in args.seeds]
                    for t in args.tasks
                ])  # fmt: skip  # (tasks, seeds, episodes)
                loss = [
                    cells[(t, k, s, init)]["steps"][str(step)]["bc_loss"]
                    for t in args.tasks
                    for s in args.seeds
                ]
                summary.setdefault(init, {}).setdefault(str(k), {})[str(step)] = {
                    "mean": runs["mean"],
                    "ci95": runs["ci95"],  # adaptation runs within task, then episodes
                    "ci95_episodes": pooled["ci95"],  # episodes pooled, as if independent
                    "episodes": len(record["per_task"]) * args.eval_episodes,
                    "mean_bc_loss": sum(loss) / len(loss),
                }
                for t in args.tasks:
                    wins = [
                        cells[(t, k, s, init)]["steps"][str(step)]["success"] for s in args.seeds
                    ]
                    node = per_task.setdefault(t, {}).setdefault(init, {}).setdefault(str(k), {})
                    node[str(step)] = sum(wins) / len(wins)
    return {"summary": summary, "per_task": per_task}


def plot(args: Args, summary: dict, path: Path) -> list[Path]:
    """One PNG per K: success against adaptation steps, a line and 95% band per init."""
    steps = sorted(args.steps_at)
    n = len(args.seeds)
    return [
        success_curve_chart(
            path.with_name(f"{path.stem}_K{k}.png"),
            steps,
            {init: [summary[init][str(k)][str(s)] for s in steps] for init in args.inits},
            f"K = {k} demos, {len(args.tasks)} tasks x {n} seed{'s' * (n > 1)}",
        )
        for k in args.shots
    ]


def markdown(args: Args, record: dict, charts: list[Path]) -> str:
    steps = sorted(args.steps_at)
    lines = [
        "# Meta-World ML45 test tasks: few-shot adaptation"
        + (" with LoRA adapters" if LORA_INIT in args.inits else " of the generated target"),
        "",
        f"Checkpoint `{args.checkpoint}`"
        + (f" (LoRA: {args.lora_budget:,} trainable values)" if LORA_INIT in args.inits else "")
        + f"; {len(args.tasks)} tasks, K demos drawn from "
        f"{args.demos_pool} per task, seeds {args.seeds}; Adam lr {args.lr}, batches of at most "
        f"{args.batch_size}; {args.eval_episodes} held-out configurations per task and step, "
        f"chunks: {args.chunk_mode} (decay {args.ensemble_decay})"
        + (
            f"; Diffusion Policy sampled with {args.dp_inference_steps} DDIM steps."
            if args.dp_inference_steps is not None
            else "."
        ),
        f"Success in % over {len(args.tasks) * len(args.seeds) * args.eval_episodes} episodes "
        "per entry, with a 95% two-stage bootstrap interval: adaptation runs (seeds) "
        "resampled within each task, then episodes within each run; the tasks are fixed. "
        + (
            "With one seed per task, runs cannot vary, so the interval holds episode noise only."
            if len(args.seeds) == 1
            else ""
        ),
        "",
    ]
    for k, chart in zip(args.shots, charts):
        lines += [f"## K = {k}", "", f"![success vs steps, K = {k}]({chart.name})", ""]
        lines += ["| step | " + " | ".join(args.inits) + " |", "|---|" + "---|" * len(args.inits)]
        for step in steps:
            row = []
            for init in args.inits:
                r = record["summary"][init][str(k)][str(step)]
                row.append(
                    f"{100 * r['mean']:.1f} [{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}]"
                )
            lines.append(f"| {step} | " + " | ".join(row) + " |")
        lines.append("")
    last = str(steps[-1])
    lines += [
        f"## Per task after {last} steps (mean over seeds)",
        "",
        "| task | K | " + " | ".join(args.inits) + " |",
        "|---|---|" + "---|" * len(args.inits),
    ]
    for task in args.tasks:
        for k in args.shots:
            row = [f"{100 * record['per_task'][task][i][str(k)][last]:.0f}" for i in args.inits]
            lines.append(f"| {task} | {k} | " + " | ".join(row) + " |")
    if "unrelated" in args.inits:
        lines += ["", "Unrelated starting instruction (least similar ML45 training task):", ""]
        for task, u in record["unrelated"].items():
            lines.append(f"- {task}: {u['task']} ({u['instruction']!r})")
    lines += ["", provenance_line(record), ""]
    return "\n".join(lines)


def write_results(args: Args, record: dict) -> Path:
    path = check_results_path(results_path(args), args.overwrite)
    charts = plot(args, record["summary"], path)
    record["charts"] = [c.name for c in charts]
    write_json_and_markdown(path, record, markdown(args, record, charts))
    return path


# -------------------------------------------------------------------- main
def disc_target_size(build: dict, policy, text: FrozenTextEncoder) -> int:
    """Values DISC generates per task at the checkpoint's preset, observations and chunk."""
    from disc_modules.policies import build_policy

    disc = build_policy(
        "disc", text, policy.obs_encoder.config, policy.action_dim, policy.horizon,
        build.get("preset", "cpu"),
    )  # fmt: skip
    return disc.spec.num_params


def unrelated_tasks(args: Args, text: FrozenTextEncoder, style: str) -> dict:
    """For each task, the ML45 training task whose instruction is least similar (cosine)."""
    train = metaworld_tasks("ml45_train")
    by_text = {task_instruction(t, style): t for t in train}
    out = {}
    for task in args.tasks:
        instruction = task_instruction(task, style)
        pick = least_similar_instruction(text, instruction, list(by_text))
        out[task] = {"task": by_text[pick], "instruction": pick}
    return out


def main(argv=None) -> dict:
    from tqdm.auto import tqdm

    plain_logs()  # no ANSI colour codes in log files
    started = provenance()
    args = parse_dataclass(Args, argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        build = check_args(args)
        sha = file_sha256(Path(args.checkpoint))
        settings = run_settings(args, sha)
        # settings newer than some runs, at the values those runs computed with
        check_run_settings(
            args.out_dir, settings, {"lora_budget": None, "dp_inference_steps": None}
        )
    except UsageError as err:
        raise SystemExit(f"error: {err}") from None
    style = build.get("instruction_style", "natural")
    text = FrozenTextEncoder.from_config(TextEncoderConfig(model=args.text_model))
    try:
        policy = load_any_policy(args.checkpoint, text).eval()
    except PolicyFileError as err:
        raise SystemExit(f"error: {err}") from None
    if args.dp_inference_steps is not None:
        policy.config.inference_steps = args.dp_inference_steps
    if LORA_INIT in args.inits and args.lora_budget is None:
        args.lora_budget = disc_target_size(build, policy, text)
        print(f"[fewshot] LoRA budget {args.lora_budget:,} (DISC's generated target)", flush=True)
    collect_demos(
        data_dir(args),
        DemoConfig(
            tasks=args.tasks,
            demos_per_task=args.demos_pool,
            env=MetaWorldConfig(obs_mode="state"),
            workers=1,
        ),
        progress=args.progress,
    )
    unrelated = unrelated_tasks(args, text, style)
    evaluator = Evaluator(args, policy, style)
    cell_dir = Path(args.out_dir) / "cells"
    cells: dict[tuple, dict] = {}
    todo = []
    for cell in grid(args):
        path = cell_dir / f"{cell_name(*cell)}.json"
        if path.exists():
            cells[cell] = json.loads(path.read_text())
        else:
            todo.append(cell)
    print(
        f"[fewshot] {len(cells)} of {len(cells) + len(todo)} cells done, {len(todo)} to run",
        flush=True,
    )
    pools: dict[str, tuple] = {}
    bar = tqdm(
        total=len(cells) + len(todo), initial=len(cells), unit="cell", disable=not args.progress
    )
    try:
        for cell in todo:
            task, k, seed, init = cell
            bar.set_description(f"{task} K={k} seed={seed} {init}")
            if task not in pools:
                pools = {task: load_pool(args, task, policy.horizon)}  # one task in RAM at a time
            record = run_cell(args, policy, evaluator, cell, *pools[task], unrelated, settings)
            atomic_write_text(cell_dir / f"{cell_name(*cell)}.json", json.dumps(record))
            cells[cell] = record
            final = record["steps"][str(max(args.steps_at))]["success"]
            bar.set_postfix(
                success=f"{final:.2f}", s=f"{record['adapt_seconds'] + record['eval_seconds']:.0f}"
            )
            bar.update()
    finally:
        bar.close()
        evaluator.close()
    record = {
        **started,
        "benchmark": "Meta-World ML45 test tasks, few-shot adaptation",
        "checkpoint": args.checkpoint,
        "checkpoint_sha256": sha,
        "policy": build.get("policy", "disc"),
        "grid": {
            "tasks": args.tasks,
            "shots": args.shots,
            "seeds": args.seeds,
            "inits": args.inits,
            "steps_at": sorted(args.steps_at),
        },
        "adapt_config": {
            "steps": max(args.steps_at),
            "lr": args.lr,
            "batch_size": args.batch_size,
            "eval_at": sorted(args.steps_at),
            "optimizer": "Adam",
            "loss": "the policy's training loss: torchrl BCLoss l2 on the action chunk, padded "
            "steps masked (Diffusion Policy: its noise-prediction loss)",
            "lora_budget": args.lora_budget if LORA_INIT in args.inits else None,
        },
        "seeds": {
            "adaptation_seeds": args.seeds,
            "demo_subsets": "select_demos: the first K of torch.randperm(pool episodes) drawn "
            "from the seed's 'demos' stream (nested over K for one seed)",
            "demo_configurations": "config_seed(task, attempt, 'demo') = 10000 * task_index + attempt",
            "eval_configurations": "config_seed(task, k, 'eval') = 1000000 + 10000 * task_index + k, "
            f"k in [0, {args.eval_episodes})",
            "random_init": "reset_parameters of the target's layers, seeded from the seed's 'init' stream",
            "batches": "torch.randperm(N)[:batch] from the seed's 'batches' stream",
        },
        "unrelated": unrelated,
        "args": asdict(args),
        "settings": settings,
        **summarize_cells(args, cells),
        "seconds": {
            "adapt": sum(c["adapt_seconds"] for c in cells.values()),
            "eval": sum(c["eval_seconds"] for c in cells.values()),
        },
        "cells": [cell_name(*c) for c in grid(args)],
        # per cell and step, each evaluation episode's outcome (configuration k at index k)
        # and the demos adapted on: what recipes/fewshot_compare.py pairs two grids by
        "outcomes": {
            cell_name(*c): {
                "demo_configuration_seeds": cells[c]["demo_configuration_seeds"],
                "steps": {step: v["outcomes"] for step, v in cells[c]["steps"].items()},
            }
            for c in grid(args)
        },
    }
    path = write_results(args, record)
    print(path.with_suffix(".md").read_text())
    return record


if __name__ == "__main__":
    main()
