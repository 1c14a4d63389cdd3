#!/usr/bin/env bash
# One run on a fresh GPU machine: build gsplat 1.4.0's CUDA code and our contributors kernel,
# run tests/gpu, run bench/bench_contributors_gpu.py. Everything lands in $OUT (default
# bench/results): run.log (all output), contributors_gpu.json, and gsplat's built extension
# split in parts (gsplat_cuda.so.part-*: copy them to .devsite/prebuilt/) so that a later run
# can skip its build.
#
#   bash bench/gpu_run.sh                 # on a machine with CUDA, torch, nvcc, ninja
#
# gsplat: used from the environment, or from .devsite/gsplat (a copy of the installed
# package, carried to machines without network). If .devsite/prebuilt/gsplat_cuda.so.part-*
# exist (from an earlier run on the same image), they are joined and loaded instead of
# building gsplat again.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-bench/results}
mkdir -p "$OUT"
LOG="$OUT/run.log"
exec > >(tee -a "$LOG") 2>&1
export PYTHONUNBUFFERED=1
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
export MAX_JOBS=${MAX_JOBS:-$(nproc)}
export LSVDB_CUDA_CACHE=${LSVDB_CUDA_CACHE:-/tmp/lsvdb_cuda_cache}
step() { echo; echo "=== $* ($(date +%T))"; }

step "machine"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv
nvcc --version | tail -1
python -c "import torch, sys; print('python', sys.version.split()[0], 'torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0))"
python -c "import gsplat; print('gsplat', gsplat.__version__, gsplat.__file__)"

step "build gsplat (training kernels) + contributors kernel, in parallel"
. bench/device/env.sh   # joins .devsite/prebuilt/gsplat_cuda.so.part-* if there, and loads it in every process
if [ -z "${GSPLAT_PREBUILT_SO:-}" ]; then
  ( time python bench/device/build_gsplat.py --out "$OUT" ) > /tmp/gsplat_build.log 2>&1 &
  GS_PID=$!
else
  echo "using the prebuilt gsplat extension $GSPLAT_PREBUILT_SO"
fi
( time python bench/bench_contributors_gpu.py --build-only --fast-variant ) 2>&1 | grep -v "warning #\|^ *^\|^$\|Remark" | tail -30
if [ -z "${GSPLAT_PREBUILT_SO:-}" ]; then
  wait $GS_PID; echo "gsplat build exit $?"
  grep -v "warning #\|^ *^\|^$\|Remark\|annotation is ignored\|parsed as an identifier\|module" /tmp/gsplat_build.log | tail -20
  if [ -f /tmp/gsplat_cuda_build/gsplat_cuda.so ]; then
    export GSPLAT_PREBUILT_SO=/tmp/gsplat_cuda_build/gsplat_cuda.so
    cp bench/device/sitecustomize.py /tmp/site/sitecustomize.py
  else
    echo "gsplat kernel build failed: gsplat will JIT-build itself on first use"
  fi
fi
python -c "import torch, gsplat; from gsplat.cuda._backend import _C; print('gsplat backend module:', _C)"

step "tests/gpu"
timeout 300 python -m pytest tests/gpu -rfEs -p no:cacheprovider 2>&1 | tail -40

step "benchmark"
timeout 400 python bench/bench_contributors_gpu.py --fast-variant --out "$OUT/contributors_gpu.json" "$@"
step "done"
