"""The parameter-manifold command on a tiny policy, and its summary numbers."""

import json

import pytest
import torch

from disc_modules.experiments.manifold import _within_between, main, manifold_summary


def test_paraphrase_spread_separates_clusters_from_noise():
    torch.manual_seed(0)
    centres = torch.randn(4, 32) * 5
    tight = torch.cat([c + 0.1 * torch.randn(5, 32) for c in centres])
    tasks = [f"t{i}" for i in range(4) for _ in range(5)]
    assert _within_between(tight, tasks) < 0.1
    assert _within_between(torch.randn(20, 32), tasks) > 0.8


def test_category_agreement_counts_nearest_neighbours():
    whole = torch.tensor([[1.0, 0], [0.9, 0.1], [0, 1.0], [0.1, 0.9]])
    points = {
        "task": ["a", "b", "c", "d"],
        "canonical": torch.tensor([True] * 4),
        "whole": whole,
        "text": whole.flip(1),
        "layers": {},
    }
    cats = {"a": "x", "b": "x", "c": "y", "d": "y"}.get
    summary = manifold_summary(points, cats)
    assert summary["nearest_same_category"]["theta"] == 1.0
    assert summary["nearest_same_category"]["chance"] == pytest.approx(1 / 3)
    assert summary["neighbours"]["a"][0][0] == "b"


def test_manifold_command_on_a_tiny_checkpoint(text_encoder, tmp_path):
    from disc_modules.io import save_policy
    from disc_modules.presets import build_disc_policy, metaworld_obs_config

    small = {"d_model": 16, "num_heads": 2, "win_layers": 1, "num_steps": 1}
    policy = build_disc_policy("cpu", text_encoder, metaworld_obs_config(), 4, 2, **small)
    ckpt = save_policy(policy, tmp_path / "p.safetensors", {"preset": "cpu"})
    out = tmp_path / "m"
    tasks = ["drawer-open", "drawer-close", "reach"]
    record = main([str(ckpt), "--tasks", *tasks, "--out", str(out)])
    assert out.with_suffix(".png").stat().st_size > 0
    saved = json.loads(out.with_suffix(".json").read_text())
    assert saved["summary"]["tasks"] == 3 and set(saved["summary"]["neighbours"]) == set(tasks)
    assert 0 < record["summary"]["paraphrase_within_over_between"]["theta"] < 2
    with pytest.raises(SystemExit, match="--overwrite"):
        main([str(ckpt), "--tasks", *tasks, "--out", str(out)])


def test_manifold_reads_a_hypernetwork_baseline_and_refuses_an_entangled_one(
    text_encoder, tmp_path
):
    from tests.test_adapt import _checkpoint

    tasks = ["drawer-open", "reach"]
    hyperzero = _checkpoint(text_encoder, tmp_path / "hz.safetensors", "hyperzero")
    record = main([str(hyperzero), "--tasks", *tasks, "--paraphrases", "none",
                   "--out", str(tmp_path / "hz")])  # fmt: skip
    assert record["summary"]["tasks"] == 2 and record["summary"]["params_per_policy"] > 0
    film = _checkpoint(text_encoder, tmp_path / "film.safetensors", "film")
    with pytest.raises(SystemExit, match="film checkpoint, which has no hypernetwork"):
        main([str(film), "--tasks", *tasks, "--out", str(tmp_path / "film")])
