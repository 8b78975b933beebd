"""Every command-line entry point answers --help, and documents every flag."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RECIPES = sorted((ROOT / "recipes").glob("*.py"))
ENTRY_POINTS = [
    *(  # a leading underscore marks a helper module the benchmarks import, not a command
        ["python", str(p.relative_to(ROOT))]
        for p in sorted((ROOT / "benchmarks").glob("*.py"))
        if not p.name.startswith("_")
    ),
    *(
        ["python", "-m", f"disc_modules.{m}"]
        for m in (
            "presets",
            "policies",
            "experiments.stats",
            "experiments.manifold",
            "experiments.envs.shared_scene_render",
            "experiments.data.export_lerobot",
            "experiments.study",
        )
    ),
]


def undocumented_flags(help_text: str) -> list[str]:
    """Options of an argparse help page that have no description."""
    lines = help_text.splitlines()
    missing = []
    for i, line in enumerate(lines):
        match = re.match(r"^  (-\S+(?:, -\S+)?(?: [A-Z_\[\] .]+)?)(\s{2,}\S.*)?$", line)
        if not match or line.strip().startswith("-h"):
            continue
        described = match.group(2) is not None
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        if not described and not (nxt.startswith(" " * 6) and not nxt.strip().startswith("-")):
            missing.append(match.group(1).split()[0])
    return missing


#: spellings of earlier versions: accepted as aliases, never a script's own name for a flag
#: (docs/cli.md: one vocabulary for every recipe and benchmark)
OLD_SPELLINGS = ("--output", "--store-dir", "--dp-steps")
#: values --obs may take anywhere
OBS_VOCABULARY = {"state", "pixels", "libero", "metaworld_state", "shared_scene_state"}
#: flags whose values come from a fixed set: argparse must check them (``{a,b}`` on the page)
#: before any work starts, so a typo fails at once instead of after demo collection
CLOSED_FLAGS = ("--preset", "--logger", "--obs", "--chunk-mode", "--instructions",
                "--benchmark", "--policy")  # fmt: skip


def vocabulary_problems(help_text: str, long_running: bool = True) -> list[str]:
    """Where a help page departs from the shared flag vocabulary (docs/cli.md)."""
    problems = []
    primary = re.findall(r"^  (--[\w-]+)", help_text, re.M)
    problems += [f"{flag} is an old spelling" for flag in primary if flag in OLD_SPELLINGS]
    if long_running and "--threads" not in primary:
        problems.append("no --threads")
    for flag, value in re.findall(r"^  (--[\w-]+) (\S+)", help_text, re.M):
        if flag in CLOSED_FLAGS and not value.startswith("{"):
            problems.append(f"{flag} accepts any string")
    for choices in re.findall(r"--obs \{([^}]*)\}", help_text):
        problems += [f"--obs {c} is not in the vocabulary" for c in
                     set(choices.split(",")) - OBS_VOCABULARY]  # fmt: skip
    return problems


def test_the_vocabulary_checker_sees_old_names_and_missing_threads():
    page = (
        "options:\n  --output OUTPUT, --results OUTPUT  x\n  --obs {state,lidar}  y\n"
        "  --logger LOGGER  z\n"
    )
    assert vocabulary_problems(page) == [
        "--output is an old spelling",
        "no --threads",
        "--logger accepts any string",
        "--obs lidar is not in the vocabulary",
    ]
    good = "options:\n  --results R, --output R  x\n  --threads T  t\n  --obs {state,pixels}\n"
    assert vocabulary_problems(good) == []


def test_the_checker_finds_an_undocumented_flag():
    page = "options:\n  -h, --help  show this\n  --good X    does a thing\n  --bad X\n  --also\n"
    assert undocumented_flags(page) == ["--bad", "--also"]


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.name)
def test_recipe_help_documents_every_flag(path, capsys):
    """In this process (the recipes parse their flags from an ``Args`` dataclass)."""
    import importlib.util

    from disc_modules.experiments.cli import parse_dataclass

    name = f"_help_{path.stem}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    with pytest.raises(SystemExit) as done:
        parse_dataclass(sys.modules[name].Args, ["--help"])
    assert done.value.code == 0
    page = capsys.readouterr().out
    assert page.startswith("usage:") and undocumented_flags(page) == []
    assert vocabulary_problems(page) == []
    assert "(default: None)" not in page and "default: the preset's) (default" not in page
    # a flag left out means its default ("the preset's"): None is no choice to offer
    assert "{None," not in page and "None}" not in page
    assert "`" not in page  # plain text, no reST / Markdown markup


@pytest.mark.parametrize("cmd", ENTRY_POINTS, ids=lambda c: c[-1])
def test_help_runs_and_every_flag_is_documented(cmd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, *cmd[1:], "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.startswith("usage:"), proc.stdout[:300]
    assert undocumented_flags(proc.stdout) == []
    # benchmarks run long; the python -m tools are quick and need no --threads
    assert vocabulary_problems(proc.stdout, long_running=cmd[1] != "-m") == []
    if cmd[1] == "-m":  # the tools' pages are plain text (the benchmarks' print their docs)
        assert "`" not in proc.stdout, proc.stdout[:300]
    assert (
        "(default: None)" not in proc.stdout
        and "default: the preset's) (default" not in proc.stdout
    )


def test_stage_lines_print_at_each_fraction_and_after_a_resume(capsys):
    """Runs without a bar (runner log files) get a plain line per 10% of a stage."""
    from disc_modules.experiments.console import StageLines

    lines = StageLines(30, "train step")
    for _ in range(30):
        lines.update(loss=0.25)
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 10 and out[0].startswith("train step 3/30 (10%) loss=0.25")
    assert out[-1].startswith("train step 30/30 (100%)") and "ETA" in out[-1]
    resumed = StageLines(30, "train step", initial=14)  # picks up at the next tenth
    for _ in range(16):
        resumed.update()
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("train step 15/30") and len(out) == 6
    quiet = StageLines(30, "eval round", enabled=False)
    quiet.update(30)
    assert capsys.readouterr().out == ""


def test_progress_bar_is_plain_and_timed_off_a_terminal(monkeypatch):
    """A log file gets a line at most every 10 s and one at the end, not tqdm's updates."""
    import io

    from disc_modules.experiments import console

    clock = [0.0]
    monkeypatch.setattr(console.time, "monotonic", lambda: clock[0])
    log = io.StringIO()
    bar = console.progress_bar(total=1000, desc="train", unit="step", file=log)
    assert isinstance(bar, console.PlainProgress)
    for step in range(1, 1001):
        clock[0] = step * 0.1  # 10 steps/s: 100 s in all
        bar.update()
        if step == 50:
            bar.set_postfix(loss="0.1234")
    bar.close()
    bar.close()  # a second close prints nothing more
    text = log.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert len(lines) == 10  # at 10 s, 20 s, ..., 100 s (the last is also the end)
    assert lines[0].startswith("train 100/1000 (10%) 10.0 step/s, elapsed 0:10, ETA 1:30")
    assert lines[0].endswith("loss=0.1234")
    assert lines[-1].startswith("train 1000/1000 (100%)") and "ETA 0:00" in lines[-1]

    short = io.StringIO()  # shorter than the interval: only the line at the end
    for _ in console.progress_bar(range(3), desc="import", unit="file", file=short):
        pass
    assert short.getvalue().splitlines() == ["import 3/3 (100%) ? file/s, elapsed 0:00, ETA 0:00"]

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    from tqdm.auto import tqdm

    on_terminal = console.progress_bar(total=3, file=Terminal())
    assert isinstance(on_terminal, tqdm)  # the terminal keeps tqdm's bar
    on_terminal.close()


def test_an_optional_choice_left_out_is_the_default_and_none_is_not_offered():
    """``--step-gate``: not given means the preset's gate; the page lists only real choices."""
    import dataclasses

    from disc_modules.experiments.cli import arg, parse_dataclass

    @dataclasses.dataclass
    class Args:
        step_gate: str | None = arg(
            None, "gate (default: the preset's)", choices=["sigmoid", "exp"]
        )

    assert parse_dataclass(Args, []).step_gate is None
    assert parse_dataclass(Args, ["--step-gate", "exp"]).step_gate == "exp"
    with pytest.raises(SystemExit) as bad:
        parse_dataclass(Args, ["--step-gate", "tanh"])
    assert bad.value.code == 2
