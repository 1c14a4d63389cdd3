"""SAM's image encoder: segment-anything's ImageEncoderViT against
lang_splat_vdb.sam_encoder.SDPAImageEncoder, same weights, same inputs, same process.

The encoder is built as segment-anything builds vit_h / vit_l / vit_b (1024 px input, 16 px
patches, 14x14 windows, 4 global blocks), with random weights, which cost what real ones cost;
the relative and absolute position embeddings are randomised too, so the recorded differences
mean something. On a CPU a full vit_h is slow: `--depth D` keeps D blocks (the windowed and
global ones in the model's ratio, at least one global, the last block global) and `--size S`
shrinks the input (the token grid is S/16). Stock in bfloat16 = its forward under bfloat16
autocast (as masks.py runs it with image_encoder='stock'); ours in bfloat16 = bfloat16 weights
cast once. `--batch` sets the images a call (LangSplat's settings give a 1296x840 image and its
4 crops, each resized to the 1024 px input: 5 calls of 1, or one of 5). Each repeat times stock
and ours once, in alternating order; medians over repeats, after one untimed call each.

    flock /tmp/lsvdb-bench.lock .venv/bin/python bench/bench_sam_encoder.py --depth 4      # CPU: vit_h width, 4 blocks
    python bench/bench_sam_encoder.py --device cuda --out $OUT/sam_encoder_gpu.json         # GPU: full vit_h, batch 1 and 5

Writes JSON (default bench/results/sam_encoder_cpu.json or sam_encoder_gpu.json): seconds a
call (median, p10, p90) and an image, the speed-up, seconds for one 1296x840 image's 5 crops
(5 calls of batch 1, or one of 5), peak GPU memory, the largest relative differences from
stock's float32 embedding, whether CUDA serves our attention with a fused kernel, load averages.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import sys
import time
from functools import partial
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lang_splat_vdb.sam_encoder import SDPAImageEncoder  # noqa: E402
from timing import relative_error, stats, sync  # noqa: E402

MODELS = {  # segment-anything's build_sam: width, depth, heads, global blocks
    "vit_h": (1280, 32, 16, (7, 15, 23, 31)),
    "vit_l": (1024, 24, 16, (5, 11, 17, 23)),
    "vit_b": (768, 12, 12, (2, 5, 8, 11)),
}
CROPS_PER_IMAGE = 5  # LangSplat: the image and 4 crops


def global_blocks(model: str, depth: int) -> tuple:
    """The model's global blocks, or for a shorter encoder as many in the same ratio (at least
    one), evenly spaced and ending with the last block."""
    width, full, heads, glob = MODELS[model]
    if depth == full:
        return glob
    n = max(1, round(len(glob) * depth / full))
    return tuple(sorted({depth - 1 - round(i * depth / n) for i in range(n)}))


def sam_encoder(model: str, depth: int, size: int, device: torch.device, seed: int = 0):
    from segment_anything.modeling import ImageEncoderViT

    width, _, heads, _ = MODELS[model]
    torch.manual_seed(seed)
    encoder = ImageEncoderViT(depth=depth, embed_dim=width, img_size=size, mlp_ratio=4, num_heads=heads, patch_size=16,
                              norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), qkv_bias=True, use_rel_pos=True,
                              global_attn_indexes=global_blocks(model, depth), window_size=14, out_chans=256)
    with torch.no_grad():  # zeros at init; random here so that the differences below test them
        for name, p in encoder.named_parameters():
            if "rel_pos" in name or "pos_embed" in name:
                p.normal_(0, 0.2)
    return encoder.to(device).eval()


def fused_attention_check(ours: SDPAImageEncoder, x: torch.Tensor) -> str:
    """CUDA: does a fused attention kernel take our calls (bias as attn_mask), or only the math one?"""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    try:
        with sdpa_kernel([SDPBackend.EFFICIENT_ATTENTION, SDPBackend.CUDNN_ATTENTION, SDPBackend.FLASH_ATTENTION]):
            ours(x)
        return "fused"
    except RuntimeError as e:
        return f"math only ({str(e).splitlines()[0][:200]})"


def run_case(encoder, b: int, dtype: torch.dtype, repeats: int, device: torch.device, reference: dict) -> dict:
    size = encoder.img_size
    x = torch.randn(b, 3, size, size, generator=torch.Generator().manual_seed(b)).to(device)
    ours = SDPAImageEncoder(encoder, dtype)
    autocast = contextlib.nullcontext if dtype == torch.float32 else partial(torch.autocast, device.type, dtype=dtype)

    def stock():
        with torch.no_grad(), autocast():
            return encoder(x)

    def ours_call():
        return ours(x)

    calls = {"stock": stock, "ours": ours_call}
    first, peak = {}, {}
    for name, fn in calls.items():  # untimed: warm-up, answers, peak memory of one call
        if device.type == "cuda":
            sync(device)
            torch.cuda.reset_peak_memory_stats(device)
            base = torch.cuda.memory_allocated(device)
        out = fn()
        sync(device)
        first[name] = out
        if device.type == "cuda":
            peak[name] = round((torch.cuda.max_memory_allocated(device) - base) / 2**30, 3)
    if dtype == torch.float32:
        reference[b] = first["stock"]  # stock's float32 embedding: what every other run is compared with
    want = reference.get(b)
    agreement = {} if want is None else {
        "ours_max_rel_diff_to_stock_float32": relative_error(first["ours"], want),
        "stock_max_rel_diff_to_stock_float32": relative_error(first["stock"], want),
    }
    if device.type == "cuda":
        agreement["attention_kernels"] = fused_attention_check(ours, x)
    del first
    times = {name: [] for name in calls}
    for r in range(repeats):
        for name in (("stock", "ours") if r % 2 == 0 else ("ours", "stock")):
            sync(device)
            t = time.perf_counter()
            calls[name]()
            sync(device)
            times[name].append(time.perf_counter() - t)
    out = {"batch": b, "dtype": str(dtype).replace("torch.", ""), **agreement}
    for name in calls:
        out[name] = stats(times[name])
        out[name]["seconds_per_image"] = round(out[name]["median_s"] / b, 5)
        if device.type == "cuda":
            out[name]["peak_gib_one_call"] = peak[name]
    out["speedup"] = round(out["stock"]["median_s"] / out["ours"]["median_s"], 2)
    print(json.dumps(out), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--model", default="vit_h", choices=sorted(MODELS))
    ap.add_argument("--depth", type=int, default=None, help="blocks (default: the model's, e.g. 32 for vit_h)")
    ap.add_argument("--size", type=int, default=1024, help="input side in pixels (SAM: 1024)")
    ap.add_argument("--batch", default="1,5", help="comma-separated images a call")
    ap.add_argument("--threads", type=int, default=None, help="CPU: torch threads")
    ap.add_argument("--dtypes", default=None, help="default: float32 on CPU; float32,bfloat16 on CUDA")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls each (default 3 on CPU, 10 on CUDA)")
    ap.add_argument("--tf32", action="store_true", help="CUDA: allow TF32 matmuls and convolutions (float32 runs, both encoders)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = args.tf32
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cuda = device.type == "cuda"
    depth = args.depth or MODELS[args.model][1]
    batches = [int(b) for b in args.batch.split(",")]
    dtypes = [getattr(torch, d) for d in (args.dtypes or ("float32,bfloat16" if cuda else "float32")).split(",")]
    dtypes.sort(key=lambda d: d != torch.float32)  # float32 first: the reference
    repeats = args.repeats or (10 if cuda else 3)
    out_path = args.out or ROOT / "bench" / "results" / f"sam_encoder_{'gpu' if cuda else 'cpu'}.json"

    load_before = os.getloadavg()
    encoder = sam_encoder(args.model, depth, args.size, device)
    reference: dict = {}
    results = [run_case(encoder, b, dtype, repeats, device, reference) for dtype in dtypes for b in batches]
    per_image = {}  # one 1296x840 image: its 5 crops one a call, or all 5 in one call
    for dtype in {r["dtype"] for r in results}:
        rows = {r["batch"]: r for r in results if r["dtype"] == dtype}
        per_image[dtype] = {name: {} for name in ("stock", "ours")}
        for name in ("stock", "ours"):
            if 1 in rows:
                per_image[dtype][name]["5_calls_of_1"] = round(CROPS_PER_IMAGE * rows[1][name]["median_s"], 4)
            if CROPS_PER_IMAGE in rows:
                per_image[dtype][name]["1_call_of_5"] = rows[CROPS_PER_IMAGE][name]["median_s"]
    width, full_depth, heads, _ = MODELS[args.model]
    cpu = f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, {torch.get_num_threads()} threads)"
    result = {
        "device": torch.cuda.get_device_name(device) if cuda else cpu,
        "torch": torch.__version__,
        "tf32": args.tf32 if cuda else None,
        "encoder": (f"segment_anything ImageEncoderViT {args.model} width {width}, {heads} heads, depth {depth} of {full_depth}, "
                    f"global blocks {list(global_blocks(args.model, depth))}, {args.size} px input "
                    f"({args.size // 16}x{args.size // 16} tokens), window 14, random weights"),
        "repeats": repeats,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "results": results,
        "seconds_per_1296x840_image_5_crops": per_image if args.size == 1024 and depth == full_depth else "n/a (reduced encoder)",
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
