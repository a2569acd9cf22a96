#!/usr/bin/env bash
# The GPU check, prepared to the minute (issue 15, point 4): on a CUDA machine, within about 8 minutes,
#   1. `smv2d bench stereomv2d-s-r50 --device cuda` at the paper's 1408x512, fp32: per-module latency, the
#      paper's FPS definitions (full pipeline; 3D stage from given 2D proposals), the MV2D (query=mono) and
#      RoI-centre variants, and the peak training-step memory of each (Table VII's measure);
#   2. `smv2d bench stereomv2d-s-r50 --full-size --device cuda --train-iters 20`: 20 training iterations of the
#      paper preset on a 1600x900 synthetic world (it/s, peak memory) and an eval of 2 samples;
# then writes reports/bench_gpu.md with the card's name. Run it from the repository root after `make setup`:
#   bash scripts/gpu_check.sh
# The environment variables below shrink it for the CPU-path test (tests/test_gpu_check.py); their defaults
# are the real check. SMV2D_GPU_CHECK_SET: space-separated config overrides given to both commands (sizes, for
# the test; none by default).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${SMV2D_BIN:-.venv/bin}
DEVICE=${SMV2D_GPU_CHECK_DEVICE:-cuda}
SIZE=${SMV2D_GPU_CHECK_SIZE:-1408x512}
ITERS=${SMV2D_GPU_CHECK_ITERS:-20}
TRAIN_ITERS=${SMV2D_GPU_CHECK_TRAIN_ITERS:-20}
ROIS=${SMV2D_GPU_CHECK_ROIS:-300}
OUT=${SMV2D_GPU_CHECK_OUT:-reports}
WORK=${SMV2D_GPU_CHECK_WORK:-work_dirs/gpu_check}
SETS=()
for override in ${SMV2D_GPU_CHECK_SET:-}; do SETS+=(--set "$override"); done
mkdir -p "$OUT/bench_gpu"
start=$(date +%s)
"$BIN/smv2d" bench stereomv2d-s-r50 --device "$DEVICE" --image-size "$SIZE" --iters "$ITERS" --warmup 2 \
    --rois "$ROIS" --no-sweep --out "$OUT/bench_gpu" ${SETS[@]+"${SETS[@]}"}
"$BIN/smv2d" bench stereomv2d-s-r50 --full-size --device "$DEVICE" --image-size "$SIZE" \
    --train-iters "$TRAIN_ITERS" --out "$OUT/bench_gpu" --work-dir "$WORK" ${SETS[@]+"${SETS[@]}"}
"$BIN/python" -m smv2d.bench.gpu_report "$OUT/bench_gpu" "$OUT/bench_gpu.md" "$DEVICE" "$(( $(date +%s) - start ))"
