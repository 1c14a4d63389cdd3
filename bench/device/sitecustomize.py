"""Device runs only (bench/device/env.sh): make `import gsplat` use a prebuilt extension.

gsplat 1.4.0's backend first tries `from gsplat import csrc`; registering the prebuilt module
under that name skips its minutes-long JIT build in every process, ns-train's included.
"""
import importlib.util
import os
import sys

_path = os.environ.get("GSPLAT_PREBUILT_SO")
if _path and os.path.exists(_path) and "gsplat.csrc" not in sys.modules:
    try:
        # torch first: the extension links against libc10/libtorch, which only torch's import
        # puts in reach, and module_from_spec already dlopens an extension (seen on an H200:
        # "libc10.so: cannot open shared object file" when the order was the other way).
        import torch  # noqa: F401

        # The module's own name (its PyInit_ symbol): gsplat_cuda.so, ...
        _spec = importlib.util.spec_from_file_location(os.path.basename(_path).split(".")[0], _path)
        _module = importlib.util.module_from_spec(_spec)
        _spec.loader.exec_module(_module)
        sys.modules["gsplat.csrc"] = _module
    except Exception as exc:  # a stale build: let gsplat build its own, and say so
        print(f"sitecustomize: prebuilt gsplat extension {_path} not loaded ({exc})", file=sys.stderr)
