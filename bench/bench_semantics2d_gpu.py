"""Throughput of the 2D stage: SAM automatic masks + CLIP mask embeddings, per image.

Random weights cost the same compute as real ones, so no checkpoint is needed. Two
differences from a real run are measured around rather than ignored:
- random SAM weights give few masks that survive NMS (real SAM: ~100-300 per image), so the
  per-mask work after NMS (full-resolution masks, small-region clean-up, label maps) is
  timed separately on `--masks-per-image` synthetic masks;
- the CLIP stage embeds `--masks-per-image` synthetic masks (ellipses of random size).
What Semantics2D.run does around the models (read the image, hash it, write its cache entry)
is timed too and counted in the total.
With random weights SAM's filters are set to 0 (`--keep-all-candidates`, the default) so every
candidate mask goes through the stability and box steps, as the strongest real candidates do.

    python bench/bench_semantics2d_gpu.py                       # 180 images 1296x840, vit_h
    python bench/bench_semantics2d_gpu.py --quick               # CPU smoke test (1 small image, vit_b)
    python bench/bench_semantics2d_gpu.py --per-mask-only --device cpu   # per-mask work and files alone

Writes JSON (default bench/results/semantics2d_gpu.json): images/s per stage, seconds for
all images, peak GPU memory per stage, settings, device.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lang_splat_vdb.encode import OpenCLIPEncoderConfig  # noqa: E402
from lang_splat_vdb.masks import SAMMaskGenerator, SAMMasksConfig, assemble_masks, label_map_from_masks, remove_small_regions  # noqa: E402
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


def time_per_mask_work(n_masks: int, h: int, w: int, levels, sam_cfg: SAMMasksConfig, device: torch.device, repeats: int = 5) -> dict:
    """SAM's work per mask after NMS on n_masks synthetic masks an image: the small-region
    clean-up and the label maps (assemble_masks, and its two label-map methods apart), median
    seconds over `repeats` images. Returns (timings, the last image's label maps, for time_files)."""
    times = {"small_region_clean_up": [], "label_maps": [], "label_map_paint": [], "label_map_rank": []}
    thresh = max(sam_cfg.box_nms_thresh, sam_cfg.crop_nms_thresh)
    for i in range(repeats):
        segs = synthetic_masks(n_masks, h, w, device, seed=100 + i)
        iou = torch.rand(n_masks, device=device)
        members = torch.ones(n_masks, len(levels), dtype=torch.bool, device=device)
        sync(device)
        t = time.perf_counter()
        if sam_cfg.min_mask_region_area > 0:
            segs, members, keep = remove_small_regions(segs, iou, members, sam_cfg.min_mask_region_area, thresh)
            iou = iou[keep]
        sync(device)
        t1 = time.perf_counter()
        masks = assemble_masks(segs, iou, members, levels)
        sync(device)
        t2 = time.perf_counter()
        times["small_region_clean_up"].append(t1 - t)
        times["label_maps"].append(t2 - t1)
        for method in ("paint", "rank"):
            t = time.perf_counter()
            label_map_from_masks(segs, iou, method=method)
            sync(device)
            times[f"label_map_{method}"].append(time.perf_counter() - t)
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {
        "masks_per_image": n_masks,
        "seconds_per_image": round(med["small_region_clean_up"] + med["label_maps"], 4),
        **{f"{k}_s": round(v, 4) for k, v in med.items()},
        "label_map_rank_over_paint": round(med["label_map_rank"] / med["label_map_paint"], 3),
    }, masks.label_maps


def time_files(image: np.ndarray, label_maps: torch.Tensor, n_masks: int, repeats: int = 5) -> dict:
    """What Semantics2D.run does per image besides the models: read the image (PNG and JPEG),
    hash its pixels, write its cache entry (label maps + n_masks embeddings); median seconds."""
    from PIL import Image

    from lang_splat_vdb.semantics2d import ImageSemantics, image_hash, read_image

    sem = ImageSemantics(
        label_maps=label_maps.cpu().numpy().astype(np.int32), embeddings=np.random.default_rng(0).random((n_masks, 512), np.float32),
        scores=np.ones(n_masks, np.float32), levels=("default",) * label_maps.shape[0], model_name="bench", embed_dim=512, image_hash="",
    )
    times = {"read_png": [], "read_jpeg": [], "hash": [], "write_entry": []}
    with tempfile.TemporaryDirectory() as d:
        Image.fromarray(image).save(f"{d}/image.png")
        Image.fromarray(image).save(f"{d}/image.jpg", quality=95)
        for _ in range(repeats):
            for name, fn in (("read_png", lambda: read_image(f"{d}/image.png")), ("read_jpeg", lambda: read_image(f"{d}/image.jpg")),
                             ("hash", lambda: image_hash(image)), ("write_entry", lambda: sem.save(Path(d) / "entry.npz"))):
                t = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t)
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"seconds_per_image": round(med["read_png"] + med["hash"] + med["write_entry"], 4), **{f"{k}_s": round(v, 4) for k, v in med.items()}}


