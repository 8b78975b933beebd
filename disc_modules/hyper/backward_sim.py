"""Backward simulator: pseudo-gradients through estimated Jacobians, in reverse."""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.layers import CrossAttention
from disc_modules.keys import (
    ACTIVATIONS_KEY,
    PARAM_TOKENS_KEY,
    PSEUDO_GRADS_KEY,
    TASK_EMBED_KEY,
    TASK_MASK_KEY,
)
from disc_modules.target import TargetSpec

__all__ = ["BackwardSimulator"]


class BackwardSimulator(TensorDictModuleBase):
    """Simulates back-propagation in token space (Algorithm 1, lines 9-14).

    Starting from an output "loss signal" ``g_n = CrossAttn(tau_n, e_l)`` (what
    the instruction asks of the output neurons), for layers ``i = n..1``:

    * ``J_theta_i = CrossAttn(tau_{i-1}, omega_i)`` - per input neuron, how the
      layer's rows respond to it (the estimate of dz_i/dtheta_i);
    * ``grad_i = CrossAttn(g_i, J_theta_i)`` - one pseudo-gradient per row of
      layer ``i`` (rows = output neurons, so queries are the upstream grads);
    * ``J_h_i = CrossAttn(omega_i, tau_{i-1})`` - the dz_i/dz_{i-1} estimate, one
      token per output neuron;
    * ``g_{i-1} = CrossAttn(q=tau_{i-1}, k=J_h_i, v=g_i)`` - the chain rule
      ``J_h^T g``: each input neuron gathers the upstream gradients of the
      outputs it feeds. (Algorithm 1 writes the upstream gradient as the query
      here; that gives one token per *output* neuron, so the neuron tokens of
      the lower layer are the queries instead and the gradients the values.)

    ``J_h_1`` and ``g_0`` would only feed the input features, which have no
    parameters, so they are not built (no dead parameters). With
    ``HyperConfig.rows_per_token = g`` a token stands for ``g`` rows (neurons), so
    ``out_i`` below reads ``ceil(out_i / g)``.

    Args:
        spec: the target layout.
        d_model: token width.
        num_heads: attention heads.
        ffn_mult: feed-forward width in multiples of ``d_model``.
        dropout: attention and feed-forward dropout.

    Keyword Args:
        param_tokens_key, activations_key, task_embed_key, task_mask_key: inputs.
        pseudo_grads_key: output ``{i: (B, out_i, d)}`` for each layer ``i``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from disc_modules.hyper import BackwardSimulator, ForwardSimulator, ParamTokenizer
        >>> from disc_modules.keys import PARAMS_KEY, PSEUDO_GRADS_KEY
        >>> from disc_modules.keys import TASK_EMBED_KEY, TASK_MASK_KEY
        >>> from disc_modules.target import TargetSpec
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> spec = TargetSpec.from_module(target)
        >>> td = TensorDict(
        ...     {
        ...         PARAMS_KEY: spec.init_params(batch_size=2),
        ...         TASK_EMBED_KEY: torch.randn(2, 5, 16),
        ...         TASK_MASK_KEY: torch.ones(2, 5, dtype=torch.bool),
        ...     },
        ...     batch_size=[2],
        ... )
        >>> td = ParamTokenizer(spec, 16)(td)  # row tokens omega_i
        >>> td = ForwardSimulator(spec, 16, 2)(td)  # neuron tokens tau_i
        >>> grads = BackwardSimulator(spec, d_model=16, num_heads=2)(td)[PSEUDO_GRADS_KEY]
        >>> sorted((i, tuple(g.shape)) for i, g in grads.items())  # a pseudo-gradient per row
        [('0', (2, 8, 16)), ('1', (2, 2, 16))]
    """

    def __init__(
        self,
        spec: TargetSpec,
        d_model: int,
        num_heads: int,
        ffn_mult: int = 2,
        dropout: float = 0.0,
        *,
        param_tokens_key: NestedKey = PARAM_TOKENS_KEY,
        activations_key: NestedKey = ACTIVATIONS_KEY,
        task_embed_key: NestedKey = TASK_EMBED_KEY,
        task_mask_key: NestedKey = TASK_MASK_KEY,
        pseudo_grads_key: NestedKey = PSEUDO_GRADS_KEY,
    ):
        super().__init__()
        n = len(spec.layers)
        self.num_layers = n
        self.in_keys = [param_tokens_key, activations_key, task_embed_key, task_mask_key]
        self.out_keys = [pseudo_grads_key]

        def block(separate_value: bool = False) -> CrossAttention:
            return CrossAttention(d_model, num_heads, ffn_mult, separate_value, dropout)

        self.output_grad = block()
        self.jac_theta = nn.ModuleList([block() for _ in range(n)])
        self.row_grad = nn.ModuleList([block() for _ in range(n)])
        # Layer i >= 1 propagates to layer i-1; layer 0 has nothing below it.
        self.jac_h = nn.ModuleList([block() for _ in range(n - 1)])
        self.chain = nn.ModuleList([block(separate_value=True) for _ in range(n - 1)])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        omega = tensordict.get(self.in_keys[0])
        acts = tensordict.get(self.in_keys[1])
        embed = tensordict.get(self.in_keys[2])
        mask = tensordict.get(self.in_keys[3])
        n = self.num_layers
        grad_out = self.output_grad(acts.get(str(n)), embed, key_mask=mask)  # (B, out_n, d)
        grads = {}
        for i in reversed(range(n)):  # 0-based layer i maps z_i -> z_{i+1}
            tau_in = acts.get(str(i))  # (B, in_i, d)
            omega_i = omega.get(str(i))  # (B, out_i, d)
            j_theta = self.jac_theta[i](tau_in, omega_i)  # (B, in_i, d)
            grads[str(i)] = self.row_grad[i](grad_out, j_theta)  # (B, out_i, d)
            if i > 0:
                j_h = self.jac_h[i - 1](omega_i, tau_in)  # (B, out_i, d)
                grad_out = self.chain[i - 1](tau_in, j_h, grad_out)  # (B, in_i, d)
        tensordict.set(self.out_keys[0], TensorDict(grads, batch_size=[embed.shape[0]]))
        return tensordict
