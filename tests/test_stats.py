import pytest

from disc_modules.experiments.stats import (
    paired_difference,
    paired_run_difference,
    run_interval,
    success_interval,
)


def _record(outcomes: dict[str, list[int]], configs="k in [0, 4)") -> dict:
    return {
        "per_task": {t: {"outcomes": o, "success": sum(o) / len(o)} for t, o in outcomes.items()},
        "seeds": {"eval_configurations": configs},
    }


def test_paired_difference_on_shared_configurations():
    a = _record({"reach": [1, 1, 1, 1], "push": [1, 0, 1, 1]})
    b = _record({"reach": [1, 0, 1, 0], "push": [1, 0, 0, 1]})
    d = paired_difference(a, b)
    assert d["difference"] == pytest.approx(3 / 8)
    assert d["ci95"][0] <= d["difference"] <= d["ci95"][1]
    s = success_interval(a)
    assert s["mean"] == pytest.approx(7 / 8) and s["ci95"][1] <= 1.0


def test_unpaired_records_are_refused():
    a = _record({"reach": [1, 1, 1, 1]})
    with pytest.raises(ValueError, match="different configurations"):
        paired_difference(a, _record({"reach": [1, 0, 1, 0]}, configs="k in [20, 24)"))
    with pytest.raises(ValueError, match="different tasks"):
        paired_difference(a, _record({"push": [1, 0, 1, 0]}))
    with pytest.raises(ValueError, match="outcomes"):
        paired_difference({"per_task": {"reach": {"success": 1.0}}}, a)


def test_run_interval_widens_when_runs_of_a_task_differ():
    """One task, four adaptation runs: two always succeed, two never (40 episodes)."""
    runs = [[[1] * 10, [1] * 10, [0] * 10, [0] * 10]]  # (tasks 1, runs 4, episodes 10)
    pooled = success_interval({"per_task": {"t": {"outcomes": sum(runs[0], [])}}})
    between = run_interval(runs)
    assert between["mean"] == pytest.approx(0.5) == pooled["mean"] and between["runs"] == 4
    width = between["ci95"][1] - between["ci95"][0]
    assert width > 1.5 * (pooled["ci95"][1] - pooled["ci95"][0])
    # runs that agree: only episode noise is left, about the pooled interval
    same = run_interval([[[1, 0] * 5] * 4])
    same_width = same["ci95"][1] - same["ci95"][0]
    pooled_width = pooled["ci95"][1] - pooled["ci95"][0]
    assert 0.7 * pooled_width < same_width < 1.2 * pooled_width  # episodes still resampled
    # tasks are strata, not draws: two tasks that differ fully give no spread
    fixed = run_interval([[[1] * 4] * 3, [[0] * 4] * 3])
    assert fixed["ci95"] == pytest.approx([0.5, 0.5])


def test_paired_run_difference_pairs_episode_by_episode():
    first = [[[1, 1], [1, 0], [0, 0]]]
    second = [[[1, 0], [0, 0], [0, 0]]]
    d = paired_run_difference(first, second)
    assert d["difference"] == pytest.approx(1 / 3) and d["runs"] == 3
    assert d["ci95"][0] <= d["difference"] <= d["ci95"][1]
    assert paired_run_difference(first, first)["ci95"] == pytest.approx([0.0, 0.0])
    with pytest.raises(ValueError, match="not paired"):
        paired_run_difference(first, [r[:2] for r in second])
    with pytest.raises(ValueError, match="same"):
        run_interval([[1, 0], [1]])


