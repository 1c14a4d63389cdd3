"""Gaussian-tile intersection, in torch (gsplat 1.4.0's ``isect_tiles`` +
``isect_offset_encode``, unpacked or packed).

The image is cut into tiles of ``tile_size`` x ``tile_size`` pixels. A projected
Gaussian touches the tiles of the square [mean - radius, mean + radius]: tile range
floor((x - r) / ts) .. ceil((x + r) / ts) (exclusive), clamped to the image's tiles.
Intersections are sorted by (camera, tile, depth); ties keep the Gaussian order.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

__all__ = ["intersect_tiles", "tile_grid"]


def tile_grid(width: int, height: int, tile_size: int = 16) -> Tuple[int, int]:
    """(tile_width, tile_height): number of tiles across and down."""
    return math.ceil(width / tile_size), math.ceil(height / tile_size)


class _Intersections(NamedTuple):
    isect_offsets: Tensor  # [C, tile_h, tile_w] int32
    flatten_ids: Tensor  # [M] int32
    tiles_per_gauss: Tensor  # [C, N] (or [nnz]) int32
    isect_ids: Tensor  # [M] int64, gsplat's key: camera | tile | depth bits


def intersect_tiles(
    means2d: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    tile_size: int = 16,
    *,
    camera_ids: Optional[Tensor] = None,
    n_cameras: Optional[int] = None,
) -> Tuple[Tensor, Tensor]:
    """Which Gaussians touch which tile, front to back.

    Args:
        means2d: [C, N, 2] projected centres (pixels); or packed [nnz, 2] with
            ``camera_ids`` [nnz] and ``n_cameras``.
        radii: [C, N] (or [nnz]) int radii in pixels; entries <= 0 are skipped.
        depths: [C, N] (or [nnz]) camera-space z, the sort key within a tile.
        width, height: image size in pixels.
        tile_size: tile edge in pixels (gsplat: 16).

    Returns:
        isect_offsets: [C, tile_h, tile_w] int32, start of each tile's run in
            ``flatten_ids`` (a run ends where the next tile's starts, the last at M).
        flatten_ids: [M] int32 indices into the flattened C*N (or nnz) Gaussians,
            sorted by (camera, tile, depth).
    """
    out = _intersect(means2d, radii, depths, width, height, tile_size, camera_ids, n_cameras)
    return out.isect_offsets, out.flatten_ids


@torch.no_grad()
def _intersect(
    means2d: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    tile_size: int = 16,
    camera_ids: Optional[Tensor] = None,
    n_cameras: Optional[int] = None,
) -> _Intersections:
    device = means2d.device
    tile_w, tile_h = tile_grid(width, height, tile_size)
    n_tiles = tile_w * tile_h
    packed = means2d.dim() == 2
    if packed:
        if camera_ids is None or n_cameras is None:
            raise ValueError("packed means2d [nnz, 2] needs camera_ids [nnz] and n_cameras.")
        C = int(n_cameras)
        cams = camera_ids.reshape(-1).long()
        G = means2d.shape[0]
    else:
        C, N = means2d.shape[:2]
        G = C * N
        cams = torch.arange(C, device=device).repeat_interleave(N)
    m = means2d.detach().reshape(G, 2).float()
    r = radii.reshape(G).float()
    d = depths.detach().reshape(G).float()

    # Same arithmetic as gsplat (x / ts - r / ts) so that borderline tiles agree.
    tx, ty = m[:, 0] / tile_size, m[:, 1] / tile_size
    tr = r / tile_size
    x0 = torch.floor(tx - tr).clamp(0, tile_w).long()
    x1 = torch.ceil(tx + tr).clamp(0, tile_w).long()
    y0 = torch.floor(ty - tr).clamp(0, tile_h).long()
    y1 = torch.ceil(ty + tr).clamp(0, tile_h).long()
    nx = x1 - x0
    counts = torch.where(r > 0, nx * (y1 - y0), torch.zeros_like(nx))  # [G]
    M = int(counts.sum())

    # Order-preserving map of float32 depth bits to unsigned 32 bits, so one stable
    # int64 sort gives (camera, tile, depth) order; for positive depths it is gsplat's
    # raw-bit order. Everything per Gaussian first, then expanded to its tiles.
    raw = d.view(torch.int32).long() & 0xFFFFFFFF  # [G]
    sortable = torch.where(raw >= 0x80000000, 0xFFFFFFFF - raw, raw | 0x80000000)
    first_tile = cams * n_tiles + y0 * tile_w + x0  # [G] camera-major index of its first tile

    src = torch.repeat_interleave(torch.arange(G, device=device), counts)  # [M]
    first = torch.cumsum(counts, 0) - counts
    local = torch.arange(M, device=device) - first.index_select(0, src)
    width_of = nx.index_select(0, src)
    row = torch.div(local, width_of, rounding_mode="floor")
    tile_key = first_tile.index_select(0, src) + row * tile_w + (local - row * width_of)
    key = (tile_key << 32) | sortable.index_select(0, src)
    key_sorted, order = torch.sort(key, stable=True)
    flat_long = src.index_select(0, order)
    flatten_ids = flat_long.to(torch.int32)
    tile_sorted = key_sorted >> 32

    bounds = torch.arange(C * n_tiles, device=device)
    offsets = torch.searchsorted(tile_sorted, bounds).to(torch.int32).reshape(C, tile_h, tile_w)

    # gsplat's own key, kept for its meta: camera | tile | raw depth bits.
    tile_n_bits = n_tiles.bit_length()
    cam_sorted = torch.div(tile_sorted, n_tiles, rounding_mode="floor")
    isect_ids = (
        (cam_sorted << (32 + tile_n_bits))
        | ((tile_sorted - cam_sorted * n_tiles) << 32)
        | raw.index_select(0, flat_long)
    )
    shape = (G,) if packed else (C, N)
    return _Intersections(offsets, flatten_ids, counts.to(torch.int32).reshape(shape), isect_ids)
