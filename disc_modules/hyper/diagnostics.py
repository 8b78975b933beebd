"""Training diagnostics of the hypernetwork: how much each refinement step moves theta.

:class:`UpdateMonitor` hooks a :class:`~disc_modules.hyper.policy.HyperPolicy`
and, while ``active``, records per layer

* ``win_spread/layer{i}``: how far the tasks' ``theta^(0)`` lie from their mean,
  ``mean_k ||theta0_k - mean(theta0)|| / ||mean(theta0)||``;
* ``update_ratio/step{t}/layer{i}``: the relative size of refinement step
  ``t``'s update, ``mean_k ||theta^(t+1)_k - theta^(t)_k|| / ||theta^(t)_k||``.

The recipes' trainer turns it on for one step per logging window, so its cost
(a few norms) is paid every ``log_every`` steps only.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from disc_modules.keys import PARAMS_KEY

__all__ = ["UpdateMonitor", "layer_norms"]


def layer_norms(spec, params: TensorDictBase) -> torch.Tensor:
    """``(K, n_layers)`` Frobenius norm of each task's rows (weights and bias) per layer."""
    return torch.stack([r.flatten(-3).norm(dim=-1) for r in spec.to_rows(params)], -1)


class UpdateMonitor:
    """Records WIN spread and refinement update ratios (see the module docstring).

    Args:
        hyper: the hypernetwork to watch.
        params_key: where its blocks keep the parameters.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.hyper import HyperPolicy
        >>> from disc_modules.hyper.diagnostics import UpdateMonitor
        >>> from disc_modules.keys import TASK_MASK_KEY, TASK_TOKENS_KEY
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> hyper = HyperPolicy.build(spec, task_dim=8, d_model=16, num_heads=2, win_layers=1)
        >>> monitor = UpdateMonitor(hyper)
        >>> tasks = TensorDict(
        ...     {
        ...         TASK_TOKENS_KEY: torch.randn(3, 4, 8),
        ...         TASK_MASK_KEY: torch.ones(3, 4, dtype=torch.bool),
        ...     },
        ...     batch_size=[3],
        ... )
        >>> _ = hyper(tasks.clone())
        >>> monitor.pop()  # not active: nothing recorded
        {}
        >>> monitor.active = True
        >>> _ = hyper(tasks.clone())
        >>> records = monitor.pop()
        >>> sorted(records)
        ['update_ratio/step0/layer0', 'update_ratio/step0/layer1', 'win_spread/layer0', 'win_spread/layer1']
        >>> all(value > 0 for value in records.values()), monitor.pop()
        (True, {})
    """

    def __init__(self, hyper, params_key=PARAMS_KEY):
        self.hyper = hyper
        self.params_key = params_key
        self.active = False
        self.records: dict[str, float] = {}
        self._before: dict[int, TensorDictBase] = {}
        hyper.win.register_forward_hook(self._after_win)
        for t, step in enumerate(hyper.steps):
            step.register_forward_pre_hook(self._before_step(t))
            step.register_forward_hook(self._after_step(t))

    def pop(self) -> dict[str, float]:
        """The records since the last call (and clears them)."""
        out, self.records = self.records, {}
        return out

    @torch.no_grad()
    def _after_win(self, module, args, out) -> None:
        if not self.active:
            return
        theta = out.get(self.params_key).detach()
        mean = theta.mean(0, keepdim=True)
        spread = layer_norms(self.hyper.spec, theta - mean).mean(0)
        scale = layer_norms(self.hyper.spec, mean)[0].clamp_min(1e-12)
        for i, v in enumerate((spread / scale).tolist()):
            self.records[f"win_spread/layer{i}"] = v

    def _before_step(self, t: int):
        def hook(module, args) -> None:
            if self.active:
                self._before[t] = args[0].get(self.params_key).detach()

        return hook

    def _after_step(self, t: int):
        @torch.no_grad()
        def hook(module, args, out) -> None:
            if not self.active or t not in self._before:
                return
            old = self._before.pop(t)
            new = out.get(self.params_key).detach()
            spec = self.hyper.spec
            ratio = (layer_norms(spec, new - old) / layer_norms(spec, old).clamp_min(1e-12)).mean(0)
            for i, v in enumerate(ratio.tolist()):
                self.records[f"update_ratio/step{t}/layer{i}"] = v

        return hook
