"""Trained DISC policies shipped with the package, loadable by name.

Each release is a :meth:`~disc_modules.policy.DISCPolicy.save_pretrained` directory
beside this file (``config.json``, ``model.safetensors``) with a ``README.md`` card
saying what it scores, on what, and the command, commit and seeds that trained it.
They are converted from committed ``results/`` policy files by
``python -m disc_modules.experiments.make_release``.

Examples:
    >>> from disc_modules.release import RELEASES, release_dir
    >>> sorted(RELEASES)
    ['metaworld-ml45-state', 'metaworld-ml45-state-paraphrases', 'shared-scene-state']
    >>> (release_dir("shared-scene-state") / "config.json").is_file()
    True
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["RELEASES", "release_dir"]

#: release name -> one line on what it is (its README.md card has the rest)
RELEASES: dict[str, str] = {
    "metaworld-ml45-state": (
        "Meta-World ML45 train tasks from states, canonical instructions: the cpu_g4 "
        "preset trained 20,000 steps (seed 0)"
    ),
    "shared-scene-state": (
        "the shared scene (3 blocks x 3 bowls) from states: WIN-only DISC (cpu preset, "
        "T = 0) trained 9,000 steps (seed 1)"
    ),
    "metaworld-ml45-state-paraphrases": (
        "Meta-World ML45 train tasks from states, trained on 50 paraphrases per task: "
        "the cpu_g4 preset trained 10,000 steps (seed 0)"
    ),
}


def release_dir(name: str) -> Path:
    """The directory of release ``name`` inside the installed package.

    Raises:
        KeyError: ``name`` is not a release.
    """
    if name not in RELEASES:
        raise KeyError(f"Unknown release {name!r}; the releases are {sorted(RELEASES)}.")
    return Path(__file__).resolve().parent / name
