#!/usr/bin/env bash
# The GPU runs of the 2D stage (#4), in one go on a GPU machine: SAM's image encoder (fused
# attention against segment-anything's), then SAM vit_h + CLIP ViT-B-16 over 180 images of
# 1296x840 with the fast settings, and Semantics2D.run itself over some of them. Results land
# in $OUT; each step has its own time limit, so a slow one leaves the others' results.
#   . bench/device/env.sh gpu; OUT=$OUT bash bench/device/semantics2d_runs.sh
set -uo pipefail
OUT=${OUT:-bench/results}
mkdir -p "$OUT"
python3 -c "import cv2, segment_anything, open_clip, torch; print(torch.cuda.get_device_name(0))" || { echo "missing packages"; exit 3; }
timeout "${ENCODER_S:-120}" python3 bench/bench_sam_encoder.py --device cuda --out "$OUT/sam_encoder_gpu.json" 2>&1 \
  | tee "$OUT/sam_encoder_gpu.log" | tail -15
# Per image 0.7-0.8 s in session 5: 180 images + 20 through Semantics2D.run fit in ~4 min.
timeout "${STAGE_S:-330}" python3 bench/bench_semantics2d_gpu.py --sam-bf16 --decoder-bf16 --low-res-filters --tf32 \
  --points-per-batch 1024 --n-images "${N_IMAGES:-180}" --stage-images "${STAGE_IMAGES:-20}" \
  --out "$OUT/semantics2d_gpu_180.json" 2>&1 | tee "$OUT/semantics2d_gpu_180.log" | grep -v "^sam image\|^clip image" | tail -60
