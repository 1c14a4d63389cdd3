"""`ns-train langsplat-vdb`: registered, splatfacto's defaults, trains offline on a CPU, and
exposes the contributor hook.

On CPU plain splatfacto cannot run (gsplat's CUDA rasteriser), so "RGB equals splatfacto's" is
checked three ways here: the registered TrainerConfig equals splatfacto's field by field
(except the documented differences); the same seed builds the same initial Gaussians; and
get_outputs renders bit-identically to splatfacto's own get_outputs run with its CPU
failure points patched by the test (torch rasteriser, no .cuda()). tests/gpu/ compares the
two on CUDA with gsplat's rasteriser.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import json
import urllib.error
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

import gsplat_patch
from lang_splat_vdb.cameras import c2w_opengl_from_viewmats
from lang_splat_vdb.synthetic import make_scene, write_scene

torch.set_num_threads(1)  # 2 shared cores: one thread each for us and the others

ns_method = pytest.importorskip("lang_splat_vdb.nerfstudio_method")
from nerfstudio.cameras.cameras import Cameras as NSCameras  # noqa: E402
from nerfstudio.cameras.cameras import CameraType  # noqa: E402
from nerfstudio.data.scene_box import SceneBox  # noqa: E402
from nerfstudio.models import splatfacto  # noqa: E402


# ----------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def scene():
    return make_scene("ci")


def ns_cameras(cams):
    """nerfstudio Cameras of our Cameras (camera -> world, OpenGL axes)."""
    c2w = c2w_opengl_from_viewmats(cams.viewmats)[:, :3, :4].float()
    K = cams.Ks
    return NSCameras(
        camera_to_worlds=c2w,
        fx=K[:, 0, 0:1], fy=K[:, 1, 1:2], cx=K[:, 0, 2:3], cy=K[:, 1, 2:3],
        width=torch.full((cams.n, 1), cams.width), height=torch.full((cams.n, 1), cams.height),
        camera_type=CameraType.PERSPECTIVE,
    )  # fmt: skip


def seed_points(scene, n=1000):
    idx = torch.from_numpy(np.random.default_rng(0).choice(scene.gaussians.n, n, replace=False))
    rgb = (scene.gaussians.rgb[idx] * 255).round().to(torch.uint8)
    return scene.gaussians.means[idx].clone(), rgb


def build(config, scene, seed=0, num_train_data=None):
    torch.manual_seed(seed)
    return config.setup(
        scene_box=SceneBox(aabb=torch.tensor([[-3.0, -3.0, -1.0], [3.0, 3.0, 3.0]])),
        num_train_data=scene.cameras.n if num_train_data is None else num_train_data,
        seed_points=seed_points(scene),
        device="cpu",
    )


class _NoCuda(TorchFunctionMode):
    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func is torch.Tensor.cuda:
            return args[0]
        return func(*args, **(kwargs or {}))


@contextlib.contextmanager
def plain_splatfacto_on_cpu():
    """The reference: nerfstudio's own splatfacto code, its CPU failure points patched here."""
    with mock.patch("torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity", lambda **kw: torch.nn.Identity()), \
            mock.patch.object(splatfacto, "rasterization", gsplat_patch.rasterization), \
            mock.patch.object(splatfacto, "get_viewmat", inspect.unwrap(splatfacto.get_viewmat)), _NoCuda():  # fmt: skip
        yield


@contextlib.contextmanager
def without_open3d():
    """`import open3d` raises ImportError inside (only that entry of sys.modules is touched)."""
    import sys

    had = "open3d" in sys.modules
    saved = sys.modules.get("open3d")
    sys.modules["open3d"] = None
    try:
        yield
    finally:
        if had:
            sys.modules["open3d"] = saved
        else:
            sys.modules.pop("open3d", None)


