"""Pictures of the shared scene (:mod:`disc_modules.experiments.envs.shared_scene`) at its evaluation
layouts, rendered through the Meta-World env factory.

``python -m disc_modules.experiments.envs.shared_scene_render --out docs/shared_scene.png``. Kept apart
from the env module, which :mod:`disc_modules.experiments.envs.metaworld` imports: rendering needs
:mod:`~disc_modules.experiments.envs.metaworld` in turn.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from disc_modules.experiments.envs.shared_scene import SHARED_SCENE_TASKS

__all__ = ["render_scenes"]


def render_scenes(
    path: str | Path, seeds=(0, 1, 2), camera: str = "corner2", size: int = 256
) -> Path:
    """Save one image per seed side by side (the first evaluation scenes by default) as PNG."""
    import mujoco
    from PIL import Image

    from disc_modules.experiments.envs.metaworld import (
        MetaWorldConfig,
        config_seed,
        make_gym_env,
        render_image,
    )

    config = MetaWorldConfig(obs_mode="pixels", camera=camera, image_size=size)
    env = make_gym_env(SHARED_SCENE_TASKS[0], config)
    frames = []
    try:
        for k in seeds:
            env.seed(config_seed(SHARED_SCENE_TASKS[0], k, "eval"))
            env.reset()
            mujoco.mj_forward(env.model, env.data)
            frames.append(render_image(env))
    finally:
        env.close()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(frames, axis=1)).save(path)
    return path


def main(argv=None) -> None:
    """``python -m disc_modules.experiments.envs.shared_scene_render --out docs/shared_scene.png``."""
    from dataclasses import dataclass, field

    from disc_modules.experiments.cli import parse_dataclass

    @dataclass
    class Args:
        """Render the shared scene at its first evaluation configurations."""

        out: str = field(default="docs/shared_scene.png", metadata={"help": "PNG to write"})
        scenes: list[int] = field(
            default_factory=lambda: [0, 1, 2],
            metadata={"help": "evaluation configuration indices, one image each"},
        )
        camera: str = field(default="corner3", metadata={"help": "Meta-World camera name"})
        size: int = field(default=256, metadata={"help": "image side in pixels"})

    args = parse_dataclass(Args, argv)
    print(render_scenes(args.out, args.scenes, args.camera, args.size))


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
