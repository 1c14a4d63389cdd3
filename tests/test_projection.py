"""Projection, tile intersection and SH of gsplat_patch against gsplat 1.4.0's own
torch references (when importable) and against closed forms written here."""

import math

import pytest
import torch

from gsplat_patch import intersect_tiles, project_gaussians, spherical_harmonics
from gsplat_patch.projection import quat_scale_to_covar
from gsplat_patch.tiles import _intersect

# Small tensors gain nothing from threads, and on a shared machine they lose a lot.

W, H = 40, 30


def make_scene(N=200, C=3, width=W, height=H, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(N, 3, generator=g) * 0.7
    quats = torch.randn(N, 4, generator=g)
    scales = torch.rand(N, 3, generator=g) * 0.15 + 0.01
    viewmats = []
    for c in range(C):
        a = 0.4 * c
        V = torch.eye(4)
        V[:3, :3] = torch.tensor(
            [[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]]
        )
        V[:3, 3] = torch.tensor([0.1 * c, -0.05, 3.0])
        viewmats.append(V)
    Ks = torch.tensor([[0.9 * width, 0, width / 2], [0, 0.8 * width, height / 2 + 1], [0, 0, 1.0]])
    return means, quats, scales, torch.stack(viewmats), Ks[None].repeat(C, 1, 1)


def gsplat_torch_impl():
    try:
        from gsplat.cuda import _torch_impl
    except Exception as e:  # pragma: no cover - depends on the environment
        pytest.skip(f"gsplat's torch reference is not importable here: {e}")
    return _torch_impl


def test_projection_matches_gsplat_torch_reference():
    ref = gsplat_torch_impl()
    means, quats, scales, viewmats, Ks = make_scene()
    ours = project_gaussians(means, quats, scales, viewmats, Ks, W, H)
    covars = quat_scale_to_covar(quats, scales)
    radii, means2d, depths, conics, comp = ref._fully_fused_projection(
        means, covars, viewmats, Ks, W, H, calc_compensations=True
    )
    assert (ours.radii > 0).sum() > 100  # the scene is mostly in view
    assert torch.equal(ours.radii, radii)
    k = radii > 0
    torch.testing.assert_close(ours.means2d[k], means2d[k], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(ours.conics[k], conics[k], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(ours.depths[k], depths[k])
    torch.testing.assert_close(ours.compensations[k], comp[k], atol=1e-6, rtol=1e-5)


def test_isotropic_gaussian_closed_form():
    # A sphere of std s at depth z on the optical axis: a disc of std f*s/z, blurred by eps2d.
    f, s, z = 50.0, 0.1, 2.0
    means = torch.tensor([[0.0, 0.0, z]])
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    scales = torch.full((1, 3), s)
    K = torch.tensor([[[f, 0, 20.0], [0, f, 15.0], [0, 0, 1]]])
    p = project_gaussians(means, quats, scales, torch.eye(4)[None], K, W, H, eps2d=0.3)
    var = (f * s / z) ** 2 + 0.3
    torch.testing.assert_close(p.means2d[0, 0], torch.tensor([20.0, 15.0]))
    torch.testing.assert_close(p.conics[0, 0], torch.tensor([1 / var, 0.0, 1 / var]))
    # 3 sigma of the major axis; gsplat floors the discriminant at 0.01.
    assert p.radii[0, 0].item() == math.ceil(3 * math.sqrt(var + 0.1))
    assert p.depths[0, 0].item() == z
    torch.testing.assert_close(p.compensations[0, 0], torch.tensor((var - 0.3) / var))


def test_culling_rules():
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(5, 1)
    scales = torch.full((5, 3), 0.05)
    means = torch.tensor([
        [0.0, 0.0, 2.0],  # in view
        [0.0, 0.0, -2.0],  # behind the camera
        [0.0, 0.0, 0.005],  # in front of the near plane (0.01)
        [50.0, 0.0, 2.0],  # far off the image to the right
        [0.0, 0.0, 200.0],  # beyond a far plane of 100
    ])
    K = torch.tensor([[[30.0, 0, 20.0], [0, 30.0, 15.0], [0, 0, 1]]])
    p = project_gaussians(means, quats, scales, torch.eye(4)[None], K, W, H, far_plane=100.0)
    assert p.radii[0].tolist()[0] > 0
    assert p.radii[0].tolist()[1:] == [0, 0, 0, 0]
    assert torch.all(p.means2d[0, 1:] == 0) and torch.all(p.conics[0, 1:] == 0)
    # radius_clip drops Gaussians whose radius is at most that many pixels
    r = p.radii[0, 0].item()
    assert project_gaussians(means[:1], quats[:1], scales[:1], torch.eye(4)[None], K, W, H,
                             radius_clip=float(r)).radii.item() == 0


def test_gradients_are_finite_with_culled_gaussians():
    means, quats, scales, viewmats, Ks = make_scene(N=60, C=2)
    means[:10, 2] = -5.0  # behind both cameras
    for x in (means, quats, scales):
        x.requires_grad_(True)
    p = project_gaussians(means, quats, scales, viewmats, Ks, W, H)
    (p.means2d.sum() + p.conics.sum() + p.depths.sum()).backward()
    for x in (means, quats, scales):
        assert torch.isfinite(x.grad).all()
        assert x.grad.abs().sum() > 0


def test_projection_gradient_matches_finite_differences():
    means, quats, scales, viewmats, Ks = make_scene(N=8, C=1)
    args = [means.double(), quats.double(), scales.double()]

    def f(m, q, s):
        p = project_gaussians(m, q, s, viewmats.double(), Ks.double(), W, H)
        keep = (p.radii > 0)[..., None]
        return torch.cat([p.means2d * keep, p.conics * keep], -1)

    for i in range(3):
        def fi(x, i=i):
            a = list(args)
            a[i] = x
            return f(*a)
        assert torch.autograd.gradcheck(fi, (args[i].clone().requires_grad_(True),), eps=1e-6, atol=1e-5)


def naive_tiles(means2d, radii, depths, width, height, tile_size=16):
    """Per Gaussian its tile rectangle, then a plain sort: the meaning of gsplat's
    isect_offsets / flatten_ids."""
    C, N = radii.shape
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    lists = {}
    for c in range(C):
        for n in range(N):
            r = int(radii[c, n])
            if r <= 0:
                continue
            x, y = means2d[c, n].tolist()
            x0 = min(max(math.floor(x / tile_size - r / tile_size), 0), tw)
            x1 = min(max(math.ceil(x / tile_size + r / tile_size), 0), tw)
            y0 = min(max(math.floor(y / tile_size - r / tile_size), 0), th)
            y1 = min(max(math.ceil(y / tile_size + r / tile_size), 0), th)
            for ty in range(y0, y1):
                for tx in range(x0, x1):
                    lists.setdefault((c, ty * tw + tx), []).append((float(depths[c, n]), c * N + n))
    flat, offsets = [], []
    for c in range(C):
        for t in range(tw * th):
            offsets.append(len(flat))
            flat += [i for _, i in sorted(lists.get((c, t), []))]
    return torch.tensor(offsets, dtype=torch.int32).reshape(C, th, tw), torch.tensor(flat, dtype=torch.int32)


@pytest.mark.parametrize("size", [(W, H), (33, 5), (1, 1), (16, 32)])
def test_tiles_match_naive_intersection(size):
    width, height = size
    means, quats, scales, viewmats, Ks = make_scene(N=120, C=2, width=width, height=height)
    p = project_gaussians(means, quats, scales, viewmats, Ks, width, height)
    offsets, flat = intersect_tiles(p.means2d, p.radii, p.depths, width, height)
    ref_offsets, ref_flat = naive_tiles(p.means2d, p.radii, p.depths, width, height)
    assert offsets.dtype == torch.int32 and flat.dtype == torch.int32
    assert torch.equal(offsets, ref_offsets)
    assert torch.equal(flat, ref_flat)


def test_tiles_match_gsplat_torch_reference():
    ref = gsplat_torch_impl()
    means, quats, scales, viewmats, Ks = make_scene(N=150, C=3)
    p = project_gaussians(means, quats, scales, viewmats, Ks, W, H)
    tw, th = math.ceil(W / 16), math.ceil(H / 16)
    tiles_per_gauss, isect_ids, flatten_ids = ref._isect_tiles(p.means2d, p.radii, p.depths, 16, tw, th)
    offsets = ref._isect_offset_encode(isect_ids, 3, tw, th)
    ours = _intersect(p.means2d, p.radii, p.depths, W, H, 16)
    assert torch.equal(ours.flatten_ids, flatten_ids)
    assert torch.equal(ours.isect_offsets, offsets)
    assert torch.equal(ours.isect_ids, isect_ids)
    assert torch.equal(ours.tiles_per_gauss, tiles_per_gauss)


def test_no_gaussian_in_view_gives_empty_intersections():
    means, quats, scales, viewmats, Ks = make_scene(N=20, C=2)
    means[:, 2] = -10.0 - means[:, 2].abs()  # all behind
    viewmats[:, :3, :3] = torch.eye(3)
    p = project_gaussians(means, quats, scales, viewmats, Ks, W, H)
    offsets, flat = intersect_tiles(p.means2d, p.radii, p.depths, W, H)
    assert flat.numel() == 0 and torch.all(offsets == 0) and offsets.shape == (2, 2, 3)


def test_sh_matches_gsplat_torch_reference():
    ref = gsplat_torch_impl()
    g = torch.Generator().manual_seed(1)
    dirs = torch.randn(64, 3, generator=g) * 3
    coeffs = torch.randn(64, 25, 3, generator=g)
    for degree in range(5):
        n = (degree + 1) ** 2
        ours = spherical_harmonics(degree, dirs, coeffs[:, :n])
        torch.testing.assert_close(ours, ref._spherical_harmonics(degree, dirs, coeffs[:, :n]),
                                   atol=1e-5, rtol=1e-5)
        # extra (inactive) bands are ignored
        torch.testing.assert_close(spherical_harmonics(degree, dirs, coeffs), ours)


def test_sh_low_degrees_closed_form():
    dirs = torch.tensor([[0.0, 0.0, 2.0], [3.0, 0.0, 0.0]])
    coeffs = torch.zeros(2, 4, 3)
    coeffs[:, 0] = 1.0
    coeffs[:, 2] = 1.0  # the z band
    out = spherical_harmonics(1, dirs, coeffs)
    y0, y1 = 0.5 / math.sqrt(math.pi), math.sqrt(3 / (4 * math.pi))
    torch.testing.assert_close(out[0], torch.full((3,), y0 + y1))
    torch.testing.assert_close(out[1], torch.full((3,), y0))
    with pytest.raises(ValueError, match="B >= "):
        spherical_harmonics(2, dirs, coeffs)
