"""Reconstruct: a trained run (config.yml + checkpoint) back as Gaussians and training cameras.

The runs here are written as ns-train writes them (nerfstudio's own config.save_config,
dataparser and save_dataparser_transform; a checkpoint dict of the same layout) without
training, so plain splatfacto runs are covered on a CPU; tests/test_method.py loads a real
`ns-train langsplat-vdb` run.
"""

from __future__ import annotations

import inspect
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from lang_splat_vdb.cameras import Cameras
from lang_splat_vdb.reconstruct import (
    LEGACY_COLMAP_APPLIED_TRANSFORM,
    DataparserTransform,
    applied_transform_of,
    apply_map,
    cameras_from_nerfstudio,
    gaussians_from_splatfacto,
    homogeneous,
    load_run,
    scene_fingerprint,
)
from lang_splat_vdb.synthetic import make_scene, write_scene
from test_localize import random_rotation

torch.set_num_threads(1)


def random_params(n=300, sh_degree=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    b = (sh_degree + 1) ** 2
    return {
        "means": torch.randn(n, 3, generator=g),
        "scales": torch.randn(n, 3, generator=g) * 0.3 - 3.0,
        "quats": torch.randn(n, 4, generator=g) * 2.0,
        "features_dc": torch.randn(n, 3, generator=g),
        "features_rest": torch.randn(n, b - 1, 3, generator=g) * 0.1,
        "opacities": torch.randn(n, 1, generator=g),
    }


def test_gaussians_are_splatfactos_activations():
    p = random_params()
    g = gaussians_from_splatfacto(p, sh_degree=3)
    torch.testing.assert_close(g.scales, torch.exp(p["scales"]))
    torch.testing.assert_close(g.opacities, torch.sigmoid(p["opacities"][:, 0]))
    torch.testing.assert_close(g.quats, p["quats"] / p["quats"].norm(dim=1, keepdim=True))
    torch.testing.assert_close(g.sh[:, 0], p["features_dc"])  # degree > 0: features_dc is the DC band
    torch.testing.assert_close(g.sh[:, 1:], p["features_rest"])
    # sh_degree 0: splatfacto keeps colour logits (sigmoid activation) in features_dc.
    p0 = random_params(sh_degree=0)
    g0 = gaussians_from_splatfacto(p0, sh_degree=0)
    assert g0.sh.shape == (300, 1, 3)
    torch.testing.assert_close(g0.rgb, torch.sigmoid(p0["features_dc"]), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="opacities"):
        gaussians_from_splatfacto({k: v for k, v in p.items() if k != "opacities"}, 3)


def test_fingerprint_identifies_the_parameters():
    p = random_params()
    assert scene_fingerprint(p) == scene_fingerprint({k: v.clone() for k, v in p.items()})
    q = {k: v.clone() for k, v in p.items()}
    q["opacities"][7] += 1e-6
    assert scene_fingerprint(q) != scene_fingerprint(p)


def test_dataparser_transform_matches_nerfstudios_inverse(tmp_path):
    from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
    from nerfstudio.data.scene_box import SceneBox

    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    transform = torch.tensor(np.concatenate([q, rng.normal(size=(3, 1))], 1), dtype=torch.float32)
    outputs = DataparserOutputs(
        image_filenames=[], cameras=None, scene_box=SceneBox(aabb=torch.ones(2, 3)),
        dataparser_transform=transform, dataparser_scale=0.37,
    )  # fmt: skip
    outputs.save_dataparser_transform(tmp_path / "dataparser_transforms.json")
    t = DataparserTransform.read(tmp_path)  # the run folder is enough
    assert t.scale == pytest.approx(0.37)
    poses = torch.zeros(5, 3, 4)
    poses[:, :3, :3] = torch.eye(3)
    poses[:, :3, 3] = torch.randn(5, 3)
    theirs = outputs.transform_poses_to_original_space(poses)[:, :3, 3]
    torch.testing.assert_close(t.to_capture(poses[:, :3, 3]), theirs, atol=1e-5, rtol=0)
    pts = torch.randn(10, 3, dtype=torch.float64)
    torch.testing.assert_close(t.to_capture(t.to_training(pts)), pts)
    with pytest.raises(ValueError, match="dataparser_transforms.json"):
        DataparserTransform.read(tmp_path / "elsewhere")


# ----------------------------------------------------------------------------- frames

# ns-process-data's applied_transform for COLMAP data (colmap_utils): y and z swapped, z negated.
COLMAP_APPLIED = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]])


