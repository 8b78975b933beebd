"""Episode videos: roll a policy out through TorchRL and write the frames as MP4.

The rollout is TorchRL's ``env.rollout``; the env must expose an HWC uint8
``"pixels"`` entry (``make_libero_env(..., video=True)``). Frames are written
with PyAV rather than TorchRL's ``CSVLogger(video_format="mp4")`` because the
latter needs ``torchcodec`` plus the system FFmpeg libraries, whereas PyAV's
wheel bundles FFmpeg (``pip install av``, part of the ``libero`` extra).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

__all__ = ["PIXELS_KEY", "check_video_writer", "write_mp4", "record_episode"]

PIXELS_KEY = "pixels"


def check_video_writer() -> None:
    """Raise a clear error now (not after hours of training) if PyAV is missing."""
    try:
        import av  # noqa: F401
    except ImportError as err:
        raise SystemExit(
            "Recording videos needs PyAV: pip install av (or pip install -e .[libero]); "
            "or pass --videos 0."
        ) from err


def write_mp4(frames: torch.Tensor, path: str | Path, fps: int = 20) -> Path:
    """Write ``(T, H, W, 3)`` uint8 frames to ``path`` (H.264), atomically.

    Raises:
        ValueError: frames not ``(T, H, W, 3)`` uint8 with ``T >= 1``.
    """
    import av

    if frames.dim() != 4 or frames.shape[-1] != 3 or frames.dtype != torch.uint8 or not len(frames):
        raise ValueError(
            f"frames must be (T, H, W, 3) uint8 with T >= 1, got {tuple(frames.shape)} {frames.dtype}"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1] - frames.shape[1] % 2, frames.shape[2] - frames.shape[2] % 2  # yuv420p
    tmp = path.with_name(f".{path.name}.tmp")
    with av.open(str(tmp), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for frame in frames[:, :h, :w].cpu().numpy():
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())
    os.replace(tmp, path)
    return path


def record_episode(
    actor: TensorDictModuleBase,
    env: EnvBase,
    path: str | Path,
    max_steps: int,
    fps: int = 20,
) -> dict:
    """One episode of ``actor`` in ``env`` (which renders ``"pixels"``) saved as an MP4.

    Returns:
        ``{"path", "steps", "success"}``; success is the env's ``terminated`` at the end.
    """
    if hasattr(actor, "reset_history"):
        actor.reset_history()
    with torch.inference_mode():
        rollout: TensorDictBase = env.rollout(max_steps, actor, break_when_any_done=True)
    if PIXELS_KEY not in rollout.keys():
        raise KeyError(
            f"the env gives no {PIXELS_KEY!r} entry; build it with video=True "
            "(make_libero_env(..., video=True))."
        )
    frames = torch.cat([rollout[PIXELS_KEY], rollout["next", PIXELS_KEY][-1:]])  # (T+1, H, W, 3)
    write_mp4(frames.reshape(-1, *frames.shape[-3:]), path, fps)
    return {
        "path": str(path),
        "steps": int(rollout.shape[-1]),
        "success": bool(rollout["next", "terminated"][-1].any()),
    }
