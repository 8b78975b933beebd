"""Success-rate evaluation through TorchRL's ``Evaluator`` over a batched env.

Every task gets one sub-env: of a ``SerialEnv`` in this process, or, with
``num_workers = N > 1``, of a ``ParallelEnv`` of N worker processes each
stepping a ``SerialEnv`` over its share of the tasks (:func:`make_task_env`).
Each rollout of ``Evaluator.evaluate_episodes`` yields exactly one episode per
sub-env, and a sub-env's ``k``-th reset uses its ``k``-th configuration seed,
so episode ``k`` of task ``t`` always starts from the same configuration. The
policy is called once per step on the stacked observations of all sub-envs
(for Diffusion Policy: one batched denoising loop for every task).

With ``EvalConfig.envs_per_task = E > 1`` each task gets E sub-envs, copy ``j``
running the task's configurations ``j, j + E, j + 2E, ...``
(:func:`configurations_of` builds their seed and instruction lists), so a step
stacks E times more envs and a task's episodes take E times fewer rounds. Where the
policy's per-call cost dominates (Diffusion Policy's denoising loop at a few envs per
call), that divides the evaluation time; outcomes come back in configuration order.
Action chunks are executed by temporal ensembling (as the authors) or by
taking each chunk's first action.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch.nn.utils import parametrize
from torchrl.data import Composite, NonTensor, Stacked, TensorSpec
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.common import EnvMetaData
from torchrl.envs.transforms import Transform

from disc_modules.ensemble import TemporalEnsemble  # re-exported: its home before
from disc_modules.experiments.console import StageLines

__all__ = [
    "TemporalEnsemble",
    "EvalConfig",
    "make_task_env",
    "configurations_of",
    "BuiltOnceSerialEnv",
    "keep_thread_count",
    "evaluate_tasks",
    "summarize",
]


@contextlib.contextmanager
def keep_thread_count() -> Iterator[None]:
    """Restore torch's CPU thread count on exit (a context manager or a decorator).

    Closing a TorchRL batched env (``SerialEnv`` too) sets this process's count to
    ``min(initial, current + workers)``, so after an evaluation the rest of the
    process (training, the next test) would run on another count than it asked for.
    """
    threads = torch.get_num_threads()
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@dataclass
class EvalConfig:
    """Evaluation settings.

    Attributes:
        episodes_per_task: episodes per task (paper: 20).
        max_steps: step limit of an episode (Meta-World: 500; LIBERO-90: 400); with
            ``num_workers > 1`` no more than the envs' own limit.
        chunk_mode: ``"ensemble"`` (temporal ensembling, as the authors) or
            ``"first"`` (each step's first chunk action).
        ensemble_decay: the ensembling weight exponent (see :class:`TemporalEnsemble`).
        num_workers: ``1`` steps all tasks' envs in this process
            (``SerialEnv``); ``N > 1`` starts at most N worker processes and
            divides the tasks among them (fewer processes only where they give
            no worker more tasks, e.g. 4 tasks, N = 3: 2 workers of 2; see
            :func:`make_task_env`).
        envs_per_task: E sub-envs per task stepped together, each running every E-th
            of the task's configurations (``env_fns`` then holds E factories per task,
            task-major, built with :func:`configurations_of`). ``1``: one env per task.
            The configurations and their order are the same for any E; a deterministic
            policy's outcomes are too, up to floating-point sums over another batch
            size, and a stochastic one (Diffusion Policy's initial noise) draws other
            samples from the same distribution.
    """

    episodes_per_task: int = 20
    max_steps: int = 500
    chunk_mode: str = "ensemble"
    ensemble_decay: float = 0.01
    num_workers: int = 1
    envs_per_task: int = 1


def configurations_of(items: Sequence, episodes: int, envs_per_task: int, copy: int) -> list:
    """What copy ``copy`` of a task's ``envs_per_task`` sub-envs runs, reset by reset.

    Episode ``k`` of a task (``0 <= k < episodes``) is run by copy ``k % E`` as its
    ``k // E``-th episode; ``items`` (configuration seeds, or instructions) are cycled
    over the episodes as a single env cycles them, episode ``k`` taking
    ``items[k % len(items)]``.

    Args:
        items: per-episode values of the task, cycled.
        episodes: the task's evaluation episodes.
        envs_per_task: E, the copies sharing them.
        copy: j in ``[0, E)``.

    Returns:
        ``[items[k % len(items)] for k in (j, j + E, j + 2E, ...) if k < episodes]``.

    Raises:
        ValueError: no items, or ``copy`` outside ``[0, min(E, episodes))``.
    """
    if not items:
        raise ValueError("configurations_of needs at least one item to cycle.")
    if not 0 <= copy < min(envs_per_task, episodes):
        raise ValueError(
            f"copy must be in [0, {min(envs_per_task, episodes)}) for {envs_per_task} envs "
            f"per task and {episodes} episodes, got {copy}."
        )
    return [items[k % len(items)] for k in range(copy, episodes, envs_per_task)]


class _TaskWorkers(ParallelEnv):
    """A ``ParallelEnv`` ``[W, S]`` of ``SerialEnv`` workers that steps whole workers.

    A rollout with ``break_when_all_done`` marks the sub-envs still running in
    ``"_step"``, entry by entry; a ``ParallelEnv`` can only leave out whole
    workers. A worker is stepped while any of its sub-envs runs (its finished
    ones too: their steps are discarded by the rollout, which keeps the
    entry-wise mask, and they are reset before the next episode). A finished
    env is thus stepped up to ``max_steps`` times per episode: at most its own
    step limit as long as ``EvalConfig.max_steps`` does not exceed it (Meta-World
    raises past it).
    """

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        running = tensordict.get("_step", None)
        if running is not None:
            w = self.num_workers
            busy = running.reshape(w, -1).any(-1, keepdim=True)  # (W, 1)
            tensordict.set("_step", busy.expand(w, running.numel() // w).reshape(running.shape))
        return super()._step(tensordict)


def _is_non_tensor(spec: TensorSpec) -> bool:
    return isinstance(spec, NonTensor) or (
        isinstance(spec, Stacked) and all(_is_non_tensor(s) for s in spec._specs)
    )


class _PlainNonTensorSpecs(Transform):
    """Declares a ``SerialEnv``'s stacked non-tensor observations (instructions) as one ``NonTensor``.

    Tasks with different instructions make the ``SerialEnv``'s spec a stack of
    ``NonTensor`` specs; a ``ParallelEnv`` over such workers stacks those again
    and no longer recognises the key as non-tensor (TorchRL 0.15 looks one
    level deep), so it tries to share the strings as tensors and the workers
    fail. The values themselves are left as they are.
    """

    def __init__(self):
        super().__init__(in_keys=[], out_keys=[])

    def transform_observation_spec(self, observation_spec: TensorSpec) -> Composite:
        out = Composite(shape=observation_spec.shape, device=observation_spec.device)
        # keys sorted: a stack of equal specs (a worker running one task's copies) and
        # a stack of differing ones list them in other orders, and a ParallelEnv refuses
        # workers whose schemas differ
        leaves = sorted(observation_spec.items(True, True), key=lambda kv: str(kv[0]))
        for key, spec in leaves:
            out[key] = (
                NonTensor(shape=spec.shape, device=spec.device)
                if _is_non_tensor(spec)
                else spec.clone()
            )
        return out


class _Handover:
    """Returns an env already built on its first call; builds a new one on any later call."""

    def __init__(self, env: EnvBase, make: Callable[..., EnvBase], kwargs: dict):
        self.env, self.make, self.kwargs = env, make, kwargs

    def __call__(self, **kwargs) -> EnvBase:
        env, self.env = self.env, None
        return env if env is not None else self.make(**{**self.kwargs, **kwargs})


class BuiltOnceSerialEnv(SerialEnv):
    """A ``SerialEnv`` that builds each sub-env once instead of twice.

    TorchRL's ``SerialEnv`` (0.15) builds every sub-env to read its specs, closes
    it, and builds it again when it starts. A LIBERO scene costs ~10 s to build
    here (its MuJoCo model compiles; ``results/libero_env_cpu.md``), so the spec pass
    would add ~15 min to an evaluation of the 90 LIBERO-90 tasks; 20 Meta-World envs
    are built and reset ~1.8x faster (``python benchmarks/env_reuse.py``).
    Here the spec pass keeps the envs it built and the start takes those same
    instances; a restart after ``close`` builds new ones, as ``SerialEnv`` does.
    Hand-written on TorchRL's ``_get_metadata`` / ``_set_metadata`` hooks (the
    one place the spec pass happens); the specs are those ``SerialEnv`` reads.
    """

    def _get_metadata(self, create_env_fn: list[Callable], create_env_kwargs: list[dict]):
        built = []
        for make, kwargs in zip(create_env_fn, create_env_kwargs):
            env = make(**kwargs)
            self._validate_worker_env(env)
            built.append(env)
        self.create_env_fn = [
            _Handover(env, make, kwargs)
            for env, make, kwargs in zip(built, create_env_fn, create_env_kwargs)
        ]
        # cloned: the metadata holds the live envs' own (locked) spec objects otherwise
        meta = [EnvMetaData.metadata_from_env(env).clone() for env in built]
        self._set_metadata(meta[0] if self._single_task else meta)


def _can_batch(env_fns: list[Callable[[], EnvBase]]) -> bool:
    """Whether the factories offer one env for all of them: a ``batchable`` static method
    saying so and a ``batched_env`` building it, as
    :class:`~disc_modules.experiments.envs.torchrl_metaworld.MetaWorldEnvFactory` has."""
    check = getattr(env_fns[0], "batchable", None)
    return callable(check) and callable(getattr(env_fns[0], "batched_env", None)) and check(env_fns)


def _one_process_env(env_fns: list[Callable[[], EnvBase]], batched: bool) -> EnvBase:
    """The factories' envs stepped in this process: one env ``[T]``.

    ``batched`` (checked by the caller with :func:`_can_batch`): the factories' own
    batched env; else a ``SerialEnv``.
    """
    if batched:
        return env_fns[0].batched_env(env_fns)
    return BuiltOnceSerialEnv(len(env_fns), env_fns)


def _serial_env(env_fns: list[Callable[[], EnvBase]], batched: bool = False) -> EnvBase:
    """One worker's share of the tasks, stepped in turn (module level: picklable)."""
    return TransformedEnv(_one_process_env(env_fns, batched), _PlainNonTensorSpecs())


