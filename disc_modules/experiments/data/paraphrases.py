"""Instruction paraphrases of the Meta-World tasks (paper: 50 for training, 10 held out).

The strings are in ``metaworld_paraphrases.json`` (written for this repo; the
canonical instruction of each task is its first training string), and for the
9 shared-scene tasks in ``shared_scene_paraphrases.json`` (12 training, 3
held-out strings each). Three instruction sets name what a run trains or
evaluates with:

* ``"canonical"`` -- the one instruction per task of ``metaworld_tasks.json``;
* ``"train"`` -- the training paraphrases (50; shared scene: 12);
* ``"heldout"`` -- the held-out paraphrases (10; shared scene: 3), never seen in training,
  written in the training strings' style;
* ``"novel"`` -- 8 held-out strings per task that differ from training *by construction*
  (held-out templates, verbs and nouns; :mod:`disc_modules.experiments.data.novel_wording`), two per
  category, episode ``k`` using string ``k mod 8``.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

from disc_modules.experiments.data.instruction_text import normalise_instruction  # re-exported

__all__ = ["INSTRUCTION_SETS", "load_paraphrases", "instruction_set", "normalise_instruction"]

INSTRUCTION_SETS = ("canonical", "train", "heldout", "novel")


@lru_cache(maxsize=1)
def load_paraphrases() -> dict[str, dict[str, list[str]]]:
    """``{task: {"train": [...], "heldout": [...]}}`` for the 50 Meta-World and 9 shared-scene tasks."""
    files = resources.files("disc_modules.experiments.data")
    table = {}
    for name in ("metaworld_paraphrases.json", "shared_scene_paraphrases.json"):
        table.update(json.loads(files.joinpath(name).read_text())["tasks"])
    return table


def instruction_set(task: str, which: str) -> list[str]:
    """The instructions of ``task`` in the set ``which`` (one of :data:`INSTRUCTION_SETS`).

    Raises:
        ValueError: an unknown set name or task.
    """
    from disc_modules.experiments.envs.metaworld import task_instruction

    if which not in INSTRUCTION_SETS:
        raise ValueError(
            f"Unknown instruction set {which!r}; choose one of {', '.join(INSTRUCTION_SETS)}."
        )
    if which == "canonical":
        return [task_instruction(task)]
    if which == "novel":
        from disc_modules.experiments.data.novel_wording import load_novel_wording

        novel = load_novel_wording()
        if task not in novel:
            raise ValueError(
                f"No novel wording for task {task!r}; tasks: {', '.join(sorted(novel))}."
            )
        return [s["text"] for s in novel[task]]
    table = load_paraphrases()
    if task not in table:
        raise ValueError(f"No paraphrases for task {task!r}; tasks: {', '.join(sorted(table))}.")
    return list(table[task][which])
