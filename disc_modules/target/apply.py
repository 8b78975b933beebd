"""Running a target network with per-task generated parameters.

Two executors compute the same function (``tests/test_target.py`` checks it):

* :func:`apply_functional` - ``torch.func.functional_call`` under
  ``torch.func.vmap`` over tasks: the general path, for any target module.
* :func:`apply_mlp_fast` - one ``torch.baddbmm`` per layer for plain MLPs
  (``nn.Sequential`` of ``Linear``, element-wise activations and ``Dropout``).
  ``benchmarks/throughput.py`` measures it against the general path
  (docs/benchmarks.md): on 2 CPU cores it was 1.02x faster for a training step
  and 1.21x for a forward pass without gradients, short of 1.5x, so it is off
  by default (``TargetApply(fast_inference=True)``
  uses it when gradients are off).

Both run in fp32 whatever the autocast context: the generated parameters are
fp32 and casting them to bf16 would quantise the per-task differences that the
hypernetwork writes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from disc_modules.keys import OBS_FEATURES_KEY, PARAMS_KEY, TASK_INDEX_KEY
from disc_modules.target.grouping import check_task_index, pack_by_task
from disc_modules.target.linear import LinearLayout

if TYPE_CHECKING:  # annotations only: layout's TargetSpec.apply imports this module
    from disc_modules.target.layout import TargetSpec

__all__ = ["TargetApply", "apply_functional", "apply_grouped", "apply_mlp_fast", "apply_per_task"]


def apply_functional(spec: TargetSpec, params: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
    """``vmap(functional_call)``: task ``k``'s parameters on ``obs[k]``, any target.

    Args:
        spec: the target layout (its ``module`` is the function called).
        params: TensorDict with batch ``[K]``.
        obs: ``(K, M, in_features)``.

    Returns:
        ``(K, M, out_features)``.
    """
    flat = dict(params.flatten_keys(".").items())

    def call(p: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(spec.module, p, (x,))

    return torch.func.vmap(call, randomness="different")(flat, obs)


def apply_mlp_fast(spec: TargetSpec, params: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
    """One ``baddbmm`` per layer; ``spec.mlp_plan`` must not be ``None``.

    Args / Returns: as :func:`apply_functional`.
    """
    h = obs
    for step in spec.mlp_plan:
        if isinstance(step, LinearLayout):
            w = params.get((*step.key, "weight"))  # (K, out, in)
            if step.bias:
                b = params.get((*step.key, "bias")).unsqueeze(1)  # (K, 1, out)
                h = torch.baddbmm(b, h, w.transpose(1, 2))  # (K, M, out)
            else:
                h = torch.bmm(h, w.transpose(1, 2))
        else:
            h = step(h)
    return h


def apply_grouped(
    spec: TargetSpec, params: TensorDictBase, obs: torch.Tensor, fast: bool = True
) -> torch.Tensor:
    """Task ``k``'s parameters on ``obs[k]``, in fp32.

    Args:
        spec: the target layout.
        params: TensorDict with batch ``[K]``.
        obs: ``(K, M, in_features)``.
        fast: use :func:`apply_mlp_fast` when the target is a plain MLP.

    Returns:
        ``(K, M, out_features)`` fp32.
    """
    spec.check_features(obs)
    if params.batch_dims != 1:
        raise ValueError(f"params must have one batch dim [K], got batch_size={params.batch_size}.")
    if obs.shape[0] != params.batch_size[0]:
        raise ValueError(f"obs has {obs.shape[0]} task groups, params {params.batch_size[0]}.")
    with torch.autocast(obs.device.type, enabled=False):
        params, obs = params.float(), obs.float()
        if fast and spec.mlp_plan is not None:
            return apply_mlp_fast(spec, params, obs)
        return apply_functional(spec, params, obs)


def apply_per_task(
    spec: TargetSpec,
    params: TensorDictBase,
    obs: torch.Tensor,
    task_index: torch.Tensor | None = None,
    fast: bool = True,
) -> torch.Tensor:
    """Run the target on a flat batch, row ``n`` with ``params[task_index[n]]``.

    Rows are packed into a padded ``(K, M, D)`` block per task (no per-sample
    copy of the parameters), run by :func:`apply_grouped` and unpacked.

    Args:
        spec: the target layout.
        params: generated parameters, TensorDict with batch ``[K]``.
        obs: ``(N, in_features)`` observation features.
        task_index: ``(N,)`` ints; ``None`` means one row per task (``N == K``)
            or, when ``K == 1``, the same parameters for every row.
        fast: allow the MLP fast path.

    Returns:
        ``(N, out_features)`` fp32.
    """
    if params.batch_dims != 1:
        raise ValueError(f"params must have one batch dim [K], got batch_size={params.batch_size}.")
    num_tasks = params.batch_size[0]
    spec.check_features(obs)
    n = obs.shape[0]
    if task_index is None:
        if n == num_tasks:
            return apply_grouped(spec, params, obs.unsqueeze(1), fast).squeeze(1)
        if num_tasks == 1:
            return apply_grouped(spec, params, obs.unsqueeze(0), fast).squeeze(0)
        raise ValueError(
            f"task_index is required when obs has {n} rows and params hold {num_tasks} tasks."
        )
    task_index = check_task_index(task_index.to(obs.device), n, num_tasks)
    block, task, slot = pack_by_task(obs, task_index, num_tasks)
    return apply_grouped(spec, params, block, fast)[task, slot]


class TargetApply(TensorDictModuleBase):
    """The generated target as a TensorDict module: features + parameters -> output.

    It sits in the policy's module tree, so ``train()`` / ``eval()`` reach the
    target's own mode-dependent layers (``Dropout``) through the spec's
    function module, which is kept outside the tree (its weights are never
    used or saved).

    Args:
        spec: the target layout.
        fast_inference: use the MLP fast path when gradients are disabled (see
            :mod:`disc_modules.target.apply`); ``vmap(functional_call)`` otherwise
            and by default.

    Keyword Args:
        params_key: ``[K]`` parameter TensorDict (read from the input).
        features_key: ``(N, in_features)`` observation features.
        task_index_key: ``(N,)`` task row of each feature row (optional).
        out_key: ``(N, out_features)`` output.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.keys import OBS_FEATURES_KEY, PARAMS_KEY, TASK_INDEX_KEY
        >>> from disc_modules.target import TargetApply, TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> params = spec.init_params(batch_size=2)  # K = 2 tasks
        >>> params["2", "weight"] = torch.zeros(2, 2, 8)  # each task outputs its last bias
        >>> params["2", "bias"] = torch.tensor([[0.0, 0.0], [1.0, -1.0]])
        >>> td = TensorDict(
        ...     {
        ...         PARAMS_KEY: params,
        ...         OBS_FEATURES_KEY: torch.randn(3, 3),  # N = 3 feature rows
        ...         TASK_INDEX_KEY: torch.tensor([0, 1, 1]),  # the task of each row
        ...     }
        ... )
        >>> TargetApply(spec)(td)["disc", "target_out"]
        tensor([[ 0.,  0.],
                [ 1., -1.],
                [ 1., -1.]])
    """

    def __init__(
        self,
        spec: TargetSpec,
        fast_inference: bool = False,
        *,
        params_key: NestedKey = PARAMS_KEY,
        features_key: NestedKey = OBS_FEATURES_KEY,
        task_index_key: NestedKey = TASK_INDEX_KEY,
        out_key: NestedKey = ("disc", "target_out"),
    ):
        super().__init__()
        self.spec = spec
        self.fast_inference = fast_inference
        self.in_keys = [params_key, features_key, task_index_key]
        self.out_keys = [out_key]

    def train(self, mode: bool = True) -> TargetApply:
        self.spec.module.train(mode)
        return super().train(mode)

    def run(
        self, params: TensorDictBase, features: torch.Tensor, task_index: torch.Tensor | None
    ) -> torch.Tensor:
        """:func:`apply_per_task` with this module's settings."""
        fast = self.fast_inference and not torch.is_grad_enabled()
        return apply_per_task(self.spec, params, features, task_index, fast)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.run(
            tensordict.get(self.in_keys[0]),
            tensordict.get(self.in_keys[1]),
            tensordict.get(self.in_keys[2], None),
        )
        tensordict.set(self.out_keys[0], out)
        return tensordict
