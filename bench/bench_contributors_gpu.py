"""GPU benchmark of the contributors kernel (gsplat_patch/cuda) and of end-to-end lifting.

Part 1, kernel: N random Gaussians (default 1M) seen from V views at 1296x840 (teatime's
resolution). Per view, with CUDA events, median over all views and rounds after warm-up:
  - render:     plain gsplat.rasterization RGB render (projection + tiles + raster), the unit;
  - render_sh3: the same with degree-3 SH colours, as splatfacto renders;
  - raster:     gsplat's rasterize_to_pixels stage alone, on the render's meta;
  - hook K:     our kernel on the render's meta (what the splatfacto hook adds to a render);
  - standalone K: gsplat projection + tile intersection + our kernel (no render at hand).
Part 2, lifting: a 530k-Gaussian scene, 180 views at 1296x840, K=16, ~100 random Voronoi
masks per view with random 512-d embeddings: projection + tiles + kernel + sparse
accumulation (lang_splat_vdb.lift.EmbeddingAccumulator when present) of sum_p w_i(p) E[label]
and sum_p w_i(p) per Gaussian, all on the GPU. Seconds, peak GPU memory, per-stage times.

Writes one JSON (--out). `--backend torch --small` runs the same flow on CPU through the
torch path (gsplat_patch.rasterize) for a dry run of the script itself; its timings mean
nothing.

    python bench/bench_contributors_gpu.py --out bench/results/contributors_gpu.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

WIDTH, HEIGHT = 1296, 840


# ----------------------------------------------------------------------------- scene
def make_scene(n, seed, device):
    """A capture-like random scene: 60% of the Gaussians on a surrounding 'room' sphere
    (every pixel sees background, as in real captures), 40% in a central object ball."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    n_room = int(0.6 * n)
    n_obj = n - n_room
    d = torch.randn(n_room, 3, generator=g)
    room = d / d.norm(dim=-1, keepdim=True) * (6.0 + 0.3 * torch.rand(n_room, 1, generator=g))
    u = torch.rand(n_obj, 1, generator=g) ** (1 / 3)
    d = torch.randn(n_obj, 3, generator=g)
    obj = d / d.norm(dim=-1, keepdim=True) * 1.2 * u
    means = torch.cat([room, obj])

    def loguniform(k, lo, hi):
        return torch.exp(math.log(lo) + torch.rand(k, 3, generator=g) * (math.log(hi) - math.log(lo)))

    scales = torch.cat([loguniform(n_room, 0.02, 0.12), loguniform(n_obj, 0.004, 0.04)])
    quats = torch.randn(n, 4, generator=g)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    opacities = torch.cat([0.3 + 0.7 * torch.rand(n_room, generator=g),
                           0.05 + 0.95 * torch.rand(n_obj, generator=g)])
    colors = torch.rand(n, 3, generator=g)
    sh = torch.randn(n, 16, 3, generator=g) * 0.1
    perm = torch.randperm(n, generator=g)  # no spatial order in memory, like a trained model
    out = dict(means=means[perm], quats=quats[perm], scales=scales[perm],
               opacities=opacities[perm], colors=colors[perm], sh=sh[perm])
    return {k: v.to(device) for k, v in out.items()}


