"""recipes/fewshot_compare.py: two few-shot grids paired cell by cell."""

import json
from pathlib import Path

import pytest

from tests.test_recipe_args import _recipe as load_recipe


def _recipe():
    return load_recipe("fewshot_compare")


def grid_record(
    init: str, wins_at: dict[int, int], policy: str, demos=(7,), seeds=(0,), seed_wins=None
) -> dict:
    """Two tasks, K = 1, steps 0 and 10, 10 episodes: ``wins_at[step]`` of each task's
    episodes succeed (the first ones), at every seed but those ``seed_wins`` overrides."""
    tasks, episodes, seed_wins = ["door-lock", "box-close"], 10, seed_wins or {}
    return {
        "policy": policy,
        "grid": {
            "tasks": tasks, "shots": [1], "seeds": list(seeds), "inits": [init],
            "steps_at": [0, 10],
        },
        "seeds": {"eval_configurations": "config_seed(task, k, 'eval'), k in [0, 10)"},
        "outcomes": {
            f"{t}_K1_seed{seed}_{init}": {
                "demo_configuration_seeds": [d + seed for d in demos],
                "steps": {
                    str(s): [k < w for k in range(episodes)]
                    for s, w in seed_wins.get(seed, wins_at).items()
                },
            }
            for t in tasks
            for seed in seeds
        },
    }  # fmt: skip


def write(path: Path, record: dict) -> str:
    path.write_text(json.dumps(record))
    return str(path)


def test_paired_difference_per_step_and_bold_only_where_supported(tmp_path):
    recipe = _recipe()
    a = write(tmp_path / "a.json", grid_record("generated", {0: 3, 10: 9}, "disc"))
    b = write(tmp_path / "b.json", grid_record("lora", {0: 3, 10: 2}, "film"))
    out = tmp_path / "cmp.json"
    record = recipe.main(
        ["--first", f"{a}:generated", "--second", f"{b}:lora", "--results", str(out)]
    )
    at0, at10 = record["rows"]
    assert at0["difference"] == 0.0 and at10["difference"] == pytest.approx(0.7)
    assert at10["first"]["mean"] == pytest.approx(0.9) and at10["episodes"] == 20
    text = (tmp_path / "cmp.md").read_text()
    assert "| 1 | 10 |" in text and "**+70.0" in text and "**+0.0" not in text
    with pytest.raises(SystemExit, match="already exists"):
        recipe.main(["--first", f"{a}:generated", "--second", f"{b}:lora", "--results", str(out)])


def test_grids_that_are_not_paired_are_refused(tmp_path):
    recipe = _recipe()
    a = write(tmp_path / "a.json", grid_record("generated", {0: 3, 10: 9}, "disc"))
    other_demos = write(tmp_path / "b.json", grid_record("lora", {0: 3, 10: 2}, "film", (8,)))
    with pytest.raises(SystemExit, match="adapted on other demos"):
        recipe.main(["--first", f"{a}:generated", "--second", f"{other_demos}:lora",
                     "--results", str(tmp_path / "c.json")])  # fmt: skip
    with pytest.raises(SystemExit, match="has no 'random' cells"):
        recipe.main(["--first", f"{a}:random", "--second", f"{other_demos}:lora",
                     "--results", str(tmp_path / "c.json")])  # fmt: skip
    old = grid_record("lora", {0: 3, 10: 2}, "film")
    del old["outcomes"]
    old_file = write(tmp_path / "old.json", old)
    with pytest.raises(SystemExit, match="no per-episode outcomes.*--overwrite"):
        recipe.main(["--first", f"{a}:generated", "--second", f"{old_file}:lora",
                     "--results", str(tmp_path / "c.json")])  # fmt: skip


def test_lines_chart_every_entry_and_pair_each_against_the_first(tmp_path):
    recipe = _recipe()
    a = write(tmp_path / "a.json", grid_record("generated", {0: 3, 10: 9}, "disc"))
    b = write(tmp_path / "b.json", grid_record("lora", {0: 3, 10: 2}, "film"))
    c = write(tmp_path / "c.json", grid_record("generated", {0: 1, 10: 9}, "hyperzero"))
    out = tmp_path / "all.json"
    specs = [f"{a}:generated", f"{b}:lora", f"{c}:generated"]
    record = recipe.main(["--lines", *specs, "--results", str(out)])
    assert [e["label"] for e in record["entries"]] == [
        "disc generated", "film lora", "hyperzero generated"
    ]  # fmt: skip
    assert [e["rows"][1]["mean"] for e in record["entries"]] == pytest.approx([0.9, 0.2, 0.9])
    film, hyperzero = record["against_first"]
    assert film["rows"][1]["difference"] == pytest.approx(-0.7)
    assert hyperzero["rows"][0]["difference"] == pytest.approx(-0.2)
    assert hyperzero["rows"][1]["difference"] == 0.0
    text = out.with_suffix(".md").read_text()
    assert "| 1 | 10 | 90.0 [" in text and "**-70.0" in text and "**+0.0" not in text
    assert (tmp_path / "all_K1.png").stat().st_size > 0 and "all_K1.png" in text
    with pytest.raises(SystemExit, match="at least two"):
        recipe.main(["--lines", specs[0], "--results", str(tmp_path / "one.json")])
    with pytest.raises(SystemExit, match="share a label"):
        recipe.main(["--lines", *specs, specs[0], "--results", str(tmp_path / "dup.json")])
    with pytest.raises(SystemExit, match="not both"):
        recipe.main(["--lines", *specs, "--first", specs[0], "--results", str(tmp_path / "x.json")])
    other = write(tmp_path / "o.json", grid_record("lora", {0: 3, 10: 2}, "octo", (8,)))
    with pytest.raises(SystemExit, match="adapted on other demos"):
        recipe.main(["--lines", *specs, f"{other}:lora", "--results", str(tmp_path / "y.json")])


