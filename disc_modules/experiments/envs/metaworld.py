"""Meta-World v3 tasks: instructions, seeded configurations, gym and TorchRL envs.

The 9 shared-scene tasks (:mod:`disc_modules.experiments.envs.shared_scene`: 3 blocks x 3
bowls in one scene, built on Meta-World's Sawyer) are served by the same
functions, so every recipe, collector and evaluator runs them unchanged: pass
their names (``metaworld_tasks("shared_scene")``) where ML45 names go. Each
family is a :class:`~disc_modules.experiments.envs.suites.TaskSuite` registered at the end
of this module (:data:`METAWORLD_SUITE`, :data:`SHARED_SCENE_SUITE`); the
functions look a task's suite up (:func:`suite_of`) instead of branching on it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from disc_modules.experiments.envs.shared_scene import (
    SHARED_SCENE_CATEGORIES,
    SHARED_SCENE_TASKS,
    SharedSceneEnv,
    SharedSceneExpert,
    shared_scene_instruction,
    task_pair,
)
from disc_modules.experiments.envs.shared_scene import STATE_DIM as SHARED_SCENE_STATE_DIM
from disc_modules.experiments.envs.suites import (
    TaskSuite,
    find_suite,
    register_suite,
    registered_suites,
)

__all__ = [
    "MetaWorldConfig",
    "metaworld_tasks",
    "check_tasks",
    "task_instruction",
    "task_category",
    "ML45_CATEGORIES",
    "config_seed",
    "make_gym_env",
    "expert_policy",
    "task_index",
    "suite_of",
    "METAWORLD_SUITE",
    "SHARED_SCENE_SUITE",
    "DEMO_SEED_BASE",
    "EVAL_SEED_BASE",
    "SHARED_SCENE_DEMO_SEED_BASE",
    "SHARED_SCENE_EVAL_SEED_BASE",
]

#: Demo episode ``e`` of task ``t`` (index in the 50-task list) uses seed
#: ``DEMO_SEED_BASE + 10_000 * t + attempt``; evaluation uses ``EVAL_SEED_BASE + ...``.
#: Both ranges hold 10,000 seeds per task, so demo and evaluation configurations
#: never share a seed.
DEMO_SEED_BASE = 0
EVAL_SEED_BASE = 1_000_000
_SEEDS_PER_TASK = 10_000
#: Shared-scene configurations do not depend on the task: demo / evaluation episode
#: ``k`` of every shared-scene task starts from the layout of seed ``BASE + k``, so the
#: 9 tasks share one initial-state distribution and one set of evaluation scenes.
SHARED_SCENE_DEMO_SEED_BASE = 500_000
SHARED_SCENE_EVAL_SEED_BASE = 1_500_000

#: The paper's four ML45 categories (appendix table minus the 5 test tasks).
ML45_CATEGORIES = ("open&close", "pick&place", "press&pull", "others")


@lru_cache(maxsize=1)
def _task_table() -> dict:
    text = (
        resources.files("disc_modules.experiments.data")
        .joinpath("metaworld_tasks.json")
        .read_text()
    )
    return json.loads(text)


_SPLITS = ("ml45_train", "ml45_test", "all", "shared_scene")


def metaworld_tasks(split: str = "ml45_train") -> list[str]:
    """Task names (without ``-v3``) of a split.

    ``"ml45_train"`` (45), ``"ml45_test"`` (5), ``"all"`` (the 50 Meta-World
    tasks) or ``"shared_scene"`` (the 9 tasks of :mod:`disc_modules.experiments.envs.shared_scene`).
    """
    table = _task_table()
    if split == "all":
        return table["ml45_train"] + table["ml45_test"]
    if split == "shared_scene":
        return list(SHARED_SCENE_TASKS)
    if split not in _SPLITS:
        raise ValueError(f"split must be one of {', '.join(_SPLITS)}; got {split!r}.")
    return list(table[split])


def _known_tasks() -> list[str]:
    return [task for suite in registered_suites() for task in suite.tasks]


def suite_of(task: str) -> TaskSuite:
    """The :class:`~disc_modules.experiments.envs.suites.TaskSuite` serving ``task``.

    Raises:
        ValueError: no registered suite has ``task`` (the message lists the known tasks).
    """
    suite = find_suite(task)
    if suite is None:
        raise ValueError(f"Unknown Meta-World task {task!r}; known: {', '.join(_known_tasks())}.")
    return suite


def check_tasks(tasks: list[str]) -> None:
    """Raise ``ValueError`` naming every unknown task and listing the valid ones."""
    unknown = [t for t in tasks if find_suite(t) is None]
    if unknown:
        raise ValueError(
            f"Unknown Meta-World tasks {unknown}; choose from {', '.join(_known_tasks())}."
        )


def _check_task(task: str) -> str:
    suite_of(task)
    return task.removesuffix("-v3")


def task_instruction(task: str, style: str = "natural") -> str:
    """The instruction of ``task``: ``"natural"`` (written for this project) or ``"name"`` (e.g. "pick place")."""
    task = _check_task(task)
    if style == "name":
        return task.replace("-", " ")
    if style != "natural":
        raise ValueError(f"instruction style must be 'natural' or 'name', got {style!r}.")
    return suite_of(task).instruction(task)


def task_category(task: str) -> str:
    """The paper's category of ``task`` (one of :data:`ML45_CATEGORIES`); shared scene: its block."""
    task = _check_task(task)
    return suite_of(task).category(task)


