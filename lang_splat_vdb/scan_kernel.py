"""The store's CPU kernel: bfloat16 rows times float32 queries (csrc/bf16_products.c).

Torch's bfloat16 kernels, on a CPU without bfloat16 instructions, convert every element on
the way, and widening the rows to float32 first writes them out again. This kernel widens
each row chunk in registers, reads rows by index without gathering them first, and reads
memory once for all queries (the C file says how). `store._bf16_products` uses it on CPUs
without bfloat16 instructions.

The C file is compiled on first use with the system's C compiler (``$CC``, else cc, gcc or
clang), with AVX2 and FMA where /proc/cpuinfo lists them, and the library is cached in
``$LSVDB_KERNEL_CACHE`` (default ``~/.cache/lang_splat_vdb/kernels``) under a name that
hashes the source, the flags and the compiler, so a changed file or machine never loads a
stale one. Where it cannot be built (no compiler, a failed build), `products` returns None
once a warning has said why, and the store keeps torch's way. ``LSVDB_SCAN_KERNEL=0`` turns
it off.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

SOURCE = Path(__file__).parent / "csrc" / "bf16_products.c"
_lock = threading.Lock()
_loaded: list = []  # [(function, SIMD lanes)] once built and loaded, [(None, 0)] once that failed


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The instruction-set flags /proc/cpuinfo lists for this CPU; empty where it cannot
    be read."""
    try:
        return frozenset(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        return frozenset()


def _compiler() -> str | None:
    for name in ([os.environ["CC"]] if os.environ.get("CC") else []) + ["cc", "gcc", "clang"]:
        path = shutil.which(name)
        if path:
            return path
    return None


def _flags() -> list[str]:
    flags = ["-O3", "-std=c11", "-shared", "-fPIC"]
    if platform.machine() in ("x86_64", "AMD64") and {"avx2", "fma"} <= cpu_flags():
        flags += ["-mavx2", "-mfma"]
    return flags


def _cache_dir() -> Path:
    root = os.environ.get("LSVDB_KERNEL_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "lang_splat_vdb" / "kernels"


def _build(cc: str, flags: list[str]) -> Path:
    """The compiled library, from the cache or compiled now (into a temporary name, then
    renamed: processes that build at once never load a half-written file)."""
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout
    key = hashlib.sha256("\0".join([SOURCE.read_text(), cc, version, *flags]).encode()).hexdigest()[:16]
    folder = _cache_dir()
    lib = folder / f"bf16_products-{key}.so"
    if lib.is_file():
        return lib
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".so.part")
    os.close(fd)
    try:
        done = subprocess.run([cc, *flags, "-o", tmp, str(SOURCE)], capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"{cc} {' '.join(flags)} failed ({done.returncode}): {done.stderr[-1500:]}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


def _kernel():
    """The C function, built and loaded on first use; None where that is off or failed."""
    if _loaded:
        return _loaded[0][0]
    with _lock:
        if _loaded:
            return _loaded[0][0]
        fn, lanes = None, 0
        if os.environ.get("LSVDB_SCAN_KERNEL", "1") == "0":
            log.info("LSVDB_SCAN_KERNEL=0: the store scores rows with torch")
        elif (cc := _compiler()) is None:
            log.warning("no C compiler (cc, gcc or clang; or $CC) found: the store scores rows with torch, "
                        "which is slower on this CPU; install one for the store's scan kernel")
        else:
            try:
                lib = ctypes.CDLL(str(_build(cc, _flags())))
                fn = lib.lsvdb_bf16_products
                fn.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64,
                               ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p]
                fn.restype = None
                lanes = int(lib.lsvdb_bf16_products_simd())
            except (OSError, RuntimeError) as err:
                log.warning("the store's scan kernel did not build (%s); it scores rows with torch instead "
                            "(LSVDB_KERNEL_CACHE picks the folder it is built in, LSVDB_SCAN_KERNEL=0 skips it)", err)
                fn, lanes = None, 0
        _loaded.append((fn, lanes))
        return fn


def available() -> bool:
    """Whether `products` runs the kernel here (builds it on the first call)."""
    return _kernel() is not None


def simd_lanes() -> int:
    """Floats per vector step of the built kernel: 8 with AVX2, 1 for the portable loops;
    0 where there is none."""
    _kernel()
    return _loaded[0][1]


def products(rows, Q: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray | None:
    """rows [R, D] bfloat16 (a torch tensor, rows contiguous) . Q [M, D] float32 ->
    [len(idx) or R, M] float32, the rows widened exactly and the sums in float32; with idx
    (int64 row numbers) only those rows, in that order. None where the kernel is not
    available (the caller then computes them its own way).

    Raises ValueError for shapes or dtypes that do not fit and for row numbers outside
    [0, R): the C code would read out of bounds.
    """
    import torch

    fn = _kernel()
    if fn is None:
        return None
    if rows.dtype != torch.bfloat16 or rows.dim() != 2 or (rows.shape[0] > 1 and rows.stride(1) != 1):
        raise ValueError(f"rows must be a [R, D] bfloat16 tensor with contiguous rows, got {rows.dtype} "
                         f"{tuple(rows.shape)} strides {rows.stride()}")
    Q = np.ascontiguousarray(Q, np.float32)
    if Q.ndim != 2 or Q.shape[1] != rows.shape[1]:
        raise ValueError(f"Q must be [M, {rows.shape[1]}] like the rows, got {Q.shape}")
    n = rows.shape[0]
    if idx is not None:
        idx = np.ascontiguousarray(idx, np.int64)
        if idx.ndim != 1:
            raise ValueError(f"idx must be one row number per output row, got shape {idx.shape}")
        if len(idx) and (int(idx.min()) < 0 or int(idx.max()) >= n):
            raise ValueError(f"row numbers must be in [0, {n}), got {int(idx.min())}..{int(idx.max())}")
        n = len(idx)
    out = np.empty((n, Q.shape[0]), np.float32)
    if n and Q.shape[0]:
        fn(rows.data_ptr(), rows.stride(0), None if idx is None else idx.ctypes.data, n,
           Q.ctypes.data, Q.shape[0], Q.shape[1], out.ctypes.data)
    return out
