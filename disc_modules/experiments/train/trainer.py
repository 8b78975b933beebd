"""Behaviour-cloning trainer for any policy of the library.

* data: a TorchRL ``TensorDictReplayBuffer`` over the demo transitions, with
  uniform transition sampling (the paper) or task-grouped batches
  (:class:`~disc_modules.experiments.data.sampler.TaskGroupedSampler`);
* loss: TorchRL's ``BCLoss`` (MSE on the action chunk, padded steps masked);
* AdamW + linear warm-up + cosine decay, optional grad clipping, bf16
  autocast on CUDA, optional ``torch.compile``;
* checkpoints: ``torchrl.checkpoint.Checkpoint`` (tensor payloads as
  TensorDict memmaps + JSON), written atomically, resumed exactly (model,
  optimizer, schedule, RNG, step); a checkpoint holding any other file (a
  pickle) is refused before it is read (:func:`~disc_modules.guards.check_pickle_free`);
* stops: Ctrl-C and SIGTERM (a preempted cluster job) finish the current step,
  write a checkpoint and exit (``torchrl.checkpoint.StopOnSignal``);
* TorchRL loggers (CSV by default), a tqdm bar with loss and samples/s (a plain line
  every 10 s where the output is no terminal: :func:`~disc_modules.experiments.console.progress_bar`);
* multi-GPU / multi-process by ``torchrun`` (DDP; gloo on CPU, NCCL on CUDA).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn
from torchrl.checkpoint import Checkpoint, GlobalRNGState, StopOnSignal
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    RandomSampler,
    TensorDictReplayBuffer,
    TensorStorage,
)
from torchrl.objectives import BCLoss

from disc_modules.experiments.console import BCLOSS_ANNOTATION_WARNING, StageLines, progress_bar
from disc_modules.experiments.data.memmap_store import is_memory_mapped
from disc_modules.experiments.data.sampler import TaskGroupedSampler
from disc_modules.guards import UsageError, atomic_write_text, check_pickle_free
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, INSTRUCTION_KEY, TASK_ID_KEY
from disc_modules.optim import param_groups  # re-exported: its home before

__all__ = [
    "TrainConfig",
    "BCTrainer",
    "make_replay_buffer",
    "resolve_device",
    "make_loss_module",
    "compile_policy",
    "train_config_from",
    "fit_and_save",
    "capped_warmup",
]


def capped_warmup(steps: int, warmup_steps: int) -> int:
    """The warm-up a run of ``steps`` gets: ``warmup_steps``, or 10% of ``steps`` when the
    warm-up would not end before the last step (the learning rate would never reach its
    set value, and the cosine decay would not run)."""
    if isinstance(steps, int) and steps >= 1 and warmup_steps >= steps:
        return steps // 10
    return warmup_steps


@dataclass
class TrainConfig:
    """Trainer settings. The defaults are the recipes' measured ones on Meta-World states
    (``recipes/bc_metaworld.py``: lr 5e-4, 500 warm-up steps, clipping at 1.0, 8 tasks per
    grouped batch), not the paper's 4-GPU, 50-epoch settings, which are named per field.

    Attributes:
        steps: optimisation steps.
        batch_size: transitions per step per process (paper: 256).
        lr: AdamW learning rate (paper: 1e-4 over 50 epochs; 5e-4 measured here for
            runs of 10,000-20,000 steps).
        weight_decay: AdamW weight decay on weight matrices (paper: 1e-4);
            biases, norms and embeddings get none.
        warmup_steps: linear warm-up before the cosine decay; a warm-up of ``steps`` or more is
            capped to 10% of ``steps`` with a warning (:func:`capped_warmup`).
        min_lr_ratio: the cosine ends at ``lr * min_lr_ratio``.
        grad_clip: max global grad norm (``None`` = no clipping; the paper
            clips only DiT; the recipes clip at 1.0).
        sampling: ``"grouped"`` (K tasks x M transitions per batch: one weight
            generation per task) or ``"uniform"`` (the paper's transition sampling).
        tasks_per_batch: K for grouped sampling (the recipes' 8).
        amp: bf16 autocast when training on CUDA.
        compile: ``torch.compile`` the policy's modules.
        log_every: steps between log lines.
        checkpoint_every: steps between checkpoints (also saved at the end, on Ctrl-C
            and on SIGTERM).
        seed: base seed (each DDP rank adds its rank).
        device: ``"auto"`` (CUDA if available), ``"cpu"`` or ``"cuda[:i]"``.
        logger: ``"csv"``, ``"tensorboard"``, ``"wandb"`` or ``"none"``.
        progress: show a progress bar.
    """

    steps: int = 20_000
    batch_size: int = 256
    lr: float = 5e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    min_lr_ratio: float = 0.0
    grad_clip: float | None = 1.0
    sampling: str = "grouped"
    tasks_per_batch: int = 8
    amp: bool = True
    compile: bool = False
    log_every: int = 100
    checkpoint_every: int = 1000
    seed: int = 0
    device: str = "auto"
    logger: str = "csv"
    progress: bool = True

    def __post_init__(self):
        for name in ("steps", "batch_size", "log_every", "checkpoint_every", "tasks_per_batch"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"TrainConfig.{name} must be a positive integer, got {value!r}.")
        if self.sampling not in ("grouped", "uniform"):
            raise ValueError(
                f"TrainConfig.sampling must be 'grouped' or 'uniform', got {self.sampling!r}."
            )
        if self.logger not in ("csv", "tensorboard", "wandb", "none"):
            raise ValueError(
                f"TrainConfig.logger must be one of csv, tensorboard, wandb, none; got {self.logger!r}."
            )
        warmup = capped_warmup(self.steps, self.warmup_steps)
        if warmup != self.warmup_steps:
            warnings.warn(
                f"TrainConfig.warmup_steps={self.warmup_steps} >= steps={self.steps}: the "
                f"learning rate would never reach lr; the warm-up is capped to {warmup} steps "
                "(10% of steps).",
                stacklevel=3,
            )
            self.warmup_steps = warmup


def compile_policy(policy: nn.Module) -> nn.Module:
    """``torch.compile`` a policy in place for training (``TrainConfig.compile``).

    A child module that holds modules with a ``compile_core()`` method (DISC's hypernetwork:
    :meth:`~disc_modules.hyper.WeightInitNetwork.compile_core`) gets those compiled, its
    tensor-only cores; every other child is compiled whole (``nn.Module.compile``). Not the
    whole model: the instruction strings and the TensorDict plumbing break its graph, and
    tracing DISC's TensorDict modules took minutes here for no gain over the cores
    (docs/benchmarks.md). The first steps compile (tens of seconds on a CPU); parameters,
    state-dict keys and checkpoints are unchanged.

    Returns:
        ``policy``.
    """
    for child in policy.children():
        cores = [m for m in child.modules() if callable(getattr(m, "compile_core", None))]
        for module in cores:
            module.compile_core()
        if not cores:
            child.compile()
    return policy


def train_config_from(args, device: torch.device | str) -> TrainConfig:
    """A :class:`TrainConfig` taking every field a recipe's argument dataclass also has."""
    from dataclasses import fields

    values = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if hasattr(args, f.name)}
    return TrainConfig(**{**values, "device": str(device)})


def resolve_device(name: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU (under torchrun: this rank's GPU).

    Raises:
        UsageError: ``name`` is not a device string, or names CUDA on a machine without it.
    """
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise UsageError(
            f"--device {name!r} is not a device: use auto, cpu, cuda or cuda:N"
        ) from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"--device {name}: CUDA is not available here; use --device cpu (or auto)")
    return device


def make_replay_buffer(
    data: TensorDictBase,
    batch_size: int,
    sampling: str = "grouped",
    tasks_per_batch: int = 8,
    scratch_dir: str | Path | None = None,
) -> TensorDictReplayBuffer:
    """A replay buffer holding ``data`` (with chunks) and sampling BC batches.

    Args:
        data: transitions ``[N]`` with ``"task_id"``.
        batch_size: transitions per sample.
        sampling: ``"grouped"`` or ``"uniform"``.
        tasks_per_batch: K for grouped sampling (the recipes' 8).
        scratch_dir: memory-map the storage there (for image data larger than RAM);
            ``None`` keeps it in memory. Ignored when ``data`` is memory-mapped already
            (:func:`~disc_modules.experiments.data.memmap_store.memmap_store`): the buffer then samples
            its files as they are, without a copy.
    """
    n = data.batch_size[0]
    if is_memory_mapped(data):
        storage = TensorStorage(data.exclude(INSTRUCTION_KEY))
    elif scratch_dir:
        storage = LazyMemmapStorage(n, scratch_dir=scratch_dir)
    else:
        storage = LazyTensorStorage(n)
    if sampling == "grouped":
        sampler = TaskGroupedSampler(data.get(TASK_ID_KEY), tasks_per_batch)
    elif sampling == "uniform":
        sampler = RandomSampler()
    else:
        raise ValueError(f"sampling must be 'grouped' or 'uniform', got {sampling!r}.")
    buffer = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size)
    if not is_memory_mapped(data):
        buffer.extend(data.exclude(INSTRUCTION_KEY))
    return buffer


class _Progress:
    """Step counter, training time and hypernetwork diagnostics, checkpointed beside the model.

    ``seconds`` is the time spent in the step loop over every process of a run
    (resumes included), so a resumed run's reported training time is the whole
    run's; ``complete`` is ``False`` when a checkpoint from before this field
    was resumed (its earlier seconds are unknown). ``diagnostics`` (one dict of
    floats per logging window) carries over resumes the same way, as JSON text: a run
    that resumes at its last step still reports its last window's update ratios.
    """

    def __init__(self) -> None:
        self.step = 0
        self.seconds = 0.0
        self.complete = True
        self.diagnostics: list[dict] = []

    def state_dict(self) -> dict:
        return {
            "step": self.step,
            "seconds": self.seconds,
            "complete": self.complete,
            "diagnostics": json.dumps(self.diagnostics),
        }

    def load_state_dict(self, state: dict) -> None:
        self.step = int(state["step"])
        self.seconds = float(state.get("seconds", 0.0))
        self.complete = bool(state.get("complete", self.step == 0))
        # a checkpoint from before diagnostics were kept: its windows are unknown
        self.diagnostics = json.loads(state.get("diagnostics", "[]"))


class _StepRNG(GlobalRNGState):
    """Global RNG state as it was at the last step boundary.

    A Ctrl-C lands mid-step, after the batch of the unfinished step was drawn;
    saving the RNG as it stood before that draw makes the resumed run draw the
    same batch again, so an interrupted run matches an uninterrupted one.
    """

    def __init__(self) -> None:
        self.snapshot: dict | None = None

    def state_dict(self) -> dict:
        return self.snapshot if self.snapshot is not None else super().state_dict()


def make_loss_module(policy: nn.Module):
    """The training loss of ``policy``: its own ``make_loss()`` (Diffusion Policy's
    noise prediction) or TorchRL's ``BCLoss`` (l2 on the action chunk, padded steps
    masked). Either writes ``"loss_bc"``."""
    if hasattr(policy, "make_loss"):
        return policy.make_loss()
    with warnings.catch_warnings():  # TorchRL's own annotation notice, nothing to act on
        warnings.filterwarnings("ignore", BCLOSS_ANNOTATION_WARNING, UserWarning)
        loss = BCLoss(policy, loss_function="l2")
    loss.set_keys(action=ACTION_CHUNK_KEY, pad_mask=ACTION_IS_PAD_KEY)
    return loss


class BCTrainer:
    """Trains ``policy`` by behaviour cloning on a replay buffer of demos.

    Args:
        policy: a TensorDict actor writing ``("vla_action","chunk")`` from the
            VLA keys (any policy of the library).
        buffer: from :func:`make_replay_buffer`.
        instructions: instruction of each task id (attached to sampled batches), or
            a list of paraphrases per task id: each sampled batch then draws one
            paraphrase per task present in it (every transition of that task in the
            batch gets it). The paper draws one per transition; per task and batch
            gives every (transition, paraphrase) pair the same probability, so the
            expected gradient is the same, while a grouped batch of K tasks still
            generates K target networks, not one per transition. The draw uses the
            trainer's seeded torch RNG, so a resumed run draws the same strings.
        config: :class:`TrainConfig`.
        out_dir: where logs and checkpoints go.
    """

    def __init__(
        self,
        policy: nn.Module,
        buffer: TensorDictReplayBuffer,
        instructions: list[str] | list[list[str]],
        config: TrainConfig,
        out_dir: str | Path,
    ):
        self.config = config
        self.out_dir = Path(out_dir)
        self.device = resolve_device(config.device)
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        if self.distributed and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        self.rank = dist.get_rank() if self.distributed else 0
        self.is_main = self.rank == 0
        self.policy = policy.to(self.device)
        if hasattr(policy, "text_encoder"):
            policy.text_encoder.to(self.device)
        self.buffer = buffer
        self.instructions = [[t] if isinstance(t, str) else list(t) for t in instructions]
        if any(not pool for pool in self.instructions):
            raise ValueError("Every task id needs at least one instruction.")
        if hasattr(policy, "text_encoder") and max(map(len, self.instructions)) > 1:
            pool = [t for p in self.instructions for t in p]
            for i in range(0, len(pool), 256):  # the whole pool embedded once, then cached
                policy.text_encoder.encode(pool[i : i + 256])
        self.loss_module = make_loss_module(self.policy)
        if config.compile:
            compile_policy(self.policy)
        self.model = self.loss_module
        if self.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = nn.parallel.DistributedDataParallel(self.loss_module, device_ids=ids)
        # The fused kernel updates all parameters in one pass: on 2 CPU cores it took
        # 7 ms per step against 26 ms (foreach) for DISC's 444 tensors (docs/benchmarks.md).
        self.optimizer = torch.optim.AdamW(
            param_groups(self.loss_module, config.weight_decay),
            lr=config.lr,
            fused=self.device.type in ("cpu", "cuda"),
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self._lr_factor)
        self.progress = _Progress()
        self.rng = _StepRNG()
        self.checkpoint = Checkpoint(
            policy=self.policy,
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            progress=self.progress,
            rng=self.rng,
        )
        self.logger = self._make_logger() if self.is_main else None
        self.monitor = None
        if hasattr(policy, "hyper") and hasattr(policy.hyper, "steps"):
            from disc_modules.hyper.diagnostics import UpdateMonitor

            self.monitor = UpdateMonitor(policy.hyper)

    @property
    def diagnostics(self) -> list[dict]:
        """Diagnostics of the hypernetwork, one dict per logging window (resumes included)."""
        return self.progress.diagnostics

    # ----------------------------------------------------------- schedule
    def _lr_factor(self, step: int) -> float:
        c = self.config
        if step < c.warmup_steps:
            return (step + 1) / c.warmup_steps
        span = max(1, c.steps - c.warmup_steps)
        t = min(1.0, (step - c.warmup_steps) / span)
        return c.min_lr_ratio + (1 - c.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))

    def _make_logger(self):
        if self.config.logger == "none":
            return None
        from torchrl.record.loggers import get_logger

        return get_logger(
            self.config.logger, logger_name=str(self.out_dir), experiment_name="train"
        )

    # ---------------------------------------------------------- checkpoints
    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / "checkpoints" / "last"

    def save(self) -> Path:
        """Write the checkpoint atomically (only on rank 0)."""
        if self.is_main:
            self._recover_interrupted_save()
            self.checkpoint.save(self.checkpoint_path, metadata={"config": asdict(self.config)})
        return self.checkpoint_path

    def _recover_interrupted_save(self) -> None:
        """Tidy what a save killed half-way leaves beside ``checkpoints/last``.

        TorchRL's ``Checkpoint.save`` writes ``.last.stage-*`` and publishes it by
        moving the old ``last`` to ``.last.backup-*`` first: a kill between the two
        renames leaves only the backup, which is the newest complete checkpoint.
        """
        parent = self.checkpoint_path.parent
        if not parent.is_dir():
            return
        name = self.checkpoint_path.name
        backups = sorted(parent.glob(f".{name}.backup-*"), key=lambda p: p.stat().st_mtime)
        if backups and not self.checkpoint_path.exists():
            os.replace(backups.pop(), self.checkpoint_path)
        for stale in [*parent.glob(f".{name}.stage-*"), *backups]:
            shutil.rmtree(stale, ignore_errors=True)

    def maybe_resume(self) -> bool:
        """Load the last checkpoint of ``out_dir`` if there is one (refused if not pickle-free)."""
        if self.is_main:
            self._recover_interrupted_save()
        if self.distributed:
            dist.barrier()
        if not self.checkpoint_path.exists():
            return False
        check_pickle_free(self.checkpoint_path)
        self.checkpoint.load(self.checkpoint_path, map_location=self.device)
        return True

    # ---------------------------------------------------------------- step
    def sample(self) -> TensorDictBase:
        batch = self.buffer.sample()
        task_ids = batch.get(TASK_ID_KEY).tolist()
        # Instructions are strings: kept out of the tensor storage, attached per batch.
        chosen = {}
        for i in dict.fromkeys(task_ids):
            pool = self.instructions[i]
            chosen[i] = pool[int(torch.randint(len(pool), ()))] if len(pool) > 1 else pool[0]
        batch.set(INSTRUCTION_KEY, [chosen[i] for i in task_ids])
        return batch.to(self.device)

    def train_step(self, batch: TensorDictBase) -> float:
        autocast = self.config.amp and self.device.type == "cuda"
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=autocast):
            loss = self.model(batch)["loss_bc"]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.grad_clip is not None:
            nn.utils.clip_grad_norm_(self.loss_module.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        return loss.detach()

    def train(self) -> dict:
        """Run until ``config.steps``; Ctrl-C or SIGTERM saves a checkpoint, then raises.

        The first Ctrl-C / SIGTERM is honoured at the next step boundary (so the
        checkpoint resumes exactly); a second one interrupts at once. Either way
        :class:`KeyboardInterrupt` is raised after the checkpoint is written, with
        ``self.stop_signal`` naming the signal.

        Returns:
            ``{"step", "loss", "samples_per_s"}`` of the last logging window.
        """
        c = self.config
        torch.manual_seed(c.seed + self.rank)
        resumed = self.maybe_resume()
        start_step = self.progress.step
        self.policy.train()
        bar = progress_bar(
            total=c.steps,
            initial=self.progress.step,
            desc="train",
            disable=not (c.progress and self.is_main),
        )
        # without a bar (e.g. a runner's log file): a plain line every 10% of the steps
        self._lines = StageLines(
            c.steps, "train step", self.progress.step, enabled=self.is_main and not c.progress
        )
        stats = {
            "step": self.progress.step,
            "loss": float("nan"),
            "samples_per_s": 0.0,
            "resumed": resumed,
        }
        self.stop_signal = None
        stop = StopOnSignal()
        try:
            with stop:
                self._loop(stop, stats, bar)
        except KeyboardInterrupt:
            self.stop_signal = self.stop_signal or stop.signal_name or "SIGINT"
            self.save()
            bar.close()
            print(
                f"\nInterrupted ({self.stop_signal}) at step {self.progress.step}: checkpoint saved "
                f"to {self.checkpoint_path}; rerun the same command to resume.",
                flush=True,
            )
            raise
        bar.close()
        self.save()
        stats.update(
            train_loop_seconds=self.progress.seconds,
            train_loop_complete=self.progress.complete,
            steps_run=self.progress.step - start_step,
        )
        return stats

    def _loop(self, stop: StopOnSignal, stats: dict, bar) -> None:
        """The step loop of :meth:`train`; updates ``stats`` in place."""
        c = self.config
        window_loss, window_n, t0 = 0.0, 0, time.perf_counter()
        logged = False  # a logging window finished in this process: its loss can be shown
        loop_start, seconds_before = t0, self.progress.seconds
        while self.progress.step < c.steps:
            if stop.requested:  # a signal arrived during the last step
                self.stop_signal = stop.signal_name
                raise KeyboardInterrupt(stop.signal_name)
            self.rng.snapshot = GlobalRNGState().state_dict()
            if self.monitor is not None:
                self.monitor.active = (self.progress.step + 1) % c.log_every == 0
            loss = self.train_step(self.sample())
            self.progress.step += 1
            self.progress.seconds = seconds_before + time.perf_counter() - loop_start
            self.rng.snapshot = None  # at a step boundary: the live state is the right one
            window_loss += float(loss)
            window_n += 1
            step = self.progress.step
            if step % c.log_every == 0 or step == c.steps:
                dt = time.perf_counter() - t0
                stats.update(
                    step=step,
                    loss=window_loss / window_n,
                    samples_per_s=window_n * c.batch_size / max(dt, 1e-9),
                )
                records = self.monitor.pop() if self.monitor is not None else {}
                if records:
                    self.diagnostics.append({"step": step, **records})
                if self.logger is not None:
                    for name, value in records.items():
                        self.logger.log_scalar(name, value, step=step)
                    self.logger.log_scalar("loss_bc", stats["loss"], step=step)
                    self.logger.log_scalar("lr", self.scheduler.get_last_lr()[0], step=step)
                    self.logger.log_scalar("samples_per_s", stats["samples_per_s"], step=step)
                bar.set_postfix(loss=f"{stats['loss']:.4f}", sps=f"{stats['samples_per_s']:.0f}")
                window_loss, window_n, t0 = 0.0, 0, time.perf_counter()
                logged = True
            if step % c.checkpoint_every == 0 and step < c.steps:
                self.save()
            bar.update()
            # no line before the first window: it would read "loss=nan samples_per_s=0"
            self._lines.update(
                hold=not logged, loss=stats["loss"], samples_per_s=round(stats["samples_per_s"])
            )


def fit_and_save(
    policy: nn.Module,
    data: TensorDictBase,
    instructions: list[str] | list[list[str]],
    config: TrainConfig,
    out_dir: str | Path,
    labels: dict | None = None,
    scratch_dir: str | Path | None = None,
) -> Path | None:
    """The recipes' training stage: normalise states, train (resuming), export the policy.

    Args:
        policy: any policy of the library.
        data: transitions with action chunks (``add_action_chunks``).
        instructions: one per task id (or a list of paraphrases each: :class:`BCTrainer`).
        config: trainer settings.
        out_dir: logs, checkpoints and ``policy.safetensors``.
        labels: what the run records about itself in the policy file
            (:func:`disc_modules.io.save_policy`; e.g. its preset name and seed).
        scratch_dir: memory-map the replay buffer there (image data).

    Returns:
        The exported ``policy.safetensors`` on rank 0, ``None`` on other DDP ranks.
        Ctrl-C (SIGTERM) exits with status 130 (143) after the trainer saved its checkpoint.
    """
    import json
    import sys

    from disc_modules.io import save_policy
    from disc_modules.keys import STATE_KEY

    states = data.get(STATE_KEY)
    policy.obs_encoder.set_state_stats(states.mean(0), states.std(0))
    buffer = make_replay_buffer(
        data, config.batch_size, config.sampling, config.tasks_per_batch, scratch_dir
    )
    trainer = BCTrainer(policy, buffer, instructions, config, out_dir)
    try:
        stats = trainer.train()
    except KeyboardInterrupt:
        sys.exit(143 if trainer.stop_signal == "SIGTERM" else 130)
    if not trainer.is_main:
        return None
    path = save_policy(policy, Path(out_dir) / "policy.safetensors", labels)
    from disc_modules.experiments.provenance import provenance

    record = {**provenance(), **stats, "config": asdict(config), "diagnostics": trainer.diagnostics}
    previous = Path(out_dir) / "train_stats.json"
    if stats["steps_run"] == 0 and previous.exists():
        # a finished run resumed (to export or evaluate again) took no step: keep the last
        # window its training measured, and who trained it, not an empty window
        old = json.loads(previous.read_text())
        record.update({k: old[k] for k in ("loss", "samples_per_s") if k in old})
        record["trained_by"] = old.get("trained_by") or {
            k: old[k] for k in ("command", "git_commit", "utc_time") if k in old
        }
    atomic_write_text(previous, json.dumps(record, indent=1))
    return path