def task_index(task: str) -> int:
    """A stable integer per task: 0-49 the Meta-World tasks, 50-58 the shared-scene ones."""
    task = _check_task(task)
    return _known_tasks().index(task)


def config_seed(task: str, attempt: int, purpose: str = "demo") -> int:
    """Seed of the ``attempt``-th initial configuration of ``task`` for ``"demo"`` or ``"eval"``.

    Shared-scene tasks: the same seed for every task (one initial-state distribution).
    """
    if not 0 <= attempt < _SEEDS_PER_TASK:
        raise ValueError(f"attempt must lie in [0, {_SEEDS_PER_TASK}), got {attempt}.")
    if purpose not in ("demo", "eval"):
        raise ValueError(f"purpose must be 'demo' or 'eval', got {purpose!r}.")
    task = _check_task(task)
    return suite_of(task).seed(task, attempt, purpose)


def _metaworld_seed(task: str, attempt: int, purpose: str) -> int:
    base = {"demo": DEMO_SEED_BASE, "eval": EVAL_SEED_BASE}[purpose]
    return base + _SEEDS_PER_TASK * metaworld_tasks("all").index(task) + attempt


def _shared_scene_seed(task: str, attempt: int, purpose: str) -> int:
    base = {"demo": SHARED_SCENE_DEMO_SEED_BASE, "eval": SHARED_SCENE_EVAL_SEED_BASE}
    return base[purpose] + attempt


@dataclass
class MetaWorldConfig:
    """Observation settings of a Meta-World env.

    Attributes:
        obs_mode: ``"state"`` (39-dim) or ``"pixels"`` (camera image + the state).
        camera: camera for pixels (``corner``/``corner2``/``corner3`` images are
            turned upright, they come out upside down).
        image_size: square image side in pixels.
        max_steps: episode step limit (Meta-World: 500).
    """

    obs_mode: str = "state"
    camera: str = "corner2"
    image_size: int = 128
    max_steps: int = 500


def _fast_render(env) -> None:
    """No shadows, reflections or multisampling: 65-110 ms -> 5-12 ms per frame on CPU."""
    model = env.model
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0
    model.vis.quality.offsamples = 0


def make_gym_env(task: str, config: MetaWorldConfig | None = None, render: bool = False):
    """A goal-observable Meta-World env whose configuration is drawn from its seed.

    Call ``env.seed(config_seed(...))`` before ``reset()`` to choose the
    configuration (object and goal positions). With pixels (or ``render=True``,
    for videos of state-based runs), ``env.render()`` returns a
    ``(S, S, 3)`` uint8 image of ``config.camera``.
    """
    config = config or MetaWorldConfig()
    task = _check_task(task)
    pixels = config.obs_mode == "pixels" or render
    if config.obs_mode not in ("state", "pixels"):
        raise ValueError(f"obs_mode must be 'state' or 'pixels', got {config.obs_mode!r}.")
    env = suite_of(task).make_env(task, "rgb_array" if pixels else None)
    env.max_path_length = config.max_steps
    if pixels:
        env.camera_name = config.camera
        env.width = env.height = config.image_size
        import mujoco

        # gymnasium's renderer resolves camera_name to an id only when it is built;
        # setting the name afterwards (with camera_id None) leaves the free default
        # camera in place, so the id is resolved here
        camera_id = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, config.camera)
        if camera_id < 0:
            names = [env.model.camera(i).name for i in range(env.model.ncam)]
            raise ValueError(
                f"Unknown camera {config.camera!r}; this scene has {', '.join(names)}."
            )
        renderer = env.mujoco_renderer
        renderer.camera_name, renderer.camera_id = config.camera, camera_id
        renderer.width = renderer.height = config.image_size
        env.model.vis.global_.offwidth = max(env.model.vis.global_.offwidth, config.image_size)
        env.model.vis.global_.offheight = max(env.model.vis.global_.offheight, config.image_size)
        _fast_render(env)
        env._flip_image = config.camera.startswith("corner")
    return env


