"""The store's CPU kernel (lang_splat_vdb/scan_kernel.py, csrc/bf16_products.c): its
products against float64 ones of the widened rows, its checks, and its build: cached,
portable without AVX2, and a warning plus torch's way where it cannot be built."""

import logging

import numpy as np
import pytest
import torch

from lang_splat_vdb import cbuild, scan_kernel

needs_kernel = pytest.mark.skipif(not scan_kernel.available(), reason="the scan kernel does not build here (no C compiler?)")


def bf16_rows(n, d, seed=0):
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.standard_normal((n, d)).astype(np.float32) * 0.1).to(torch.bfloat16)


def want(rows, Q, idx=None):
    """float64 products of the rows' exact float32 values."""
    R = rows.double().numpy()
    return (R if idx is None else R[idx]) @ np.asarray(Q, np.float64).T


@pytest.fixture
def fresh_build(tmp_path, monkeypatch):
    """The kernel built again, into an empty cache folder, with the module's state restored
    afterwards."""
    monkeypatch.setenv("LSVDB_KERNEL_CACHE", str(tmp_path / "kernels"))
    monkeypatch.setattr(scan_kernel, "_loaded", [])
    return tmp_path / "kernels"


@needs_kernel
@pytest.mark.parametrize("m", [1, 2, 3, 4, 5, 8, 9, 13])
@pytest.mark.parametrize("d", [512, 37, 8])
def test_products_are_float32_products_of_the_widened_rows(m, d):
    """Every tile shape (queries 1-13: groups of 4 or 8 and their remainders) and dimension
    (multiples of 8 and a scalar tail), row counts that leave a last partial tile."""
    rows = bf16_rows(1003, d)
    Q = np.random.default_rng(1).standard_normal((m, d)).astype(np.float32)
    got = scan_kernel.products(rows, Q)
    assert got.shape == (1003, m) and got.dtype == np.float32
    np.testing.assert_allclose(got, want(rows, Q), rtol=0, atol=1e-5)


@needs_kernel
@pytest.mark.parametrize("m", [1, 3, 8])
def test_indexed_rows_are_read_in_place_in_the_given_order(m):
    rows = bf16_rows(500, 64)
    Q = np.random.default_rng(1).standard_normal((m, 64)).astype(np.float32)
    idx = np.random.default_rng(2).integers(0, 500, 333)  # repeats and any order
    got = scan_kernel.products(rows, Q, idx)
    np.testing.assert_allclose(got, want(rows, Q, idx), rtol=0, atol=1e-5)
    # each (row, query) pair is summed alike whatever the tile: the same bits as all rows
    np.testing.assert_array_equal(got, scan_kernel.products(rows, Q)[idx])
    assert scan_kernel.products(rows, Q, np.empty(0, np.int64)).shape == (0, m)


@needs_kernel
def test_rows_of_a_wider_tensor_and_views_of_a_slice():
    """Rows whose stride is longer than the row (columns of a wider tensor) and a slice of
    rows (the scan's blocks) are read where they are."""
    wide = bf16_rows(300, 96)
    Q = np.random.default_rng(1).standard_normal((2, 64)).astype(np.float32)
    np.testing.assert_allclose(scan_kernel.products(wide[:, :64], Q), want(wide[:, :64], Q), atol=1e-5)
    part = wide[100:200, :64]
    np.testing.assert_array_equal(scan_kernel.products(part, Q), scan_kernel.products(wide[:, :64], Q)[100:200])


@needs_kernel
def test_bad_inputs_are_refused_before_the_c_code_reads_them():
    rows = bf16_rows(10, 16)
    Q = np.ones((1, 16), np.float32)
    with pytest.raises(ValueError, match=r"row numbers must be in \[0, 10\), got 0..10"):
        scan_kernel.products(rows, Q, np.array([0, 10]))
    with pytest.raises(ValueError, match="got -1..3"):
        scan_kernel.products(rows, Q, np.array([3, -1]))
    with pytest.raises(ValueError, match=r"Q must be \[M, 16\]"):
        scan_kernel.products(rows, np.ones((1, 15), np.float32))
    with pytest.raises(ValueError, match="bfloat16 tensor"):
        scan_kernel.products(rows.float(), Q)
    with pytest.raises(ValueError, match="contiguous rows"):
        scan_kernel.products(bf16_rows(16, 10).T, Q[:, :10])


