"""Latency of the viewer's language panel: from submitting a query to the updated frame.

Issue 7's target: at most 200 ms on a GPU for 1M Gaussians. What happens in between, each
part timed on its own:

1. text -> embedding (CLIP ViT-B-16's text tower; random weights, the architecture is what costs);
2. the store's threshold search (Qdrant Edge + its IVF index, lang_splat_vdb.store), at 1M
   synthetic lifted embeddings (bench/bench_store.py's mixtures, 512-d);
3. the objects (lang_splat_vdb.localize) and the recolour state (the Highlight mask the
   render reads), through the real panel (LanguagePanel.search, boxes and list in a real
   viser server with no browser attached);
4. one render with the highlight (splatfacto's get_outputs with the recolouring), with and
   without it, at the viewer's sizes; and the JPEG encoding viser sends the frame with.

"query -> frame" is then (1) + the panel's time to the highlight (2, 3) + (4): the viewer
renders as soon as the panel asks (the frame in flight is interrupted), so one render and
its encoding follow the highlight. Steps 1-3 do not depend on the render device except the
text tower; step 4 at 1M needs gsplat's CUDA rasteriser (on CPU, step 4 renders a small
synthetic scene with the torch rasteriser instead; see --render-scenes).

    python bench/bench_viewer_latency.py --n 1000000 --out bench/results/viewer_latency_cpu.json
    python bench/bench_viewer_latency.py --n 1000000 --device cuda --out bench/results/viewer_latency_gpu.json

The 1M store is built once (about 2-3 minutes on 2 cores) into --store-dir and reused. On a
GPU machine gsplat compiles its CUDA code on first use (minutes; bench/gpu_run.sh shows how
to reuse a build). Timings are medians; the machine's load is recorded (a shared 2-core
machine is noisy).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import socket
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results"


def _bench_store():
    spec = importlib.util.spec_from_file_location("bench_store", ROOT / "bench" / "bench_store.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def median_ms(fn, repeats: int, sync=None) -> tuple[float, list[float]]:
    out = []
    for _ in range(repeats):
        if sync:
            sync()
        t0 = time.perf_counter()
        fn()
        if sync:
            sync()
        out.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(out), out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- scene and store


def object_layout(X: np.ndarray, dim: int, seed: int, n_objects: int = 150, chunk: int = 65536) -> np.ndarray:
    """xyz [N, 3] float32: each Gaussian near the centre of the object its embedding is
    closest to (bench_store's mixtures draw `common` then the object directions first from
    the seed, so they can be drawn again), objects spread over a 4 m x 4 m x 1 m room."""
    rng = np.random.default_rng(seed)
    rng.standard_normal(dim)  # `common`
    obj = rng.standard_normal((n_objects, dim)).astype(np.float32)
    owner = np.empty(len(X), np.int64)
    for s in range(0, len(X), chunk):
        owner[s : s + chunk] = np.argmax(np.asarray(X[s : s + chunk]) @ obj.T, axis=1)
    place = np.random.default_rng(seed + 7)
    centres = place.uniform([-2, -2, 0], [2, 2, 1], (n_objects, 3))
    sizes = place.uniform(0.05, 0.3, (n_objects, 3))
    return (centres[owner] + sizes[owner] * place.standard_normal((len(X), 3))).astype(np.float32)


def open_or_build_store(data: dict, xyz: np.ndarray, store_dir: Path, n: int, seed: int):
    from lang_splat_vdb.store import Provenance, StoreConfig, open_store

    X = data["X"]
    prov = Provenance(f"bench-mixture-n{n}-s{seed}", "bench:mixture", int(X.shape[1]))
    store = open_store(StoreConfig(path=store_dir, progress=True), prov)
    pop = store.manifest.get("population") or {}
    built_s = None
    if not pop.get("complete"):
        t0 = time.perf_counter()
        store.populate(np.asarray(X), xyz=xyz, rgb=data["rgb"], weight_sum=data["weight_sum"],
                       n_obs=np.maximum(data["n_obs"], 1), level=0, overwrite=True)
        built_s = time.perf_counter() - t0
    return store, built_s


def big_model(xyz: np.ndarray, rgb: np.ndarray, device: torch.device):
    """A langsplat-vdb model holding N Gaussians at xyz (its training frame = the capture frame)."""
    from nerfstudio.data.scene_box import SceneBox

    from lang_splat_vdb import nerfstudio_method as ns_method
    from lang_splat_vdb.gaussians import rgb_to_sh_dc

    n = len(xyz)
    seed = (torch.rand(16, 3, generator=torch.Generator().manual_seed(1)), torch.zeros(16, 3, dtype=torch.uint8))
    model = ns_method.LangSplatVDBModelConfig().setup(
        scene_box=SceneBox(aabb=torch.tensor([[-3.0, -3.0, -1.0], [3.0, 3.0, 3.0]])),
        num_train_data=1, seed_points=seed, device="cpu",
    )  # fmt: skip
    g = torch.Generator().manual_seed(0)
    params = {
        "means": torch.from_numpy(xyz),
        "scales": torch.full((n, 3), float(np.log(0.012))),
        "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        "opacities": torch.full((n, 1), float(np.log(0.8 / 0.2))),
        "features_dc": rgb_to_sh_dc(torch.from_numpy(np.asarray(rgb, np.float32))),
        "features_rest": torch.zeros(n, 15, 3),
    }
    for k, v in params.items():
        model.gauss_params[k] = torch.nn.Parameter(v.contiguous())
    model.to(device)
    model.eval()
    return model


def look_at_camera(eye, target, width: int, height: int, fov_y_deg: float = 60.0, device="cpu"):
    """A nerfstudio camera (OpenGL camera -> world) at `eye` looking at `target`, z up."""
    from nerfstudio.cameras.cameras import Cameras, CameraType

    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    c2w = torch.tensor(np.stack([right, up, back, eye], 1), dtype=torch.float32)[None]
    f = (height / 2) / np.tan(np.radians(fov_y_deg) / 2)
    return Cameras(camera_to_worlds=c2w, fx=f, fy=f, cx=width / 2, cy=height / 2, width=width, height=height,
                   camera_type=CameraType.PERSPECTIVE).to(device)


# ----------------------------------------------------------------------------- the parts


def bench_queries(args, device) -> dict:
    from lang_splat_vdb.query import LookupTextEncoder
    from lang_splat_vdb.viewer_panel import LanguagePanel

    bs = _bench_store()
    t0 = time.perf_counter()
    data = bs.cached_data(args.n, args.seed, Path(args.cache))
    X = data["X"]
    data_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    xyz = object_layout(X, X.shape[1], args.seed)
    layout_s = time.perf_counter() - t0
    store_dir = Path(args.store_dir) / f"mixture_n{args.n}_s{args.seed}"
    store, built_s = open_or_build_store(data, xyz, store_dir, args.n, args.seed)
    Q = np.asarray(data["Q"][: args.queries], np.float32)
    # Thresholds that let a given share of the Gaussians match (exact, from the embeddings).
    scores = np.concatenate([np.asarray(X[s : s + 65536]) @ Q.T for s in range(0, args.n, 65536)])
    fracs = [float(f) for f in args.fracs.split(",")]
    thresholds = {f: np.quantile(scores, 1 - f, axis=0) for f in fracs}
    del scores

    import viser

    model = big_model(xyz, data["rgb"], device)
    model.store = store  # as ns-train's embedding leaves it
    run_dir = Path(tempfile.mkdtemp(prefix="lsvdb-viewer-bench-"))
    (run_dir / "dataparser_transforms.json").write_text(json.dumps({"transform": np.eye(3, 4).tolist(), "scale": 1.0}))
    panel = LanguagePanel(model)
    phrases = [f"query {i}" for i in range(len(Q))]
    panel.text_encoder = LookupTextEncoder(phrases, Q, model_name="bench-queries")
    panel.run_dir = run_dir
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    panel.install(server)
    t0 = time.perf_counter()
    panel.search(phrases[0], threshold=float(thresholds[fracs[0]][0]))  # opens the scene, warms SciPy
    open_s = time.perf_counter() - t0

    out = {"data_s": data_s, "layout_s": layout_s, "store_population_s": built_s, "first_query_s": open_s,
           "store_count": int(store.count()), "per_fraction": {}}
    keys = ("text_embedding", "search", "localize", "highlight", "draw_and_list", "until_highlight", "total")
    for f in fracs:
        rows = {k: [] for k in keys}
        matched, objects = [], []
        for _ in range(args.repeats):
            for i, phrase in enumerate(phrases):
                panel.search(phrase, threshold=float(thresholds[f][i]))
                for k in keys:
                    rows[k].append(panel.timings_ms[k])
                matched.append(int(sum(len(ids) for ids, _ in panel.answer.matches.values())))
                objects.append(len(panel.answer.objects))
        out["per_fraction"][str(f)] = {
            "matched_median": int(statistics.median(matched)),
            "objects_median": int(statistics.median(objects)),
            **{f"{k}_ms_p50": statistics.median(v) for k, v in rows.items()},
            **{f"{k}_ms_max": max(v) for k, v in rows.items()},
        }
        print(f"  {f:.0%} matched (~{out['per_fraction'][str(f)]['matched_median']:,}): "
              + ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in rows.items()) + " ms", flush=True)
    out["model_on"] = str(model.means.device)
    panel.clear()
    panel.release_store()
    server.stop()
    if args.render_big:
        out["render_big"] = bench_render_model(model, device, args.render_sizes, args.render_repeats,
                                               centre=xyz.mean(0), ids=np.flatnonzero(np.arange(args.n) % 97 == 0))
    model.store = None
    store.close()
    return out


def bench_text_tower(device, repeats: int) -> dict:
    from lang_splat_vdb.encode import OpenCLIPEncoderConfig

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        enc = OpenCLIPEncoderConfig(model_name="ViT-B-16", pretrained=None, device=str(device)).setup()
        build_s = time.perf_counter() - t0
    sync = torch.cuda.synchronize if device.type == "cuda" else None
    enc.encode_text(["warm up"])
    words = [f"a photo of a thing number {i}" for i in range(repeats)]
    it = iter(words)
    p50, all_ms = median_ms(lambda: enc.encode_text([next(it)]), repeats, sync)
    return {"model": "ViT-B-16 (random weights)", "build_s": build_s, "encode_one_ms_p50": p50, "encode_one_ms": all_ms}


def bench_render_model(model, device, sizes, repeats: int, centre, ids) -> dict:
    """get_outputs at each (width, height), without and with a highlight, and the JPEG
    encoding viser sends the frame with."""
    from viser._scene_api import _encode_image_binary

    from lang_splat_vdb.viewer_panel import Highlight

    sync = torch.cuda.synchronize if device.type == "cuda" else None
    out = {}
    for w, h in sizes:
        cam = look_at_camera(np.asarray(centre) + [3.0, -3.0, 2.0], centre, w, h, device=device)
        with torch.no_grad():
            model.highlight = None
            model.get_outputs(cam)  # warm-up (kernels, caches)
            plain_ms, _ = median_ms(lambda: model.get_outputs(cam), repeats, sync)
            model.highlight = Highlight.of_ids(ids, model.num_points, (255, 0, 255), model.means.device)
            model.get_outputs(cam)
            lit_ms, _ = median_ms(lambda: model.get_outputs(cam), repeats, sync)
            rgb = model.get_outputs(cam)["rgb"]
            model.highlight = None
        frame = (rgb.clamp(0, 1) * 255).to(torch.uint8).cpu().numpy()
        _encode_image_binary(frame, "jpeg", jpeg_quality=75)  # the encoder's first call loads it
        jpeg_ms, _ = median_ms(lambda: _encode_image_binary(frame, "jpeg", jpeg_quality=75), repeats)
        out[f"{w}x{h}"] = {"render_ms_p50": plain_ms, "render_highlighted_ms_p50": lit_ms, "jpeg_ms_p50": jpeg_ms,
                           "highlighted_gaussians": int(len(ids))}
        print(f"  render {w}x{h}: {plain_ms:.1f} ms, highlighted {lit_ms:.1f} ms, jpeg {jpeg_ms:.1f} ms", flush=True)
    return out


def scene_model(truth, device):
    """A langsplat-vdb model holding a synthetic scene's own Gaussians (training frame = capture)."""
    from nerfstudio.data.scene_box import SceneBox

    from lang_splat_vdb import nerfstudio_method as ns_method

    g = truth.gaussians
    torch.manual_seed(0)
    model = ns_method.LangSplatVDBModelConfig().setup(
        scene_box=SceneBox(aabb=torch.tensor([[-3.0, -3.0, -1.0], [3.0, 3.0, 3.0]])), num_train_data=truth.cameras.n,
        seed_points=(g.means.clone(), (g.rgb * 255).round().to(torch.uint8)), device="cpu",
    )  # fmt: skip
    with torch.no_grad():
        model.scales.copy_(torch.log(g.scales))
        model.quats.copy_(g.quats)
        model.opacities.copy_(torch.logit(g.opacities.clamp(1e-4, 1 - 1e-4))[:, None])
    model.to(device)
    model.eval()
    return model


