"""Cameras: look_at geometry, and transforms.json read the way nerfstudio 1.1.5 reads it."""

import json
import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from lang_splat_vdb.cameras import Cameras


def project(cams: Cameras, points: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates [C, P, 2] and depths [C, P] of world points [P, 3] (pinhole)."""
    homo = torch.cat([points, torch.ones(len(points), 1)], 1).double()
    cam = (cams.viewmats.double() @ homo.T)[:, :3]  # [C, 3, P]
    uvw = cams.Ks.double() @ cam
    return (uvw[:, :2] / uvw[:, 2:3]).transpose(1, 2), cam[:, 2]


def ring_cameras(n=6, width=40, height=30):
    az = torch.linspace(0, 2 * np.pi, n + 1)[:-1]
    eyes = torch.stack([3 * az.cos(), 3 * az.sin(), 1.0 + 0.2 * az], 1)
    return Cameras.look_at(eyes, (0.1, -0.2, 0.3), width=width, height=height, fov_x_deg=60)


def test_look_at_points_the_camera_at_the_target():
    cams = ring_cameras()
    target = torch.tensor([[0.1, -0.2, 0.3]])
    uv, depth = project(cams, target)
    torch.testing.assert_close(uv[:, 0], torch.tensor([[20.0, 15.0]] * cams.n, dtype=torch.float64), atol=1e-4, rtol=0)
    assert bool((depth > 0).all())
    # OpenCV axes: a point above the target is higher in the image (smaller v)
    uv_up, _ = project(cams, target + torch.tensor([[0.0, 0.0, 0.2]]))
    assert bool((uv_up[:, 0, 1] < 15.0).all())
    eyes = cams.centers
    torch.testing.assert_close(eyes[0], torch.tensor([3.0, 0.0, 1.0]), atol=1e-5, rtol=0)
    # image x is forward x up: for the camera on +x looking back at the origin, world +y
    uv_y, _ = project(cams.subset([0]), target + torch.tensor([[0.0, 0.3, 0.0]]))
    assert float(uv_y[0, 0, 0]) > 20.0
    f = 20.0 / np.tan(np.deg2rad(30))
    torch.testing.assert_close(cams.Ks[0], torch.tensor([[f, 0, 20], [0, f, 15], [0, 0, 1]], dtype=torch.float32))


def test_transforms_json_round_trip(tmp_path):
    cams = ring_cameras()
    path = cams.write_transforms_json(tmp_path / "transforms.json", ply_file_path="sparse_pc.ply")
    meta = json.loads(path.read_text())
    assert meta["ply_file_path"] == "sparse_pc.ply" and meta["w"] == 40 and meta["h"] == 30
    assert meta["frames"][0]["file_path"] == "images/frame_00001.png"
    # transform_matrix is camera->world in OpenGL axes: its z column points away from the target
    c2w = np.array(meta["frames"][0]["transform_matrix"])
    to_target = np.array([0.1, -0.2, 0.3]) - c2w[:3, 3]
    assert np.dot(c2w[:3, 2], to_target) < 0 and np.dot(c2w[:3, 1], [0, 0, 1]) > 0
    back = Cameras.from_transforms_json(tmp_path)
    torch.testing.assert_close(back.viewmats, cams.viewmats, atol=1e-6, rtol=0)
    torch.testing.assert_close(back.Ks, cams.Ks)
    assert back.image_names == cams.image_names and back.distortion is None


def test_per_frame_intrinsics_and_distortion_round_trip():
    cams = ring_cameras(n=3)
    cams.Ks[1, 0, 0] += 5.0
    cams.distortion = torch.tensor([[0.1, 0, 0, 0, 0, 0]] * 3)
    meta = cams.to_nerfstudio_frames()
    assert "fl_x" not in meta and meta["frames"][1]["fl_x"] == pytest.approx(float(cams.Ks[1, 0, 0]))
    assert meta["fl_y"] == pytest.approx(float(cams.Ks[0, 1, 1])) and meta["k1"] == pytest.approx(0.1)
    back = Cameras.from_nerfstudio_frames(meta)
    torch.testing.assert_close(back.Ks, cams.Ks)
    torch.testing.assert_close(back.distortion, cams.distortion)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(viewmats=torch.eye(4)[None].repeat(2, 1, 1), Ks=torch.eye(3)[None]), r"Ks must be \[C=2, 3, 3\]"),
        (dict(viewmats=torch.eye(3)[None], Ks=torch.eye(3)[None]), r"viewmats must be \[C, 4, 4\]"),
        (dict(viewmats=2 * torch.eye(4)[None], Ks=torch.eye(3)[None]), "last row|orthonormal"),
        (dict(viewmats=torch.eye(4)[None], Ks=torch.zeros(1, 3, 3)), "focal lengths must be > 0"),
    ],
)
def test_bad_cameras_are_reported(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Cameras(width=4, height=4, **kwargs)


def test_look_at_along_up_is_an_error():
    with pytest.raises(ValueError, match="up vector"):
        Cameras.look_at([[0.0, 0.0, 5.0]], (0.0, 0.0, 0.0), width=4, height=4)


@pytest.fixture(scope="module")
def nerfstudio_dataset(tmp_path_factory):
    """A transforms.json (with blank images) written by us."""
    root = tmp_path_factory.mktemp("ns")
    cams = ring_cameras(n=10)
    cams.write_transforms_json(root / "transforms.json")
    (root / "images").mkdir()
    for name in cams.image_names:
        Image.new("RGB", (cams.width, cams.height)).save(root / name)
    return root, cams


def nerfstudio_outputs(root, **config):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

        return NerfstudioDataParserConfig(data=root, **config).setup().get_dataparser_outputs("train")


def test_nerfstudio_reads_our_cameras_as_ours(nerfstudio_dataset):
    """Through nerfstudio's dataparser and splatfacto's own c2w -> viewmat conversion."""
    root, cams = nerfstudio_dataset
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from nerfstudio.models.splatfacto import get_viewmat
    get_viewmat = getattr(get_viewmat, "_torchdynamo_orig_callable", get_viewmat)  # skip torch.compile on CPU

    out = nerfstudio_outputs(root, orientation_method="none", center_method="none", auto_scale_poses=False,
                             eval_mode="all")  # fmt: skip
    names = [str(p.relative_to(root)) for p in out.image_filenames]
    assert names == sorted(cams.image_names)
    ours = cams.subset([cams.image_names.index(n) for n in names])
    ns_cams = out.cameras
    viewmats = get_viewmat(ns_cams.camera_to_worlds)
    torch.testing.assert_close(viewmats, ours.viewmats, atol=1e-5, rtol=0)
    torch.testing.assert_close(ns_cams.get_intrinsics_matrices(), ours.Ks)
    assert int(ns_cams.width[0]) == cams.width and int(ns_cams.height[0]) == cams.height


def test_nerfstudio_default_normalisation_keeps_the_projections(nerfstudio_dataset):
    """With nerfstudio's defaults (orient, centre, scale) the poses change, but a capture-frame
    point mapped by dataparser_transform and dataparser_scale lands on the same pixel."""
    root, cams = nerfstudio_dataset
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from nerfstudio.models.splatfacto import get_viewmat
    get_viewmat = getattr(get_viewmat, "_torchdynamo_orig_callable", get_viewmat)

    out = nerfstudio_outputs(root)  # default: 90 % of the frames for training
    names = [str(p.relative_to(root)) for p in out.image_filenames]
    ours = cams.subset([cams.image_names.index(n) for n in names])
    points = torch.tensor([[0.1, -0.2, 0.3], [0.5, 0.4, 0.0], [-0.3, 0.2, 0.8]])
    transform, scale = out.dataparser_transform.double(), float(out.dataparser_scale)
    ns_points = scale * (torch.cat([points.double(), torch.ones(3, 1, dtype=torch.float64)], 1) @ transform.T)
    ns_view = Cameras(
        viewmats=get_viewmat(out.cameras.camera_to_worlds),
        Ks=out.cameras.get_intrinsics_matrices(),
        width=cams.width,
        height=cams.height,
        image_names=names,
    )
    uv_ours, _ = project(ours, points)
    uv_ns, _ = project(ns_view, ns_points.float())
    torch.testing.assert_close(uv_ns, uv_ours, atol=1e-3, rtol=0)