def make_task_env(
    env_fns: list[Callable[[], EnvBase]], num_workers: int = 1, batched: bool = True
) -> EnvBase:
    """One batched env over the tasks' envs, in ``env_fns`` order.

    ``num_workers = N <= 1``: one env ``[T]`` in this process: the factories'
    own batched env where they offer one and ``batched`` (Meta-World's
    :class:`~disc_modules.experiments.envs.metaworld_batch.MetaWorldBatchEnv`: the same
    episodes, without TorchRL's per-sub-env wrapping), else a ``SerialEnv``.
    Otherwise a ``ParallelEnv`` ``[W, S]`` of ``W`` worker processes, each
    running a ``SerialEnv`` over ``S = ceil(T / N)`` consecutive tasks, with
    ``W = ceil(T / S) <= N`` (4 tasks over ``N = 3``: 2 workers of 2, as fast
    per step as 3 and one process fewer). The flat index ``w * S + s`` of a
    sub-env is its task's index. When ``S`` does not divide ``T``, the last
    worker is topped up with copies of the last task's env (``W * S - T < S``
    of them; a ``ParallelEnv`` needs equal workers): they come last in the flat
    order and callers drop them (:func:`evaluate_tasks` does; their steps cost
    compute but not time, since the other workers have ``S`` envs too).

    Args:
        env_fns: T env factories, one per task.
        num_workers: the number of worker processes asked for.
        batched: let the factories batch their envs (``False``: a ``SerialEnv``
            per process, as before; benchmarks compare the two).

    Returns:
        The batched env; a ``ParallelEnv``'s workers start at once (they build
        their envs and report the specs: nothing is built in this process).
    """
    if not env_fns:
        raise ValueError("make_task_env needs at least one env factory.")
    batched = batched and _can_batch(list(env_fns))  # all workers alike: one schema
    if num_workers <= 1:
        return _one_process_env(list(env_fns), batched)
    share = math.ceil(len(env_fns) / num_workers)
    workers = math.ceil(len(env_fns) / share)
    padded = list(env_fns) + [env_fns[-1]] * (workers * share - len(env_fns))
    return _TaskWorkers(
        workers,
        [
            functools.partial(_serial_env, padded[w * share : (w + 1) * share], batched)
            for w in range(workers)
        ],
        # each worker builds its own envs and reports their specs: no shadow copy
        # of every task's env in this process, and lambdas need no EnvCreator
        metadata_from_workers=True,
    )


