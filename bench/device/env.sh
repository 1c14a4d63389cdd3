# Source on a bare GPU machine (the project's `device` runs): installs the wheels carried in
# .whl/<set> folders into /tmp/site and puts it and the repo on PYTHONPATH, ahead of the
# machine's own packages.
#   . bench/device/env.sh sem ns
export PYTHONUNBUFFERED=1 PYTHONPATH="/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p /tmp/site
for set in "$@"; do
  for whl in .whl/$set/*.whl; do
    [ -f "$whl" ] || continue
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$whl" 2>&1 | grep -v "WARNING: Target directory" | tail -2
  done
done
# A gsplat extension built earlier on the same image (bench/device/build_gsplat.sh): gsplat's
# backend imports `gsplat.csrc` before it tries to build, so register the .so under that name.
if ls .devsite/prebuilt/gsplat_cuda.so.part-* >/dev/null 2>&1; then
  cat .devsite/prebuilt/gsplat_cuda.so.part-* > /tmp/gsplat_cuda.so
  export GSPLAT_PREBUILT_SO=/tmp/gsplat_cuda.so
  cp bench/device/sitecustomize.py /tmp/site/sitecustomize.py
fi
[ -d .devsite/gsplat ] && export PYTHONPATH="$PWD/.devsite:$PYTHONPATH"
# The project is on PYTHONPATH, not installed, so its `nerfstudio.method_configs` entry point
# (pyproject.toml) is missing: register the method as nerfstudio's registry also allows.
export NERFSTUDIO_METHOD_CONFIGS="langsplat-vdb=lang_splat_vdb.nerfstudio_method:langsplat_vdb_method"
true