def test_capture_to_training_and_back_is_the_identity():
    rng = np.random.default_rng(3)
    applied = np.c_[random_rotation(rng), [0.5, -1.0, 2.0]]
    t = DataparserTransform(np.c_[random_rotation(rng), [0.3, -0.2, 0.1]], 0.25, applied)
    pts = rng.normal(size=(4, 6, 3)) * 3  # any leading shape
    np.testing.assert_allclose(t.to_capture(t.to_training(pts)), pts, atol=1e-12)
    np.testing.assert_allclose(t.training_to_capture @ t.capture_to_training, np.eye(4), atol=1e-12)
    # The matrix is the map the docstring states: x_train = scale * (A @ P^-1(x_capture) + t).
    original = apply_map(np.linalg.inv(homogeneous(applied)), pts)
    np.testing.assert_allclose(t.to_training(pts), 0.25 * (original @ t.transform[:, :3].T + t.transform[:, 3]), atol=1e-12)
    np.testing.assert_allclose(apply_map(t.capture_to_training, pts), t.to_training(pts), atol=1e-12)
    # torch in, torch out: same dtype and device, same numbers.
    x32 = torch.from_numpy(pts).float()
    back = t.to_capture(t.to_training(x32))
    assert back.dtype == torch.float32 and back.device == x32.device
    torch.testing.assert_close(back, x32, atol=1e-5, rtol=0)
    np.testing.assert_allclose(t.to_training(torch.from_numpy(pts)).numpy(), t.to_training(pts), atol=1e-12)
    # [4, 4] matrices and torch tensors are accepted where [3, 4] ones are.
    same = DataparserTransform(torch.from_numpy(homogeneous(t.transform)), torch.tensor(0.25), homogeneous(applied))
    assert same.allclose(t) and not DataparserTransform(t.transform, t.scale).allclose(t)


def test_training_frame_maps_back_to_the_capture_frame_as_nerfstudio_does():
    from nerfstudio.cameras import camera_utils
    from nerfstudio.data.dataparsers.base_dataparser import transform_poses_to_original_space

    rng = np.random.default_rng(11)
    poses = np.zeros((20, 4, 4))
    poses[:, :3, :3] = [random_rotation(rng) for _ in range(20)]
    poses[:, :3, 3] = rng.normal(size=(20, 3)) * 2 + [5.0, -3.0, 1.5]
    poses[:, 3, 3] = 1
    # float32, as nerfstudio's dataparser holds poses.
    oriented, transform = camera_utils.auto_orient_and_center_poses(torch.from_numpy(poses).float(), method="up",
                                                                    center_method="poses")
    scale = 1.0 / float(oriented[:, :3, 3].abs().max())  # as auto_scale_poses does
    t = DataparserTransform(transform, scale)
    # Camera centres in the training frame, as nerfstudio makes them, map back (float32: 1e-5 of ~7 m).
    np.testing.assert_allclose(t.to_capture(oriented[:, :3, 3].double().numpy() * scale), poses[:, :3, 3], atol=1e-5)
    # Arbitrary points: nerfstudio's own inverse (its exporter puts points in pose translations).
    pts = rng.normal(size=(50, 3))
    as_poses = np.tile(np.eye(4)[:3], (50, 1, 1))
    as_poses[:, :, 3] = pts
    theirs = transform_poses_to_original_space(torch.from_numpy(as_poses), transform.double(), scale)[:, :3, 3]
    np.testing.assert_allclose(t.to_capture(pts), theirs.numpy(), atol=1e-9)


def _dataset_with_applied_transform(root, how):
    """The synthetic "ci" scene as a nerfstudio dataset that ns-process-data could have written
    from COLMAP: poses and sparse_pc.ply in transforms.json's (capture) frame, and COLMAP's
    frame one applied_transform away, given in transforms.json ("field") or implied by a
    colmap/sparse/0 folder beside a transforms.json without one ("legacy")."""
    data = write_scene(make_scene("ci"), root / "data", render=False)
    if how == "field":
        meta = json.loads((data / "transforms.json").read_text())
        meta["applied_transform"] = COLMAP_APPLIED.tolist()
        (data / "transforms.json").write_text(json.dumps(meta))
        return data, COLMAP_APPLIED
    (data / "colmap" / "sparse" / "0").mkdir(parents=True)
    return data, np.array(LEGACY_COLMAP_APPLIED_TRANSFORM)


