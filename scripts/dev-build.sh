#!/usr/bin/env bash
# Developer build: compiles sne._core into BUILD_DIR (default build/) and copies
# the module into sne/ so `python -m pytest` works from the checkout.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_DIR=${1:-build}
if [ ! -f "$BUILD_DIR/build.ninja" ]; then
  cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release \
    -Dpybind11_DIR="$(python -c 'import pybind11; print(pybind11.get_cmake_dir())')" >/dev/null
fi
cmake --build "$BUILD_DIR"
