"""Shared scene: 3 blocks x 3 bowls on one Meta-World table, where only the instruction says what to do.

Every ML45 task has its own scene, so an ML45 policy can read the task from the
observation and ignore the instruction. Here all 9 tasks ("put the red block in
the yellow bowl", ...) start from **one** initial-state distribution: the three
blocks (red, green, blue) and the three bowls (yellow, purple, white) are all
present in every episode and placed at random (seeded), so neither the layout
nor any object position identifies the task. This is the simulated counterpart
of the paper's real-robot shared-scene experiment (3 objects x 3 containers).

The env reuses Meta-World's Sawyer, table and ``SawyerXYZEnv`` machinery (mocap
control, 4-dim actions, frame skip 5, 500-step limit); the scene XML
(``envs/assets/shared_scene.xml``) and this class are the library's own.

State observation, 59 float values (:data:`STATE_LAYOUT`):

=========  =====================================================
0-2        hand (end-effector) position
3          gripper opening (0 closed, 1 open)
4-24       blocks red, green, blue: position (3) + quaternion (4) each
25-33      bowls yellow, purple, white: position (3) each
34-58      indices 0-24 of the previous step (Meta-World's frame stacking)
=========  =====================================================

There is no goal entry (Meta-World's last 3 values): the goal is the
instructed bowl, and putting it in the observation would tell the task.

Success: the instructed block rests in the instructed bowl, i.e. its centre is
within :data:`INSIDE_HALF_WIDTH` of the bowl's centre along x and y, below
:data:`INSIDE_MAX_Z`, and neither finger pad touches it. A block in another
bowl is a failure; ``info["achieved"]`` reports the first (block, bowl) pair
that held (``-1`` none; ``3 * block + bowl`` otherwise) and ``info["lifted"]``
the first block picked up above :data:`LIFTED_Z` (``-1`` none): what the policy
went for, whether or not it finished.

Registered with gymnasium as ``disc_modules/SharedScene-v0`` (``gymnasium.make(GYM_ID,
task=...)``; ``reset(seed=s)`` seeds the layout).

Layouts: :func:`sample_layout` draws the 6 positions from the env's seeded RNG
and redraws, from the same stream, until no two items are closer than their
minimum spacing, so a seed always gives the same non-overlapping scene.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np
from gymnasium.spaces import Box

__all__ = [
    "BLOCKS",
    "BOWLS",
    "SHARED_SCENE_TASKS",
    "SHARED_SCENE_CATEGORIES",
    "STATE_DIM",
    "STATE_LAYOUT",
    "INSIDE_HALF_WIDTH",
    "INSIDE_MAX_Z",
    "LIFTED_Z",
    "is_shared_scene_task",
    "shared_scene_task",
    "task_pair",
    "shared_scene_instruction",
    "sample_layout",
    "SharedSceneEnv",
    "SharedSceneExpert",
    "GYM_ID",
    "register_gym_env",
]

#: block colours, in the state's order
BLOCKS = ("red", "green", "blue")
#: bowl colours, in the state's order
BOWLS = ("yellow", "purple", "white")

#: the 9 task names, ``"<block>-block-in-<bowl>-bowl"``, block-major
SHARED_SCENE_TASKS = tuple(f"{b}-block-in-{c}-bowl" for b in BLOCKS for c in BOWLS)
#: categories of the summary table: the instructed block
SHARED_SCENE_CATEGORIES = tuple(f"{b} block" for b in BLOCKS)

STATE_DIM = 59
STATE_LAYOUT = {
    "hand": slice(0, 3),
    "gripper": slice(3, 4),
    "blocks": slice(4, 25),
    "bowls": slice(25, 34),
    "previous": slice(34, 59),
}

#: a block's centre must lie within this distance of a bowl's centre along x and y
#: (bowl inner half-width 0.04, block radius 0.02: 0.035 allows a block leaning on a wall)
INSIDE_HALF_WIDTH = 0.035
#: ... and below this height (a block resting on the bowl floor sits at ~0.024)
INSIDE_MAX_Z = 0.045
#: a block whose centre rises above this height has been picked up (resting: 0.02)
LIFTED_Z = 0.06

#: placement area on the table (x, y) and minimum centre distances
_AREA_LOW = np.array([-0.22, 0.50])
_AREA_HIGH = np.array([0.22, 0.84])
_MIN_BOWL_BOWL = 0.14
_MIN_BOWL_BLOCK = 0.09
_MIN_BLOCK_BLOCK = 0.07
_MAX_LAYOUT_DRAWS = 10_000
_BLOCK_Z = 0.02


def is_shared_scene_task(task: str) -> bool:
    """Whether ``task`` names a shared-scene task."""
    return task in SHARED_SCENE_TASKS


def shared_scene_task(block: str, bowl: str) -> str:
    """The task name of (``block``, ``bowl``); an unknown colour lists the valid ones."""
    if block not in BLOCKS:
        raise ValueError(f"Unknown block {block!r}; the shared scene has {', '.join(BLOCKS)}.")
    if bowl not in BOWLS:
        raise ValueError(f"Unknown bowl {bowl!r}; the shared scene has {', '.join(BOWLS)}.")
    return f"{block}-block-in-{bowl}-bowl"


def task_pair(task: str) -> tuple[int, int]:
    """``(block index, bowl index)`` of a shared-scene task."""
    if task not in SHARED_SCENE_TASKS:
        raise ValueError(
            f"Unknown shared-scene task {task!r}; choose from {', '.join(SHARED_SCENE_TASKS)}."
        )
    k = SHARED_SCENE_TASKS.index(task)
    return k // len(BOWLS), k % len(BOWLS)


def shared_scene_instruction(task: str) -> str:
    """``"put the red block in the yellow bowl"`` for ``"red-block-in-yellow-bowl"``."""
    block, bowl = task_pair(task)
    return f"put the {BLOCKS[block]} block in the {BOWLS[bowl]} bowl"


def sample_layout(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Draw block and bowl positions ``(3, 2)`` each (x, y) with no two items too close.

    Redraws from the same generator until the spacing holds, so a seeded
    generator always yields the same layout.
    """
    for _ in range(_MAX_LAYOUT_DRAWS):
        xy = rng.uniform(_AREA_LOW, _AREA_HIGH, size=(6, 2))
        bowls, blocks = xy[:3], xy[3:]
        if (
            _min_pair_distance(bowls, bowls) >= _MIN_BOWL_BOWL
            and _min_pair_distance(blocks, blocks) >= _MIN_BLOCK_BLOCK
            and _min_pair_distance(bowls, blocks, same=False) >= _MIN_BOWL_BLOCK
        ):
            return blocks, bowls
    raise RuntimeError("no non-overlapping layout found; the placement area is too small")


