import math

import pytest
import torch
from safetensors.torch import load_model, save_model
from tensordict import TensorDict
from torch import nn

from disc_modules import HyperPolicy, TargetSpec
from disc_modules.hyper.win import _decoder_layer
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


def test_bf16_autocast_keeps_parameter_arithmetic_in_fp32():
    """Under bf16 autocast, tasks must still get different theta^0 at init (1 + delta
    would round to 1 in bf16) and the generated target must match the fp32 one."""
    hyper = build(1).eval()
    td = task_batch(2, 6, 16)
    with torch.no_grad():
        ref = hyper(td.clone()).get(PARAMS_KEY)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            amp = hyper(td.clone()).get(PARAMS_KEY)
    obs, index = torch.randn(8, 6), torch.arange(8) % 2
    for key, value in amp.items(True, True):
        assert value.dtype == torch.float32, key
        assert (value[0] - value[1]).abs().max() > 0, f"{key}: both tasks got the same weights"
        spread = (ref.get(key)[0] - ref.get(key)[1]).abs().max()
        # bf16 only in the hypernetwork's activations: error well below the per-task spread
        assert (value - ref.get(key)).abs().max() < 0.5 * spread, key
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = hyper.spec.apply(amp, obs, index)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, hyper.spec.apply(ref, obs, index), atol=2e-2, rtol=2e-2)


def test_long_row_chunks_are_decoded_independently():
    """A row split into chunks must not come out as near-copies of one chunk."""
    from disc_modules.hyper import RowDecoder

    spec = TargetSpec.from_module(nn.Sequential(nn.Linear(1280, 16), nn.ReLU(), nn.Linear(16, 2)))
    lay = spec.layers[0]
    assert lay.num_chunks == 3
    dec = RowDecoder(lay, 32)
    tokens = torch.randn(4, lay.out_features, 32)
    rows = dec(tokens)  # (4, 16, 3, 427)
    cos = nn.functional.cosine_similarity(rows[:, :, 0], rows[:, :, 1], dim=-1)
    # independent random projections: |cos| ~ 1/sqrt(427) ~ 0.05; a shared one gives ~1
    assert cos.abs().mean() < 0.3, cos.abs().mean()
    rows[:, :, 2].sum().backward()  # only the last chunk's output weights get a gradient
    grad = dec.proj.weight.grad.view(3, lay.chunk_size, 32)
    assert grad[2].abs().sum() > 0
    assert grad[0].abs().sum() == 0 and grad[1].abs().sum() == 0


def test_grouped_rows_give_fewer_tokens_and_every_row_its_own_slot():
    """rows_per_token = g: ceil(out / g) tokens per layer; each row of a token decodes apart."""
    from disc_modules.hyper import ParamTokenizer, RowDecoder
    from disc_modules.keys import PARAM_TOKENS_KEY

    spec = TargetSpec.from_module(nn.Sequential(nn.Linear(6, 10), nn.ReLU(), nn.Linear(10, 2)))
    tok = ParamTokenizer(spec, 32, rows_per_token=4)
    params = spec.init_params(3)
    tokens = tok(TensorDict({PARAMS_KEY: params}, [3])).get(PARAM_TOKENS_KEY)
    assert tokens["0"].shape == (3, 3, 32)  # 10 rows -> 3 tokens (the last holds 2 rows)
    assert tokens["1"].shape == (3, 1, 32)
    # every row reaches its token: changing row 9 (the last, short group) moves token 2 only
    moved = params.clone()
    moved["0", "weight"][:, 9] += 1.0
    again = tok(TensorDict({PARAMS_KEY: moved}, [3])).get(PARAM_TOKENS_KEY)["0"]
    change = (again - tokens["0"]).abs().amax((0, 2))
    assert change[2] > 1e-3 and change[:2].abs().max() == 0

    lay = spec.layers[0]
    dec = RowDecoder(lay, 32, rows_per_token=4)
    rows = dec(torch.randn(5, 3, 32))
    assert rows.shape == (5, 10, 1, lay.chunk_size)
    # the rows of one token come from separate slot projections, not near-copies
    cos = nn.functional.cosine_similarity(rows[:, 0], rows[:, 1], dim=-1)
    assert cos.abs().mean() < 0.6, cos.abs().mean()
    rows[:, 1].sum().backward()  # row 1 is slot 1 of token 0: only slot 1's weights learn
    grad = dec.ungroup.weight.grad.view(4, 32, 32)
    assert grad[1].abs().sum() > 0
    assert grad[0].abs().sum() == 0 and grad[2].abs().sum() == 0 and grad[3].abs().sum() == 0
    # the decoder's order is the encoder's: row 9 (slot 1 of the short last group) comes
    # from token 2 only
    tokens = torch.randn(1, 3, 32, requires_grad=True)
    dec(tokens)[0, 9].sum().backward()
    seen = tokens.grad.abs().sum(-1)[0]
    assert seen[2] > 0 and seen[:2].abs().sum() == 0
    # one token per row (the paper's, and every file before rows_per_token) has no slot weights
    plain = [n for n, _ in build().named_parameters()]
    assert not [n for n in plain if "group" in n]