@pytest.mark.parametrize("how", ["field", "legacy"])
def test_agrees_with_nerfstudios_dataparser_on_data_with_an_applied_transform(tmp_path, splatfacto_run_folder, how):
    """nerfstudio's own dataparser on a dataset with an applied_transform: its training-frame
    seed points and cameras are ours of transforms.json's points and poses, and a run laid out
    by ns-train on it loads back in that frame, not in COLMAP's."""
    from lang_splat_vdb.gaussians import read_ply_vertices
    from lang_splat_vdb.nerfstudio_method import NerfstudioWithPlyfile
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    data, applied = _dataset_with_applied_transform(tmp_path, how)
    np.testing.assert_array_equal(applied_transform_of(data), applied)
    config = NerfstudioDataParserConfig(data=data, downscale_factor=1, load_3D_points=True,
                                        _target=NerfstudioWithPlyfile)  # fmt: skip
    outputs = config.setup().get_dataparser_outputs("train")
    outputs.save_dataparser_transform(tmp_path / "run" / "dataparser_transforms.json")
    t = DataparserTransform.read(tmp_path / "run", applied_transform_of(data))
    assert t.allclose(DataparserTransform.from_outputs(outputs, applied))

    v = read_ply_vertices(data / "sparse_pc.ply")
    points = np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64)  # transforms.json's frame
    np.testing.assert_allclose(t.to_training(points), outputs.metadata["points3D_xyz"].double().numpy(), atol=1e-5)
    truth = Cameras.from_transforms_json(data)
    centres = outputs.cameras.camera_to_worlds[:, :3, 3].double().numpy()
    np.testing.assert_allclose(t.to_capture(centres), truth.centers.numpy(), atol=1e-4)
    # Without the applied_transform the same file lands in COLMAP's frame, far from the poses.
    colmap = DataparserTransform.read(tmp_path / "run").to_capture(centres)
    np.testing.assert_allclose(apply_map(applied, colmap), truth.centers.numpy(), atol=1e-4)
    assert np.abs(colmap - truth.centers.numpy()).max() > 0.5

    _, run, _ = splatfacto_run_folder(data, tmp_path / "outputs", downscale_factor=1)
    (run / "nerfstudio_models").mkdir()
    state = {f"_model.gauss_params.{k}": v for k, v in random_params(n=50).items()}
    torch.save({"step": 0, "pipeline": state}, run / "nerfstudio_models" / "step-000000000.ckpt")
    for rec in (load_run(run), load_run(run, with_cameras=False)):
        assert rec.transform.allclose(t)
    rec = load_run(run)
    torch.testing.assert_close(rec.transform.to_capture(rec.cameras.centers), truth.centers, atol=1e-4, rtol=0)


def test_bad_frame_maps_are_refused(tmp_path):
    with pytest.raises(ValueError, match="does not exist; ns-train writes dataparser_transforms.json"):
        DataparserTransform.read(tmp_path)
    (tmp_path / "dataparser_transforms.json").write_text(json.dumps({"transform": np.eye(3).tolist(), "scale": 1.0}))
    with pytest.raises(ValueError, match=r"\[3, 4\].*\(3, 3\)"):
        DataparserTransform.read(tmp_path)
    (tmp_path / "dataparser_transforms.json").write_text(json.dumps({"scale": 1.0}))
    with pytest.raises(ValueError, match="lacks 'transform'"):
        DataparserTransform.read(tmp_path)
    with pytest.raises(ValueError, match="positive number; got 0.0"):
        DataparserTransform(np.eye(3, 4), 0.0)
    with pytest.raises(ValueError, match="invertible"):
        DataparserTransform(np.zeros((3, 4)), 1.0)
    with pytest.raises(ValueError, match="applied_transform.*last row 0 0 0 1"):
        DataparserTransform(np.eye(3, 4), 1.0, np.ones((4, 4)))
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\].*\(5, 2\)"):
        DataparserTransform.identity().to_capture(np.zeros((5, 2)))
    with pytest.warns(UserWarning, match="cannot read .*transforms.json.*original frame"):
        assert applied_transform_of(tmp_path / "moved", warn=True) is None


def test_cameras_match_splatfactos_view_matrices():
    from nerfstudio.cameras.cameras import Cameras as NSCameras
    from nerfstudio.models.splatfacto import get_viewmat

    rng = np.random.default_rng(1)
    c2w = []
    for _ in range(4):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        c2w.append(np.concatenate([q * np.sign(np.linalg.det(q)), rng.normal(size=(3, 1))], 1))
    c2w = torch.tensor(np.stack(c2w), dtype=torch.float32)
    ns = NSCameras(camera_to_worlds=c2w, fx=50.0, fy=51.0, cx=32.0, cy=24.0, width=64, height=48)
    ours = cameras_from_nerfstudio(ns, [f"img{i}.png" for i in range(4)])
    torch.testing.assert_close(ours.viewmats, inspect.unwrap(get_viewmat)(c2w), atol=1e-5, rtol=0)
    torch.testing.assert_close(ours.Ks, ns.get_intrinsics_matrices())
    assert (ours.width, ours.height) == (64, 48) and ours.image_names[3] == "img3.png"
    mixed = NSCameras(camera_to_worlds=c2w, fx=50.0, fy=50.0, cx=32.0, cy=24.0,
                      width=torch.tensor([[64], [64], [64], [32]]), height=48)  # fmt: skip
    with pytest.raises(ValueError, match="different sizes"):
        cameras_from_nerfstudio(mixed)


