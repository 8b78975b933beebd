"""HyperPolicy: task tokens -> WIN -> T refinement steps -> target parameters."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.layers import check_task_inputs
from disc_modules.hyper.refine import RefinementStep, cosine_step_sizes
from disc_modules.hyper.win import WeightInitNetwork
from disc_modules.keys import PARAMS_KEY, TASK_EMBED_KEY, TASK_MASK_KEY, TASK_TOKENS_KEY
from disc_modules.target import TargetSpec

__all__ = ["HyperConfig", "HyperPolicy", "TaskProjection"]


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
        dropout: dropout inside the attention blocks.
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
    dropout: float = 0.0


class TaskProjection(TensorDictModule):
    """Projects frozen text features to the hypernetwork width (token-wise MLP).

    ``(B, L, task_dim) -> (B, L, d)``; as the authors' 512 -> 256 -> 128 projection.
    """

    def __init__(
        self,
        task_dim: int,
        d_model: int,
        *,
        task_tokens_key: NestedKey = TASK_TOKENS_KEY,
        task_embed_key: NestedKey = TASK_EMBED_KEY,
    ):
        net = nn.Sequential(
            nn.Linear(task_dim, 2 * d_model),
            nn.GELU(),
            nn.Linear(2 * d_model, d_model),
            nn.LayerNorm(d_model),
        )
        super().__init__(net, in_keys=[task_tokens_key], out_keys=[task_embed_key])


class HyperPolicy(TensorDictModuleBase):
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

    Args:
        spec: the target layout.
        task_dim: text feature width (checked on every call).
        task_projection: module writing ``task_embed`` from ``task_tokens``.
        win: initialisation network writing ``params``.
        steps: refinement steps (may repeat the same module to share weights).

    Keyword Args:
        task_tokens_key, task_mask_key: inputs. params_key: output.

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
        params_key: NestedKey = PARAMS_KEY,
    ):
        super().__init__()
        self.spec = spec
        self.task_dim = task_dim
        self.task_projection = task_projection
        self.win = win
        self.steps = nn.ModuleList(steps)
        self.in_keys = [task_tokens_key, task_mask_key]
        self.out_keys = [params_key]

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
        if c.d_model % c.num_heads:
            raise ValueError(f"d_model={c.d_model} is not divisible by num_heads={c.num_heads}.")
        sizes = cosine_step_sizes(c.num_steps, c.step_size_max, c.step_size_min)
        win = WeightInitNetwork(
            spec, c.d_model, c.num_heads, c.win_layers, c.ffn_mult, c.win_self_attention, c.dropout
        )
        if c.share_steps and c.num_steps:
            shared = RefinementStep.build(spec, c.d_model, c.num_heads, c.ffn_mult, c.dropout)
            steps = [
                RefinementStep(
                    shared.tokenizer, shared.forward_sim, shared.backward_sim, shared.meta_update, s
                )
                for s in sizes
            ]
        else:
            steps = [
                RefinementStep.build(spec, c.d_model, c.num_heads, c.ffn_mult, c.dropout, s)
                for s in sizes
            ]
        policy = cls(spec, c.task_dim, TaskProjection(c.task_dim, c.d_model), win, steps)
        policy.config = c
        return policy

    @property
    def num_steps(self) -> int:
        return len(self.steps)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        check_task_inputs(
            tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1]), self.task_dim
        )
        tensordict = self.task_projection(tensordict)
        tensordict = self.win(tensordict)
        for step in self.steps:
            tensordict = step(tensordict)
        return tensordict
