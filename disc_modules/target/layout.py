"""Target-network layout: which parameters are generated, and their row tokens.

A :class:`TargetSpec` describes any ``nn.Module`` whose parameters all belong to
``nn.Linear`` layers (activations, reshapes and other parameter-free code may
sit anywhere). It knows

* the layers in registration order, with their shapes;
* the row-wise token layout used by the hypernetwork: one token per output row
  (the weight row plus its bias), a row longer than ``max_row_chunk`` values
  split into several equal chunks;
* the module's own initial parameters (the base the WIN modulates).

Running the target with per-task parameters lives in
:mod:`disc_modules.target.apply` (``TargetSpec.apply`` is a shortcut to it) and
packing a flat batch by task in :mod:`disc_modules.target.grouping`.

Example:
    >>> target = nn.Sequential(nn.Linear(39, 64), nn.ReLU(), nn.Linear(64, 4))
    >>> spec = TargetSpec.from_module(target)
    >>> params = spec.init_params(batch_size=3)          # TensorDict, batch [3]
    >>> spec.apply(params, torch.randn(5, 39), torch.tensor([0, 1, 1, 2, 0])).shape
    torch.Size([5, 4])
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from disc_modules.target.linear import LinearLayout  # re-exported: its home before

__all__ = ["LinearLayout", "TargetSpec", "UnsupportedTargetError"]

# Parameter-free modules that act element-wise (or as identity): an
# ``nn.Sequential`` made only of these and ``nn.Linear`` takes the bmm fast path.
_ELEMENTWISE = (
    nn.ReLU,
    nn.GELU,
    nn.SiLU,
    nn.Tanh,
    nn.Sigmoid,
    nn.ELU,
    nn.LeakyReLU,
    nn.Mish,
    nn.Softplus,
    nn.Identity,
    nn.Dropout,  # element-wise too; follows train()/eval() through TargetApply
)


class UnsupportedTargetError(TypeError):
    """The target module holds parameters outside ``nn.Linear`` layers.

    Examples:
        >>> from torch import nn
        >>> from disc_modules.target import TargetSpec
        >>> TargetSpec.from_module(nn.Sequential(nn.Linear(4, 8), nn.LayerNorm(8)))
        Traceback (most recent call last):
          ...
        disc_modules.target.layout.UnsupportedTargetError: Target parameter '1.weight' belongs to LayerNorm ('1'); TargetSpec supports targets whose parameters all live in nn.Linear layers. Move that layer out of the target (e.g. into the shared observation encoder) or replace it with nn.Linear.
        >>> TargetSpec.from_module(nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8, affine=False)))
        Traceback (most recent call last):
          ...
        disc_modules.target.layout.UnsupportedTargetError: Target has buffers ['1.running_mean', '1.running_var', '1.num_batches_tracked']; generated targets must be stateless (no BatchNorm).
    """


class TargetSpec:
    """Parameter layout of a target network and its functional application.

    Build it with :meth:`from_module`. The spec keeps a private, frozen copy of
    the module: the function ``torch.func.functional_call`` runs and the source
    of :meth:`init_params`; its own weights are never trained or saved. The
    copy is outside any module tree; :class:`~disc_modules.target.apply.TargetApply`
    passes ``train()`` / ``eval()`` on to it.

    Args:
        module: the target network.
        layers: its ``nn.Linear`` layouts in registration order.
        max_row_chunk: longest row a single token holds.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(39, 64), nn.ReLU(), nn.Linear(64, 4))
        >>> spec = TargetSpec.from_module(target)
        >>> spec
        TargetSpec([0:39->64, 2:64->4], params=2820, tokens=68)
        >>> params = spec.init_params(batch_size=3)  # the module's own weights, 3 times
        >>> params["0", "weight"].shape, params.batch_size
        (torch.Size([3, 64, 39]), torch.Size([3]))
        >>> rows = spec.to_rows(params)  # (K, out, chunks, chunk_size): a row is weights + bias
        >>> [tuple(r.shape) for r in rows]
        [(3, 64, 1, 40), (3, 4, 1, 65)]
        >>> bool((spec.from_rows(rows) == params).all())
        True
        >>> spec.apply(params, torch.randn(5, 39), torch.tensor([0, 1, 1, 2, 0])).shape
        torch.Size([5, 4])
    """

    def __init__(self, module: nn.Module, layers: tuple[LinearLayout, ...], max_row_chunk: int):
        self.module = module
        self.layers = layers
        self.max_row_chunk = max_row_chunk
        self.mlp_plan = _mlp_plan(module)

    # ------------------------------------------------------------------ build
    @classmethod
    def from_module(cls, module: nn.Module, max_row_chunk: int = 512) -> TargetSpec:
        """Describe ``module``; every parameter must belong to an ``nn.Linear``.

        Args:
            module: the target network (e.g. an ``nn.Sequential`` MLP).
            max_row_chunk: rows longer than this are split into
                ``ceil(row_len / max_row_chunk)`` equal tokens (default 512,
                as the authors' code).

        Raises:
            UnsupportedTargetError: a parameter belongs to another layer type
                (the error names it) or the module has no Linear layer.
        """
        if max_row_chunk < 1:
            raise ValueError(f"max_row_chunk must be >= 1, got {max_row_chunk}.")
        linear_names = {name for name, m in module.named_modules() if isinstance(m, nn.Linear)}
        for pname, _ in module.named_parameters():
            owner = pname.rsplit(".", 1)[0] if "." in pname else ""
            if owner not in linear_names:
                owner_mod = module.get_submodule(owner) if owner else module
                raise UnsupportedTargetError(
                    f"Target parameter {pname!r} belongs to {type(owner_mod).__name__} "
                    f"({owner or '<root>'!r}); TargetSpec supports targets whose parameters all "
                    "live in nn.Linear layers. Move that layer out of the target (e.g. into the "
                    "shared observation encoder) or replace it with nn.Linear."
                )
        if any(True for _ in module.buffers()):
            names = [n for n, _ in module.named_buffers()]
            raise UnsupportedTargetError(
                f"Target has buffers {names}; generated targets must be stateless (no BatchNorm)."
            )
        layers = []
        for name, m in module.named_modules():
            if isinstance(m, nn.Linear):
                row_len = m.in_features + int(m.bias is not None)
                chunks = math.ceil(row_len / max_row_chunk)
                layers.append(
                    LinearLayout(
                        name=name,
                        in_features=m.in_features,
                        out_features=m.out_features,
                        bias=m.bias is not None,
                        num_chunks=chunks,
                        chunk_size=math.ceil(row_len / chunks),
                    )
                )
        if not layers:
            raise UnsupportedTargetError(
                f"{type(module).__name__} has no nn.Linear layer to generate."
            )
        return cls(copy.deepcopy(module).requires_grad_(False), tuple(layers), max_row_chunk)

    # ------------------------------------------------------------ properties
    @property
    def in_features(self) -> int:
        return self.layers[0].in_features

    @property
    def out_features(self) -> int:
        return self.layers[-1].out_features

    @property
    def num_params(self) -> int:
        """Parameters generated per task."""
        return sum(layer.num_params for layer in self.layers)

    @property
    def num_tokens(self) -> int:
        """Parameter tokens per task over all layers."""
        return sum(layer.num_tokens for layer in self.layers)

    def __repr__(self) -> str:
        shapes = ", ".join(
            f"{lay.name}:{lay.in_features}->{lay.out_features}" for lay in self.layers
        )
        return f"TargetSpec([{shapes}], params={self.num_params}, tokens={self.num_tokens})"

    # --------------------------------------------------------- param helpers
    def init_params(self, batch_size: int = 1) -> TensorDict:
        """The module's own initial parameters, repeated ``batch_size`` times."""
        td = TensorDict.from_module(self.module).detach().clone()
        return td.unsqueeze(0).expand(batch_size).clone()

    def to_rows(self, params: TensorDictBase) -> list[torch.Tensor]:
        """Per-layer rows, zero-padded and chunked.

        Args:
            params: TensorDict with batch ``[K]``, layout of ``TensorDict.from_module``.

        Returns:
            One ``(K, out_i, num_chunks_i, chunk_size_i)`` tensor per layer.
        """
        rows = []
        for lay in self.layers:
            w = params.get((*lay.key, "weight"))  # (K, out, in)
            row = (
                torch.cat([w, params.get((*lay.key, "bias")).unsqueeze(-1)], -1) if lay.bias else w
            )
            pad = lay.num_chunks * lay.chunk_size - lay.row_len
            if pad:
                row = nn.functional.pad(row, (0, pad))
            rows.append(row.unflatten(-1, (lay.num_chunks, lay.chunk_size)))
        return rows

    def param_keys(self) -> list[tuple[str, ...]]:
        """The parameter keys in layer order: each layer's weight, then its bias."""
        keys = []
        for lay in self.layers:
            keys.append((*lay.key, "weight"))
            if lay.bias:
                keys.append((*lay.key, "bias"))
        return keys

    def row_values(self, rows: list[torch.Tensor]) -> list[torch.Tensor]:
        """Chunked rows to the parameter tensors, in :meth:`param_keys` order (tensors only,
        so a compiled graph can hold it: :meth:`WeightInitNetwork.compile_core`).

        Args:
            rows: one ``(K, out_i, num_chunks_i, chunk_size_i)`` tensor per layer.

        Returns:
            ``(K, out, in)`` weights and ``(K, out)`` biases.
        """
        if len(rows) != len(self.layers):
            raise ValueError(f"Expected {len(self.layers)} row tensors, got {len(rows)}.")
        values = []
        for lay, row in zip(self.layers, rows):
            flat = row.flatten(-2)[..., : lay.row_len]  # (K, out, row_len)
            values.append(flat[..., : lay.in_features])
            if lay.bias:
                values.append(flat[..., lay.in_features])
        return values

    def params_from_values(self, values: list[torch.Tensor]) -> TensorDict:
        """:meth:`row_values`' tensors (or any in :meth:`param_keys` order) as a parameter
        TensorDict whose batch is the first weight's leading dims (``[K]``)."""
        keys = self.param_keys()
        if len(values) != len(keys):
            raise ValueError(f"Expected {len(keys)} parameter tensors, got {len(values)}.")
        out = TensorDict({}, batch_size=values[0].shape[:-2], device=values[0].device)
        for key, value in zip(keys, values):
            out.set(key, value)
        return out

    def from_rows(self, rows: list[torch.Tensor]) -> TensorDict:
        """Inverse of :meth:`to_rows`: chunked rows back to a parameter TensorDict."""
        return self.params_from_values(self.row_values(rows))

    # ------------------------------------------------------------ apply
    def apply(
        self,
        params: TensorDictBase,
        obs: torch.Tensor,
        task_index: torch.Tensor | None = None,
        fast: bool = True,
    ) -> torch.Tensor:
        """Shortcut to :func:`disc_modules.target.apply.apply_per_task`.

        Args:
            params: generated parameters, TensorDict with batch ``[K]``.
            obs: ``(N, in_features)`` observation features.
            task_index: ``(N,)`` int, row ``n`` uses ``params[task_index[n]]``.
            fast: allow the measured MLP fast path.

        Returns:
            ``(N, out_features)`` fp32.
        """
        from disc_modules.target.apply import apply_per_task

        return apply_per_task(self, params, obs, task_index, fast)

    def apply_grouped(
        self, params: TensorDictBase, obs: torch.Tensor, fast: bool = True
    ) -> torch.Tensor:
        """Shortcut to :func:`disc_modules.target.apply.apply_grouped`: ``(K, M, D) -> (K, M, out)``."""
        from disc_modules.target.apply import apply_grouped

        return apply_grouped(self, params, obs, fast)

    def check_features(self, obs: torch.Tensor) -> None:
        """Raise a clear error when ``obs`` does not have the target's input width."""
        if obs.shape[-1] != self.in_features:
            raise ValueError(
                f"Target expects {self.in_features} input features, got obs of shape "
                f"{tuple(obs.shape)}; check the observation encoder's output size."
            )


def _mlp_plan(module: nn.Module) -> list[LinearLayout | Callable] | None:
    """Steps for the bmm fast path, or None when ``module`` is not a plain MLP."""
    if not isinstance(module, nn.Sequential):
        return None
    plan: list[LinearLayout | Callable] = []
    for name, child in module.named_children():
        if isinstance(child, nn.Linear):
            row_len = child.in_features + int(child.bias is not None)
            plan.append(
                LinearLayout(
                    name, child.in_features, child.out_features, child.bias is not None, 1, row_len
                )
            )
        elif isinstance(child, _ELEMENTWISE):
            plan.append(child)
        else:
            return None
    return plan
