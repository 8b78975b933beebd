"""Task suites: what a family of tasks needs for collection, training and evaluation.

A suite names its tasks and says, per task, the instruction, the category, the
seed of a configuration, how to build the gym env and which scripted expert
collects its demos. :mod:`disc_modules.experiments.envs.metaworld` registers the two
families it serves (the 50 Meta-World tasks and the 9 shared-scene tasks) and
its functions (``task_instruction``, ``config_seed``, ``make_gym_env``,
``expert_policy``, ...) look the suite up by task name, so a new family is
one :func:`register_suite` call rather than a branch in each function.

    >>> from disc_modules.experiments.envs.metaworld import suite_of
    >>> suite_of("red-block-in-white-bowl").name
    'shared_scene'
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["TaskSuite", "register_suite", "registered_suites", "find_suite"]


@dataclass(frozen=True)
class TaskSuite:
    """One family of tasks.

    Attributes:
        name: the suite's name (``"metaworld"``, ``"shared_scene"``); also the demo
            store's folder under ``data/``.
        tasks: every task name of the suite (without ``-v3``).
        categories: the category names, in table order.
        state_dim: width of the state observation.
        instruction: ``task -> `` the canonical instruction.
        category: ``task -> `` its category.
        seed: ``(task, attempt, purpose) -> `` the seed of that configuration
            (``purpose``: ``"demo"`` or ``"eval"``; ``attempt`` already checked).
        make_env: ``(task, render_mode) -> `` the gym env (``render_mode`` ``None`` or
            ``"rgb_array"``); camera and step limit are set by ``make_gym_env``.
        expert: ``task -> `` the scripted expert (``get_action(obs) -> (4,)``).
        expert_version: ``task -> `` the expert's version, recorded in demo stores.
        reports_achieved: the env's ``info`` carries ``"achieved"`` / ``"lifted"``
            (what the language-swap pass reads).
    """

    name: str
    tasks: tuple[str, ...]
    categories: tuple[str, ...]
    state_dim: int
    instruction: Callable[[str], str]
    category: Callable[[str], str]
    seed: Callable[[str, int, str], int]
    make_env: Callable[[str, str | None], Any]
    expert: Callable[[str], Any]
    expert_version: Callable[[str], str]
    reports_achieved: bool = False


_SUITES: dict[str, TaskSuite] = {}


def register_suite(suite: TaskSuite) -> TaskSuite:
    """Add ``suite``; its task names must not belong to another suite.

    Raises:
        ValueError: a task name is taken by a registered suite of another name.
    """
    for other in _SUITES.values():
        shared = set(other.tasks) & set(suite.tasks)
        if other.name != suite.name and shared:
            raise ValueError(
                f"Suite {suite.name!r} reuses task names of {other.name!r}: {sorted(shared)[:5]}."
            )
    _SUITES[suite.name] = suite
    return suite


def registered_suites() -> list[TaskSuite]:
    """The registered suites, in registration order."""
    return list(_SUITES.values())


def find_suite(task: str) -> TaskSuite | None:
    """The suite holding ``task`` (``-v3`` suffix ignored), or ``None``."""
    task = task.removesuffix("-v3")
    for suite in _SUITES.values():
        if task in suite.tasks:
            return suite
    return None
