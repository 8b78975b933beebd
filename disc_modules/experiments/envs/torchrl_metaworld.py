"""TorchRL wrapping of the seeded Meta-World envs."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Composite, Unbounded
from torchrl.envs import GymWrapper, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.envs.transforms import Compose, InitTracker, RenameTransform

from disc_modules.experiments.envs.metaworld import (
    MetaWorldConfig,
    config_seed,
    make_gym_env,
    render_image,
    suite_of,
    task_instruction,
)
from disc_modules.experiments.envs.transforms import InstructionTransform
from disc_modules.experiments.evaluate import configurations_of
from disc_modules.keys import EXPERT_STATE_KEY, IMAGE_KEY, STATE_KEY

__all__ = [
    "SeededMetaWorld",
    "MetaWorldTorchRLEnv",
    "make_torchrl_env",
    "make_expert_env",
    "MetaWorldEnvFactory",
    "heldout_configuration_env_fns",
    "evaluation_env_fns",
]


class SeededMetaWorld(gym.Env):
    """Gymnasium view of a Meta-World task for TorchRL's ``GymWrapper``.

    * each reset seeds the next configuration from ``seeds`` (cycled);
    * actions are clipped to [-1, 1] (as the env does internally);
    * ``terminated`` at the first success, ``truncated`` at ``max_steps``;
    * ``info["success"]`` is a float32 array; observations are float32 (and an
      upright uint8 image in pixel mode);
    * shared-scene tasks also report ``info["achieved"]`` (int64: the first
      (block, bowl) pair placed so far, ``3 * block + bowl``, or ``-1``) and
      ``info["lifted"]`` (the first block picked up, or ``-1``);
    * ``expert_state=True`` also returns the simulator's float64 state
      (``"mw_expert_state"``) for the scripted expert of demo collection;
    * ``post_success_steps = n > 0`` ends the episode ``n`` steps after the first
      success instead of at it (demo collection only: states at and past the goal);
    * ``diagnostics=True`` also reports ``info["obj_to_target"]`` (float32: the
      distance the task's success test thresholds, from Meta-World's own info) and
      ``info["tcp_to_hand"]`` (float32: how far the gripper centre, the point reach's
      test measures, sits from the hand position the observation reports at 0:3).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        task: str,
        seeds: list[int],
        config: MetaWorldConfig,
        video: bool = False,
        expert_state: bool = False,
        post_success_steps: int = 0,
        diagnostics: bool = False,
    ):
        if not seeds:
            raise ValueError("SeededMetaWorld needs at least one configuration seed.")
        if post_success_steps < 0:
            raise ValueError(f"post_success_steps must be >= 0, got {post_success_steps}.")
        self.post_success_steps = post_success_steps
        self._succeeded_at: int | None = None
        self.env = make_gym_env(task, config, render=video)
        self.seeds = list(seeds)
        self.config = config
        self.video = video
        self.expert_state = expert_state
        self.diagnostics = diagnostics
        if diagnostics and not hasattr(self.env.unwrapped, "tcp_center"):
            raise ValueError(
                f"diagnostics=True needs a Sawyer env with a gripper centre (tcp_center); "
                f"{task!r} has none."
            )
        self._episode = 0
        self._steps = 0
        self.reports_achieved = suite_of(task).reports_achieved
        state_dim = self.env.observation_space.shape[0]  # 39 (Meta-World) or 59 (shared scene)
        spaces = {"mw_state": gym.spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)}
        if expert_state:
            spaces["mw_expert_state"] = gym.spaces.Box(-np.inf, np.inf, (state_dim,), np.float64)
        if config.obs_mode == "pixels":
            s = config.image_size
            spaces["mw_image"] = gym.spaces.Box(0, 255, (s, s, 3), np.uint8)
        if video:
            s = config.image_size
            spaces["mw_pixels"] = gym.spaces.Box(0, 255, (s, s, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)

    def _obs(self, state: np.ndarray) -> dict:
        obs = {"mw_state": state.astype(np.float32)}
        if self.expert_state:
            obs["mw_expert_state"] = np.asarray(state, np.float64)
        if self.config.obs_mode == "pixels" or self.video:
            image = render_image(self.env)
            if self.config.obs_mode == "pixels":
                obs["mw_image"] = image
            if self.video:
                obs["mw_pixels"] = image
        return obs

    def reset(self, seed=None, options=None):
        self.env.seed(self.seeds[self._episode % len(self.seeds)])
        self._episode += 1
        self._steps = 0
        self._succeeded_at = None
        state, _ = self.env.reset()
        return self._obs(state), self._info(False, {}, state)

    def _info(self, success: bool, env_info: dict, state: np.ndarray) -> dict:
        info = {"success": np.asarray(success, np.float32)}
        if self.reports_achieved:
            for key in ("achieved", "lifted"):
                info[key] = np.asarray(env_info.get(key, -1), np.int64)
        if self.diagnostics:
            # reset reports no distance (Meta-World's info starts with the first step)
            info["obj_to_target"] = np.asarray(env_info.get("obj_to_target", np.nan), np.float32)
            tcp = self.env.unwrapped.tcp_center
            info["tcp_to_hand"] = np.asarray(np.linalg.norm(tcp - state[0:3]), np.float32)
        return info

    def step(self, action):
        state, reward, _, _, info = self.env.step(np.clip(action, -1.0, 1.0))
        self._steps += 1
        success = bool(info["success"])
        if success and self._succeeded_at is None:
            self._succeeded_at = self._steps
        at_limit = self._steps >= self.config.max_steps
        # terminated: the first success, or post_success_steps after it (or the step
        # limit, whichever comes first); truncated: the step limit without a success.
        # Once set, terminated stays set if a finished env is stepped on (a ParallelEnv
        # worker steps all its envs); no rollout reads those steps.
        terminated = self._succeeded_at is not None and (
            at_limit or self._steps - self._succeeded_at >= self.post_success_steps
        )
        truncated = at_limit and not terminated
        return (
            self._obs(state), float(reward), terminated, truncated,
            self._info(success, info, state),
        )  # fmt: skip

    def close(self):
        self.env.close()


def _wrapped(
    task: str,
    seeds: list[int],
    config: MetaWorldConfig,
    video: bool,
    expert_state: bool,
    device: str | torch.device = "cpu",
    post_success_steps: int = 0,
    diagnostics: bool = False,
) -> tuple[GymWrapper, RenameTransform]:
    """``GymWrapper(SeededMetaWorld)`` reading the info entries, and its key renaming."""
    gym_env = SeededMetaWorld(
        task, seeds, config, video, expert_state, post_success_steps, diagnostics
    )
    base = GymWrapper(gym_env, device=device)
    # reads info["success"] (and "achieved"); the spec is given so that no dummy
    # rollout (which would consume a configuration seed) is needed to discover it
    info_spec = {"success": Unbounded((), dtype=torch.float32)}
    if gym_env.reports_achieved:
        info_spec["achieved"] = Unbounded((), dtype=torch.int64)
        info_spec["lifted"] = Unbounded((), dtype=torch.int64)
    if diagnostics:
        info_spec["obj_to_target"] = Unbounded((), dtype=torch.float32)
        info_spec["tcp_to_hand"] = Unbounded((), dtype=torch.float32)
    base.set_info_dict_reader(default_info_dict_reader(list(info_spec), spec=Composite(info_spec)))
    in_keys, out_keys = ["mw_state"], [STATE_KEY]
    if config.obs_mode == "pixels":
        in_keys.append("mw_image")
        out_keys.append(IMAGE_KEY)
    if video:
        in_keys.append("mw_pixels")
        out_keys.append("pixels")
    if expert_state:
        in_keys.append("mw_expert_state")
        out_keys.append(EXPERT_STATE_KEY)
    return base, RenameTransform(in_keys=in_keys, out_keys=out_keys)


def MetaWorldTorchRLEnv(  # noqa: N802 - a factory that reads like a class
    task: str,
    seeds: list[int],
    config: MetaWorldConfig,
    instruction: str | list[str],
    device: str | torch.device = "cpu",
    video: bool = False,
    diagnostics: bool = False,
) -> TransformedEnv:
    """``GymWrapper(SeededMetaWorld)`` with VLA keys, the success flag and the instruction.

    ``video=True`` adds the camera frame as ``"pixels"`` (HWC uint8) for
    :func:`disc_modules.experiments.video.record_episode`; ``diagnostics=True`` adds
    ``"obj_to_target"`` and ``"tcp_to_hand"`` (see :class:`SeededMetaWorld`).
    """
    base, rename = _wrapped(
        task, seeds, config, video, expert_state=False, device=device, diagnostics=diagnostics
    )
    return TransformedEnv(
        base,
        Compose(
            rename,
            InstructionTransform(instruction),
            InitTracker(),  # "is_init" marks episode starts (temporal ensembling resets on it)
        ),
    )


def make_expert_env(
    task: str,
    seeds: list[int],
    config: MetaWorldConfig,
    post_success_steps: int = 0,
    diagnostics: bool = False,
) -> TransformedEnv:
    """The demo-collection env of ``task``: the VLA observation keys plus ``"expert_state"``.

    Reset ``k`` starts from configuration ``seeds[k % len(seeds)]``; episodes end
    ``post_success_steps`` after the first success (``terminated``; 0: at it) or at
    ``config.max_steps`` (``truncated``). No instruction or init flag is attached:
    the scripted expert reads neither. ``diagnostics=True``: as in :class:`SeededMetaWorld`.
    """
    base, rename = _wrapped(
        task, seeds, config, video=False, expert_state=True,
        post_success_steps=post_success_steps, diagnostics=diagnostics,
    )  # fmt: skip
    return TransformedEnv(base, rename)


def make_torchrl_env(
    task: str,
    seeds: list[int],
    config: MetaWorldConfig | None = None,
    instruction_style: str = "natural",
    device: str | torch.device = "cpu",
    video: bool = False,
    instructions: list[str] | None = None,
    diagnostics: bool = False,
):
    """A TorchRL env of ``task`` that cycles through the given configuration seeds.

    Observations: ``("observation","state")`` (39 float32; shared scene: 59), for pixels also
    ``("observation","image")`` (S, S, 3 uint8); ``"language_instruction"``;
    ``"success"`` (bool, from ``info["success"]``). Episodes stop at the step
    limit or at the first success (success "at any step" is then the last step's).

    Args:
        task: Meta-World task name.
        seeds: configuration seeds for successive resets (cycled).
        config: observation settings.
        instruction_style: ``"natural"`` or ``"name"``.
        device: device of the env's tensors.
        video: also render the camera as ``"pixels"`` (for episode videos).
        instructions: instead of the task's one instruction, these, cycled over
            episodes as the seeds are (e.g. held-out paraphrases).
        diagnostics: also report ``"obj_to_target"`` and ``"tcp_to_hand"`` per step
            (see :class:`SeededMetaWorld`).
    """
    return MetaWorldTorchRLEnv(
        task,
        seeds,
        config or MetaWorldConfig(),
        instructions or task_instruction(task, instruction_style),
        device=device,
        video=video,
        diagnostics=diagnostics,
    )


@dataclass(frozen=True, eq=False)  # hashed by identity, as the functools.partial it replaces
class MetaWorldEnvFactory:
    """A picklable evaluation-env factory: calling it is ``make_torchrl_env`` with these.

    :func:`disc_modules.experiments.evaluate.make_task_env` asks a list of them for one
    :class:`~disc_modules.experiments.envs.metaworld_batch.MetaWorldBatchEnv` (:meth:`batched_env`):
    the same envs and outputs as a ``SerialEnv`` of the calls, without TorchRL's
    per-sub-env wrapping (``python benchmarks/env_batch.py``).

    Attributes:
        task: Meta-World (or shared-scene) task name.
        seeds: configuration seeds for successive resets (cycled).
        config: observation settings.
        instruction_style: ``"natural"`` or ``"name"`` (used without ``instructions``).
        device: device of the env's tensors.
        instructions: cycled over the episodes instead of the task's one instruction.
    """

    task: str
    seeds: tuple[int, ...]
    config: MetaWorldConfig = field(default_factory=MetaWorldConfig)
    instruction_style: str = "natural"
    device: str | torch.device = "cpu"
    instructions: tuple[str, ...] | None = None

    def __call__(self) -> TransformedEnv:
        return make_torchrl_env(
            self.task,
            list(self.seeds),
            self.config,
            self.instruction_style,
            device=self.device,
            instructions=None if self.instructions is None else list(self.instructions),
        )

    def episode_instructions(self) -> list[str]:
        """The instructions the env's episodes cycle through."""
        return list(self.instructions or [task_instruction(self.task, self.instruction_style)])

    @staticmethod
    def batchable(factories: Sequence) -> bool:
        """Whether one ``MetaWorldBatchEnv`` can hold ``factories``' envs: all of this
        class, state observations, one device and one suite."""
        return (
            bool(factories)
            and all(isinstance(f, MetaWorldEnvFactory) for f in factories)
            and all(f.config.obs_mode == "state" for f in factories)
            and len({str(f.device) for f in factories}) == 1
            and len({id(suite_of(f.task)) for f in factories}) == 1
        )

    @staticmethod
    def batched_env(factories: Sequence[MetaWorldEnvFactory]):
        """One ``MetaWorldBatchEnv`` over ``factories``' envs, in order.

        Raises:
            ValueError: factories it cannot hold (see :meth:`batchable`).
        """
        from disc_modules.experiments.envs.metaworld_batch import MetaWorldBatchEnv

        if not MetaWorldEnvFactory.batchable(factories):
            raise ValueError(
                "MetaWorldBatchEnv holds state-observation MetaWorldEnvFactory envs of one "
                "suite on one device; step other factories in a SerialEnv."
            )
        gym_envs = [SeededMetaWorld(f.task, list(f.seeds), f.config) for f in factories]
        return MetaWorldBatchEnv(
            gym_envs, [f.episode_instructions() for f in factories], device=factories[0].device
        )


def heldout_configuration_env_fns(
    task: str, episodes: int, instruction_style: str = "natural"
) -> list[MetaWorldEnvFactory]:
    """One state-observation env factory per held-out configuration of ``task``.

    Factory ``k`` builds an env that always starts from ``config_seed(task, k, "eval")``,
    so :func:`disc_modules.experiments.evaluate.evaluate_tasks` runs all ``episodes`` in one round,
    one batched policy call per step (episode ``k`` = configuration ``k``), and an env
    built from them can be reused for another policy on the same configurations.
    """
    return [
        MetaWorldEnvFactory(
            task,
            (config_seed(task, k, "eval"),),
            MetaWorldConfig(obs_mode="state"),
            instruction_style,
        )  # fmt: skip
        for k in range(episodes)
    ]


def evaluation_env_fns(
    tasks: list[str],
    episodes: int,
    config: MetaWorldConfig | None = None,
    instruction_style: str = "natural",
    *,
    envs_per_task: int = 1,
    seed_offset: int = 0,
    instructions: str = "canonical",
    device: str | torch.device = "cpu",
) -> list[MetaWorldEnvFactory]:
    """The env factories of a multi-task evaluation: ``envs_per_task`` (E) per task, task-major.

    Task ``t``'s copy ``j`` runs its configurations ``j, j + E, ...`` of
    ``config_seed(t, k, "eval")`` for ``k`` in ``[seed_offset, seed_offset + episodes)``,
    each episode with the instruction a single env would give it (string ``k mod n`` of
    the set), so :func:`disc_modules.experiments.evaluate.evaluate_tasks` with
    ``EvalConfig(episodes_per_task=ceil(episodes / E), envs_per_task=E)`` runs the same
    episodes for any E; more copies only batch more envs into each policy call.

    Args:
        tasks: task names (Meta-World or shared scene).
        episodes: evaluation episodes per task.
        config: observation settings (default: ``MetaWorldConfig()``).
        instruction_style: ``"natural"`` or ``"name"`` (for ``"canonical"``).
        envs_per_task: E, the copies of each task stepped together.
        seed_offset: the first configuration index ``k``.
        instructions: one of :data:`disc_modules.experiments.data.paraphrases.INSTRUCTION_SETS`:
            ``"canonical"`` (the task's own, in ``instruction_style``), ``"train"`` or
            ``"heldout"`` paraphrases, cycled over the episodes.
        device: device of the envs' tensors.

    Returns:
        ``len(tasks) * E`` factories, task ``t``'s copies at ``[t * E, (t + 1) * E)``.

    Raises:
        ValueError: ``envs_per_task`` outside ``[1, episodes]``, or an unknown set name.
    """
    from disc_modules.experiments.data.paraphrases import instruction_set

    if not 1 <= envs_per_task <= episodes:
        raise ValueError(
            f"evaluation_env_fns needs 1 <= envs_per_task <= episodes (a copy with no "
            f"episode would run none), got {envs_per_task} envs per task for {episodes} "
            f"episodes."
        )
    wordings = {  # an unknown set name or task fails here, before any env is built
        t: None if instructions == "canonical" else instruction_set(t, instructions) for t in tasks
    }
    seeds = range(seed_offset, seed_offset + episodes)
    return [
        MetaWorldEnvFactory(
            t,
            tuple(
                configurations_of(
                    [config_seed(t, k, "eval") for k in seeds], episodes, envs_per_task, j
                )
            ),
            config or MetaWorldConfig(),
            instruction_style,
            device=device,
            instructions=None
            if wordings[t] is None
            else tuple(configurations_of(wordings[t], episodes, envs_per_task, j)),
        )
        for t in tasks
        for j in range(envs_per_task)
    ]