def config_differences(a, b, path=""):
    """Paths where two nested config objects differ (dataclass fields, dicts, leaves)."""
    if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
        out = [] if type(a) is type(b) else [f"{path}: {type(a).__name__} vs {type(b).__name__}"]
        names = {f.name for f in dataclasses.fields(a)} | {f.name for f in dataclasses.fields(b)}
        for name in sorted(names):
            if not (hasattr(a, name) and hasattr(b, name)):
                out.append(f"{path}.{name}: only in {'first' if hasattr(a, name) else 'second'}")
                continue
            out += config_differences(getattr(a, name), getattr(b, name), f"{path}.{name}")
        return out
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                out.append(f"{path}[{k!r}]: only in one")
            else:
                out += config_differences(a[k], b[k], f"{path}[{k!r}]")
        return out
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]


# ----------------------------------------------------------------------------- registration, defaults


def test_registered_with_splatfacto_defaults():
    from importlib.metadata import entry_points

    from nerfstudio.configs.method_configs import all_methods

    names = [e.name for e in entry_points(group="nerfstudio.method_configs")]
    assert "langsplat-vdb" in names
    ours, theirs = all_methods["langsplat-vdb"], all_methods["splatfacto"]
    diffs = config_differences(ours, theirs)
    ours_only = {f.name for f in dataclasses.fields(ours.pipeline.model)} - {
        f.name for f in dataclasses.fields(theirs.pipeline.model)
    }
    expected = {
        ".method_name: 'langsplat-vdb' vs 'splatfacto'",
        ".pipeline.model: LangSplatVDBModelConfig vs SplatfactoModelConfig",
        ".pipeline.datamanager: LangSplatVDBDatamanagerConfig vs FullImageDatamanagerConfig",
        # the viewer binds to loopback unless the user asks for more (issue 7)
        ".viewer.websocket_host: '127.0.0.1' vs '0.0.0.0'",
    }
    expected |= {f".pipeline.model.{name}: only in first" for name in ours_only}
    unexplained = []
    for d in diffs:
        if d in expected:
            continue
        if d.startswith((".pipeline.model._target", ".pipeline.datamanager._target", ".pipeline.datamanager.dataparser._target")):
            continue
        if d.startswith(".machine.device_type") and not torch.cuda.is_available():
            continue
        unexplained.append(d)
    assert unexplained == [], unexplained
    assert {"contributors_k", "query_threshold", "embed_at_end", "embed_every", "store", "semantics"} <= ours_only


# ----------------------------------------------------------------------------- model on CPU


def test_builds_offline_and_renders_like_splatfacto_on_cpu(scene):
    cams = ns_cameras(scene.cameras)
    ours = build(ns_method.LangSplatVDBModelConfig(), scene)
    with plain_splatfacto_on_cpu():
        ref = build(splatfacto.SplatfactoModelConfig(), scene)
    # Same seed, same initial Gaussians; no AlexNet weights in our state dict.
    for name in ref.gauss_params:
        assert torch.equal(ours.gauss_params[name], ref.gauss_params[name]), name
    assert not [k for k in ours.state_dict() if "lpips" in k]

    ours.eval(), ref.eval()
    with torch.no_grad():
        a = ours.get_outputs(cams[2:3])
        with plain_splatfacto_on_cpu():
            b = ref.get_outputs(cams[2:3])
    assert a["rgb"].shape == (48, 64, 3) and float(a["accumulation"].mean()) > 0.2
    for key in ("rgb", "depth", "accumulation"):
        assert torch.equal(a[key], b[key]), key

    # Training mode: downscaled, random background, densification hook; same code path.
    ours.train(), ref.train()
    ours.optimizers = ref.optimizers = {}
    torch.manual_seed(5)
    a = ours.get_outputs(cams[3:4])
    torch.manual_seed(5)
    with plain_splatfacto_on_cpu():
        b = ref.get_outputs(cams[3:4])
    assert a["rgb"].shape == (12, 16, 3)
    assert torch.equal(a["rgb"], b["rgb"])
    # The camera the caller passed is left as it was (get_outputs rescales a copy).
    assert int(cams[3:4].width.item()) == 64