def scene_camera(truth, index: int, width: int, height: int, device):
    from nerfstudio.cameras.cameras import Cameras, CameraType

    from lang_splat_vdb.cameras import c2w_opengl_from_viewmats

    cams = truth.cameras
    c2w = c2w_opengl_from_viewmats(cams.viewmats[index : index + 1])[:, :3, :4].float()
    K = cams.Ks[index].double()
    sx, sy = width / cams.width, height / cams.height
    return Cameras(camera_to_worlds=c2w, fx=float(K[0, 0] * sx), fy=float(K[1, 1] * sy), cx=float(K[0, 2] * sx),
                   cy=float(K[1, 2] * sy), width=width, height=height, camera_type=CameraType.PERSPECTIVE).to(device)


def bench_small_scenes(args, device) -> dict:
    """Renders of small synthetic scenes (their own Gaussians, one of their views), at the
    scene's size and the viewer's sizes up to 512 wide, with and without the highlight of
    the largest object."""
    from lang_splat_vdb.synthetic import make_scene

    out = {}
    for preset in args.render_scenes:
        truth = make_scene(preset)
        model = scene_model(truth, device)
        obj = truth.objects[int(np.argmax([len(o.member_ids) for o in truth.objects]))]
        sizes = [(truth.cameras.width, truth.cameras.height)] + [s for s in args.render_sizes if s[0] <= 512]
        res = {}
        for w, h in dict.fromkeys(sizes):
            r = bench_render_model_once(model, scene_camera(truth, 0, w, h, device), device, args.render_repeats,
                                        obj.member_ids.numpy())
            res[f"{w}x{h}"] = r
            print(f"  {preset} ({truth.gaussians.n:,} Gaussians) {w}x{h}: {r['render_ms_p50']:.0f} ms, "
                  f"highlighted {r['render_highlighted_ms_p50']:.0f} ms", flush=True)
        out[preset] = {"n_gaussians": truth.gaussians.n, "highlighted": int(len(obj.member_ids)), "sizes": res}
    return out


