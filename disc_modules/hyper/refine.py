"""One learned refinement step: tokenize -> forward sim -> backward sim -> meta-update."""

from __future__ import annotations

import math
from collections import OrderedDict

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.backward_sim import BackwardSimulator
from disc_modules.hyper.forward_sim import ForwardSimulator
from disc_modules.hyper.layers import RowEncoder
from disc_modules.hyper.meta_update import MetaUpdate
from disc_modules.keys import PARAM_TOKENS_KEY, PARAMS_KEY, STEP_SIZE_KEY
from disc_modules.target import TargetSpec

__all__ = ["ParamTokenizer", "RefinementStep", "StepSize", "cosine_step_sizes"]


def cosine_step_sizes(
    num_steps: int, max_size: float = 1e-2, min_size: float = 1e-4
) -> list[float]:
    """Cosine schedule of refinement step sizes from ``max_size`` to ``min_size``.

    Args:
        num_steps: T; a single step uses ``max_size``.
    """
    if num_steps <= 1:
        return [max_size] * num_steps
    return [
        min_size + 0.5 * (max_size - min_size) * (1 + math.cos(math.pi * t / (num_steps - 1)))
        for t in range(num_steps)
    ]


class ParamTokenizer(TensorDictModuleBase):
    """Current parameters -> row tokens of each layer (``omega_i``).

    Args:
        spec: the target layout.
        d_model: token width.
        rows_per_token: rows per token ``g`` (1: one token per row, the paper's).

    Keyword Args:
        params_key: input parameter TensorDict.
        param_tokens_key: output ``{i: (B, ceil(out_i / g), d)}``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.hyper import ParamTokenizer
        >>> from disc_modules.keys import PARAM_TOKENS_KEY, PARAMS_KEY
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> td = TensorDict({PARAMS_KEY: spec.init_params(batch_size=2)}, batch_size=[2])
        >>> tokens = ParamTokenizer(spec, d_model=16)(td)[PARAM_TOKENS_KEY]
        >>> tokens["0"].shape, tokens["1"].shape  # a token per row of each layer
        (torch.Size([2, 8, 16]), torch.Size([2, 2, 16]))
        >>> grouped = ParamTokenizer(spec, d_model=16, rows_per_token=4)(td)[PARAM_TOKENS_KEY]
        >>> grouped["0"].shape, grouped["1"].shape  # ceil(8 / 4) and ceil(2 / 4) tokens
        (torch.Size([2, 2, 16]), torch.Size([2, 1, 16]))
    """

    def __init__(
        self,
        spec: TargetSpec,
        d_model: int,
        rows_per_token: int = 1,
        *,
        params_key: NestedKey = PARAMS_KEY,
        param_tokens_key: NestedKey = PARAM_TOKENS_KEY,
    ):
        super().__init__()
        self.spec = spec
        self.in_keys = [params_key]
        self.out_keys = [param_tokens_key]
        self.encoders = nn.ModuleList(
            [RowEncoder(lay, d_model, rows_per_token) for lay in spec.layers]
        )
        self.layer_embed = nn.Parameter(torch.randn(len(spec.layers), d_model) * 0.02)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        params = tensordict.get(self.in_keys[0])
        rows = self.spec.to_rows(params)
        tokens = {
            str(i): enc(r) + self.layer_embed[i]
            for i, (enc, r) in enumerate(zip(self.encoders, rows))
        }
        tensordict.set(self.out_keys[0], TensorDict(tokens, batch_size=params.batch_size))
        return tensordict


