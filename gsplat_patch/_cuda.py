"""Build, load and call the CUDA contributors kernel (gsplat_patch/cuda/contributors.cu).

The extension is built on first use with torch's C++ extension tools (nvcc + ninja) and
cached, so later processes only load it. An ahead-of-time build, if the package was
installed with one, is used first (module ``gsplat_patch._contributors_C``).

Cache folder: ``$LSVDB_CUDA_CACHE`` if set, else ``~/.cache/lang_splat_vdb/cuda``, one
subfolder per torch and CUDA version so that two environments never share a binary.
``LSVDB_DISABLE_CUDA=1`` makes `available()` return False (forces the torch path).

On a machine without CUDA, `available()` returns False without trying to build, and it
never raises: `gsplat_patch.contributors` then uses the torch implementation.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import torch

_SOURCES = ("contributors.cpp", "contributors.cu")
_NAME = "lsvdb_contributors"
MAX_K = 64
MAX_TILE_SIZE = 16  # one thread per pixel, 16 x 16 threads a block; registers bound K <= 64

_lock = threading.Lock()
_module = None
_load_error: BaseException | None = None


def _cache_dir() -> Path:
    root = os.environ.get("LSVDB_CUDA_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "lang_splat_vdb" / "cuda"
    tag = f"torch{torch.__version__.replace('+', '_')}-cuda{torch.version.cuda}"
    return base / tag


def _load():
    """The compiled module, building it if needed; raises what the build raised."""
    global _module, _load_error
    if _module is not None:
        return _module
    if _load_error is not None:
        raise _load_error
    with _lock:
        if _module is not None:
            return _module
        try:
            try:
                from gsplat_patch import _contributors_C as module  # ahead-of-time build
            except ImportError:
                from torch.utils.cpp_extension import load

                src = Path(__file__).parent / "cuda"
                build = _cache_dir()
                build.mkdir(parents=True, exist_ok=True)
                module = load(
                    name=_NAME,
                    sources=[str(src / s) for s in _SOURCES],
                    build_directory=str(build),
                    extra_cflags=["-O3"],
                    # No --use_fast_math: the kernel's exp must round like torch.exp so that
                    # the 1/255 and 1e-4 cut-offs agree with the torch path.
                    extra_cuda_cflags=["-O3", "-lineinfo"],
                    verbose=os.environ.get("LSVDB_CUDA_VERBOSE", "0") == "1",
                )
            _module = module
            return module
        except BaseException as err:  # remembered so a failed build is not retried per call
            _load_error = err
            raise


def available() -> bool:
    """True when CUDA is usable here and the contributors extension builds and loads.

    Never raises. Without CUDA (or with LSVDB_DISABLE_CUDA=1) it returns False at once,
    without a build attempt. The first True call on a machine may take a minute (the build).
    """
    try:
        if os.environ.get("LSVDB_DISABLE_CUDA", "0") == "1":
            return False
        if not torch.cuda.is_available():
            return False
        _load()
        return True
    except Exception:
        return False


def load_error() -> BaseException | None:
    """Why the extension failed to build or load, if it did (for messages and logs)."""
    return _load_error


def contributors_fwd(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    isect_offsets: torch.Tensor,
    flatten_ids: torch.Tensor,
    width: int,
    height: int,
    tile_size: int,
    K: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel top-K contributors on the GPU, from gsplat's projection and tile meta.

    Args:
        means2d: [C, N, 2] float32 projected centres in pixels (gsplat meta, packed=False).
        conics: [C, N, 3] float32 (a, b, c) of the inverse 2D covariance.
        opacities: [C, N] float32 (after any antialiasing compensation, as gsplat's meta).
        isect_offsets: [C, tile_h, tile_w] int32 start of each tile's list in flatten_ids.
        flatten_ids: [M] int32 indices into the flattened C * N Gaussians, sorted by
            (camera, tile, depth).
        width, height: image size in pixels.
        tile_size: tile edge in pixels (gsplat's default 16; at most 16 here).
        K: contributors kept per pixel, 1..64.
    Returns:
        ids: [C, H, W, K] int64 Gaussian index 0..N-1, -1 where fewer than K contribute.
        weights: [C, H, W, K] float32 w = alpha * T, sorted descending, 0 where id is -1.
    """
    if not 1 <= int(K) <= MAX_K:
        raise ValueError(f"K must be between 1 and {MAX_K} for the CUDA kernel, got {K}; "
                         f"use the torch path (gsplat_patch.contributors on CPU) for larger K")
    if not 1 <= int(tile_size) <= MAX_TILE_SIZE:
        raise ValueError(f"tile_size must be between 1 and {MAX_TILE_SIZE} for the CUDA kernel, "
                         f"got {tile_size}; render with gsplat's default tile_size=16")
    if means2d.dim() != 3 or means2d.shape[-1] != 2:
        raise ValueError(f"means2d must be [C, N, 2] (gsplat meta with packed=False), got "
                         f"{tuple(means2d.shape)}; packed=True meta is not supported")
    C, N = means2d.shape[:2]
    if conics.shape != (C, N, 3) or opacities.shape != (C, N):
        raise ValueError(f"conics {tuple(conics.shape)} and opacities {tuple(opacities.shape)} "
                         f"must be [C, N, 3] and [C, N] with C={C}, N={N} from means2d")
    tile_h = (int(height) + int(tile_size) - 1) // int(tile_size)
    tile_w = (int(width) + int(tile_size) - 1) // int(tile_size)
    if tuple(isect_offsets.shape) != (C, tile_h, tile_w):
        raise ValueError(f"isect_offsets is {tuple(isect_offsets.shape)} but a {width}x{height} "
                         f"image in tiles of {tile_size} with C={C} needs {(C, tile_h, tile_w)}; "
                         f"pass the width, height and tile_size the meta was made with")
    tensors = (means2d, conics, opacities, isect_offsets, flatten_ids)
    if not all(t.is_cuda for t in tensors):
        raise ValueError("contributors_fwd needs CUDA tensors; got devices "
                         f"{[str(t.device) for t in tensors]}; use the torch path for CPU tensors")
    module = _load()
    return module.contributors_fwd(
        means2d.detach().float().contiguous(),
        conics.detach().float().contiguous(),
        opacities.detach().float().contiguous(),
        isect_offsets.detach().to(torch.int32).contiguous(),
        flatten_ids.detach().to(torch.int32).contiguous(),
        int(width),
        int(height),
        int(tile_size),
        int(K),
    )
