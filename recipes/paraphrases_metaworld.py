"""Paraphrase robustness on ML45 (state): canonical vs held-out instructions, with and without
paraphrase training.

    python recipes/paraphrases_metaworld.py --variants win_only --threads 1      # ~1 h on 2 cores
    python recipes/paraphrases_metaworld.py --table-only \\
        --reuse t1/canonical/canonical=results/metaworld_ml45_state.json \\
                t1/canonical/heldout=results/metaworld_ml45_state_heldout.json
    python recipes/paraphrases_metaworld.py --variants film --threads 1 \
        --reuse film/canonical/canonical=results/metaworld_ml45_state_compare_main/film.json

For each variant (``t1``: the default DISC; ``win_only``: the WIN alone; ``film``,
``hyperzero``, ``hypogen``, ``octo``, ``dp``: baselines at DISC's trainable count) four cells,
each one ``recipes/bc_metaworld.py`` run (own subprocess, same demos, seed, steps and
evaluation configurations). Diffusion Policy samples with ``--dp-inference-steps`` DDIM steps
(10, as in the main comparison). At one thread a cell trains and evaluates in about 16 min
(FiLM, HyperZero), 27 min (DISC, HyPoGen), 70 min (Octo-style) or 90 min (Diffusion Policy):

=========================  ======================  ==============================
cell                       trained on              evaluated on
=========================  ======================  ==============================
``V/canonical/canonical``  canonical instructions  canonical
``V/canonical/heldout``    canonical instructions  the 10 held-out paraphrases
``V/train/canonical``      50 paraphrases / task   canonical
``V/train/heldout``        50 paraphrases / task   the 10 held-out paraphrases
``V/T/novel``              either                  the 8 novel strings per task
=========================  ======================  ==============================

The novel strings differ from training by construction (held-out templates, verbs and
nouns; ``disc_modules/experiments/data/novel_wording.py``); the table also gives their success per
category (verb, object noun, structure, added clause). A held-out or novel cell evaluates its training cell's exported policy (``--eval-only``); for a
``--reuse``d training cell, the policy file that run recorded.
The table gives success with a 95% bootstrap interval over the 900 episodes and
paired differences on the shared configurations: held-out minus canonical for each
training (the paper's goal: within 3 points with paraphrase training), and
paraphrase training minus canonical training on held-out instructions (what the
augmentation buys). A cell whose results file exists is reused, never rerun.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass
from functools import cache
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from disc_modules.experiments.cli import (  # noqa: E402
    TRAINING_SETTINGS,
    arg,
    parse_dataclass,
    same_recipe_settings,
)
from disc_modules.experiments.console import plain_logs  # noqa: E402
from disc_modules.experiments.data.novel_wording import CATEGORIES, category_success  # noqa: E402
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.records import recorded_policy_file, recorded_preset  # noqa: E402
from disc_modules.experiments.stats import paired_difference, success_interval  # noqa: E402
from disc_modules.guards import atomic_write_text  # noqa: E402
from disc_modules.io import PolicyFileError  # noqa: E402
from disc_modules.presets import runner_device  # noqa: E402

RECIPE = Path(__file__).resolve().parent / "bc_metaworld.py"

#: DISC variant -> bc_metaworld.py flags that define it
DISC_VARIANTS: dict[str, list[str]] = {"t1": [], "win_only": ["--num-steps", "0"]}
#: baselines, each at the width that matches DISC's trainable count
BASELINE_VARIANTS = ("film", "hyperzero", "hypogen", "octo", "dp")
VARIANTS = (*DISC_VARIANTS, *BASELINE_VARIANTS)
TRAININGS = ("canonical", "train")
EVALUATIONS = ("canonical", "heldout", "novel")


@dataclass
class Args:
    """Train and evaluate with and without paraphrases on ML45 (state); tabulate."""

    variants: list[str] = arg(lambda: list(VARIANTS), f"variants, from {list(VARIANTS)}")
    preset: str = arg(
        "cpu",
        "DISC size preset (baselines are matched to it); cpu_g4 is bc_metaworld.py's CPU default",
        choices=["cpu", "cpu_g4", "paper"],
    )
    steps: int = arg(10_000, "training steps (the comparisons' budget; the ML45 default is 20,000)")
    warmup_steps: int = arg(500, "linear warm-up steps")
    eval_episodes: int = arg(20, "evaluation configurations per task")
    dp_inference_steps: int = arg(
        10, "DDIM steps of the dp cells' evaluations (the main comparison's 10; 100 is ~10x slower)"
    )
    eval_envs_per_task: int = arg(
        1,
        "bc_metaworld.py's --eval-envs-per-task for every cell: E configurations of a task "
        "stepped together, the same episodes in fewer, bigger policy calls (pays for Diffusion "
        "Policy, which draws other noise; deterministic policies give the same outcomes)",
    )
    seed: int = arg(0, "training seed")
    threads: int | None = arg(None, "torch CPU threads per run (1 when two jobs share 2 cores)")
    trainings: list[str] = arg(
        lambda: list(TRAININGS),
        f"which trainings' cells to run or reuse, from {list(TRAININGS)} (the table has all)",
    )
    table_only: bool = arg(False, "only tabulate finished cells")
    reuse: list[str] = arg(
        list,
        "VARIANT/TRAINED/EVALUATED=RESULTS.json: take a cell from an earlier bc_metaworld.py run "
        "(e.g. the committed main result for t1/canonical/canonical); a training cell must be "
        "the run that trained its policy, not an --eval-only record",
    )
    out_dir: str = arg("runs/paraphrases", "per-cell logs and checkpoints")
    results: str = arg(
        "results/metaworld_ml45_state_paraphrases.json", "summary JSON (a .md is written beside)"
    )


@cache
def variant_flags(variant: str, preset: str = "cpu") -> tuple[str, ...]:
    """The ``bc_metaworld.py`` flags of a variant (a baseline: its matched width)."""
    if variant in DISC_VARIANTS:
        return tuple(DISC_VARIANTS[variant])
    from disc_modules.policies import matched_sizes

    width, _ = matched_sizes(preset, "metaworld_state")[variant]
    return ("--policy", variant, "--width", str(width))


def _reused(args: Args) -> dict[str, str]:
    return dict(item.split("=", 1) for item in args.reuse)


def trained_policy(args: Args, variant: str, trained: str) -> Path:
    """The policy file a held-out or novel cell evaluates: the one that its training cell
    (``--reuse``d, or the results file at its place) recorded, found by SHA-256 among the
    committed copies when the recorded path is gone; else where that cell will write it."""
    reused = _reused(args).get(f"{variant}/{trained}/canonical")
    if reused:
        record = json.loads(Path(reused).read_text())
        try:
            return recorded_policy_file(record, reused)
        except PolicyFileError as err:
            raise SystemExit(
                f"--reuse {variant}/{trained}/canonical={reused}: {err} The held-out cell would "
                f"evaluate another policy or none; reuse {variant}/{trained}/heldout as well, "
                "or drop the reuse to train here."
            ) from None
    trained_cell = cell_path(args, variant, trained, "canonical")
    if trained_cell.exists():  # the file that cell's run exported (or a committed copy of it)
        try:
            return recorded_policy_file(json.loads(trained_cell.read_text()), trained_cell)
        except PolicyFileError as err:
            raise SystemExit(
                f"{variant}/{trained}/canonical ({trained_cell}): {err} Its evaluations on "
                "other wording would evaluate another policy or none."
            ) from None
    out_dir = Path(args.out_dir) / (variant if trained == "train" else f"{variant}_canonical")
    return out_dir / "policy.safetensors"


def cell_path(args: Args, variant: str, trained: str, evaluated: str) -> Path:
    """Where a cell's results file goes (the training cell: its canonical evaluation)."""
    name = f"{variant}_trained_{'paraphrases' if trained == 'train' else 'canonical'}"
    return (
        Path(args.results).with_suffix("")
        / f"{name}{'' if evaluated == 'canonical' else '_' + evaluated}.json"
    )


