#!/usr/bin/env bash
# One prepared GPU check (under 8 minutes on an H100). Run from the repository root, with the wheels that
# profiling/gpu_wheels.sh prepared in .whl/ (installed offline into $SITE; none needed where the packages are there):
#   OUT=/some/dir bash profiling/gpu_check.sh
# Writes to $OUT: gpu.txt (card, versions), gpu_tests.txt (the CUDA tests), efficiency_small/ and
# efficiency_full/ (the efficiency table on CUDA: `small` in float32, `full` with random weights in
# bfloat16 when the card has >= 40 GiB), bench_pruners.md (the pruner benchmark on CUDA).
set -uo pipefail
OUT=${OUT:-outputs/gpu_check}
# a dry run of the mechanics on a CPU: profiling/gpu_dry_run.sh (DEVICE=cpu, tiny presets, fewer repeats)
DEVICE=${DEVICE:-cuda} SMALL=${SMALL:-small} FULL=${FULL:-full}
LAYERS_SMALL=${LAYERS_SMALL:-[2,5,9]} LAYERS_FULL=${LAYERS_FULL:-[2,6,15]}
REPEATS_SMALL=${REPEATS_SMALL:-10} REPEATS_FULL=${REPEATS_FULL:-5}  # timed steps per method (the dry run: fewer)
BENCH_ARGS=${BENCH_ARGS:---repeats 20 --naive-limit-s 10}  # profiling/bench_pruners.py's (the dry run: one budget)
mkdir -p "$OUT"
export WANDB_MODE=disabled PYGLET_HEADLESS=true
SITE=${SITE:-/tmp/stprune-site}
if ls .whl/*.whl >/dev/null 2>&1; then  # the packages the image lacks (Hydra, fvcore, MiniWorld), offline
  python -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" .whl/*.whl \
    || { echo "installing the carried wheels failed" | tee -a "$OUT/log.txt"; exit 1; }
fi
export PYTHONPATH="$SITE:$PWD${PYTHONPATH:+:$PYTHONPATH}"  # the project itself is used from the checkout
step() { echo "== $1 ($(date +%T))" | tee -a "$OUT/log.txt"; }
FAILED=0
run() { timeout "$1" "${@:2}" >>"$OUT/log.txt" 2>&1 || { echo "   exit $? (see log.txt)" | tee -a "$OUT/log.txt"; FAILED=1; }; }

step "card"
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python -c "import torch, transformers; print('torch', torch.__version__, 'cuda', torch.version.cuda, '| transformers', transformers.__version__)"; } >"$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"

FRAMES=miniworld
python -c "from eval.envs.miniworld import MiniWorldVLN, load_miniworld; MiniWorldVLN(image_size=32).reset(load_miniworld('val_unseen', 1)[0])" \
  >/dev/null 2>&1 || FRAMES=random
echo "frames: $FRAMES" | tee -a "$OUT/gpu.txt"

step "CUDA tests"
timeout 120 python -m pytest -q -m gpu -p no:cacheprovider tests/test_dtypes.py tests/test_timers.py >"$OUT/gpu_tests.txt" 2>&1 \
  || [ "$DEVICE" = cpu ] || FAILED=1  # on a CPU every test here skips (pytest exits 5: none ran)
tail -3 "$OUT/gpu_tests.txt"

step "efficiency table, small preset, float32"
run 150 python profiling/run.py model.preset=$SMALL model.device=$DEVICE model.dtype=float32 \
  "pruners=[none,ours,sparsevlm,divprune,vispruner,fastv]" "pruner_args.sparsevlm.layers=$LAYERS_SMALL" \
  frames=$FRAMES repeats=$REPEATS_SMALL warmup=2 out_dir="$OUT/efficiency_small"
cat "$OUT/efficiency_small/efficiency.md" 2>/dev/null

MEM=$(python -c "import torch; print(torch.cuda.get_device_properties(0).total_memory // 2**30 if torch.cuda.is_available() else 64)")
if [ "$MEM" -ge 40 ]; then
  step "efficiency table, full preset (random weights), bfloat16"
  run 210 python profiling/run.py model.preset=$FULL model.device=$DEVICE model.dtype=bfloat16 \
    "pruners=[none,ours,sparsevlm,divprune,vispruner]" "pruner_args.sparsevlm.layers=$LAYERS_FULL" \
    frames=$FRAMES repeats=$REPEATS_FULL warmup=1 out_dir="$OUT/efficiency_full"
  cat "$OUT/efficiency_full/efficiency.md" 2>/dev/null
fi

step "pruner benchmark on CUDA"
timeout 90 python profiling/bench_pruners.py --device "$DEVICE" $BENCH_ARGS >"$OUT/bench_pruners.md" \
  2>>"$OUT/log.txt" || FAILED=1
cat "$OUT/bench_pruners.md"
step "done (failed steps: $FAILED)"
exit "$FAILED"
