"""The tracked tree stays small enough to travel (the GPU machine receives at most 64 MiB)."""

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_TREE_BYTES = 30 * 2**20
MAX_FILE_BYTES = 5 * 10**6
#: the release checkpoints (disc_modules/release/) are the only trained policy files in git
MAX_POLICY_BYTES = 15 * 2**20
#: besides them, small test fixtures (.safetensors) under tests/data/
#: (tests/data/format1/: the action chunks the last format-1 code computed)
FIXTURE_DIR, MAX_FIXTURE_BYTES = "tests/data/", 2 * 2**20


def tracked_sizes(root: Path = ROOT) -> dict[str, int]:
    """``{path: bytes}`` of every file git tracks under ``root`` (present in the work tree)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=root, capture_output=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    names = [n for n in out.decode().split("\0") if n]
    return {n: (root / n).stat().st_size for n in names if (root / n).is_file()}


def test_tracked_tree_is_under_30_mib_and_no_file_over_5_mb():
    sizes = tracked_sizes()
    total = sum(sizes.values())
    big = sorted((s, n) for n, s in sizes.items() if s > MAX_FILE_BYTES)
    assert not big, f"tracked files over 5 MB (keep them out of git): {big}"
    largest = sorted(sizes.items(), key=lambda kv: -kv[1])[:5]
    assert total <= MAX_TREE_BYTES, (
        f"the tracked tree is {total / 2**20:.1f} MiB (limit 30); largest: {largest}"
    )


def test_policy_files_are_only_the_release_checkpoints():
    sizes = tracked_sizes()
    weights = {n: s for n, s in sizes.items() if n.endswith((".safetensors", ".pt", ".pth"))}
    fixtures = {n: s for n, s in weights.items() if n.startswith(FIXTURE_DIR)}
    stray = sorted(
        n for n in weights if not n.startswith("disc_modules/release/") and n not in fixtures
    )
    assert not stray, f"policy files outside disc_modules/release/ are tracked: {stray[:5]}"
    assert sum(fixtures.values()) <= MAX_FIXTURE_BYTES, f"test fixtures too large: {fixtures}"
    assert sum(weights.values()) - sum(fixtures.values()) <= MAX_POLICY_BYTES
