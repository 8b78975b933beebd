"""Meta-update: decode pseudo-gradients into a parameter update with a learned step size."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.layers import RowDecoder
from disc_modules.keys import PARAMS_KEY, PSEUDO_GRADS_KEY, STEP_SIZE_KEY
from disc_modules.target import TargetSpec

__all__ = ["MetaUpdate", "STEP_GATES"]

#: How the learned per-layer step size ``s_i`` scales the decoded update.
STEP_GATES = ("sigmoid", "exp")


class MetaUpdate(TensorDictModuleBase):
    """``theta <- theta + eta_t * g(s_i) * Decode_i(grad_i)`` (Algorithm 1, lines 15-16).

    Each layer's row pseudo-gradients are decoded into row updates by a
    :class:`RowDecoder` (which normalises its input tokens). The step size is
    the schedule value ``eta_t`` of the refinement step, read from
    ``step_size_key`` (one value per task, written by the step) or, when the
    tensordict has none, ``default_step_size``; times a learned per-layer gate:

    * ``"sigmoid"``: ``g(s) = sigmoid(s)``, the authors' code; the update is
      capped at ``eta_t`` times the decoded one.
    * ``"exp"``: ``g(s) = exp(s)``, an uncapped learned scale (the paper's
      refinement equation has no cap); starts at ``eta_t``.

    The update is added in fp32 whatever the autocast context: under bf16 a
    small update to a weight of order 1 would round away.

    Args:
        spec: the target layout.
        d_model: token width.
        gate: ``"sigmoid"`` or ``"exp"``.
        default_step_size: ``eta`` when the input has no ``step_size_key``.
        rows_per_token: rows per pseudo-gradient token ``g`` (as the tokenizer's).

    Keyword Args:
        pseudo_grads_key: input ``{i: (B, ceil(out_i / g), d)}``.
        params_key: parameters read and overwritten with the updated ones.
        step_size_key: input ``(B,)`` schedule value ``eta_t`` (optional).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.hyper import MetaUpdate
        >>> from disc_modules.keys import PARAMS_KEY, PSEUDO_GRADS_KEY, STEP_SIZE_KEY
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> meta = MetaUpdate(spec, d_model=16)
        >>> meta.layer_gates().tolist()  # sigmoid(0) per layer: half of eta_t to start
        [0.5, 0.5]
        >>> theta = spec.init_params(batch_size=2)
        >>> td = TensorDict(
        ...     {
        ...         PARAMS_KEY: theta.clone(),
        ...         PSEUDO_GRADS_KEY: {"0": torch.randn(2, 8, 16), "1": torch.randn(2, 2, 16)},
        ...     },
        ...     batch_size=[2],
        ... )
        >>> updated = meta(td)[PARAMS_KEY]  # eta = default_step_size: no STEP_SIZE_KEY given
        >>> updated["0", "weight"].shape, bool((updated == theta).all())
        (torch.Size([2, 8, 3]), False)
        >>> td[PARAMS_KEY], td[STEP_SIZE_KEY] = theta.clone(), torch.zeros(2)
        >>> bool((meta(td)[PARAMS_KEY] == theta).all())  # eta_t = 0: theta stays
        True
        >>> MetaUpdate(spec, 16, gate="tanh")
        Traceback (most recent call last):
          ...
        ValueError: gate must be one of ('sigmoid', 'exp'), got 'tanh'.
    """

    def __init__(
        self,
        spec: TargetSpec,
        d_model: int,
        gate: str = "sigmoid",
        default_step_size: float = 1e-2,
        rows_per_token: int = 1,
        *,
        pseudo_grads_key: NestedKey = PSEUDO_GRADS_KEY,
        params_key: NestedKey = PARAMS_KEY,
        step_size_key: NestedKey = STEP_SIZE_KEY,
    ):
        super().__init__()
        if gate not in STEP_GATES:
            raise ValueError(f"gate must be one of {STEP_GATES}, got {gate!r}.")
        self.spec = spec
        self.gate = gate
        self.default_step_size = default_step_size
        self.in_keys = [pseudo_grads_key, params_key, step_size_key]
        self.out_keys = [params_key]
        self.decoders = nn.ModuleList(
            [RowDecoder(lay, d_model, rows_per_token=rows_per_token) for lay in spec.layers]
        )
        self.step_logit = nn.Parameter(torch.zeros(len(spec.layers)))

    def layer_gates(self) -> torch.Tensor:
        """``g(s_i)`` per layer, ``(n_layers,)``."""
        s = self.step_logit.float()
        return torch.sigmoid(s) if self.gate == "sigmoid" else torch.exp(s)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        grads = tensordict.get(self.in_keys[0])
        params = tensordict.get(self.in_keys[1])
        batch = params.batch_size[0]
        eta = tensordict.get(self.in_keys[2], None)
        if eta is None:
            eta = torch.full((batch,), self.default_step_size, device=self.step_logit.device)
        eta = eta.float().view(batch, 1, 1, 1)  # (B, 1, 1, 1) broadcast over rows
        gates = self.layer_gates()
        decoded = [dec(grads.get(str(i))) for i, dec in enumerate(self.decoders)]
        with torch.autocast(self.step_logit.device.type, enabled=False):
            rows = [eta * gates[i] * r.float() for i, r in enumerate(decoded)]
            delta = self.spec.from_rows(rows)
            tensordict.set(self.out_keys[0], params.float() + delta)
        return tensordict
