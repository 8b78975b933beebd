"""Language swap on ML45's same-scene pairs: does the policy follow the instruction or the scene?

    python recipes/language_swap_metaworld.py --checkpoint results/metaworld_ml45_state.safetensors

ML45 has task pairs that share their objects and differ in what to do with them
(drawer-open / drawer-close, door-lock / door-unlock, ...,
:data:`disc_modules.experiments.manifold.SAME_SCENE_PAIRS`); the initial state tells the two
apart. For each pair (A, B) the policy runs in A's env twice on the same
configurations: with A's instruction (the normal evaluation) and with B's
(swapped). Success is A's success flag in both. A policy that follows the
instruction should fail A when told to do B (it does B, or nothing); a policy
that reads the task from the scene succeeds at A whatever it is told.
"Scene-following rate" = A's success under B's instruction, over both directions
of every pair; "instruction-following" would make it near 0.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from disc_modules.experiments.cli import arg, parse_dataclass  # noqa: E402
from disc_modules.experiments.console import plain_logs  # noqa: E402
from disc_modules.experiments.envs.metaworld import config_seed, task_instruction  # noqa: E402
from disc_modules.experiments.envs.torchrl_metaworld import make_torchrl_env  # noqa: E402
from disc_modules.experiments.evaluate import EvalConfig, evaluate_tasks  # noqa: E402
from disc_modules.experiments.manifold import SAME_SCENE_PAIRS  # noqa: E402
from disc_modules.experiments.migrate import load_any_policy  # noqa: E402
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402
from disc_modules.experiments.stats import success_interval  # noqa: E402
from disc_modules.guards import UsageError, check_results_path  # noqa: E402
from disc_modules.io import PolicyFileError, file_sha256  # noqa: E402


@dataclass
class Args:
    """Run each same-scene ML45 task with its own and with its partner's instruction."""

    checkpoint: str = arg(
        "results/metaworld_ml45_state.safetensors", "trained policy (.safetensors)"
    )
    eval_episodes: int = arg(20, "configurations per task and instruction")
    ensemble_decay: float = arg(-0.5, "temporal-ensembling weight exponent (as bc_metaworld.py)")
    threads: int | None = arg(None, "torch CPU threads")
    results: str = arg("runs/language_swap/results.json", "results JSON (a .md is written beside)")
    overwrite: bool = arg(False, "replace an existing results file")
    progress: bool = arg(True, "progress bars")


def _rate(outcomes: list[int]) -> dict:
    return success_interval({"per_task": {"all": {"outcomes": outcomes}}})


def main(argv=None) -> dict:
    plain_logs()
    started = provenance()
    args = parse_dataclass(Args, argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        if args.eval_episodes < 1:
            raise UsageError("--eval-episodes must be >= 1.")
        out = check_results_path(args.results, args.overwrite)
        policy = load_any_policy(args.checkpoint).eval()
    except (UsageError, PolicyFileError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None
    runs = []  # (env task, instruction task)
    for a, b in SAME_SCENE_PAIRS:
        runs += [(a, a), (a, b), (b, b), (b, a)]
    seeds = range(args.eval_episodes)
    env_fns = [
        lambda env_task=e, said=i: make_torchrl_env(
            env_task,
            [config_seed(env_task, k, "eval") for k in seeds],
            instructions=[task_instruction(said)],
        )
        for e, i in runs
    ]
    names = [f"{e} <- '{i}'" for e, i in runs]
    result = evaluate_tasks(
        policy,
        env_fns,
        names,
        EvalConfig(episodes_per_task=args.eval_episodes, ensemble_decay=args.ensemble_decay),
        progress=args.progress,
    )
    per = result["per_task"]
    rows, own, swapped = [], [], []
    for (e, i), name in zip(runs, names, strict=True):
        if e == i:
            continue
        o, s = per[f"{e} <- '{e}'"]["outcomes"], per[name]["outcomes"]
        own += o
        swapped += s
        rows.append(f"| {e} | {i} | {100 * sum(o) / len(o):.0f}% | {100 * sum(s) / len(s):.0f}% |")
    summary = {"own_instruction": _rate(own), "partner_instruction": _rate(swapped)}
    record = {
        **started,
        "checkpoint": str(args.checkpoint),
        "checkpoint_sha256": file_sha256(args.checkpoint),
        "args": asdict(args),
        "seeds": {"eval_configurations": f"config_seed(task, k, 'eval'), k < {args.eval_episodes}"},
        "pairs": [list(p) for p in SAME_SCENE_PAIRS],
        "summary": summary,
        "per_run": per,
        "eval_seconds": result["seconds"],
    }

    def fmt(r):
        return f"{100 * r['mean']:.1f}% [{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}]"

    md = [
        f"# Language swap on ML45's same-scene pairs: {args.checkpoint}",
        "",
        f"Each task of a same-scene pair runs on {args.eval_episodes} evaluation configurations "
        "with its own instruction and with its partner's; success is the env's own task. "
        "A policy that follows the instruction fails when given the partner's; one that "
        "reads the task from the scene does not.",
        "",
        f"- own instruction: **{fmt(summary['own_instruction'])}**",
        f"- partner's instruction (scene-following rate): **{fmt(summary['partner_instruction'])}**",
        "",
        "| env (task done) | instruction given | success, own instruction | success, partner's |",
        "|---|---|---|---|",
        *rows,
        "",
        provenance_line(started),
        "",
    ]
    write_json_and_markdown(out, record, "\n".join(md))
    print("\n".join(md))
    return record


if __name__ == "__main__":
    main()
