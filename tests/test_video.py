import pytest
import torch

from disc_modules.experiments.video import write_mp4

av = pytest.importorskip("av")


def test_mp4_round_trip_keeps_frame_count_and_size(tmp_path):
    frames = torch.zeros(5, 24, 32, 3, dtype=torch.uint8)
    frames[:, :, :16, 0] = 255  # left half red: orientation survives encoding
    path = write_mp4(frames, tmp_path / "ep.mp4", fps=10)
    with av.open(str(path)) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(decoded) == 5 and decoded[0].shape == (24, 32, 3)
    assert decoded[0][:, :8, 0].mean() > 200 and decoded[0][:, 24:, 0].mean() < 50
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically


def test_mp4_rejects_wrong_layout(tmp_path):
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\) uint8"):
        write_mp4(torch.zeros(5, 3, 24, 32, dtype=torch.uint8), tmp_path / "x.mp4")
    with pytest.raises(ValueError, match="uint8"):
        write_mp4(torch.zeros(5, 24, 32, 3), tmp_path / "x.mp4")
