"""A short pixel BC training whose logged loss must go down (step 4 of gpu_check.sh).

    python benchmarks/_pixel_fit.py --device cuda --preset paper --image-size 128 --out-dir DIR

bc_libero.py's training stage, without the simulator: two tasks of tiny LIBERO-format
HDF5 demos written by the recipe's own ``smoke_data`` (two cameras + proprio, random
images), whose actions are then set to one constant per task (+0.5 and -0.5 on every
dimension, plus a little noise: only the instruction tells them apart, so the loss goes
down only if the instruction reaches the action), imported with ``import_libero``,
memory-mapped with ``load_libero`` and trained by ``fit_and_save`` (the trainer with its
CSV logger; bf16 autocast on CUDA). Writes ``<out-dir>/pixel_fit.json`` with the logged
losses; exits 1 unless the last logged loss is below the first.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def logged_losses(out_dir: Path) -> list[tuple[int, float]]:
    """``(step, loss)`` rows of the trainer's CSV log (``<out-dir>/train/scalars/loss_bc.csv``)."""
    path = out_dir / "train" / "scalars" / "loss_bc.csv"
    rows = []
    with path.open() as f:
        for row in csv.reader(f):
            try:
                rows.append((int(float(row[0])), float(row[1])))
            except (ValueError, IndexError):  # a header line, if a logger writes one
                continue
    return rows


def set_task_actions(folder: Path, names: list[str]) -> None:
    """Task ``i``'s actions := ``+0.5`` / ``-0.5`` (alternating) plus noise of std 0.05."""
    import h5py
    import numpy as np

    rng = np.random.default_rng(1)
    for i, name in enumerate(names):
        with h5py.File(folder / f"{name}_demo.hdf5", "r+") as f:
            for demo in f["data"].values():
                shape = demo["actions"].shape
                value = 0.5 if i % 2 == 0 else -0.5
                demo["actions"][...] = value + 0.05 * rng.standard_normal(shape)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--preset", default="cpu", help="DISC size preset")
    parser.add_argument("--width", type=int, default=None, help="DISC's size knob (tiny runs)")
    parser.add_argument("--image-size", type=int, default=32, help="camera image side")
    parser.add_argument("--steps", type=int, default=30, help="training steps")
    parser.add_argument("--batch-size", type=int, default=16, help="transitions per step")
    parser.add_argument("--log-every", type=int, default=5, help="steps per logged loss")
    parser.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate")
    parser.add_argument("--out-dir", required=True, help="data, logs and pixel_fit.json")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from disc_modules.experiments.data.libero_demos import (
        LiberoImportConfig,
        import_libero,
        load_libero,
    )
    from disc_modules.experiments.train.trainer import TrainConfig, fit_and_save
    from disc_modules.language import FrozenTextEncoder
    from disc_modules.policies import build_policy
    from disc_modules.presets import libero_obs_config

    spec = importlib.util.spec_from_file_location("_bc_libero", ROOT / "recipes" / "bc_libero.py")
    recipe = sys.modules["_bc_libero"] = importlib.util.module_from_spec(spec)  # for its dataclass
    spec.loader.exec_module(recipe)

    out = Path(args.out_dir)
    t0 = time.perf_counter()
    names = recipe.smoke_data(out / "hdf5", "libero_90", args.image_size)
    set_task_actions(out / "hdf5", names)
    store = out / "store"
    import_libero(
        out / "hdf5",
        store,
        "libero_90",
        LiberoImportConfig(image_size=args.image_size, flip="none"),
        progress=False,
    )
    demos = load_libero(store, memmap_dir=out / "run" / "buffer", horizon=8)
    torch.manual_seed(0)
    text = FrozenTextEncoder.from_config()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random-init ResNet-18s
        policy = build_policy("disc", text, libero_obs_config(), 7, 8, args.preset, args.width)
    config = TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup_steps=max(1, args.steps // 10),
        log_every=args.log_every,
        checkpoint_every=args.steps,
        tasks_per_batch=2,
        device=args.device,
        logger="csv",
        progress=False,
    )
    labels = {"preset": args.preset, "width": args.width, "train_seed": 0}
    fit_and_save(policy, demos.data, demos.instructions, config, out / "run", labels)
    losses = logged_losses(out / "run")
    first, last = losses[0][1], losses[-1][1]
    record = {
        "device": args.device,
        "preset": args.preset,
        "image_size": args.image_size,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "transitions": int(demos.data.shape[0]),
        "autocast": "bfloat16" if torch.device(args.device).type == "cuda" else "float32",
        "losses": losses,
        "first_loss": first,
        "last_loss": last,
        "went_down": last < first,
        "seconds": time.perf_counter() - t0,
    }
    (out / "pixel_fit.json").write_text(json.dumps(record, indent=2))
    print(
        f"[pixel_fit] {len(losses)} logged losses: first {first:.4f}, last {last:.4f} "
        f"({'down' if last < first else 'NOT down'}) in {record['seconds']:.1f} s",
        flush=True,
    )
    if not last < first:
        raise SystemExit(1)
    return record


if __name__ == "__main__":
    main()
