"""The contributor hook: per pixel, the K Gaussians that weigh most in its colour.

w_i(p) = alpha_i(p) * T_i(p), with T the front-to-back transmittance, under gsplat
1.4.0's rules (see :mod:`gsplat_patch.rasterize`). One entry point,
:func:`contributors`, that dispatches to the CUDA kernel for CUDA tensors when it is
built and loadable, and to the torch implementation otherwise; the two are held equal
by the tests. :func:`contributors_from_meta` reuses the projection and tile
intersection of a forward pass (gsplat's ``rasterization`` meta or ours).
"""

from __future__ import annotations

import importlib
from typing import Dict, NamedTuple

import torch
from torch import Tensor

from .projection import check_cameras, check_gaussians, project_gaussians
from .rasterize import rasterize_contributors
from .tiles import intersect_tiles

__all__ = ["Contributors", "contributors", "contributors_from_meta", "cuda_available"]

_BACKENDS = ("auto", "torch", "cuda")


class Contributors(NamedTuple):
    ids: Tensor  # [C, H, W, K] int64 Gaussian index, -1 where fewer than K contribute
    weights: Tensor  # [C, H, W, K] float32 alpha * T, 0 where id is -1; descending in K


def _load_cuda():
    """The CUDA kernel module, or None when it is absent or cannot run here."""
    try:
        _cuda = importlib.import_module(__package__ + "._cuda")
    except ImportError:
        return None
    try:
        return _cuda if _cuda.available() else None
    except Exception:  # a failed JIT build must not break the torch path
        return None


def cuda_available() -> bool:
    """Whether the CUDA contributors kernel can be used (builds it on first call)."""
    if not torch.cuda.is_available():
        return False
    return _load_cuda() is not None


def _check_k(K) -> None:
    if isinstance(K, bool) or not isinstance(K, int) or K < 1:
        raise ValueError(f"K must be an int >= 1 (contributors kept per pixel), got {K!r}.")


def _pick_backend(backend: str, device: torch.device, K: int = 1, tile_size: int = 16):
    """Returns the CUDA module to use, or None for the torch path."""
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}.")
    if backend == "torch":
        return None
    if device.type != "cuda":
        if backend == "cuda":
            raise ValueError(
                f"backend='cuda' needs CUDA tensors, got tensors on {device}; move them with "
                ".cuda() or use backend='auto'."
            )
        return None  # never try to build the kernel for CPU tensors
    mod = _load_cuda()
    if mod is None:
        if backend == "cuda":
            raise ValueError(
                "backend='cuda' but the gsplat_patch CUDA kernel is not available (not built or "
                "failed to load); use backend='auto' to fall back to torch."
            )
        return None
    # The kernel keeps its top K in registers: past its limits, torch does the job.
    max_k = getattr(mod, "MAX_K", None)
    max_tile = getattr(mod, "MAX_TILE_SIZE", None)
    too_big = (max_k is not None and K > max_k) or (max_tile is not None and tile_size > max_tile)
    if too_big:
        if backend == "cuda":
            raise ValueError(
                f"the CUDA kernel takes K <= {max_k} and tile_size <= {max_tile}, got K={K}, "
                f"tile_size={tile_size}; use backend='auto' or 'torch' for these."
            )
        return None
    return mod


def _run(mod, means2d, conics, opacities, isect_offsets, flatten_ids, width, height,
         tile_size, K, gaussian_ids=None) -> Contributors:
    if mod is not None:
        if means2d.dim() == 2:
            raise ValueError("the CUDA contributors kernel takes unpacked [C, N, ...] inputs; "
                             "unpack them first (see contributors_from_meta).")
        ids, weights = mod.contributors_fwd(
            means2d.detach().contiguous().float(), conics.detach().contiguous().float(),
            opacities.detach().contiguous().float(), isect_offsets.contiguous().int(),
            flatten_ids.contiguous().int(), width, height, tile_size, K,
        )
        return Contributors(ids.long(), weights.float())
    ids, weights = rasterize_contributors(
        means2d.detach(), conics.detach(), opacities.detach(), isect_offsets, flatten_ids,
        width, height, K, tile_size, gaussian_ids=gaussian_ids,
    )
    return Contributors(ids, weights)


