"""Throughput of the 2D stage: SAM automatic masks + CLIP mask embeddings, per image.

Random weights cost the same compute as real ones, so no checkpoint is needed. Two
differences from a real run are measured around rather than ignored:
- random SAM weights give few masks that survive NMS (real SAM: ~100-300 per image), so the
  per-mask work after NMS (full-resolution masks, small-region clean-up, label maps) is
  timed separately on `--masks-per-image` synthetic masks;
- the CLIP stage embeds `--masks-per-image` synthetic masks (ellipses of random size).
With random weights SAM's filters are set to 0 (`--keep-all-candidates`, the default) so every
candidate mask goes through the stability and box steps, as the strongest real candidates do.

    python bench/bench_semantics2d_gpu.py                       # 180 images 1296x840, vit_h
    python bench/bench_semantics2d_gpu.py --quick               # CPU smoke test (1 small image, vit_b)

Writes JSON (default bench/results/semantics2d_gpu.json): images/s per stage, seconds for
all images, peak GPU memory per stage, settings, device.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lang_splat_vdb.encode import OpenCLIPEncoderConfig  # noqa: E402
from lang_splat_vdb.masks import SAMMaskGenerator, SAMMasksConfig, assemble_masks  # noqa: E402
from timing import sync  # noqa: E402


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)


def peak_gib(device: torch.device) -> float | None:
    return round(torch.cuda.max_memory_allocated(device) / 2**30, 3) if device.type == "cuda" else None


def make_images(n: int, h: int, w: int, seed: int = 0) -> list:
    """[h, w, 3] uint8 images of soft coloured blobs on a gradient, no two alike.

    Made here rather than read from a package so that the benchmark runs on a bare GPU
    machine; with random weights the content does not change the compute.
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = []
    for _ in range(n):
        img = np.empty((h, w, 3), np.float32)
        img[:] = rng.uniform(40, 200, 3) * (0.6 + 0.4 * xx[..., None] / w)
        for _ in range(12):
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            r = rng.uniform(0.03, 0.25) * min(h, w)
            blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r))[..., None]
            img = img * (1 - blob) + rng.uniform(0, 255, 3) * blob
        img += rng.normal(0, 6, img.shape)
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def synthetic_masks(m: int, h: int, w: int, device: torch.device, seed: int) -> torch.Tensor:
    """[m, h, w] bool ellipses, half-axes 8 px to a third of the image."""
    g = torch.Generator().manual_seed(seed)
    yy = torch.arange(h, device=device).view(1, h, 1).float()
    xx = torch.arange(w, device=device).view(1, 1, w).float()
    cy = (torch.rand(m, generator=g) * h).to(device).view(m, 1, 1)
    cx = (torch.rand(m, generator=g) * w).to(device).view(m, 1, 1)
    ay = (8 + torch.rand(m, generator=g) * h / 3).to(device).view(m, 1, 1)
    ax = (8 + torch.rand(m, generator=g) * w / 3).to(device).view(m, 1, 1)
    return ((yy - cy) / ay) ** 2 + ((xx - cx) / ax) ** 2 < 1


