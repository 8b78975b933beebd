import pytest
import torch
from tensordict import TensorDict
from torch import nn

from disc_modules import TargetSpec, UnsupportedTargetError


def mlp():
    return nn.Sequential(nn.Linear(5, 7), nn.ReLU(), nn.Linear(7, 3))


class Residual(nn.Module):
    """Not a Sequential: exercises the vmap(functional_call) path."""

    def __init__(self):
        super().__init__()
        self.inp = nn.Linear(5, 6)
        self.mid = nn.Linear(6, 6, bias=False)
        self.out = nn.Linear(6, 3)

    def forward(self, x):
        h = torch.tanh(self.inp(x))
        return self.out(h + torch.relu(self.mid(h)))


def test_layout_and_chunking():
    spec = TargetSpec.from_module(
        nn.Sequential(nn.Linear(1280, 4), nn.ReLU(), nn.Linear(4, 2, bias=False))
    )
    first, last = spec.layers
    assert (first.row_len, first.num_chunks, first.chunk_size) == (1281, 3, 427)
    assert first.num_tokens == 12 and last.num_tokens == 2 and last.row_len == 4
    assert spec.num_params == 1280 * 4 + 4 + 8


def test_rows_round_trip():
    spec = TargetSpec.from_module(
        nn.Sequential(nn.Linear(700, 4), nn.ReLU(), nn.Linear(4, 2)), max_row_chunk=300
    )
    params = spec.init_params(2)
    params = params.apply(lambda t: torch.randn_like(t))
    back = spec.from_rows(spec.to_rows(params))
    assert (back == params).all()


@pytest.mark.parametrize("make", [mlp, Residual])
def test_apply_matches_module_with_loaded_params(make):
    spec = TargetSpec.from_module(make())
    params = spec.init_params(3).apply(lambda t: torch.randn_like(t) * 0.5)
    obs = torch.randn(10, 5)
    task_index = torch.tensor([0, 0, 1, 2, 2, 2, 1, 0, 1, 2])
    out = spec.apply(params, obs, task_index)
    ref_module = make()
    for n in range(10):
        params[task_index[n]].to_module(ref_module)
        torch.testing.assert_close(out[n], ref_module(obs[n : n + 1])[0])


def test_apply_fast_path_is_taken_for_mlp_only():
    assert TargetSpec.from_module(mlp()).mlp_plan is not None
    assert TargetSpec.from_module(Residual()).mlp_plan is None


def test_fast_path_equals_functional_call_forward_and_backward():
    spec = TargetSpec.from_module(mlp())
    base = spec.init_params(3).apply(lambda t: torch.randn_like(t) * 0.5)
    obs = torch.randn(3, 7, 5)
    outs, grads = [], []
    for fast in (True, False):
        params = base.apply(lambda t: t.clone().requires_grad_())
        out = spec.apply_grouped(params, obs, fast=fast)
        out.pow(2).sum().backward()
        outs.append(out.detach())
        grads.append(params.apply(lambda t: t.grad))
    torch.testing.assert_close(outs[0], outs[1])
    for key, grad in grads[0].items(True, True):
        torch.testing.assert_close(grad, grads[1].get(key))


def test_bare_linear_target():
    target = nn.Linear(5, 3)
    spec = TargetSpec.from_module(target)
    assert spec.layers[0].key == ()
    params = spec.init_params(2).apply(lambda t: torch.randn_like(t))
    obs = torch.randn(4, 5)
    out = spec.apply(params, obs, torch.tensor([0, 1, 1, 0]))
    torch.testing.assert_close(
        out[1], nn.functional.linear(obs[1], params[1]["weight"], params[1]["bias"])
    )
    assert set(spec.from_rows(spec.to_rows(params)).keys()) == {"weight", "bias"}


@pytest.mark.parametrize("fast", [True, False])
def test_dropout_target_follows_train_and_eval(fast):
    from disc_modules.target import TargetApply

    net = nn.Sequential(nn.Linear(5, 64), nn.ReLU(), nn.Dropout(0.5), nn.Linear(64, 2))
    runner = TargetApply(TargetSpec.from_module(net), fast_inference=fast)
    params = runner.spec.init_params(2)
    obs, index = torch.randn(6, 5), torch.tensor([0, 0, 0, 1, 1, 1])
    holder = nn.Module()
    holder.target = runner  # a parent module's train()/eval() must reach the target
    holder.eval()
    with torch.no_grad():
        torch.testing.assert_close(runner.run(params, obs, index), runner.run(params, obs, index))
    holder.train()
    with torch.no_grad():
        a, b = runner.run(params, obs, index), runner.run(params, obs, index)
    assert not torch.allclose(a, b), "dropout inactive in train mode"


def test_target_runs_in_fp32_under_bf16_autocast():
    spec = TargetSpec.from_module(mlp())
    params = spec.init_params(2).apply(lambda t: torch.randn_like(t) * 0.5)
    obs, index = torch.randn(6, 5), torch.tensor([0, 1, 0, 1, 0, 1])
    ref = spec.apply(params, obs, index)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = spec.apply(params, obs.bfloat16(), index)
    assert out.dtype == torch.float32
    # the only bf16 rounding left is the input's (relative 2^-8)
    torch.testing.assert_close(out, spec.apply(params, obs.bfloat16().float(), index))
    assert (out - ref).abs().max() < 0.05 * ref.abs().max()


def test_apply_without_task_index():
    spec = TargetSpec.from_module(mlp())
    params = spec.init_params(4).apply(lambda t: torch.randn_like(t))
    obs = torch.randn(4, 5)
    torch.testing.assert_close(spec.apply(params, obs), spec.apply(params, obs, torch.arange(4)))
    with pytest.raises(ValueError, match="task_index is required"):
        spec.apply(params, torch.randn(6, 5))


def test_apply_gradients_reach_params():
    spec = TargetSpec.from_module(mlp())
    params = spec.init_params(2).apply(lambda t: t.clone().requires_grad_())
    spec.apply(params, torch.randn(5, 5), torch.tensor([0, 1, 1, 0, 1])).sum().backward()
    assert all(t.grad is not None and t.grad.abs().sum() > 0 for t in params.values(True, True))


def test_unsupported_layer_is_named():
    net = nn.Sequential(nn.Linear(4, 4), nn.LayerNorm(4), nn.Linear(4, 2))
    with pytest.raises(UnsupportedTargetError, match=r"'1\.weight' belongs to LayerNorm"):
        TargetSpec.from_module(net)
    with pytest.raises(UnsupportedTargetError, match="no nn.Linear"):
        TargetSpec.from_module(nn.ReLU())


def test_bad_obs_and_index():
    spec = TargetSpec.from_module(mlp())
    params = spec.init_params(2)
    with pytest.raises(ValueError, match="expects 5 input features"):
        spec.apply(params, torch.randn(3, 4), torch.zeros(3, dtype=torch.long))
    with pytest.raises(IndexError, match=r"\[0, 2\)"):
        spec.apply(params, torch.randn(3, 5), torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="one batch dim"):
        spec.apply(TensorDict.from_module(mlp()), torch.randn(3, 5))
