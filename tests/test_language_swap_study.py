"""The language-swap study's table: own instruction against the partner's, paired."""

from __future__ import annotations

import json

from disc_modules.experiments.study import RunSpec, Study
from disc_modules.experiments.swap_report import SwapTable, swap_outcomes


def swap_record(own: list[int], partner: list[int]) -> dict:
    """One same-scene pair; both of its tasks score ``own`` told their own task and
    ``partner`` told the other's."""
    pair = ["drawer-open", "drawer-close"]
    per_run = {}
    for task, other in (pair, pair[::-1]):
        per_run[f"{task} <- '{task}'"] = {"outcomes": own}
        per_run[f"{task} <- '{other}'"] = {"outcomes": partner}
    return {"pairs": [pair], "per_run": per_run}


def test_outcomes_are_paired_task_by_task():
    own, partner = swap_outcomes(swap_record([1, 1, 0], [0, 1, 0]))
    assert own == [[[1, 1, 0]], [[1, 1, 0]]] and partner == [[[0, 1, 0]], [[0, 1, 0]]]


def test_the_table_rows_own_partner_and_their_paired_difference(tmp_path, monkeypatch):
    from disc_modules.experiments.study import spec as spec_module
    from disc_modules.experiments.study import study as study_module

    monkeypatch.setattr(spec_module, "ROOT", tmp_path)
    monkeypatch.setattr(study_module, "ROOT", tmp_path)
    monkeypatch.setattr(study_module, "RESULTS", tmp_path / "results")
    cells = (RunSpec("follows", "bc_metaworld"), RunSpec("ignores", "bc_metaworld"))
    study = Study("s", "q?", cells, tables=(
        SwapTable("swap", (("follows it", "follows"), ("reads the scene", "ignores"),
                           ("missing", "zz")), headline="follows it"),
    ))  # fmt: skip
    runs = study.folder / "runs"
    runs.mkdir(parents=True)
    (runs / "follows.json").write_text(json.dumps(swap_record([1] * 10, [0] * 10)))
    (runs / "ignores.json").write_text(json.dumps(swap_record([1] * 10, [1] * 9 + [0])))
    page, summary = study.render(say=lambda *_: None)
    assert (
        "| follows it | 100.0 [100.0, 100.0] | 0.0 [0.0, 0.0] | **-100.0 [-100.0, -100.0]** |"
        in page
    )
    assert "| reads the scene | 100.0 [100.0, 100.0] | 90.0 [" in page
    assert "| missing | not run yet |" in page
    assert "[follows](runs/follows.md)" in page
    assert summary["headline"]["text"].startswith("follows it: own instruction 100.0")