SWEEP = {  # name -> (SAMMasksConfig overrides, TF32)
    # segment-anything's image encoder (under bfloat16 autocast where image_encoder_bf16)
    "stock": ({"image_encoder": "stock", "image_encoder_bf16": False, "mask_decoder_bf16": False, "filter_on_low_res": False}, False),
    "tf32": ({"image_encoder": "stock", "image_encoder_bf16": False, "mask_decoder_bf16": False, "filter_on_low_res": False}, True),
    "encoder_bf16": ({"image_encoder": "stock", "image_encoder_bf16": True, "mask_decoder_bf16": False, "filter_on_low_res": False}, False),
    "encoder+decoder_bf16": ({"image_encoder": "stock", "image_encoder_bf16": True, "mask_decoder_bf16": True, "filter_on_low_res": False}, False),
    "encoder_bf16+low_res": ({"image_encoder": "stock", "image_encoder_bf16": True, "mask_decoder_bf16": False, "filter_on_low_res": True}, False),
    "all": ({"image_encoder": "stock", "image_encoder_bf16": True, "mask_decoder_bf16": True, "filter_on_low_res": True}, False),
    "all+tf32": ({"image_encoder": "stock", "image_encoder_bf16": True, "mask_decoder_bf16": True, "filter_on_low_res": True}, True),
    "all+tf32+batch1024": ({"image_encoder": "stock", "image_encoder_bf16": True, "mask_decoder_bf16": True, "filter_on_low_res": True,
                            "points_per_batch": 1024}, True),
    # Not LangSplat's settings: the 4 second-layer crops get a 16x16 point grid instead of 32x32.
    "all+tf32+crop_points/2": ({"image_encoder": "stock", "image_encoder_bf16": True, "mask_decoder_bf16": True, "filter_on_low_res": True,
                                "crop_n_points_downscale_factor": 2}, True),
    # lang_splat_vdb.sam_encoder's SDPAImageEncoder (bfloat16 weights cast once where image_encoder_bf16); the last
    # row is the one profiled.
    "sdpa+tf32": ({"image_encoder": "sdpa", "image_encoder_bf16": False, "mask_decoder_bf16": False, "filter_on_low_res": False}, True),
    "sdpa_all+tf32+batch1024": ({"image_encoder": "sdpa", "image_encoder_bf16": True, "mask_decoder_bf16": True, "filter_on_low_res": True,
                                 "points_per_batch": 1024}, True),
    "sdpa_all+tf32+encoder_batch5": ({"image_encoder": "sdpa", "image_encoder_bf16": True, "mask_decoder_bf16": True, "filter_on_low_res": True,
                                      "encoder_batch": 5}, True),
    "sdpa_all+tf32": ({"image_encoder": "sdpa", "image_encoder_bf16": True, "mask_decoder_bf16": True, "filter_on_low_res": True}, True),
}