def test_densifies_on_cpu_with_absgrad(scene):
    """splatfacto's DefaultStrategy reads means2d.absgrad, which only gsplat's CUDA backward
    fills; gsplat_patch's torch backward fills it too, so densification runs on a CPU."""
    cfg = ns_method.LangSplatVDBModelConfig(warmup_length=0, refine_every=2, densify_grad_thresh=1e-12, cull_alpha_thresh=0.005)
    # One training view: refinement pauses for num_train_data + refine_every steps after the
    # opacity reset at step 0, so the first refinement is at step 4.
    model = build(cfg, scene, num_train_data=1)
    assert model.strategy.absgrad
    cams = ns_cameras(scene.cameras)
    n0 = model.num_points
    model.train()
    for step in range(5):
        opts = {k: torch.optim.Adam([p], lr=1e-4) for k, p in model.gauss_params.items()}
        model.step_cb(mock.Mock(optimizers=opts), step)
        out = model.get_outputs(cams[step : step + 1])
        out["rgb"].mean().backward()
        assert model.info["means2d"].absgrad is not None
        model.step_post_backward(step)
        for o in opts.values():
            o.step()
            o.zero_grad()
    assert model.num_points > n0


def test_contributors_hook_reproduces_the_render(scene):
    model = build(ns_method.LangSplatVDBModelConfig(), scene)
    model.eval()
    cam = ns_cameras(scene.cameras)[1:2]
    with torch.no_grad():
        out = model.get_outputs(cam)
    contrib = model.get_contributors(cam, K=64)
    assert contrib.ids.shape == (1, 48, 64, 64) and contrib.weights.shape == (1, 48, 64, 64)
    assert int(contrib.ids.max()) < model.num_points
    # Pixels whose contributors all fit in K: the weights give the rendered alpha and colour.
    complete = contrib.ids[0, ..., -1] < 0
    assert float(complete.float().mean()) > 0.9
    alpha = contrib.weights[0].sum(-1)
    torch.testing.assert_close(alpha[complete], out["accumulation"][..., 0][complete], atol=1e-5, rtol=0)
    g = model.get_gaussians()
    colour = torch.clamp_min(g.rgb.new_tensor(0.5) + 0.28209479177387814 * g.sh[:, 0], 0.0)  # degree 0 at step 0
    ids = contrib.ids[0].clamp(min=0)
    rgb = ((contrib.weights[0][..., None] * colour[ids]).sum(-2) + (1 - alpha[..., None]) * out["background"]).clamp(0, 1)
    torch.testing.assert_close(rgb[complete], out["rgb"][complete], atol=1e-4, rtol=0)
    # The same from the meta of the forward pass just made.
    last = model.last_contributors(K=64)
    assert torch.equal(last.ids, contrib.ids) and torch.equal(last.weights, contrib.weights)


def test_lpips_is_lazy_and_optional(scene, capsys):
    model = build(ns_method.LangSplatVDBModelConfig(), scene)
    assert isinstance(model.lpips, ns_method.LazyLPIPS) and model.lpips._metric is None
    model.eval()
    cam = ns_cameras(scene.cameras)[0:1]
    with torch.no_grad():
        out = model.get_outputs(cam)
    batch = {"image": (out["rgb"] * 255).to(torch.uint8)}
    offline = urllib.error.URLError("no network")
    with mock.patch.object(ns_method.LazyLPIPS, "_build", side_effect=offline):
        metrics, images = model.get_image_metrics_and_images(out, batch)
        metrics2, _ = model.get_image_metrics_and_images(out, batch)
    assert "lpips" not in metrics and metrics["psnr"] > 40 and "img" in images
    said = capsys.readouterr().out
    assert said.count("LPIPS is left out") == 1 and "alexnet-owt-7be5be79.pth" in said.replace("\n", "")
    off = build(ns_method.LangSplatVDBModelConfig(eval_lpips=False), scene)
    off.eval()
    with mock.patch.object(ns_method.LazyLPIPS, "_build", side_effect=AssertionError("must not build")):
        metrics, _ = off.get_image_metrics_and_images(out, batch)
    assert "lpips" not in metrics