class StepSize(TensorDictModuleBase):
    """Writes the schedule value ``eta_t`` of one refinement step, ``(B,)``.

    Keeping ``eta_t`` in the tensordict (rather than as an argument of the
    meta-update) lets several steps share one meta-update module and lets a
    replacement meta-update read it like any other key.

    Args:
        value: ``eta_t``.

    Keyword Args:
        step_size_key: output key.
        reference_key: an input with batch ``[B]`` whose size and device the
            output copies (the current parameters).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.hyper import StepSize
        >>> from disc_modules.keys import PARAMS_KEY, STEP_SIZE_KEY
        >>> from disc_modules.target import TargetSpec
        >>> spec = TargetSpec.from_module(nn.Linear(3, 2))
        >>> td = TensorDict({PARAMS_KEY: spec.init_params(batch_size=3)}, batch_size=[3])
        >>> eta = StepSize(1e-3)
        >>> eta.value, eta.in_keys, eta.out_keys
        (0.001, [('disc', 'params')], [('disc', 'step_size')])
        >>> eta(td)[STEP_SIZE_KEY]  # one value per task
        tensor([0.0010, 0.0010, 0.0010])
    """

    def __init__(
        self,
        value: float,
        *,
        step_size_key: NestedKey = STEP_SIZE_KEY,
        reference_key: NestedKey = PARAMS_KEY,
    ):
        super().__init__()
        self.value = float(value)
        self.in_keys = [reference_key]
        self.out_keys = [step_size_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        ref = tensordict.get(self.in_keys[0])
        tensordict.set(
            self.out_keys[0], torch.full(ref.batch_size[:1], self.value, device=ref.device)
        )
        return tensordict

    def extra_repr(self) -> str:
        return f"value={self.value:g}"


class RefinementStep(TensorDictSequential):
    """``theta^(t+1) = theta^(t) + f(theta^(t), e_l)`` as a plain ``TensorDictSequential``.

    ``StepSize(eta_t) -> ParamTokenizer -> ForwardSimulator -> BackwardSimulator
    -> MetaUpdate``. Any block can be swapped for a module with the same keys,
    or shared between steps (pass the same instances to several steps); the
    step's own schedule value travels as ``("disc", "step_size")``.

    Args:
        tokenizer: :class:`ParamTokenizer` (params -> row tokens).
        forward_sim: :class:`ForwardSimulator` (row tokens -> pseudo-activations).
        backward_sim: :class:`BackwardSimulator` (-> pseudo-gradients).
        meta_update: :class:`MetaUpdate` (-> updated params).
        step_size: schedule value ``eta_t`` of this step.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.hyper import RefinementStep
        >>> from disc_modules.keys import PARAMS_KEY, STEP_SIZE_KEY, TASK_EMBED_KEY, TASK_MASK_KEY
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> step = RefinementStep.build(spec, d_model=16, num_heads=2, step_size=1e-2)
        >>> list(step.module.keys())
        ['step_size', 'tokenizer', 'forward_sim', 'backward_sim', 'meta_update']
        >>> td = TensorDict(
        ...     {
        ...         PARAMS_KEY: spec.init_params(batch_size=2),  # theta^(t) of 2 tasks
        ...         TASK_EMBED_KEY: torch.randn(2, 5, 16),
        ...         TASK_MASK_KEY: torch.ones(2, 5, dtype=torch.bool),
        ...     },
        ...     batch_size=[2],
        ... )
        >>> out = step(td)  # theta^(t+1), written over theta^(t)
        >>> out[PARAMS_KEY]["0", "weight"].shape, out[STEP_SIZE_KEY]
        (torch.Size([2, 8, 3]), tensor([0.0100, 0.0100]))
        >>> later = RefinementStep(  # a later step sharing the blocks, at a smaller step size
        ...     step.tokenizer, step.forward_sim, step.backward_sim, step.meta_update, 1e-3
        ... )
        >>> later.meta_update is step.meta_update, later.step_size
        (True, 0.001)
    """

    def __init__(
        self,
        tokenizer: TensorDictModuleBase,
        forward_sim: TensorDictModuleBase,
        backward_sim: TensorDictModuleBase,
        meta_update: TensorDictModuleBase,
        step_size: float = 1e-2,
    ):
        params_key = tokenizer.in_keys[0]
        step_key = STEP_SIZE_KEY
        if isinstance(meta_update, MetaUpdate):
            step_key = meta_update.in_keys[2]
        super().__init__(
            OrderedDict(
                step_size=StepSize(step_size, step_size_key=step_key, reference_key=params_key),
                tokenizer=tokenizer,
                forward_sim=forward_sim,
                backward_sim=backward_sim,
                meta_update=meta_update,
            ),
            inplace=True,
        )

    @property
    def step_size(self) -> float:
        return self.module["step_size"].value

    @property
    def tokenizer(self) -> TensorDictModuleBase:
        return self.module["tokenizer"]

    @property
    def forward_sim(self) -> TensorDictModuleBase:
        return self.module["forward_sim"]

    @property
    def backward_sim(self) -> TensorDictModuleBase:
        return self.module["backward_sim"]

    @property
    def meta_update(self) -> TensorDictModuleBase:
        return self.module["meta_update"]

    @classmethod
    def build(
        cls,
        spec: TargetSpec,
        d_model: int,
        num_heads: int,
        ffn_mult: int = 2,
        dropout: float = 0.0,
        step_size: float = 1e-2,
        gate: str = "sigmoid",
        rows_per_token: int = 1,
    ) -> RefinementStep:
        """A step with freshly initialised blocks and default keys."""
        return cls(
            ParamTokenizer(spec, d_model, rows_per_token),
            ForwardSimulator(spec, d_model, num_heads, ffn_mult, dropout),
            BackwardSimulator(spec, d_model, num_heads, ffn_mult, dropout),
            MetaUpdate(spec, d_model, gate=gate, rows_per_token=rows_per_token),
            step_size=step_size,
        )
