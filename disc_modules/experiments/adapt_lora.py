"""Few-shot adaptation of an entangled baseline with LoRA adapters (issue 12's control).

An entangled policy (FiLM, Octo-style, Diffusion Policy) has no generated
parameters to fine-tune, so it adapts to a new task the way such models are
usually adapted: low-rank updates ``W + (alpha / r) B A`` of its weights, the
trained weights frozen (:func:`disc_modules.baselines.lora.add_lora`). With the
adapters' trainable count set to DISC's generated-target size
(``LoRAConfig(budget=disc_policy.spec.num_params)``), both adapt the same number
of values per task.

Everything else follows :func:`disc_modules.experiments.adapt.adapt`, so the two are
compared on one protocol: the same K-demo subsets (:func:`~disc_modules.experiments.adapt.select_demos`),
the same seeded batch order, Adam at the same rate, the policy's own training
loss (:func:`~disc_modules.experiments.train.trainer.make_loss_module`: ``BCLoss`` on the
chunk, or Diffusion Policy's noise prediction), evaluation callbacks at the same
steps. The policy is in eval mode throughout (no image augmentation, no
dropout), as DISC's target is during its adaptation. The observation encoder is
not adapted (``LoRAConfig.exclude``), as DISC does not regenerate it.

Example:
    >>> adapted = adapt_lora(film, "turn the lock on the door to lock it", demos,
    ...                      AdaptConfig(steps=200, shots=5), LoRAConfig(budget=150_048))
    >>> evaluate_tasks(adapted, ...)  # a policy with the same keys as ``film``
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torch import nn

from disc_modules.baselines.common import EntangledPolicy
from disc_modules.baselines.lora import LoRAConfig, LoRAReport, add_lora
from disc_modules.experiments.adapt import AdaptConfig, _generator, _with_chunks, select_demos
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, INSTRUCTION_KEY

__all__ = ["LORA_INIT", "adapt_lora", "check_lora_adaptable", "lora_bc_loss", "lora_copy"]

#: The name of the one starting point of a LoRA adaptation: the trained policy with
#: zero-initialised adapters (``B = 0``, so step 0 is the trained policy itself).
LORA_INIT = "lora"


def check_lora_adaptable(policy: nn.Module) -> EntangledPolicy:
    """Return ``policy`` if it is an entangled baseline; raise a clear error otherwise.

    Raises:
        TypeError: ``policy`` generates its parameters (adapt it with
            :func:`disc_modules.experiments.adapt.adapt` instead).
    """
    if not isinstance(policy, EntangledPolicy):
        raise TypeError(
            f"{type(policy).__name__} is not an entangled baseline: LoRA adaptation is for "
            "FiLM, Octo-style and Diffusion Policy. A policy with a hypernetwork (DISC, "
            "HyperZero, HyPoGen) adapts its generated parameters: disc_modules.experiments.adapt.adapt."
        )
    return policy


def lora_copy(policy: nn.Module, lora: LoRAConfig | None = None) -> EntangledPolicy:
    """A copy of an entangled baseline with LoRA adapters added; ``policy`` is untouched.

    The frozen text encoder lives outside the module tree, so the copy shares it
    instead of duplicating it. The adapters start at ``B = 0``: the copy acts as
    ``policy`` until they are trained. Their initialisation of ``A`` draws from the
    global torch generator (seed it, or fork it, for a reproducible copy).

    Args:
        policy: an entangled baseline (:func:`check_lora_adaptable`).
        lora: the adapters' budget or rank (default: rank 8).

    Returns:
        The copy, with the adapters as parametrizations and ``copy.lora_report``
        (:class:`~disc_modules.baselines.lora.LoRAReport`).

    Raises:
        TypeError: ``policy`` is not an entangled baseline.
    """
    check_lora_adaptable(policy)
    text_encoder = policy.text_encoder
    adapted = copy.deepcopy(policy, memo={id(text_encoder): text_encoder})
    report: LoRAReport = add_lora(adapted, lora or LoRAConfig(rank=8))
    adapted.lora_report = report
    return adapted


def _batch_data(policy: EntangledPolicy, demos: TensorDictBase) -> TensorDictBase:
    """The demos' observation keys and chunk targets (of the policy's horizon, added when
    missing), on the policy's device."""
    demos = _with_chunks(policy, demos)
    keys = [*policy.obs_encoder.in_keys, ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY]
    return demos.select(*keys).to(policy.device)


def _loss(loss_module, data: TensorDictBase, instruction: str) -> torch.Tensor:
    batch = data.clone(False)  # a shallow copy: the instruction is set on it, not on data
    batch.set_non_tensor(INSTRUCTION_KEY, instruction)
    return loss_module(batch)["loss_bc"]


