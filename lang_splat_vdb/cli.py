"""`lsvdb`: the project's command line.

    lsvdb demo [--out outputs/demo] [--preset small]  synth -> embed -> query, checked against truth
    lsvdb synth OUT [--preset ci] [--seed 0]        write a synthetic scene with ground truth
    lsvdb embed --ply scene.ply --data DATASET --out RUN   map any 3DGS PLY scene
    lsvdb embed CONFIG.yml [--out RUN]              map a trained nerfstudio run
    lsvdb query RUN "bear" [--json]                 objects that answer a text query
    lsvdb export RUN "bear" --out bear.ply          the objects' Gaussians as 3DGS PLY
    lsvdb serve RUN [--host 127.0.0.1 --port 8000 --api-key KEY]   the HTTP JSON service

A RUN is a mapped run folder (lang_splat_vdb/scene.py says what it holds).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

# Nothing heavier than numpy at import: `lsvdb serve`'s clustering processes are spawned, and a
# spawned process imports the parent's main module (this one) before anything else; torch
# alone would cost each of them ~650 MB. The stages are imported where they are used.


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    from lang_splat_vdb import synthetic

    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    parser.add_argument("--preset", default="small", choices=sorted(synthetic.PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--k", type=int, default=8, help="contributors kept per pixel")
    parser.add_argument("--device", default="auto", help="torch device (auto: cuda if available, else cpu)")


def main_demo(args: argparse.Namespace) -> int:
    """The whole system on a synthetic scene, with no weights to download and no server.

    synth (a scene with ground truth) -> embed (weight-free fallback masks, the project's tiny
    trained CLIP, contributors, lift, embedded Qdrant Edge) -> one query per concept in the
    scene, each answer checked against the ground truth: a hit when the best object's
    centroid lies inside a ground-truth box of that concept.
    """
    import torch

    from lang_splat_vdb import synthetic
    from lang_splat_vdb.encode import tiny_clip_config
    from lang_splat_vdb.export import export_ply, export_recoloured
    from lang_splat_vdb.masks import FelzenszwalbMasksConfig
    from lang_splat_vdb.render import query_picture, visible_area
    from lang_splat_vdb.scene import EmbedConfig, Scene, cameras_in_frame, embed_ply

    torch.set_num_threads(min(2, torch.get_num_threads()))
    device = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    t0 = time.perf_counter()
    scene = synthetic.make_scene(args.preset, args.seed)
    data_dir = synthetic.write_scene(scene, args.out / "data", render=True, device=device, progress=True)
    cams = scene.cameras
    print(
        f"scene: preset {args.preset!r}, seed {args.seed}: {scene.gaussians.n:,} Gaussians, "
        f"{len(scene.objects)} objects, {cams.n} views at {cams.width}x{cams.height} "
        f"({time.perf_counter() - t0:.1f} s) -> {data_dir}"
    )

    t0 = time.perf_counter()
    config = EmbedConfig(
        masks=FelzenszwalbMasksConfig(),
        encoder=tiny_clip_config(device=device),
        contributors_k=args.k,
        device=device,
    )
    run = embed_ply(data_dir / "scene.ply", data_dir, args.out / "run", config)
    print(f"mapped (masks, CLIP, contributors K={args.k}, lift, Qdrant Edge) in {time.perf_counter() - t0:.1f} s -> {run}")

    hits, found, pictures = 0, [], []
    exports = args.out / "exports"
    with Scene.open(run) as mapped:
        print(f"  {'query':<12}{'objects':>8}  {'best centroid (m)':<24}{'truth centre (m)':<24}hit")
        for label in scene.concepts:
            answer = mapped.answer(label)
            objects = answer.objects
            truths = [scene.objects[i] for i in scene.instances(label)]
            # A picture per query: the view showing the matches best; for a miss, the view
            # showing the object that should have been found.
            view = None
            if not any(len(v[0]) for v in answer.matches.values()):
                in_model = cameras_in_frame(cams, np.linalg.inv(mapped.model_to_capture))
                view = int(np.argmax(visible_area(mapped.gaussians.means.numpy(), truths[0].member_ids.numpy(), in_model)))
            pictures.append(query_picture(mapped, answer, exports / f"{label}.png", cameras=cams, view=view,
                                          scale=max(1.0, 512 / cams.width)))
            if not objects:
                print(f"  {label:<12}{0:>8}  {'-':<24}{_xyz(truths[0].center):<24}no")
                continue
            best = np.asarray(objects[0].centroid)
            inside = [t for t in truths if np.all(best >= t.box_min.numpy()) and np.all(best <= t.box_max.numpy())]
            hits += bool(inside)
            found.append(objects[0])
            export_ply(mapped, objects[0], exports / f"{label}.ply")
            truth = (inside or truths)[0]
            print(f"  {label:<12}{len(objects):>8}  {_xyz(best):<24}{_xyz(truth.center):<24}{'yes' if inside else 'no'}")
        if found:
            export_recoloured(mapped, found, exports / "scene_recoloured.ply")
    print(f"{hits} of {len(scene.concepts)} queries put their best object inside the right ground-truth box")
    print(f"each best object's Gaussians (3DGS PLY, capture frame) and the recoloured scene -> {exports}")
    print(f"a picture per query (matches in magenta, each object's box and label in blue): "
          f"{', '.join(str(p) for p in pictures)}")
    print(f"ask more:     lsvdb query {run} \"cat\" --json")
    print(f"HTTP service: lsvdb serve {run}   (127.0.0.1:8000, schema at /docs)")
    print(f"any 3DGS viewer opens {exports / 'scene_recoloured.ply'}; nerfstudio's viewer panel: README, 'In the viewer'")
    return 0


def _xyz(v) -> str:
    return "(" + ", ".join(f"{float(x):.2f}" for x in v) + ")"


# ----------------------------------------------------------------------------- embed


def add_embed_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", nargs="?", type=Path, default=None,
                        help="a nerfstudio run's config.yml (splatfacto, langsplat-vdb); or give --ply and --data")
    parser.add_argument("--ply", type=Path, default=None, help="a 3DGS PLY scene (any trainer)")
    parser.add_argument("--data", type=Path, default=None,
                        help="nerfstudio-format dataset (transforms.json + images): the PLY's views; for CONFIG.yml, "
                             "the dataset if it moved since training")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder to write (required with --ply; default for CONFIG.yml: the run's folder)")
    parser.add_argument("--ply-frame", default="capture", choices=["capture", "original", "training"],
                        help="frame of the PLY: capture = transforms.json's poses (default); original = COLMAP's, "
                             "before the dataset's applied_transform; training = nerfstudio's (ns-export)")
    parser.add_argument("--dataparser-transforms", type=Path, default=None,
                        help="a nerfstudio run's dataparser_transforms.json (needed for --ply-frame training)")
    parser.add_argument("--step", type=int, default=None, help="CONFIG.yml: checkpoint step (default: latest)")
    parser.add_argument("--settings", type=Path, default=None,
                        help="a YAML settings file (see configs/, e.g. configs/langsplat_fast_gpu.yaml); the flags "
                             "below change it. For CONFIG.yml it replaces the run's own settings")
    parser.add_argument("--semantics", default=None, choices=["masks", "oracle"],
                        help="masks: masks + CLIP (default); oracle: a synthetic scene's ground-truth masks")
    parser.add_argument("--masks", default=None, choices=["sam", "felzenszwalb"],
                        help="mask generator: sam (default; needs --sam-checkpoint) or felzenszwalb (no weights). "
                             "Flags left out take the settings file's or the langsplat-vdb run's own settings")
    parser.add_argument("--sam-checkpoint", type=Path, default=None, help="SAM checkpoint, e.g. sam_vit_h_4b8939.pth")
    parser.add_argument("--sam-model", default=None, choices=["vit_h", "vit_l", "vit_b"], help="SAM backbone (default vit_h)")
    parser.add_argument("--mask-levels", default=None,
                        help="comma-separated mask levels: default, whole, part, subpart (default: default)")
    parser.add_argument("--level", type=int, default=None, help="index of the level to lift into the store (default 0)")
    parser.add_argument("--encoder-model", default=None, help="open_clip model name (default ViT-B-16)")
    parser.add_argument("--encoder-pretrained", default=None,
                        help="open_clip pretrained tag or a local checkpoint file (default laion2b_s34b_b88k)")
    parser.add_argument("--tiny", action="store_true",
                        help="the project's tiny trained test model instead of --encoder-model/--encoder-pretrained")
    parser.add_argument("--k", type=int, default=None, help="contributors kept per pixel (default 8)")
    parser.add_argument("--min-labelled-share", type=float, default=None,
                        help="store a Gaussian only if this share of its weight fell on masked pixels (default 0.5)")
    parser.add_argument("--threshold", type=float, default=None, help="default cosine threshold to record in the run")
    parser.add_argument("--store-url", default=None, help="a Qdrant server (http://host:6333) instead of the embedded store")
    parser.add_argument("--store-collection", default="gaussians", help="collection name on the Qdrant server")
    parser.add_argument("--device", default=None, help="torch device (default auto: cuda if available)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def embed_config_from_args(args: argparse.Namespace, base=None):
    """EmbedConfig from the flags given, on top of `base` (a settings file's or a run's own
    settings) or the defaults: a flag left out changes nothing of the base."""
    import dataclasses
    import os

    from lang_splat_vdb.scene import EmbedConfig
    from lang_splat_vdb.store import StoreConfig

    cfg = dataclasses.replace(base) if base is not None else EmbedConfig()
    if args.semantics is not None:
        cfg.semantics = args.semantics
    if args.device is not None:
        cfg.device = args.device
    cfg.progress = not args.quiet
    if cfg.semantics == "masks":
        from lang_splat_vdb.encode import OpenCLIPEncoderConfig, tiny_clip_config
        from lang_splat_vdb.masks import FelzenszwalbMasksConfig, SAMMasksConfig

        levels = None if args.mask_levels is None else tuple(v.strip() for v in args.mask_levels.split(",") if v.strip())
        kind = {"sam": SAMMasksConfig, "felzenszwalb": FelzenszwalbMasksConfig}.get(args.masks)
        if args.sam_checkpoint is not None or args.sam_model is not None:
            if args.masks == "felzenszwalb":
                raise ValueError("--masks felzenszwalb takes no --sam-checkpoint or --sam-model: drop one or the other")
            kind = SAMMasksConfig
        if cfg.masks is None or (kind is not None and not isinstance(cfg.masks, kind)):
            cfg.masks = (kind or SAMMasksConfig)()
        if isinstance(cfg.masks, SAMMasksConfig):
            cfg.masks = dataclasses.replace(cfg.masks, checkpoint=args.sam_checkpoint or cfg.masks.checkpoint,
                                            model_type=args.sam_model or cfg.masks.model_type,
                                            device=args.device or cfg.masks.device)
        if levels is not None:
            cfg.masks = dataclasses.replace(cfg.masks, levels=levels)
        if args.tiny:
            cfg.encoder = tiny_clip_config()
        elif args.encoder_model or args.encoder_pretrained or cfg.encoder is None:
            cfg.encoder = OpenCLIPEncoderConfig(model_name=args.encoder_model or "ViT-B-16",
                                                pretrained=args.encoder_pretrained or "laion2b_s34b_b88k")
        if args.device is not None:
            cfg.encoder = dataclasses.replace(cfg.encoder, device=args.device)
    if args.k is not None:
        cfg.contributors_k = args.k
    if args.min_labelled_share is not None:
        cfg.min_labelled_share = args.min_labelled_share
    if args.level is not None:
        cfg.level = args.level
    if args.threshold is not None:
        cfg.query_threshold = args.threshold
    if args.store_url:
        cfg.store = StoreConfig(backend="remote", url=args.store_url, collection=args.store_collection,
                                api_key=os.environ.get("LSVDB_QDRANT_API_KEY") or None)
    return cfg


def main_embed(args: argparse.Namespace) -> int:
    """Map a scene into a run folder: masks -> CLIP -> contributors + lift -> store."""
    from lang_splat_vdb.scene import embed_nerfstudio, embed_ply, read_run_info
    from lang_splat_vdb.settings import load_embed_config

    if (args.config is None) == (args.ply is None):
        raise ValueError("give either a nerfstudio CONFIG.yml or --ply scene.ply --data DATASET (not both)")
    t0 = time.perf_counter()
    if args.ply is not None and (args.data is None or args.out is None):
        raise ValueError("--ply needs --data DATASET (its images and poses) and --out RUN (the run folder to write)")
    settings = load_embed_config(args.settings) if args.settings is not None else None
    if args.ply is not None:
        run = embed_ply(args.ply, args.data, args.out, embed_config_from_args(args, settings), ply_frame=args.ply_frame,
                        dataparser_transforms=args.dataparser_transforms)
    else:
        from lang_splat_vdb.reconstruct import read_config
        from lang_splat_vdb.scene import embed_config_of_run

        base = settings if settings is not None else embed_config_of_run(read_config(args.config)[0])
        run = embed_nerfstudio(args.config, args.out, embed_config_from_args(args, base), data=args.data, step=args.step)
    info = read_run_info(run)
    n = info["scene"].get("n_gaussians")
    print(f"embedded {info['n_embedded']:,} of {n:,} Gaussians with {info['provenance']['encoder_name']} "
          f"in {time.perf_counter() - t0:.1f} s -> {run}")
    images = (info.get("mapping") or {}).get("images") or {}
    if images.get("unreadable") or images.get("no_masks"):
        print(f"images: {images.get('unreadable', 0)} unreadable (skipped, see the warnings above), "
              f"{images.get('no_masks', 0)} without masks")
    print(f"query it: lsvdb query {run} \"cat\"   (or lsvdb serve {run})")
    return 0


# ----------------------------------------------------------------------------- query, export, serve


def add_query_arguments(parser: argparse.ArgumentParser, for_export: bool = False) -> None:
    parser.add_argument("run", type=Path, help="a mapped run folder (lsvdb embed --out)")
    parser.add_argument("text", help="what to find: \"bear\", \"mug; kettle\", \"chair but not the table\"")
    parser.add_argument("--threshold", type=float, default=None,
                        help="cosine (or relevancy with --mode relevancy); default: the encoder's")
    parser.add_argument("--limit", type=int, default=None, help="at most this many Gaussians per phrase")
    parser.add_argument("--mode", default="cosine", choices=["cosine", "relevancy"])
    if for_export:
        parser.add_argument("--frame", default="capture", choices=["capture", "training", "model"],
                            help="frame of the written Gaussians (default: capture; model: as the run stores them)")
    else:
        parser.add_argument("--frame", default="capture", choices=["capture", "training"],
                            help="coordinates of the objects (default: the capture frame)")
    parser.add_argument("--device", default="auto", help="where the text encoder runs")
    if not for_export:
        parser.add_argument("--json", action="store_true", help="print the answer as JSON")
        parser.add_argument("--members", action="store_true", help="with --json: each object's Gaussian ids")


def _answer(args: argparse.Namespace):
    from lang_splat_vdb.scene import Scene

    scene = Scene.open(args.run, device=args.device)
    try:
        scene.warm_up()
        frame = "capture" if args.frame == "model" else args.frame
        answer = scene.answer(args.text, args.threshold, args.limit, args.mode, frame=frame)
    except BaseException:
        scene.close()
        raise
    return scene, answer


def main_query(args: argparse.Namespace) -> int:
    """Print the objects that answer a text query (a table, or JSON with --json)."""
    import json
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # library warnings; the answer's own go to its "warnings"
        scene, answer = _answer(args)
    with scene:
        if args.json:
            print(json.dumps(answer.to_dict(with_members=args.members), indent=2))
            return 0
        for w in answer.warnings:
            print(f"warning: {w}", file=sys.stderr)
        n = ", ".join(f"{k!r}: {len(v[0])}" for k, v in answer.matches.items())
        unit = "capture frame" if args.frame == "capture" else "training frame"
        print(f"{args.text!r} ({answer.mode} >= {answer.threshold:g}): Gaussians matched {n}; "
              f"{len(answer.objects)} objects ({unit}); {answer.timings_ms['total']:.1f} ms")
        if answer.objects:
            print(f"  {'#':>3} {'label':<16}{'centroid':>26}{'extent':>26}{'Gaussians':>10}{'mean score':>11}")
        for o in answer.objects:
            c = " ".join(f"{v:7.3f}" for v in o.centroid)
            e = " ".join(f"{v:7.3f}" for v in o.extent)
            print(f"  {o.index:>3} {o.label[:15]:<16}{c:>26}{e:>26}{o.n_gaussians:>10}{o.mean_score:>11.3f}")
    return 0


def add_export_arguments(parser: argparse.ArgumentParser) -> None:
    add_query_arguments(parser, for_export=True)
    parser.add_argument("--out", type=Path, required=True, help="PLY file to write")
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--object", type=int, default=0, help="which object of the answer (default 0, the best)")
    what.add_argument("--each", action="store_true", help="one PLY per object: OUT_0.ply, OUT_1.ply, ...")
    what.add_argument("--matches", action="store_true", help="every matched Gaussian, objects or not")
    what.add_argument("--recoloured", action="store_true",
                      help="the whole scene with the objects recoloured (the paper's visualisation)")


def main_export(args: argparse.Namespace) -> int:
    """Query, then write the answer's Gaussians as 3DGS PLY."""
    import warnings

    from lang_splat_vdb.export import export_ply, export_recoloured

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene, answer = _answer(args)
    with scene:
        for w in answer.warnings:
            print(f"warning: {w}", file=sys.stderr)
        objs = answer.objects
        frame = args.frame
        if args.matches:
            ids = np.concatenate([v[0] for v in answer.matches.values()])
            if ids.size == 0:
                raise ValueError(f"{args.text!r} matched no Gaussian; try a lower --threshold")
            path = export_ply(scene, ids, args.out, frame)
            print(f"{len(np.unique(ids))} matched Gaussians -> {path}")
            return 0
        if not objs:
            raise ValueError(f"{args.text!r} found no object (Gaussians matched: "
                             f"{ {k: len(v[0]) for k, v in answer.matches.items()} }); try a lower --threshold")
        if args.recoloured:
            path = export_recoloured(scene, objs, args.out, frame)
            print(f"scene with {len(objs)} objects recoloured -> {path}")
        elif args.each:
            for o in objs:
                path = export_ply(scene, o, args.out.with_name(f"{args.out.stem}_{o.index}{args.out.suffix or '.ply'}"), frame)
                print(f"object {o.index} ({o.label}, {o.n_gaussians} Gaussians) -> {path}")
        else:
            if not 0 <= args.object < len(objs):
                raise ValueError(f"--object {args.object}: the answer has {len(objs)} objects (0..{len(objs) - 1})")
            o = objs[args.object]
            path = export_ply(scene, o, args.out, frame)
            print(f"object {o.index} ({o.label}, {o.n_gaussians} Gaussians, centroid "
                  f"{np.round(o.centroid, 3).tolist()}) -> {path}")
    return 0


