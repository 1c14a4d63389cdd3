"""Tile-based front-to-back compositing of projected Gaussians, in torch.

The per-pixel rule is gsplat 1.4.0's (rasterize_to_pixels_fwd.cu), for every Gaussian
of the pixel's tile in depth order:

    sigma = 0.5 * (a dx^2 + c dy^2) + b dx dy        (dx, dy = mean - pixel centre)
    alpha = min(0.999, opacity * exp(-sigma))
    skip it if sigma < 0 or alpha < 1/255
    next_T = T * (1 - alpha)
    if next_T <= 1e-4: the pixel is done and this Gaussian is not counted
    w = alpha * T;  colour += w * c;  T = next_T

and the rendered alpha is 1 - T. Here the loop runs as tensor ops over batches of
tiles: each tile's Gaussian list is padded to the batch's longest (tiles are sorted by
list length so padding stays small) and walked in segments, with a cumulative product
for T; tiles whose pixels are all done, or whose list is exhausted, leave the batch.
Memory is bounded by ``chunk_elems`` (tiles x pixels x list entries held at once).

Public functions: :func:`rasterize_pixels` (differentiable colours and alphas),
:func:`rasterize_contributors` (top-K weights per pixel) and :func:`rasterization`,
a drop-in for ``gsplat.rendering.rasterization`` as nerfstudio's splatfacto calls it.
"""

from __future__ import annotations

import struct
from typing import Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
import torch.utils.checkpoint
from torch import Tensor

from .projection import check_cameras, check_gaussians, project_gaussians
from .sh import spherical_harmonics
from .tiles import _intersect, tile_grid

__all__ = [
    "ALPHA_MAX",
    "ALPHA_MIN",
    "TRANSMITTANCE_MIN",
    "DEFAULT_CHUNK_ELEMS",
    "rasterize_pixels",
    "rasterize_contributors",
    "rasterization",
]

# gsplat 1.4.0 rasterize_to_pixels_fwd.cu: min(0.999f, ...), alpha < 1.f / 255.f skipped,
# next_T <= 1e-4 stops the pixel (exclusive).
ALPHA_MAX = 0.999
ALPHA_MIN = 1.0 / 255.0
TRANSMITTANCE_MIN = 1e-4


def _float32_below(x: float) -> float:
    """The largest float32 strictly below float32(x), for x > 0."""
    bits = struct.unpack("<i", struct.pack("<f", x))[0]
    return struct.unpack("<f", struct.pack("<i", bits - 1))[0]


_BELOW_ALPHA_MIN = _float32_below(ALPHA_MIN)

# Elements (tiles x pixels x Gaussians) one batch holds at once: 2^24 floats are 64 MiB
# per intermediate tensor.
DEFAULT_CHUNK_ELEMS = 1 << 24
# Gaussians per step along a tile's list: short enough that tiles drop out soon after
# their pixels saturate, long enough that Python overhead stays small.
_SEGMENT = 64
# Elements per step when no gradient is kept: a working set that stays in cache.
_STEP_ELEMS_NO_GRAD = 1 << 18
# exp(-sigma) is only compared with 1/255 after scaling by opacity <= 1, so sigma is
# capped before the exp: past about 87 float32 exp goes denormal and gets ~100x slower.
_SIGMA_CAP = 30.0


class _Flat:
    """Per-Gaussian inputs flattened to G rows (G = C*N unpacked, nnz packed), and the
    tile lists: tile t reads flatten_ids[starts[t] : starts[t] + counts[t]]."""

    def __init__(self, means2d, conics, opacities, colors, flatten_ids, isect_offsets):
        G = opacities.numel()
        self.means2d = means2d.reshape(G, 2)
        self.conics = conics.reshape(G, 3)
        self.opacities = opacities.reshape(G)
        self.colors = None if colors is None else colors.reshape(G, colors.shape[-1])
        self.flatten_ids = flatten_ids.long()
        self.M = flatten_ids.numel()
        offsets = isect_offsets.reshape(-1).long()
        end = torch.full((1,), self.M, dtype=torch.long, device=offsets.device)
        self.starts = offsets
        self.counts = torch.cat([offsets[1:], end]) - offsets  # [C*th*tw]
        self.exact_sigma = True  # cleared by _prune when every listed conic is PD

    def with_params(self, means2d, conics, opacities, colors):
        f = _Flat.__new__(_Flat)
        f.__dict__.update(self.__dict__)
        f.means2d, f.conics, f.opacities, f.colors = means2d, conics, opacities, colors
        return f


