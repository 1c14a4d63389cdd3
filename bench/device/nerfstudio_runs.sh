#!/usr/bin/env bash
# The GPU acceptance runs that need nerfstudio (#7), in one go on a GPU machine:
# the viewer panel's query -> frame latency at 1M Gaussians, and splatfacto vs langsplat-vdb
# (eval PSNR, training time per step). Results land in $OUT. Builds gsplat's training kernels
# first unless .devsite/prebuilt holds them (bench/device/build_gsplat.py).
#   . bench/device/env.sh sem ns; bash bench/device/nerfstudio_runs.sh
set -uo pipefail
OUT=${OUT:-bench/results}
mkdir -p "$OUT"
python3 -c "import cv2, nerfstudio.models.splatfacto, viser, qdrant_edge, open_clip" || { echo "missing packages"; exit 3; }
if [ -z "${GSPLAT_PREBUILT_SO:-}" ]; then  # built by an earlier call on this machine, else now
  [ -f /tmp/gsplat_cuda_build/gsplat_cuda.so ] || MAX_JOBS=14 python3 bench/device/build_gsplat.py --out /tmp/gsplat_parts 2>&1 \
    | grep -v "warning #\|^ *^\|^$\|Remark\|annotation is ignored\|parsed as an identifier" | tail -3
  export GSPLAT_PREBUILT_SO=/tmp/gsplat_cuda_build/gsplat_cuda.so
  cp bench/device/sitecustomize.py /tmp/site/sitecustomize.py
fi
python3 -c "import gsplat, torch; from gsplat.cuda._backend import _C; print('gsplat backend', _C)"
# Time limits per step (seconds) so that one slow step leaves the other's result: VIEWER_S, METHOD_S.
timeout "${VIEWER_S:-200}" python3 bench/bench_viewer_latency.py --n 1000000 --device cuda --threads 8 \
  --out "$OUT/viewer_latency_gpu.json" 2>&1 | grep -v Warning | tee "$OUT/viewer_latency_gpu.log" | tail -25
timeout "${METHOD_S:-300}" python3 bench/bench_method_vs_splatfacto.py --steps "${METHOD_STEPS:-3000}" \
  --out "$OUT/method_vs_splatfacto.json" 2>&1 | tee "$OUT/method_vs_splatfacto.log" | grep "^{\|^scene\|Error\|error\|\"" | tail -30
