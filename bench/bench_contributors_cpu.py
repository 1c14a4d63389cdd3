"""CPU cost of the contributor hook against a plain RGB render, in one process.

    .venv/bin/python bench/bench_contributors_cpu.py            # 100k Gaussians, 256x256, K=8
    .venv/bin/python bench/bench_contributors_cpu.py --n 20000 --views 3

Both sides run the project's torch path end to end from the same Gaussians and cameras
(projection, tile intersection, compositing): `gsplat_patch.contributors` against
`gsplat_patch.rasterization` in RGB mode. gsplat's own torch references call CUDA ops, so
they cannot be the CPU baseline. Reports the median seconds per view, views per second,
the ratio (what the hook costs in renders) and the peak resident memory of each phase over
the process's resting memory. Writes bench/results/contributors_cpu.json.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import threading
import time
from pathlib import Path

import psutil
import torch

from gsplat_patch import contributors, rasterization

RESULTS = Path(__file__).resolve().parent / "results"


class PeakRSS:
    """Samples this process's resident memory in a thread; peak over the value at entry."""

    def __init__(self, interval_s: float = 0.005):
        self.interval_s = interval_s
        self.proc = psutil.Process()

    def __enter__(self):
        self.base = self.proc.memory_info().rss
        self.peak = self.base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(self.interval_s)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.proc.memory_info().rss)

    @property
    def peak_mb(self) -> float:
        return (self.peak - self.base) / 2**20


def random_scene(n: int, seed: int):
    """Gaussians filling a 2 m cube 3 m in front of the cameras, sized like a trained scene's
    (a few pixels across at 256 px: most splatfacto Gaussians are small)."""
    gen = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=gen) * 2 - 1) * torch.tensor([1.0, 1.0, 1.0])
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=-1)
    scales = torch.exp(torch.empty(n, 3).uniform_(math.log(0.003), math.log(0.03), generator=gen))
    opacities = torch.rand(n, generator=gen) * 0.9 + 0.05
    colors = torch.rand(n, 3, generator=gen)
    return means, quats, scales, opacities, colors


def orbit_cameras(n_views: int, width: int, height: int, radius: float = 3.0):
    """Cameras on a ring around the origin looking at it: viewmats [C,4,4] (world->camera,
    OpenCV axes) and Ks [C,3,3] with a 60 degree horizontal field of view."""
    viewmats = []
    for i in range(n_views):
        a = 2 * math.pi * i / n_views
        eye = torch.tensor([radius * math.sin(a), -0.5, -radius * math.cos(a)])
        forward = torch.nn.functional.normalize(-eye, dim=0)
        right = torch.nn.functional.normalize(torch.linalg.cross(forward, torch.tensor([0.0, 1.0, 0.0])), dim=0)
        down = torch.linalg.cross(forward, right)
        rot = torch.stack([right, down, forward])  # rows: camera axes in world
        vm = torch.eye(4)
        vm[:3, :3] = rot
        vm[:3, 3] = -rot @ eye
        viewmats.append(vm)
    f = 0.5 * width / math.tan(math.radians(30))
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return torch.stack(viewmats), K.expand(n_views, 3, 3).contiguous()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100_000, help="number of Gaussians")
    ap.add_argument("--size", type=int, default=256, help="image width = height, pixels")
    ap.add_argument("--k", type=int, default=8, help="contributors kept per pixel")
    ap.add_argument("--views", type=int, default=5, help="timed views per side (after one warm-up)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS / "contributors_cpu.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    means, quats, scales, opacities, colors = random_scene(args.n, seed=0)
    viewmats, Ks = orbit_cameras(args.views + 1, args.size, args.size)
    w = h = args.size

    def render(c):
        with torch.no_grad():
            rasterization(
                means, quats, scales, opacities, colors, viewmats[c : c + 1], Ks[c : c + 1], w, h, packed=False
            )

    def hook(c):
        contributors(means, quats, scales, opacities, viewmats[c : c + 1], Ks[c : c + 1], w, h, K=args.k)

    # Warm-up on the extra view, then both sides back to back on each view, so that drift in
    # the machine's load (it is shared) hits both alike and the per-view ratio is fair.
    render(args.views)
    hook(args.views)
    render_t, hook_t, ratios = [], [], []
    render_peak, hook_peak = 0.0, 0.0
    for c in range(args.views):
        with PeakRSS() as mem:
            t0 = time.perf_counter()
            render(c)
            render_t.append(time.perf_counter() - t0)
        render_peak = max(render_peak, mem.peak_mb)
        with PeakRSS() as mem:
            t0 = time.perf_counter()
            hook(c)
            hook_t.append(time.perf_counter() - t0)
        hook_peak = max(hook_peak, mem.peak_mb)
        ratios.append(hook_t[-1] / render_t[-1])

    hook_med = statistics.median(hook_t)
    render_med = statistics.median(render_t)
    result = {
        "what": "gsplat_patch.contributors vs gsplat_patch.rasterization (RGB), torch path on CPU",
        "n_gaussians": args.n,
        "width": w,
        "height": h,
        "K": args.k,
        "views_timed": args.views,
        "threads": args.threads,
        "cpu": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "contributors_s_per_view_median": hook_med,
        "contributors_views_per_s": 1.0 / hook_med,
        "render_s_per_view_median": render_med,
        "ratio_contributors_over_render_median": statistics.median(ratios),
        "ratio_per_view": ratios,
        "contributors_s_per_view": hook_t,
        "render_s_per_view": render_t,
        "peak_rss_over_base_mb": {"contributors": hook_peak, "render": render_peak},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(
        f"contributors: {hook_med:.3f} s/view ({1 / hook_med:.2f} views/s), render {render_med:.3f} s/view, "
        f"ratio {result['ratio_contributors_over_render_median']:.2f}, peak RSS +{hook_peak:.0f} MB "
        f"(render +{render_peak:.0f} MB) -> {args.out}"
    )


if __name__ == "__main__":
    main()
