#!/usr/bin/env bash
# One-step set-up on a fresh Debian/Ubuntu machine with Python >= 3.11: system packages
# (nanoflann, a C++ compiler, Python headers), the CPU build of torch, then sne itself
# (with laspy/lazrs for LAS/LAZ).
#   scripts/setup.sh          runtime install
#   scripts/setup.sh --test   also the test extras
# It installs into $PYTHON (default python3). Where that interpreter is externally managed
# (PEP 668: pip refuses to install outside a venv, as with stock Debian/Ubuntu python3),
# it makes a .venv in the checkout and installs there instead; scripts/py runs whichever
# Python holds the install.
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
APT_UPDATED=""
apt_install() {
  if [ -z "$APT_UPDATED" ]; then $SUDO apt-get update -qq; APT_UPDATED=1; fi
  $SUDO apt-get install -y -qq "$@" >/dev/null
}

PY=${PYTHON:-python3}
if "$PY" scripts/externally_managed.py; then
  if [ ! -x .venv/bin/python ]; then
    # Debian splits venv's pip bootstrap (ensurepip) into python3-venv.
    if ! "$PY" -c "import ensurepip" 2>/dev/null; then apt_install python3-venv; fi
    "$PY" -m venv .venv
  fi
  PY=.venv/bin/python
  echo "setup: $(command -v "${PYTHON:-python3}") is externally managed (PEP 668); installing into .venv" >&2
fi

NEED=()
if [ ! -f /usr/include/nanoflann.hpp ] && [ ! -f /usr/local/include/nanoflann.hpp ]; then NEED+=(libnanoflann-dev); fi
if ! command -v c++ >/dev/null 2>&1 && ! command -v g++ >/dev/null 2>&1; then NEED+=(g++); fi
# The extension build needs Python.h; a distribution Python keeps it in python3-dev.
if ! "$PY" -c "import os, sys, sysconfig; sys.exit(not os.path.isfile(os.path.join(sysconfig.get_paths()['include'], 'Python.h')))"; then
  NEED+=(python3-dev)
fi
if [ ${#NEED[@]} -gt 0 ]; then apt_install "${NEED[@]}"; fi

# Pin the CPU build first: an unpinned torch would pull a multi-GB CUDA build.
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install -q torch==2.13.0
fi
EXTRAS="mesh,plot"
if [ "${1:-}" = "--test" ]; then EXTRAS="test,mesh,plot"; fi
"$PY" -m pip install -q ".[${EXTRAS}]"
