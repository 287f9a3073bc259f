#!/usr/bin/env bash
# The GPU variant of `python tools/train_zoo.py` (the model-zoo agent): one call, under 10 minutes on a
# 1-GPU box with >= 8 CPU cores (installs nothing). Run from the repository root:
#   OUT=/some/dir bash tools/train_zoo_gpu.sh [more train_zoo overrides]
# Same data, curriculum and number of sample passes as the CPU recipe (conf/train_zoo.yaml): batches 4x as
# large (lr x2), a quarter of the DAgger updates, rollouts and held-out checks in one CPU process per core
# but two. Writes the checkpoint to $OUT/zoo and the log to $OUT/train_zoo_gpu.log.
set -euo pipefail
OUT=${OUT:-outputs/zoo_gpu}
DEVICE=${DEVICE:-cuda}   # a dry run of the mechanics on a CPU: DEVICE=cpu bash tools/train_zoo_gpu.sh dagger_rounds=1 ...
mkdir -p "$OUT"
export PYGLET_HEADLESS=true WANDB_MODE=offline
WORKERS=$(( $(nproc) > 3 ? $(nproc) - 2 : 1 ))
python tools/train_zoo.py out="$OUT/zoo" device="$DEVICE" workers="$WORKERS" update_procs=1 batch_size=256 lr=2e-3 \
  dagger_steps=106 max_minutes=8 "$@" 2>&1 | grep -v "num_samples" | tee "$OUT/train_zoo_gpu.log"