def test_sparse_pc_without_open3d(scene, tmp_path):
    """nerfstudio-data reads sparse_pc.ply with open3d; without it, plyfile gives the same points."""
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    from lang_splat_vdb.gaussians import read_ply_vertices
    from lang_splat_vdb.reconstruct import DataparserTransform

    data = write_scene(scene, tmp_path / "scene", render=False)
    v = read_ply_vertices(data / "sparse_pc.ply")
    xyz = torch.from_numpy(np.stack([v["x"], v["y"], v["z"]], -1))
    rgb = torch.from_numpy(np.stack([v["red"], v["green"], v["blue"]], -1))
    # ns-process-data writes its point clouds as ASCII PLY.
    ascii_ply = data / "ascii.ply"
    lines = ["ply", "format ascii 1.0", f"element vertex {len(xyz)}"] + [f"property float {a}" for a in "xyz"]
    lines += [f"property uint8 {c}" for c in ("red", "green", "blue")] + ["end_header"]
    lines += [" ".join([f"{p:.9g}" for p in xyz[i].tolist()] + [str(c) for c in rgb[i].tolist()]) for i in range(len(xyz))]
    ascii_ply.write_text("\n".join(lines) + "\n")
    meta = json.loads((data / "transforms.json").read_text())
    meta["ply_file_path"] = ascii_ply.name
    (data / "transforms_ascii.json").write_text(json.dumps(meta))
    with without_open3d():
        for transforms in ("transforms.json", "transforms_ascii.json"):
            cfg = NerfstudioDataParserConfig(data=data / transforms, load_3D_points=True, downscale_factor=1,
                                             _target=ns_method.NerfstudioWithPlyfile)
            out = cfg.setup().get_dataparser_outputs("train")
            t = DataparserTransform(out.dataparser_transform, out.dataparser_scale)
            torch.testing.assert_close(out.metadata["points3D_xyz"], t.to_training(xyz), atol=1e-5, rtol=0)
            assert torch.equal(out.metadata["points3D_rgb"], rgb)


def test_embedding_settings_fail_before_training():
    from lang_splat_vdb.masks import FelzenszwalbMasksConfig
    from lang_splat_vdb.semantics2d import Semantics2DConfig

    cfg = ns_method.LangSplatVDBModelConfig()  # SAM without a checkpoint
    with pytest.raises(ValueError, match="semantics.masks.checkpoint PATH"):
        cfg.check_embedding_settings()
    ns_method.LangSplatVDBModelConfig(embed_at_end=False).check_embedding_settings()
    weightless = Semantics2DConfig(masks=FelzenszwalbMasksConfig())
    ns_method.LangSplatVDBModelConfig(semantics=weightless).check_embedding_settings()
    with pytest.raises(ValueError, match="embed-every"):
        ns_method.LangSplatVDBModelConfig(semantics=weightless, embed_every=-1).check_embedding_settings()


# ----------------------------------------------------------------------------- ns-train, end to end


def oracle_semantics(data):
    """A SemanticsFactory from the synthetic scene's instance masks: the embedding of object
    k is the one-hot vector e_k, so a query for e_k must find object k."""
    gt = json.loads((data / "ground_truth.json").read_text())
    n_obj = len(gt["objects"])
    masks = {Path(im["file_path"]).name: data / im["instance_mask_path"] for im in gt["images"]}

    def factory(config, cameras, run_dir):
        from lang_splat_vdb.synthetic import read_instance_mask

        def view(c):
            label = read_instance_mask(masks[Path(cameras.image_names[c]).name]).long() - 1  # 0 = none -> -1
            return label, torch.eye(n_obj)

        return ns_method.SceneSemantics(view, n_obj, "oracle:instance-masks")

    return factory