def test_seeds_are_paired_run_by_run_and_pooled(tmp_path):
    import json

    from disc_modules.experiments.stats import main, paired_seeds_difference

    a = [_record({"reach": [1, 1, 1, 1]}), _record({"reach": [1, 1, 0, 1]})]
    b = [_record({"reach": [1, 0, 1, 0]}), _record({"reach": [0, 0, 0, 1]})]
    d = paired_seeds_difference(a, b)
    assert d["difference"] == pytest.approx((7 - 3) / 8) and d["episodes"] == 8
    with pytest.raises(ValueError, match="seed by seed"):
        paired_seeds_difference(a, b[:1])
    seeded = [{**r, "seeds": {**r["seeds"], "train_seed": s}} for s, r in enumerate(a)]
    with pytest.raises(ValueError, match="training seed 1 with 0"):
        paired_seeds_difference(seeded[::-1], seeded)
    with pytest.raises(ValueError, match="different configurations"):
        paired_seeds_difference(a, [b[0], _record({"reach": [0, 0, 0, 1]}, "k in [4, 8)")])
    files = []
    for i, rec in enumerate(a + b):
        path = tmp_path / f"r{i}.json"
        timed = {"train_seconds": 60.0 * (i + 1)} if i < 2 else {}  # side B: eval-only runs
        if i == 1:  # resumed at its last step: its own process trained 5 s of the 120
            timed = {"train_seconds": 5.0, "train_loop_seconds": 120.0, "train_loop_complete": True}
        path.write_text(
            json.dumps({**rec, **timed, "overall": sum(rec["per_task"]["reach"]["outcomes"]) / 4})
        )
        files.append(str(path))
    out = tmp_path / "a_vs_b.json"
    argv = ["--runs", *files[:2], "--against", *files[2:], "--labels", "A", "B"]
    main([*argv, "--results", str(out)])
    record = json.loads(out.read_text())
    assert record["difference"]["difference"] == pytest.approx(0.5)
    assert record["sides"]["A"]["per_run"] == [1.0, 0.75] and "git_commit" in record
    text = out.with_suffix(".md").read_text()
    assert "**+50.0 points [+12.5, +87.5]**" in text  # the interval excludes 0: bold
    level = tmp_path / "a_vs_a.json"  # the same runs on both sides: +0.0, not bold
    main(["--runs", *files[:2], "--against", *files[:2], "--labels", "A", "A2",
          "--results", str(level)])  # fmt: skip
    assert (
        "+0.0 points [+0.0, +0.0] (the interval includes 0)" in level.with_suffix(".md").read_text()
    )
    strong = [_record({"reach": [1] * 40}), _record({"reach": [1] * 40})]
    weak = [_record({"reach": [0] * 40}), _record({"reach": [0] * 40})]
    assert paired_seeds_difference(strong, weak)["ci95"][0] > 0  # such a gap is bold:
    for i, rec in enumerate(strong + weak):
        (tmp_path / f"s{i}.json").write_text(json.dumps({**rec, "overall": float(i < 2)}))
    clear = tmp_path / "clear.json"
    main(["--runs", *[str(tmp_path / f"s{i}.json") for i in (0, 1)],
          "--against", *[str(tmp_path / f"s{i}.json") for i in (2, 3)],
          "--labels", "S", "W", "--results", str(clear)])  # fmt: skip
    assert "**+100.0 points [+100.0, +100.0]**" in clear.with_suffix(".md").read_text()
    assert record["sides"]["A"]["train_minutes_mean"] == pytest.approx(1.5)
    assert record["sides"]["B"]["train_minutes_mean"] is None
    assert "| 1.5 |" in out.with_suffix(".md").read_text()
    with pytest.raises(SystemExit, match="already exists"):  # a written result is kept
        main([*argv, "--results", str(out)])
    alone = tmp_path / "a.json"  # one side: its runs pooled, no pairing
    main(["--runs", *files[:2], "--labels", "A", "--results", str(alone)])
    record = json.loads(alone.read_text())
    assert record["difference"] is None and record["sides"]["A"]["mean"] == pytest.approx(7 / 8)
    with pytest.raises(SystemExit, match="--labels takes 2"):
        main(["--runs", *files[:2], "--against", *files[2:], "--labels", "A"])
