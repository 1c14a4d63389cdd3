"""Gaussians: validation, subsets, and the standard 3DGS PLY layout (checked with plyfile)."""

import math

import numpy as np
import plyfile
import pytest
import torch

from lang_splat_vdb.gaussians import (
    SH_C0,
    Gaussians,
    quats_from_rotmats,
    read_ply_vertices,
    rotmats_from_quats,
    write_point_cloud_ply,
)


def random_gaussians(n=50, degree=0, seed=0):
    g = torch.Generator().manual_seed(seed)
    quats = torch.randn(n, 4, generator=g)
    return Gaussians(
        means=torch.randn(n, 3, generator=g),
        quats=quats / quats.norm(dim=1, keepdim=True),
        scales=torch.rand(n, 3, generator=g) * 0.1 + 1e-3,
        opacities=torch.rand(n, generator=g) * 0.98 + 0.01,
        sh=torch.randn(n, (degree + 1) ** 2, 3, generator=g),
    )


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_ply_round_trip(tmp_path, degree):
    g = random_gaussians(degree=degree)
    back = Gaussians.read_ply(g.write_ply(tmp_path / "scene.ply"))
    assert back.n == g.n and back.sh_degree == degree
    torch.testing.assert_close(back.means, g.means, rtol=0, atol=0)
    torch.testing.assert_close(back.quats, g.quats, rtol=0, atol=0)
    torch.testing.assert_close(back.sh, g.sh, rtol=0, atol=0)
    torch.testing.assert_close(back.scales, g.scales, rtol=1e-6, atol=0)
    torch.testing.assert_close(back.opacities, g.opacities, rtol=0, atol=1e-6)


def test_ply_layout_is_the_3dgs_one(tmp_path):
    """Property order, types and encodings as the original 3DGS code writes them, read by plyfile."""
    n, degree = 7, 2
    b = (degree + 1) ** 2
    g = random_gaussians(n=n, degree=degree)
    # sh[i, k, c] = 100 * c + k: the file position of each coefficient says its layout
    g.sh = (100.0 * torch.arange(3)[None, None, :] + torch.arange(b)[None, :, None]).expand(n, b, 3).clone()
    g.opacities[0] = 1.0  # must stay finite in the file
    g.write_ply(tmp_path / "s.ply")

    ply = plyfile.PlyData.read(str(tmp_path / "s.ply"))
    assert ply.text is False and ply.byte_order == "<"
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    expected = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    expected += [f"f_rest_{i}" for i in range(3 * (b - 1))]
    expected += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert names == expected
    assert all(p.val_dtype in ("f4", "float32") for p in vertex.properties)
    data = vertex.data
    np.testing.assert_array_equal(data["f_dc_1"], 100.0)
    # channel-major rest: f_rest_{c * (B - 1) + (k - 1)} holds band k of channel c
    for c in range(3):
        for k in range(1, b):
            np.testing.assert_array_equal(data[f"f_rest_{c * (b - 1) + k - 1}"], 100.0 * c + k)
    np.testing.assert_allclose(data["scale_2"], np.log(g.scales[:, 2].numpy()), rtol=1e-6)
    op = g.opacities[1:].numpy().astype(np.float64)
    np.testing.assert_allclose(data["opacity"][1:], np.log(op) - np.log1p(-op), rtol=1e-5)
    assert np.isfinite(data["opacity"][0]) and 1.0 / (1.0 + np.exp(-data["opacity"][0])) > 0.9999
    np.testing.assert_array_equal(data["rot_0"], g.quats[:, 0].numpy())
    np.testing.assert_array_equal(data["nx"], 0.0)


def test_read_ply_written_by_plyfile_in_another_order(tmp_path):
    """A PLY from another tool (other property order, float64, extra properties) reads right."""
    n = 5
    rng = np.random.default_rng(0)
    cols = {
        "rot_0": rng.uniform(0.5, 1, n), "rot_1": rng.normal(size=n), "rot_2": rng.normal(size=n),
        "rot_3": rng.normal(size=n), "x": rng.normal(size=n), "y": rng.normal(size=n), "z": rng.normal(size=n),
        "scale_0": rng.normal(size=n), "scale_1": rng.normal(size=n), "scale_2": rng.normal(size=n),
        "opacity": rng.normal(size=n), "f_dc_0": rng.normal(size=n), "f_dc_1": rng.normal(size=n),
        "f_dc_2": rng.normal(size=n), "red": rng.integers(0, 255, n),
    }  # fmt: skip
    dtype = [(k, "u1" if k == "red" else "f8") for k in cols]
    arr = np.empty(n, dtype=dtype)
    for k, v in cols.items():
        arr[k] = v
    plyfile.PlyData([plyfile.PlyElement.describe(arr, "vertex")], byte_order="<").write(str(tmp_path / "o.ply"))
    g = Gaussians.read_ply(tmp_path / "o.ply")
    assert g.sh_degree == 0
    np.testing.assert_allclose(g.means[:, 1].numpy(), cols["y"], rtol=1e-6)
    np.testing.assert_allclose(g.scales[:, 0].numpy(), np.exp(cols["scale_0"]), rtol=1e-6)
    np.testing.assert_allclose(g.opacities.numpy(), 1 / (1 + np.exp(-cols["opacity"])), rtol=1e-6)
    np.testing.assert_allclose(g.sh[:, 0, 2].numpy(), cols["f_dc_2"], rtol=1e-6)
    np.testing.assert_allclose(g.quats[:, 1].numpy(), cols["rot_1"], rtol=1e-6)


