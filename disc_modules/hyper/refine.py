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
