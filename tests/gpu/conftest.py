"""CUDA-only tests: every test in this folder is skipped on a machine without a CUDA GPU.

A module that also runs without CUDA (checks of the fallback) sets `RUNS_WITHOUT_CUDA = True`.
With CUDA present nothing is skipped: a kernel that fails to build must fail the suite.
On the project's GPU runs a prebuilt gsplat extension is loaded by bench/device/env.sh.
"""

from pathlib import Path

import pytest
import torch

_HERE = Path(__file__).resolve().parent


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