# ----------------------------------------------------------------------------- runs


@pytest.fixture(scope="module")
def splatfacto_run(tmp_path_factory, splatfacto_run_folder):
    """A plain splatfacto run folder, as ns-train lays it out, with two checkpoints."""
    root = tmp_path_factory.mktemp("run")
    data = write_scene(make_scene("ci"), root / "scene", render=False)
    # no images written: downscale_factor 1 keeps the dataparser from opening one
    _, run, outputs = splatfacto_run_folder(data, root / "outputs", downscale_factor=1)
    params = {}
    for step, seed in ((3, 1), (12, 2)):
        params[step] = random_params(n=200 + step, seed=seed)
        state = {f"_model.gauss_params.{k}": v for k, v in params[step].items()}
        state["_model.device_indicator_param"] = torch.empty(0)
        ckpt = {
            "step": step,
            "pipeline": state,
            # nerfstudio's ExponentialDecayScheduler leaves numpy float64 learning rates here.
            "optimizers": {"means": {"param_groups": [{"lr": np.float64(1.6e-4)}], "state": {}}},
        }
        (run / "nerfstudio_models").mkdir(exist_ok=True)
        torch.save(ckpt, run / "nerfstudio_models" / f"step-{step:09d}.ckpt")
    return data, run, params


def test_loads_a_splatfacto_run(splatfacto_run):
    data, run, params = splatfacto_run
    rec = load_run(run)
    assert rec.step == 12 and rec.method_name == "splatfacto" and rec.checkpoint_path.name == "step-000000012.ckpt"
    expected = gaussians_from_splatfacto(params[12], sh_degree=3)
    assert rec.gaussians.n == 212
    for name in ("means", "quats", "scales", "opacities", "sh"):
        torch.testing.assert_close(getattr(rec.gaussians, name), getattr(expected, name))
    assert rec.fingerprint == scene_fingerprint(params[12])
    # The training views in the dataparser's order and frame; mapped back to the capture
    # frame they are the dataset's own cameras.
    truth = Cameras.from_transforms_json(data)
    train = [i for i in range(truth.n)]  # 8 views, fraction 0.9: all are training views
    assert rec.cameras.n == len(train)
    torch.testing.assert_close(rec.transform.to_capture(rec.cameras.centers), truth.centers[train], atol=1e-4, rtol=0)
    assert rec.transform.allclose(DataparserTransform.read(run))
    earlier = load_run(run / "config.yml", step=3, with_cameras=False)
    assert earlier.gaussians.n == 203 and earlier.cameras is None
    with pytest.raises(ValueError, match="saved steps: \\[3, 12\\]"):
        load_run(run, step=5)


def test_a_moved_run_and_dataset_still_load(splatfacto_run, tmp_path):
    data, run, _ = splatfacto_run
    moved_run, moved_data = tmp_path / "run", tmp_path / "data"
    shutil.copytree(run, moved_run)
    shutil.copytree(data, moved_data)
    with pytest.raises(ValueError, match="data="):
        load_run(moved_run, data=tmp_path / "nowhere")
    rec = load_run(moved_run, data=moved_data)
    assert rec.gaussians.n == 212 and rec.cameras.image_names[0].startswith(str(moved_data))


def test_a_changed_dataset_is_refused(splatfacto_run, tmp_path):
    data, run, _ = splatfacto_run
    changed = tmp_path / "changed"
    shutil.copytree(data, changed)
    meta = json.loads((changed / "transforms.json").read_text())
    for f in meta["frames"]:
        f["transform_matrix"][0][3] += 0.5  # every camera moved: another centre and scale
    (changed / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="dataset changed since training"):
        load_run(run, data=changed)


def test_not_a_splatfacto_run(tmp_path, splatfacto_run):
    _, run, _ = splatfacto_run
    with pytest.raises(ValueError, match="config.yml"):
        load_run(tmp_path)
    other = tmp_path / "other"
    shutil.copytree(run, other)
    for ckpt in (other / "nerfstudio_models").glob("*.ckpt"):
        torch.save({"step": 1, "pipeline": {"_model.field.weight": torch.zeros(3)}}, ckpt)
    with pytest.raises(ValueError, match="no splatfacto Gaussians"):
        load_run(other, with_cameras=False)


