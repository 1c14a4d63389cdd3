"""splatfacto vs langsplat-vdb on one synthetic scene: eval PSNR and training time per step.

#7's acceptance: same seed and steps, eval PSNR within 0.1 dB, training-time overhead of
langsplat-vdb (its embedding callback excluded) under 5%. Both methods run in this process
through nerfstudio's Trainer (its setup, optimisers, strategy and train_iteration; the loop
below is Trainer.train's, without its viewer, writers and checkpoints), on the same
dataset, then render every eval image and score it with the same PSNR code. Two things are
the same for both so that splatfacto can run offline: its LPIPS metric is built lazily (it
downloads AlexNet when the model is built) and never used, and its seed points are read with
plyfile (open3d is not importable on slim images). Both train over white, the synthetic
views' background. Order is A, B, A (splatfacto twice), so
drift between runs shows as the difference of the two splatfacto timings.

    python bench/bench_method_vs_splatfacto.py                      # CUDA: ~500k Gaussians
    python bench/bench_method_vs_splatfacto.py --quick          # CPU smoke (langsplat-vdb alone)

Writes JSON (default bench/results/method_vs_splatfacto.json).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def trainer_config(method: str, data: Path, out: Path, steps: int, seed: int):
    from nerfstudio.configs.method_configs import method_configs

    from lang_splat_vdb import nerfstudio_method as ns_method

    if method == "splatfacto":
        config = copy.deepcopy(method_configs["splatfacto"])
        parser = config.pipeline.datamanager.dataparser
        parser._target = ns_method.NerfstudioWithPlyfile  # same points, read without open3d
    else:
        config = ns_method.langsplat_vdb_trainer_config()
        config.pipeline.model.embed_at_end = False  # the callback is timed apart (lift, store benches)
        config.pipeline.model.embed_every = 0
    config.pipeline.datamanager.data = data
    # The synthetic views are rendered over white and have no alpha: with splatfacto's default
    # random background nothing in the scene can explain the sky, and eval (whose background is
    # then a fixed dark grey) scored the views that show it at ~8 dB for both methods alike.
    config.pipeline.model.background_color = "white"
    config.output_dir = out
    config.timestamp = method
    config.max_num_iterations = steps
    config.machine.seed = seed
    config.vis = "tensorboard"  # no viewer; nothing is written (the loop below has no writer calls)
    if not torch.cuda.is_available():
        config.machine.device_type = "cpu"
        config.pipeline.datamanager.cache_images = "cpu"
    return config


def pipeline_device(trainer) -> str:
    return str(next(trainer.pipeline.model.parameters()).device)


def train(method: str, data: Path, out: Path, steps: int, seed: int) -> dict:
    from nerfstudio.engine.callbacks import TrainingCallbackLocation
    from lang_splat_vdb.nerfstudio_method import _LPIPSBuiltLazily

    config = trainer_config(method, data, out, steps, seed)
    # As ns-train seeds before building the trainer (nerfstudio.scripts.train).
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    trainer = config.setup(local_rank=0, world_size=1)
    with _LPIPSBuiltLazily(enabled=False):
        trainer.setup()
    print(f"{method}: set up on {pipeline_device(trainer)}", flush=True)
    pipeline = trainer.pipeline
    step_times = []
    for step in range(steps):
        sync()
        t = time.perf_counter()
        pipeline.train()
        for cb in trainer.callbacks:
            cb.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
        trainer.train_iteration(step)
        for cb in trainer.callbacks:
            cb.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
        sync()
        step_times.append(time.perf_counter() - t)
        if (step + 1) % 250 == 0 or step == 0:  # a run stopped at a time limit still says how fast it was
            print(f"{method} step {step + 1}/{steps}: {1e3 * statistics.median(step_times[-250:]):.2f} ms/step, "
                  f"{int(pipeline.model.means.shape[0])} Gaussians", flush=True)
    psnrs = eval_psnr(pipeline)
    n = int(pipeline.model.means.shape[0])
    del trainer, pipeline
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
    warm = step_times[min(10, len(step_times) - 1):]
    return {
        "method": method,
        "steps": steps,
        "final_gaussians": n,
        "train_seconds": round(sum(step_times), 3),
        "step_ms_median": round(1e3 * statistics.median(warm), 3),
        "step_ms_mean": round(1e3 * statistics.fmean(warm), 3),
        "eval_psnr_mean": round(float(np.mean(psnrs)), 4),
        "eval_psnr_per_image": [round(p, 4) for p in psnrs],
    }


@torch.no_grad()
def eval_psnr(pipeline) -> list:
    """PSNR of every eval image, rendered from its camera (the same code for both methods)."""
    pipeline.eval()
    out = []
    for camera, batch in pipeline.datamanager.fixed_indices_eval_dataloader:
        render = pipeline.model.get_outputs_for_camera(camera)["rgb"].clamp(0, 1)
        gt = batch["image"].to(render.device)[..., :3].float()
        if batch["image"].dtype == torch.uint8:
            gt = gt / 255.0
        mse = torch.mean((render - gt) ** 2).item()
        out.append(10 * np.log10(1.0 / max(mse, 1e-12)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-gaussians", type=int, default=500_000, help="scene size; splatfacto seeds from all its means")
    ap.add_argument("--width", type=int, default=648)
    ap.add_argument("--height", type=int, default=420)
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--methods", default=None,
                    help="comma-separated; default splatfacto,langsplat-vdb,splatfacto on CUDA, langsplat-vdb on a CPU "
                         "(splatfacto's gsplat has no CPU rasteriser)")
    ap.add_argument("--quick", action="store_true", help="CPU smoke test: the 'ci' scene, 30 steps")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "method_vs_splatfacto.json")
    args = ap.parse_args()
    if args.methods is None:
        args.methods = "splatfacto,langsplat-vdb,splatfacto" if torch.cuda.is_available() else "langsplat-vdb"
    if args.quick:
        args.n_gaussians, args.width, args.height, args.views, args.steps = 5_000, 64, 48, 10, 30
    from lang_splat_vdb.gaussians import write_point_cloud_ply
    from lang_splat_vdb.synthetic import make_scene, write_scene

    device = "cuda" if torch.cuda.is_available() else "cpu"
    work = Path(tempfile.mkdtemp(prefix="method_vs_splatfacto_"))
    t = time.perf_counter()
    scene = make_scene("bench", layout="mixed", n_gaussians=args.n_gaussians, width=args.width,
                       height=args.height, n_views=args.views)
    data = write_scene(scene, work / "data", device=device)
    # Seed from every mean, so both start from the scene's ~n Gaussians (as SfM-dense seeds).
    write_point_cloud_ply(data / "sparse_pc.ply", scene.gaussians.means, scene.gaussians.rgb)
    scene_seconds = time.perf_counter() - t
    print(f"scene: {scene.gaussians.n} Gaussians, {args.views} views {args.width}x{args.height} ({scene_seconds:.0f} s)")

    runs = []
    for method in args.methods.split(","):
        r = train(method, data, work / "runs", args.steps, args.seed)
        print(json.dumps({k: v for k, v in r.items() if k != "eval_psnr_per_image"}))
        runs.append(r)

    def of(name):
        return [r for r in runs if r["method"] == name]

    summary = {}
    if of("splatfacto") and of("langsplat-vdb"):
        base, ours = of("splatfacto"), of("langsplat-vdb")[0]
        base_step = statistics.median([r["step_ms_median"] for r in base])
        summary = {
            "psnr_difference_db": round(ours["eval_psnr_mean"] - base[0]["eval_psnr_mean"], 4),
            "psnr_goal_db": 0.1,
            "step_time_ratio": round(ours["step_ms_median"] / base_step, 4),
            "overhead_goal": 1.05,
            "splatfacto_run_to_run_step_ratio": round(base[-1]["step_ms_median"] / base[0]["step_ms_median"], 4),
            "splatfacto_run_to_run_psnr_db": round(base[-1]["eval_psnr_mean"] - base[0]["eval_psnr_mean"], 4),
        }
    result = {
        "device": torch.cuda.get_device_name(0) if device == "cuda" else f"cpu ({platform.machine()}, {torch.get_num_threads()} threads)",
        "torch": torch.__version__,
        "load_average": os.getloadavg(),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "scene": {"n_gaussians": scene.gaussians.n, "seconds": round(scene_seconds, 1)},
        "runs": runs,
        "summary": summary,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
