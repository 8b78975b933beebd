"""The study runner: run specs, the one reuse rule, run_or_reuse, the study pages.

A fake recipe (a dataclass of settings that writes a results record the way the real
recipes do) stands in for bc_metaworld, so a run takes a second.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from disc_modules.experiments.studies import STUDIES, load_study
from disc_modules.experiments.study import RunSpec, SpecError, Study, run_or_reuse, spec
from disc_modules.experiments.study.study import Comparison

ROOT = Path(__file__).resolve().parent.parent

FAKE_RECIPE = """
import json, sys
from dataclasses import asdict, dataclass
from pathlib import Path
from disc_modules.experiments.cli import arg, parse_dataclass


@dataclass
class Args:
    steps: int = arg(100, "training steps")
    seed: int = arg(0, "seed")
    threads: int = arg(1, "threads")
    device: str = arg("cpu", "device")
    eval_only: bool = arg(False, "evaluate only")
    checkpoint: str | None = arg(None, "policy file")
    out_dir: str = arg("runs/fake", "outputs")
    results: str = arg("r.json", "results")
    overwrite: bool = arg(False, "replace")


def main():
    args = parse_dataclass(Args, sys.argv[1:])
    if args.seed < 0:
        sys.exit("a negative seed")  # a recipe that fails
    out = Path(args.results)
    if out.exists() and not args.overwrite:
        sys.exit("exists")
    Path(args.out_dir).mkdir(parents=True, exist_ok=True)
    with open(Path(args.out_dir) / "calls", "a") as f:
        f.write("x")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": asdict(args), "checkpoint_sha256": "abc"}))


if __name__ == "__main__":
    main()
