"""ML45 (state) on novel wording: every paraphrase-study policy, pooled over training seeds.

    python recipes/novel_wording_ml45.py --results results/metaworld_ml45_state_novel_wording.json

Reads the cells of the paraphrase study (``recipes/paraphrases_metaworld.py``, one summary
per training seed, plus the ``cpu_g4`` T = 1 summary) and tabulates, per policy and
training (canonical only, or the 50 paraphrases per task): success on canonical
instructions, on the same-style held-out paraphrases, and on the novel strings that differ
from training by construction (``disc_modules/experiments/data/novel_wording.py``); the novel-minus-
canonical gap and WIN-only DISC minus the policy on novel wording, each paired on the same
configurations seed by seed; success per novel category; and a bar plot. Cells not run
yet are left out (the table names the seeds behind each number). Nothing is run here:
the cells come from ``python recipes/paraphrases_metaworld.py ... --trainings ...``.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from paraphrases_pooled import NAMES, TRAINED_LABEL  # noqa: E402

from disc_modules.experiments.cli import arg, parse_dataclass  # noqa: E402
from disc_modules.experiments.data.novel_wording import CATEGORIES, category_success  # noqa: E402
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.stats import paired_seeds_difference, pooled_interval  # noqa: E402
from disc_modules.guards import atomic_write_text  # noqa: E402

EVALUATIONS = ("canonical", "heldout", "novel")
#: the paraphrase study's trainings, paraphrase-trained first; labels and policy names as
#: the pooled paraphrase table writes them
TRAININGS = ("train", "canonical")
REFERENCE = "win_only"


@dataclass
class Args:
    """Pool the paraphrase study's novel-wording cells over seeds; write a table and a plot."""

    summaries: list[str] = arg(
        lambda: [
            "results/metaworld_ml45_state_paraphrases.json",
            "results/metaworld_ml45_state_paraphrases_seed1.json",
            "results/metaworld_ml45_state_paraphrases_seed2.json",
            "results/metaworld_ml45_state_paraphrases_g4.json",
        ],
        "paraphrase-study summaries (one per training seed and preset)",
    )
    variants: list[str] = arg(lambda: list(NAMES), f"policies, from {list(NAMES)}")
    results: str = arg(
        "results/metaworld_ml45_state_novel_wording.json",
        "summary JSON (a .md and a .png are written beside)",
    )
    overwrite: bool = arg(False, "replace an existing --results")
    threads: int | None = arg(None, "torch CPU threads for the bootstrap (default: all cores)")


def _cell_file(summary: Path, variant: str, trained: str, evaluated: str, cells: dict) -> Path:
    """Where a cell's record is: the summary names canonical and held-out cells (some
    were reused from other studies); novel cells sit where the runner writes them."""
    named = (cells.get(f"{trained}/{evaluated}") or {}).get("results_file")
    if named:
        return Path(named)
    stem = f"{variant}_trained_{'paraphrases' if trained == 'train' else 'canonical'}"
    return (
        summary.with_suffix("")
        / f"{stem}{'' if evaluated == 'canonical' else '_' + evaluated}.json"
    )


def collect(summaries: list[str], variants: list[str]) -> dict:
    """``{(variant, trained): {seed: {evaluated: record}}}`` for the cells that exist."""
    found: dict = {}
    for name in summaries:
        summary = Path(name)
        doc = json.loads(summary.read_text())
        seed = doc["seeds"]["train_seed"]
        for variant, entry in doc["variants"].items():
            if variant not in variants:
                continue
            for trained in TRAININGS:
                records = {}
                for evaluated in EVALUATIONS:
                    path = _cell_file(summary, variant, trained, evaluated, entry["cells"])
                    if path.exists():
                        records[evaluated] = json.loads(path.read_text())
                        records[evaluated]["_file"] = str(path)
                if "novel" in records and "canonical" in records:
                    found.setdefault((variant, trained), {})[seed] = records
    return found


def _pct(x: dict) -> str:
    return f"{100 * x['mean']:.1f} [{100 * x['ci95'][0]:.1f}, {100 * x['ci95'][1]:.1f}]"


def _signed(d: dict | None) -> str:
    if d is None:
        return "-"
    text = f"{100 * d['difference']:+.1f} [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}]"
    return f"**{text}**" if d["ci95"][0] > 0 or d["ci95"][1] < 0 else text


def summarise(found: dict) -> dict:
    """Pooled success per evaluation, paired gaps, per-category success, per (policy, training)."""
    out = {}
    for (variant, trained), by_seed in found.items():
        seeds = sorted(by_seed)
        entry = {"seeds": seeds}
        for evaluated in EVALUATIONS:
            have = [s for s in seeds if evaluated in by_seed[s]]
            if have == seeds:
                entry[evaluated] = pooled_interval([by_seed[s][evaluated] for s in seeds])
        entry["novel_minus_canonical"] = paired_seeds_difference(
            [by_seed[s]["novel"] for s in seeds], [by_seed[s]["canonical"] for s in seeds]
        )
        ref = found.get((REFERENCE, trained), {})
        shared = [s for s in seeds if s in ref]
        if variant != REFERENCE and shared:
            entry["reference_minus_this_on_novel"] = {
                **paired_seeds_difference(
                    [ref[s]["novel"] for s in shared], [by_seed[s]["novel"] for s in shared]
                ),
                "seeds": shared,
            }
        hits = {k: [0, 0] for k in CATEGORIES}
        for s in seeds:
            for k, cell in category_success(by_seed[s]["novel"]).items():
                hits[k][0] += cell["success"] * cell["episodes"]
                hits[k][1] += cell["episodes"]
        entry["novel_by_category"] = {k: h[0] / h[1] for k, h in hits.items()}
        entry["files"] = {
            str(s): {e: by_seed[s][e]["_file"] for e in EVALUATIONS if e in by_seed[s]}
            for s in seeds
        }
        out[f"{variant}/{trained}"] = entry
    return out