def _min_pair_distance(a: np.ndarray, b: np.ndarray, same: bool = True) -> float:
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    if same:
        d = d[np.triu_indices(len(a), k=1)]
    return float(d.min())


def _asset_root() -> Path:
    """A directory mirroring Meta-World's assets with the shared-scene XML beside theirs.

    MuJoCo resolves the XML's includes (robot, table, textures) relative to the
    model file, so the file must sit in a ``sawyer_xyz/`` folder next to
    Meta-World's ``scene/``, ``objects/`` and ``textures/``: these are linked,
    not copied. The folder is keyed by the XML's content and Meta-World's path
    and made visible atomically (concurrent workers may race to create it).
    """
    import metaworld

    assets = Path(metaworld.__file__).resolve().parent / "assets"
    xml = (
        resources.files("disc_modules.experiments.envs")
        .joinpath("assets/shared_scene.xml")
        .read_bytes()
    )
    key = hashlib.sha256(xml + str(assets).encode()).hexdigest()[:16]
    root = Path(tempfile.gettempdir()) / f"disc_modules_shared_scene_{key}"
    if (root / "sawyer_xyz" / "shared_scene.xml").exists():
        return root
    staging = Path(tempfile.mkdtemp(prefix=root.name + ".", dir=root.parent))
    (staging / "sawyer_xyz").mkdir()
    (staging / "sawyer_xyz" / "shared_scene.xml").write_bytes(xml)
    for name in ("scene", "objects", "textures"):
        (staging / name).symlink_to(assets / name, target_is_directory=True)
    try:
        os.rename(staging, root)
    except OSError:  # another process made it first
        for name in ("scene", "objects", "textures"):
            (staging / name).unlink()
        (staging / "sawyer_xyz" / "shared_scene.xml").unlink()
        (staging / "sawyer_xyz").rmdir()
        staging.rmdir()
    return root


