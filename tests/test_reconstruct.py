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

import numpy as np
import pytest
import torch

from lang_splat_vdb.cameras import Cameras
from lang_splat_vdb.reconstruct import (
    DataparserTransform,
    cameras_from_nerfstudio,
    gaussians_from_splatfacto,
    load_run,
    scene_fingerprint,
)
from lang_splat_vdb.synthetic import make_scene, write_scene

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