def orbit_cameras(n_views, device, radius=3.0, seed=0):
    """World-to-camera [V,4,4] (OpenCV axes) on an orbit looking at the origin, and Ks."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    mats = []
    for v in range(n_views):
        az = 2 * math.pi * v / n_views
        el = 0.35 * math.sin(3 * az) + 0.05 * float(torch.randn(1, generator=g))
        eye = torch.tensor([radius * math.cos(az) * math.cos(el), radius * math.sin(el),
                            radius * math.sin(az) * math.cos(el)])
        fwd = -eye / eye.norm()
        right = torch.linalg.cross(fwd, torch.tensor([0.0, 1.0, 0.0]))
        right = right / right.norm()
        down = torch.linalg.cross(fwd, right)
        R = torch.stack([right, down, fwd])  # rows: camera axes in world
        M = torch.eye(4)
        M[:3, :3] = R
        M[:3, 3] = -R @ eye
        mats.append(M)
    f = 1000.0
    K = torch.tensor([[f, 0.0, WIDTH / 2], [0.0, f, HEIGHT / 2], [0.0, 0.0, 1.0]])
    return torch.stack(mats).to(device), K[None].repeat(n_views, 1, 1).to(device)


# ----------------------------------------------------------------------------- ops
class GsplatOps:
    """gsplat 1.4.0's CUDA render and stages, and our kernel."""

    name = "cuda"

    def __init__(self):
        import gsplat
        from gsplat_patch import _cuda

        if not _cuda.available():
            raise RuntimeError(f"contributors kernel unavailable: {_cuda.load_error()!r}")
        self.gsplat, self.cuda = gsplat, _cuda

    def render(self, s, viewmat, K, sh=False):
        if sh:
            return self.gsplat.rasterization(s["means"], s["quats"], s["scales"], s["opacities"],
                                             s["sh"], viewmat, K, WIDTH, HEIGHT, sh_degree=3,
                                             packed=False)
        return self.gsplat.rasterization(s["means"], s["quats"], s["scales"], s["opacities"],
                                         s["colors"], viewmat, K, WIDTH, HEIGHT, packed=False)

    def meta(self, s, viewmat, K, tile_size=16):
        """Projection + tile intersection only, as rasterization does before its raster."""
        radii, means2d, depths, conics, _ = self.gsplat.fully_fused_projection(
            s["means"], None, s["quats"], s["scales"], viewmat, K, WIDTH, HEIGHT, packed=False)
        tw, th = math.ceil(WIDTH / tile_size), math.ceil(HEIGHT / tile_size)
        _, isect_ids, flatten_ids = self.gsplat.isect_tiles(means2d, radii, depths, tile_size, tw, th)
        offsets = self.gsplat.isect_offset_encode(isect_ids, viewmat.shape[0], tw, th)
        return dict(means2d=means2d, conics=conics, opacities=s["opacities"][None].expand(viewmat.shape[0], -1),
                    isect_offsets=offsets, flatten_ids=flatten_ids, width=WIDTH, height=HEIGHT,
                    tile_size=tile_size)

    def raster(self, s, meta):
        C = meta["means2d"].shape[0]
        return self.gsplat.rasterize_to_pixels(
            meta["means2d"], meta["conics"], s["colors"].expand(C, -1, -1), meta["opacities"],
            WIDTH, HEIGHT, meta["tile_size"], meta["isect_offsets"], meta["flatten_ids"])

    def contributors(self, meta, K):
        return self.cuda.contributors_fwd(meta["means2d"], meta["conics"], meta["opacities"],
                                          meta["isect_offsets"], meta["flatten_ids"], meta["width"],
                                          meta["height"], meta["tile_size"], K)


def load_fast_variant():
    """The kernel built with -DLSVDB_FAST_MATH (FMAs, __expf as gsplat): timing only."""
    import os

    from torch.utils.cpp_extension import load

    from gsplat_patch import _cuda

    src = Path(_cuda.__file__).parent / "cuda"
    build = _cuda._cache_dir() / "variant_fast"
    build.mkdir(parents=True, exist_ok=True)
    return load(name="lsvdb_contributors_fast", sources=[str(src / s) for s in _cuda._SOURCES],
                build_directory=str(build), extra_cflags=["-O3"],
                extra_cuda_cflags=["-O3", "-DLSVDB_FAST_MATH"],
                verbose=os.environ.get("LSVDB_CUDA_VERBOSE", "0") == "1")


