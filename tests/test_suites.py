"""Task suites: the Meta-World functions serve any registered family by task name."""

import pytest

import disc_modules.experiments.envs.suites as suites
from disc_modules.experiments.envs.metaworld import (
    METAWORLD_SUITE,
    SHARED_SCENE_SUITE,
    config_seed,
    expert_policy,
    expert_version,
    suite_of,
    task_category,
    task_instruction,
)
from disc_modules.experiments.envs.suites import TaskSuite, register_suite

pytestmark = pytest.mark.metaworld


def test_each_task_is_served_by_its_suite():
    assert suite_of("reach-v3") is METAWORLD_SUITE and METAWORLD_SUITE.state_dim == 39
    assert suite_of("red-block-in-white-bowl") is SHARED_SCENE_SUITE
    assert SHARED_SCENE_SUITE.state_dim == 59 and SHARED_SCENE_SUITE.reports_achieved
    # shared-scene seeds do not depend on the task; Meta-World ones do
    assert config_seed("red-block-in-white-bowl", 4, "eval") == config_seed(
        "blue-block-in-yellow-bowl", 4, "eval"
    )
    assert config_seed("reach", 4, "eval") != config_seed("push", 4, "eval")
    with pytest.raises(ValueError, match="Unknown Meta-World task 'lift-the-moon'; known: "):
        suite_of("lift-the-moon")


def test_a_new_suite_is_one_registration():
    toy = TaskSuite(
        name="toy",
        tasks=("toy-task",),
        categories=("toys",),
        state_dim=3,
        instruction=lambda task: "play with the toy",
        category=lambda task: "toys",
        seed=lambda task, attempt, purpose: 7 + attempt + (100 if purpose == "eval" else 0),
        make_env=lambda task, render_mode: None,
        expert=lambda task: "the toy expert",
        expert_version=lambda task: "toy-v1",
    )
    register_suite(toy)
    try:
        assert task_instruction("toy-task") == "play with the toy"
        assert task_category("toy-task") == "toys"
        assert config_seed("toy-task", 2, "eval") == 109
        assert (
            expert_policy("toy-task") == "the toy expert" and expert_version("toy-task") == "toy-v1"
        )
        clash = TaskSuite(**{**toy.__dict__, "name": "other"})
        with pytest.raises(ValueError, match="reuses task names of 'toy'"):
            register_suite(clash)
    finally:
        suites._SUITES.pop("toy")