def time_stage_run(gen, enc, images: list, device: torch.device) -> dict:
    """Semantics2D.run as a mapping runs it, over the images written as PNG files: reading,
    hashing, both models and the cache entries, the file thread overlapping the models."""
    from PIL import Image

    from lang_splat_vdb.semantics2d import Semantics2D, Semantics2DConfig

    with tempfile.TemporaryDirectory() as d:
        paths = []
        for i, img in enumerate(images):
            paths.append(Path(d) / f"frame_{i:05d}.png")
            Image.fromarray(img).save(paths[-1])
        stage = Semantics2D(Semantics2DConfig(cache_dir=Path(d) / "cache"), generator=gen, encoder=enc)
        sync(device)
        t = time.perf_counter()
        summary = stage.run(paths, progress=True)
        sync(device)
        seconds = time.perf_counter() - t
    return {"images": len(paths), "seconds": round(seconds, 2), "seconds_per_image": round(seconds / len(paths), 4),
            "computed": len(summary.computed),
            "note": "random SAM weights leave few masks an image, so the per-mask work is nearly absent here"}


def run_per_mask_only(args, sam_cfg: SAMMasksConfig) -> None:
    from lang_splat_vdb.masks import resolve_device

    device = resolve_device(args.device)
    per_mask, label_maps = time_per_mask_work(args.masks_per_image, args.height, args.width, tuple(args.levels.split(",")),
                                              sam_cfg, device)
    io = time_files(make_images(1, args.height, args.width)[0], label_maps, args.masks_per_image)
    result = {"device": device_name(device), "torch": torch.__version__, "image": [args.height, args.width],
              "sam_per_mask_work": per_mask, "files": io}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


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
    ap.add_argument("--stage-images", type=int, default=0, metavar="N",
                    help="also run the real stage (Semantics2D.run) over N of the images written as PNG files")
    ap.add_argument("--per-mask-only", action="store_true",
                    help="only the per-mask work and the files (no SAM or CLIP model): e.g. on a CPU")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "semantics2d_gpu.json")
    args = ap.parse_args()
    if args.quick:
        args.n_images, args.height, args.width = 1, 168, 260
        args.sam_type, args.points_per_side, args.crop_n_layers = "vit_b", 4, 0
        args.masks_per_image, args.warmup, args.clip_batch = 8, 0, 8
        args.stage_images = args.stage_images or 1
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
    if args.per_mask_only:
        run_per_mask_only(args, sam_cfg)
        return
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

    # --- per-mask work after NMS, on realistic mask counts (synthetic masks), and the files
    per_mask, label_maps = time_per_mask_work(args.masks_per_image, h, w, gen.levels, sam_cfg, device)
    io = time_files(images[0], label_maps, args.masks_per_image)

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
    stage = time_stage_run(gen, enc, images[args.warmup : args.warmup + args.stage_images], device) if args.stage_images else None

    n = args.n_images
    sam_s = float(np.sum(sam_times))
    post_extra = (per_mask["seconds_per_image"] + io["seconds_per_image"]) * n
    clip_s = float(np.sum(clip_times))
    result = {
        "device": device_name(device),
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
        "sam_per_mask_work": per_mask,
        "files": io,
        "clip": {
            "images_per_s": round(n / clip_s, 3),
            "seconds_per_image": round(clip_s / n, 4),
            "masks_per_s": round(n * args.masks_per_image / clip_s, 1),
            "peak_gib": clip_peak,
        },
        "stage_run": stage,
        "total": {
            "images": n,
            "seconds": round(sam_s + post_extra + clip_s, 2),
            "seconds_for_180_images": round((sam_s + post_extra + clip_s) / n * 180, 1),
            "images_per_s": round(n / (sam_s + post_extra + clip_s), 3),
            "note": "SAM time with random weights + per-mask work at masks_per_image + reading, hashing and "
                    "writing each image's entry + CLIP time",
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