def test_the_build_is_cached_and_reused(fresh_build):
    if cbuild.compiler() is None:
        pytest.skip("no C compiler here")
    assert scan_kernel.available()
    (lib,) = fresh_build.glob("bf16_products-*.so")
    assert not list(fresh_build.glob("*.part"))  # no half-written file left behind
    built = lib.stat().st_mtime_ns
    scan_kernel._loaded.clear()  # a new process
    assert scan_kernel.available()
    assert [p.stat().st_mtime_ns for p in fresh_build.glob("bf16_products-*.so")] == [built]


def test_processes_that_build_at_once_all_load_it(fresh_build):
    """`lsvdb serve --workers N` starts N processes on an empty cache: each compiles into a
    temporary file and renames it, so none loads a half-written library."""
    import os
    import subprocess
    import sys

    if cbuild.compiler() is None:
        pytest.skip("no C compiler here")
    code = "from lang_splat_vdb import scan_kernel; assert scan_kernel.available(), 'not built'"
    env = dict(os.environ, LSVDB_KERNEL_CACHE=str(fresh_build))
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE) for _ in range(3)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err.decode()
    assert len(list(fresh_build.glob("bf16_products-*.so"))) == 1
    assert not list(fresh_build.glob("*.part"))


def test_an_unwritable_cache_folder_falls_back_to_torch_and_says_where(tmp_path, monkeypatch, caplog):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    monkeypatch.setenv("LSVDB_KERNEL_CACHE", str(blocked / "kernels"))
    monkeypatch.setattr(scan_kernel, "_loaded", [])
    if cbuild.compiler() is None:
        pytest.skip("no C compiler here")
    with caplog.at_level(logging.WARNING, logger="lang_splat_vdb.scan_kernel"):
        assert not scan_kernel.available()
    assert "LSVDB_KERNEL_CACHE" in caplog.text and str(blocked) in caplog.text


def test_the_portable_loops_give_the_same_products(fresh_build, monkeypatch):
    """Without AVX2 and FMA (another CPU, or another architecture), the plain C loops."""
    if cbuild.compiler() is None:
        pytest.skip("no C compiler here")
    monkeypatch.setattr(cbuild, "flags", lambda: ["-O2", "-std=c11", "-shared", "-fPIC"])
    assert scan_kernel.simd_lanes() == 1
    rows = bf16_rows(101, 40)
    Q = np.random.default_rng(1).standard_normal((5, 40)).astype(np.float32)
    np.testing.assert_allclose(scan_kernel.products(rows, Q), want(rows, Q), rtol=0, atol=1e-5)


@pytest.mark.parametrize("why", ["no compiler", "failed build", "turned off"])
def test_without_the_kernel_products_is_none_and_says_why(fresh_build, monkeypatch, caplog, why):
    """The store then keeps torch's way (tests/test_store.py and test_query.py run that way too)."""
    if why == "no compiler":
        monkeypatch.setattr(cbuild, "compiler", lambda: None)
        expect = "no C compiler"
    elif why == "failed build":
        monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
        expect = "did not build"
    else:
        monkeypatch.setenv("LSVDB_SCAN_KERNEL", "0")
        expect = "LSVDB_SCAN_KERNEL=0"
    with caplog.at_level(logging.INFO, logger="lang_splat_vdb.scan_kernel"):
        assert scan_kernel.products(bf16_rows(4, 8), np.ones((1, 8), np.float32)) is None
    assert expect in caplog.text
    assert not scan_kernel.available() and scan_kernel.simd_lanes() == 0
    assert not list(fresh_build.glob("*.so*"))  # nothing half-built left in the cache
