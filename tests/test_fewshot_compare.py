"""recipes/fewshot_compare.py: two few-shot grids paired cell by cell."""

import json
from pathlib import Path

import pytest

from tests.test_recipe_args import _recipe as load_recipe


def _recipe():
    return load_recipe("fewshot_compare")


def grid_record(init: str, wins_at: dict[int, int], policy: str, demos=(7,)) -> dict:
    """Two tasks, K = 1, seed 0, steps 0 and 10, 10 episodes: ``wins_at[step]`` of each
    task's episodes succeed (the first ones)."""
    tasks, episodes = ["door-lock", "box-close"], 10
    return {
        "policy": policy,
        "grid": {"tasks": tasks, "shots": [1], "seeds": [0], "inits": [init], "steps_at": [0, 10]},
        "seeds": {"eval_configurations": "config_seed(task, k, 'eval'), k in [0, 10)"},
        "outcomes": {
            f"{t}_K1_seed0_{init}": {
                "demo_configuration_seeds": list(demos),
                "steps": {str(s): [k < w for k in range(episodes)] for s, w in wins_at.items()},
            }
            for t in tasks
        },
    }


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
