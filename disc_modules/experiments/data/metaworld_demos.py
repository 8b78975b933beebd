"""Scripted-expert demonstrations for Meta-World, stored as memmap TensorDicts.

Demos live in a :mod:`disc_modules.experiments.data.storage` store (one memmap TensorDict per
task, made visible atomically): a killed collection never leaves a half-written
task that :func:`load_demos` would read, and rerunning :func:`collect_demos`
keeps finished tasks and redoes the rest.

Each transition holds the TorchRL VLA keys ``("observation","state")`` (39
float32; 59 in the shared scene), ``("observation","image")`` in pixel mode (S, S, 3 uint8),
``"action"`` (4, clipped to [-1, 1]), plus ``"task_id"``, ``"episode"`` (unique
over the storage), ``"step"`` and TorchRL's ``("next", "done" | "terminated" |
"truncated")`` (``(1,)`` bool). Episodes end at the expert's first success, or
``DemoConfig.post_success_steps`` expert steps after it.

Each attempt is a TorchRL ``env.rollout`` of :class:`ScriptedExpertActor` on
:func:`make_expert_env`. Tasks run in a process pool, one task per worker, not in a
collector over a ``ParallelEnv``: the task is what is written atomically and
resumed, and its failed attempts are retried along its own seed sequence, which a
collector's fixed-size batches across envs would cut across.

Collection is safe to start from several processes: it holds the store's write
lock (a second collector into the same directory waits, then reuses what the
first wrote), and under ``torchrun`` only rank 0 collects while the other ranks
wait for its tasks. Collection workers exit when the collecting process dies,
even when it is killed with SIGKILL.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import torch
from tensordict import TensorDict

from disc_modules.experiments.data.storage import (
    distributed_rank,
    finished_tasks,
    open_store,
    order_tasks,
    read_store,
    record_task,
    store_lock,
    wait_for_tasks,
    write_task,
)
from disc_modules.experiments.envs.expert_actor import ScriptedExpertActor
from disc_modules.experiments.envs.metaworld import (
    MetaWorldConfig,
    config_seed,
    expert_version,
    metaworld_tasks,
    task_index,
    task_instruction,
)
from disc_modules.experiments.envs.torchrl_metaworld import make_expert_env
from disc_modules.keys import (
    ACTION_KEY,
    DONE_KEYS,
    EPISODE_KEY,
    IMAGE_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
)

__all__ = [
    "DemoConfig",
    "DemoSet",
    "MIN_DEMOS_FOR_WORKERS",
    "collect_demos",
    "collect_task",
    "load_demos",
]

MIN_DEMOS_FOR_WORKERS = 40
"""Fewest demos still to collect for which :func:`collect_demos` starts worker processes."""


@dataclass
class DemoConfig:
    """What to collect.

    Attributes:
        tasks: Meta-World task names (default: the 45 ML45 train tasks), or
            shared-scene ones (``metaworld_tasks("shared_scene")``).
        demos_per_task: successful demonstrations per task (paper setting: 100).
        max_attempts_per_task: give up on a task after this many episodes.
        env: observation settings (state or pixels, camera, size, step limit).
        workers: processes collecting tasks in parallel. A collection of fewer than
            :data:`MIN_DEMOS_FOR_WORKERS` demos runs in this process whatever this says:
            starting a spawned worker (its torch and MuJoCo imports) costs more than
            such a collection (4 state demos: 2.6 s in process, 30.6 s with 2 workers,
            measured here beside two training jobs). The demos are the same either way.
        post_success_steps: expert steps kept after each demo's first success (0:
            demos end at it, as Meta-World's success test ends an evaluation
            episode). With n > 0 the demos also hold states at and past the goal.
    """

    tasks: list[str] = field(default_factory=lambda: metaworld_tasks("ml45_train"))
    demos_per_task: int = 100
    max_attempts_per_task: int = 1000
    env: MetaWorldConfig = field(default_factory=MetaWorldConfig)
    workers: int = 2
    post_success_steps: int = 0


def collect_task(
    task: str,
    task_id: int,
    num_demos: int,
    max_attempts: int,
    env_config: MetaWorldConfig,
    post_success_steps: int = 0,
) -> tuple[TensorDict, dict]:
    """Roll out the scripted expert on seeded configurations until ``num_demos`` succeed.

    Each attempt is one TorchRL ``env.rollout`` of :class:`ScriptedExpertActor` on
    :func:`make_expert_env`, which moves to the next configuration seed at every
    reset; an attempt that reaches the step limit without success is dropped and
    the next seed is tried. The transitions are the same, bit for bit, as the
    plain gym loop's of earlier versions (tested against it).

    Returns:
        ``(transitions, info)``: a TensorDict ``[N]`` with the stored keys (module
        docstring) and the rollouts' ``("next", "done" | "terminated" | "truncated")``,
        and a dict with the seeds of the kept demos, the failed seeds, and the
        number of attempts.
    """
    seeds = [config_seed(task, attempt, "demo") for attempt in range(max_attempts)]
    env = make_expert_env(task, seeds, env_config, post_success_steps)
    actor = ScriptedExpertActor(task)
    keep = [STATE_KEY, ACTION_KEY, *DONE_KEYS]
    if env_config.obs_mode == "pixels":
        keep.append(IMAGE_KEY)
    episodes, kept_seeds, failed_seeds = [], [], []
    attempt = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the experts warn that their gains exceed [-1, 1]
        while len(episodes) < num_demos and attempt < max_attempts:
            # the env's reset ``attempt`` draws seeds[attempt]
            rollout = env.rollout(env_config.max_steps, actor, break_when_any_done=True)
            # terminated = the first success (or post_success_steps after it)
            if bool(rollout["next", "terminated"][-1]):
                episodes.append(rollout.select(*keep))
                kept_seeds.append(seeds[attempt])
            else:
                failed_seeds.append(seeds[attempt])
            attempt += 1
    env.close()
    if len(episodes) < num_demos:
        raise RuntimeError(
            f"{task}: only {len(episodes)}/{num_demos} expert demos succeeded in {max_attempts} attempts; "
            "raise max_attempts_per_task."
        )
    lengths = torch.tensor([ep.shape[0] for ep in episodes])
    td = torch.cat(episodes)
    td.set(TASK_ID_KEY, torch.full((td.shape[0],), task_id, dtype=torch.long))
    td.set(EPISODE_KEY, torch.repeat_interleave(torch.arange(len(episodes)), lengths))
    td.set(STEP_KEY, torch.cat([torch.arange(int(n)) for n in lengths]))
    info = {
        "demo_seeds": kept_seeds,
        "failed_seeds": failed_seeds,
        "attempts": attempt,
        "transitions": td.shape[0],
    }
    return td, info


def _collect_to_disk(args: tuple) -> tuple[str, dict]:
    root, task, task_id, num_demos, max_attempts, env_config, post_success_steps = args
    torch.set_num_threads(1)
    td, info = collect_task(task, task_id, num_demos, max_attempts, env_config, post_success_steps)
    write_task(root, task, td)
    return task, info


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _watch_parent(parent_pid: int, poll_s: float = 1.0, on_orphaned=None) -> None:
    """Loop until this process's parent is no longer ``parent_pid``, then end the process."""
    while os.getppid() == parent_pid:
        time.sleep(poll_s)
    (on_orphaned or (lambda: os._exit(1)))()


