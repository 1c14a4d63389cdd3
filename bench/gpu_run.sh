#!/usr/bin/env bash
# One run on a fresh GPU machine: build gsplat 1.4.0's CUDA code and our contributors kernel,
# run tests/gpu, run bench/bench_contributors_gpu.py. Everything lands in $OUT (default
# bench/results): run.log (all output), contributors_gpu.json, and gsplat's built extension
# split in parts (gsplat_cuda.so.part-*) so that a later run can skip its build.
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
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
[ -d .devsite/gsplat ] && export PYTHONPATH="$PWD/.devsite:$PYTHONPATH"
export LSVDB_CUDA_CACHE=${LSVDB_CUDA_CACHE:-/tmp/lsvdb_cuda_cache}
step() { echo; echo "=== $* ($(date +%T))"; }

step "machine"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv
nvcc --version | tail -1
python -c "import torch, sys; print('python', sys.version.split()[0], 'torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0))"
python -c "import gsplat; print('gsplat', gsplat.__version__, gsplat.__file__)"

step "build gsplat (forward kernels) + contributors kernel, in parallel"
PRE=.devsite/prebuilt
if ls $PRE/gsplat_fwd.so.part-* >/dev/null 2>&1; then
  cat $PRE/gsplat_fwd.so.part-* > /tmp/gsplat_fwd.so
  export GSPLAT_PREBUILT_SO=/tmp/gsplat_fwd.so
  echo "using the prebuilt gsplat forward extension from $PRE"
else
  ( time python bench/bench_contributors_gpu.py --build-gsplat-fwd /tmp/gsplat_fwd_build ) > /tmp/gsplat_build.log 2>&1 &
  GS_PID=$!
fi
( time python bench/bench_contributors_gpu.py --build-only --fast-variant ) 2>&1 | grep -v "warning #\|^ *^\|^$\|Remark" | tail -30
if [ -z "${GSPLAT_PREBUILT_SO:-}" ]; then
  wait $GS_PID; echo "gsplat forward build exit $?"
  grep -v "warning #\|^ *^\|^$\|Remark\|annotation is ignored\|parsed as an identifier\|module" /tmp/gsplat_build.log | tail -20
  if [ -f /tmp/gsplat_fwd_build/gsplat_fwd.so ]; then
    export GSPLAT_PREBUILT_SO=/tmp/gsplat_fwd_build/gsplat_fwd.so
    ls -la $GSPLAT_PREBUILT_SO
    split -b 15M -d $GSPLAT_PREBUILT_SO "$OUT/gsplat_fwd.so.part-"
  else
    echo "forward-only build failed: falling back to gsplat's full JIT build"
    ( time python -c "from gsplat.cuda._backend import _C; assert _C is not None; print('gsplat full ext ok')" ) 2>&1 | grep -v "warning #\|^ *^\|^$\|Remark\|annotation is ignored\|parsed as an identifier\|module" | tail -20
  fi
fi
python -c "
import os, sys; sys.path.insert(0, 'bench'); import bench_contributors_gpu as b; b.use_prebuilt_gsplat()
import torch, gsplat
from gsplat.cuda._backend import _C; print('gsplat backend module:', _C)"

step "tests/gpu"
timeout 300 python -m pytest tests/gpu -rfEs -p no:cacheprovider 2>&1 | tail -40

step "benchmark"
timeout 400 python bench/bench_contributors_gpu.py --fast-variant --out "$OUT/contributors_gpu.json" "$@"
step "done"
