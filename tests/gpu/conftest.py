"""CUDA-only tests: every test in this folder is skipped on a machine without a CUDA GPU.

A module that also runs without CUDA (checks of the fallback) sets `RUNS_WITHOUT_CUDA = True`.
With CUDA present nothing is skipped: a kernel that fails to build must fail the suite.
"""

import importlib.util
import os
import sys
from pathlib import Path

import pytest
import torch

_HERE = Path(__file__).resolve().parent


def _use_prebuilt_gsplat():
    # bench/gpu_run.sh builds only gsplat's forward kernels (minutes less of a GPU lease) and
    # names the result here; gsplat's backend imports `gsplat.csrc` before it JIT-builds.
    path = os.environ.get("GSPLAT_PREBUILT_SO")
    if path and "gsplat.csrc" not in sys.modules:
        spec = importlib.util.spec_from_file_location(Path(path).name.split(".")[0], path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules["gsplat.csrc"] = module


_use_prebuilt_gsplat()


def pytest_collection_modifyitems(config, items):
    # This hook sees the whole session's items, not just this folder's: only touch ours.
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU (tests/gpu)")
    for item in items:
        if _HERE not in Path(str(item.fspath)).resolve().parents:
            continue
        if not getattr(getattr(item, "module", None), "RUNS_WITHOUT_CUDA", False):
            item.add_marker(skip)
