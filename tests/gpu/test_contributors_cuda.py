"""The CUDA contributors kernel against independent references, on random scenes.

References: (1) a plain sequential float32 walk of each tile's list written here from the
compositing rule, (2) the project's torch path (gsplat_patch.rasterize), (3) gsplat 1.4.0's
own CUDA render: with K covering every contributor, the weights must sum to its alpha and,
times the colours, to its RGB.
"""

from __future__ import annotations

import math

import pytest
import torch

from gsplat_patch import _cuda

ALPHA_MAX, ALPHA_MIN, T_MIN = 0.999, 1.0 / 255.0, 1e-4


def random_scene(n, C, width, height, *, seed, scale_range=(0.02, 0.12), opacity_range=(0.05, 0.95),
                 device="cuda"):
    """Gaussians in a box in front of C cameras that look down +z from slightly moved spots."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g)
    means = torch.stack([u(n) * 2.4 - 1.2, u(n) * 1.8 - 0.9, u(n) * 3.0 + 2.5], -1)
    quats = torch.randn(n, 4, generator=g)
    lo, hi = scale_range
    scales = torch.exp(math.log(lo) + u(n, 3) * (math.log(hi) - math.log(lo)))
    opacities = opacity_range[0] + u(n) * (opacity_range[1] - opacity_range[0])
    colors = u(n, 3)
    viewmats = torch.eye(4).repeat(C, 1, 1)
    for c in range(C):
        a = 0.08 * c
        viewmats[c, :3, :3] = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0],
                                            [-math.sin(a), 0.0, math.cos(a)]])
        viewmats[c, :3, 3] = torch.tensor([0.1 * c, -0.05 * c, 0.0])
    f = 0.9 * width
    Ks = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]]).repeat(C, 1, 1)
    to = lambda t: t.to(device)
    return tuple(map(to, (means, quats, scales, opacities, colors, viewmats, Ks)))


def gsplat_render(scene, width, height, **kw):
    import gsplat

    means, quats, scales, opacities, colors, viewmats, Ks = scene
    with torch.no_grad():
        rgb, alpha, meta = gsplat.rasterization(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height,
            packed=False, **kw)
    return rgb, alpha, meta


def kernel(meta, K):
    return _cuda.contributors_fwd(meta["means2d"], meta["conics"], meta["opacities"],
                                  meta["isect_offsets"], meta["flatten_ids"], meta["width"],
                                  meta["height"], meta["tile_size"], K)


def reference_contributors(meta, K):
    """Sequential float32 walk of every tile's list (all tiles at once, one list position
    per step), then top-K. Slow but plain: the rule written once more, independently."""
    means2d, conics, opac = meta["means2d"], meta["conics"], meta["opacities"]
    offsets, flat = meta["isect_offsets"], meta["flatten_ids"].long()
    W, H, ts = meta["width"], meta["height"], meta["tile_size"]
    C, N = opac.shape
    dev = opac.device
    th, tw = offsets.shape[1:]
    starts = offsets.reshape(-1).long()
    ends = torch.cat([starts[1:], torch.tensor([flat.numel()], device=dev)])
    n_tiles = starts.numel()
    lengths = ends - starts
    L = int(lengths.max()) if n_tiles else 0
    tile = torch.arange(n_tiles, device=dev)
    cam, t = tile // (th * tw), tile % (th * tw)
    k = torch.arange(ts * ts, device=dev)
    px = ((t % tw)[:, None] * ts + k % ts).float() + 0.5  # [tiles, P]
    py = ((t // tw)[:, None] * ts + k // ts).float() + 0.5
    m2 = means2d.reshape(-1, 2)
    cn = conics.reshape(-1, 3)
    op = opac.reshape(-1)
    T = torch.ones_like(px)
    done = torch.zeros_like(px, dtype=torch.bool)
    all_w = torch.zeros(n_tiles, ts * ts, max(L, 1), device=dev)
    all_id = torch.full((n_tiles, ts * ts, max(L, 1)), -1, dtype=torch.long, device=dev)
    for j in range(L):
        valid_tile = j < lengths
        g = flat[(starts + j).clamp(max=max(flat.numel() - 1, 0))]
        dx = m2[g, 0][:, None] - px
        dy = m2[g, 1][:, None] - py
        a, b, c = cn[g, 0][:, None], cn[g, 1][:, None], cn[g, 2][:, None]
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        alpha = torch.clamp(op[g][:, None] * torch.exp(-sigma), max=ALPHA_MAX)
        ok = valid_tile[:, None] & ~done & (sigma >= 0) & (alpha >= ALPHA_MIN)
        next_T = T * (1 - alpha)
        stop = ok & (next_T <= T_MIN)
        done |= stop
        count = ok & ~stop
        all_w[:, :, j] = torch.where(count, alpha * T, torch.zeros_like(T))
        all_id[:, :, j] = torch.where(count, (g % N)[:, None], torch.full_like(all_id[:, :, j], -1))
        T = torch.where(count, next_T, T)
    kk = min(K, all_w.shape[-1])
    w, idx = torch.topk(all_w, kk, dim=-1)
    ids = torch.gather(all_id, -1, idx)
    ids = torch.where(w > 0, ids, torch.full_like(ids, -1))
    if kk < K:
        w = torch.cat([w, w.new_zeros(*w.shape[:-1], K - kk)], -1)
        ids = torch.cat([ids, ids.new_full((*ids.shape[:-1], K - kk), -1)], -1)
    # [tiles, P, K] -> [C, H, W, K]
    w = w.reshape(C, th, tw, ts, ts, K).permute(0, 1, 3, 2, 4, 5).reshape(C, th * ts, tw * ts, K)
    ids = ids.reshape(C, th, tw, ts, ts, K).permute(0, 1, 3, 2, 4, 5).reshape(C, th * ts, tw * ts, K)
    return ids[:, :H, :W].contiguous(), w[:, :H, :W].contiguous()


def assert_same_contributors(ids, w, ref_ids, ref_w, rtol=1e-5, atol=1e-8):
    assert ids.shape == ref_ids.shape and ids.dtype == torch.int64 and w.dtype == torch.float32
    # Same id set per pixel (order may differ only between equal weights).
    s_ids, order = torch.sort(ids, dim=-1)
    s_ref, order_ref = torch.sort(ref_ids, dim=-1)
    bad = (s_ids != s_ref).any(-1)
    assert not bad.any(), f"{int(bad.sum())} of {bad.numel()} pixels have other id sets"
    # Weights of the same Gaussian agree.
    wa = torch.gather(w, -1, order)
    wb = torch.gather(ref_w, -1, order_ref)
    err = (wa - wb).abs()
    tol = atol + rtol * wb.abs()
    worst = float((err / wb.abs().clamp_min(1e-30)).max())
    assert bool((err <= tol).all()), f"weights differ: max rel err {worst:.3g}"


def assert_well_formed(ids, w, N):
    assert bool(((ids >= -1) & (ids < N)).all())
    assert bool(torch.isfinite(w).all()) and bool((w >= 0).all()) and bool((w < 1).all())
    assert bool(((ids == -1) == (w == 0)).all()), "padding must be id -1 with weight 0"
    assert bool((w[..., :-1] >= w[..., 1:]).all()), "weights must be sorted descending"


def test_kernel_builds_and_loads():
    assert _cuda.available(), f"kernel did not build/load: {_cuda.load_error()!r}"


@pytest.mark.parametrize("K", [1, 3, 8, 16, 32, 64])
def test_matches_sequential_reference(K):
    W, H = 131, 97  # not multiples of the tile size
    scene = random_scene(3000, 2, W, H, seed=K)
    _, _, meta = gsplat_render(scene, W, H)
    ids, w = kernel(meta, K)
    assert ids.shape == (2, H, W, K)
    assert_well_formed(ids, w, 3000)
    ref_ids, ref_w = reference_contributors(meta, K)
    assert_same_contributors(ids, w, ref_ids, ref_w)


def test_saturating_scene_matches_reference():
    # Dense, opaque: most pixels stop at T <= 1e-4, the rule that excludes a Gaussian.
    W, H = 64, 48
    scene = random_scene(4000, 1, W, H, seed=7, scale_range=(0.05, 0.2), opacity_range=(0.6, 0.99))
    _, alpha, meta = gsplat_render(scene, W, H)
    assert float((alpha > 0.999).float().mean()) > 0.5, "scene meant to saturate most pixels"
    for K in (4, 64):
        ids, w = kernel(meta, K)
        ref_ids, ref_w = reference_contributors(meta, K)
        assert_same_contributors(ids, w, ref_ids, ref_w)


@pytest.mark.parametrize("K", [8, 32])
def test_matches_torch_path(K):
    rasterize = pytest.importorskip("gsplat_patch.rasterize")
    W, H = 100, 70
    scene = random_scene(2500, 2, W, H, seed=100 + K)
    _, _, meta = gsplat_render(scene, W, H)
    ids, w = kernel(meta, K)
    ref_ids, ref_w = rasterize.rasterize_contributors(
        meta["means2d"], meta["conics"], meta["opacities"], meta["isect_offsets"],
        meta["flatten_ids"], W, H, K, meta["tile_size"])
    assert_same_contributors(ids, w, ref_ids.to(ids.device), ref_w.to(w.device))


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_weights_reproduce_gsplat_render(mode):
    W, H = 160, 120
    scene = random_scene(2000, 3, W, H, seed=11, scale_range=(0.01, 0.06))
    rgb, alpha, meta = gsplat_render(scene, W, H, rasterize_mode=mode)
    ids, w = kernel(meta, 64)
    assert bool((w[..., -1] == 0).all()), "K=64 must cover every contributor in this scene"
    colors = scene[4]
    wsum = w.sum(-1)
    mix = (w[..., None] * colors[ids.clamp_min(0)]).sum(-2)
    # gsplat builds with --use_fast_math (__expf); allow its rounding, nothing more.
    assert torch.allclose(wsum, alpha[..., 0], atol=2e-5, rtol=0), float((wsum - alpha[..., 0]).abs().max())
    assert torch.allclose(mix, rgb, atol=2e-5, rtol=0), float((mix - rgb).abs().max())
    assert float(alpha.mean()) > 0.05, "scene should cover part of the image"


def test_top_k_is_prefix_of_larger_k():
    W, H = 96, 64
    scene = random_scene(5000, 1, W, H, seed=3)
    _, _, meta = gsplat_render(scene, W, H)
    ids64, w64 = kernel(meta, 64)
    for K in (5, 8, 16, 20, 32):
        ids, w = kernel(meta, K)
        assert torch.equal(w, w64[..., :K])
        assert torch.equal(ids, ids64[..., :K])


def test_repeatable():
    W, H = 128, 96
    scene = random_scene(8000, 2, W, H, seed=5)
    _, _, meta = gsplat_render(scene, W, H)
    a = kernel(meta, 16)
    b = kernel(meta, 16)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_nothing_visible_gives_padding():
    W, H = 50, 40
    means, quats, scales, opacities, colors, viewmats, Ks = random_scene(500, 1, W, H, seed=2)
    means = means * torch.tensor([1.0, 1.0, -1.0], device=means.device)  # all behind the camera
    _, _, meta = gsplat_render((means, quats, scales, opacities, colors, viewmats, Ks), W, H)
    ids, w = kernel(meta, 8)
    assert bool((ids == -1).all()) and bool((w == 0).all())


def test_bad_arguments_say_what_to_do():
    W, H = 32, 32
    _, _, meta = gsplat_render(random_scene(100, 1, W, H, seed=1), W, H)
    with pytest.raises(ValueError, match="K must be"):
        kernel(meta, 65)
    with pytest.raises(ValueError, match="CUDA tensors"):
        _cuda.contributors_fwd(meta["means2d"].cpu(), meta["conics"].cpu(), meta["opacities"].cpu(),
                               meta["isect_offsets"].cpu(), meta["flatten_ids"].cpu(), W, H, 16, 8)
    with pytest.raises(ValueError, match="isect_offsets"):
        _cuda.contributors_fwd(meta["means2d"], meta["conics"], meta["opacities"],
                               meta["isect_offsets"], meta["flatten_ids"], W * 2, H, 16, 8)


def test_dispatch_uses_kernel_for_cuda_tensors():
    contributors = pytest.importorskip("gsplat_patch.contributors")
    W, H = 80, 60
    scene = random_scene(1500, 1, W, H, seed=9)
    _, _, meta = gsplat_render(scene, W, H)
    out = contributors.contributors_from_meta(meta, 8, backend="cuda")
    ids, w = kernel(meta, 8)
    assert torch.equal(out.ids, ids) and torch.equal(out.weights, w)
