"""localize's voxel-grid kernel (lang_splat_vdb/voxel_kernel.py, csrc/voxel_grid.c): the
same k-th neighbour distances as SciPy's k-d tree and the same component labels as
localize's SciPy way, on the point sets that are hard for a grid (surfaces, clumps, far
outliers, duplicates, points on cell boundaries), its checks, and SciPy's way where it is
off."""

import logging

import numpy as np
import pytest

from lang_splat_vdb import localize, voxel_kernel

needs_kernel = pytest.mark.skipif(not voxel_kernel.available(), reason="the voxel kernel does not build here (no C compiler?)")


def point_sets():
    rng = np.random.default_rng(0)
    sphere = rng.standard_normal((6000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    yield "uniform", rng.random((5000, 3))
    yield "sphere surface", sphere
    yield "clumps in a room", np.concatenate([rng.normal(0, 0.02, (1500, 3)) + rng.uniform(-3, 3, 3) for _ in range(4)])
    yield "far outliers", np.concatenate([rng.normal(0, 0.01, (3000, 3)), rng.uniform(-100, 100, (15, 3))])
    yield "duplicates", np.repeat(rng.random((200, 3)), 7, axis=0)
    yield "a line", np.c_[rng.random(2000), np.zeros(2000), np.zeros(2000)]
    yield "a flat square", np.c_[rng.random((3000, 2)), np.full(3000, 0.5)]
    yield "an integer lattice", np.stack(np.meshgrid(*[np.arange(10.0)] * 3), -1).reshape(-1, 3)
    yield "seven points", rng.random((7, 3))
    yield "two points", np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])


@needs_kernel
@pytest.mark.parametrize("name,xyz", list(point_sets()), ids=[n for n, _ in point_sets()])
def test_kth_distances_are_the_k_d_trees(name, xyz):
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    probe = rng.choice(len(xyz), min(512, len(xyz)), replace=False)
    tree = cKDTree(xyz)
    for k in sorted({1, 2, min(6, len(xyz)), min(17, len(xyz))}):
        want = tree.query(xyz[probe], k=k)[0]
        want = want if want.ndim == 1 else want[:, -1]
        np.testing.assert_array_equal(voxel_kernel.kth_distances(xyz, probe, k), want)


@needs_kernel
def test_every_point_coinciding_gives_zero_distances():
    xyz = np.ones((50, 3))
    np.testing.assert_array_equal(voxel_kernel.kth_distances(xyz, np.arange(50), 6), np.zeros(50))


@needs_kernel
@pytest.mark.parametrize("name,xyz", list(point_sets()), ids=[n for n, _ in point_sets()])
def test_components_and_radius_are_scipys(name, xyz, monkeypatch):
    radius = localize.neighbourhood_radius(xyz)
    labels = [localize.grid_components(xyz, r) for r in (radius, radius / 3, radius * 5)]
    monkeypatch.setattr(voxel_kernel, "_loaded", [None])
    assert localize.neighbourhood_radius(xyz) == radius
    for got, r in zip(labels, (radius, radius / 3, radius * 5)):
        np.testing.assert_array_equal(got, localize.grid_components(xyz, r))


@needs_kernel
def test_objects_are_the_same_with_and_without_the_kernel(monkeypatch):
    rng = np.random.default_rng(3)
    xyz = np.concatenate([rng.normal(0, 0.1, (4000, 3)), rng.normal(0, 0.2, (3000, 3)) + [1, 0, 0]]
                         + [rng.normal(0, 0.03, (12, 3)) + c for c in rng.uniform(-1.5, 2.5, (20, 3))])
    scores, ids = rng.uniform(0.26, 0.3, len(xyz)), rng.permutation(10**6)[: len(xyz)]
    a = localize.localize(xyz, scores, ids)
    monkeypatch.setattr(voxel_kernel, "_loaded", [None])
    b = localize.localize(xyz, scores, ids)
    assert len(a) == len(b) > 2
    for oa, ob in zip(a, b):
        np.testing.assert_array_equal(oa.member_ids, ob.member_ids)
        np.testing.assert_array_equal(oa.aabb_min, ob.aabb_min)


@needs_kernel
def test_bad_arguments_are_refused_before_the_c_code_reads_them():
    xyz = np.random.default_rng(0).random((10, 3))
    with pytest.raises(ValueError, match=r"k must be in \[1, 10\]"):
        voxel_kernel.kth_distances(xyz, np.arange(3), 11)
    with pytest.raises(ValueError, match=r"k must be in"):
        voxel_kernel.kth_distances(xyz, np.arange(3), 0)
    with pytest.raises(ValueError, match=r"probe point numbers must be in \[0, 10\), got 0..10"):
        voxel_kernel.kth_distances(xyz, np.array([0, 10]), 3)
    with pytest.raises(ValueError, match=r"xyz must be \[M, 3\]"):
        voxel_kernel.kth_distances(xyz[:, :2], np.arange(3), 3)
    bad = xyz.copy()
    bad[4, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        voxel_kernel.kth_distances(bad, np.arange(3), 3)
    with pytest.raises(ValueError, match="NaN or inf"):
        localize.grid_components(bad, 0.1)
    with pytest.raises(ValueError, match="keys and key steps must be >= 0"):
        voxel_kernel.components(np.array([3, -1]), np.array([1]))


def test_switched_off_it_says_so_and_localize_keeps_scipys_way(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("LSVDB_KERNEL_CACHE", str(tmp_path / "kernels"))
    monkeypatch.setenv("LSVDB_GRID_KERNEL", "0")
    monkeypatch.setattr(voxel_kernel, "_loaded", [])
    with caplog.at_level(logging.INFO, logger="lang_splat_vdb.voxel_kernel"):
        assert voxel_kernel.kth_distances(np.zeros((3, 3)), np.arange(3), 2) is None
    assert "LSVDB_GRID_KERNEL=0" in caplog.text
    assert voxel_kernel.components(np.arange(3), np.array([1])) is None
    xyz = np.random.default_rng(0).random((300, 3))
    assert localize.grid_components(xyz, localize.neighbourhood_radius(xyz)).shape == (300,)
    assert not list(tmp_path.glob("kernels/*"))


def test_a_failed_build_falls_back_with_a_warning(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("LSVDB_KERNEL_CACHE", str(tmp_path / "kernels"))
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    monkeypatch.setattr(voxel_kernel, "_loaded", [])
    with caplog.at_level(logging.WARNING, logger="lang_splat_vdb.voxel_kernel"):
        assert not voxel_kernel.available()
    assert "localize's voxel-grid kernel did not build" in caplog.text
