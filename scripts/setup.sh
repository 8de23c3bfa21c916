#!/usr/bin/env bash
# Set up snowlo in ./.venv from this checkout.
#   bash scripts/setup.sh          runtime + CLI + export (torch, onnx) + bags (rosbags)
#   bash scripts/setup.sh --dev    ... + test tools
# Torch: installs are constrained by constraints/cpu-torch.txt (torch==2.13.0, the CPU build that
# lies on the project's build machines). Elsewhere, skip the pin with SNOWLO_CONSTRAINTS= (empty)
# or point it at your own constraints file; pyproject.toml itself only asks for torch>=2.4.
set -euo pipefail
cd "$(dirname "$0")/.."

extras="export,bags"
for arg in "$@"; do
  case "$arg" in
    --dev) extras="export,bags,dev" ;;
    *) echo "usage: scripts/setup.sh [--dev]" >&2; exit 2 ;;
  esac
done

# Open3D's wheel links libusb-1.0, which a bare Debian/Ubuntu lacks.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "==> installing libusb-1.0-0 (needed by open3d)"
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "warning: libusb-1.0 not found; open3d will not import until it is installed" >&2
  fi
fi

# jemalloc keeps training's and streaming's large buffers (the snowlo command preloads it: snowlo/launcher.py);
# without it snowlo runs on glibc's malloc, slower (training 0.31 against 0.77 pairs/s measured), the same results
if ! ldconfig -p 2>/dev/null | grep -q 'libjemalloc.so.2'; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "==> installing libjemalloc2 (snowlo's allocator where installed)"
    { $SUDO apt-get install -y -qq libjemalloc2 >/dev/null 2>&1 || { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libjemalloc2 >/dev/null; }; } \
      || echo "warning: libjemalloc2 could not be installed; snowlo runs on the system malloc" >&2
  else
    echo "note: no libjemalloc.so.2; snowlo runs on the system malloc (slower training: docs/training.md)" >&2
  fi
fi

PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip

constraints=${SNOWLO_CONSTRAINTS-constraints/cpu-torch.txt}
pin=()
[ -n "$constraints" ] && pin=(-c "$constraints")
echo "==> installing snowlo[$extras] into .venv"
.venv/bin/python -m pip install -q "${pin[@]}" -e ".[$extras]"
.venv/bin/python -c "import snowlo.runtime.geometry, open3d, onnxruntime" \
  || { echo "error: the installed environment does not import (see above)" >&2; exit 1; }
# the host kernels (numba) compile once into their cache here, not in the first snowlo run
.venv/bin/snowlo compile
echo "==> ready: .venv/bin/snowlo --help"
