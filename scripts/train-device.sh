#!/usr/bin/env bash
# Train the strongest shippable model that fits in about 10 minutes on a GPU machine.
#
#   bash scripts/train-device.sh [extra `sne train` options]
#
# Environment (all optional):
#   CONFIG   training recipe (default configs/device.toml: the shipped architecture, batch 128)
#   DEVICE   torch device (default cuda)
#   MINUTES  training time limit; the run stops cleanly with a resumable checkpoint (default 9)
#   OUT      results go to $OUT/device-run (default runs/device): last.pt (resumable on the CPU with
#            `sne train --resume`), best.pt / model.pt (model only), log.csv, training.png
#   MESHES   mesh folder; unset: shared/data/meshes or ../shared/data/meshes if present;
#            set but empty: analytic shapes only
#   INIT     starting weights (default sne/weights/default.pt; empty: random init)
#   THREADS  torch CPU threads
# CPU dry run (what tests/test_train.py runs):
#   CONFIG=configs/tiny-test.toml DEVICE=cpu MESHES= INIT= OUT=/tmp/x bash scripts/train-device.sh --epochs 1
set -euo pipefail
cd "$(dirname "$0")/.."
CONFIG=${CONFIG:-configs/device.toml}
DEVICE=${DEVICE:-cuda}
MINUTES=${MINUTES:-9}
RUN_DIR=${OUT:+$OUT/device-run}
RUN_DIR=${RUN_DIR:-runs/device}
INIT=${INIT-sne/weights/default.pt}
if [ -z "${MESHES+set}" ]; then
  MESHES=
  for d in shared/data/meshes ../shared/data/meshes; do
    if [ -d "$d" ]; then MESHES=$d; break; fi
  done
fi
PY=${PYTHON:-python}
if ! "$PY" -c "import sne._core" 2>/dev/null; then
  echo "train-device: building sne._core" >&2
  bash scripts/dev-build.sh >&2
  cp build/_core*.so sne/ 2>/dev/null || true
fi
if [ "$DEVICE" != cpu ]; then
  "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 'train-device: torch sees no CUDA device')"
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader >&2 || true
fi
mkdir -p "$RUN_DIR"
args=(--config "$CONFIG" --out "$RUN_DIR" --device "$DEVICE" --time-limit "$MINUTES" --quiet)
if [ -n "$MESHES" ]; then args+=(--meshes "$MESHES"); fi
if [ -n "$INIT" ]; then args+=(--init-weights "$INIT"); fi
if [ -n "${THREADS:-}" ]; then args+=(--threads "$THREADS"); fi
echo "train-device: $PY -m sne train ${args[*]} $*" >&2
"$PY" -m sne train "${args[@]}" "$@"