def _exit_with_parent(parent_pid: int) -> None:
    """Pool initializer: end this worker when the process that started it dies.

    Without it, a collection killed with SIGKILL leaves its workers blocked for
    ever on the pool's pipe. On Linux the kernel sends the worker SIGTERM when
    its parent dies (``prctl(PR_SET_PDEATHSIG)``); on every platform a daemon
    thread also watches ``os.getppid()`` and exits once the parent is gone.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the watchdog below still works
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    threading.Thread(
        target=_watch_parent, args=(parent_pid,), name="exit-with-parent", daemon=True
    ).start()


def _make_pool(workers: int, mp_context=None) -> ProcessPoolExecutor:
    """A process pool whose workers exit when this process dies (spawned by default)."""
    return ProcessPoolExecutor(
        workers,
        mp_context=mp_context or get_context("spawn"),
        initializer=_exit_with_parent,
        initargs=(os.getpid(),),
    )


def _settings(config: DemoConfig) -> dict:
    """The store settings of ``config`` (a store holds demos of one setting only)."""
    settings = {"demos_per_task": config.demos_per_task, "env": asdict(config.env)}
    if config.post_success_steps:  # absent when 0, so stores written before it still match
        settings["post_success_steps"] = config.post_success_steps
    return settings


def _pending(root: Path, manifest: dict, tasks: list[str]) -> list[str]:
    """Tasks of ``tasks`` not finished in ``root`` with their current scripted expert."""
    # a task collected with another version of its scripted expert is collected again
    done = {
        t
        for t in finished_tasks(root, manifest)
        if manifest["tasks"][t].get("expert", "metaworld") == expert_version(t)
    }
    return [t for t in tasks if t not in done]


def collect_demos(
    root: str | Path,
    config: DemoConfig | None = None,
    progress: bool = True,
    *,
    lock_timeout: float | None = None,
    rank_wait_timeout: float = 24 * 3600.0,
) -> dict:
    """Collect (or finish collecting) expert demos into ``root``.

    Tasks already complete in ``root`` with the same settings are kept; the
    others are (re)collected. Raises if ``root`` holds demos made with other
    settings (pass another directory).

    The store's write lock is held during the collection: if another process is
    collecting into ``root``, this one logs a warning and waits for it, then
    collects only what is still missing. Under ``torchrun`` (``RANK`` /
    ``WORLD_SIZE`` set, or ``torch.distributed`` initialized) only rank 0
    collects; the other ranks poll the manifest until it lists every task of
    ``config.tasks``, then return it.

    Args:
        root: the store directory.
        config: what to collect.
        progress: show a progress bar.
        lock_timeout: seconds to wait for another collector holding the lock
            (``None``: as long as it takes; ``0``: raise at once).
        rank_wait_timeout: seconds a rank other than 0 waits for rank 0's tasks.

    Returns:
        The manifest dict.

    Raises:
        ValueError: ``root`` holds demos collected with other settings.
        StoreLockedError: another process still holds the lock after ``lock_timeout``.
        TimeoutError: (ranks other than 0) rank 0's tasks did not appear in time.
    """
    config = config or DemoConfig()
    root = Path(root)
    settings = _settings(config)
    rank, world = distributed_rank()
    if world > 1 and rank != 0:
        return wait_for_tasks(
            root,
            settings,
            lambda manifest: _pending(root, manifest, config.tasks),
            timeout=rank_wait_timeout,
            poll_s=min(2.0, max(0.05, rank_wait_timeout / 100)),
        )
    with store_lock(root, timeout=lock_timeout):
        return _collect_locked(root, config, settings, progress)


def _collect_locked(root: Path, config: DemoConfig, settings: dict, progress: bool) -> dict:
    from disc_modules.experiments.console import progress_bar

    manifest = open_store(root, settings)
    todo = _pending(root, manifest, config.tasks)
    listed = list(manifest["tasks"])  # tasks recorded before this call keep their places
    jobs = [
        (
            str(root),
            t,
            task_index(t),
            config.demos_per_task,
            config.max_attempts_per_task,
            config.env,
            config.post_success_steps,
        )
        for t in todo
    ]
    bar = progress_bar(
        total=len(config.tasks),
        initial=len(config.tasks) - len(todo),
        desc="demos",
        unit="task",
        disable=not progress,
    )
    results = map(_collect_to_disk, jobs)
    pool = None
    if (
        config.workers > 1
        and len(jobs) > 1
        and len(jobs) * config.demos_per_task >= MIN_DEMOS_FOR_WORKERS
    ):
        # A dead worker raises BrokenProcessPool here instead of hanging the collection,
        # and the workers exit if this process is killed.
        pool = _make_pool(config.workers)
        results = (
            f.result() for f in as_completed([pool.submit(_collect_to_disk, j) for j in jobs])
        )
    try:
        for task, info in results:
            record_task(
                root,
                manifest,
                task,
                {"instruction": task_instruction(task), "expert": expert_version(task), **info},
            )
            bar.set_postfix(task=task, failed=len(info["failed_seeds"]))
            bar.update()
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    if pool is not None:  # recorded as the workers finished: back to the asked order
        new = [t for t in config.tasks if t in manifest["tasks"] and t not in listed]
        order_tasks(root, manifest, [t for t in manifest["tasks"] if t in listed] + new)
    return manifest


@dataclass
class DemoSet:
    """Demonstrations loaded for training.

    Attributes:
        data: all transitions, TensorDict ``[N]`` (``task_id`` remapped to ``tasks`` order,
            ``episode`` made unique over tasks).
        tasks: task names; ``task_id`` indexes this list.
        instructions: one instruction per task.
        manifest: the collection manifest.
    """

    data: TensorDict
    tasks: list[str]
    instructions: list[str]
    manifest: dict


def load_demos(
    root: str | Path,
    tasks: list[str] | None = None,
    instruction_style: str = "natural",
    memmap_dir: str | Path | None = None,
    horizon: int = 8,
) -> DemoSet:
    """Read finished tasks from a demo directory (unfinished ones are never read).

    Args:
        root: the directory given to :func:`collect_demos`.
        tasks: which tasks (default: all finished ones, in manifest order).
        instruction_style: ``"natural"`` or ``"name"``.
        memmap_dir: ``None`` reads the tasks into RAM; a directory gets one memory-mapped
            copy with the action chunks of ``horizon`` already added (for pixel demos;
            :func:`~disc_modules.experiments.data.memmap_store.memmap_store`).
        horizon: H of the chunks (only with ``memmap_dir``).
    """
    if memmap_dir is not None:
        from disc_modules.experiments.data.memmap_store import memmap_store

        data, tasks, manifest = memmap_store(root, memmap_dir, tasks, horizon)
    else:
        data, tasks, manifest = read_store(root, tasks)
    return DemoSet(data, tasks, [task_instruction(t, instruction_style) for t in tasks], manifest)