def ns_train(data, outputs, steps, extra=()):
    """`ns-train langsplat-vdb` through nerfstudio's own CLI parsing and Trainer, embedding at
    the end with the ground-truth masks as its 2D semantics; returns the run folder."""
    import gc

    import tyro
    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion
    from nerfstudio.scripts.train import main

    args = [
        "langsplat-vdb", "--data", str(data), "--output-dir", str(outputs),
        "--experiment-name", "ci", "--timestamp", "run", "--max-num-iterations", str(steps),
        "--vis", "tensorboard", "--steps-per-eval-image", "10",
        "--pipeline.datamanager.cache-images", "cpu", *extra,
        "nerfstudio-data", "--eval-mode", "interval", "--eval-interval", "4",
        "pipeline.model.semantics.masks:felzenszwalb",
    ]  # fmt: skip
    config = tyro.cli(AnnotatedBaseConfigUnion, args=args)
    assert config.machine.device_type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert config.pipeline.model.embed_at_end
    with without_open3d(), mock.patch.object(ns_method, "cached_semantics2d", oracle_semantics(data)):
        main(config)
    gc.collect()  # the trainer's model holds the store open (one owner per store)
    return outputs / "ci" / "langsplat-vdb" / "run"


@pytest.fixture(scope="module")
def trained_run(scene, tmp_path_factory):
    """A tiny `ns-train langsplat-vdb` run (30 steps, 1000 seed points)."""
    root = tmp_path_factory.mktemp("ns_train")
    data = write_scene(scene, root / "scene")
    return data, ns_train(data, root / "outputs", 30)


@pytest.mark.slow
def test_ns_train_tiny_run_and_load_it_back(trained_run):
    from lang_splat_vdb.cameras import Cameras
    from lang_splat_vdb.gaussians import read_ply_vertices
    from lang_splat_vdb.reconstruct import load_run

    data, run = trained_run
    assert (run / "nerfstudio_models" / "step-000000029.ckpt").is_file()
    saved = (run / "config.yml").read_text()
    assert "contributors_k: 8" in saved and "LangSplatVDBModel" in saved

    rec = load_run(run)
    assert rec.step == 29 and rec.method_name == "langsplat-vdb"
    state = torch.load(rec.checkpoint_path, map_location="cpu", weights_only=False)["pipeline"]
    assert rec.gaussians.n == state["_model.gauss_params.means"].shape[0] == 1000  # no densification before step 500
    # Capture frame: splatfacto seeded its Gaussians at sparse_pc.ply's points and 30 steps
    # of lr 1.6e-4 barely move them, so mapped back they sit on those points.
    v = read_ply_vertices(data / "sparse_pc.ply")
    seeds = torch.from_numpy(np.stack([v["x"], v["y"], v["z"]], -1))
    d_capture = torch.cdist(rec.capture_frame_means(), seeds).min(1).values
    d_training = torch.cdist(rec.gaussians.means, seeds).min(1).values
    assert float(d_capture.max()) < 0.05 and float(d_training.median()) > 10 * float(d_capture.max())
    # Training cameras: the train split (eval every 4th frame) in training order, and mapped
    # back to the capture frame they are transforms.json's cameras.
    truth = Cameras.from_transforms_json(data)
    train_ids = [i for i in range(truth.n) if i % 4 != 0]
    assert [Path(p).name for p in rec.cameras.image_names] == [Path(truth.image_names[i]).name for i in train_ids]
    torch.testing.assert_close(rec.transform.to_capture(rec.cameras.centers), truth.centers[train_ids], atol=1e-4, rtol=0)
    torch.testing.assert_close(rec.cameras.Ks, truth.Ks[train_ids])
    saved_t = json.loads((run / "dataparser_transforms.json").read_text())
    np.testing.assert_allclose(rec.transform.transform, np.asarray(saved_t["transform"]), atol=1e-12)