def _env_class():
    """The env class, built on first use so importing this module needs no Meta-World."""
    global _SharedSceneEnv
    if _SharedSceneEnv is not None:
        return _SharedSceneEnv
    import mujoco
    from metaworld.sawyer_xyz_env import SawyerXYZEnv
    from scipy.spatial.transform import Rotation

    class SharedSceneSawyer(SawyerXYZEnv):
        """The Sawyer with 3 blocks and 3 bowls; success for one (block, bowl) pair."""

        def __init__(self, task: str, render_mode=None, camera_name=None, width=480, height=480):
            self._block, self._bowl = task_pair(task)
            self.task = task
            super().__init__(
                hand_low=(-0.5, 0.40, 0.05),
                hand_high=(0.5, 1.0, 0.5),
                render_mode=render_mode,
                camera_name=camera_name,
                width=width,
                height=height,
            )
            self.hand_init_pos = np.array([0.0, 0.6, 0.2])
            self._random_reset_space = Box(
                np.zeros(1), np.ones(1), dtype=np.float64
            )  # unused: layouts come from sample_layout
            self.goal_space = Box(
                np.array([-1.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0]), dtype=np.float64
            )
            self._target_pos = np.array([0.0, 0.75, 0.05])
            self._set_task_called = True
            self._partially_observable = False
            self._achieved = -1
            self._lifted = -1
            self._block_geoms = [self.model.geom(f"objGeom{i}").id for i in range(3)]

        @property
        def model_name(self) -> str:
            return str(_asset_root() / "sawyer_xyz" / "shared_scene.xml")

        @cached_property
        def sawyer_observation_space(self) -> Box:
            return Box(np.full(STATE_DIM, -np.inf), np.full(STATE_DIM, np.inf), dtype=np.float64)

        # --- observations -------------------------------------------------
        def _dynamic_obs(self) -> np.ndarray:
            """Hand, gripper, blocks (pos + quat): the 25 values that are frame-stacked."""
            right, left = self.data.body("rightclaw"), self.data.body("leftclaw")
            gripper = np.clip(np.linalg.norm(right.xpos - left.xpos) / 0.1, 0.0, 1.0)
            blocks = [
                np.hstack(
                    (
                        self.data.body(f"obj{i}").xpos,
                        Rotation.from_matrix(
                            self.data.geom(f"objGeom{i}").xmat.reshape(3, 3)
                        ).as_quat(),
                    )
                )
                for i in range(3)
            ]
            return np.hstack([self.get_endeff_pos(), gripper, *blocks])

        def _get_curr_obs_combined_no_goal(self) -> np.ndarray:
            return self._dynamic_obs()

        def _bowl_positions(self) -> np.ndarray:
            return np.stack([self.data.body(f"bowl{j}").xpos for j in range(3)])

        def _get_obs(self) -> np.ndarray:
            current = self._dynamic_obs()
            obs = np.hstack((current, self._bowl_positions().ravel(), self._prev_obs))
            self._prev_obs = current
            return obs

        def _get_pos_goal(self) -> np.ndarray:
            return self._bowl_positions()[self._bowl]

        # --- reset ----------------------------------------------------------
        def _place_blocks(self, blocks: np.ndarray) -> None:
            for i in range(3):
                qpos = self.data.joint(f"obj{i}joint").qpos
                qpos[:] = np.array([*blocks[i], _BLOCK_Z, 1.0, 0.0, 0.0, 0.0])
                self.data.joint(f"obj{i}joint").qvel[:] = 0.0

        def reset_model(self) -> np.ndarray:
            # Everything is placed before the hand is driven home, so the settled
            # state depends on the seed only (not on where the last episode left
            # the static bowls); the blocks are put back exactly afterwards.
            blocks, bowls = sample_layout(self.np_random)
            for j in range(3):
                self.model.body(f"bowl{j}").pos = np.array([*bowls[j], 0.0])
            self._place_blocks(blocks)
            self._reset_hand()
            self._place_blocks(blocks)
            mujoco.mj_forward(self.model, self.data)
            self._target_pos = np.array([*bowls[self._bowl], 0.05])
            self._achieved = -1
            self._lifted = -1
            self._prev_obs = self._dynamic_obs()
            return self._get_obs()

        def reset(self, seed=None, options=None):
            if seed is not None:  # gymnasium's way; the same as env.seed(seed) before reset()
                self.seed(seed)
            self.curr_path_length = 0
            # MujocoEnv.reset: one reset_model (SawyerXYZEnv.reset would draw twice
            # and rewrite a frame-stacking slice that is laid out differently here)
            obs, info = super(SawyerXYZEnv, self).reset()
            return obs.astype(np.float64), info

        # --- success --------------------------------------------------------
        def placed(self) -> np.ndarray:
            """``(3, 3)`` bool: block i rests in bowl j (inside, low, not held)."""
            bowls = self._bowl_positions()
            out = np.zeros((3, 3), dtype=bool)
            for i in range(3):
                pos = self.data.body(f"obj{i}").xpos
                if pos[2] > INSIDE_MAX_Z or self.touching_object(self._block_geoms[i]):
                    continue
                inside = np.all(np.abs(bowls[:, :2] - pos[:2]) < INSIDE_HALF_WIDTH, axis=-1)
                out[i] = inside
            return out

        def evaluate_state(self, obs, action):
            placed = self.placed()
            if self._achieved < 0 and placed.any():
                i, j = np.argwhere(placed)[0]
                self._achieved = int(3 * i + j)
            if self._lifted < 0:
                heights = [self.data.body(f"obj{i}").xpos[2] for i in range(3)]
                if max(heights) > LIFTED_Z:
                    self._lifted = int(np.argmax(heights))
            success = bool(placed[self._block, self._bowl])
            return float(success), {
                "success": float(success),
                "achieved": self._achieved,
                "lifted": self._lifted,
                "near_object": 0.0,
                "grasp_success": 0.0,
                "grasp_reward": 0.0,
                "in_place_reward": float(success),
                "obj_to_target": 0.0,
                "unscaled_reward": float(success),
            }

    _SharedSceneEnv = SharedSceneSawyer
    return _SharedSceneEnv