def test_read_ply_rejects_a_point_cloud(tmp_path):
    write_point_cloud_ply(tmp_path / "pc.ply", np.zeros((3, 3)), np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError, match="not a 3D Gaussian Splatting PLY"):
        Gaussians.read_ply(tmp_path / "pc.ply")


def test_point_cloud_ply_matches_plyfile(tmp_path):
    pts = np.random.default_rng(1).normal(size=(10, 3))
    rgb = np.random.default_rng(2).uniform(size=(10, 3))
    write_point_cloud_ply(tmp_path / "pc.ply", pts, rgb)
    v = plyfile.PlyData.read(str(tmp_path / "pc.ply"))["vertex"]
    assert [p.name for p in v.properties] == ["x", "y", "z", "red", "green", "blue"]
    np.testing.assert_allclose(v.data["x"], pts[:, 0].astype(np.float32))
    np.testing.assert_array_equal(v.data["green"], np.round(rgb[:, 1] * 255).astype(np.uint8))
    ours = read_ply_vertices(tmp_path / "pc.ply")
    np.testing.assert_array_equal(ours["blue"], v.data["blue"])


def test_colour_of_degree_zero():
    rgb = torch.tensor([[0.0, 0.5, 1.0], [0.2, 0.4, 0.6]])
    g = Gaussians.from_rgb(torch.zeros(2, 3), torch.tensor([[1.0, 0, 0, 0]] * 2), torch.ones(2, 3), torch.ones(2), rgb)
    torch.testing.assert_close(0.5 + SH_C0 * g.sh[:, 0], rgb)
    torch.testing.assert_close(g.rgb, rgb)
    assert Gaussians.from_rgb(g.means, g.quats, g.scales, g.opacities, rgb, sh_degree=3).sh.shape == (2, 16, 3)


def test_subset_and_to():
    g = random_gaussians(n=10)
    s = g.subset([3, 1])
    torch.testing.assert_close(s.means, g.means[[3, 1]])
    mask = torch.zeros(10, dtype=torch.bool)
    mask[[0, 9]] = True
    assert g.subset(mask).n == 2
    assert g.to("cpu").n == 10 and len(g) == 10
    with pytest.raises(ValueError, match="range"):
        g.subset([10])
    with pytest.raises(ValueError, match="boolean mask"):
        g.subset(torch.zeros(4, dtype=torch.bool))


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("means", torch.zeros(4, 2), r"means must be \[N, 3\]"),
        ("quats", torch.zeros(3, 4), r"quats must be \[4, 4\]"),
        ("opacities", torch.full((4,), 1.5), r"opacities must lie in \[0, 1\]"),
        ("scales", -torch.ones(4, 3), "scales must be > 0"),
        ("sh", torch.zeros(4, 2, 3), "B must be"),
        ("means", torch.tensor([[0.0, 0, 0]] * 3 + [[math.nan, 0, 0]]), r"NaN or infinite .*\[3\]"),
        ("quats", torch.zeros(4, 4), "zero-length"),
    ],
)
def test_bad_gaussians_are_reported(field, value, message):
    fields = dict(
        means=torch.zeros(4, 3),
        quats=torch.tensor([[1.0, 0, 0, 0]] * 4),
        scales=torch.ones(4, 3),
        opacities=torch.ones(4),
        sh=torch.zeros(4, 1, 3),
    )
    fields[field] = value
    with pytest.raises(ValueError, match=message):
        Gaussians(**fields)


def test_quaternion_matrix_round_trip_including_half_turns():
    torch.manual_seed(0)
    q = torch.randn(200, 4, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    half_turns = torch.tensor([[0.0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0.6, 0.8, 0]], dtype=torch.float64)
    q = torch.cat([q, half_turns])
    r = rotmats_from_quats(q)
    torch.testing.assert_close(r @ r.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(len(q), 3, 3))
    torch.testing.assert_close(rotmats_from_quats(quats_from_rotmats(r)), r)
    # the same rotation: q and -q
    back = quats_from_rotmats(r)
    assert torch.allclose(back.abs(), q.abs(), atol=1e-9)