def assert_store_finds_objects(data, run, scene):
    """The run's store holds the Gaussians some mask saw, with their capture-frame positions,
    and a query for object k's embedding returns Gaussians at object k (at least 3 objects)."""
    from lang_splat_vdb.reconstruct import load_run
    from lang_splat_vdb.store import Provenance, StoreConfig, StoreFilter, open_store

    rec = load_run(run, with_cameras=False)
    manifest = json.loads((run / "store" / "manifest.json").read_text())
    # Built from exactly the Gaussians of the checkpoint saved after it.
    assert manifest["provenance"]["checkpoint_sha256"] == rec.fingerprint
    store = open_store(StoreConfig(path=run / "store", progress=False), Provenance(**manifest["provenance"]))
    try:
        seen = store.stored_ids()  # the Gaussians some mask saw, under their own ids
        assert 0 < len(seen) <= rec.gaussians.n and store.count() == len(seen)
        payload = store.retrieve(seen)
        np.testing.assert_allclose(payload["xyz"], rec.capture_frame_means().numpy()[seen], atol=1e-4)
        gt = json.loads((data / "ground_truth.json").read_text())
        train = [im for i, im in enumerate(gt["images"]) if i % 4 != 0]
        n_obj = len(scene.objects)
        found = 0
        for k, obj in enumerate(scene.objects):
            if sum(im["object_pixels"][k] for im in train) < 30:
                continue  # hardly visible in the training views: nothing to lift
            query = np.eye(n_obj, dtype=np.float32)[k : k + 1]
            (hits,) = store.search(query, threshold=0.9, filter=StoreFilter(min_n_obs=1), with_payload=True)
            assert len(hits) >= 5, obj.label
            xyz = hits.payload["xyz"]
            inside = np.all((xyz >= obj.box_min.numpy() - 0.1) & (xyz <= obj.box_max.numpy() + 0.1), axis=1)
            assert inside.mean() > 0.6, (obj.label, inside.mean())
            # The matches' centroid is at this object, not at another (two are "cells").
            dist = [float(np.linalg.norm(xyz.mean(0) - o.center.numpy())) for o in scene.objects]
            assert int(np.argmin(dist)) == k and dist[k] < 0.3, (obj.label, dist)
            found += 1
        assert found >= 3
    finally:
        store.close()
    return manifest


@pytest.mark.slow
def test_ns_train_ends_with_a_store_that_finds_the_objects(trained_run, scene):
    assert_store_finds_objects(*trained_run, scene)


@pytest.mark.slow
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_ns_train_on_cuda_forks_store_feeders_and_finds_the_objects(tmp_path):
    """On CUDA, with enough Gaussians that the embedding callback populates the store with
    forked feeding processes (one shard each) while CUDA and the viewer's threads live in the
    parent: the run ends, and its store answers as the CPU run's does."""
    from lang_splat_vdb.gaussians import write_point_cloud_ply

    scene = make_scene("ci", n_gaussians=150_000, width=320, height=240, n_views=16)
    data = write_scene(scene, tmp_path / "scene", device="cuda")
    write_point_cloud_ply(data / "sparse_pc.ply", scene.gaussians.means, scene.gaussians.rgb)  # seed from every mean
    run = ns_train(data, tmp_path / "outputs", 200, extra=("--pipeline.model.store.upsert-processes", "2"))
    manifest = assert_store_finds_objects(data, run, scene)
    assert len(manifest["shards"]) == 2, manifest.get("shards")


def test_semantics2d_wiring(scene, tmp_path):
    """The default SemanticsFactory runs lang_splat_vdb.semantics2d over the training images."""
    from lang_splat_vdb.encode import TINY_CLIP_MODEL, OpenCLIPEncoderConfig
    from lang_splat_vdb.masks import FelzenszwalbMasksConfig
    from lang_splat_vdb.semantics2d import Semantics2DConfig

    data = write_scene(scene, tmp_path / "scene")
    cams = scene.cameras.subset([0, 1])
    cams.image_names = [str(data / n) for n in cams.image_names]
    sem = Semantics2DConfig(masks=FelzenszwalbMasksConfig(), encoder=OpenCLIPEncoderConfig(model_name=TINY_CLIP_MODEL, pretrained=None))
    cfg = ns_method.LangSplatVDBModelConfig(semantics=sem)
    with pytest.warns(UserWarning, match="random weights"):
        out = ns_method.cached_semantics2d(cfg, cams, tmp_path / "run")
    assert out.dim == 64 and out.encoder_name.startswith("open_clip:LSVDB-Tiny")
    label, emb = out.views(1)
    assert label.shape == (48, 64) and label.dtype == torch.int64 and emb.shape == (int(label.max()) + 1, 64)
    assert any((tmp_path / "run" / "semantics2d").rglob("*.npz"))
