"""Pool the paraphrase table over training seeds: one table, one plot, every pair.

    python recipes/paraphrases_pooled.py --summaries \\
        results/metaworld_ml45_state_paraphrases.json \\
        results/metaworld_ml45_state_paraphrases_seed1.json \\
        results/metaworld_ml45_state_paraphrases_seed2.json \\
        --variants win_only film hyperzero hypogen octo dp --reference win_only \\
        --results results/metaworld_ml45_state_paraphrases_pooled.json

Each ``--summaries`` file is the summary ``recipes/paraphrases_metaworld.py`` writes for
one training seed; it names every cell's results file (reused ones included), so the
pooled numbers come from exactly the files each seed's table was made from. Per
variant and cell the episodes of all seeds are pooled (95% bootstrap over them:
:func:`disc_modules.experiments.stats.pooled_interval`); every difference pairs run ``k`` of one
side with run ``k`` of the other on the same configurations
(:func:`disc_modules.experiments.stats.paired_seeds_difference`), the same numbers
``python -m disc_modules.experiments.stats --runs ... --against ...`` gives for those files.

A variant uses the seeds whose summaries hold the cells it needs; the table names
them, so a policy with fewer seeds is visible as such, never silently mixed in.
Bold: an interval of a difference that excludes 0.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from disc_modules.experiments.cli import arg, parse_dataclass
from disc_modules.experiments.provenance import provenance, provenance_line
from disc_modules.experiments.report import write_json_and_markdown
from disc_modules.experiments.stats import excludes_zero, paired_seeds_difference, pooled_interval
from disc_modules.guards import UsageError, check_results_path

__all__ = ["Args", "CELLS", "SeedTables", "main", "plot_pooled"]

#: (trained, evaluated) cells of a paraphrase summary, in table order
CELLS = (
    ("canonical", "canonical"),
    ("canonical", "heldout"),
    ("train", "canonical"),
    ("train", "heldout"),
)
#: training -> its table label
TRAINED_LABEL = {"canonical": "canonical only", "train": "50 paraphrases / task"}
#: readable names of the runner's variants (an unknown variant keeps its own name)
NAMES = {
    "t1": "DISC T = 1",
    "win_only": "DISC WIN only",
    "film": "FiLM",
    "hyperzero": "HyperZero",
    "hypogen": "HyPoGen",
    "octo": "Octo-style",
    "dp": "Diffusion Policy",
}
#: settings every seed's summary must share to be pooled (the seed itself must differ)
SHARED_SETTINGS = ("preset", "steps", "warmup_steps", "eval_episodes", "dp_inference_steps")


@dataclass
class Args:
    """Pool per-seed paraphrase summaries into one table and plot."""

    summaries: list[str] = arg(
        list, "paraphrases_metaworld.py summary JSONs, one per training seed"
    )
    variants: list[str] = arg(
        list, "variants to tabulate, in order (default: those in the first summary)"
    )
    reference: str = arg("win_only", "the variant every other one is paired against")
    results: str = arg(
        "results/metaworld_ml45_state_paraphrases_pooled.json",
        "pooled JSON (a .md and a .png are written beside)",
    )
    overwrite: bool = arg(False, "replace an existing --results")
    threads: int | None = arg(None, "torch CPU threads for the bootstrap (default: all cores)")


class SeedTables:
    """The per-seed summaries, their cells' records read once.

    Args:
        paths: summary JSONs of ``recipes/paraphrases_metaworld.py``, one per seed.

    Raises:
        UsageError: a file is not such a summary, two share a training seed, or they
            differ in a setting that changes the cells (steps, preset, ...).
    """

    def __init__(self, paths: list[str]):
        if not paths:
            raise UsageError("give the per-seed summary JSONs (at least one) to pool.")
        self.summaries = {}
        for path in paths:
            try:
                summary = json.loads(Path(path).read_text())
            except (OSError, json.JSONDecodeError) as err:
                raise UsageError(f"{path}: not a readable JSON summary ({err}).") from None
            if "variants" not in summary or "settings" not in summary:
                raise UsageError(
                    f"{path} is not a recipes/paraphrases_metaworld.py summary (it has no "
                    "'variants' and 'settings'); give the seed's summary, not a cell's file."
                )
            seed = summary["settings"]["seed"]
            if seed in self.summaries:
                raise UsageError(f"{path}: training seed {seed} is given twice.")
            self.summaries[seed] = (path, summary)
        first_path, first = next(iter(self.summaries.values()))
        for path, summary in self.summaries.values():
            for key in SHARED_SETTINGS:
                if key not in summary["settings"] or key not in first["settings"]:
                    continue  # a summary of a runner that predates the option
                mine, theirs = summary["settings"][key], first["settings"][key]
                if mine != theirs:
                    raise UsageError(
                        f"{path} has {key}={mine}, {first_path} {key}={theirs}: seeds of "
                        "different settings do not pool."
                    )
        self._records: dict[str, dict] = {}

    @property
    def seeds(self) -> list[int]:
        return list(self.summaries)

    def cell(self, seed: int, variant: str, trained: str, evaluated: str) -> dict | None:
        """The results record of one cell at one seed (``None``: not run at that seed)."""
        path = self.files(seed, variant, trained, evaluated)
        if path is None:
            return None
        if path not in self._records:
            self._records[path] = json.loads(Path(path).read_text())
        return self._records[path]

    def files(self, seed: int, variant: str, trained: str, evaluated: str) -> str | None:
        """The results file of one cell at one seed (``None``: not run at that seed)."""
        entry = self.summaries[seed][1]["variants"].get(variant)
        cell = entry and entry["cells"].get(f"{trained}/{evaluated}")
        return cell["results_file"] if cell else None

    def seeds_with(self, *needs: tuple[str, tuple[str, str]]) -> list[int]:
        """Seeds at which every ``(variant, (trained, evaluated))`` cell exists."""
        return [s for s in self.seeds if all(self.cell(s, v, *c) for v, c in needs)]


def _pct(interval: dict) -> str:
    lo, hi = interval["ci95"]
    return f"{100 * interval['mean']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _signed(diff: dict | None) -> str:
    if diff is None:
        return "-"
    lo, hi = diff["ci95"]
    text = f"{100 * diff['difference']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
    return f"**{text}**" if excludes_zero(diff["ci95"]) else text


def _seed_list(seeds: list[int]) -> str:
    return ", ".join(str(s) for s in seeds) if seeds else "none"


def _seeds_of(*diffs: dict | None) -> str:
    """The seeds of a row's differences: once if they agree, else per column (``a / b``)."""
    per = [_seed_list(d["seeds"]) if d else "none" for d in diffs]
    return per[0] if len(set(per)) == 1 else " / ".join(per)