"""


@pytest.fixture
def fake(tmp_path, monkeypatch):
    """The fake recipe registered as ``fake``; returns the folder runs write into."""
    recipe = tmp_path / "fake_recipe.py"
    recipe.write_text(FAKE_RECIPE)
    monkeypatch.setitem(spec.RECIPES, "fake", recipe)
    monkeypatch.setattr(spec, "ROOT", tmp_path)
    from disc_modules.experiments.study import run as run_module

    monkeypatch.setattr(run_module, "ROOT", tmp_path)
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    return tmp_path


def _quiet(*_):
    pass


def test_a_spec_names_an_unknown_recipe_or_setting(fake):
    with pytest.raises(SpecError, match="unknown recipe 'nope'"):
        RunSpec("a", "nope")
    with pytest.raises(SpecError, match="fake has no setting 'stpes'"):
        RunSpec("a", "fake", {"stpes": 3})


def test_only_result_settings_decide_reuse(fake):
    cell = RunSpec("a", "fake", {"steps": 5, "seed": 1, "threads": 2, "out_dir": "x"})
    record = {
        "args": {"steps": 5, "seed": 1, "threads": 8, "out_dir": "elsewhere", "device": "cpu"}
    }
    assert cell.matches(record)  # threads, paths: speed and outputs only
    assert cell.differences({"args": {**record["args"], "seed": 2}}) == ["seed: 2 there, 1 here"]
    # a setting the record lacks is at its default (the recipe gained it later)
    assert RunSpec("b", "fake", {"steps": 100}).matches({"args": {}})
    assert cell.differences({}) == ["the record holds no settings ('args')"]


def test_a_record_without_a_refinement_count_ran_t1_not_todays_win_only_default():
    """Before the CPU default became WIN only, recipes recorded ``num_steps: None`` for the
    preset's T = 1; such a record is not the run a spec at today's default makes."""
    cell = RunSpec("d", "bc_metaworld", {"preset": "cpu_g4", "device": "cpu", "steps": 10})
    record = {"args": {**cell.result_settings(), "num_steps": None}, "policy_revision": 1}
    assert any(d.startswith("num_steps") for d in cell.differences(record))
    assert cell.matches({**record, "args": {**record["args"], "num_steps": 0}})
    t1 = RunSpec("t", "bc_metaworld", {"preset": "cpu_g4", "device": "cpu", "steps": 10,
                                       "num_steps": 1})  # fmt: skip
    assert t1.matches(record)  # the same T = 1 run, named either way
    paper = RunSpec("p", "bc_metaworld", {"preset": "paper", "device": "cpu", "steps": 10})
    assert paper.matches({**record, "args": {**paper.result_settings(), "num_steps": None}})


def test_an_evaluation_is_identified_by_its_policy_file_not_its_training_settings(fake):
    cell = RunSpec("e", "fake", {"eval_only": True, "checkpoint": "p.safetensors"})
    # the recipe records the evaluated file's seed and steps: they do not count
    assert cell.matches({"args": {"eval_only": True, "seed": 7, "steps": 3, "checkpoint": "q"}})


def test_run_or_reuse_runs_once_then_reuses_and_never_overwrites_unasked(fake):
    cell = RunSpec("a", "fake", {"steps": 5, "out_dir": str(fake / "out")})
    path = fake / "results" / "a.json"
    lines = []
    first = run_or_reuse(cell, path, log_dir=fake / "logs", say=lines.append)
    again = run_or_reuse(cell, path, log_dir=fake / "logs", say=lines.append)
    assert first == again and (fake / "out" / "calls").read_text() == "x"  # ran once
    assert any("reused" in line for line in lines)
    other = RunSpec("a", "fake", {"steps": 6, "out_dir": str(fake / "out")})
    with pytest.raises(SpecError, match=r"exists but is another run \(steps: 5 there, 6 here\)"):
        run_or_reuse(other, path, log_dir=fake / "logs", say=_quiet)
    record = run_or_reuse(other, path, log_dir=fake / "logs", overwrite=True, say=_quiet)
    assert record["args"]["steps"] == 6 and (fake / "out" / "calls").read_text() == "xx"


def test_a_dry_run_runs_nothing(fake):
    cell = RunSpec("a", "fake", {"out_dir": str(fake / "out")})
    lines = []
    assert run_or_reuse(cell, fake / "a.json", log_dir=fake, dry_run=True, say=lines.append) is None
    assert "would run: python fake_recipe.py" in lines[0] and not (fake / "out").exists()


def test_an_evaluation_of_a_retrained_policy_is_not_reused(fake):
    cell = RunSpec("e", "fake", {"eval_only": True}, needs=("t",))
    path = fake / "e.json"
    path.write_text(json.dumps({"args": {"eval_only": True}, "checkpoint_sha256": "old"}))
    with pytest.raises(SpecError, match="another policy file than cell 't' trained"):
        run_or_reuse(
            cell, path, log_dir=fake, needed={"t": {"checkpoint_sha256": "new"}}, say=_quiet
        )


def test_a_cell_names_a_policy_file_from_elsewhere_by_its_sha256(fake):
    """A grid that adapts a policy file another study trained: its record counts only if it
    names that file, and the cell does not run on another file or on none."""
    sha = "ab" * 32
    cell = RunSpec("g", "fake", {"checkpoint": "policy.bin"}, policy_sha256=sha)
    record = {"args": {"checkpoint": "elsewhere/policy.bin"}, "checkpoint_sha256": sha}
    assert cell.matches(record)  # wherever the file lay
    other = {**record, "checkpoint_sha256": "cd" * 32}
    assert cell.differences(other) == [
        "checkpoint_sha256: 'cdcdcdcdcdcd...' there, 'abababababab...' here (another policy file)"
    ]
    (fake / "results").mkdir()
    (fake / "results" / "train.json").write_text(json.dumps({"checkpoint_sha256": sha}))
    with pytest.raises(SpecError, match=r"policy.bin is missing.*results/train.json"):
        run_or_reuse(cell, fake / "g.json", log_dir=fake / "logs", say=_quiet)
    (fake / "policy.bin").write_bytes(b"another file")
    with pytest.raises(SpecError, match=r"policy.bin is another file \(SHA-256 "):
        run_or_reuse(cell, fake / "g.json", log_dir=fake / "logs", say=_quiet)
    assert not (fake / "g.json").exists()
    import hashlib

    right = RunSpec("g", "fake", {"checkpoint": "policy.bin"},
                    policy_sha256=hashlib.sha256(b"another file").hexdigest())  # fmt: skip
    assert run_or_reuse(right, fake / "g.json", log_dir=fake / "logs", say=_quiet)


def test_a_failed_cell_stops_the_study_unless_told_to_keep_going(fake, monkeypatch):
    from disc_modules.experiments.study.run import CellFailed

    cells = (
        RunSpec("bad", "fake", {"seed": -1, "out_dir": str(fake / "bad")}),  # the recipe fails
        RunSpec("eval_bad", "fake", {"eval_only": True}, needs=("bad",)),
        RunSpec("good", "fake", {"out_dir": str(fake / "good")}),
    )
    study = Study("s", "q?", cells)
    monkeypatch.setattr(Study, "folder", property(lambda self: fake / "results" / self.name))
    with pytest.raises(CellFailed, match="cell bad failed"):
        study.run(say=_quiet)
    assert not (fake / "good").exists()  # stopped at the first failure
    lines = []
    with pytest.raises(CellFailed, match=r"2 cell\(s\) of s failed or were skipped: bad, eval_bad"):
        study.run(say=lines.append, keep_going=True)
    assert (fake / "good" / "calls").read_text() == "x"  # the independent cell ran
    assert any("skipped: it needs bad, which failed" in line for line in lines)


def test_a_study_checks_its_cells_and_tabulates_what_has_run(fake, monkeypatch):
    with pytest.raises(SpecError, match="needs 'later', which is not an earlier cell"):
        Study("s", "q?", (RunSpec("a", "fake", needs=("later",)), RunSpec("later", "fake")))
    study = Study(
        "s",
        "q?",
        (RunSpec("a", "fake"),),
        (Comparison("c", ("a",), ("a",), ("x", "y")),),
    )
    page, summary = study.render()
    assert "not run yet (2 of 2 records missing)" in page and summary["headline"] is None


def test_the_launcher_hands_the_command_to_submitit(fake):
    pytest.importorskip("submitit")
    cell = RunSpec("a", "fake", {"out_dir": str(fake / "out")})
    record = run_or_reuse(
        cell, fake / "a.json", log_dir=fake / "logs", launcher="submitit", say=_quiet
    )
    assert record["args"]["out_dir"] == str(fake / "out")
    assert (fake / "logs" / "submitit").is_dir()


@pytest.mark.parametrize("name", STUDIES)
def test_the_committed_study_pages_are_what_the_generator_writes(name):
    study = load_study(name)
    page = study.folder / "README.md"
    if not page.is_file():
        pytest.skip(f"{name} not tabulated yet")
    assert page.read_text() == study.render(say=_quiet)[0], (
        f"results/{name}/README.md is stale: run python -m disc_modules.experiments.study table {name}"
    )
    assert (study.folder / "cells.md").read_text() == study.render_cells(), (
        f"results/{name}/cells.md is stale: run python -m disc_modules.experiments.study table {name}"
    )


def test_the_command_names_an_unknown_study():
    done = subprocess.run(
        [sys.executable, "-m", "disc_modules.experiments.study", "run", "nope"],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 2 and "unknown study 'nope'; the studies are:" in done.stderr


def test_the_results_index_is_what_the_generator_writes():
    from disc_modules.experiments.study.study import RESULTS, render_results_index

    expected = render_results_index([load_study(n) for n in STUDIES])
    assert (RESULTS / "README.md").read_text() == expected, (
        "results/README.md is stale: run python -m disc_modules.experiments.study table STUDY"
    )


@pytest.mark.parametrize("name", STUDIES)
def test_a_study_summary_records_how_it_was_made(name):
    path = load_study(name).folder / "summary.json"
    if not path.is_file():
        pytest.skip(f"{name} not tabulated yet")
    summary = json.loads(path.read_text())
    assert summary["command"] == f"python -m disc_modules.experiments.study table {name}"
    for key in ("git_commit", "machine", "utc_time"):
        assert summary[key], key


def test_the_wording_section_pools_category_success_over_seeds(fake, monkeypatch):
    """Episode k of a task used novel string k mod 8: per category, the pooled successes."""
    from disc_modules.experiments.data.novel_wording import novel_categories
    from disc_modules.experiments.study import study as study_module

    monkeypatch.setattr(study_module, "RESULTS", fake / "results")
    monkeypatch.setattr(study_module, "ROOT", fake)
    task = "drawer-open"
    labels = novel_categories(task)  # the category of each of the 8 strings
    study = Study("s", "q?", (RunSpec("a", "fake"), RunSpec("b", "fake")),
                  wording=(("both", ("a", "b")), ("missing", ("a", "zz"))))  # fmt: skip
    for name, outcomes in (("a", [1] * 8), ("b", [int(c == "noun") for c in labels])):
        path = study.record_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        record = {"instructions": {"evaluated_on": "novel"},
                  "per_task": {task: {"outcomes": outcomes}}}  # fmt: skip
        path.write_text(json.dumps(record))
    page, _ = study.render(say=_quiet)
    # a: all 8 succeed; b: only the two noun strings -> noun 4/4, every other 2/4
    assert "| both | 2 | 50.0 | 100.0 | 50.0 | 50.0 |" in page
    assert "| missing | not run yet |" in page


def test_the_figure_plots_the_bars_whose_records_exist(fake, monkeypatch):
    from disc_modules.experiments.study import study as study_module

    monkeypatch.setattr(study_module, "RESULTS", fake / "results")
    monkeypatch.setattr(study_module, "ROOT", fake)
    study = Study("s", "q?", (RunSpec("a", "fake"),),
                  bars=(("policy", (("canonical", ("a",)), ("novel", ("zz",)))),))  # fmt: skip
    path = study.record_path("a")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"per_task": {"reach": {"outcomes": [1, 0, 1, 1]}}}))
    out = study.write_figure(fake / "figure.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "![s](figure.png)" in study.render(say=_quiet)[0]


@pytest.mark.parametrize("name", STUDIES)
def test_every_committed_record_is_its_cells_run(name):
    """A spec edit that no longer describes the committed runs is caught here, not by a
    study that reruns (or refuses to overwrite) cells nobody meant to change."""
    from disc_modules.experiments.study.run import reusable_record

    study = load_study(name)
    if not study.cells:
        pytest.skip(f"{name} reads other studies' records; it has no cells")
    records: dict[str, dict] = {}
    checked = 0
    for cell in study.cells:
        record, differences = reusable_record(cell, study.record_path(cell.name), records)
        if record is None:
            assert not differences, f"{cell.name}: {differences}"
            continue
        assert not differences, f"{name}/{cell.name}: {differences}"
        records[cell.name] = record
        checked += 1
    assert checked, f"{name} has no committed record"


def test_the_paraphrase_study_sizes_baselines_to_disc_and_samples_dp_alike():
    from disc_modules.experiments.studies import ml45_paraphrases
    from disc_modules.policies import matched_sizes

    sizes = matched_sizes("cpu", "metaworld_state")
    for variant, settings in ml45_paraphrases.VARIANTS.items():
        if "width" in settings:
            assert settings["width"] == sizes[settings["policy"]][0], variant
    dp_cells = [c for c in ml45_paraphrases.STUDY.cells if c.name.startswith("dp_")]
    assert dp_cells and all(c.settings["dp_inference_steps"] == 10 for c in dp_cells)
    # seed 0's canonical-trained runs are another study's records, read, never rerun here
    assert "win_only_canonical_seed0" not in {c.name for c in ml45_paraphrases.STUDY.cells}
    assert ml45_paraphrases.runs("win_only", "canonical", seeds=(0, 1)) == (
        "results/ml45_refinement/runs/cpu_win_only_seed0.json",
        "win_only_canonical_seed1",
    )


def test_the_comparison_study_derives_its_equal_minutes_budgets_from_one_throughput_run():
    """Each baseline's equal-minutes steps are the default DISC's steps over its one-run
    step ratio (a rerun of the benchmark that moves a ratio shows here), and its widths
    are the ones matched to DISC's trainable count."""
    from disc_modules.experiments.studies import ml45_comparison as study
    from disc_modules.policies import matched_sizes

    ratios = json.loads((ROOT / study.THROUGHPUT).read_text())["step_over_disc"]
    for policy, steps in study.EQUAL_MINUTES_STEPS.items():
        expected = round(study.DEFAULT_DISC_STEPS / ratios[policy]["rate_scaled"], -2)
        assert steps == expected, policy
    sizes = matched_sizes("cpu", "metaworld_state")
    for policy, settings in study.BASELINES.items():
        assert settings["width"] == sizes[policy][0], policy
    # the default DISC it compares with is the recipe's default today
    default = RunSpec("d", "bc_metaworld", {"device": "cpu"})
    assert default.result_settings()["steps"] == study.DEFAULT_DISC_STEPS
    assert default.resolved_preset() == "cpu_g4"


def test_the_list_command_counts_each_studys_recorded_cells():
    done = subprocess.run(
        [sys.executable, "-m", "disc_modules.experiments.study", "list"],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0
    for name in STUDIES:
        study = load_study(name)
        recorded = sum(study.record_path(c.name).is_file() for c in study.cells)
        assert f"({len(study.cells)} cells, {recorded} with a record)" in done.stdout, name


def test_the_headline_study_reads_only_declared_cells_of_other_studies():
    """equal_minutes has no cells: every record it reads must be a cell of the study that
    makes it (or a committed record), so a renamed cell cannot leave a bar silently empty."""
    study = load_study("equal_minutes")
    entries = {e for c in study.comparisons for e in (*c.runs, *c.against)}
    entries |= {e for _, bars in study.bars for _, runs in bars for e in runs}
    for entry in sorted(entries):
        parts = Path(entry).parts  # results/<study>/runs/<cell>.json
        assert parts[0] == "results" and parts[2] == "runs", entry
        owner = load_study(parts[1])
        assert Path(entry).stem in {c.name for c in owner.cells}, entry
