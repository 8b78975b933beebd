"""LoRA adapters for the entangled baselines, sized to DISC's generated target network.

For the few-shot comparison: DISC adapts a new task by generating its target
policy (``DISCPolicy.spec.num_params`` values per task); an entangled baseline
adapts by training low-rank updates ``W + (alpha / r) B A`` of its weights with
the base frozen. :func:`add_lora` picks the rank so that the adapters' trainable
count matches a given budget, normally DISC's target size.

Hand-written on :mod:`torch.nn.utils.parametrize` rather than ``peft``: a
parametrization replaces the *weight tensor*, so every path that reads it sees
the update — ``nn.MultiheadAttention``'s ``in_proj_weight`` / ``out_proj.weight``
(read directly by ``F.multi_head_attention_forward``) and the inference fast path
of ``nn.TransformerEncoderLayer``, which bypass a wrapped ``nn.Linear.forward``.
Convolution kernels ``(C_out, C_in, k)`` are adapted as ``(C_out, C_in * k)`` matrices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn
from torch.nn.utils import parametrize

__all__ = ["LoRAConfig", "LoRAReport", "LoRAUpdate", "add_lora", "lora_targets", "merge_lora"]

_WEIGHT_NAMES = ("weight", "in_proj_weight")
_ADAPTED_TYPES = (nn.Linear, nn.MultiheadAttention, nn.Conv1d, nn.Conv2d)


@dataclass
class LoRAConfig:
    """Attributes:
    budget: trainable parameters the adapters should add up to (e.g. DISC's
        ``policy.spec.num_params``); sets the rank. Give ``budget`` or ``rank``.
    rank: fixed rank ``r`` instead of a budget.
    alpha: update scale numerator (the update is ``alpha / r * B @ A``); default ``r``.
    exclude: module-name prefixes left untouched (default: the shared observation
        encoder, which DISC does not regenerate either).

    Examples:
        >>> from torch import nn
        >>> from disc_modules.baselines import LoRAConfig, add_lora
        >>> LoRAConfig(rank=4)
        LoRAConfig(budget=None, rank=4, alpha=None, exclude=('obs_encoder',))
        >>> net = nn.Sequential(nn.Linear(8, 16), nn.ReLU(), nn.Linear(16, 4))
        >>> add_lora(net, LoRAConfig(budget=176)).rank  # 44 adapter parameters per rank
        4
        >>> add_lora(nn.Linear(8, 4), LoRAConfig())
        Traceback (most recent call last):
          ...
        ValueError: LoRAConfig needs exactly one of budget= (trainable count) or rank=.
    """

    budget: int | None = None
    rank: int | None = None
    alpha: float | None = None
    exclude: tuple[str, ...] = field(default_factory=lambda: ("obs_encoder",))


@dataclass
class LoRAReport:
    """Attributes:
    rank: the rank used.
    trainable: trainable parameters after adaptation (the adapters only).
    targets: ``"module.weight"`` names that were adapted.

    Examples:
        >>> from torch import nn
        >>> from disc_modules.baselines import LoRAConfig, add_lora
        >>> net = nn.Sequential(nn.Linear(8, 16), nn.ReLU(), nn.Linear(16, 4))
        >>> report = add_lora(net, LoRAConfig(rank=2))
        >>> report
        LoRAReport(rank=2, trainable=88, targets=['0.weight', '2.weight'])
        >>> report.trainable == sum(p.numel() for p in net.parameters() if p.requires_grad)
        True
    """

    rank: int
    trainable: int
    targets: list[str]


class LoRAUpdate(nn.Module):
    """Parametrization ``W -> W + scale * (B @ A).view_as(W)``; ``B`` starts at zero.

    Args:
        shape: the adapted weight's shape ``(out, ...)``.
        rank: ``r``.
        scale: ``alpha / r``.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from torch.nn.utils import parametrize
        >>> from disc_modules.baselines.lora import LoRAUpdate
        >>> layer = nn.Linear(8, 16)
        >>> update = LoRAUpdate(layer.weight.shape, rank=2, scale=1.0)
        >>> update.lora_a.shape, update.lora_b.shape
        (torch.Size([2, 8]), torch.Size([16, 2]))
        >>> torch.equal(update(layer.weight), layer.weight)  # B starts at zero
        True
        >>> _ = parametrize.register_parametrization(layer, "weight", update)
        >>> layer(torch.zeros(3, 8)).shape
        torch.Size([3, 16])
    """

    def __init__(self, shape: torch.Size, rank: int, scale: float):
        super().__init__()
        out, inp = shape[0], math.prod(shape[1:])
        self.lora_a = nn.Parameter(torch.empty(rank, inp))  # (r, in)
        self.lora_b = nn.Parameter(torch.zeros(out, rank))  # (out, r)
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))
        self.scale = scale

    def forward(self, weight: torch.Tensor) -> torch.Tensor:
        return weight + (self.scale * self.lora_b @ self.lora_a).view_as(weight)


def lora_targets(
    module: nn.Module, exclude: tuple[str, ...] = ()
) -> list[tuple[str, nn.Module, str]]:
    """``(module name, module, weight attribute)`` of every weight LoRA can adapt.

    Linear, multi-head attention (input and output projections) and 1-D/2-D
    convolution weights outside the ``exclude`` prefixes.
    """
    found = []
    for name, sub in module.named_modules():
        if any(name == p or name.startswith(p + ".") for p in exclude):
            continue
        if not isinstance(sub, _ADAPTED_TYPES):
            continue
        for attr in _WEIGHT_NAMES:
            w = getattr(sub, attr, None)
            if isinstance(w, nn.Parameter) and w.dim() >= 2:
                found.append((name, sub, attr))
    return found


def _per_rank(targets: list[tuple[str, nn.Module, str]]) -> int:
    total = 0
    for _, sub, attr in targets:
        shape = getattr(sub, attr).shape
        total += shape[0] + math.prod(shape[1:])
    return total


def add_lora(module: nn.Module, config: LoRAConfig) -> LoRAReport:
    """Freeze ``module`` and add LoRA updates to its weights, in place.

    Args:
        module: a policy (any ``nn.Module``).
        config: the budget or rank.

    Returns:
        The rank, the trainable count (adapters only) and the adapted weights.

    Raises:
        ValueError: neither or both of budget/rank, nothing to adapt, or a budget
            below one rank's cost.
    """
    if (config.budget is None) == (config.rank is None):
        raise ValueError("LoRAConfig needs exactly one of budget= (trainable count) or rank=.")
    targets = lora_targets(module, config.exclude)
    if not targets:
        raise ValueError(
            f"No Linear/attention/conv weights to adapt in {type(module).__name__} "
            f"outside {config.exclude}."
        )
    per_rank = _per_rank(targets)
    if config.rank is not None:
        rank = config.rank
    else:
        rank = round(config.budget / per_rank)
        if rank < 1:
            raise ValueError(
                f"budget {config.budget} is below one rank's cost ({per_rank} parameters over "
                f"{len(targets)} weights); raise it, pass rank=1, or exclude more modules."
            )
    scale = (config.alpha if config.alpha is not None else rank) / rank
    for p in module.parameters():
        p.requires_grad_(False)
    names = []
    for name, sub, attr in targets:
        update = LoRAUpdate(getattr(sub, attr).shape, rank, scale)
        update.to(getattr(sub, attr).device)
        parametrize.register_parametrization(sub, attr, update)
        names.append(f"{name}.{attr}" if name else attr)
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    return LoRAReport(rank=rank, trainable=trainable, targets=names)


def merge_lora(module: nn.Module) -> nn.Module:
    """Fold every LoRA update into its weight (for deployment); plain modules come back."""
    for sub in module.modules():
        if not parametrize.is_parametrized(sub):
            continue
        for attr in list(sub.parametrizations.keys()):
            if any(isinstance(p, LoRAUpdate) for p in sub.parametrizations[attr]):
                parametrize.remove_parametrizations(sub, attr, leave_parametrized=True)
    return module