class _Tiles:
    """Pixel centres of tiles: [T, P] x and y for a set of tile indices."""

    def __init__(self, C, tile_w, tile_h, tile_size, width, height, device, dtype):
        self.C, self.tile_w, self.tile_h, self.ts = C, tile_w, tile_h, tile_size
        self.width, self.height = width, height
        self.P = tile_size * tile_size
        k = torch.arange(self.P, device=device)
        self.u = (k % tile_size).to(dtype)
        self.v = (k // tile_size).to(dtype)
        self.dtype = dtype

    def origin(self, tiles: Tensor) -> Tuple[Tensor, Tensor]:
        t = tiles % (self.tile_w * self.tile_h)
        return (t % self.tile_w) * self.ts, (t // self.tile_w) * self.ts

    def pixels(self, tiles: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        x0, y0 = self.origin(tiles)
        px = x0.to(self.dtype)[:, None] + self.u + 0.5
        py = y0.to(self.dtype)[:, None] + self.v + 0.5
        inside = (px < self.width) & (py < self.height)
        return px, py, inside


@torch.no_grad()
def _prune(flat: _Flat, tiles: _Tiles) -> _Flat:
    """Drop (tile, Gaussian) pairs that reach alpha >= 1/255 at no pixel centre of the
    tile, keeping list order. Such pairs are skipped by the per-pixel rule anyway, so the
    result is unchanged; gsplat's square 3-sigma footprint makes them common.

    The test: opacity * exp(-sigma) >= 1/255 needs sigma <= s = ln(255 * opacity), an
    ellipse whose bounding box has half-widths sqrt(2 s Sigma_xx), sqrt(2 s Sigma_yy)."""
    if flat.M == 0:
        flat.exact_sigma = False
        return flat
    n_all = flat.counts.numel()
    tile_of = torch.repeat_interleave(torch.arange(n_all, device=flat.counts.device), flat.counts)
    g = flat.flatten_ids
    m = flat.means2d.detach()[g].float()
    con = flat.conics.detach()[g].float()
    op = flat.opacities.detach()[g].float()
    a, b, c = con.unbind(-1)
    det = a * c - b * b
    # A small margin for rounding: a pair near the boundary is kept, never dropped.
    s = torch.log(255.0 * op.clamp_min(1e-30)) * 1.001 + 1e-3
    span = (2.0 * s.clamp_min(0)) / torch.where(det > 0, det, torch.ones_like(det))
    ex = torch.sqrt(span * c.clamp_min(0)) + 1e-2
    ey = torch.sqrt(span * a.clamp_min(0)) + 1e-2
    x0, y0 = tiles.origin(tile_of)
    x0, y0 = x0.float(), y0.float()
    x1 = torch.clamp(x0 + tiles.ts, max=tiles.width) - 0.5
    y1 = torch.clamp(y0 + tiles.ts, max=tiles.height) - 0.5
    hit = ((m[:, 0] + ex >= x0 + 0.5) & (m[:, 0] - ex <= x1)
           & (m[:, 1] + ey >= y0 + 0.5) & (m[:, 1] - ey <= y1))
    sane = (det > 0) & (a > 0) & (c > 0)  # anything odd is kept for the exact rule
    keep = (s > 0) & (hit | ~sane)
    keep |= ~torch.isfinite(op)
    out = _Flat.__new__(_Flat)
    out.__dict__.update(flat.__dict__)
    out.flatten_ids = g[keep]
    out.M = out.flatten_ids.numel()
    out.counts = torch.bincount(tile_of[keep], minlength=n_all)
    out.starts = torch.cumsum(out.counts, 0) - out.counts
    out.exact_sigma = not bool(sane.all())
    return out


class _DeltaWithAbsGrad(torch.autograd.Function):
    """mean - pixel for every (pixel, Gaussian) pair, [b, P, e, 2]. Its backward also
    adds |d loss / d mean| per pixel into ``acc`` (gsplat's ``absgrad``, AbsGS)."""

    @staticmethod
    def forward(ctx, mean, pix, g, acc):  # mean [b, e, 2], pix [b, P, 2], g [b, e]
        ctx.save_for_backward(g)
        ctx.acc = acc
        return mean[:, None, :, :] - pix[:, :, None, :]

    @staticmethod
    def backward(ctx, grad):
        (g,) = ctx.saved_tensors
        ctx.acc.index_add_(0, g.reshape(-1), grad.abs().sum(1).reshape(-1, 2).to(ctx.acc.dtype))
        return grad.sum(1), None, None, None


def _gather(flat: _Flat, start, count, s, e):
    """List entries s..s+e of b tiles: flat ids [b, e] and their parameters; padding
    entries (past a tile's count) get opacity 0, so they are skipped."""
    ar = torch.arange(s, s + e, device=start.device)
    in_list = ar[None, :] < count[:, None]
    pos = (start[:, None] + ar[None, :]).clamp_(max=max(flat.M - 1, 0))
    g = flat.flatten_ids[pos]
    opac = flat.opacities[g]
    opac = torch.where(in_list, opac, torch.zeros((), dtype=opac.dtype, device=opac.device))
    return g, flat.means2d[g], flat.conics[g], opac


def _segment_fast(flat, px, py, done, T, start, count, s, e, exact_sigma):
    """No-grad weights of list entries s..s+e, in place where possible.

    With positive-definite conics (all that projection makes) sigma >= 0 up to
    rounding, so sigma is clamped at 0 instead of tested; ``exact_sigma`` tests it per
    pixel, for conics that are not.

    Returns (w [b, P, e], g [b, e], T after the segment [b, P], stopped [b, P])."""
    g, mean, con, opac = _gather(flat, start, count, s, e)
    dx = mean[:, None, :, 0] - px[:, :, None]  # [b, P, e]
    dy = mean[:, None, :, 1] - py[:, :, None]
    # nsig = -sigma = dx * (-a/2 dx - b dy) - c/2 dy^2
    nsig = dy * (-con[:, None, :, 1])
    nsig.addcmul_(dx, -0.5 * con[:, None, :, 0]).mul_(dx)
    dy.mul_(dy)
    nsig.addcmul_(dy, -0.5 * con[:, None, :, 2])
    negative = nsig > 0 if exact_sigma else None
    nsig.clamp_(-_SIGMA_CAP, 0.0)
    alpha = nsig.exp_().mul_(opac[:, None, :]).clamp_(max=ALPHA_MAX)
    # threshold(x, t, 0) keeps x > t: with t the float just below 1/255 it keeps
    # alpha >= 1/255 (masked_fill would be ~30x slower here).
    F.threshold_(alpha, _BELOW_ALPHA_MIN, 0.0)
    if negative is not None:
        alpha.masked_fill_(negative, 0.0)
    b, P = T.shape
    full = torch.empty(b, P, e + 1, dtype=alpha.dtype, device=alpha.device)
    full[:, :, 0] = torch.where(done, torch.zeros_like(T), T)  # done pixels: all weights 0
    torch.mul(alpha, -1.0, out=full[:, :, 1:]).add_(1.0)
    full.cumprod_(-1)  # full[j] = T before entry j, full[j + 1] = next_T
    # 1 where next_T > 1e-4, else 0: a prefix of ones, as T only decreases.
    go = F.threshold(full[:, :, 1:], TRANSMITTANCE_MIN, 0.0).sign_()
    w = alpha.mul_(full[:, :, :-1]).mul_(go)
    n_go = go.sum(-1, keepdim=True).long()
    T_new = torch.where(done, T, full.gather(-1, n_go).squeeze(-1))
    return w, g, T_new, n_go.squeeze(-1) < e


def _segment_autograd(flat, px, py, done, T, start, count, s, e, acc_abs):
    """Differentiable version of :func:`_segment_fast` (same maths, out of place)."""
    g, mean, con, opac = _gather(flat, start, count, s, e)
    if acc_abs is not None:
        d = _DeltaWithAbsGrad.apply(mean, torch.stack([px, py], -1), g, acc_abs)
        dx, dy = d[..., 0], d[..., 1]
    else:
        dx = mean[:, None, :, 0] - px[:, :, None]
        dy = mean[:, None, :, 1] - py[:, :, None]
    ca, cb, cc = con[:, None, :, 0], con[:, None, :, 1], con[:, None, :, 2]
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy  # [b, P, e]
    # The cap also keeps a negative sigma's overflow out of the gradient.
    alpha = torch.clamp(opac[:, None, :] * torch.exp(-sigma.clamp(0.0, _SIGMA_CAP)), max=ALPHA_MAX)
    # Done pixels see alpha 0, so their T stays put and no zero enters the cumprod
    # (whose backward is slow with zeros).
    ok = (sigma >= 0) & (alpha >= ALPHA_MIN) & ~done[:, :, None]
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
    full = torch.cumprod(torch.cat([T[:, :, None], 1.0 - alpha], -1), -1)  # [b, P, e+1]
    go = full[:, :, 1:] > TRANSMITTANCE_MIN
    w = alpha * full[:, :, :-1] * go
    n_go = go.sum(-1, keepdim=True)
    T_new = full.gather(-1, n_go).squeeze(-1)
    return w, g, T_new, n_go.squeeze(-1) < e


def _merge_topk(top_w, top_id, w, ids_of_g, K):
    """Fold a segment's weights into each pixel's running top K, in place. Only pixels
    where some new weight beats the current K-th are re-ranked (topk is costly)."""
    b, P, e = w.shape
    need = (w.amax(-1) > top_w[:, :, K - 1].clamp_min(0.0)).reshape(-1)
    rows = torch.nonzero(need).flatten()
    if rows.numel() == 0:
        return
    tw, ti = top_w.view(-1, K), top_id.view(-1, K)
    cand_w = w.reshape(-1, e)[rows]
    cand_w.masked_fill_(cand_w <= 0, -1.0)
    cand_id = ids_of_g[rows // P]  # [b, e] ids, one row per pixel
    all_w = torch.cat([tw[rows], cand_w], -1)
    all_id = torch.cat([ti[rows], cand_id], -1)
    new_w, idx = torch.topk(all_w, K, dim=-1, sorted=True)
    tw[rows] = new_w
    ti[rows] = all_id.gather(-1, idx)


def _run_batch(flat, tiles, batch_tiles, K, gauss_of_flat, acc_abs, keep_grad, seg):
    """Composite one batch of tiles. Returns (tile ids [B], T [B, P], acc) where acc is
    colour [B, P, D] or, for K, (weights [B, P, K], ids [B, P, K])."""
    start = flat.starts[batch_tiles]
    count = flat.counts[batch_tiles]
    px, py, inside = tiles.pixels(batch_tiles)
    B, P = px.shape
    dt = flat.opacities.dtype
    dev = px.device
    T = torch.ones(B, P, dtype=dt, device=dev)
    done = ~inside
    if K is None:
        acc = torch.zeros(B, P, flat.colors.shape[-1], dtype=flat.colors.dtype, device=dev)
    else:
        acc = (torch.full((B, P, K), -1.0, dtype=dt, device=dev),
               torch.full((B, P, K), -1, dtype=torch.long, device=dev))
    rows = batch_tiles
    out_rows: List[Tensor] = []
    out_T: List[Tensor] = []
    out_acc: List = []

    def take(x, sel):
        return x[sel] if isinstance(x, Tensor) else tuple(y[sel] for y in x)

    L = int(count.max()) if B else 0
    for s in range(0, L, seg):
        live = (count > s) & ~done.all(1)
        if not bool(live.all()):
            dead = ~live
            out_rows.append(rows[dead])
            out_T.append(T[dead])
            out_acc.append(take(acc, dead))
            rows, start, count, px, py, T, done = (
                x[live] for x in (rows, start, count, px, py, T, done)
            )
            acc = take(acc, live)
            if rows.numel() == 0:
                break
        e = min(seg, L - s)
        if keep_grad:
            w, g, T, stopped = _segment_autograd(flat, px, py, done, T, start, count, s, e, acc_abs)
        else:
            w, g, T, stopped = _segment_fast(flat, px, py, done, T, start, count, s, e,
                                             flat.exact_sigma)
        done = done | stopped
        if K is None:
            acc = acc + torch.bmm(w, flat.colors[g])
        else:
            _merge_topk(acc[0], acc[1], w, gauss_of_flat[g], K)
    out_rows.append(rows)
    out_T.append(T)
    out_acc.append(acc)
    rows = torch.cat(out_rows)
    T = torch.cat(out_T)
    if K is None:
        return rows, T, torch.cat(out_acc)
    return rows, T, (torch.cat([a for a, _ in out_acc]), torch.cat([b for _, b in out_acc]))


def _run_batch_ckpt(means2d, conics, opacities, colors, bt, flat, tiles, acc_box, seg):
    # Under checkpoint the batch is recomputed in backward: rebuild the flat view on the
    # tensors handed to checkpoint() so the recomputation reads the same parameters. The
    # absgrad accumulator travels in a list: backward writes into it, and checkpoint
    # would reject a modified input tensor.
    f = flat.with_params(means2d, conics, opacities, colors)
    return _run_batch(f, tiles, bt, None, None, acc_box[0], True, seg)


def _plan(counts_sorted: List[int], P: int, elems: int, seg: int, whole_list: bool):
    """Split tiles (sorted by list length, descending) into batches of at most ``elems``
    elements: B * P * length, where length is the batch's longest list (whole_list) or
    one segment of it."""
    batches = []
    i, n = 0, len(counts_sorted)
    while i < n:
        L = counts_sorted[i]
        span = L if whole_list else min(L, seg)
        B = max(1, elems // (P * max(span, 1)))
        batches.append((i, min(n, i + B)))
        i += B
    return batches


def _composite(
    means2d, conics, opacities, colors, isect_offsets, flatten_ids, width, height, tile_size,
    K=None, gauss_of_flat=None, acc_abs=None, chunk_elems=None,
):
    """Shared driver. Returns (T [C, H, W], acc) with acc [C, H, W, D] for colours or
    (weights, ids) [C, H, W, K] for K."""
    chunk = int(chunk_elems or DEFAULT_CHUNK_ELEMS)
    if chunk < 1:
        raise ValueError(f"chunk_elems must be >= 1, got {chunk_elems}.")
    C, tile_h, tile_w = isect_offsets.shape
    tw, th = tile_grid(width, height, tile_size)
    if (tw, th) != (tile_w, tile_h):
        raise ValueError(
            f"isect_offsets is [{C}, {tile_h}, {tile_w}] but a {width}x{height} image with "
            f"tile_size {tile_size} has {th} x {tw} tiles; pass the same size and tile_size "
            "as the tile intersection."
        )
    flat = _Flat(means2d, conics, opacities, colors, flatten_ids, isect_offsets)
    dt = flat.opacities.dtype
    dev = flat.opacities.device
    tiles = _Tiles(C, tile_w, tile_h, tile_size, width, height, dev, dt)
    P = tiles.P
    flat = _prune(flat, tiles)

    keep_grad = torch.is_grad_enabled() and K is None and any(
        x is not None and x.requires_grad for x in (means2d, conics, opacities, colors)
    )
    busy = torch.nonzero(flat.counts > 0).flatten()
    order = torch.argsort(flat.counts[busy], descending=True, stable=True)
    busy = busy[order]
    counts_sorted = flat.counts[busy].tolist()
    seg = _SEGMENT
    if keep_grad:
        # The autograd graph of a batch holds all its segments: bound the whole list.
        batches = _plan(counts_sorted, P, chunk, seg, whole_list=True)
    else:
        batches = _plan(counts_sorted, P, min(chunk, _STEP_ELEMS_NO_GRAD), seg, whole_list=False)
    checkpoint = keep_grad and len(batches) > 1

    pieces_rows, pieces_T, pieces_acc = [], [], []
    for i0, i1 in batches:
        bt = busy[i0:i1]
        if checkpoint:
            rows, T, acc = torch.utils.checkpoint.checkpoint(
                _run_batch_ckpt, flat.means2d, flat.conics, flat.opacities, flat.colors, bt,
                flat, tiles, [acc_abs], seg, use_reentrant=False,
            )
        else:
            rows, T, acc = _run_batch(flat, tiles, bt, K, gauss_of_flat, acc_abs, keep_grad, seg)
        pieces_rows.append(rows)
        pieces_T.append(T)
        pieces_acc.append(acc)

    # Tiles that no Gaussian touches: T = 1, nothing accumulated.
    idle = torch.nonzero(flat.counts == 0).flatten()
    n_idle = idle.numel()
    pieces_rows.append(idle)
    pieces_T.append(torch.ones(n_idle, P, dtype=dt, device=dev))
    if K is None:
        pieces_acc.append(torch.zeros(n_idle, P, flat.colors.shape[-1], dtype=flat.colors.dtype,
                                      device=dev))
    else:
        pieces_acc.append((torch.full((n_idle, P, K), -1.0, dtype=dt, device=dev),
                           torch.full((n_idle, P, K), -1, dtype=torch.long, device=dev)))
    rows = torch.cat(pieces_rows)
    inv = torch.argsort(rows)  # rows is a permutation of all tiles

    def to_image(x):  # [C*th*tw, P, ...] in tile order -> [C, H, W, ...]
        x = x.index_select(0, inv)
        rest = x.shape[2:]
        x = x.reshape(C, tile_h, tile_w, tile_size, tile_size, *rest)
        x = x.permute(0, 1, 3, 2, 4, *range(5, 5 + len(rest)))
        x = x.reshape(C, tile_h * tile_size, tile_w * tile_size, *rest)
        return x[:, :height, :width]

    T_img = to_image(torch.cat(pieces_T))
    if K is None:
        return T_img, to_image(torch.cat(pieces_acc))
    w = to_image(torch.cat([a for a, _ in pieces_acc]))
    ids = to_image(torch.cat([b for _, b in pieces_acc]))
    return T_img, (w, ids)


def _check_raster_inputs(means2d, conics, opacities, isect_offsets, flatten_ids, colors=None):
    packed = means2d.dim() == 2
    if packed:
        G = means2d.shape[0]
        lead = (G,)
    else:
        if means2d.dim() != 3 or means2d.shape[-1] != 2:
            raise ValueError(
                f"means2d must be [C, N, 2] (or packed [nnz, 2]), got {list(means2d.shape)}."
            )
        lead = tuple(means2d.shape[:2])
    for name, x, tail in (("conics", conics, (3,)), ("opacities", opacities, ())):
        if tuple(x.shape) != lead + tail:
            raise ValueError(
                f"{name} must be {list(lead + tail)} to match means2d, got {list(x.shape)}."
            )
    if colors is not None and (colors.dim() != len(lead) + 1 or tuple(colors.shape[:-1]) != lead):
        raise ValueError(
            f"colors must be {list(lead) + ['D']} to match means2d, got {list(colors.shape)}."
        )
    if isect_offsets.dim() != 3:
        raise ValueError(
            f"isect_offsets must be [C, tile_h, tile_w], got {list(isect_offsets.shape)}."
        )
    if not packed and isect_offsets.shape[0] != means2d.shape[0]:
        raise ValueError(
            f"isect_offsets has {isect_offsets.shape[0]} cameras but means2d has {means2d.shape[0]}."
        )
    if flatten_ids.dim() != 1:
        raise ValueError(f"flatten_ids must be 1-D [M], got {list(flatten_ids.shape)}.")


def rasterize_pixels(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
    width: int,
    height: int,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    *,
    absgrad: bool = False,
    chunk_elems: Optional[int] = None,
) -> Tuple[Tensor, Tensor]:
    """Alpha-composite projected Gaussians front to back (gsplat's rasterize_to_pixels).

    Args:
        means2d: [C, N, 2] pixel centres (or packed [nnz, 2]).
        conics: [C, N, 3] inverse 2D covariances (a, b, c) (or [nnz, 3]).
        colors: [C, N, D] any number of channels (or [nnz, D]).
        opacities: [C, N] in [0, 1] (or [nnz]).
        isect_offsets, flatten_ids: from :func:`gsplat_patch.intersect_tiles` (or
            gsplat's), indexing the flattened first axes above.
        width, height: image size in pixels; tile_size as for the intersection.
        backgrounds: optional [C, D], added as T_final * background.
        absgrad: also fill ``means2d.absgrad`` (sum over pixels of |d loss / d mean2d|)
            during backward, as gsplat does for AbsGS densification.
        chunk_elems: memory bound, tiles x pixels x Gaussians per batch (default 2^24).

    Returns:
        render_colors [C, H, W, D] and render_alphas [C, H, W, 1] (= 1 - T_final).
        Differentiable w.r.t. means2d, conics, colors, opacities and backgrounds.
    """
    _check_raster_inputs(means2d, conics, opacities, isect_offsets, flatten_ids, colors)
    acc_abs = None
    if absgrad:
        acc_abs = torch.zeros(opacities.numel(), 2, dtype=means2d.dtype, device=means2d.device)
        means2d.absgrad = acc_abs.view(means2d.shape)
    T, acc = _composite(
        means2d, conics, opacities, colors, isect_offsets, flatten_ids, width, height,
        tile_size, acc_abs=acc_abs, chunk_elems=chunk_elems,
    )
    alphas = (1.0 - T)[..., None]
    if backgrounds is not None:
        acc = acc + T[..., None] * backgrounds[:, None, None, :]
    return acc, alphas


@torch.no_grad()
def rasterize_contributors(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
    width: int,
    height: int,
    K: int,
    tile_size: int = 16,
    *,
    gaussian_ids: Optional[Tensor] = None,
    chunk_elems: Optional[int] = None,
) -> Tuple[Tensor, Tensor]:
    """Per pixel, the K Gaussians with the largest weights w = alpha * T.

    Args: as :func:`rasterize_pixels` (no colours); ``gaussian_ids`` [nnz] maps packed
    rows to Gaussian indices (needed only for packed inputs).

    Returns:
        ids [C, H, W, K] int64 Gaussian indices (0..N-1; -1 where fewer than K
        contribute) and weights [C, H, W, K] float32 (0 where id is -1), sorted by
        weight, largest first. With K at least the number of contributors,
        sum_k weights == rendered alpha.
    """
    if isinstance(K, bool) or not isinstance(K, int) or K < 1:
        raise ValueError(f"K must be an int >= 1 (contributors kept per pixel), got {K!r}.")
    _check_raster_inputs(means2d, conics, opacities, isect_offsets, flatten_ids)
    if means2d.dim() == 2:
        if gaussian_ids is None:
            raise ValueError("packed means2d [nnz, 2] needs gaussian_ids [nnz] to name the Gaussians.")
        gauss_of_flat = gaussian_ids.long()
    else:
        N = means2d.shape[1]
        gauss_of_flat = torch.arange(opacities.numel(), device=means2d.device) % max(N, 1)
    _, (w, ids) = _composite(
        means2d, conics, opacities, None, isect_offsets, flatten_ids, width, height,
        tile_size, K=K, gauss_of_flat=gauss_of_flat, chunk_elems=chunk_elems,
    )
    empty = w <= 0
    ids = ids.masked_fill(empty, -1)
    w = w.masked_fill(empty, 0.0).float()
    return ids, w


def rasterization(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = True,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: str = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    rasterize_mode: str = "classic",
    channel_chunk: int = 32,
    distributed: bool = False,
    camera_model: str = "pinhole",
    covars: Optional[Tensor] = None,
    *,
    chunk_elems: Optional[int] = None,
) -> Tuple[Tensor, Tensor, Dict]:
    """Torch stand-in for ``gsplat.rendering.rasterization`` (gsplat 1.4.0).

    Same arguments, defaults and returns as gsplat's (see its docstring); runs on CPU
    or GPU tensors with autograd. Supported: pinhole cameras, packed True/False,
    render_mode "RGB", "D", "ED", "RGB+D", "RGB+ED", rasterize_mode "classic" and
    "antialiased", absgrad, SH colours (sh_degree) or post-activation colours [N, D] /
    [C, N, D], covars. Not supported (ValueError): sparse_grad with packed, distributed,
    ortho / fisheye cameras. ``channel_chunk`` is accepted and unused: all channels go
    in one pass.

    Args:
        means [N, 3], quats [N, 4], scales [N, 3], opacities [N], colors [(C,) N, D] or
        SH [(C,) N, B, 3], viewmats [C, 4, 4], Ks [C, 3, 3], width, height: as gsplat.
        chunk_elems: memory bound of the torch rasteriser (ours, keyword only).

    Returns:
        render_colors [C, H, W, X], render_alphas [C, H, W, 1], meta dict with gsplat's
        keys (camera_ids, gaussian_ids, radii, means2d, depths, conics, opacities,
        tile_width, tile_height, tiles_per_gauss, isect_ids, flatten_ids, isect_offsets,
        width, height, tile_size, n_cameras). ``meta["means2d"]`` is the tensor the
        rasteriser read, so ``retain_grad()`` and ``.absgrad`` work as with gsplat.
    """
    if distributed:
        raise ValueError("distributed=True is not supported by gsplat_patch.rasterization; "
                         "render on one process (distributed=False).")
    if camera_model != "pinhole":
        raise ValueError(f"camera_model {camera_model!r} is not supported by "
                         "gsplat_patch.rasterization; only 'pinhole'.")
    if rasterize_mode not in ("classic", "antialiased"):
        raise ValueError(f"rasterize_mode must be 'classic' or 'antialiased', got {rasterize_mode!r}.")
    if render_mode not in ("RGB", "D", "ED", "RGB+D", "RGB+ED"):
        raise ValueError(f"render_mode must be one of RGB, D, ED, RGB+D, RGB+ED; got {render_mode!r}.")
    if sparse_grad and packed:
        raise ValueError("sparse_grad=True is not supported by gsplat_patch.rasterization "
                         "(gradients are dense); pass sparse_grad=False.")
    C = check_cameras(viewmats, Ks, width, height)
    N = check_gaussians(means, quats, scales, opacities, covars=covars)
    if sh_degree is None:
        if not ((colors.dim() == 2 and colors.shape[0] == N)
                or (colors.dim() == 3 and tuple(colors.shape[:2]) == (C, N))):
            raise ValueError(f"colors must be [N, D] or [C, N, D] (N={N}, C={C}) when sh_degree "
                             f"is None, got {list(colors.shape)}.")
    else:
        if not ((colors.dim() == 3 and colors.shape[0] == N and colors.shape[2] == 3)
                or (colors.dim() == 4 and tuple(colors.shape[:2]) == (C, N) and colors.shape[3] == 3)):
            raise ValueError(f"SH colors must be [N, B, 3] or [C, N, B, 3] (N={N}, C={C}), got "
                             f"{list(colors.shape)}.")
        if (sh_degree + 1) ** 2 > colors.shape[-2]:
            raise ValueError(f"sh_degree {sh_degree} needs {(sh_degree + 1) ** 2} SH bases, colors "
                             f"has {colors.shape[-2]}.")

    proj = project_gaussians(
        means, quats, scales, viewmats, Ks, width, height, near_plane=near_plane,
        far_plane=far_plane, eps2d=eps2d, radius_clip=radius_clip, covars=covars,
    )
    radii, means2d, depths, conics = proj.radii, proj.means2d, proj.depths, proj.conics
    opac = opacities[None, :].expand(C, N)
    if rasterize_mode == "antialiased":
        opac = opac * proj.compensations

    if sh_degree is None:
        cols = colors if colors.dim() == 3 else colors[None].expand(C, -1, -1)
    else:
        campos = torch.linalg.inv(viewmats)[:, :3, 3]  # [C, 3] camera centres, world frame
        dirs = means[None, :, :] - campos[:, None, :]  # [C, N, 3]
        shs = colors if colors.dim() == 4 else colors[None].expand(C, -1, -1, -1)
        cols = spherical_harmonics(sh_degree, dirs, shs, masks=radii > 0)
        # gsplat's rasterization (not its SH kernel) shifts by 0.5 and clamps at 0.
        cols = torch.clamp_min(cols + 0.5, 0.0)

    if render_mode in ("RGB+D", "RGB+ED"):
        cols = torch.cat([cols, depths[..., None]], -1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, backgrounds.new_zeros(C, 1)], -1)
    elif render_mode in ("D", "ED"):
        cols = depths[..., None]
        if backgrounds is not None:
            backgrounds = backgrounds.new_zeros(C, 1)

    if packed:
        cam_ids, gauss_ids = torch.nonzero(radii > 0, as_tuple=True)  # camera-major order
        radii = radii[cam_ids, gauss_ids]
        means2d = means2d[cam_ids, gauss_ids]
        depths = depths[cam_ids, gauss_ids]
        conics = conics[cam_ids, gauss_ids]
        opac = opac[cam_ids, gauss_ids]
        cols = cols[cam_ids, gauss_ids]
        isect = _intersect(means2d, radii, depths, width, height, tile_size,
                           camera_ids=cam_ids, n_cameras=C)
    else:
        cam_ids = gauss_ids = None
        isect = _intersect(means2d, radii, depths, width, height, tile_size)

    tile_w, tile_h = tile_grid(width, height, tile_size)
    meta = {
        "camera_ids": cam_ids,
        "gaussian_ids": gauss_ids,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "conics": conics,
        "opacities": opac,
        "tile_width": tile_w,
        "tile_height": tile_h,
        "tiles_per_gauss": isect.tiles_per_gauss,
        "isect_ids": isect.isect_ids,
        "flatten_ids": isect.flatten_ids,
        "isect_offsets": isect.isect_offsets,
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": C,
    }
    render_colors, render_alphas = rasterize_pixels(
        means2d, conics, cols, opac, isect.isect_offsets, isect.flatten_ids, width, height,
        tile_size, backgrounds, absgrad=absgrad, chunk_elems=chunk_elems,
    )
    if render_mode in ("ED", "RGB+ED"):
        render_colors = torch.cat(
            [render_colors[..., :-1], render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], -1
        )
    return render_colors, render_alphas, meta
