#!/usr/bin/env bash
# GPU readiness check: one prepared script for one GPU (an H100: within 8 minutes).
#
#   bash benchmarks/gpu_check.sh [--tiny] [--only STEP[,STEP]] [OUT_DIR]
#
# OUT_DIR: the argument, else $OUT, else runs/gpu_check. Steps, in order, each with its
# wall time and PASS / FAIL (a failed step does not stop the ones after it; the script
# exits 1 if any failed):
#   env         torch, CUDA, the package and its text encoder import (full mode: CUDA required)
#   cuda_tests  pytest -m cuda (tests/test_cuda.py: skipped without CUDA)
#   throughput  the bf16-autocast training step, preset paper, two 128 px cameras
#               (--obs libero), DISC and the baselines as same-run ratios
#   latency     the control step at batch 1 next to the paper's RTX 4090 anchors (a ratio
#               table, not a pass / fail: another GPU)
#   pixel_fit   a short pixel BC training (benchmarks/_pixel_fit.py): PASS if the last
#               logged loss is below the first
# --tiny: the same steps on the CPU at the smallest settings (the test suite runs this;
# throughput then uses state observations: the ResNets make --obs libero ~35 s a config).
# Writes to OUT_DIR at most 8 files: summary.json (one entry per step), summary.md,
# gpu_check.log (every step's output), throughput.{json,md}, latency.{json,md},
# pixel_fit.json. Scratch data goes to a temporary folder, removed at the end.
set -u

SELF="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/$(basename "${BASH_SOURCE[0]}")"
ROOT="$(cd "$(dirname "$SELF")/.." && pwd)"
PY="${PYTHON:-python}"

# ------------------------------------------------------------------ one step (internal)
# bash gpu_check.sh __step NAME: run by the main part under `timeout`, with the settings
# exported below.
if [ "${1:-}" = "__step" ]; then
    cd "$ROOT" || exit 2
    case "$2" in
    env)
        "$PY" - <<'PY'
import os, sys, time
t = time.perf_counter()
import torch
print(f"python {sys.version.split()[0]}, torch {torch.__version__}, CUDA build {torch.version.cuda}")
cuda = torch.cuda.is_available()
if cuda:
    p = torch.cuda.get_device_properties(0)
    print(f"GPU: {p.name}, {p.total_memory / 2**30:.0f} GiB, {p.multi_processor_count} SMs")
else:
    print("no CUDA device")
import tensordict, torchrl, transformers
print(f"tensordict {tensordict.__version__}, torchrl {torchrl.__version__}, transformers {transformers.__version__}")
import disc_modules
from disc_modules.language import FrozenTextEncoder
FrozenTextEncoder.from_config()
print(f"disc_modules from {os.path.dirname(disc_modules.__file__)}; text encoder loaded "
      f"({time.perf_counter() - t:.1f} s)")
if os.environ["GPU_CHECK_TINY"] != "1" and not cuda:
    sys.exit("FAIL: the full check needs a CUDA GPU (use --tiny on a CPU)")
PY
        ;;
    cuda_tests)
        if [ "$GPU_CHECK_TINY" = "1" ]; then
            exec "$PY" -m pytest -q -p no:cacheprovider -rs -m cuda tests/test_cuda.py
        fi
        # on a GPU every cuda test must run: a skip (no CUDA seen) is a failure here
        "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else \
'FAIL: torch sees no CUDA device, so the cuda tests would all be skipped')" || exit 1
        exec "$PY" -m pytest -q -p no:cacheprovider -rs -m cuda tests
        ;;
    throughput)
        if [ "$GPU_CHECK_TINY" = "1" ]; then
            set -- --tiny --device cpu --preset cpu --obs state --threads 1 \
                --configs disc/per_sample disc/grouped_k8 octo target/baddbmm
        else
            set -- --device cuda --preset paper --obs libero --image-size 128 \
                --configs disc/grouped_k8 disc/per_sample film octo dp hyperzero hypogen \
                target/baddbmm
        fi
        "$PY" benchmarks/throughput.py "$@" --dtype bf16 \
            --results "$GPU_CHECK_OUT/throughput.json" || exit $?
        "$PY" - <<'PY'
import json, os, sys
out, tiny = os.environ["GPU_CHECK_OUT"], os.environ["GPU_CHECK_TINY"] == "1"
r = json.load(open(f"{out}/throughput.json"))
rows, disc = r["rows"], r["rows"]["disc/grouped_k8"]
lines = [f"Training step, preset {r['preset']}, obs {r['obs']}, batch {r['batch_size']}, "
         f"--dtype {r['dtype']} (same run: ratios to disc/grouped_k8):", "",
         "| configuration | step ms | samples/s | autocast | step / DISC's | peak MB |",
         "|---|---|---|---|---|---|"]