def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", type=Path, help="a mapped run folder")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=_port, default=8000)
    parser.add_argument("--api-key", default=None,
                        help="require this key in the X-API-Key header (default: $LSVDB_API_KEY, else none)")
    parser.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    parser.add_argument("--no-batch", action="store_true",
                        help="answer each request's store search alone (default: concurrent requests share searches)")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes serving the run on one port, each reading the store (default 1: Python "
                             "keeps one process to about one core; on 16 cores, 8 workers kept 8 clients' p99 "
                             "within 2.1x of one client's p50 at 100k Gaussians)")
    parser.add_argument("--localize-processes", type=int, default=None,
                        help="processes that cluster matches into objects while the service is busy (default: "
                             "$LSVDB_SERVE_LOCALIZE_PROCESSES, else one per core; 0: always in the request threads)")


def _port(text: str) -> int:
    """argparse type: a TCP port (0: any free one)."""
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port: give 0..65535")
    return port


def main_serve(args: argparse.Namespace) -> int:
    """Serve the run over HTTP (POST /query, GET /objects/{id}/{k}.ply, GET /health)."""
    import os

    from lang_splat_vdb.service import serve

    key = args.api_key or os.environ.get("LSVDB_API_KEY") or None
    if args.host not in ("127.0.0.1", "localhost", "::1") and key is None:
        print(f"warning: serving on {args.host} without an API key: anyone who can reach this port can query the "
              f"scene and download its Gaussians (--api-key)", file=sys.stderr)
    serve(args.run, host=args.host, port=args.port, api_key=key, log_level=args.log_level,
          batch_searches=False if args.no_batch else None, workers=args.workers,
          localize_processes=args.localize_processes,
          on_ready=lambda: print(f"serving {args.run} on http://{args.host}:{args.port} (schema: /docs)",
                                 file=sys.stderr))
    return 0


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", type=Path, help="config.yml of a nerfstudio run (ns-train langsplat-vdb or splatfacto)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address the viewer binds (default 127.0.0.1: this machine only; 0.0.0.0 opens it to the network)")
    parser.add_argument("--port", type=_port, default=7007)


