"""gsplat_patch._cuda without a usable GPU: False at once, no build attempt, no error.

Runs everywhere (also on CPU-only machines), unlike the rest of tests/gpu.
"""

import pytest
import torch

import gsplat_patch._cuda as cuda_mod

RUNS_WITHOUT_CUDA = True


@pytest.fixture
def no_build(monkeypatch):
    """Any attempt to build or load the extension fails the test."""
    import torch.utils.cpp_extension as ext

    def boom(*args, **kwargs):
        raise AssertionError("available() tried to build the extension")

    monkeypatch.setattr(ext, "load", boom)
    monkeypatch.setattr(cuda_mod, "_load", boom)


def test_without_cuda_available_is_false_and_builds_nothing(monkeypatch, no_build):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert cuda_mod.available() is False


def test_disable_switch_forces_torch_path(monkeypatch, no_build):
    monkeypatch.setenv("LSVDB_DISABLE_CUDA", "1")
    assert cuda_mod.available() is False


def test_available_never_raises(monkeypatch):
    def broken():
        raise RuntimeError("nvcc exploded")

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(cuda_mod, "_load", broken)
    assert cuda_mod.available() is False


def test_cpu_tensors_are_refused_with_advice():
    z = torch.zeros
    with pytest.raises(ValueError, match="CUDA tensors"):
        cuda_mod.contributors_fwd(z(1, 3, 2), z(1, 3, 3), z(1, 3), z(1, 1, 1, dtype=torch.int32),
                                  z(0, dtype=torch.int32), 16, 16, 16, 8)
