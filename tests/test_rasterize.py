"""The torch rasteriser against a naive per-pixel loop written here.

The reference takes the projection (project_gaussians), then for every pixel walks all
Gaussians whose gsplat tile footprint covers the pixel's tile, nearest first, with a
sequential transmittance in Python floats. Nothing of gsplat_patch's compositing,
tiling or sorting is reused.
"""

import math

import pytest
import torch

import gsplat_patch as gp
from gsplat_patch import (
    intersect_tiles,
    project_gaussians,
    rasterization,
    rasterize_contributors,
    rasterize_pixels,
)

# Small tensors gain nothing from threads, and on a shared machine they lose a lot.

W, H = 20, 17  # not multiples of 16: a partial tile on each axis


def make_scene(N=150, C=1, width=W, height=H, seed=0, D=3):
    """Random Gaussians in front of C cameras looking down +z from z = -3: a dense
    cluster in the middle (pixels there saturate) and sparse small ones around it."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(N, 3, generator=g) * 0.6
    quats = torch.randn(N, 4, generator=g)
    scales = torch.rand(N, 3, generator=g) * 0.12 + 0.01
    means[: N // 2] *= 0.33
    scales[: N // 2] *= 2.0
    # Mostly opaque, some fully (alpha hits the 0.999 clamp), so that many pixels
    # saturate and stop (T would fall to 1e-4) within the scene.
    opacities = 0.2 + 0.8 * torch.rand(N, generator=g)
    opacities[::7] = 1.0
    colors = torch.rand(N, D, generator=g)
    viewmats = []
    for c in range(C):
        a = 0.35 * c
        V = torch.eye(4)
        V[:3, :3] = torch.tensor(
            [[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]]
        )
        V[:3, 3] = torch.tensor([0.05 * c, 0.0, 3.0])
        viewmats.append(V)
    f = 1.1 * max(width, height)
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                viewmats=torch.stack(viewmats), Ks=K[None].repeat(C, 1, 1))


def naive_weights(means2d, conics, opacities, radii, depths, width, height, tile_size=16):
    """Per pixel, the list [(gaussian_index, weight)] in compositing order, and T_final.

    Returns lists[c][y][x], T[c][y][x] and the number of pixels that stopped early."""
    C, N = radii.shape
    m, q, o = means2d.tolist(), conics.tolist(), opacities.tolist()
    r, d = radii.tolist(), depths.tolist()
    out, T_out = [], []
    n_stopped = 0
    for c in range(C):
        # tile footprint of each Gaussian (gsplat: floor/ceil of (mean -+ radius) / tile)
        rect = {}
        for n in range(N):
            if r[c][n] <= 0:
                continue
            x, y = m[c][n]
            t = r[c][n] / tile_size
            rect[n] = (math.floor(x / tile_size - t), math.ceil(x / tile_size + t),
                       math.floor(y / tile_size - t), math.ceil(y / tile_size + t))
        order = sorted(rect, key=lambda n: (d[c][n], n))
        rows, T_rows = [], []
        for py in range(height):
            row, T_row = [], []
            for px in range(width):
                tx, ty = px // tile_size, py // tile_size
                T, lst = 1.0, []
                for n in order:
                    x0, x1, y0, y1 = rect[n]
                    if not (x0 <= tx < x1 and y0 <= ty < y1):
                        continue
                    a, b, cc = q[c][n]
                    dx, dy = m[c][n][0] - (px + 0.5), m[c][n][1] - (py + 0.5)
                    sigma = 0.5 * (a * dx * dx + cc * dy * dy) + b * dx * dy
                    alpha = min(0.999, o[c][n] * math.exp(-sigma))
                    if sigma < 0 or alpha < 1 / 255:
                        continue
                    next_T = T * (1 - alpha)
                    if next_T <= 1e-4:
                        n_stopped += 1
                        break
                    lst.append((n, alpha * T))
                    T = next_T
                row.append(lst)
                T_row.append(T)
            rows.append(row)
            T_rows.append(T_row)
        out.append(rows)
        T_out.append(T_rows)
    return out, T_out, n_stopped


def naive_render(lists, T, colors, backgrounds=None):
    """colors [C, N, D] -> image [C, H, W, D], alpha [C, H, W, 1] from naive_weights."""
    C, Hh, Ww = len(lists), len(lists[0]), len(lists[0][0])
    D = colors.shape[-1]
    img = torch.zeros(C, Hh, Ww, D, dtype=torch.float64)
    alpha = torch.zeros(C, Hh, Ww, 1, dtype=torch.float64)
    cols = colors.double()
    for c in range(C):
        for y in range(Hh):
            for x in range(Ww):
                for n, w in lists[c][y][x]:
                    img[c, y, x] += w * cols[c, n]
                alpha[c, y, x, 0] = 1 - T[c][y][x]
                if backgrounds is not None:
                    img[c, y, x] += T[c][y][x] * backgrounds[c].double()
    return img.float(), alpha.float()


def project(scene, width=W, height=H, **kw):
    p = project_gaussians(scene["means"], scene["quats"], scene["scales"], scene["viewmats"],
                          scene["Ks"], width, height, **kw)
    offsets, flat = intersect_tiles(p.means2d, p.radii, p.depths, width, height)
    C = scene["viewmats"].shape[0]
    opac = scene["opacities"][None].expand(C, -1)
    return p, opac, offsets, flat


def reference(scene, width=W, height=H, min_stopped=0):
    p, opac, offsets, flat = project(scene, width, height)
    lists, T, n_stopped = naive_weights(p.means2d, p.conics, opac, p.radii, p.depths, width,
                                        height)
    assert n_stopped >= min_stopped  # the scene exercises the T <= 1e-4 stop
    return p, opac, offsets, flat, lists, T


@pytest.fixture(scope="module")
def scene2():
    """Two cameras, 150 Gaussians, with its naive reference."""
    s = make_scene(N=150, C=2)
    return s, reference(s, min_stopped=30)


@pytest.mark.parametrize("grad", [False, True])
def test_render_matches_naive_loop(scene2, grad):
    s, (p, opac, offsets, flat, lists, T) = scene2
    C = 2
    colors = s["colors"][None].expand(C, -1, -1).clone().requires_grad_(grad)
    bg = torch.tensor([[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]])
    img, alpha = rasterize_pixels(p.means2d, p.conics, colors, opac, offsets, flat, W, H,
                                  backgrounds=bg)
    ref_img, ref_alpha = naive_render(lists, T, colors.detach(), bg)
    assert img.shape == (C, H, W, 3) and alpha.shape == (C, H, W, 1)
    assert ref_alpha.max() > 0.9 and ref_alpha.min() < 0.1  # opaque and empty pixels
    torch.testing.assert_close(img, ref_img, atol=1e-5, rtol=0)
    torch.testing.assert_close(alpha, ref_alpha, atol=1e-5, rtol=0)


def test_contributors_equal_naive_lists(scene2):
    s, (p, opac, offsets, flat, lists, T) = scene2
    K = max(len(l) for cam in lists for row in cam for l in row)
    assert K > 5
    ids, w = rasterize_contributors(p.means2d, p.conics, opac, offsets, flat, W, H, K + 2)
    assert ids.dtype == torch.int64 and w.dtype == torch.float32
    for c in range(2):
        for y in range(H):
            for x in range(W):
                ref = sorted(lists[c][y][x], key=lambda t: -t[1])
                n = len(ref)
                assert (ids[c, y, x, n:] == -1).all() and (w[c, y, x, n:] == 0).all()
                got = dict(zip(ids[c, y, x, :n].tolist(), w[c, y, x, :n].tolist()))
                assert set(got) == {i for i, _ in ref}
                for i, wi in ref:
                    assert abs(got[i] - wi) < 1e-6


def test_contributor_sums_equal_rendered_alpha_and_rgb(scene2):
    s, (p, opac, offsets, flat, lists, T) = scene2
    colors = s["colors"][None].expand(2, -1, -1)
    img, alpha = rasterize_pixels(p.means2d, p.conics, colors, opac, offsets, flat, W, H)
    ids, w = rasterize_contributors(p.means2d, p.conics, opac, offsets, flat, W, H, 64)
    torch.testing.assert_close(w.sum(-1, keepdim=True), alpha, atol=1e-5, rtol=0)
    c = torch.where((ids >= 0)[..., None], s["colors"][ids.clamp(min=0)], torch.zeros(()))
    torch.testing.assert_close((w[..., None] * c).sum(-2), img, atol=1e-5, rtol=0)


def test_top_k_are_the_k_largest(scene2):
    s, (p, opac, offsets, flat, lists, T) = scene2
    ids_all, w_all = rasterize_contributors(p.means2d, p.conics, opac, offsets, flat, W, H, 64)
    for K in (1, 3):
        ids, w = rasterize_contributors(p.means2d, p.conics, opac, offsets, flat, W, H, K)
        assert ids.shape == (2, H, W, K)
        torch.testing.assert_close(w, w_all[..., :K])
        assert torch.all(w[..., :-1] >= w[..., 1:])
        # same ids, up to the order of exactly equal weights
        assert ((ids == ids_all[..., :K]) | (w == 0)).float().mean() > 0.999


def test_gradient_identity(scene2):
    """Render zero colours of D channels, dot with a target image, backpropagate:
    colors.grad[i] = sum_p w_i(p) * target(p)."""
    s, (p, opac, offsets, flat, lists, T) = scene2
    C, N, D = 2, s["means"].shape[0], 5
    target = torch.randn(C, H, W, D, generator=torch.Generator().manual_seed(3))
    colors = torch.zeros(N, D, requires_grad=True)
    img, _ = rasterize_pixels(p.means2d, p.conics, colors[None].expand(C, -1, -1), opac,
                              offsets, flat, W, H)
    (img * target).sum().backward()
    ref = torch.zeros(N, D, dtype=torch.float64)
    for c in range(C):
        for y in range(H):
            for x in range(W):
                for n, w in lists[c][y][x]:
                    ref[n] += w * target[c, y, x].double()
    torch.testing.assert_close(colors.grad, ref.float(), atol=1e-5, rtol=1e-5)


def test_chunk_budget_does_not_change_results():
    s = make_scene(N=300, C=2, width=40, height=35)
    p, opac, offsets, flat = project(s, 40, 35)
    colors = s["colors"][None].expand(2, -1, -1).clone().requires_grad_(True)
    means2d = p.means2d.detach().requires_grad_(True)
    outs = []
    for chunk in (256, 1 << 24):  # 256: one tile's pixels at a time, checkpointed batches
        img, alpha = rasterize_pixels(means2d, p.conics, colors, opac, offsets, flat, 40, 35,
                                      chunk_elems=chunk, absgrad=True)
        ids, w = rasterize_contributors(means2d, p.conics, opac, offsets, flat, 40, 35, 6,
                                        chunk_elems=chunk)
        (img.square().sum() + alpha.sum()).backward()
        outs.append((img.detach(), alpha.detach(), ids, w, colors.grad.clone(), means2d.grad.clone(),
                     means2d.absgrad.clone()))
        colors.grad = None
        means2d.grad = None
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_render_gradient_matches_finite_differences():
    s = make_scene(N=12, C=1, width=10, height=9)
    p, opac, offsets, flat = project(s, 10, 9)
    args = [p.means2d.double(), p.conics.double(), s["colors"][None].double(), opac.double()]
    target = torch.randn(1, 9, 10, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def loss(*a):
        img, alpha = rasterize_pixels(a[0], a[1], a[2], a[3], offsets, flat, 10, 9)
        return (img * target).sum() + alpha.sum()

    for i in range(4):
        x = args[i].clone().requires_grad_(True)
        a = list(args)
        a[i] = x
        loss(*a).backward()
        # central differences on a few entries
        flat_x = args[i].reshape(-1)
        for j in torch.randperm(flat_x.numel(), generator=torch.Generator().manual_seed(i))[:6]:
            e = torch.zeros_like(flat_x)
            e[j] = 1e-6
            a_p, a_m = list(args), list(args)
            a_p[i] = (flat_x + e).reshape(args[i].shape)
            a_m[i] = (flat_x - e).reshape(args[i].shape)
            fd = (loss(*a_p) - loss(*a_m)) / 2e-6
            assert abs(fd.item() - x.grad.reshape(-1)[j].item()) < 1e-4 * max(1.0, abs(fd.item()))


# ----------------------------------------------------------------------------- edge cases


def test_no_gaussian_in_view():
    s = make_scene(N=30, C=2)
    s["means"][:, 2] = -8.0  # behind the cameras (they sit at z = -3 looking at +z)
    img, alpha, meta = rasterization(s["means"], s["quats"], s["scales"], s["opacities"],
                                     s["colors"], s["viewmats"], s["Ks"], W, H, packed=False,
                                     backgrounds=torch.ones(2, 3))
    assert (meta["radii"] == 0).all() and meta["flatten_ids"].numel() == 0
    assert (alpha == 0).all() and (img == 1).all()
    ids, w = gp.contributors(s["means"], s["quats"], s["scales"], s["opacities"], s["viewmats"],
                             s["Ks"], W, H, K=4)
    assert (ids == -1).all() and (w == 0).all()


def test_gaussians_behind_the_camera_do_not_render():
    s = make_scene(N=60, C=1)
    behind = dict(s)
    behind["means"] = torch.cat([s["means"], s["means"][:20] * torch.tensor([1, 1, 0]) - torch.tensor([0, 0, 4.0])])
    for k in ("quats", "scales", "opacities", "colors"):
        behind[k] = torch.cat([s[k], s[k][:20]])
    a = rasterization(**{k: s[k] for k in ("means", "quats", "scales", "opacities", "colors",
                                           "viewmats", "Ks")}, width=W, height=H, packed=False)
    b = rasterization(**{k: behind[k] for k in ("means", "quats", "scales", "opacities", "colors",
                                                "viewmats", "Ks")}, width=W, height=H, packed=False)
    torch.testing.assert_close(a[0], b[0])
    assert (b[2]["radii"][0, 60:] == 0).all()


def test_zero_opacity_contributes_nothing():
    s = make_scene(N=80, C=1)
    p, opac, offsets, flat = project(s)
    zero = opac.clone()
    zero[:, ::2] = 0.0
    ids, w = rasterize_contributors(p.means2d, p.conics, zero, offsets, flat, W, H, 64)
    assert not torch.isin(ids, torch.arange(0, 80, 2)).any()
    img, alpha = rasterize_pixels(p.means2d, p.conics, s["colors"][None], torch.zeros_like(opac),
                                  offsets, flat, W, H)
    assert (alpha == 0).all() and (img == 0).all()


def test_one_pixel_image():
    s = make_scene(N=40, C=1, width=1, height=1)
    p, opac, offsets, flat, lists, T = reference(s, 1, 1)
    assert len(lists[0][0][0]) > 0
    img, alpha = rasterize_pixels(p.means2d, p.conics, s["colors"][None], opac, offsets, flat, 1, 1)
    ref_img, ref_alpha = naive_render(lists, T, s["colors"][None])
    torch.testing.assert_close(img, ref_img, atol=1e-5, rtol=0)
    torch.testing.assert_close(alpha, ref_alpha, atol=1e-5, rtol=0)


@pytest.mark.parametrize("size", [(33, 5), (16, 16), (3, 40)])
def test_other_image_sizes(size):
    width, height = size
    s = make_scene(N=60, C=1, width=width, height=height, seed=2)
    p, opac, offsets, flat, lists, T = reference(s, width, height)
    img, alpha = rasterize_pixels(p.means2d, p.conics, s["colors"][None], opac, offsets, flat,
                                  width, height)
    ref_img, ref_alpha = naive_render(lists, T, s["colors"][None])
    torch.testing.assert_close(img, ref_img, atol=1e-5, rtol=0)
    torch.testing.assert_close(alpha, ref_alpha, atol=1e-5, rtol=0)


def test_several_cameras_render_as_one_each():
    s = make_scene(N=100, C=3)
    keys = ("means", "quats", "scales", "opacities", "colors")
    img, alpha, _ = rasterization(*(s[k] for k in keys), s["viewmats"], s["Ks"], W, H, packed=False)
    for c in range(3):
        img_c, alpha_c, _ = rasterization(*(s[k] for k in keys), s["viewmats"][c:c + 1],
                                          s["Ks"][c:c + 1], W, H, packed=False)
        torch.testing.assert_close(img[c:c + 1], img_c)
        torch.testing.assert_close(alpha[c:c + 1], alpha_c)


# -------------------------------------------------------------- gsplat-compatible front end


def _render(s, **kw):
    keys = ("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks")
    return rasterization(*(s[k] for k in keys), W, H, **kw)


def test_render_modes(scene2):
    s, (p, opac, offsets, flat, lists, T) = scene2
    rgb, alpha, meta = _render(s, packed=False, render_mode="RGB")
    d_img, _, _ = _render(s, packed=False, render_mode="D")
    ed_img, _, _ = _render(s, packed=False, render_mode="ED")
    rgbd, _, _ = _render(s, packed=False, render_mode="RGB+D")
    rgbed, _, _ = _render(s, packed=False, render_mode="RGB+ED")
    ref_d, _ = naive_render(lists, T, p.depths[..., None])
    torch.testing.assert_close(d_img, ref_d, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(ed_img, ref_d / alpha.clamp(min=1e-10), atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(rgbd, torch.cat([rgb, d_img], -1))
    torch.testing.assert_close(rgbed, torch.cat([rgb, ed_img], -1))
    # backgrounds apply to the colour channels only, as in gsplat
    bg = torch.rand(2, 3)
    rgbd_bg, _, _ = _render(s, packed=False, render_mode="RGB+D", backgrounds=bg)
    torch.testing.assert_close(rgbd_bg[..., :3], rgb + (1 - alpha) * bg[:, None, None])
    torch.testing.assert_close(rgbd_bg[..., 3:], d_img)


def test_packed_equals_unpacked(scene2):
    s, _ = scene2
    a = _render(s, packed=False)
    b = _render(s, packed=True)
    torch.testing.assert_close(a[0], b[0])
    torch.testing.assert_close(a[1], b[1])
    mb = b[2]
    assert mb["means2d"].dim() == 2 and mb["camera_ids"].shape == mb["gaussian_ids"].shape
    torch.testing.assert_close(mb["means2d"], a[2]["means2d"][mb["camera_ids"], mb["gaussian_ids"]])
    with pytest.raises(ValueError, match="sparse_grad"):
        _render(s, packed=True, sparse_grad=True)


def test_sh_colours_are_shifted_and_clamped(scene2):
    s, _ = scene2
    N = s["means"].shape[0]
    sh = torch.randn(N, 16, 3, generator=torch.Generator().manual_seed(5)) * 0.5
    keys = ("means", "quats", "scales", "opacities")
    img, alpha, meta = rasterization(*(s[k] for k in keys), sh, s["viewmats"], s["Ks"], W, H,
                                     sh_degree=2, packed=False)
    campos = torch.linalg.inv(s["viewmats"])[:, :3, 3]
    cols = gp.spherical_harmonics(2, s["means"][None] - campos[:, None], sh[None].expand(2, -1, -1, -1))
    cols = (cols + 0.5).clamp(min=0)
    ref, _, _ = rasterization(*(s[k] for k in keys), cols, s["viewmats"], s["Ks"], W, H, packed=False)
    torch.testing.assert_close(img, ref)


def test_antialiased_scales_opacity_by_compensation(scene2):
    s, (p, opac, offsets, flat, lists, T) = scene2
    img, alpha, meta = _render(s, packed=False, rasterize_mode="antialiased")
    torch.testing.assert_close(meta["opacities"], opac * p.compensations)
    ref_img, ref_alpha = rasterize_pixels(p.means2d, p.conics, s["colors"][None].expand(2, -1, -1),
                                          opac * p.compensations, offsets, flat, W, H)
    torch.testing.assert_close(img, ref_img)


def test_splatfacto_call_and_strategy_meta(scene2):
    """The keyword arguments nerfstudio 1.1.5's splatfacto passes, and the meta keys that
    gsplat's DefaultStrategy reads after backward (means2d grad / absgrad, radii, ...)."""
    s, _ = scene2
    N = s["means"].shape[0]
    means = s["means"][:, :].clone().requires_grad_(True)
    sh = (torch.rand(N, 16, 3) * 0.2).requires_grad_(True)
    render, alpha, info = rasterization(
        means=means, quats=s["quats"], scales=s["scales"], opacities=s["opacities"], colors=sh,
        viewmats=s["viewmats"][:1], Ks=s["Ks"][:1], width=W, height=H, packed=False,
        near_plane=0.01, far_plane=1e10, render_mode="RGB+ED", sh_degree=1, sparse_grad=False,
        absgrad=True, rasterize_mode="classic",
    )
    assert render.shape == (1, H, W, 4)
    for key in ("means2d", "radii", "width", "height", "n_cameras", "gaussian_ids", "conics",
                "opacities", "isect_offsets", "flatten_ids", "tile_size", "depths"):
        assert key in info
    info["means2d"].retain_grad()  # what DefaultStrategy.step_pre_backward does
    (render[..., :3].sum() + alpha.sum()).backward()
    g, ag = info["means2d"].grad, info["means2d"].absgrad
    assert g.shape == ag.shape == (1, N, 2)
    assert (ag >= g.abs() - 1e-6).all() and ag.sum() > g.abs().sum()
    assert means.grad is not None and sh.grad is not None
    assert torch.isfinite(means.grad).all()