def pooled_cells(tables: SeedTables, variant: str) -> dict:
    """Per cell, the pooled success over the seeds that ran it."""
    out = {}
    for cell in CELLS:
        seeds = tables.seeds_with((variant, cell))
        records = [tables.cell(s, variant, *cell) for s in seeds]
        out["/".join(cell)] = {
            "seeds": seeds,
            "files": [tables.files(s, variant, *cell) for s in seeds],
            **(pooled_interval(records) if records else {"mean": None, "ci95": None}),
        }
    return out


def paired(tables: SeedTables, first: tuple[str, tuple], second: tuple[str, tuple]) -> dict | None:
    """``first - second`` (each ``(variant, (trained, evaluated))``), paired seed by seed
    over the seeds at which both cells exist; ``None`` if there are none."""
    seeds = tables.seeds_with(first, second)
    if not seeds:
        return None
    diff = paired_seeds_difference(
        [tables.cell(s, first[0], *first[1]) for s in seeds],
        [tables.cell(s, second[0], *second[1]) for s in seeds],
    )
    return {
        **diff,
        "seeds": seeds,
        "files": [
            [tables.files(s, first[0], *first[1]) for s in seeds],
            [tables.files(s, second[0], *second[1]) for s in seeds],
        ],
    }


def plot_pooled(variants: dict[str, dict], path: Path) -> Path:
    """Two panels (canonical-only / paraphrase training): per variant, success on
    canonical instructions and on held-out wording, pooled over seeds, 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(variants)
    fig, axes = plt.subplots(1, 2, figsize=(2.0 + 1.5 * len(names), 3.4), sharey=True)
    for ax, trained in zip(axes, ("canonical", "train")):
        for offset, evaluated, colour, label in (
            (-0.2, "canonical", "0.7", "canonical instruction"),
            (0.2, "heldout", "tab:blue", "held-out wording"),
        ):
            for x, name in enumerate(names):
                cell = variants[name]["cells"][f"{trained}/{evaluated}"]
                if cell["mean"] is None:
                    continue
                mean, (lo, hi) = 100 * cell["mean"], [100 * v for v in cell["ci95"]]
                ax.bar(x + offset, mean, 0.4, color=colour, label=label if x == 0 else None)
                ax.errorbar(
                    x + offset, mean, yerr=[[mean - lo], [hi - mean]], fmt="none",
                    color="black", capsize=3, lw=1,
                )  # fmt: skip
                ax.text(x + offset, hi + 1.5, f"{mean:.0f}", ha="center", fontsize=7)
        ticks = []
        for name in names:  # a policy pooled over fewer seeds than the others says so
            seeds = variants[name]["cells"][f"{trained}/heldout"]["seeds"]
            ticks.append(f"{NAMES.get(name, name)}\n(seeds {_seed_list(seeds)})")
        ax.set_xticks(range(len(names)), ticks, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"trained on: {TRAINED_LABEL[trained]}", fontsize=9)
        ax.set_ylim(0, 108)
    axes[0].set_ylabel("success (%), seeds pooled")
    axes[0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> dict:
    args = parse_dataclass(Args, argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        out = check_results_path(args.results, args.overwrite)
        tables = SeedTables(args.summaries)
    except UsageError as err:
        raise SystemExit(f"error: {err}") from None
    first = next(iter(tables.summaries.values()))[1]
    variants = args.variants or list(first["variants"])
    known = {v for _, s in tables.summaries.values() for v in s["variants"]}
    unknown = [v for v in [*variants, args.reference] if v not in known]
    if unknown:
        raise SystemExit(f"error: no summary holds variants {unknown}; they hold {sorted(known)}.")
    record = {**provenance(), "settings": asdict(args), "seeds": tables.seeds, "variants": {}}
    rows, pairs = [], []
    for variant in variants:
        cells = pooled_cells(tables, variant)
        entry = {"cells": cells}
        for trained in ("canonical", "train"):
            gap = paired(tables, (variant, (trained, "heldout")), (variant, (trained, "canonical")))
            entry[f"heldout_minus_canonical_trained_{trained}"] = gap
            canonical, heldout = cells[f"{trained}/canonical"], cells[f"{trained}/heldout"]
            rows.append(
                f"| {NAMES.get(variant, variant)} | {TRAINED_LABEL[trained]} | "
                f"{_pct(canonical) if canonical['mean'] is not None else '-'} | "
                f"{_pct(heldout) if heldout['mean'] is not None else '-'} | {_signed(gap)} | "
                f"{_seed_list(gap['seeds'] if gap else heldout['seeds'])} |"
            )
        entry["paraphrase_gain_heldout"] = paired(
            tables, (variant, ("train", "heldout")), (variant, ("canonical", "heldout"))
        )
        entry["paraphrase_gain_canonical"] = paired(
            tables, (variant, ("train", "canonical")), (variant, ("canonical", "canonical"))
        )
        if variant != args.reference:
            entry[f"{args.reference}_minus_this"] = {
                "/".join(cell): paired(tables, (args.reference, cell), (variant, cell))
                for cell in (("train", "heldout"), ("train", "canonical"), ("canonical", "heldout"))
            }
            vs = entry[f"{args.reference}_minus_this"]
            pairs.append(
                f"| {NAMES.get(variant, variant)} | {_signed(vs['train/heldout'])} | "
                f"{_signed(vs['train/canonical'])} | {_signed(vs['canonical/heldout'])} | "
                f"{_seeds_of(vs['train/heldout'], vs['train/canonical'], vs['canonical/heldout'])} |"
            )
        record["variants"][variant] = entry
    gains = [
        f"| {NAMES.get(v, v)} | {_signed(e['paraphrase_gain_heldout'])} | "
        f"{_signed(e['paraphrase_gain_canonical'])} | "
        f"{_seeds_of(e['paraphrase_gain_heldout'], e['paraphrase_gain_canonical'])} |"
        for v, e in record["variants"].items()
    ]
    settings = first["settings"]
    reference = NAMES.get(args.reference, args.reference)
    md = [
        "# Meta-World ML45 (state): paraphrased instructions, training seeds pooled",
        "",
        f"`{settings['preset']}` preset, baselines at DISC's trainable count, {settings['steps']} "
        f"steps x 256, {settings['eval_episodes']} configurations per task; training seeds "
        f"{_seed_list(tables.seeds)} (each row names those it pools). Success in % with a 95% "
        "bootstrap interval over the pooled episodes; differences pair each seed's runs on the "
        "same configurations. Bold: an interval of a difference that excludes 0.",
        "",
        "| policy | trained on | canonical | held-out | held-out - canonical | seeds |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
        "What paraphrase training changes (50 paraphrases / task minus canonical only):",
        "",
        "| policy | on held-out wording | on canonical instructions | seeds |",
        "|---|---|---|---|",
        *gains,
        "",
        f"{reference} minus each policy, paired seed by seed:",
        "",
        "| policy | held-out, paraphrase-trained | canonical, paraphrase-trained "
        "| held-out, canonical-only | seeds (per column where they differ) |",
        "|---|---|---|---|---|",
        *pairs,
        "",
        f"![pooled success](./{out.with_suffix('.png').name})",
        "",
        "Seeds' summaries: "
        + "; ".join(f"{s}: {p}" for s, (p, _) in tables.summaries.items())
        + ". Every cell's files are in the JSON.",
        "",
        provenance_line(record),
        "",
    ]
    text = "\n".join(md)
    write_json_and_markdown(out, record, text)
    plot_pooled(record["variants"], out.with_suffix(".png"))
    print(text)
    return record


if __name__ == "__main__":
    main()