def run_sweep(gen, sam_cfg, images, args, device) -> dict:
    """SAM seconds per image for each SWEEP setting on the same model and images (median of
    args.sweep images after one untimed), and a CUDA-time profile of one image of the last."""
    from dataclasses import replace

    from lang_splat_vdb.masks import SAMMaskGenerator

    tf32 = torch.backends.cuda.matmul.allow_tf32
    out = {}
    for name, (overrides, use_tf32) in SWEEP.items():
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = use_tf32
        # 256 prompts a batch unless the row says otherwise, so that the rows compare on any card
        # (the default depends on the card's memory: masks.default_points_per_batch).
        g = SAMMaskGenerator(replace(sam_cfg, **{"points_per_batch": 256, **overrides}), model=gen.predictor.model)
        g(images[0])
        reset_peak(device)
        times = []
        for img in images[1 : 1 + args.sweep]:
            sync(device)
            t = time.perf_counter()
            g(img)
            sync(device)
            times.append(time.perf_counter() - t)
        out[name] = {"seconds_per_image": round(float(np.median(times)), 4), "peak_gib": peak_gib(device)}
        print(f"sweep {name}: {out[name]}", flush=True)
    if device.type == "cuda":
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            g(images[1])
            sync(device)
        table = prof.key_averages().table(sort_by="cuda_time_total", row_limit=25)
        args.out.with_suffix(".profile.txt").write_text(table)
        print(table, flush=True)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = tf32
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-images", type=int, default=180)
    ap.add_argument("--height", type=int, default=840)
    ap.add_argument("--width", type=int, default=1296)
    ap.add_argument("--sam-type", default="vit_h", choices=["vit_h", "vit_l", "vit_b"])
    ap.add_argument("--points-per-side", type=int, default=32)
    ap.add_argument("--points-per-batch", type=int, default=None, help="default: masks.default_points_per_batch (1024 on a GPU of 70 GiB or more, 256 on smaller, 32 on CPU)")
    ap.add_argument("--crop-n-layers", type=int, default=1)
    ap.add_argument("--levels", default="default", help="comma-separated, e.g. whole,part,subpart")
    ap.add_argument("--image-encoder", default="sdpa", choices=["sdpa", "stock"], help="SAM image encoder: lang_splat_vdb.sam_encoder or segment-anything's")
    ap.add_argument("--sam-bf16", action="store_true", help="SAM image encoder in bfloat16 (sdpa: weights cast once; stock: autocast)")
    ap.add_argument("--decoder-bf16", action="store_true", help="SAM mask decoder on a bfloat16 copy of its weights")
    ap.add_argument("--low-res-filters", action="store_true", help="SAM filters and NMS boxes on the 256x256 logits")
    ap.add_argument("--tf32", action="store_true", help="allow TF32 matmuls and convolutions (float32 layers)")
    ap.add_argument("--sweep", type=int, default=0, metavar="N",
                    help="first time SAM on N images for each speed setting (same model), and profile one image")
    ap.add_argument("--keep-all-candidates", action=argparse.BooleanOptionalAction, default=True,
                    help="set SAM's IoU/stability filters to 0 (random weights would drop nearly all)")
    ap.add_argument("--clip-model", default="ViT-B-16")
    ap.add_argument("--clip-batch", type=int, default=256)
    ap.add_argument("--masks-per-image", type=int, default=150)
    ap.add_argument("--warmup", type=int, default=1, help="untimed images first (CUDA init, cuDNN autotune)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--quick", action="store_true", help="CPU smoke test: 1 image 168x260, vit_b, 4x4 points, no crops")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "semantics2d_gpu.json")
    args = ap.parse_args()
    if args.quick:
        args.n_images, args.height, args.width = 1, 168, 260
        args.sam_type, args.points_per_side, args.crop_n_layers = "vit_b", 4, 0
        args.masks_per_image, args.warmup, args.clip_batch = 8, 0, 8
        if args.out == ap.get_default("out"):
            args.out = ROOT / "bench" / "results" / "semantics2d_quick_cpu.json"
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = args.tf32

    sam_cfg = SAMMasksConfig(
        model_type=args.sam_type, random_init=True, points_per_side=args.points_per_side,
        points_per_batch=args.points_per_batch, crop_n_layers=args.crop_n_layers,
        levels=tuple(args.levels.split(",")), image_encoder=args.image_encoder, image_encoder_bf16=args.sam_bf16, device=args.device,
        mask_decoder_bf16=args.decoder_bf16, filter_on_low_res=args.low_res_filters,
        **({"pred_iou_thresh": 0.0, "stability_score_thresh": 0.0} if args.keep_all_candidates else {}),
    )
    print(f"building SAM {args.sam_type} (random weights) and CLIP {args.clip_model}", flush=True)
    t = time.perf_counter()
    gen = SAMMaskGenerator(sam_cfg)
    device = gen.device
    sync(device)
    sam_load = time.perf_counter() - t
    t = time.perf_counter()
    enc = OpenCLIPEncoderConfig(model_name=args.clip_model, pretrained=None, batch_size=args.clip_batch, device=args.device).setup()
    sync(device)
    clip_load = time.perf_counter() - t

    images = make_images(max(args.n_images + args.warmup, args.sweep + 1), args.height, args.width)
    h, w = args.height, args.width
    sweep = run_sweep(gen, sam_cfg, images, args, device) if args.sweep else None

    # --- SAM automatic masks (the generator as the pipeline runs it)
    for img in images[: args.warmup]:
        gen(img)
    reset_peak(device)
    sam_times, sam_counts = [], []
    for img in images[args.warmup : args.warmup + args.n_images]:
        sync(device)
        t = time.perf_counter()
        masks = gen(img)
        sync(device)
        sam_times.append(time.perf_counter() - t)
        sam_counts.append(len(masks))
        # Progress as it goes: a run stopped at a time limit still says how fast it was.
        print(f"sam image {len(sam_times)}/{args.n_images}: {sam_times[-1]:.3f} s, {len(masks)} masks", flush=True)
    sam_peak = peak_gib(device)

    # --- SAM image encoder alone (the crops as the generator encodes them), to split the SAM time
    from segment_anything.utils.amg import generate_crop_boxes

    crop_boxes, _ = generate_crop_boxes((h, w), args.crop_n_layers, sam_cfg.crop_overlap_ratio)
    enc_times = []
    for img in images[args.warmup : args.warmup + min(3, args.n_images)]:
        sync(device)
        t = time.perf_counter()
        crops = [np.ascontiguousarray(img[y0:y1, x0:x1]) for x0, y0, x1, y1 in crop_boxes]
        if gen.encoder is not None:
            gen._encode_crops(crops)
        else:
            for crop in crops:
                gen._set_image(crop)
        sync(device)
        enc_times.append(time.perf_counter() - t)
        gen.predictor.reset_image()

    # --- per-mask work after NMS, on realistic mask counts (synthetic masks)
    post_times = []
    for i in range(min(5, args.n_images)):
        segs = synthetic_masks(args.masks_per_image, h, w, device, seed=100 + i)
        cand = {
            "iou": torch.rand(segs.shape[0], device=device),
            "members": torch.ones(segs.shape[0], len(gen.levels), dtype=torch.bool, device=device),
        }
        sync(device)
        t = time.perf_counter()
        if sam_cfg.min_mask_region_area > 0:
            segs, cand = gen._remove_small_regions(segs, cand)
        assemble_masks(segs, cand["iou"], cand["members"], gen.levels)
        sync(device)
        post_times.append(time.perf_counter() - t)

    # --- CLIP embeddings of the masks
    for img in images[: args.warmup]:
        enc.encode_masks(img, synthetic_masks(args.masks_per_image, h, w, device, seed=0))
    reset_peak(device)
    clip_times = []
    for i, img in enumerate(images[args.warmup : args.warmup + args.n_images]):
        segs = synthetic_masks(args.masks_per_image, h, w, device, seed=i + 1)
        sync(device)
        t = time.perf_counter()
        enc.encode_masks(img, segs)
        sync(device)
        clip_times.append(time.perf_counter() - t)
        if i % 20 == 0:
            print(f"clip image {i + 1}/{args.n_images}: {clip_times[-1]:.3f} s", flush=True)
    clip_peak = peak_gib(device)

    n = args.n_images
    sam_s = float(np.sum(sam_times))
    post_extra = float(np.mean(post_times)) * n if post_times else 0.0
    clip_s = float(np.sum(clip_times))
    result = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)",
        "torch": torch.__version__,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "crops_per_image": len(crop_boxes),
        "sam_sweep": sweep,
        "load_seconds": {"sam": round(sam_load, 2), "clip": round(clip_load, 2)},
        "sam": {
            "images_per_s": round(n / sam_s, 3),
            "seconds_per_image": round(sam_s / n, 4),
            "image_encoder_seconds_per_image": round(float(np.mean(enc_times)), 4),
            "masks_per_image_random_weights": float(np.mean(sam_counts)),
            "peak_gib": sam_peak,
        },
        "sam_per_mask_work": {
            "masks_per_image": args.masks_per_image,
            "seconds_per_image": round(float(np.mean(post_times)), 4) if post_times else None,
        },
        "clip": {
            "images_per_s": round(n / clip_s, 3),
            "seconds_per_image": round(clip_s / n, 4),
            "masks_per_s": round(n * args.masks_per_image / clip_s, 1),
            "peak_gib": clip_peak,
        },
        "total": {
            "images": n,
            "seconds": round(sam_s + post_extra + clip_s, 2),
            "seconds_for_180_images": round((sam_s + post_extra + clip_s) / n * 180, 1),
            "images_per_s": round(n / (sam_s + post_extra + clip_s), 3),
            "note": "SAM time with random weights + per-mask work at masks_per_image + CLIP time",
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