def test_grouped_hyper_policy_trains_and_rejects_a_bad_group_size():
    hyper = build(rows_per_token=3)
    params = hyper(task_batch(2, 16))[PARAMS_KEY]
    assert params["0", "weight"].shape == (2, 8, 6)
    loss = sum(v.pow(2).sum() for v in params.values(True, True))
    loss.backward()
    grads = [p.grad for p in hyper.parameters()]
    assert all(g is not None for g in grads)
    for bad in (0, -1):
        with pytest.raises(ValueError, match="rows_per_token"):
            build(rows_per_token=bad)
    with pytest.raises(TypeError, match="rows_per_token"):
        build(rows_per_token=2.0)


def test_row_tokens_see_the_row_scale():
    from disc_modules.hyper import ParamTokenizer
    from disc_modules.keys import PARAM_TOKENS_KEY

    spec = small_spec()
    tok = ParamTokenizer(spec, 32)
    params = spec.init_params(1)
    doubled = params.apply(lambda t: 2 * t)
    a = tok(TensorDict({PARAMS_KEY: params}, [])).get(PARAM_TOKENS_KEY)
    b = tok(TensorDict({PARAMS_KEY: doubled}, [])).get(PARAM_TOKENS_KEY)
    for key in a.keys():
        assert (a[key] - b[key]).abs().max() > 1e-3, f"layer {key}: tokens blind to scale"


def test_hyper_policy_is_a_sequential_declaring_every_written_key():
    from tensordict.nn import TensorDictSequential

    from disc_modules.keys import (
        ACTIVATIONS_KEY,
        PARAM_TOKENS_KEY,
        PSEUDO_GRADS_KEY,
        STEP_SIZE_KEY,
        TASK_EMBED_KEY,
    )

    hyper = build(2)
    assert isinstance(hyper, TensorDictSequential)
    assert all(isinstance(s, TensorDictSequential) for s in hyper.steps)
    out = hyper(task_batch(2, 6, 16))
    written = {k for k in out.keys(True) if k not in (TASK_TOKENS_KEY, TASK_MASK_KEY)}
    written = {k for k in written if isinstance(k, tuple) and len(k) == 2}
    assert written <= set(hyper.out_keys)
    for key in (
        TASK_EMBED_KEY,
        PARAMS_KEY,
        PARAM_TOKENS_KEY,
        ACTIVATIONS_KEY,
        PSEUDO_GRADS_KEY,
        STEP_SIZE_KEY,
    ):
        assert key in hyper.out_keys, key


