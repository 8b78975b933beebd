import pytest

from disc_modules.stats import paired_difference, success_interval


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
