"""LeRobot's own reader on the library's export, and the plugin on what it serves (cameras too)."""

import pytest
import torch
from conftest import ACTION_DIM, HORIZON, STATE_DIM, tiny_config
from disc_modules.experiments.data.storage import read_store
from disc_modules.keys import IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY
from lerobot.configs import FeatureType
from lerobot.utils.feature_utils import dataset_to_policy_features
from tiny_dataset import TINY_TASKS, make_tiny_dataset

from lerobot_policy_disc.modeling_disc import DISCPolicy


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cameras")
    return folder, make_tiny_dataset(
        folder, STATE_DIM, ACTION_DIM, episodes=2, length=6, cameras=True
    )


def test_lerobot_reads_the_export_frame_for_frame(export):
    from lerobot.datasets import LeRobotDataset

    folder, root = export
    # pyav: torchcodec needs a system FFmpeg, which a bare machine lacks
    ds = LeRobotDataset("local/disc_cameras", root=root, video_backend="pyav")
    store, _, _ = read_store(folder / "store")
    assert len(ds) == store.shape[0] == 24
    for i in (0, 5, 6, 23):  # first / last frame of an episode, and across tasks
        item = ds[i]
        assert item["task"] == list(TINY_TASKS.values())[i // 12]
        torch.testing.assert_close(item["observation.state"], store[STATE_KEY][i])
        for feature, key in (("image", IMAGE_KEY), ("wrist_image", WRIST_IMAGE_KEY)):
            pixels = (item[f"observation.images.{feature}"] * 255).round().to(torch.uint8)
            assert torch.equal(pixels, store[key][i].permute(2, 0, 1)), (i, feature)


def test_plugin_trains_on_what_lerobot_serves(export):
    from lerobot.datasets import LeRobotDataset

    _, root = export
    meta_ds = LeRobotDataset("local/disc_cameras", root=root, video_backend="pyav")
    features = dataset_to_policy_features(meta_ds.meta.features)
    config = tiny_config()
    config.input_features = {k: f for k, f in features.items() if f.type is not FeatureType.ACTION}
    fps = meta_ds.meta.fps
    ds = LeRobotDataset(
        "local/disc_cameras",
        root=root,
        video_backend="pyav",
        delta_timestamps={"action": [i / fps for i in config.action_delta_indices]},
    )
    assert config.cameras == {
        "observation.images.image": "image",
        "observation.images.wrist_image": "wrist_image",
    }
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=6, shuffle=False)))
    assert batch["action"].shape == (6, HORIZON, ACTION_DIM) and bool(
        batch["action_is_pad"][-1].any()
    )
    policy = DISCPolicy(config).train()
    loss, _ = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss)
    backbone = policy.model.obs_encoder.backbones[0]
    assert next(backbone.parameters()).grad.abs().sum() > 0