def cell_command(args: Args, variant: str, trained: str, evaluated: str) -> list[str]:
    """The ``bc_metaworld.py`` arguments of one cell."""
    out_dir = Path(args.out_dir) / (variant if trained == "train" else f"{variant}_canonical")
    cmd = [
        "--preset", args.preset, "--device", runner_device(args.preset),
        "--eval-episodes", str(args.eval_episodes),
        "--no-progress",
        "--results", str(cell_path(args, variant, trained, evaluated)),
    ]  # fmt: skip
    if evaluated != "canonical":  # the training cell's exported policy on other strings
        cmd += ["--eval-only", "--checkpoint", str(trained_policy(args, variant, trained))]
        cmd += ["--instructions", evaluated, "--out-dir", str(out_dir / evaluated)]
    else:
        cmd += ["--steps", str(args.steps), "--warmup-steps", str(args.warmup_steps)]
        cmd += [
            "--seed",
            str(args.seed),
            "--out-dir",
            str(out_dir),
            *variant_flags(variant, args.preset),
        ]
        if trained == "train":
            cmd += ["--paraphrases", "train"]
    if variant == "dp":  # every dp cell samples alike, so its evaluations pair
        cmd += ["--dp-inference-steps", str(args.dp_inference_steps)]
    if args.eval_envs_per_task != 1:
        cmd += ["--eval-envs-per-task", str(args.eval_envs_per_task)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    return cmd


#: bc_metaworld.py settings a reused cell may differ in: paths, speed (envs stepped
#: together: the same configurations), the device (the preset it resolves to is
#: compared), the policy file an evaluation read, and the two axes the cell names itself
#: (checked above)
REUSE_SKIP = (
    "threads", "device", "progress", "out_dir", "results", "overwrite", "logger", "videos",
    "video_tasks", "checkpoint_every", "checkpoint", "eval_only", "paraphrases", "instructions",
    "eval_envs_per_task",
)  # fmt: skip


def run_cell(args: Args, variant: str, trained: str, evaluated: str) -> dict | None:
    """A cell's results record: reused, existing, or run now (``None``: not run: table only,
    or a training left out of ``--trainings``)."""
    name = f"{variant}/{trained}/{evaluated}"
    reuse = _reused(args)
    if name in reuse:
        record = json.loads(Path(reuse[name]).read_text())
        run = record["args"]  # options a record lacks predate them: their defaults
        found = (run.get("paraphrases", "none"), run.get("instructions", "canonical"))
        if found != ("train" if trained == "train" else "none", evaluated):
            raise SystemExit(
                f"--reuse {name}={reuse[name]} was trained with paraphrases={found[0]} and "
                f"evaluated on {found[1]} instructions: not that cell."
            )
        if evaluated == "canonical" and run.get("eval_only"):
            # an --eval-only record's training options are the defaults it was launched with,
            # not how its policy was trained: comparing them would pass or fail by chance
            raise SystemExit(
                f"--reuse {name}={reuse[name]} is an --eval-only record (of "
                f"{run.get('checkpoint')}): it says nothing of how that policy was trained. "
                "Reuse the results file of the run that trained it, or drop the reuse to "
                "train the cell here."
            )
        cmd = cell_command(args, variant, trained, evaluated)
        run = {**run, "preset": recorded_preset(record)}
        # a held-out cell is an --eval-only of a policy file: how that file was trained is not its
        # setting
        skip = REUSE_SKIP + (TRAINING_SETTINGS if evaluated != "canonical" else ())
        if not same_recipe_settings(RECIPE, run, cmd, skip):
            raise SystemExit(
                f"--reuse {name}={reuse[name]} was run with other settings than this cell "
                f"(policy, width, steps, seed, ...): compare its 'args' with "
                f"python {RECIPE.name} {' '.join(cmd)}."
            )
        return {**record, "reused_from": reuse[name]}
    path = cell_path(args, variant, trained, evaluated)
    if path.exists():
        return json.loads(path.read_text())
    if args.table_only or trained not in args.trainings:
        return None
    cmd = cell_command(args, variant, trained, evaluated)
    log = Path(args.out_dir) / f"{cell_path(args, variant, trained, evaluated).stem}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"[paraphrases] {name}: python {RECIPE.name} {' '.join(cmd)} (log: {log})", flush=True)
    with open(log, "a") as out:
        done = subprocess.run([sys.executable, str(RECIPE), *cmd], stdout=out, stderr=out)
    if done.returncode != 0:
        raise SystemExit(f"{name} failed with exit code {done.returncode}; see {log}.")
    return json.loads(path.read_text())


def _pct(rec: dict) -> str:
    ci = success_interval(rec)["ci95"]
    return f"{100 * rec['overall']:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def _diff(a: dict | None, b: dict | None) -> tuple[str, dict | None]:
    if a is None or b is None:
        return "-", None
    d = paired_difference(a, b)
    return f"{100 * d['difference']:+.1f} [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}]", d


def main(argv=None) -> dict:
    plain_logs()  # no ANSI colour codes in log files
    started = provenance()
    args = parse_dataclass(Args, argv)
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"Unknown variants {unknown}; choose from {list(VARIANTS)}.")
    unknown = [t for t in args.trainings if t not in TRAININGS]
    if unknown:
        raise SystemExit(f"Unknown trainings {unknown}; choose from {list(TRAININGS)}.")
    cells, rows, category_rows, summary = {}, [], [], {}
    for variant in args.variants:
        for trained in TRAININGS:
            for evaluated in EVALUATIONS:
                cells[variant, trained, evaluated] = run_cell(args, variant, trained, evaluated)
        c = {k[1:]: v for k, v in cells.items() if k[0] == variant}
        entry = {}
        for trained in TRAININGS:
            gap, paired = _diff(c[trained, "heldout"], c[trained, "canonical"])
            entry[f"heldout_minus_canonical_trained_{trained}"] = paired
            novel_gap, paired = _diff(c[trained, "novel"], c[trained, "canonical"])
            entry[f"novel_minus_canonical_trained_{trained}"] = paired
            cols = [_pct(c[trained, e]) if c[trained, e] else "-" for e in EVALUATIONS]
            label = "50 paraphrases / task" if trained == "train" else "canonical only"
            rows.append(f"| {variant} | {label} | {' | '.join(cols)} | {gap} | {novel_gap} |")
            if c[trained, "novel"] is not None:
                by_category = category_success(c[trained, "novel"])
                entry[f"novel_by_category_trained_{trained}"] = by_category
                category_rows.append(
                    f"| {variant} | {label} | "
                    + " | ".join(f"{100 * by_category[k]['success']:.1f}" for k in CATEGORIES)
                    + " |"
                )
        buys, paired = _diff(c["train", "heldout"], c["canonical", "heldout"])
        entry["paraphrase_training_gain_on_heldout"] = paired
        entry["cells"] = {
            f"{t}/{e}": (
                None
                if c[t, e] is None
                else {
                    "overall": c[t, e]["overall"],
                    "ci95": success_interval(c[t, e])["ci95"],
                    "results_file": c[t, e].get("reused_from", str(cell_path(args, variant, t, e))),
                    "command": c[t, e]["command"],
                    "git_commit": c[t, e]["git_commit"],
                }
            )
            for t in TRAININGS
            for e in EVALUATIONS
        }
        rows.append(f"| {variant} | paraphrase training gain on held-out | | {buys} | | | |")
        summary[variant] = entry
    out = Path(args.results)
    record = {**started, "settings": asdict(args), "seeds": {"train_seed": args.seed}}
    record["variants"] = summary
    atomic_write_text(out, json.dumps(record, indent=2))
    md = [
        "# Meta-World ML45 (state): paraphrased instructions",
        "",
        f"DISC `{args.preset}` preset and baselines at its trainable count, {args.steps} steps x 256, "
        f"seed {args.seed}, 45 x 100 demos, "
        f"{args.eval_episodes} novel configurations per task, temporal ensembling. Success in % "
        "with a 95% bootstrap interval over the 900 episodes (one training seed: evaluation "
        "noise only); differences are paired on the same configurations. Held-out: 10 "
        "paraphrases per task never seen in training, episode k uses string k mod 10 "
        "(`disc_modules/experiments/data/metaworld_paraphrases.json`). `-`: not run yet."
        + (
            f" Diffusion Policy samples with {args.dp_inference_steps} DDIM steps."
            if "dp" in args.variants
            else ""
        ),
        "",
        "| variant | trained on | canonical | held-out | novel | held-out minus canonical "
        "| novel minus canonical |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Novel wording: 8 strings per task that differ from training by construction (held-out "
        "templates, verbs and nouns; `disc_modules/experiments/data/novel_wording.py`), two per category; "
        "success in % per category (225 episodes each):",
        "",
        "| variant | trained on | " + " | ".join(CATEGORIES) + " |",
        "|---|---|" + "---|" * len(CATEGORIES),
        *category_rows,
        "",
        provenance_line(started),
        f"Per-cell commands and per-task results: `{out.with_suffix('')}/` and the files the "
        "JSON names.",
        "",
    ]
    atomic_write_text(out.with_suffix(".md"), "\n".join(md))
    print("\n".join(md))
    return record


if __name__ == "__main__":
    main()
