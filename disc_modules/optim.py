"""The optimizer's parameter groups of a policy (model-side: the trainer and the LeRobot
plugin build AdamW from them; :mod:`disc_modules.experiments.train.trainer` re-exports it)."""

from __future__ import annotations

from torch import nn

__all__ = ["param_groups"]


def param_groups(module: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups of ``module``'s trainable parameters: matrices get ``weight_decay``;
    biases, norm scales, embeddings and queries (1-D or named so) none."""
    decay, no_decay = [], []
    for name, p in module.named_parameters():
        if not p.requires_grad:
            continue
        # matrices decay; biases, norm scales, embeddings / queries (1-D or named so) do not
        (
            decay if p.dim() >= 2 and "embed" not in name and "queries" not in name else no_decay
        ).append(p)
    return [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