_SharedSceneEnv = None


def SharedSceneEnv(task: str, render_mode: str | None = None, **kwargs):  # noqa: N802 - factory
    """A shared-scene env whose success is ``task``'s; call ``env.seed(s)`` before ``reset()``."""
    task_pair(task)  # clear error before any MuJoCo work
    return _env_class()(task, render_mode=render_mode, **kwargs)


class SharedSceneExpert:
    """Scripted pick-and-place for one (block, bowl) pair, on the 59-dim state.

    Meta-World's pick-place expert generalised: hover over the block, descend,
    close, lift and carry at a height that clears the other blocks and the
    bowl walls, descend over the bowl, open. Stateless (a function of the
    observation), like Meta-World's experts.
    """

    carry_z = 0.16  # hand height while carrying
    release_z = 0.075  # hand height at which the block is let go over the bowl

    def __init__(self, task: str):
        self.block, self.bowl = task_pair(task)

    def _parse(self, obs: np.ndarray) -> dict:
        b = 4 + 7 * self.block
        c = 25 + 3 * self.bowl
        return {
            "hand": obs[0:3],
            "gripper": obs[3],
            "block": obs[b : b + 3],
            "bowl": obs[c : c + 3],
        }

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        o = self._parse(np.asarray(obs, dtype=np.float64))
        hand, block, bowl = o["hand"], o["block"] + np.array([-0.005, 0.0, 0.0]), o["bowl"]
        grab = 1.0 if np.linalg.norm(hand - block) < 0.07 else -1.0
        lifted = block[2] > 0.04
        if not lifted and np.linalg.norm(hand[:2] - block[:2]) > 0.02:
            target = block + np.array([0.0, 0.0, 0.1])  # hover over the block
        elif not lifted and abs(hand[2] - block[2]) > 0.05 and o["gripper"] > 0.73:
            target = block + np.array([0.0, 0.0, 0.03])  # descend onto it
        elif o["gripper"] > 0.73:
            target = hand  # wait for the fingers to close
        elif np.linalg.norm(block[:2] - bowl[:2]) > 0.015:
            target = np.array([bowl[0], bowl[1], self.carry_z])  # carry over the bowl
            if hand[2] < self.carry_z - 0.04:  # lift first, then travel
                target = np.array([hand[0], hand[1], self.carry_z])
        else:
            target = np.array([bowl[0], bowl[1], self.release_z])
            if hand[2] < self.release_z + 0.01:
                grab = -1.0  # over the bowl and low: let go
        delta = np.clip(10.0 * (target - hand), -1.0, 1.0)
        return np.hstack([delta, grab]).astype(np.float32)


#: gymnasium id: ``gymnasium.make(GYM_ID, task="red-block-in-yellow-bowl")``
GYM_ID = "disc_modules/SharedScene-v0"


def register_gym_env() -> None:
    """Register :data:`GYM_ID` with gymnasium (done on import of this module; idempotent)."""
    import gymnasium

    if GYM_ID not in gymnasium.registry:
        gymnasium.register(
            GYM_ID,
            entry_point="disc_modules.experiments.envs.shared_scene:SharedSceneEnv",
            max_episode_steps=500,
            kwargs={"task": SHARED_SCENE_TASKS[0]},
        )


register_gym_env()
