"""The store's CPU kernel: bfloat16 rows times float32 queries (csrc/bf16_products.c).

Torch's bfloat16 kernels, on a CPU without bfloat16 instructions, convert every element on
the way, and widening the rows to float32 first writes them out again. This kernel widens
each row chunk in registers, reads rows by index without gathering them first, and reads
memory once for all queries (the C file says how). `store._bf16_products` uses it on CPUs
without bfloat16 instructions.

It is built and cached by `cbuild` (the system's C compiler, on first use); where it
cannot be built, `products` returns None once a warning has said why, and the store keeps
torch's way. ``LSVDB_SCAN_KERNEL=0`` turns it off.
"""

from __future__ import annotations

import ctypes
import logging
import threading

import numpy as np

from lang_splat_vdb import cbuild

log = logging.getLogger(__name__)

_lock = threading.Lock()
_loaded: list = []  # [(function, SIMD lanes)] once built and loaded, [(None, 0)] once that failed


def _kernel():
    """The C function, built and loaded on first use; None where that is off or failed."""
    if _loaded:
        return _loaded[0][0]
    with _lock:
        if _loaded:
            return _loaded[0][0]
        fn, lanes = None, 0
        lib = cbuild.load("bf16_products", "LSVDB_SCAN_KERNEL", log, "the store's scan kernel",
                          "the store scores rows with torch")
        if lib is not None:
            fn = lib.lsvdb_bf16_products
            fn.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64,
                           ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p]
            fn.restype = None
            lanes = int(lib.lsvdb_bf16_products_simd())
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