class TorchOps(GsplatOps):
    """The torch path, for a CPU dry run of this script (timings meaningless)."""

    name = "torch"

    def __init__(self):
        from gsplat_patch import rasterize

        self.r = rasterize

    def render(self, s, viewmat, K, sh=False):
        if sh:
            return self.r.rasterization(s["means"], s["quats"], s["scales"], s["opacities"], s["sh"],
                                        viewmat, K, WIDTH, HEIGHT, sh_degree=3, packed=False)
        return self.r.rasterization(s["means"], s["quats"], s["scales"], s["opacities"],
                                    s["colors"], viewmat, K, WIDTH, HEIGHT, packed=False)

    def meta(self, s, viewmat, K, tile_size=16):
        return self.render(s, viewmat, K)[2]

    def raster(self, s, meta):
        C = meta["means2d"].shape[0]
        return self.r.rasterize_pixels(meta["means2d"], meta["conics"], s["colors"].expand(C, -1, -1),
                                       meta["opacities"], meta["isect_offsets"], meta["flatten_ids"],
                                       WIDTH, HEIGHT, meta["tile_size"])

    def contributors(self, meta, K):
        return self.r.rasterize_contributors(meta["means2d"], meta["conics"], meta["opacities"],
                                             meta["isect_offsets"], meta["flatten_ids"], WIDTH,
                                             HEIGHT, K, meta["tile_size"])


class Timer:
    """Milliseconds of a region: CUDA events on GPU (no sync inside the loop), else wall."""

    def __init__(self, device):
        self.cuda = device.type == "cuda"
        self.pairs = []

    def __call__(self, fn):
        if self.cuda:
            a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            a.record()
            out = fn()
            b.record()
            self.pairs.append((a, b))
        else:
            t = time.perf_counter()
            out = fn()
            self.pairs.append(time.perf_counter() - t)
        return out

    def ms(self):
        if self.cuda:
            torch.cuda.synchronize()
            return [a.elapsed_time(b) for a, b in self.pairs]
        return [1e3 * t for t in self.pairs]


