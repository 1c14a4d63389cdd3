"""localize's CPU kernel: a hashed voxel grid for the k-th nearest neighbour distances
behind the derived radius and for the connected components of occupied voxels
(csrc/voxel_grid.c).

`localize.neighbourhood_radius` and `localize.grid_components` call it where it builds and
keep their SciPy way (a k-d tree; sorted keys and scipy's connected_components) elsewhere;
both ways give the same distances and the same labels (tests/test_voxel_kernel.py). Built and
cached by `cbuild` (the system's C compiler, on first use). ``LSVDB_GRID_KERNEL=0`` turns
it off.
"""

from __future__ import annotations

import ctypes
import logging
import threading

import numpy as np

from lang_splat_vdb import cbuild

log = logging.getLogger(__name__)

_lock = threading.Lock()
_loaded: list = []  # [library] once built and loaded, [None] once that failed
MAX_K = 64  # the C code's neighbour buffer
MAX_POINTS = 2**31 - 1  # it numbers points and cells with 32-bit integers; SciPy takes more


def _library():
    if _loaded:
        return _loaded[0]
    with _lock:
        if _loaded:
            return _loaded[0]
        lib = cbuild.load("voxel_grid", "LSVDB_GRID_KERNEL", log, "localize's voxel-grid kernel",
                          "localize clusters with SciPy", libs=("-lm",))
        if lib is not None:
            p = ctypes.c_void_p
            lib.lsvdb_kth_distances.argtypes = [p, ctypes.c_int64, p, ctypes.c_int64, ctypes.c_int, p]
            lib.lsvdb_kth_distances.restype = ctypes.c_int
            lib.lsvdb_grid_components.argtypes = [p, ctypes.c_int64, p, ctypes.c_int64, p]
            lib.lsvdb_grid_components.restype = ctypes.c_int64
        _loaded.append(lib)
        return lib


def available() -> bool:
    """Whether the kernel runs here (builds it on the first call)."""
    return _library() is not None


def kth_distances(xyz: np.ndarray, probe: np.ndarray, k: int) -> np.ndarray | None:
    """[P] distance from each point xyz[probe[i]] to its k-th nearest point of xyz [M, 3]
    (itself first, at distance 0): what `cKDTree(xyz).query(xyz[probe], k)[0][:, -1]`
    gives. 1 <= k <= min(M, MAX_K). None where the kernel is not available (or M >=
    MAX_POINTS)."""
    lib = _library()
    if lib is None or len(xyz) >= MAX_POINTS:
        return None
    xyz = np.ascontiguousarray(xyz, np.float64)
    probe = np.ascontiguousarray(probe, np.int64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be [M, 3], got {xyz.shape}")
    if not np.isfinite(xyz).all():
        raise ValueError("xyz has NaN or inf coordinates; drop those points first")
    if not 1 <= k <= min(len(xyz), MAX_K):
        raise ValueError(f"k must be in [1, {min(len(xyz), MAX_K)}] for {len(xyz)} points, got {k}")
    if len(probe) and (int(probe.min()) < 0 or int(probe.max()) >= len(xyz)):
        raise ValueError(f"probe point numbers must be in [0, {len(xyz)}), got {int(probe.min())}..{int(probe.max())}")
    out = np.empty(len(probe), np.float64)
    if lib.lsvdb_kth_distances(xyz.ctypes.data, len(xyz), probe.ctypes.data, len(probe), k, out.ctypes.data) != 0:
        raise MemoryError(f"the voxel-grid kernel ran out of memory for {len(xyz)} points")
    return out


def components(keys: np.ndarray, steps: np.ndarray) -> np.ndarray | None:
    """[M] component label of each point, from its packed voxel key (int64 >= 0) and the key
    steps of half the touching neighbours (`localize.grid_components` packs both): voxels
    whose keys differ by a step touch. Components are numbered by their smallest key, as
    scipy numbers those of the sorted unique keys. None where the kernel is not available
    (or M >= MAX_POINTS)."""
    lib = _library()
    if lib is None or len(keys) >= MAX_POINTS:
        return None
    keys = np.ascontiguousarray(keys, np.int64)
    steps = np.ascontiguousarray(steps, np.int64)
    if (len(keys) and int(keys.min()) < 0) or (len(steps) and int(steps.min()) < 0):
        raise ValueError("voxel keys and key steps must be >= 0 (localize.grid_components packs them so)")
    labels = np.empty(len(keys), np.int64)
    if lib.lsvdb_grid_components(keys.ctypes.data, len(keys), steps.ctypes.data, len(steps), labels.ctypes.data) < 0:
        raise MemoryError(f"the voxel-grid kernel ran out of memory for {len(keys)} points")
    return labels