class _EpisodeTicker(TensorDictModuleBase):
    """Passes through to ``actor``; advances ``bar`` by each episode as it finishes.

    TorchRL's ``Evaluator`` reports a round's episodes only when the round ends.
    The actor is called at every step with the envs' ``"done"`` flags, so it is
    where an episode's end is first seen in this process (also when the envs run
    in worker processes). Episodes still running when the round stops (the last
    to finish, and those cut at the step limit) are counted by :meth:`end_round`.
    """

    def __init__(self, actor: TensorDictModuleBase, num_tasks: int, bar, done_key="done"):
        super().__init__()
        self.actor, self.bar, self.done_key = actor, bar, done_key
        self.in_keys, self.out_keys = actor.in_keys, actor.out_keys
        self.finished = torch.zeros(num_tasks, dtype=torch.bool)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        done = tensordict.get(self.done_key, None)
        if done is not None:  # (*E, 1); padding sub-envs (index >= tasks) dropped
            now = done.reshape(-1)[: self.finished.numel()].cpu()
            self.bar.update(int((now & ~self.finished).sum()))
            self.finished |= now
        return self.actor(tensordict)

    def end_round(self) -> None:
        self.bar.update(int((~self.finished).sum()))
        self.finished.zero_()


@keep_thread_count()
def evaluate_tasks(
    policy: TensorDictModuleBase,
    env_fns: list[Callable[[], EnvBase]],
    tasks: list[str],
    config: EvalConfig,
    progress: bool = True,
    env: EnvBase | None = None,
) -> dict:
    """Roll out ``policy`` on one env per task and count successes.

    Args:
        policy: a TensorDict actor writing ``("vla_action","chunk")`` and ``"action"``.
        env_fns: one factory per task (``config.envs_per_task`` per task, task-major:
            task ``t``'s copy ``j`` at ``t * E + j``); each env must end an episode at
            its first success (``terminated``) and cycle through its own seeds.
        tasks: task names, aligned with ``env_fns``.
        config: :class:`EvalConfig`.
        progress: a progress bar (else a log line every 10% of the rounds).
        env: ``make_task_env(env_fns, config.num_workers)``, built by the caller, to
            roll out on and leave open (``None``: built here and closed at the end).
            A caller that evaluates many policies on the same configurations builds
            it once: a Meta-World env loads its scene in ~0.4 s, a fifth of a 20-episode
            evaluation (``benchmarks/env_reuse.py``). Its sub-envs go on cycling
            their seeds, so with one seed each every call starts from the same states.

    Raises:
        ValueError: an unknown ``chunk_mode``, ``envs_per_task`` outside
            ``[1, episodes_per_task]``, ``env_fns`` not ``envs_per_task`` per task, or an
            ``env`` with fewer sub-envs than ``env_fns``.

    Returns:
        ``{"per_task": {task: {"success", "episodes", "mean_length", "outcomes"}}, "seconds"}``
        (``outcomes``: 1/0 per episode, in configuration order).
    """
    from torchrl.collectors import Evaluator
    from tqdm.auto import tqdm

    if config.chunk_mode not in ("ensemble", "first"):
        raise ValueError(f"chunk_mode must be 'ensemble' or 'first', got {config.chunk_mode!r}.")
    copies = config.envs_per_task
    if not 1 <= copies <= config.episodes_per_task:
        raise ValueError(
            f"envs_per_task must be in [1, episodes_per_task = {config.episodes_per_task}], "
            f"got {copies}."
        )
    if len(env_fns) != copies * len(tasks):
        raise ValueError(
            f"{len(env_fns)} env factories for {len(tasks)} tasks at envs_per_task = {copies}; "
            f"pass {copies} per task, task-major (configurations_of gives each copy its "
            "configurations)."
        )
    rounds = math.ceil(config.episodes_per_task / copies)  # the last may run a few extra
    owns_env = env is None
    if env is None:
        env = make_task_env(env_fns, config.num_workers)
    elif env.batch_size.numel() < len(env_fns):
        raise ValueError(
            f"env has {env.batch_size.numel()} sub-envs for {len(env_fns)} tasks; build it "
            "with make_task_env(env_fns, config.num_workers) from the same factories."
        )
    num_envs = env.batch_size.numel()  # the tasks, then any padding sub-envs
    ensemble = (
        TemporalEnsemble(policy, config.ensemble_decay) if config.chunk_mode == "ensemble" else None
    )
    bar = tqdm(
        total=rounds * len(env_fns), desc="eval", unit="episode", disable=not progress,
    )  # fmt: skip
    actor = _EpisodeTicker(ensemble or policy, len(env_fns), bar)
    policy.eval()
    start = time.perf_counter()
    lengths: list[torch.Tensor] = []
    successes: list[torch.Tensor] = []
    # without a bar (a runner's log file): a line every 10% of the rounds
    lines = StageLines(rounds, "eval round", enabled=not progress)
    evaluator = Evaluator(
        env,
        actor,
        num_trajectories=num_envs,
        max_steps=config.max_steps,
        # no VideoRecorder here (videos: recipes' record_videos); looking one up on a
        # ParallelEnv queries every worker's env for a `transform`, and a worker whose
        # env has none (a SerialEnv) dies of the AttributeError
        dump_video=False,
    )
    try:
        # parametrize.cached(): a parametrized weight (a LoRA-adapted baseline's W + BA) is
        # computed once per call, not at every forward; Diffusion Policy runs its U-Net at
        # every DDIM step: uncached, its LoRA step took 1.37x as long (results/lora_eval_cpu.md,
        # by benchmarks/lora_eval.py). The weights are fixed during a rollout, so the actions
        # are the same.
        with torch.inference_mode(), parametrize.cached():
            for _ in range(rounds):
                if ensemble is not None:
                    ensemble.reset_history()
                episodes = evaluator.evaluate_episodes()
                actor.end_round()
                # flat sub-env index = t * E + j (task t's copy j); padding sub-envs dropped
                order = torch.argsort(episodes["env_index"])[: len(env_fns)]
                length = episodes["episode_length"][order]
                # envs terminate at the first success; anything else runs to the limit (truncated)
                successes.append(~episodes["truncated"][order])
                lengths.append(length)
                lines.update(success=float(torch.stack(successes).float().mean()))
    finally:
        bar.close()
        evaluator.shutdown()
        if owns_env:
            env.close()  # changes the thread count: keep_thread_count restores it
    # round r of copy j ran episode k = r * E + j: (R, T * E) -> (R * E, T) in episode
    # order, without the extra episodes of the last round (k >= episodes_per_task)
    success, length = (
        torch.stack(x)
        .float()
        .view(rounds, len(tasks), copies)
        .permute(0, 2, 1)
        .reshape(rounds * copies, len(tasks))[: config.episodes_per_task]
        for x in (successes, lengths)
    )  # (episodes, tasks)
    per_task = {
        task: {
            "success": float(success[:, i].mean()),
            "episodes": int(success.shape[0]),
            "mean_length": float(length[:, i].mean()),
            # per-episode outcome in configuration order: paired tests across policies
            "outcomes": success[:, i].int().tolist(),
        }
        for i, task in enumerate(tasks)
    }
    return {"per_task": per_task, "seconds": time.perf_counter() - start}


def summarize(per_task: dict, categories: dict[str, str]) -> dict:
    """Mean success per category (tasks weighted equally) and overall."""
    by_cat: dict[str, list[float]] = {}
    for task, row in per_task.items():
        by_cat.setdefault(categories[task], []).append(row["success"])
    return {
        "per_category": {
            c: {"success": sum(v) / len(v), "tasks": len(v)} for c, v in sorted(by_cat.items())
        },
        "overall": sum(r["success"] for r in per_task.values()) / max(1, len(per_task)),
    }
