"""Memory of the demo path at LIBERO-90 scale: does it grow with the store?

    python benchmarks/data_scale.py [--sizes-gb 2 8] [--steps 50] [--root DIR] [--threads 1]

Writes a synthetic store shaped like an imported LIBERO-90 one (90 tasks; two
cameras, agentview and eye-in-hand, ``(S, S, 3)`` uint8 at ``--image-size``;
8 proprio values; 7-dim actions; episodes of ``--episode-length`` steps) at
each size, then, in a fresh process per size, builds the training buffer the
way ``recipes/bc_libero.py`` does (:func:`~disc_modules.experiments.data.memmap_store.memmap_store`
into the run directory, then :func:`~disc_modules.experiments.train.trainer.make_replay_buffer`)
and runs ``--steps`` steps of the data path of a DISC training step: a
task-grouped batch (K tasks) sampled from the buffer, uint8 images turned into
floats. The model is left out: its cost does not depend on the store.

Memory is read from ``/proc/self/status`` by a thread polling every 5 ms:
*private* (``RssAnon``: memory only this process holds, which cannot be
reclaimed), *file-backed* (``RssFile``: pages of the store's files mapped by
sampled rows, which the kernel reclaims under pressure) and the kernel's peak
of the two together (``VmHWM``). ``--legacy`` adds, for the smallest size, the
previous path (every task read into RAM, concatenated, then copied into an
in-memory replay buffer) for comparison. Writes JSON + Markdown.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from disc_modules.experiments.console import StageLines  # noqa: E402
from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402
from disc_modules.guards import check_results_path  # noqa: E402

PROPRIO, ACTION_DIM = 8, 7


class MemoryPoller:
    """Peaks of this process's private and file-backed resident memory (MiB)."""

    def __init__(self, interval_s: float = 0.005):
        self.interval_s = interval_s
        self.peak = {"RssAnon": 0, "RssFile": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def read() -> dict[str, int]:
        out = {}
        with open("/proc/self/status") as f:
            for line in f:
                name, _, value = line.partition(":")
                if name in ("RssAnon", "RssFile", "VmHWM"):
                    out[name] = int(value.split()[0]) // 1024
        return out

    def _run(self) -> None:
        while not self._stop.is_set():
            now = self.read()
            for key in self.peak:
                self.peak[key] = max(self.peak[key], now[key])
            time.sleep(self.interval_s)

    def __enter__(self) -> MemoryPoller:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def write_synthetic_store(root: Path, size_gb: float, args) -> dict:
    """A LIBERO-90-shaped store of about ``size_gb`` on disk (reused when it is there)."""
    from tensordict import TensorDict

    from disc_modules.experiments.data.storage import (
        finished_tasks,
        open_store,
        record_task,
        write_task,
    )
    from disc_modules.keys import (
        ACTION_KEY,
        EPISODE_KEY,
        IMAGE_KEY,
        STATE_KEY,
        STEP_KEY,
        WRIST_IMAGE_KEY,
    )

    side = args.image_size
    frame_bytes = 2 * side * side * 3 + 4 * (PROPRIO + ACTION_DIM) + 8 * 2
    per_task = int(size_gb * 2**30 / args.tasks / frame_bytes)
    episodes = max(1, round(per_task / args.episode_length))
    n = episodes * args.episode_length
    settings = {"synthetic": True, "image_size": side, "frames_per_task": n}
    manifest = open_store(root, settings)
    done = set(finished_tasks(root, manifest))
    lines = StageLines(args.tasks, f"write store {size_gb:g} GB")
    g = torch.Generator().manual_seed(0)
    pattern = torch.randint(0, 256, (args.episode_length, side, side, 3), generator=g)
    pattern = pattern.to(torch.uint8)
    for t in range(args.tasks):
        task = f"task_{t:02d}"
        if task not in done:
            images = pattern.repeat(episodes, 1, 1, 1)  # (n, S, S, 3): content does not matter
            td = TensorDict(
                {
                    IMAGE_KEY: images,
                    WRIST_IMAGE_KEY: images.flip(1),
                    STATE_KEY: torch.randn(n, PROPRIO, generator=g),
                    ACTION_KEY: torch.rand(n, ACTION_DIM, generator=g) * 2 - 1,
                    EPISODE_KEY: torch.arange(episodes).repeat_interleave(args.episode_length),
                    STEP_KEY: torch.arange(args.episode_length).repeat(episodes),
                },
                [n],
            )
            write_task(root, task, td)
            record_task(root, manifest, task, {"instruction": f"synthetic task {t}"})
        lines.update()
    on_disk = sum(p.stat().st_size for p in (root / "tasks").rglob("*") if p.is_file())
    return {"frames": n * args.tasks, "frames_per_task": n, "store_gb": on_disk / 2**30}


def measure(store: Path, run_dir: Path, args, legacy: bool) -> dict:
    """Build the buffer and run the data path; memory and speed (in this fresh process)."""
    from disc_modules.experiments.data.chunks import add_action_chunks
    from disc_modules.experiments.data.memmap_store import memmap_store
    from disc_modules.experiments.data.storage import read_store
    from disc_modules.experiments.train.trainer import make_replay_buffer
    from disc_modules.keys import IMAGE_KEY, WRIST_IMAGE_KEY

    before = MemoryPoller.read()
    with MemoryPoller() as build_mem:
        t0 = time.perf_counter()
        if legacy:
            data = add_action_chunks(read_store(store)[0], args.horizon)
        else:
            data = memmap_store(store, run_dir / "buffer", horizon=args.horizon)[0]
        buffer = make_replay_buffer(data, args.batch_size, "grouped", args.tasks_per_batch)
        build_s = time.perf_counter() - t0
    lines = StageLines(args.steps, "data-path step")
    with MemoryPoller() as step_mem:
        t0 = time.perf_counter()
        for _ in range(args.steps):
            batch = buffer.sample()
            for key in (IMAGE_KEY, WRIST_IMAGE_KEY):  # what the observation encoder does first
                batch.get(key).permute(0, 3, 1, 2).float().div_(255)
            lines.update()
        step_s = time.perf_counter() - t0
    return {
        "path": "legacy (RAM)" if legacy else "memmap",
        "build_s": build_s,
        "samples_per_s": args.steps * args.batch_size / step_s,
        "private_mib_at_start": before["RssAnon"],
        "file_mib_at_start": before["RssFile"],  # the shared libraries (torch, ...)
        "build_private_peak_mib": build_mem.peak["RssAnon"],
        "build_file_peak_mib": build_mem.peak["RssFile"],
        "steps_private_peak_mib": step_mem.peak["RssAnon"],
        "steps_file_peak_mib": step_mem.peak["RssFile"],
        "vm_hwm_mib": MemoryPoller.read()["VmHWM"],
    }


def markdown(record: dict) -> str:
    rows = [
        "| store on disk | path | buffer build | private: at start, growth build / steps | file-backed: at start, growth build / steps | kernel peak RSS | samples/s |",
        "|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in record["rows"]:
        p0, f0 = r["private_mib_at_start"], r["file_mib_at_start"]
        rows.append(
            f"| {r['store_gb']:.2f} GB ({r['frames']:,} frames) | {r['path']} | {r['build_s']:.0f} s "
            f"| {p0:,}, +{r['build_private_peak_mib'] - p0:,} / +{r['steps_private_peak_mib'] - p0:,} MiB "
            f"| {f0:,}, +{r['build_file_peak_mib'] - f0:,} / +{r['steps_file_peak_mib'] - f0:,} MiB "
            f"| {r['vm_hwm_mib']:,} MiB | {r['samples_per_s']:,.0f} |"
        )
    a = record["args"]
    return "\n".join(
        [
            "# Demo path memory at LIBERO-90 scale (synthetic store)",
            "",
            f"{a['tasks']} tasks, two {a['image_size']} px cameras (uint8), {PROPRIO} proprio, "
            f"{ACTION_DIM}-dim actions, episodes of {a['episode_length']} steps; buffer built as "
            f"`recipes/bc_libero.py` builds it, then {a['steps']} steps of sampling "
            f"{a['batch_size']} transitions from {a['tasks_per_batch']} tasks and turning the "
            "images into floats. Private = `RssAnon` (this process only, not reclaimable); "
            "file-backed = `RssFile` (mapped files: at start the shared libraries, then the "
            "pages of the store's files that sampled rows touched, which the kernel reclaims "
            "under pressure); growth = peak during the stage minus the value at start; kernel "
            "peak = `VmHWM` (both kinds, whole process). Each row ran in its own process.",
            "",
            *rows,
            "",
            provenance_line(record["provenance"]),
            "",
        ]
    )


def main(argv=None) -> dict | None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--sizes-gb", type=float, nargs="+", default=[2.0, 8.0], help="store sizes on disk"
    )
    parser.add_argument("--tasks", type=int, default=90, help="tasks in the store (LIBERO-90)")
    parser.add_argument("--image-size", type=int, default=128, help="camera image side")
    parser.add_argument("--episode-length", type=int, default=150, help="steps per episode")
    parser.add_argument("--steps", type=int, default=50, help="data-path steps measured")
    parser.add_argument("--batch-size", type=int, default=256, help="transitions per step")
    parser.add_argument("--tasks-per-batch", type=int, default=8, help="K tasks per batch")
    parser.add_argument("--horizon", type=int, default=8, help="action chunk length H")
    parser.add_argument(
        "--legacy",
        action="store_true",
        help="also measure the previous in-RAM path (smallest size)",
    )
    parser.add_argument(
        "--root", default=None, help="where the stores are written (default: a temporary folder)"
    )
    parser.add_argument("--keep", action="store_true", help="keep the stores afterwards")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument(
        "--results",
        "--output",
        dest="results",
        default="results/data_scale_cpu.json",
        help="results JSON (a .md is written beside; --output: the old spelling)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing results file")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.child:  # one measurement, in this fresh process: "<store>|<run dir>|<legacy>"
        store, run_dir, legacy = args.child.split("|")
        print("RESULT " + json.dumps(measure(Path(store), Path(run_dir), args, legacy == "1")))
        return None
    results = Path(args.results)
    check_results_path(results, args.overwrite)
    started = provenance()
    import tempfile

    root = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="data_scale_"))
    rows = []
    try:
        for i, size in enumerate(sorted(args.sizes_gb)):
            store = root / f"store_{size:g}gb"
            info = write_synthetic_store(store, size, args)
            for legacy in [False, True] if args.legacy and i == 0 else [False]:
                run_dir = root / f"run_{size:g}gb"
                shutil.rmtree(run_dir, ignore_errors=True)  # the copy is part of what is measured
                child = [sys.executable, __file__, *(argv or sys.argv[1:])]
                child += ["--child", f"{store}|{run_dir}|{int(legacy)}"]
                proc = subprocess.run(child, capture_output=True, text=True)
                if proc.returncode != 0:
                    raise SystemExit(f"measurement failed:\n{proc.stderr[-3000:]}")
                line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
                rows.append({**info, **json.loads(line[len("RESULT ") :])})
                print(f"[data_scale] {size:g} GB {rows[-1]['path']}: {json.dumps(rows[-1])}")
                shutil.rmtree(run_dir, ignore_errors=True)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    record = {"provenance": started, "args": vars(args) | {"child": None}, "rows": rows}
    write_json_and_markdown(results, record, markdown(record))
    print(markdown(record))
    return record


if __name__ == "__main__":
    main()