def test_unsupported_options_are_refused(scene2):
    s, _ = scene2
    with pytest.raises(ValueError, match="camera_model"):
        _render(s, camera_model="fisheye")
    with pytest.raises(ValueError, match="distributed"):
        _render(s, distributed=True)
    with pytest.raises(ValueError, match="rasterize_mode"):
        _render(s, rasterize_mode="mip")
    with pytest.raises(ValueError, match="render_mode"):
        _render(s, render_mode="RGBD")


def test_absgrad_is_the_sum_of_per_pixel_absolute_gradients():
    """gsplat's absgrad (AbsGS): sum over pixels of |d loss_p / d means2d|."""
    w_, h_ = 7, 6
    s = make_scene(N=25, C=1, width=w_, height=h_, seed=1)
    p, opac, offsets, flat = project(s, w_, h_)
    target = torch.randn(1, h_, w_, 3, generator=torch.Generator().manual_seed(2))
    means2d = p.means2d.detach().requires_grad_(True)
    img, alpha = rasterize_pixels(means2d, p.conics, s["colors"][None], opac, offsets, flat, w_, h_,
                                  absgrad=True)
    ((img * target).sum() + alpha.sum()).backward()
    ref = torch.zeros_like(means2d)
    for y in range(h_):
        for x in range(w_):
            m = means2d.detach().requires_grad_(True)
            img, alpha = rasterize_pixels(m, p.conics, s["colors"][None], opac, offsets, flat, w_, h_)
            ((img[0, y, x] * target[0, y, x]).sum() + alpha[0, y, x].sum()).backward()
            ref += m.grad.abs()
    assert ref.sum() > 0
    torch.testing.assert_close(means2d.absgrad, ref, atol=1e-5, rtol=1e-4)
