"""The public contributor hook: gsplat_patch.contributors / contributors_from_meta,
their dispatch between the torch path and the CUDA kernel, and their input checks."""

import importlib
import sys
import types

import pytest
import torch

import gsplat_patch as gp
from gsplat_patch import contributors, contributors_from_meta, rasterization

from test_rasterize import H, W, make_scene, reference


# gsplat_patch.contributors is the function; the module behind it:
contributors_module = importlib.import_module("gsplat_patch.contributors")

KEYS = ("means", "quats", "scales", "opacities")


@pytest.fixture(scope="module")
def scene():
    s = make_scene(N=120, C=2, seed=4)
    return s, reference(s, min_stopped=10)


def call(s, **kw):
    return contributors(*(s[k] for k in KEYS), s["viewmats"], s["Ks"], W, H, **kw)


def test_contributors_equal_naive_loop(scene):
    s, (p, opac, offsets, flat, lists, T) = scene
    out = call(s, K=64)
    assert isinstance(out, gp.Contributors)
    assert out.ids.shape == out.weights.shape == (2, H, W, 64)
    assert out.ids.dtype == torch.int64 and out.weights.dtype == torch.float32
    for c in range(2):
        for y in range(H):
            for x in range(W):
                ref = sorted(lists[c][y][x], key=lambda t: -t[1])
                n = len(ref)
                assert out.ids[c, y, x, :n].tolist() == [i for i, _ in ref]
                torch.testing.assert_close(out.weights[c, y, x, :n], torch.tensor([w for _, w in ref]),
                                           atol=1e-6, rtol=0)
                assert (out.ids[c, y, x, n:] == -1).all() and (out.weights[c, y, x, n:] == 0).all()


def test_weights_reproduce_the_render(scene):
    s, _ = scene
    rgb, alpha, _ = rasterization(*(s[k] for k in KEYS), s["colors"], s["viewmats"], s["Ks"],
                                  W, H, packed=False)
    ids, w = call(s, K=64)
    torch.testing.assert_close(w.sum(-1, keepdim=True), alpha, atol=1e-5, rtol=0)
    col = torch.where((ids >= 0)[..., None], s["colors"][ids.clamp(min=0)], torch.zeros(()))
    torch.testing.assert_close((w[..., None] * col).sum(-2), rgb, atol=1e-5, rtol=0)


def test_top_k_sorted_and_truncated(scene):
    s, _ = scene
    full = call(s, K=64)
    top = call(s, K=4)
    torch.testing.assert_close(top.weights, full.weights[..., :4])
    assert torch.all(top.weights[..., :-1] >= top.weights[..., 1:])


@pytest.mark.parametrize("packed", [False, True])
def test_from_meta_equals_direct_call(scene, packed):
    s, _ = scene
    _, _, meta = rasterization(*(s[k] for k in KEYS), s["colors"], s["viewmats"], s["Ks"], W, H,
                               packed=packed)
    a = contributors_from_meta(meta, K=6)
    b = call(s, K=6)
    assert torch.equal(a.ids, b.ids)
    torch.testing.assert_close(a.weights, b.weights)


def test_one_camera_and_several(scene):
    s, _ = scene
    both = call(s, K=5)
    for c in range(2):
        one = contributors(*(s[k] for k in KEYS), s["viewmats"][c:c + 1], s["Ks"][c:c + 1], W, H, K=5)
        assert torch.equal(one.ids, both.ids[c:c + 1])
        torch.testing.assert_close(one.weights, both.weights[c:c + 1])


def test_tensors_that_require_grad_are_accepted(scene):
    s, _ = scene
    params = [s[k].clone().requires_grad_(True) for k in KEYS]
    out = contributors(*params, s["viewmats"], s["Ks"], W, H, K=3)
    assert not out.weights.requires_grad


# ----------------------------------------------------------------------------- dispatch


def _fake_cuda(available, calls):
    mod = types.ModuleType("gsplat_patch._cuda")

    def is_available():
        calls.append("available")
        if available == "raise":
            raise RuntimeError("build failed")
        return available

    def contributors_fwd(*args):
        calls.append("fwd")
        raise AssertionError("the kernel must not run in this test")

    mod.available = is_available
    mod.contributors_fwd = contributors_fwd
    return mod


def test_cpu_tensors_never_touch_the_cuda_module(scene, monkeypatch):
    s, _ = scene
    calls = []
    monkeypatch.setitem(sys.modules, "gsplat_patch._cuda", _fake_cuda(True, calls))
    out = call(s, K=2)
    assert calls == [] and out.ids.shape[-1] == 2
    with pytest.raises(ValueError, match="backend='cuda' needs CUDA tensors"):
        call(s, K=2, backend="cuda")