@torch.no_grad()
def lora_bc_loss(policy: nn.Module, demos: TensorDictBase, instruction: str) -> float:
    """The training loss of ``policy`` (adapted or not) on all of ``demos`` for ``instruction``.

    For Diffusion Policy the loss is a one-sample estimate over noise and timesteps,
    drawn from a fixed seed (the same draw at every call, the global RNG untouched).
    """
    from disc_modules.experiments.train.trainer import make_loss_module

    check_lora_adaptable(policy)
    data = _batch_data(policy, demos)
    was_training = policy.training
    policy.eval()
    try:
        with torch.random.fork_rng(devices=_cuda_devices(policy)):
            torch.manual_seed(0)  # Diffusion Policy's noise: the same draw at every call
            return float(_loss(make_loss_module(policy), data, instruction))
    finally:
        policy.train(was_training)


def adapt_lora(
    policy: nn.Module,
    instruction: str,
    demos: TensorDictBase,
    config: AdaptConfig | None = None,
    lora: LoRAConfig | None = None,
    on_eval: Callable[[int, nn.Module], None] | None = None,
) -> nn.Module:
    """Fine-tune LoRA adapters of a copy of ``policy`` on demonstrations of ``instruction``.

    ``policy`` itself is left untouched (its weights, gradients and mode): a copy
    gets the adapters, and only the adapters are trained. The frozen text encoder
    is shared with the copy, not duplicated.

    Args:
        policy: an entangled baseline (:func:`check_lora_adaptable`).
        instruction: the new task's instruction (every demonstration row gets it).
        demos: transitions ``[N]`` with the policy's observation keys, ``"action"``
            and ``"episode"`` (chunks added when missing); with ``config.shots = K``
            only K demonstrations are used, the same K as :func:`~disc_modules.experiments.adapt.adapt`
            draws for the same seed.
        config: steps, Adam rate, batch size, evaluation steps, K and seed
            (``config.init`` is not used: a LoRA run starts from the trained policy).
        lora: the adapters' budget or rank (default: rank 8).
        on_eval: called as ``on_eval(step, adapted)`` at every step of ``config.eval_at``
            (step 0 before any update) with the adapted copy in eval mode; it may run
            rollouts with it.

    Returns:
        The adapted copy in eval mode, with the adapters as parametrizations
        (``merge_lora`` folds them in for saving), and ``adapted.lora_report``
        (:class:`~disc_modules.baselines.lora.LoRAReport`).

    Raises:
        TypeError: ``policy`` is not an entangled baseline.
        ValueError: ``config.shots`` exceeds the demonstrations given, or the
            demonstrations do not fit the policy.
    """
    from disc_modules.experiments.train.trainer import make_loss_module

    config = config or AdaptConfig()
    check_lora_adaptable(policy)
    if config.shots is not None:
        demos = select_demos(demos, config.shots, config.seed)
    # Every random draw of the run comes from the seed, not from the process's state: the
    # adapters' initialisation and Diffusion Policy's training noise from the "init"
    # stream, the batch order from its own generator; a callback (rollouts, DDIM noise)
    # runs in a fork of its own, so a cached evaluation that draws nothing changes nothing.
    with torch.random.fork_rng(devices=_cuda_devices(policy)):
        torch.manual_seed(int(torch.randint(2**62, (), generator=_generator(config.seed, "init"))))
        adapted = lora_copy(policy, lora)  # the copy draws nothing; the adapters' A does
        adapted.eval()
        data = _batch_data(adapted, demos)
        loss_module = make_loss_module(adapted)
        trainable = [p for p in adapted.parameters() if p.requires_grad]
        optimizer = torch.optim.Adam(trainable, lr=config.lr)
        generator = _generator(config.seed, "batches")
        n = data.batch_size[0]
        batch = min(config.batch_size, n)
        eval_at = set(config.eval_at)
        for step in range(config.steps + 1):
            if on_eval is not None and step in eval_at:
                with torch.random.fork_rng(devices=_cuda_devices(adapted)):
                    on_eval(step, adapted)
                adapted.eval()  # whatever the callback did with the mode
            if step == config.steps:
                break
            index = torch.randperm(n, generator=generator)[:batch].to(data.device)
            loss = _loss(loss_module, data[index], instruction)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    return adapted


def _cuda_devices(module: nn.Module) -> list[int]:
    """The CUDA device of ``module`` for ``fork_rng`` (none on CPU)."""
    device = next(module.parameters()).device
    return [device.index or 0] if device.type == "cuda" else []