def summary(ms):
    ms = sorted(ms)
    return dict(median_ms=statistics.median(ms), p10_ms=ms[len(ms) // 10],
                p90_ms=ms[(9 * len(ms)) // 10], n=len(ms))


# ----------------------------------------------------------------------------- part 1
def bench_kernel(ops, device, n_gauss, n_views, rounds, warmup, ks, fast=None):
    scene = make_scene(n_gauss, seed=1, device=device)
    viewmats, Ks = orbit_cameras(n_views, device, seed=1)
    views = [(viewmats[v:v + 1], Ks[v:v + 1]) for v in range(n_views)]
    res = dict(n_gaussians=n_gauss, n_views=n_views, rounds=rounds, width=WIDTH, height=HEIGHT)

    with torch.no_grad():
        for v in views[:warmup]:
            ops.render(scene, *v)
            ops.render(scene, *v, sh=True)
        metas = []
        for v in views:
            _, alpha, meta = ops.render(scene, *v)
            metas.append({k: meta[k] for k in ("means2d", "conics", "opacities", "isect_offsets",
                                                "flatten_ids", "width", "height", "tile_size")})
            metas[-1]["alpha_mean"] = float(alpha.mean())
        n_isects = [m["flatten_ids"].numel() for m in metas]
        res["scene"] = dict(
            n_isects_mean=statistics.mean(n_isects), n_isects_max=max(n_isects),
            mean_list_per_tile=statistics.mean(n_isects) / metas[0]["isect_offsets"].numel(),
            alpha_mean=statistics.mean(m["alpha_mean"] for m in metas))

        def timed(fn):
            t = Timer(device)
            for _ in range(rounds):
                for i, v in enumerate(views):
                    t(lambda: fn(i, v))
            return summary(t.ms())

        res["render"] = timed(lambda i, v: ops.render(scene, *v))
        res["render_sh3"] = timed(lambda i, v: ops.render(scene, *v, sh=True))
        for _ in range(warmup):
            ops.raster(scene, metas[0])
        res["raster"] = timed(lambda i, v: ops.raster(scene, metas[i]))
        res["hook"], res["standalone"], res["saturation"] = {}, {}, {}
        for K in ks:
            for _ in range(warmup):
                ops.contributors(metas[0], K)
            res["hook"][K] = timed(lambda i, v: ops.contributors(metas[i], K))
            res["standalone"][K] = timed(lambda i, v: ops.contributors(ops.meta(scene, *v), K))
            ids, w = ops.contributors(metas[0], K)
            res["saturation"][K] = dict(  # how full the lists are (view 0)
                frac_pixels_full=float((ids[..., -1] >= 0).float().mean()),
                mean_kept=float((ids >= 0).sum(-1).float().mean()))
        if fast is not None:
            res["hook_fast_math"] = {}
            for K in ks:
                run = lambda m: fast.contributors_fwd(m["means2d"], m["conics"], m["opacities"].contiguous(),
                                                      m["isect_offsets"], m["flatten_ids"], WIDTH, HEIGHT,
                                                      m["tile_size"], K)
                run(metas[0])
                res["hook_fast_math"][K] = timed(lambda i, v: run(metas[i]))
        unit = res["render"]["median_ms"]
        res["ratio_hook_to_render"] = {K: res["hook"][K]["median_ms"] / unit for K in ks}
        res["ratio_standalone_to_render"] = {K: res["standalone"][K]["median_ms"] / unit for K in ks}
        res["ratio_hook_to_raster"] = {K: res["hook"][K]["median_ms"] / res["raster"]["median_ms"]
                                       for K in ks}
    return res


# ----------------------------------------------------------------------------- part 2
def voronoi_labels(n_views, n_masks, device, seed, unlabelled=0.1):
    """[V,H,W] int32 label maps: Voronoi cells of n_masks random seeds; a random tenth of
    the cells is -1 (no mask), as SAM leaves some pixels unlabelled."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(HEIGHT, device=device, dtype=torch.float32),
                            torch.arange(WIDTH, device=device, dtype=torch.float32), indexing="ij")
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)  # [P, 2]
    out = torch.empty(n_views, HEIGHT * WIDTH, dtype=torch.int32, device=device)
    for v in range(n_views):
        seeds = (torch.rand(n_masks, 2, generator=g) * torch.tensor([WIDTH, HEIGHT])).to(device)
        lab = torch.empty(HEIGHT * WIDTH, dtype=torch.int64, device=device)
        for start in range(0, pix.shape[0], 1 << 18):
            lab[start:start + (1 << 18)] = torch.cdist(pix[start:start + (1 << 18)], seeds).argmin(-1)
        drop = (torch.rand(n_masks, generator=g) < unlabelled).to(device)
        out[v] = torch.where(drop[lab], torch.full_like(lab, -1), lab).to(torch.int32)
    return out.reshape(n_views, HEIGHT, WIDTH)


def bench_lift(ops, device, n_gauss, n_views, K, n_masks, dim, warmup):
    try:
        from lang_splat_vdb.lift import EmbeddingAccumulator

        accumulator = "lang_splat_vdb.lift.EmbeddingAccumulator"
    except ImportError:  # pragma: no cover - lift.py is the lead's; fall back to the same sums
        EmbeddingAccumulator = None
        accumulator = "bench-internal"
    scene = make_scene(n_gauss, seed=2, device=device)
    viewmats, Ks = orbit_cameras(n_views, device, seed=2)
    t = time.perf_counter()
    labels = voronoi_labels(n_views, n_masks, device, seed=3)
    g = torch.Generator(device="cpu").manual_seed(4)
    emb = torch.nn.functional.normalize(torch.randn(n_views, n_masks, dim, generator=g), dim=-1).to(device)
    if device.type == "cuda":
        torch.cuda.synchronize()
    label_s = time.perf_counter() - t

    def run(n):
        acc = EmbeddingAccumulator(n_gauss, dim, device)
        stages = {"meta": Timer(device), "kernel": Timer(device), "accumulate": Timer(device)}
        for v in range(n):
            meta = stages["meta"](lambda: ops.meta(scene, viewmats[v:v + 1], Ks[v:v + 1]))
            ids, w = stages["kernel"](lambda: ops.contributors(meta, K))
            stages["accumulate"](lambda: acc.add_view(ids[0], w[0], labels[v], emb[v]))
        return acc.result(), stages

    with torch.no_grad():
        run(warmup)
        if device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
        t = time.perf_counter()
        lifted, stages = run(n_views)
        if device.type == "cuda":
            torch.cuda.synchronize()
        total = time.perf_counter() - t
        res = dict(n_gaussians=n_gauss, n_views=n_views, K=K, masks_per_view=n_masks, dim=dim,
                   width=WIDTH, height=HEIGHT, accumulator=accumulator, seconds=total,
                   label_generation_s_untimed=label_s,
                   stage_ms_sum={k: sum(s.ms()) for k, s in stages.items()},
                   observed_fraction=float(lifted.observed.float().mean()),
                   mean_n_obs=float(lifted.n_obs.float().mean()))
        if device.type == "cuda":
            res["peak_gpu_mem_gb"] = torch.cuda.max_memory_allocated() / 1e9
            res["gpu_mem_before_loop_gb"] = base / 1e9
        # Cross-check one thing a user would: a Gaussian's embedding is a convex mix of unit
        # vectors, so its norm is <= 1 (and > 0 where observed).
        norms = lifted.embeddings[lifted.observed].norm(dim=-1)
        res["embedding_norm_max"] = float(norms.max()) if norms.numel() else None
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="bench/results/contributors_gpu.json")
    ap.add_argument("--backend", choices=["cuda", "torch"], default="cuda")
    ap.add_argument("--small", action="store_true", help="tiny sizes (dry run of the script)")
    ap.add_argument("--skip-lift", action="store_true")
    ap.add_argument("--skip-kernel", action="store_true")
    ap.add_argument("--views", type=int, default=24, help="views of the kernel benchmark")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--fast-variant", action="store_true",
                    help="also time the kernel built with FMAs and __expf (not exact)")
    ap.add_argument("--build-only", action="store_true", help="build the kernel (and variant), exit")
    args = ap.parse_args()
    if args.build_only:
        from gsplat_patch import _cuda

        _cuda._load()
        if args.fast_variant:
            load_fast_variant()
        print("built")
        return
    global WIDTH, HEIGHT
    device = torch.device("cuda" if args.backend == "cuda" else "cpu")
    ops = GsplatOps() if args.backend == "cuda" else TorchOps()
    if args.small:
        WIDTH, HEIGHT = 160, 104
    out = dict(backend=ops.name, torch=torch.__version__, cuda=torch.version.cuda,
               python=platform.python_version(), small=args.small)
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(0)
        out["device"] = dict(name=p.name, sms=p.multi_processor_count, mem_gb=p.total_memory / 1e9)
    ks = [8, 16, 32, 64]
    if not args.skip_kernel:
        n = 20_000 if args.small else 1_000_000
        fast = load_fast_variant() if args.fast_variant and ops.name == "cuda" else None
        out["kernel"] = bench_kernel(ops, device, n, 3 if args.small else args.views,
                                     1 if args.small else args.rounds, 1 if args.small else 3, ks,
                                     fast=fast)
        k = out["kernel"]
        print(f"render {k['render']['median_ms']:.3f} ms  render_sh3 {k['render_sh3']['median_ms']:.3f} ms  "
              f"raster {k['raster']['median_ms']:.3f} ms  isects/view {k['scene']['n_isects_mean']:.3g}")
        for K in ks:
            print(f"K={K:2d} hook {k['hook'][K]['median_ms']:.3f} ms ({k['ratio_hook_to_render'][K]:.2f} renders)"
                  f"  standalone {k['standalone'][K]['median_ms']:.3f} ms "
                  f"({k['ratio_standalone_to_render'][K]:.2f} renders)  full lists {k['saturation'][K]['frac_pixels_full']:.2f}"
                  + (f"  fast-math {k['hook_fast_math'][K]['median_ms']:.3f} ms" if "hook_fast_math" in k else ""))
    if not args.skip_lift:
        small = args.small
        out["lift"] = bench_lift(ops, device, 20_000 if small else 530_000, 4 if small else 180, 16,
                                 20 if small else 100, 512, 1 if small else 3)
        l = out["lift"]
        print(f"lift {l['n_views']} views x {l['n_gaussians']} Gaussians: {l['seconds']:.2f} s, "
              f"peak {l.get('peak_gpu_mem_gb', float('nan')):.2f} GB, stages ms {l['stage_ms_sum']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1, default=str))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
