"""Building and loading the package's C kernels (csrc/*.c): the store's scan kernel
(`scan_kernel`) and localize's voxel grid (`voxel_kernel`).

A C file is compiled on first use with the system's C compiler (``$CC``, else cc, gcc or
clang), with AVX2 and FMA where /proc/cpuinfo lists them, and the library is cached in
``$LSVDB_KERNEL_CACHE`` (default ``~/.cache/lang_splat_vdb/kernels``) under a name that
hashes the source, the flags and the compiler, so a changed file or machine never loads a
stale one. It is compiled into a temporary name and then renamed, so processes that build
at once (``lsvdb serve --workers N``) never load a half-written file. Where it cannot be
built (no compiler, a failed build, an unwritable cache), `load` says why in a warning and
returns None, and the caller keeps its NumPy or torch way.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

CSRC = Path(__file__).parent / "csrc"


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The instruction-set flags /proc/cpuinfo lists for this CPU; empty where it cannot
    be read."""
    try:
        return frozenset(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        return frozenset()


def compiler() -> str | None:
    for name in ([os.environ["CC"]] if os.environ.get("CC") else []) + ["cc", "gcc", "clang"]:
        path = shutil.which(name)
        if path:
            return path
    return None


def flags() -> list[str]:
    """-std=c11 (strict ISO C) also keeps the compiler from fusing a * b + c into one FMA, so
    scalar C code rounds as NumPy does."""
    out = ["-O3", "-std=c11", "-shared", "-fPIC"]
    if platform.machine() in ("x86_64", "AMD64") and {"avx2", "fma"} <= cpu_flags():
        out += ["-mavx2", "-mfma"]
    return out


def cache_dir() -> Path:
    root = os.environ.get("LSVDB_KERNEL_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "lang_splat_vdb" / "kernels"


@functools.cache
def _compiler_version(cc: str) -> str:
    return subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout


def build(name: str, cc: str, cflags: list[str], libs: tuple[str, ...] = ()) -> Path:
    """csrc/<name>.c compiled into a shared library: from the cache, or compiled now."""
    source = CSRC / f"{name}.c"
    key = hashlib.sha256("\0".join([source.read_text(), cc, _compiler_version(cc), *cflags, *libs]).encode())
    folder = cache_dir()
    lib = folder / f"{name}-{key.hexdigest()[:16]}.so"
    if lib.is_file():
        return lib
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".so.part")
    os.close(fd)
    try:
        done = subprocess.run([cc, *cflags, "-o", tmp, str(source), *libs], capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"{cc} {' '.join(cflags)} failed ({done.returncode}): {done.stderr[-1500:]}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


def load(name: str, switch: str, log: logging.Logger, what: str, fallback: str,
         libs: tuple[str, ...] = ()) -> ctypes.CDLL | None:
    """csrc/<name>.c built (or taken from the cache) and loaded; None, with a log line that
    says why, where the environment variable `switch` is "0", there is no compiler or the
    build failed. `what` names the kernel and `fallback` what the caller does without it,
    for those lines (e.g. "the store's scan kernel", "the store scores rows with torch")."""
    if os.environ.get(switch, "1") == "0":
        log.info("%s=0: %s", switch, fallback)
        return None
    cc = compiler()
    if cc is None:
        log.warning("no C compiler (cc, gcc or clang; or $CC) found for %s: %s, which is slower on this CPU; "
                    "install one", what, fallback)
        return None
    try:
        return ctypes.CDLL(str(build(name, cc, flags(), libs)))
    except (OSError, RuntimeError) as err:
        log.warning("%s did not build (%s); %s instead (LSVDB_KERNEL_CACHE picks the folder it is built in, "
                    "%s=0 skips it)", what, err, fallback, switch)
        return None