# ----------------------------------------------------------------------------- the store's frame


@pytest.mark.slow
def test_a_langsplat_vdb_embedding_stores_xyz_in_the_frame_scene_reports(tmp_path):
    """langsplat-vdb's embedding at the end of training (model.embed on nerfstudio's own
    datamanager) on data with an applied_transform: the store's payload xyz is the capture
    frame that Scene.open reports, i.e. transforms.json's, not COLMAP's."""
    ns_method = pytest.importorskip("lang_splat_vdb.nerfstudio_method")
    from lang_splat_vdb.gaussians import read_ply_vertices
    from lang_splat_vdb.query import LookupTextEncoder
    from lang_splat_vdb.scene import Scene
    from lang_splat_vdb.store import Provenance, StoreConfig, open_store
    from lang_splat_vdb.synthetic import read_instance_mask

    truth = make_scene("ci")
    data = write_scene(truth, tmp_path / "data")  # rendered: images and instance masks
    meta = json.loads((data / "transforms.json").read_text())
    meta["applied_transform"] = COLMAP_APPLIED.tolist()
    (data / "transforms.json").write_text(json.dumps(meta))

    config = ns_method.langsplat_vdb_trainer_config()
    config.pipeline.datamanager.data = data
    config.output_dir, config.timestamp = tmp_path / "outputs", "t0"
    config.set_timestamp()
    config.save_config()
    run = config.get_base_dir()
    dm = config.pipeline.datamanager.setup(device="cpu", test_mode="val", world_size=1, local_rank=0)
    dm.train_dataparser_outputs.save_dataparser_transform(run / "dataparser_transforms.json")
    md = dm.train_dataparser_outputs.metadata
    # Seeded at nerfstudio's own training-frame version of sparse_pc.ply, as ns-train seeds it.
    model = config.pipeline.model.setup(scene_box=dm.train_dataset.scene_box, num_train_data=len(dm.train_dataset),
                                        metadata=dm.train_dataset.metadata, device="cpu",
                                        seed_points=(md["points3D_xyz"], md["points3D_rgb"]))  # fmt: skip
    gt = json.loads((data / "ground_truth.json").read_text())
    masks = {Path(im["file_path"]).name: data / im["instance_mask_path"] for im in gt["images"]}
    labels = [o["label"] for o in gt["objects"]]

    def oracle(model_config, cameras, run_dir):  # object k's masks carry the one-hot e_k
        def view(c):
            return read_instance_mask(masks[Path(cameras.image_names[c]).name]).long() - 1, torch.eye(len(labels))

        return ns_method.SceneSemantics(view, len(labels), "oracle:instance-masks")

    model.semantics_factory = oracle
    # This oracle leaves the background unlabelled and the untrained seed Gaussians are large:
    # store every Gaussian a mask saw (the frames are what this test checks).
    model.config.min_labelled_share = 0.0
    model.embed(dm, run)
    model.store.close()
    (run / "nerfstudio_models").mkdir()
    state = {f"_model.gauss_params.{k}": v.detach() for k, v in model.gauss_params.items()}
    torch.save({"step": 0, "pipeline": state}, run / "nerfstudio_models" / "step-000000000.ckpt")

    manifest = json.loads((run / "store" / "manifest.json").read_text())
    store = open_store(StoreConfig(path=run / "store", progress=False), Provenance(**manifest["provenance"]))
    try:
        seen = store.stored_ids()  # the Gaussians some mask saw, under their own ids
        assert 0 < len(seen) <= model.num_points
        payload = store.retrieve(seen)["xyz"]
    finally:
        store.close()
    with Scene.open(run, encoder=LookupTextEncoder(labels, np.eye(len(labels), dtype=np.float32))) as scene:
        np.testing.assert_allclose(payload, scene.xyz[seen], atol=1e-4)
        cat = truth.objects[truth.instances("cat")[0]]
        found = scene.query("cat", threshold=0.9)[0].centroid
        assert np.all(found >= cat.box_min.numpy() - 0.05) and np.all(found <= cat.box_max.numpy() + 0.05)
    # And that frame is transforms.json's: the Gaussians sit on sparse_pc.ply's points.
    v = read_ply_vertices(data / "sparse_pc.ply")
    np.testing.assert_allclose(payload, np.stack([v["x"], v["y"], v["z"]], -1)[seen], atol=1e-4)