@torch.no_grad()
def contributors(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    K: int = 8,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    tile_size: int = 16,
    backend: str = "auto",
) -> Contributors:
    """Top-K contributing Gaussians of every pixel of C cameras.

    Gaussians as splatfacto passes them to gsplat's rasterization:

    Args:
        means: [N, 3] centres, world frame.
        quats: [N, 4] rotations (w, x, y, z), normalised here.
        scales: [N, 3] standard deviations, already exp'd (>= 0).
        opacities: [N] already sigmoid'ed, in [0, 1].
        viewmats: [C, 4, 4] world-to-camera (OpenCV axes: x right, y down, z forward).
        Ks: [C, 3, 3] pinhole intrinsics.
        width, height: image size in pixels.
        K: contributors kept per pixel (>= 1).
        near_plane, far_plane, eps2d, tile_size: as gsplat's rasterization.
        backend: "auto" (CUDA kernel for CUDA tensors when available, else torch),
            "torch", or "cuda" (error if unavailable).

    Returns:
        :class:`Contributors` (ids [C, H, W, K] int64, -1 where fewer than K contribute;
        weights [C, H, W, K] float32, largest first). With K covering every contributor,
        weights.sum(-1) equals the rendered alpha and (weights * colour[ids]).sum
        equals the rendered colour.
    """
    _check_k(K)
    check_cameras(viewmats, Ks, width, height)
    check_gaussians(means, quats, scales, opacities, strict_ranges=True)
    if viewmats.device != means.device or Ks.device != means.device:
        raise ValueError(
            f"cameras and Gaussians must be on one device: means on {means.device}, viewmats "
            f"on {viewmats.device}, Ks on {Ks.device}."
        )
    mod = _pick_backend(backend, means.device, K, tile_size)
    proj = project_gaussians(
        means, quats, scales, viewmats.to(means.dtype), Ks.to(means.dtype), width, height,
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
    )
    isect_offsets, flatten_ids = intersect_tiles(
        proj.means2d, proj.radii, proj.depths, width, height, tile_size
    )
    C = viewmats.shape[0]
    opac = opacities[None, :].expand(C, -1)
    return _run(mod, proj.means2d, proj.conics, opac, isect_offsets, flatten_ids, width,
                height, tile_size, K)


@torch.no_grad()
def contributors_from_meta(meta: Dict, K: int, *, backend: str = "auto") -> Contributors:
    """Top-K contributors from the meta of a forward pass.

    Args:
        meta: the dict returned by ``gsplat.rendering.rasterization`` or
            :func:`gsplat_patch.rasterization` (splatfacto keeps it in ``model.info``):
            means2d, conics, opacities (after any antialiasing compensation),
            isect_offsets, flatten_ids, width, height, tile_size; camera_ids and
            gaussian_ids when it was packed.
        K: contributors kept per pixel.
        backend: as :func:`contributors`.

    Returns:
        :class:`Contributors`, ids [C, H, W, K] indexing the Gaussians that were passed
        to that forward pass (splatfacto's crop, if any, is the caller's to undo).
    """
    _check_k(K)
    required = ("means2d", "conics", "opacities", "isect_offsets", "flatten_ids", "width",
                "height", "tile_size")
    missing = [k for k in required if k not in meta]
    if missing:
        raise ValueError(
            f"meta lacks {missing}; pass the third value returned by rasterization(...) "
            "(splatfacto: model.info after a forward pass)."
        )
    means2d, conics, opacities = meta["means2d"], meta["conics"], meta["opacities"]
    isect_offsets, flatten_ids = meta["isect_offsets"], meta["flatten_ids"]
    width, height, tile_size = int(meta["width"]), int(meta["height"]), int(meta["tile_size"])
    mod = _pick_backend(backend, means2d.device, K, tile_size)
    gaussian_ids = None
    if means2d.dim() == 2:  # packed: rows are (camera_ids, gaussian_ids) pairs
        gaussian_ids = meta.get("gaussian_ids")
        camera_ids = meta.get("camera_ids")
        if gaussian_ids is None or camera_ids is None:
            raise ValueError("packed meta (means2d [nnz, 2]) needs camera_ids and gaussian_ids.")
        if mod is not None:
            # The kernel reads [C, N, ...]: scatter the packed rows back.
            C = isect_offsets.shape[0]
            N = int(gaussian_ids.max()) + 1 if gaussian_ids.numel() else 1
            dense = lambda x, tail: x.new_zeros((C, N) + tail).index_put_(
                (camera_ids.long(), gaussian_ids.long()), x)
            means2d, conics = dense(means2d, (2,)), dense(conics, (3,))
            opacities = dense(opacities, ())
            flatten_ids = (camera_ids.long() * N + gaussian_ids.long())[flatten_ids.long()].int()
    return _run(mod, means2d, conics, opacities, isect_offsets, flatten_ids, width, height,
                tile_size, K, gaussian_ids=gaussian_ids)
