"""`lsvdb`: the project's command line.

    lsvdb demo [--out outputs/demo] [--preset ci]   map a synthetic scene and print a summary
    lsvdb synth OUT [--preset ci] [--seed 0]        write a synthetic scene with ground truth
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from lang_splat_vdb import synthetic


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    parser.add_argument("--preset", default="ci", choices=sorted(synthetic.PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--k", type=int, default=8, help="contributors kept per pixel")
    parser.add_argument("--dim", type=int, default=64, help="embedding dimension of the stand-in embeddings")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")


def main_demo(args: argparse.Namespace) -> int:
    """Generate a synthetic scene, compute contributors, lift embeddings, print a summary.

    The 2D semantics are the scene's ground-truth instance masks, each object's mask carrying
    one random unit vector per concept (two cats share one), so the summary checks the
    geometry of contributors and lifting alone: every object's Gaussians should come out
    nearest their own concept's vector.
    """
    from lang_splat_vdb.mapping import map_embeddings

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    t0 = time.perf_counter()
    scene = synthetic.make_scene(args.preset, args.seed)
    data_dir = synthetic.write_scene(scene, args.out / "scene", render=True, device=device, progress=True)
    t_scene = time.perf_counter() - t0
    scene = synthetic.load_scene(data_dir)
    cams = scene.cameras
    print(
        f"scene: preset {args.preset!r}, seed {args.seed}: {scene.gaussians.n:,} Gaussians, "
        f"{len(scene.objects)} objects, {cams.n} views at {cams.width}x{cams.height} "
        f"({t_scene:.1f} s) -> {data_dir}"
    )

    concepts = scene.concepts
    gen = torch.Generator().manual_seed(args.seed)
    concept_vectors = torch.nn.functional.normalize(torch.randn(len(concepts), args.dim, generator=gen), dim=-1)
    object_vectors = concept_vectors[[concepts.index(o.label) for o in scene.objects]]
    masks = [synthetic.read_instance_mask(data_dir / img["instance_mask_path"]) for img in scene.meta["images"]]

    def oracle_semantics(c: int):
        return masks[c].to(torch.int64) - 1, object_vectors

    t0 = time.perf_counter()
    lifted = map_embeddings(scene.gaussians, cams, oracle_semantics, args.dim, K=args.k, device=device)
    t_lift = time.perf_counter() - t0
    obs = lifted.observed.cpu()
    print(
        f"contributors + lift (K={args.k}, {device.type}): {cams.n} views in {t_lift:.2f} s; "
        f"{int(obs.sum()):,} of {scene.gaussians.n:,} Gaussians carry an embedding "
        f"(mean {lifted.n_obs[obs].float().mean():.1f} masks averaged each)"
    )

    nearest = (lifted.normalized().cpu() @ concept_vectors.T).argmax(dim=1)
    print(f"  {'object':<12}{'Gaussians':>10}{'embedded':>10}{'nearest own concept':>22}")
    for k, o in enumerate(scene.objects):
        members = o.member_ids
        seen = members[obs[members]]
        right = (nearest[seen] == concepts.index(o.label)).float().mean().item() if seen.numel() else float("nan")
        print(f"  {k}: {o.label:<9}{members.numel():>10}{seen.numel():>10}{right:>21.1%}")
    floor = (scene.labels < 0).nonzero()[:, 0]
    leaked = obs[floor].float().mean().item() if floor.numel() else 0.0
    print(f"  floor Gaussians given an object's embedding (edges, occlusion): {leaked:.1%}")

    out_file = args.out / "lifted.npz"
    np.savez_compressed(
        out_file,
        embeddings=lifted.embeddings.cpu().numpy(),
        weight_sum=lifted.weight_sum.cpu().numpy(),
        n_obs=lifted.n_obs.cpu().numpy(),
    )
    print(f"lifted embeddings -> {out_file}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lsvdb", description="Open-vocabulary queries on Gaussian splats.")
    sub = parser.add_subparsers(dest="command", required=True)
    add_demo_arguments(sub.add_parser("demo", help="map a synthetic scene end to end and print a summary"))
    synthetic.add_synth_arguments(sub.add_parser("synth", help="write a synthetic scene with ground truth"))
    args = parser.parse_args(argv)
    handlers = {"demo": main_demo, "synth": synthetic.main_synth}
    return handlers[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
