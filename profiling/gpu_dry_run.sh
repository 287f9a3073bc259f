#!/usr/bin/env bash
# The GPU check's flow on a CPU, before any GPU time is spent: a fresh virtual environment with the GPU image's
# versions where pip has them (transformers 5.17 and the image's other packages from PyPI; torch 2.13's CPU build,
# since 2.11's is not on PyPI), the wheels of profiling/gpu_wheels.sh installed offline exactly as on the GPU box,
# then profiling/gpu_check.sh with DEVICE=cpu and tiny presets. Exits non-zero when a step fails.
#   bash profiling/gpu_wheels.sh && bash profiling/gpu_dry_run.sh      # about 5 minutes on 2 cores
set -euo pipefail
cd "$(dirname "$0")/.."
ls .whl/*.whl >/dev/null 2>&1 || { echo "no wheels in .whl/: run profiling/gpu_wheels.sh first"; exit 1; }
VENV=${VENV:-$(mktemp -d)/gpu-image}
OUT=${OUT:-outputs/gpu_dry_run}
python3 -m venv "$VENV"
"$VENV/bin/python" -m pip install -q torch==2.13.0
# what the image holds and the project reads (KINDS.md of the device tool lists the image's packages)
"$VENV/bin/python" -m pip install -q "transformers==5.17.0" numpy scipy matplotlib pillow safetensors tokenizers \
  pyyaml tqdm httpx pytest typing-extensions cloudpickle tabulate portalocker
rm -rf "$OUT"
PATH="$VENV/bin:$PATH" OUT="$OUT" SITE="$VENV/carried" DEVICE=cpu SMALL=tiny FULL=tiny \
  LAYERS_SMALL="[0,1,2]" LAYERS_FULL="[0,1,2]" REPEATS_SMALL=2 REPEATS_FULL=1 \
  BENCH_ARGS="--repeats 2 --naive-limit-s 1 --keeps 72 --max-call-s 1" bash profiling/gpu_check.sh
for f in gpu.txt efficiency_small/efficiency.md efficiency_full/efficiency.md bench_pruners.md; do
  [ -s "$OUT/$f" ] || { echo "missing $OUT/$f"; exit 1; }
done
echo "dry run passed: $OUT"