def test_custom_meta_update_written_here_drops_into_a_step_and_trains():
    from tensordict.nn import TensorDictModuleBase

    from disc_modules.hyper import (
        BackwardSimulator,
        ForwardSimulator,
        ParamTokenizer,
        RefinementStep,
    )
    from disc_modules.keys import PSEUDO_GRADS_KEY, STEP_SIZE_KEY

    spec = small_spec()

    class LinearMetaUpdate(TensorDictModuleBase):
        """Reads the documented keys; one linear map per layer from grad tokens to rows."""

        in_keys = [PSEUDO_GRADS_KEY, PARAMS_KEY, STEP_SIZE_KEY]
        out_keys = [PARAMS_KEY]

        def __init__(self):
            super().__init__()
            self.maps = nn.ModuleList([nn.Linear(32, lay.row_len) for lay in spec.layers])

        def forward(self, td):
            grads, params, eta = td.get(PSEUDO_GRADS_KEY), td.get(PARAMS_KEY), td.get(STEP_SIZE_KEY)
            rows = [
                (eta.view(-1, 1, 1) * m(grads.get(str(i)))).unsqueeze(-2)
                for i, m in enumerate(self.maps)
            ]
            td.set(PARAMS_KEY, params + spec.from_rows(rows))
            return td

    upd = LinearMetaUpdate()
    step = RefinementStep(
        ParamTokenizer(spec, 32),
        ForwardSimulator(spec, 32, 4),
        BackwardSimulator(spec, 32, 4),
        upd,
        0.5,
    )
    reference = build(1)
    hyper = HyperPolicy(spec, 16, reference.task_projection, reference.win, [step])
    td, obs, target = task_batch(2, 6, 16), torch.randn(8, 6), torch.randn(8, 2)
    opt = torch.optim.Adam(hyper.parameters(), 1e-2)
    losses = []
    for _ in range(30):
        params = hyper(td.clone()).get(PARAMS_KEY)
        loss = (hyper.spec.apply(params, obs, torch.arange(8) % 2) - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        if not losses:
            dead = [n for n, p in upd.named_parameters() if p.grad is None or not p.grad.any()]
            assert not dead, dead
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]


@pytest.mark.parametrize("gate", ["sigmoid", "exp"])
def test_step_gate_scales_the_update(gate):
    hyper = build(1, step_gate=gate)
    upd = hyper.steps[0].meta_update
    expected = torch.sigmoid(torch.zeros(1)) if gate == "sigmoid" else torch.ones(1)
    torch.testing.assert_close(upd.layer_gates()[:1], expected)
    with torch.no_grad():
        upd.step_logit.fill_(3.0)
    gates = upd.layer_gates()
    if gate == "sigmoid":  # capped at eta_t
        assert (gates < 1.0).all() and (gates > 0.9).all()
    else:  # uncapped
        torch.testing.assert_close(gates, torch.full_like(gates, math.exp(3.0)))


def test_win_self_attention_runs_the_decoder_layers_own_function():
    """The WIN's scaled-dot-product decoder equals nn.TransformerDecoder on the same weights,
    in training (autograd) and on the inference fast path, with padded task tokens."""
    from disc_modules.hyper.win import WeightInitNetwork

    torch.manual_seed(0)
    win = WeightInitNetwork(small_spec(), d_model=32, num_heads=4, num_layers=2)
    x = torch.randn(3, 18, 32, requires_grad=True)  # (B, N_rows, d)
    memory = torch.randn(3, 5, 32)  # (B, L, d)
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0], [1, 0, 0, 0, 0]], dtype=torch.bool)

    def ours(inp):
        for layer in win.decoder.layers:
            inp = _decoder_layer(layer, inp, memory, mask)
        return inp

    def reference(inp):
        return win.decoder(inp, memory, memory_key_padding_mask=~mask)

    win.train()
    out, ref = ours(x), reference(x)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    grads = torch.autograd.grad(out.square().sum(), [x, *win.decoder.parameters()])
    grads_ref = torch.autograd.grad(ref.square().sum(), [x, *win.decoder.parameters()])
    for g, g_ref in zip(grads, grads_ref):
        torch.testing.assert_close(g, g_ref, atol=1e-4, rtol=1e-4)
    win.eval()
    with torch.inference_mode():  # nn.MultiheadAttention's native kernel on this path
        torch.testing.assert_close(ours(x.detach()), reference(x.detach()), atol=1e-5, rtol=1e-5)
