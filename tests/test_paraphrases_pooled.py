"""recipes/paraphrases_pooled.py: per-seed paraphrase summaries pooled into one table."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from disc_modules.experiments.stats import paired_seeds_difference, pooled_interval

ROOT = Path(__file__).resolve().parent.parent


def _pooled():
    spec = importlib.util.spec_from_file_location(
        "_test_pooled", ROOT / "recipes/paraphrases_pooled.py"
    )
    module = sys.modules[spec.name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _cell(path: Path, seed: int, outcomes: list[int]) -> dict:
    record = {
        "per_task": {"reach": {"outcomes": outcomes[:4]}, "push": {"outcomes": outcomes[4:]}},
        "seeds": {"train_seed": seed, "eval_configurations": "k in [0, 4)"},
        "overall": sum(outcomes) / len(outcomes),
    }
    path.write_text(json.dumps(record))
    return record


def _summary(tmp: Path, seed: int, cells: dict[str, dict[str, list[int]]], steps=10_000) -> Path:
    """A runner summary of one seed: ``cells[variant][trained/evaluated] = outcomes``."""
    variants = {}
    for variant, by_cell in cells.items():
        variants[variant] = {"cells": {}}
        for name, outcomes in by_cell.items():
            path = tmp / f"s{seed}_{variant}_{name.replace('/', '_')}.json"
            _cell(path, seed, outcomes)
            variants[variant]["cells"][name] = {"results_file": str(path)}
        for name in (
            "canonical/canonical",
            "canonical/heldout",
            "train/canonical",
            "train/heldout",
        ):
            variants[variant]["cells"].setdefault(name, None)  # not run at this seed
    settings = {"seed": seed, "preset": "cpu", "steps": steps, "eval_episodes": 4}
    out = tmp / f"summary_seed{seed}.json"
    out.write_text(json.dumps({"settings": settings, "variants": variants}))
    return out


FULL = ("canonical/canonical", "canonical/heldout", "train/canonical", "train/heldout")


def _outcomes(seed: int, shift: int) -> list[int]:
    return [int((seed + shift + k) % 3 != 0) for k in range(8)]


def test_pooled_cells_and_pairs_are_the_stats_of_the_named_files(tmp_path):
    pooled = _pooled()
    summaries = []
    for seed in (0, 1):
        cells = {"win_only": {c: _outcomes(seed, i) for i, c in enumerate(FULL)}}
        if seed == 0:  # octo ran at seed 0 only
            cells["octo"] = {c: _outcomes(seed, i + 1) for i, c in enumerate(FULL)}
        summaries.append(_summary(tmp_path, seed, cells))
    out = tmp_path / "pooled.json"
    argv = ["--summaries", *map(str, summaries), "--variants", "win_only", "octo"]
    record = pooled.main([*argv, "--results", str(out)])

    def rec(seed, variant, cell):
        return json.loads(
            (tmp_path / f"s{seed}_{variant}_{cell.replace('/', '_')}.json").read_text()
        )

    win = record["variants"]["win_only"]
    cell = win["cells"]["train/heldout"]
    assert cell["seeds"] == [0, 1]
    assert cell["mean"] == pytest.approx(
        pooled_interval([rec(0, "win_only", "train/heldout"), rec(1, "win_only", "train/heldout")])[
            "mean"
        ]
    )
    gap = win["heldout_minus_canonical_trained_train"]
    want = paired_seeds_difference(
        [rec(s, "win_only", "train/heldout") for s in (0, 1)],
        [rec(s, "win_only", "train/canonical") for s in (0, 1)],
    )
    assert gap["difference"] == pytest.approx(want["difference"]) and gap["seeds"] == [0, 1]
    # octo exists at seed 0 only: its cells and its pairs with DISC use seed 0 alone
    octo = record["variants"]["octo"]
    assert octo["cells"]["canonical/heldout"]["seeds"] == [0]
    vs = octo["win_only_minus_this"]["train/heldout"]
    assert vs["seeds"] == [0]
    one = paired_seeds_difference(
        [rec(0, "win_only", "train/heldout")], [rec(0, "octo", "train/heldout")]
    )
    assert vs["difference"] == pytest.approx(one["difference"])
    md = out.with_suffix(".md").read_text()
    assert "| Octo-style | canonical only |" in md and "| 0 |" in md
    # a row's seeds are named once where its columns agree, per column where they differ
    assert pooled._seeds_of({"seeds": [0, 1]}, {"seeds": [0, 1]}) == "0, 1"
    assert pooled._seeds_of({"seeds": [0]}, None, {"seeds": [0, 1]}) == "0 / none / 0, 1"
    assert out.with_suffix(".png").stat().st_size > 0
    with pytest.raises(SystemExit, match="already exists"):  # a result is not replaced unasked
        pooled.main([*argv, "--results", str(out)])


def test_summaries_that_do_not_pool_are_refused(tmp_path):
    pooled = _pooled()
    cells = {"win_only": {c: _outcomes(0, i) for i, c in enumerate(FULL)}}
    zero = _summary(tmp_path, 0, cells)
    results = ["--results", str(tmp_path / "p.json")]
    with pytest.raises(SystemExit, match="given twice"):
        pooled.main(["--summaries", str(zero), str(zero), *results])
    other = _summary(tmp_path, 1, cells, steps=3000)
    with pytest.raises(SystemExit, match="steps=3000"):
        pooled.main(["--summaries", str(zero), str(other), *results])
    a_cell = tmp_path / "s0_win_only_train_heldout.json"
    with pytest.raises(SystemExit, match="not a recipes/paraphrases_metaworld.py summary"):
        pooled.main(["--summaries", str(a_cell), *results])
    with pytest.raises(SystemExit, match="no summary holds variants"):
        pooled.main(["--summaries", str(zero), "--variants", "film", *results])