for name, row in rows.items():
    lines.append(f"| {name} | {row['step_ms']:.1f} | {row['samples_per_s']:.0f} | "
                 f"{row.get('autocast', '?')} | {row['step_ms'] / disc['step_ms']:.2f} | "
                 f"{row['peak_memory_mb']:.0f} |")
print("\n".join(lines))
ratios = {n: row["step_ms"] / disc["step_ms"] for n, row in rows.items()}
json.dump({"markdown": "\n".join(lines), "step_over_disc": ratios},
          open(f"{os.environ['GPU_CHECK_SCRATCH']}/throughput.details.json", "w"))
wanted = "float32" if tiny else "bfloat16"
off = [n for n, row in rows.items() if row.get("autocast") != wanted]
if off:
    sys.exit(f"FAIL: rows not at {wanted}: {off}")
PY
        ;;
    latency)
        if [ "$GPU_CHECK_TINY" = "1" ]; then
            set -- --tiny --device cpu --preset cpu --threads 1
        else
            set -- --device cuda --preset paper --dp-runs 20  # DP: ~160 ms a step on a 4090
        fi
        "$PY" benchmarks/latency.py "$@" --results "$GPU_CHECK_OUT/latency.json" || exit $?
        "$PY" - <<'PY'
import json, os
r = json.load(open(f"{os.environ['GPU_CHECK_OUT']}/latency.json"))
# the paper's RTX 4090 figures (ms): the control loop at batch 1, generation once per task
anchors = [("DISC control loop", "control_step_disc", 0.67),
           ("Octo control loop", "control_step_octo", 1.86),
           ("Diffusion Policy control loop", "control_step_dp", 160.0),
           ("weight generation (once per task)", "generation_1", 15.75),
           ("target net step", "target_step_b1", 0.13)]
ms = lambda key: r[key]["median_ms"]  # noqa: E731
lines = [f"Latency on {r['device']} ({r.get('machine', {}).get('cuda') or 'no GPU'}), preset "
         f"{r['preset']}, {r['image_size']} px, DP {r['dp_inference_steps']} DDIM steps, "
         "against the paper's RTX 4090 (another GPU: ratios, not pass / fail):", "",
         "| | measured ms | paper ms (RTX 4090) | measured / paper |", "|---|---|---|---|"]
for label, key, paper in anchors:
    lines.append(f"| {label} | {ms(key):.3f} | {paper} | {ms(key) / paper:.2f} |")
ours = {"DISC / Octo": ms("control_step_disc") / ms("control_step_octo"),
        "DISC / DP": ms("control_step_disc") / ms("control_step_dp")}
paper = {"DISC / Octo": 0.67 / 1.86, "DISC / DP": 0.67 / 160.0}
lines += ["", "| same-run ratio | measured | paper |", "|---|---|---|"]
lines += [f"| {k} | {ours[k]:.4f} | {paper[k]:.4f} |" for k in ours]
print("\n".join(lines))
details = {"markdown": "\n".join(lines), "ratios": ours, "paper_ratios": paper,
           "measured_over_paper": {key: ms(key) / p for _, key, p in anchors}}
json.dump(details, open(f"{os.environ['GPU_CHECK_SCRATCH']}/latency.details.json", "w"))
PY
        ;;
    pixel_fit)
        if [ "$GPU_CHECK_TINY" = "1" ]; then
            set -- --device cpu --preset cpu_g4 --width 16 --image-size 32 --steps 12 \
                --batch-size 8 --log-every 3 --threads 1
        else
            set -- --device cuda --preset paper --image-size 128 --steps 200 \
                --batch-size 64 --log-every 20
        fi
        "$PY" benchmarks/_pixel_fit.py "$@" --out-dir "$GPU_CHECK_SCRATCH/pixel_fit"
        rc=$?
        cp "$GPU_CHECK_SCRATCH/pixel_fit/pixel_fit.json" "$GPU_CHECK_OUT/" 2>/dev/null
        exit $rc
        ;;
    *)
        echo "unknown step $2" >&2
        exit 2
        ;;
    esac
    exit $?
fi

# ------------------------------------------------------------------------- main part
usage() { sed -n '2,22p' "$SELF" | sed 's/^# \{0,1\}//'; }
TINY=0
ONLY=""
DIR=""
while [ $# -gt 0 ]; do
    case "$1" in
    --tiny) TINY=1 ;;
    --only) ONLY="${2:-}"; shift ;;
    -h | --help) usage; exit 0 ;;
    -*) echo "unknown option $1" >&2; usage >&2; exit 2 ;;
    *) DIR="$1" ;;
    esac
    shift