def render_image(env) -> np.ndarray:
    """The env's camera image, upright, ``(S, S, 3)`` uint8."""
    frame = env.render()
    if getattr(env, "_flip_image", False):
        frame = frame[::-1, ::-1]
    return np.ascontiguousarray(frame)


#: Tasks whose scripted expert this library replaces, with the replacement's version
#: (recorded per task in a demo store, so a store made with another expert re-collects it).
EXPERT_VERSIONS: dict[str, str] = {"peg-insert-side": "grasp-hysteresis-v1"}
#: version of the shared-scene expert (:class:`~disc_modules.experiments.envs.shared_scene.SharedSceneExpert`)
SHARED_SCENE_EXPERT_VERSION = "shared-scene-v1"


def expert_version(task: str) -> str:
    """``"metaworld"`` for Meta-World's own expert, else the replacement's version."""
    task = _check_task(task)
    return suite_of(task).expert_version(task)


def expert_policy(task: str):
    """The scripted expert for ``task`` (``get_action(obs) -> (4,)``).

    Meta-World's own, except for the tasks in :data:`EXPERT_VERSIONS`:

    * ``peg-insert-side``: Meta-World's expert, while carrying the peg, puts it
      back down whenever ``|hand_z - peg_z| > 0.025``; with the peg held that
      offset sits at 0.025 (median; 74% of carrying steps within 1.5 mm), so
      the expert flips between carrying and putting down on sub-millimetre
      noise: demos of 58-387 steps with up to 30 switches, 2/30 failures. Once
      the gripper is closed on a lifted peg the test uses 0.04 instead (30/30
      successes, at most 119 steps, on the same 30 demo seeds). Diagnosis in
      docs/metaworld.md.
    """
    task = _check_task(task)
    return suite_of(task).expert(task)


def _metaworld_env(task: str, render_mode: str | None):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-v3-goal-observable"](
        seed=0, render_mode=render_mode
    )
    env._freeze_rand_vec = False  # draw a new configuration at each reset ...
    env.seeded_rand_vec = True  # ... from env.np_random, i.e. from env.seed(...)
    return env


def _metaworld_expert(task: str):
    from metaworld.policies import ENV_POLICY_MAP

    if task == "peg-insert-side":
        return _peg_insert_side_expert()
    return ENV_POLICY_MAP[f"{task}-v3"]()


def _peg_insert_side_expert():
    from metaworld.policies.sawyer_peg_insertion_side_v3_policy import (
        SawyerPegInsertionSideV3Policy,
    )

    class PegInsertSideWithGraspHysteresis(SawyerPegInsertionSideV3Policy):
        @staticmethod
        def _desired_pos(o_d):
            hand, peg = o_d["hand_pos"], o_d["peg_pos"]
            hole = np.array([-0.35, o_d["goal_pos"][1], 0.16])
            holding = o_d["gripper_distance_apart"] < 0.45 and peg[2] > 0.05
            if np.linalg.norm(hand[:2] - peg[:2]) > 0.04:
                return peg + np.array([0.0, 0.0, 0.3])
            if abs(hand[2] - peg[2]) > (0.04 if holding else 0.025):
                return peg
            if np.linalg.norm(peg[1:] - hole[1:]) > 0.03:
                return hole + np.array([0.4, 0.0, 0.0])
            return hole

    return PegInsertSideWithGraspHysteresis()


#: the 50 Meta-World v3 tasks (ML45 train + test), goal-observable, 39-value state
METAWORLD_SUITE = register_suite(
    TaskSuite(
        name="metaworld",
        tasks=tuple(metaworld_tasks("all")),
        categories=ML45_CATEGORIES,
        state_dim=39,
        instruction=lambda task: _task_table()["tasks"][task]["instruction"],
        category=lambda task: _task_table()["tasks"][task]["category"],
        seed=_metaworld_seed,
        make_env=_metaworld_env,
        expert=_metaworld_expert,
        expert_version=lambda task: EXPERT_VERSIONS.get(task, "metaworld"),
    )
)
#: the 9 shared-scene tasks (:mod:`disc_modules.experiments.envs.shared_scene`), 59-value state
SHARED_SCENE_SUITE = register_suite(
    TaskSuite(
        name="shared_scene",
        tasks=tuple(SHARED_SCENE_TASKS),
        categories=SHARED_SCENE_CATEGORIES,
        state_dim=SHARED_SCENE_STATE_DIM,
        instruction=shared_scene_instruction,
        category=lambda task: SHARED_SCENE_CATEGORIES[task_pair(task)[0]],
        seed=_shared_scene_seed,
        make_env=lambda task, render_mode: SharedSceneEnv(task, render_mode=render_mode),
        expert=SharedSceneExpert,
        expert_version=lambda task: SHARED_SCENE_EXPERT_VERSION,
        reports_achieved=True,
    )
)
