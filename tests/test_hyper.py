import pytest
import torch
from safetensors.torch import load_model, save_model
from tensordict import TensorDict
from torch import nn

from disc_modules import HyperPolicy, TargetSpec
from disc_modules.keys import PARAMS_KEY, TASK_MASK_KEY, TASK_TOKENS_KEY
from tests.conftest import task_batch


def small_spec():
    return TargetSpec.from_module(
        nn.Sequential(nn.Linear(6, 8), nn.ReLU(), nn.Linear(8, 8), nn.ReLU(), nn.Linear(8, 2))
    )


def build(num_steps=1, **kw):
    return HyperPolicy.build(
        small_spec(), task_dim=16, d_model=32, num_heads=4, num_steps=num_steps, win_layers=2, **kw
    )


def test_issue_example_runs_as_written():
    target = nn.Sequential(
        nn.Linear(39, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 4)
    )
    spec = TargetSpec.from_module(target)
    hyper = HyperPolicy.build(spec, task_dim=384, d_model=64, num_heads=4, num_steps=2)
    td = TensorDict(
        {
            ("disc", "task_tokens"): torch.randn(3, 12, 384),
            ("disc", "task_mask"): torch.ones(3, 12, dtype=torch.bool),
        },
        batch_size=[3],
    )
    params = hyper(td)["disc", "params"]
    assert params["0", "weight"].shape == (3, 64, 39)
    assert set(params.keys(True, True)) == set(TensorDict.from_module(target).keys(True, True))
    obs, task_index = torch.randn(10, 39), torch.tensor([0, 0, 1, 2, 2, 2, 1, 0, 1, 2])
    actions = spec.apply(params, obs, task_index)
    assert actions.shape == (10, 4)


@pytest.mark.parametrize("num_steps", [0, 1, 3])
@pytest.mark.parametrize("share_steps", [False, True])
def test_every_parameter_gets_gradient_from_bc_loss(num_steps, share_steps):
    hyper = build(num_steps, share_steps=share_steps)
    td = task_batch(3, 6, 16, valid=[6, 4, 2])
    params = hyper(td).get(PARAMS_KEY)
    obs, index = torch.randn(12, 6), torch.arange(12) % 3
    loss = (hyper.spec.apply(params, obs, index) - torch.randn(12, 2)).pow(2).mean()
    loss.backward()
    dead = [n for n, p in hyper.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not dead, f"parameters without gradient: {dead}"


def test_steps_change_parameters_and_are_shared_when_asked():
    shared = build(3, share_steps=True)
    assert len({id(s.forward_sim) for s in shared.steps}) == 1
    assert len({s.step_size for s in shared.steps}) == 3
    separate = build(3)
    assert len({id(s.forward_sim) for s in separate.steps}) == 3
    td = task_batch(2, 6, 16)
    p0 = separate.win(separate.task_projection(td.clone())).get(PARAMS_KEY)
    pT = separate(td.clone()).get(PARAMS_KEY)
    assert not torch.allclose(p0["0", "weight"], pT["0", "weight"])


def test_different_instructions_give_different_parameters():
    hyper = build(1)
    params = hyper(task_batch(2, 6, 16)).get(PARAMS_KEY)
    for key, value in params.items(True, True):
        assert not torch.allclose(value[0], value[1]), key


def test_padding_does_not_change_output():
    hyper = build(2).eval()
    td = task_batch(2, 5, 16, valid=[5, 3])
    padded = TensorDict(
        {
            TASK_TOKENS_KEY: torch.cat([td[TASK_TOKENS_KEY], torch.randn(2, 4, 16) * 10], 1),
            TASK_MASK_KEY: torch.cat([td[TASK_MASK_KEY], torch.zeros(2, 4, dtype=torch.bool)], 1),
        },
        batch_size=[2],
    )
    scrambled = td.clone()
    scrambled[TASK_TOKENS_KEY][1, 3:] = torch.randn(2, 16) * 10  # only padded positions change
    a = hyper(td).get(PARAMS_KEY)
    b = hyper(padded).get(PARAMS_KEY)
    c = hyper(scrambled).get(PARAMS_KEY)
    for key in a.keys(True, True):
        torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(a[key], c[key], atol=1e-5, rtol=1e-5)


def test_safetensors_round_trip_after_training(tmp_path):
    hyper = build(1)
    opt = torch.optim.Adam(hyper.parameters(), 1e-2)
    td = task_batch(2, 6, 16)
    for _ in range(3):
        params = hyper(td.clone()).get(PARAMS_KEY)
        loss = hyper.spec.apply(params, torch.randn(4, 6), torch.tensor([0, 1, 0, 1])).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    path = tmp_path / "hyper.safetensors"
    save_model(hyper, str(path))
    fresh = build(1)
    load_model(fresh, str(path))
    hyper.eval()
    fresh.eval()
    a, b = hyper(td.clone()).get(PARAMS_KEY), fresh(td.clone()).get(PARAMS_KEY)
    assert (a == b).all()


def test_bad_task_inputs_raise_clear_errors():
    hyper = build(1)
    with pytest.raises(ValueError, match="task_dim=16"):
        hyper(task_batch(2, 6, 20))
    bad = TensorDict({TASK_TOKENS_KEY: torch.randn(2, 6, 16), TASK_MASK_KEY: torch.ones(2, 6)}, [2])
    with pytest.raises(TypeError, match="must be bool"):
        hyper(bad)
    allpad = task_batch(2, 6, 16, valid=[6, 0])
    with pytest.raises(ValueError, match="all-padding"):
        hyper(allpad)
    with pytest.raises(ValueError, match="not divisible"):
        HyperPolicy.build(small_spec(), task_dim=16, d_model=30, num_heads=4)


def test_mask_shape_mismatch():
    hyper = build(0)
    td = TensorDict({TASK_TOKENS_KEY: torch.randn(2, 6, 16)}, [2])
    td.set(TASK_MASK_KEY, torch.ones(2, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="does not match"):
        hyper(td)