def test_grids_with_a_seed_more_are_paired_on_the_seeds_both_have(tmp_path):
    recipe = _recipe()
    # DISC has seeds 0-2, seed 2 all failures: left out, it must not move any number
    a = write(tmp_path / "a.json", grid_record(
        "generated", {0: 3, 10: 9}, "disc", seeds=(0, 1, 2), seed_wins={2: {0: 0, 10: 0}}
    ))  # fmt: skip
    b = write(tmp_path / "b.json", grid_record("lora", {0: 3, 10: 2}, "film", seeds=(0, 1)))
    record = recipe.main(
        [
            "--first",
            f"{a}:generated",
            "--second",
            f"{b}:lora",
            "--results",
            str(tmp_path / "c.json"),
        ]
    )
    assert record["grid"]["seeds"] == [0, 1]
    assert record["seeds_left_out"] == {"disc generated": [2]}
    at10 = record["rows"][1]
    assert at10["first"]["mean"] == pytest.approx(0.9) and at10["episodes"] == 40
    assert "left out (disc generated: [2])" in (tmp_path / "c.md").read_text()
    # every line of an overview on the seeds all grids share
    c = write(tmp_path / "h.json", grid_record("generated", {0: 1, 10: 9}, "hyperzero", seeds=(1,)))
    lines = recipe.main(
        ["--lines", f"{a}:generated", f"{b}:lora", f"{c}:generated",
         "--results", str(tmp_path / "all.json")]
    )  # fmt: skip
    assert lines["grid"]["seeds"] == [1] and lines["keys"][1]["episodes"] == 20
    assert lines["seeds_left_out"] == {"disc generated": [0, 2], "film lora": [0]}
    none = write(tmp_path / "n.json", grid_record("lora", {0: 3, 10: 2}, "octo", seeds=(5,)))
    with pytest.raises(SystemExit, match="share no adaptation seed"):
        recipe.main(["--first", f"{a}:generated", "--second", f"{none}:lora",
                     "--results", str(tmp_path / "d.json")])  # fmt: skip


def test_a_study_table_pairs_its_grids_and_writes_its_figure(tmp_path, monkeypatch):
    """The ml45_fewshot study's table: each later grid against the first, before any update
    and at the last step per K, with a headline and a figure; missing grids are not run."""
    from disc_modules.experiments.fewshot_report import FewShotTable
    from disc_modules.experiments.study import RunSpec, Study
    from disc_modules.experiments.study import spec as spec_module
    from disc_modules.experiments.study import study as study_module

    monkeypatch.setattr(spec_module, "ROOT", tmp_path)
    monkeypatch.setattr(study_module, "ROOT", tmp_path)
    monkeypatch.setattr(study_module, "RESULTS", tmp_path / "results")
    runs = tmp_path / "results" / "s" / "runs"
    runs.mkdir(parents=True)
    write(runs / "a.json", grid_record("generated", {0: 3, 10: 9}, "disc"))
    write(runs / "b.json", grid_record("lora", {0: 1, 10: 9}, "film"))
    table = FewShotTable("pair", "DISC against FiLM", (("a", "generated"), ("b", "lora")),
                         headline=True)  # fmt: skip
    cells = (RunSpec("a", "bc_metaworld"), RunSpec("b", "bc_metaworld"))
    study = Study("s", "q?", cells, tables=(table,))
    page, summary = study.render(write=True, say=lambda *_: None)
    assert "| runs | before any update | K = 1, 10 steps |" in page
    assert "| disc generated | 30.0 [" in page and "| film lora | 10.0 [" in page
    assert "| film lora minus disc generated | **-20.0 [" in page  # 6 of 20 against 2 of 20
    assert "![DISC against FiLM](pair.png)" in page
    assert summary["headline"]["text"].startswith("disc generated before any update 30.0 [")
    assert "film lora minus disc generated: -20.0 [" in summary["headline"]["text"]
    folder = tmp_path / "results" / "s"
    assert (folder / "pair.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((folder / "pair.json").read_text())["entries"][0]["file"] == (
        "results/s/runs/a.json"
    )
    lonely = Study("s", "q?", cells, tables=(FewShotTable("x", "T", (("a", "generated"),
                                                                    ("zz", "lora"))),))  # fmt: skip
    assert "Not run yet (1 of 2 grids missing)." in lonely.render(say=lambda *_: None)[0]
