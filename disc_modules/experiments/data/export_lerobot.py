"""``python -m disc_modules.experiments.data.export_lerobot STORE OUT``: a demo store as a LeRobot v3.0 dataset.

Any store this library writes (Meta-World, shared scene, LIBERO import) becomes a
local LeRobot dataset that ``lerobot-train --dataset.root=OUT`` can read, so a
LeRobot user can train their own policies on the same demos. See
:mod:`disc_modules.experiments.data.lerobot_format` for the layout and key names.
"""

from __future__ import annotations

import argparse

from disc_modules.experiments.data.lerobot_format import export_lerobot


def main(argv=None) -> None:
    # plain text: the docstring's first line without its reST markup
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].replace("`", ""))
    parser.add_argument("store", help="demo store folder (e.g. data/metaworld/state_d100)")
    parser.add_argument("out", help="dataset folder to create")
    parser.add_argument(
        "--fps", type=int, default=80, help="frame rate recorded (Meta-World: 80, LIBERO: 20)"
    )
    parser.add_argument("--robot-type", default="sawyer", help="LeRobot robot_type field")
    parser.add_argument(
        "--tasks", nargs="*", default=None, help="tasks of the store (default: all)"
    )
    parser.add_argument(
        "--lossy", action="store_true", help="ordinary yuv420p H.264 instead of lossless RGB"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    args = parser.parse_args(argv)
    try:
        out = export_lerobot(
            args.store,
            args.out,
            fps=args.fps,
            robot_type=args.robot_type,
            tasks=args.tasks,
            lossless=not args.lossy,
            overwrite=args.overwrite,
        )
    except (FileExistsError, FileNotFoundError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None
    print(out)


if __name__ == "__main__":
    main()
