"""HyperPolicy: task tokens -> WIN -> T refinement steps -> target parameters."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.layers import check_task_inputs
from disc_modules.hyper.meta_update import STEP_GATES
from disc_modules.hyper.refine import RefinementStep, cosine_step_sizes
from disc_modules.hyper.win import WeightInitNetwork
from disc_modules.keys import TASK_EMBED_KEY, TASK_MASK_KEY, TASK_TOKENS_KEY
from disc_modules.target import TargetSpec

__all__ = ["HyperConfig", "HyperPolicy", "TaskInputCheck", "TaskProjection"]


@dataclass
class HyperConfig:
    """Hyper-parameters of :class:`HyperPolicy`.

    Attributes:
        task_dim: width of the text-encoder token features (384 for MiniLM,
            512 for T5-small).
        d_model: token width d of every block (paper: 128).
        num_heads: attention heads of every block (paper: 4).
        win_layers: transformer-decoder layers of the WIN (paper: 4).
        num_steps: refinement steps T (authors' released config: 1; 0 = WIN only).
        share_steps: use one set of refinement blocks for all T steps.
        ffn_mult: feed-forward width of every attention block, in multiples of d.
        win_self_attention: row queries of the WIN attend to each other.
        step_size_max: first refinement step size of the cosine schedule (authors: 1e-2).
        step_size_min: last refinement step size (authors: 1e-4).
        step_gate: how the meta-update's learned per-layer step size scales
            the update: ``"sigmoid"`` (the authors' code: at most ``eta_t``) or
            ``"exp"`` (uncapped, starts at ``eta_t``); see
            :class:`~disc_modules.hyper.meta_update.MetaUpdate`.
        win_init_scale: scale of the WIN decoders' initial output projection
            (the first generated parameters differ from the base by about this
            fraction of the default initialisation).
        dropout: dropout inside the attention blocks.
        rows_per_token: parameter rows per token ``g`` in the WIN, the
            tokenizer and the meta-update (1: one token per output neuron, the
            paper's). The simulators then attend over ``g`` times fewer tokens
            per layer (``g^2`` less attention); each token's rows get their own
            slot projections (see :class:`~disc_modules.hyper.layers.RowEncoder`).

    Examples:
        >>> from torch import nn
        >>> from disc_modules.hyper import HyperConfig, HyperPolicy
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> config = HyperConfig(d_model=16, num_heads=2, win_layers=1, num_steps=2)
        >>> hyper = HyperPolicy.from_config(spec, config)
        >>> hyper.num_steps, [step.step_size for step in hyper.steps]  # the cosine schedule
        (2, [0.01, 0.0001])
        >>> HyperPolicy.from_config(spec, HyperConfig(d_model=18, num_heads=4))
        Traceback (most recent call last):
          ...
        ValueError: d_model=18 is not divisible by num_heads=4.
    """

    task_dim: int = 384
    d_model: int = 128
    num_heads: int = 4
    win_layers: int = 4
    num_steps: int = 1
    share_steps: bool = False
    ffn_mult: int = 2
    win_self_attention: bool = True
    step_size_max: float = 1e-2
    step_size_min: float = 1e-4
    step_gate: str = "sigmoid"
    win_init_scale: float = 0.1
    dropout: float = 0.0
    rows_per_token: int = 1


class TaskProjection(TensorDictModule):
    """Projects frozen text features to the hypernetwork width (token-wise MLP).

    ``(B, L, task_dim) -> (B, L, d)``; as the authors' 512 -> 256 -> 128 projection.
    Padding positions (mask ``False``) are zeroed first, so whatever they hold (even
    NaN) cannot reach the parameters through the attention's zero weights.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules.hyper import TaskProjection
        >>> from disc_modules.keys import TASK_EMBED_KEY, TASK_MASK_KEY, TASK_TOKENS_KEY
        >>> tokens = torch.randn(1, 3, 384)  # MiniLM features of a 3-token instruction
        >>> tokens[0, 2] = float("nan")  # ... whose last token is padding
        >>> td = TensorDict(
        ...     {TASK_TOKENS_KEY: tokens, TASK_MASK_KEY: torch.tensor([[True, True, False]])},
        ...     batch_size=[1],
        ... )
        >>> embed = TaskProjection(task_dim=384, d_model=16)(td)[TASK_EMBED_KEY]
        >>> embed.shape, bool(embed.isfinite().all())
        (torch.Size([1, 3, 16]), True)
    """

    def __init__(
        self,
        task_dim: int,
        d_model: int,
        *,
        task_tokens_key: NestedKey = TASK_TOKENS_KEY,
        task_mask_key: NestedKey = TASK_MASK_KEY,
        task_embed_key: NestedKey = TASK_EMBED_KEY,
    ):
        net = nn.Sequential(
            nn.Linear(task_dim, 2 * d_model),
            nn.GELU(),
            nn.Linear(2 * d_model, d_model),
            nn.LayerNorm(d_model),
        )
        super().__init__(net, in_keys=[task_tokens_key, task_mask_key], out_keys=[task_embed_key])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tokens, mask = (tensordict.get(k) for k in self.in_keys)  # (B, L, task_dim), (B, L)
        tokens = tokens.masked_fill(~mask.unsqueeze(-1), 0.0)
        tensordict.set(self.out_keys[0], self.module(tokens))  # (B, L, d)
        return tensordict


class TaskInputCheck(TensorDictModuleBase):
    """Raises a clear error for malformed task tokens / mask; writes nothing.

    Args:
        task_dim: the text-feature width the hypernetwork was built for.

    Keyword Args:
        task_tokens_key, task_mask_key: the inputs checked.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules.hyper import TaskInputCheck
        >>> from disc_modules.keys import TASK_MASK_KEY, TASK_TOKENS_KEY
        >>> td = TensorDict(
        ...     {
        ...         TASK_TOKENS_KEY: torch.randn(2, 4, 384),
        ...         TASK_MASK_KEY: torch.ones(2, 4, dtype=torch.bool),
        ...     },
        ...     batch_size=[2],
        ... )
        >>> TaskInputCheck(task_dim=384)(td) is td  # well-formed: passed on, nothing written
        True
        >>> TaskInputCheck(task_dim=512)(td)
        Traceback (most recent call last):
          ...
        ValueError: task_tokens have width 384 but the hypernetwork was built with task_dim=512; build it with the text encoder's feature size (e.g. HyperPolicy.build(spec, task_dim=encoder.feature_dim)).
        >>> td[TASK_MASK_KEY][1] = False  # the second instruction is all padding
        >>> TaskInputCheck(task_dim=384)(td)
        Traceback (most recent call last):
          ...
        ValueError: Every instruction needs at least one unmasked token; got an all-padding row.
    """

    def __init__(
        self,
        task_dim: int,
        *,
        task_tokens_key: NestedKey = TASK_TOKENS_KEY,
        task_mask_key: NestedKey = TASK_MASK_KEY,
    ):
        super().__init__()
        self.task_dim = task_dim
        self.in_keys = [task_tokens_key, task_mask_key]
        self.out_keys = []

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        check_task_inputs(
            tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1]), self.task_dim
        )
        return tensordict


class HyperPolicy(TensorDictSequential):
    """The DISC hypernetwork: instruction tokens in, every target parameter out.

    ::

        task_tokens (B, L, task_dim) ──TaskProjection──> task_embed (B, L, d)
                                                              │
        WeightInitNetwork ───────────────────────────> params θ⁽⁰⁾ (TensorDict [B])
                                                              │
        RefinementStep × T:  θ ─ParamTokenizer─> ω_i (B, out_i, d)
                               ─ForwardSimulator─> τ_i (B, n_i, d)
                               ─BackwardSimulator─> ∇ω_i (B, out_i, d)
                               ─MetaUpdate─> θ + Δθ
                                                              │
                                                   params θ⁽ᵀ⁾ ──> TargetSpec.apply

    A plain ``tensordict.nn.TensorDictSequential`` of ``TaskInputCheck``,
    the projection, the WIN and the steps: ``out_keys`` lists every key it
    writes (the intermediates of the last step included).

    Args:
        spec: the target layout.
        task_dim: text feature width (checked on every call).
        task_projection: module writing ``task_embed`` from ``task_tokens``.
        win: initialisation network writing ``params``.
        steps: refinement steps (may repeat the same blocks to share weights).

    Keyword Args:
        task_tokens_key, task_mask_key: inputs checked before the projection.

    Examples:
        >>> target = nn.Sequential(nn.Linear(39, 64), nn.ReLU(), nn.Linear(64, 4))
        >>> hyper = HyperPolicy.build(TargetSpec.from_module(target), task_dim=384, num_steps=1)
    """

    def __init__(
        self,
        spec: TargetSpec,
        task_dim: int,
        task_projection: TensorDictModuleBase,
        win: TensorDictModuleBase,
        steps: list[TensorDictModuleBase] | nn.ModuleList,
        *,
        task_tokens_key: NestedKey = TASK_TOKENS_KEY,
        task_mask_key: NestedKey = TASK_MASK_KEY,
    ):
        modules = OrderedDict(
            inputs=TaskInputCheck(
                task_dim, task_tokens_key=task_tokens_key, task_mask_key=task_mask_key
            ),
            task_projection=task_projection,
            win=win,
        )
        for t, step in enumerate(steps):
            modules[f"step_{t}"] = step
        super().__init__(modules, inplace=True)
        self.spec = spec
        self.task_dim = task_dim
        self.num_steps = len(steps)

    @property
    def task_projection(self) -> TensorDictModuleBase:
        return self.module["task_projection"]

    @property
    def win(self) -> TensorDictModuleBase:
        return self.module["win"]

    @property
    def steps(self) -> list[TensorDictModuleBase]:
        return [self.module[f"step_{t}"] for t in range(self.num_steps)]

    @classmethod
    def build(
        cls,
        spec: TargetSpec,
        task_dim: int = 384,
        d_model: int = 128,
        num_heads: int = 4,
        num_steps: int = 1,
        **kwargs,
    ) -> HyperPolicy:
        """Build the paper's architecture; ``kwargs`` are other :class:`HyperConfig` fields."""
        return cls.from_config(
            spec,
            HyperConfig(
                task_dim=task_dim,
                d_model=d_model,
                num_heads=num_heads,
                num_steps=num_steps,
                **kwargs,
            ),
        )

    @classmethod
    def from_config(cls, spec: TargetSpec, config: HyperConfig) -> HyperPolicy:
        """Build from a :class:`HyperConfig`."""
        c = config
        if c.num_steps < 0:
            raise ValueError(f"num_steps must be >= 0, got {c.num_steps}.")
        if isinstance(c.rows_per_token, bool) or not isinstance(c.rows_per_token, int):
            raise TypeError(f"rows_per_token must be an int, got {c.rows_per_token!r}.")
        if c.rows_per_token < 1:
            raise ValueError(f"rows_per_token must be >= 1, got {c.rows_per_token}.")
        if c.d_model % c.num_heads:
            raise ValueError(f"d_model={c.d_model} is not divisible by num_heads={c.num_heads}.")
        if c.step_gate not in STEP_GATES:
            raise ValueError(f"step_gate must be one of {STEP_GATES}, got {c.step_gate!r}.")
        sizes = cosine_step_sizes(c.num_steps, c.step_size_max, c.step_size_min)
        win = WeightInitNetwork(
            spec,
            c.d_model,
            c.num_heads,
            c.win_layers,
            c.ffn_mult,
            c.win_self_attention,
            c.dropout,
            init_scale=c.win_init_scale,
            rows_per_token=c.rows_per_token,
        )
        block_args = (spec, c.d_model, c.num_heads, c.ffn_mult, c.dropout)
        if c.share_steps and c.num_steps:
            shared = RefinementStep.build(
                *block_args, gate=c.step_gate, rows_per_token=c.rows_per_token
            )
            steps = [
                RefinementStep(
                    shared.tokenizer, shared.forward_sim, shared.backward_sim, shared.meta_update, s
                )
                for s in sizes
            ]
        else:
            steps = [
                RefinementStep.build(
                    *block_args, step_size=s, gate=c.step_gate, rows_per_token=c.rows_per_token
                )
                for s in sizes
            ]
        policy = cls(spec, c.task_dim, TaskProjection(c.task_dim, c.d_model), win, steps)
        policy.config = c
        return policy