def plot(table: dict, variants: list[str], path: Path) -> Path:
    """Grouped bars: canonical, same-style held-out and novel success per policy, one panel
    per training."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [t for t in TRAININGS if any(f"{v}/{t}" in table for v in variants)]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 3.8), sharey=True)
    axes = [axes] if len(panels) == 1 else list(axes)
    colours = {"canonical": "tab:gray", "heldout": "tab:blue", "novel": "tab:red"}
    labels = {"canonical": "canonical", "heldout": "held-out, same style", "novel": "novel wording"}
    for ax, trained in zip(axes, panels):
        names = [v for v in variants if f"{v}/{trained}" in table]
        for i, name in enumerate(names):
            entry = table[f"{name}/{trained}"]
            for j, evaluated in enumerate(EVALUATIONS):
                if evaluated not in entry:
                    continue
                cell = entry[evaluated]
                ax.bar(
                    i + (j - 1) * 0.27,
                    100 * cell["mean"],
                    0.27,
                    color=colours[evaluated],
                    yerr=[
                        [100 * (cell["mean"] - cell["ci95"][0])],
                        [100 * (cell["ci95"][1] - cell["mean"])],
                    ],
                    label=labels[evaluated] if i == 0 else None,
                )
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels([NAMES[n].replace(" (", "\n(") for n in names], fontsize=8)
        ax.set_title(f"trained on {TRAINED_LABEL[trained]}")
        ax.set_ylim(0, 100)
    axes[0].set_ylabel("success (%), seeds pooled")
    axes[0].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> dict:
    started = provenance()
    args = parse_dataclass(Args, argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    unknown = [v for v in args.variants if v not in NAMES]
    if unknown:
        raise SystemExit(f"Unknown variants {unknown}; choose from {list(NAMES)}.")
    out = Path(args.results)
    if out.exists() and not args.overwrite:
        raise SystemExit(f"{out} exists; pass --overwrite to replace it.")
    table = summarise(collect(args.summaries, args.variants))
    rows, category_rows = [], []
    for trained in TRAININGS:
        label = TRAINED_LABEL[trained]
        for v in args.variants:
            e = table.get(f"{v}/{trained}")
            if e is None:
                continue
            cols = [_pct(e[k]) if k in e else "-" for k in EVALUATIONS]
            ref = e.get("reference_minus_this_on_novel")
            rows.append(
                f"| {NAMES[v]} | {label} | {','.join(map(str, e['seeds']))} | {' | '.join(cols)} "
                f"| {_signed(e['novel_minus_canonical'])} | {_signed(ref)} |"
            )
            category_rows.append(
                f"| {NAMES[v]} | {label} | "
                + " | ".join(f"{100 * e['novel_by_category'][k]:.1f}" for k in CATEGORIES)
                + " |"
            )
    figure = plot(table, args.variants, out.with_suffix(".png"))
    record = {**started, "settings": asdict(args), "seeds": "per row (train_seed)", "table": table}
    atomic_write_text(out, json.dumps(record, indent=2))
    md = [
        "# ML45 (state): canonical, same-style held-out and novel wording",
        "",
        "The paraphrase study's policies (DISC `cpu` preset and baselines at its trainable "
        "count, 10,000 steps; DISC `cpu_g4` T = 1 at seed 0), each evaluated on the same 20 "
        "configurations per task (900 episodes) with the canonical instruction, the 10 "
        "same-style held-out paraphrases (string k mod 10 on configuration k) and the 8 novel "
        "strings (k mod 8). Success in % with 95% bootstrap intervals over the episodes of "
        "the seeds named; differences paired on the same configurations, seed by seed, bold "
        "where the interval excludes 0. WIN-only DISC minus the policy is on novel wording, "
        "over the seeds both have.",
        "",
        "| policy | trained on | seeds | canonical | held-out, same style | novel | novel minus "
        "canonical | WIN-only DISC minus it (novel) |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Success on novel wording per category (2 of the 8 strings each: a held-out verb, "
        "held-out object nouns, no imperative (goal state or terse), an added distractor "
        "clause), seeds pooled:",
        "",
        "| policy | trained on | " + " | ".join(CATEGORIES) + " |",
        "|---|---|" + "---|" * len(CATEGORIES),
        *category_rows,
        "",
        f"![canonical, held-out and novel wording]({figure.name})",
        "",
        provenance_line(started),
        "Cell files: the JSON's `files`.",
        "",
    ]
    atomic_write_text(out.with_suffix(".md"), "\n".join(md))
    print("\n".join(md))
    return record


if __name__ == "__main__":
    main()
