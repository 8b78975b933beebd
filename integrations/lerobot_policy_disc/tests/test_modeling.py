"""Loss, gradients, padding, action selection and the save / load round trip."""

import pytest
import torch
from conftest import ACTION_DIM, HORIZON, make_batch, tiny_config

from lerobot_policy_disc.modeling_disc import DISCPolicy


@pytest.fixture
def policy():
    return DISCPolicy(tiny_config())


def test_forward_loss_is_finite_and_reaches_the_hypernetwork(policy):
    policy.train()
    loss, info = policy.forward(make_batch())
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert info["loss_bc"] == pytest.approx(float(loss.detach())) and 0 < info["valid_fraction"] < 1
    loss.backward()
    hyper = [p for p in policy.model.hyper.parameters() if p.requires_grad]
    assert hyper and all(p.grad is not None for p in hyper)
    assert sum(float(p.grad.abs().sum()) for p in hyper) > 0
    per_sample, _ = policy.forward(make_batch(), reduction="none")
    assert per_sample.shape == (5,)


def test_padded_steps_are_masked(policy):
    batch = make_batch()
    loss, _ = policy.forward(batch)
    changed = {**batch, "action": batch["action"].clone()}
    changed["action"][0, -2:] = float("nan")  # padded: anything, even NaN, is ignored
    masked, _ = policy.forward(changed)
    assert torch.equal(loss, masked)
    changed["action"][0, 0] += 1.0  # a real step does count
    assert not torch.equal(loss, policy.forward(changed)[0])


def test_weights_generated_once_per_distinct_instruction(policy, monkeypatch):
    calls = []
    generate = policy.model.generate
    monkeypatch.setattr(
        policy.model, "generate", lambda texts: calls.append(texts) or generate(texts)
    )
    policy.train()
    policy.forward(make_batch(6))
    assert calls == [["open the drawer", "press the button"]]
    policy.eval()
    calls.clear()
    batch = make_batch(2)
    for _ in range(3):
        policy.select_action(batch)
    assert len(calls) == 1  # eval: generated once, then cached


def test_select_action_ensembles_and_reset_clears(policy):
    policy.eval()
    batch = make_batch(2)
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (2, HORIZON, ACTION_DIM)
    first = policy.select_action(batch)
    torch.testing.assert_close(first, chunk[:, 0])  # no history: the chunk's first action
    # a new observation: the action averages the old chunk's step 1 and the new chunk's step 0
    other = make_batch(2, seed=1)
    new = policy.predict_action_chunk(other)
    second = policy.select_action(other)
    w_old, w_new = 1.0, torch.exp(torch.tensor(-policy.config.ensemble_decay)).item()
    expected = (w_old * chunk[:, 1] + w_new * new[:, 0]) / (w_old + w_new)
    torch.testing.assert_close(second, expected)
    policy.reset()
    torch.testing.assert_close(policy.select_action(other), new[:, 0])


def test_first_mode_takes_each_chunks_first_action():
    policy = DISCPolicy(tiny_config(chunk_mode="first")).eval()
    for seed in range(3):
        batch = make_batch(2, seed=seed)
        torch.testing.assert_close(
            policy.select_action(batch), policy.predict_action_chunk(batch)[:, 0]
        )


def test_missing_task_is_a_clear_error(policy):
    batch = make_batch()
    del batch["task"]
    with pytest.raises(KeyError, match="instruction"):
        policy.forward(batch)


def test_cameras_are_read():
    policy = DISCPolicy(tiny_config(cameras=("image", "top"))).eval()
    batch = make_batch(2, cameras=("image", "top"))
    chunk = policy.predict_action_chunk(batch)
    batch["observation.images.top"] = torch.rand_like(batch["observation.images.top"])
    assert not torch.allclose(chunk, policy.predict_action_chunk(batch))


def test_single_camera_feature_of_lerobot_envs():
    """``observation.image`` (LeRobot's Meta-World / PushT envs) is the camera ``image``."""
    from lerobot.configs import FeatureType, PolicyFeature

    config = tiny_config()
    config.input_features["observation.image"] = PolicyFeature(FeatureType.VISUAL, (3, 16, 16))
    policy = DISCPolicy(config).eval()
    assert config.cameras == {"observation.image": "image"}
    batch = {**make_batch(2), "observation.image": torch.rand(2, 3, 16, 16)}
    assert policy.predict_action_chunk(batch).shape == (2, HORIZON, ACTION_DIM)


def test_save_pretrained_round_trip(tmp_path, policy):
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))  # away from the initialisation
    policy.eval()
    batch = make_batch()
    before = policy.predict_action_chunk(batch)
    policy.save_pretrained(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "model.safetensors").is_file()
    loaded = DISCPolicy.from_pretrained(tmp_path / "ckpt")
    assert not loaded.training and loaded.config.horizon == HORIZON
    assert loaded.config.d_model == policy.config.d_model
    torch.testing.assert_close(loaded.predict_action_chunk(batch), before, rtol=0, atol=0)