def main_view(args: argparse.Namespace) -> int:
    """nerfstudio's viewer of a run, with the language panel, bound to --host.

    ns-viewer binds 0.0.0.0 unless told otherwise; this is the same viewer with the
    project's default: reachable from this machine only.
    """
    from nerfstudio.scripts.viewer.run_viewer import RunViewer, ViewerConfigWithoutNumRays

    if not args.config.is_file():
        print(f"error: no run config at {args.config}: give the config.yml that ns-train wrote "
              f"(outputs/<experiment>/<method>/<timestamp>/config.yml)", file=sys.stderr)
        return 2
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: the viewer on {args.host} has no authentication: anyone who can reach port "
              f"{args.port} can see the scene and query it", file=sys.stderr)
    RunViewer(load_config=args.config,
              viewer=ViewerConfigWithoutNumRays(websocket_host=args.host, websocket_port=args.port)).main()
    return 0


def build_parser() -> argparse.ArgumentParser:
    from lang_splat_vdb import synthetic
    from lang_splat_vdb.evaluate import add_eval_arguments

    parser = argparse.ArgumentParser(prog="lsvdb", description="Open-vocabulary queries on Gaussian splats.")
    sub = parser.add_subparsers(dest="command", required=True)
    add_demo_arguments(sub.add_parser("demo", help="map a synthetic scene end to end and print a summary"))
    synthetic.add_synth_arguments(sub.add_parser("synth", help="write a synthetic scene with ground truth"))
    add_embed_arguments(sub.add_parser("embed", help="map a scene (3DGS PLY + dataset, or a nerfstudio run) into a run folder"))
    add_query_arguments(sub.add_parser("query", help="objects that answer a text query"))
    add_export_arguments(sub.add_parser("export", help="write a query's objects as 3DGS PLY"))
    add_serve_arguments(sub.add_parser("serve", help="serve a run over HTTP (FastAPI)"))
    add_view_arguments(sub.add_parser("view", help="nerfstudio's web viewer of a run with the language panel (127.0.0.1)"))
    add_eval_arguments(sub.add_parser("eval", help="benchmark on synthetic scenes with ground truth: results.json + figures"))
    return parser


HANDLERS = {
    "demo": main_demo,
    "synth": "lang_splat_vdb.synthetic:main_synth",
    "embed": main_embed,
    "query": main_query,
    "export": main_export,
    "serve": main_serve,
    "view": main_view,
    "eval": "lang_splat_vdb.evaluate:main_eval",
}
"""command -> its function, or "module:function" for the stages that bring their own"""


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = HANDLERS[args.command]
    if isinstance(handler, str):
        import importlib

        module, _, name = handler.partition(":")
        handler = getattr(importlib.import_module(module), name)
    try:
        return handler(args)
    except ValueError as e:  # our errors say what was wrong and what to do: no traceback
        print(f"lsvdb {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a path that cannot be written or read: the system's reason names it
        print(f"lsvdb {args.command}: error: {e} (check the path and its permissions)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
