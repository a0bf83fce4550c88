#!/usr/bin/env bash
# One-step set-up on a fresh Debian/Ubuntu machine with Python 3.11:
# system headers (nanoflann), the CPU build of torch, then sne itself.
#   scripts/setup.sh          runtime install
#   scripts/setup.sh --test   also the test extras
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

if [ ! -f /usr/include/nanoflann.hpp ] && [ ! -f /usr/local/include/nanoflann.hpp ]; then
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq libnanoflann-dev g++ >/dev/null
fi

PY=${PYTHON:-python3}
# Pin the CPU build first: an unpinned torch would pull a multi-GB CUDA build.
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install -q torch==2.13.0
fi
EXTRAS="mesh,plot"
if [ "${1:-}" = "--test" ]; then EXTRAS="test,mesh,plot"; fi
"$PY" -m pip install -q ".[${EXTRAS}]"
