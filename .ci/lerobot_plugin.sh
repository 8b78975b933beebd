#!/usr/bin/env bash
# Build a Python 3.12 environment with LeRobot 0.6.1, disc_modules and the DISC policy plugin
# (integrations/lerobot_policy_disc) from scratch, then run the plugin's tests (offline).
#
# Usage: .ci/lerobot_plugin.sh            (from anywhere; exit status = pytest's)
#
# Environment:
#   DISC_LEROBOT_VENV    where to build the environment (default ${TMPDIR:-/tmp}/venv-lerobot-ci);
#                        an existing virtual environment there is removed first
#   DISC_LEROBOT_PYTHON  the Python 3.12+ interpreter to build it with (default: python3.12 on
#                        PATH if it runs, else the newest pyenv 3.12+)
#   DISC_LEROBOT_REUSE=1 keep an existing environment and only reinstall the two local packages
#
# LeRobot 0.6.1 needs Python >= 3.12 and torch < 2.12, hence an environment of its own beside
# the library's. pip downloads torch 2.11 with its CUDA libraries (about 3.5 GB) on a fresh build.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PLUGIN="$REPO/integrations/lerobot_policy_disc"
VENV="${DISC_LEROBOT_VENV:-${TMPDIR:-/tmp}/venv-lerobot-ci}"
START=$SECONDS

is_py312() { "$1" -c 'import sys; sys.exit(sys.version_info < (3, 12))' >/dev/null 2>&1; }

find_python() {
    local root candidate
    if [[ -n "${DISC_LEROBOT_PYTHON:-}" ]]; then
        is_py312 "$DISC_LEROBOT_PYTHON" || {
            echo "lerobot_plugin.sh: DISC_LEROBOT_PYTHON=$DISC_LEROBOT_PYTHON is not a Python >= 3.12" >&2
            exit 2
        }
        echo "$DISC_LEROBOT_PYTHON"
        return
    fi
    root="$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")"
    # python3.12 on PATH may be a pyenv shim that does not run: try each until one does,
    # 3.12 (what the plugin is tested with) before newer ones
    for candidate in "$(command -v python3.12 || true)" \
        $(ls -d "$root"/versions/3.12*/bin/python3 2>/dev/null | sort -Vr) \
        $(ls -d "$root"/versions/3.1[3-9]*/bin/python3 2>/dev/null | sort -Vr); do
        if [[ -n "$candidate" ]] && is_py312 "$candidate"; then
            echo "$candidate"
            return
        fi
    done
    echo "lerobot_plugin.sh: no Python >= 3.12 found (LeRobot 0.6 needs it); set DISC_LEROBOT_PYTHON" >&2
    exit 2
}

PYTHON="$(find_python)"

export PIP_NO_INPUT=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_PROGRESS_BAR=off
if [[ "${DISC_LEROBOT_REUSE:-0}" != 1 || ! -x "$VENV/bin/python" ]]; then
    if [[ -e "$VENV" ]]; then
        if [[ ! -f "$VENV/pyvenv.cfg" && -n "$(ls -A "$VENV")" ]]; then
            echo "lerobot_plugin.sh: $VENV exists and is not a virtual environment; not removing it" >&2
            exit 2
        fi
        rm -rf "$VENV"
    fi
    echo "== building $VENV with $("$PYTHON" --version)"
    "$PYTHON" -m venv "$VENV"
    # one resolve, the install command of docs/lerobot.md: LeRobot's torch window (< 2.12)
    # with the TorchRL / TensorDict built for it, disc_modules and the plugin (editable)
    "$VENV/bin/pip" install \
        "torch==2.11.*" "torchvision==0.26.*" "torchrl==0.15.*" "tensordict==0.15.*" "pytest>=8" \
        -e "$REPO" -e "$PLUGIN"
else
    "$VENV/bin/pip" install --no-deps -e "$REPO" -e "$PLUGIN"
fi
echo "== environment ready after $((SECONDS - START)) s"
"$VENV/bin/python" -c 'import lerobot, torch, torchrl, tensordict, transformers
print("lerobot", lerobot.__version__, "torch", torch.__version__, "torchrl", torchrl.__version__,
      "tensordict", tensordict.__version__, "transformers", transformers.__version__)'

export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TRANSFORMERS_OFFLINE=1 WANDB_MODE=disabled
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
status=0
(cd "$PLUGIN" && "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests) || status=$?
echo "== lerobot_plugin.sh: pytest exit $status after $((SECONDS - START)) s"
exit "$status"
