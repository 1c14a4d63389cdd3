"""Ahead-of-time build of the contributors CUDA kernel, when asked for on a CUDA machine.

    LSVDB_BUILD_CUDA=1 pip install --no-build-isolation -e .

Without that (the default, and always on machines without CUDA) nothing is compiled here:
gsplat_patch builds the kernel just in time on first use with CUDA tensors and caches it.
"""

import os

from setuptools import setup

ext_modules, cmdclass = [], {}
if os.environ.get("LSVDB_BUILD_CUDA") == "1":
    from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CUDAExtension

    if CUDA_HOME is None:
        raise SystemExit("LSVDB_BUILD_CUDA=1 but no CUDA toolkit was found (CUDA_HOME); install nvcc or unset it")
    ext_modules = [
        CUDAExtension(
            "gsplat_patch._contributors_C",
            ["gsplat_patch/cuda/contributors.cpp", "gsplat_patch/cuda/contributors.cu"],
            extra_compile_args={"cxx": ["-O3"], "nvcc": ["-O3", "-lineinfo"]},
        )
    ]
    cmdclass = {"build_ext": BuildExtension}

setup(ext_modules=ext_modules, cmdclass=cmdclass)