def test_backend_choice_for_cuda_tensors(monkeypatch):
    dev = torch.device("cuda")
    calls = []
    # no module -> torch (auto) or an error (cuda)
    monkeypatch.setitem(sys.modules, "gsplat_patch._cuda", None)  # import raises ImportError
    assert contributors_module._pick_backend("auto", dev) is None
    with pytest.raises(ValueError, match="not available"):
        contributors_module._pick_backend("cuda", dev)
    # a module that cannot run, or whose build fails -> torch
    for available in (False, "raise"):
        monkeypatch.setitem(sys.modules, "gsplat_patch._cuda", _fake_cuda(available, calls))
        assert contributors_module._pick_backend("auto", dev) is None
    # a working module is used, unless torch is asked for
    fake = _fake_cuda(True, calls)
    monkeypatch.setitem(sys.modules, "gsplat_patch._cuda", fake)
    assert contributors_module._pick_backend("auto", dev) is fake
    assert contributors_module._pick_backend("cuda", dev) is fake
    assert contributors_module._pick_backend("torch", dev) is None
    # past the kernel's own limits (its MAX_K, MAX_TILE_SIZE) auto goes to torch
    fake.MAX_K, fake.MAX_TILE_SIZE = 64, 16
    assert contributors_module._pick_backend("auto", dev, K=64) is fake
    assert contributors_module._pick_backend("auto", dev, K=65) is None
    assert contributors_module._pick_backend("auto", dev, K=8, tile_size=32) is None
    with pytest.raises(ValueError, match="K <= 64"):
        contributors_module._pick_backend("cuda", dev, K=100)
    with pytest.raises(ValueError, match="backend must be one of"):
        contributors_module._pick_backend("metal", dev)


# ---------------------------------------------------------------------------- bad input


def _bad(s, **changes):
    args = {k: s[k] for k in KEYS + ("viewmats", "Ks")}
    kw = {"width": W, "height": H, "K": 4}
    for k, v in changes.items():
        (args if k in args else kw)[k] = v
    return lambda: contributors(*(args[k] for k in KEYS + ("viewmats", "Ks")), **kw)


@pytest.mark.parametrize("change, message", [
    (lambda s: {"viewmats": s["viewmats"][0]}, r"viewmats must be a \[C, 4, 4\].*got \(4, 4\)"),
    (lambda s: {"viewmats": s["viewmats"][:, :3]}, r"viewmats must be a \[C, 4, 4\]"),
    (lambda s: {"Ks": s["Ks"][:, :2]}, r"Ks must be a \[C, 3, 3\]"),
    (lambda s: {"Ks": s["Ks"][:1]}, r"same cameras: 2 viewmats vs 1 Ks"),
    (lambda s: {"means": s["means"][:, :2]}, r"means must be an \[N, 3\].*\(120, 2\)"),
    (lambda s: {"quats": s["quats"][:10]}, r"quats must have shape \[120, 4\]"),
    (lambda s: {"opacities": s["opacities"][:, None]}, r"opacities must have shape \[120\].*squeeze"),
    (lambda s: {"means": s["means"].clone().index_fill_(0, torch.tensor([7]), float("nan"))},
     r"means contains NaN or inf \(first bad rows: \[7\]\)"),
    (lambda s: {"scales": s["scales"].clone().index_fill_(0, torch.tensor([3]), float("inf"))},
     r"scales contains NaN or inf"),
    (lambda s: {"quats": s["quats"].clone().index_fill_(0, torch.tensor([2]), float("nan"))},
     r"quats contains NaN or inf"),
    (lambda s: {"opacities": s["opacities"].clone().index_fill_(0, torch.tensor([0]), float("nan"))},
     r"opacities contains NaN or inf"),
    (lambda s: {"viewmats": s["viewmats"].clone().fill_(float("nan"))}, r"viewmats contains NaN"),
    (lambda s: {"quats": s["quats"].clone().index_fill_(0, torch.tensor([5]), 0.0)},
     r"zero-length at Gaussian indices \[5\]"),
    (lambda s: {"opacities": s["opacities"] * 10 - 5}, r"opacities must lie in \[0, 1\].*sigmoid"),
    (lambda s: {"scales": s["scales"].log()}, r"scales must be >= 0.*exp"),
    (lambda s: {"K": 0}, r"K must be an int >= 1.*got 0"),
    (lambda s: {"K": 2.5}, r"K must be an int >= 1"),
    (lambda s: {"width": 0}, r"width must be a positive int.*got 0"),
    (lambda s: {"height": -3}, r"height must be a positive int.*got -3"),
    (lambda s: {"width": 20.0}, r"width must be a positive int"),
])
def test_bad_input_is_explained(scene, change, message):
    s, _ = scene
    with pytest.raises(ValueError, match=message):
        _bad(s, **change(s))()


def test_bad_meta_is_explained():
    with pytest.raises(ValueError, match=r"meta lacks \['isect_offsets', 'flatten_ids'"):
        contributors_from_meta({"means2d": torch.zeros(1, 1, 2), "conics": torch.zeros(1, 1, 3),
                                "opacities": torch.zeros(1, 1), "width": 4, "height": 4,
                                "tile_size": 16}, K=2)
    with pytest.raises(ValueError, match="K must be an int >= 1"):
        contributors_from_meta({}, K=0)