def bench_render_model_once(model, cam, device, repeats, ids) -> dict:
    from lang_splat_vdb.viewer_panel import Highlight

    sync = torch.cuda.synchronize if device.type == "cuda" else None
    with torch.no_grad():
        model.highlight = None
        model.get_outputs(cam)
        plain, _ = median_ms(lambda: model.get_outputs(cam), repeats, sync)
        model.highlight = Highlight.of_ids(ids, model.num_points, (255, 0, 255), model.means.device)
        model.get_outputs(cam)
        lit, _ = median_ms(lambda: model.get_outputs(cam), repeats, sync)
        model.highlight = None
    return {"render_ms_p50": plain, "render_highlighted_ms_p50": lit}


# ----------------------------------------------------------------------------- main


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="Gaussians in the synthetic store")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda (the model, the render and the text tower)")
    ap.add_argument("--queries", type=int, default=10, help="distinct queries (bench_store's text-like vectors)")
    ap.add_argument("--repeats", type=int, default=2, help="rounds over the queries")
    ap.add_argument("--fracs", default="0.01,0.05", help="shares of the Gaussians a query matches")
    ap.add_argument("--render-big", action=argparse.BooleanOptionalAction, default=None,
                    help="render the N-Gaussian model (default: on CUDA only)")
    ap.add_argument("--render-scenes", nargs="*", default=None,
                    help="small synthetic scenes to render (default on CPU: ci small; on CUDA: none)")
    ap.add_argument("--render-sizes", default="512x288,1920x1080", help="WxH list (512: the viewer's default max res)")
    ap.add_argument("--render-repeats", type=int, default=5)
    ap.add_argument("--text-repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--cache", default=os.environ.get("LSVDB_BENCH_CACHE", "/tmp/lsvdb_bench_cache"),
                    help="bench_store.py's embedding cache")
    ap.add_argument("--store-dir", default=os.environ.get("LSVDB_VIEWER_BENCH_STORE", "/tmp/lsvdb_viewer_bench_store"))
    ap.add_argument("--skip-queries", action="store_true")
    ap.add_argument("--out", default=None, help="JSON file (default bench/results/viewer_latency_<device>.json)")
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if (args.device == "auto" and torch.cuda.is_available()) else
                          ("cpu" if args.device == "auto" else args.device))
    if args.render_big is None:
        args.render_big = device.type == "cuda"
    if args.render_scenes is None:
        args.render_scenes = ["ci", "small"] if device.type == "cpu" else []
    args.render_sizes = [tuple(int(v) for v in s.split("x")) for s in args.render_sizes.split(",") if s]
    result = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "device": torch.cuda.get_device_name(0) if device.type == "cuda" else f"cpu ({os.cpu_count()} cores)",
        "torch_threads": args.threads,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "n": args.n,
        "load_avg_start": list(os.getloadavg()),
    }
    print(f"device {result['device']}, N = {args.n:,}", flush=True)
    print("text tower:", flush=True)
    result["text_tower"] = bench_text_tower(device, args.text_repeats)
    print(f"  ViT-B-16 text, one phrase: {result['text_tower']['encode_one_ms_p50']:.1f} ms", flush=True)
    if not args.skip_queries:
        print("queries through the panel:", flush=True)
        result["queries"] = bench_queries(args, device)
    if args.render_scenes:
        print("small scenes:", flush=True)
        result["render_small"] = bench_small_scenes(args, device)
    result["load_avg_end"] = list(os.getloadavg())

    # query -> frame: text tower + panel to the highlight + one highlighted render + JPEG.
    est = {}
    q = result.get("queries", {}).get("per_fraction", {})
    renders = result.get("queries", {}).get("render_big", {})
    for f, row in q.items():
        base = result["text_tower"]["encode_one_ms_p50"] + row["until_highlight_ms_p50"] - row["text_embedding_ms_p50"]
        est[f] = {"until_highlight_ms": base}
        for size, r in renders.items():
            est[f][f"query_to_frame_ms_{size}"] = base + r["render_highlighted_ms_p50"] + r["jpeg_ms_p50"]
    result["estimate"] = est
    out = Path(args.out) if args.out else RESULTS / f"viewer_latency_{device.type}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"-> {out}")
    return result


if __name__ == "__main__":
    main()
