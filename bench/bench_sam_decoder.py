"""SAM's mask decoder for B point prompts on one image: segment-anything's MaskDecoder against
lang_splat_vdb.sam_decoder.PointPromptDecoder, same weights, same inputs, same process.

The decoder is SAM's full-size one (transformer dim 256, 2 two-way blocks, 8 heads, MLP 2048,
a 64x64 image embedding: the same for vit_b, vit_l and vit_h) with random weights, which cost
what real ones cost. Inputs are what automatic mask generation gives it: one positive point a
prompt (plus the prompt encoder's padding point), the no-mask dense prompt. Stock runs as
masks.py ran it before (image embedding repeated per prompt inside MaskDecoder; bfloat16 = a
bfloat16 copy of the module). Each repeat times stock and ours once, in alternating order;
medians over repeats, after one untimed call each.

    flock /tmp/lsvdb-bench.lock .venv/bin/python bench/bench_sam_decoder.py            # CPU: B 16, 64; 1, 2 threads
    python bench/bench_sam_decoder.py --device cuda                                    # GPU: B 256, 1024; float32, bfloat16
    python bench/bench_sam_decoder.py --device cuda --tf32 --dtypes float32 --out bench/results/sam_decoder_gpu_tf32.json

Writes JSON (default bench/results/sam_decoder_cpu.json or sam_decoder_gpu.json): seconds a
call (median, p10, p90), the speed-up, seconds per 5120 prompts (one 1+4-crop image at
LangSplat's 32x32 points a crop), peak GPU memory, the largest difference of our answers from
stock's, load averages.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lang_splat_vdb.sam_decoder import PointPromptDecoder  # noqa: E402
from timing import relative_error, stats, sync  # noqa: E402

PROMPTS_PER_IMAGE = 5 * 32 * 32  # LangSplat: the image and 4 crops, 32x32 points each


def sam_decoder(device: torch.device, seed: int = 0):
    """SAM's MaskDecoder and PromptEncoder as build_sam builds them, random weights."""
    from segment_anything.modeling import MaskDecoder, PromptEncoder, TwoWayTransformer

    torch.manual_seed(seed)
    decoder = MaskDecoder(num_multimask_outputs=3, transformer=TwoWayTransformer(depth=2, embedding_dim=256, mlp_dim=2048, num_heads=8),
                          transformer_dim=256, iou_head_depth=3, iou_head_hidden_dim=256)
    prompts = PromptEncoder(embed_dim=256, image_embedding_size=(64, 64), input_image_size=(1024, 1024), mask_in_chans=16)
    return decoder.to(device).eval(), prompts.to(device).eval()


def inputs(prompts, b: int, device: torch.device, seed: int = 1):
    """One image embedding, b single-point prompts -> (image, pe, sparse [b, 2, 256], dense [b, 256, 64, 64])."""
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(1, 256, 64, 64, generator=g).to(device)
    coords = (torch.rand(b, 1, 2, generator=g) * 1024).to(device)
    labels = torch.ones(b, 1, dtype=torch.int, device=device)
    with torch.no_grad():
        sparse, dense = prompts(points=(coords, labels), boxes=None, masks=None)
        return image, prompts.get_dense_pe(), sparse, dense


def run_case(decoder, prompts, b: int, dtype: torch.dtype, repeats: int, device: torch.device) -> dict:
    image, pe, sparse, dense = inputs(prompts, b, device)
    image, pe, sparse, dense = (x.to(dtype) for x in (image, pe, sparse, dense))
    stock_module = decoder if dtype == torch.float32 else copy.deepcopy(decoder).to(dtype)
    ours = PointPromptDecoder(decoder, dtype=dtype)

    def stock():
        with torch.no_grad():
            return stock_module(image_embeddings=image, image_pe=pe, sparse_prompt_embeddings=sparse,
                                dense_prompt_embeddings=dense, multimask_output=True)

    def ours_call():
        return ours(image, pe, sparse, dense[:1])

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
    agreement = {"logits_max_rel_diff": relative_error(first["ours"][0], first["stock"][0]),
                 "iou_max_rel_diff": relative_error(first["ours"][1], first["stock"][1])}
    del first
    times = {name: [] for name in calls}
    for r in range(repeats):
        for name in (("stock", "ours") if r % 2 == 0 else ("ours", "stock")):
            sync(device)
            t = time.perf_counter()
            calls[name]()
            sync(device)
            times[name].append(time.perf_counter() - t)
    out = {"prompts": b, "dtype": str(dtype).replace("torch.", ""), **agreement}
    for name in calls:
        out[name] = stats(times[name])
        out[name]["seconds_per_5120_prompts"] = round(out[name]["median_s"] / b * PROMPTS_PER_IMAGE, 3)
        if device.type == "cuda":
            out[name]["peak_gib_one_call"] = peak[name]
    out["speedup"] = round(out["stock"]["median_s"] / out["ours"]["median_s"], 2)
    print(json.dumps(out), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--prompts", default=None, help="comma-separated batch sizes (default: 16,64 on CPU; 256,1024 on CUDA)")
    ap.add_argument("--threads", default="1,2", help="CPU: comma-separated torch thread counts")
    ap.add_argument("--dtypes", default=None, help="default: float32 on CPU; float32,bfloat16 on CUDA")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls each (default 5 on CPU, 20 on CUDA)")
    ap.add_argument("--tf32", action="store_true", help="CUDA: allow TF32 matmuls (float32 runs, both decoders)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    device = torch.device(args.device)
    cuda = device.type == "cuda"
    batches = [int(b) for b in (args.prompts or ("256,1024" if cuda else "16,64")).split(",")]
    dtypes = [getattr(torch, d) for d in (args.dtypes or ("float32,bfloat16" if cuda else "float32")).split(",")]
    threads = [torch.get_num_threads()] if cuda else [int(t) for t in args.threads.split(",")]
    repeats = args.repeats or (20 if cuda else 5)
    out_path = args.out or ROOT / "bench" / "results" / f"sam_decoder_{'gpu' if cuda else 'cpu'}.json"

    load_before = os.getloadavg()
    decoder, prompts = sam_decoder(device)
    results = []
    for n_threads in threads:
        torch.set_num_threads(n_threads)
        for dtype in dtypes:
            for b in batches:
                results.append({"threads": n_threads, **run_case(decoder, prompts, b, dtype, repeats, device)})
    result = {
        "device": torch.cuda.get_device_name(device) if cuda else f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)",
        "torch": torch.__version__,
        "tf32_matmul": torch.backends.cuda.matmul.allow_tf32 if cuda else None,
        "decoder": "segment_anything MaskDecoder, TwoWayTransformer(depth=2, embedding_dim=256, mlp_dim=2048, num_heads=8), 64x64 embedding, random weights",
        "prompts": "one positive point each (+ the prompt encoder's padding point), no mask input, multimask output",
        "repeats": repeats,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "results": results,
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