done
DIR="${DIR:-${OUT:-runs/gpu_check}}"
mkdir -p "$DIR" || exit 2
DIR="$(cd "$DIR" && pwd)"
SCRATCH="$(mktemp -d "${TMPDIR:-/tmp}/gpu_check.XXXXXX")" || exit 2
trap 'rm -rf "$SCRATCH"' EXIT
cd "$ROOT" || exit 2
export GPU_CHECK_OUT="$DIR" GPU_CHECK_TINY="$TINY" GPU_CHECK_SCRATCH="$SCRATCH" PYTHON="$PY"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"  # the checkout, installed or not
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 PYTHONUNBUFFERED=1 MUJOCO_GL="${MUJOCO_GL:-egl}"
if [ "$TINY" = "1" ]; then
    export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
fi
LOG="$DIR/gpu_check.log"
: >"$LOG"
rm -f "$DIR/summary.json" "$DIR/summary.md"

# name and time cap (s): the caps add up to 470 s, inside the 8 minutes of an H100 run
STEPS="env:40 cuda_tests:60 throughput:180 latency:120 pixel_fit:70"
if [ "$TINY" = "1" ]; then
    STEPS="env:60 cuda_tests:90 throughput:240 latency:180 pixel_fit:150"
fi
RESULTS="$SCRATCH/results.tsv"
: >"$RESULTS"
START=$(date +%s.%N)
echo "gpu_check: $([ "$TINY" = 1 ] && echo "tiny (CPU)" || echo "full (GPU)") -> $DIR"
for entry in $STEPS; do
    name="${entry%%:*}"
    cap="${entry##*:}"
    if [ -n "$ONLY" ] && [[ ",$ONLY," != *",$name,"* ]]; then
        continue
    fi
    echo "=== [$name] started $(date +%T), cap ${cap} s" | tee -a "$LOG"
    t0=$(date +%s.%N)
    timeout --kill-after=10 "$cap" bash "$SELF" __step "$name" >"$SCRATCH/$name.log" 2>&1
    rc=$?
    wall=$(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')
    cat "$SCRATCH/$name.log" >>"$LOG"
    if [ "$rc" = 0 ]; then
        status=PASS
    elif [ "$rc" = 124 ] || [ "$rc" = 137 ]; then
        status=FAIL
        echo "(timed out after its cap of $cap s)" >>"$SCRATCH/$name.log"
    else
        status=FAIL
    fi
    tail -n 25 "$SCRATCH/$name.log" | sed 's/^/    /'
    printf '%s\t%s\t%s\t%s\t%s\n' "$name" "$status" "$rc" "$wall" "$cap" >>"$RESULTS"
    echo "=== [$name] $status (exit $rc) in $wall s" | tee -a "$LOG"
done
TOTAL=$(awk -v a="$START" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')

"$PY" - "$RESULTS" "$TOTAL" <<'PY'
import json, os, subprocess, sys
from pathlib import Path

results, total = Path(sys.argv[1]), float(sys.argv[2])
out, scratch = Path(os.environ["GPU_CHECK_OUT"]), Path(os.environ["GPU_CHECK_SCRATCH"])
steps = []
for line in results.read_text().splitlines():
    name, status, rc, wall, cap = line.split("\t")
    step = {"name": name, "status": status, "exit_code": int(rc), "wall_s": float(wall),
            "cap_s": int(cap), "timed_out": rc in ("124", "137")}
    details = scratch / f"{name}.details.json"
    if details.exists():
        step["details"] = json.loads(details.read_text())
    steps.append(step)
try:
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
except OSError:
    commit = None
summary = {"mode": "tiny" if os.environ["GPU_CHECK_TINY"] == "1" else "full",
           "git_commit": commit or None, "total_wall_s": total,
           "passed": all(s["status"] == "PASS" for s in steps), "steps": steps}
(out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
lines = [f"# GPU check ({summary['mode']}), commit {commit or '?'}", "",
         "| step | status | wall s | cap s |", "|---|---|---|---|"]
lines += [f"| {s['name']} | {s['status']}{' (timed out)' if s['timed_out'] else ''} | "
          f"{s['wall_s']:.1f} | {s['cap_s']} |" for s in steps]
lines += ["", f"Total {total:.1f} s: {'all passed' if summary['passed'] else 'FAILED'}."]
for s in steps:
    if "details" in s:
        lines += ["", f"## {s['name']}", "", s["details"]["markdown"]]
(out / "summary.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
if grep -q $'\tFAIL\t' "$RESULTS" || [ ! -s "$RESULTS" ]; then
    echo "gpu_check: FAILED (see $DIR/gpu_check.log)"
    exit 1
fi
echo "gpu_check: all passed in $TOTAL s"
