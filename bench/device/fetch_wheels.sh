#!/usr/bin/env bash
# Recreate, here (pip reaches the index), what GPU calls carry and git does not keep: the
# wheels the device image lacks (.whl/gpu, for its Python 3.12) and gsplat 1.4.0's sources
# (.devsite/gsplat, which bench/device/build_gsplat.py compiles there). A new checkout has
# neither. The list is the one sessions 3-5 carried (bench/NOTES_gpu.md, "Lessons"), plus
# the pure-Python packages nerfstudio's CLI imports; the image's own torch, numpy, scipy,
# scikit-image, scikit-learn, matplotlib, PIL, safetensors, huggingface_hub, jaxtyping, cv2,
# regex, imageio and tensorboard are used as they are (cv2 alone would be 62 MB of the 64 MiB).
#   bash bench/device/fetch_wheels.sh        # then carry [".whl/gpu", ".devsite"]
#   PYVER=3.11 WHEELS=/tmp/whl311 bash bench/device/fetch_wheels.sh   # the same set for a local check
set -euo pipefail
PYVER=${PYVER:-3.12}
WHEELS=${WHEELS:-.whl/gpu}
cd "$(dirname "$0")/../.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
grep -qx '/.devsite/' .git/info/exclude 2>/dev/null || echo /.devsite/ >> .git/info/exclude
mkdir -p "$WHEELS" .devsite
pin() { grep -i "^$1==" constraints.txt || echo "$1"; }
PACKAGES=(
  "$(pin nerfstudio)" "$(pin viser)" "$(pin open-clip-torch)" segment-anything ftfy wcwidth
  qdrant-edge-py msgspec rawpy fpsample tensorly pathos multiprocess dill ppft splines
  pyquaternion pytorch-msssim nerfacc plyfile appdirs
  websockets fastapi starlette pydantic pydantic-core annotated-types typing-inspection
  defusedxml uvicorn h11 anyio annotated-doc opentelemetry-api tyro docstring-parser shtab typeguard rich
  markdown-it-py mdurl psutil pytest pluggy iniconfig
)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$PYVER" --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$WHEELS" "${PACKAGES[@]}"
if [ ! -d .devsite/gsplat ]; then
  tmp=$(mktemp -d)
  python3 -m pip download -q --no-deps --only-binary=:all: "$(pin gsplat)" -d "$tmp"  # pure Python + CUDA sources
  python3 -m zipfile -e "$tmp"/gsplat-*.whl "$tmp/unpacked"
  cp -r "$tmp/unpacked/gsplat" .devsite/gsplat
  rm -rf .devsite/gsplat/cuda/csrc/third_party/glm/{doc,test}  # 21 MB the build never reads
  rm -rf "$tmp"
fi
du -sh "$WHEELS" .devsite
echo "carry: [\".whl/gpu\", \".devsite\"] (at most 64 MiB with the tree); .devsite/prebuilt comes from build_gsplat.py on the device"
