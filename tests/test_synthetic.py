"""Synthetic scenes: determinism, ground truth consistency, the written dataset, instance masks."""

import json
import math
import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from lang_splat_vdb.cameras import Cameras
from lang_splat_vdb.gaussians import read_ply_vertices
from lang_splat_vdb.synthetic import CONCEPTS, LAYOUTS, concept_image, load_scene, make_scene, write_scene


def test_at_least_eight_concepts_from_bundled_photos():
    assert len(CONCEPTS) >= 8
    for label in ("cat", "astronaut", "coffee", "rocket", "coins"):
        img = concept_image(label)
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.std() > 10


def test_same_seed_same_scene_other_seed_other_scene():
    a, b, c = make_scene("ci", 3), make_scene("ci", 3), make_scene("ci", 4)
    for name in ("means", "quats", "scales", "opacities", "sh"):
        assert torch.equal(getattr(a.gaussians, name), getattr(b.gaussians, name))
    assert torch.equal(a.labels, b.labels) and torch.equal(a.cameras.viewmats, b.cameras.viewmats)
    assert [o.label for o in a.objects] == [o.label for o in b.objects]
    assert a.gaussians.n != c.gaussians.n or not torch.equal(a.gaussians.means, c.gaussians.means)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_layout_does_not_depend_on_the_preset(layout):
    ci, bench = make_scene("ci", 0, layout=layout), make_scene("bench", 0, layout=layout, n_gaussians=20_000)
    assert [o.label for o in ci.objects] == [o.label for o in bench.objects]
    for a, b in zip(ci.objects, bench.objects):
        torch.testing.assert_close(a.center, b.center)
        assert a.yaw == b.yaw
    assert bench.gaussians.n > 3 * ci.gaussians.n and bench.cameras.n == 180


@pytest.mark.parametrize("layout", LAYOUTS)
def test_members_partition_the_objects_and_boxes_hold_them(layout):
    scene = make_scene("ci", 1, layout=layout)
    n = scene.gaussians.n
    assert 3_000 <= n <= 8_000 and scene.labels.shape == (n,)
    ids = torch.cat([o.member_ids for o in scene.objects] + [(scene.labels == -1).nonzero()[:, 0]])
    assert torch.equal(ids.sort().values, torch.arange(n)), "every Gaussian in exactly one object or the floor"
    means = scene.gaussians.means
    for k, o in enumerate(scene.objects):
        assert o.member_ids.numel() > 20
        assert bool((scene.labels[o.member_ids] == k).all())
        m = means[o.member_ids]
        assert bool((m >= o.box_min - 1e-5).all() and (m <= o.box_max + 1e-5).all()), f"object {k} outside its box"
        assert bool((o.center >= o.box_min).all() and (o.center <= o.box_max).all())
        assert o.label in CONCEPTS
    floor = means[scene.labels == -1]
    assert float(floor[:, 2].abs().max()) == 0.0


def test_layouts_have_what_their_names_promise():
    mixed = make_scene("ci", 0)
    labels = [o.label for o in mixed.objects]
    assert max(labels.count(x) for x in labels) == 2, "mixed has two instances of one concept"
    heights = [float(o.size[2]) for o in make_scene("ci", 0, layout="sizes").objects]
    assert max(heights) / min(heights) > 5
    dup = [o.label for o in make_scene("ci", 0, layout="duplicates").objects]
    assert sorted(dup.count(x) for x in set(dup)) == [2, 2, 3]
    periphery = make_scene("ci", 0, layout="periphery")
    ring = float(periphery.cameras.centers[:, :2].norm(dim=1).max())
    assert sum(float(o.center[:2].norm()) > ring for o in periphery.objects) == 2
    assert len(make_scene("ci", 0, layout="random", n_objects=9).objects) == 9


def test_presets_and_overrides():
    scene = make_scene("ci", 0, n_gaussians=20_000, n_views=3, width=32, height=24, sh_degree=3)
    assert abs(scene.gaussians.n - 20_000) < 2_000
    assert scene.cameras.n == 3 and scene.cameras.width == 32 and scene.gaussians.sh.shape[1] == 16
    assert bool((scene.gaussians.sh[:, 1:] == 0).all())
    with pytest.raises(ValueError, match="unknown make_scene settings"):
        make_scene("ci", 0, n_gausians=10)
    with pytest.raises(ValueError, match="unknown preset"):
        make_scene("huge")
    with pytest.raises(ValueError, match="unknown concept"):
        make_scene("ci", concepts=["unicorn"])


# ------------------------------------------------------------------ the written dataset


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    # one thread: the torch rasteriser's many small ops slow down ~20x when two threads
    # compete with other work on a 2-core machine
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        scene = make_scene("ci", 0)
        out = write_scene(scene, tmp_path_factory.mktemp("synth") / "ci")
    finally:
        torch.set_num_threads(threads)
    return scene, out


def test_written_files_and_load_back(written):
    scene, out = written
    for rel in ("transforms.json", "ground_truth.json", "scene.ply", "labels.npy", "sparse_pc.ply"):
        assert (out / rel).exists(), rel
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["ply_file_path"] == "sparse_pc.ply" and len(meta["frames"]) == scene.cameras.n
    gt = json.loads((out / "ground_truth.json").read_text())
    assert [o["label"] for o in gt["objects"]] == [o.label for o in scene.objects]
    for frame, image in zip(meta["frames"], gt["images"]):
        assert frame["file_path"] == image["file_path"]
        img = Image.open(out / frame["file_path"])
        assert img.size == (64, 48) and img.mode == "RGB"
        assert Image.open(out / image["instance_mask_path"]).size == (64, 48)

    back = load_scene(out)
    torch.testing.assert_close(back.gaussians.means, scene.gaussians.means, rtol=0, atol=0)
    torch.testing.assert_close(back.gaussians.opacities, scene.gaussians.opacities, rtol=0, atol=1e-6)
    assert torch.equal(back.labels, scene.labels)
    for a, b in zip(back.objects, scene.objects):
        assert a.label == b.label and torch.equal(a.member_ids, b.member_ids)
        torch.testing.assert_close(a.box_min, b.box_min)
    torch.testing.assert_close(back.cameras.viewmats, scene.cameras.viewmats, atol=1e-6, rtol=0)

    pc = read_ply_vertices(out / "sparse_pc.ply")
    assert 1000 <= len(pc["x"]) <= scene.gaussians.n and pc["red"].dtype == np.uint8


def test_nerfstudio_loads_the_dataset(written):
    scene, out = written
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    config = NerfstudioDataParserConfig(data=out, orientation_method="none", center_method="none",
                                        auto_scale_poses=False, eval_mode="all")  # fmt: skip
    ns = config.setup().get_dataparser_outputs("train")
    names = [str(p.relative_to(out)) for p in ns.image_filenames]
    assert sorted(names) == sorted(scene.cameras.image_names)
    ours = scene.cameras.subset([scene.cameras.image_names.index(n) for n in names])
    # nerfstudio keeps camera->world in OpenGL axes; ours inverted, y and z flipped
    c2w = ns.cameras.camera_to_worlds.double()
    flip = torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)
    torch.testing.assert_close(c2w[:, :, :3] * flip, ours.c2w[:, :3, :3].double(), atol=1e-5, rtol=0)
    torch.testing.assert_close(c2w[:, :, 3], ours.centers.double(), atol=1e-5, rtol=0)
    torch.testing.assert_close(ns.cameras.get_intrinsics_matrices(), ours.Ks)

    default = NerfstudioDataParserConfig(data=out).setup().get_dataparser_outputs("train")
    assert len(default.image_filenames) == math.ceil(0.9 * scene.cameras.n)  # nerfstudio's 90 % split


def test_splatfacto_seed_points_load_through_nerfstudio(written):
    """nerfstudio reads sparse_pc.ply with open3d; skipped where open3d cannot import."""
    try:
        import open3d  # noqa: F401
    except Exception as err:  # e.g. ImportError: libusb-1.0.so.0 missing
        pytest.skip(f"open3d does not import here: {err}")
    scene, out = written
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    ns = NerfstudioDataParserConfig(data=out, load_3D_points=True).setup().get_dataparser_outputs("train")
    assert ns.metadata["points3D_xyz"].shape[1] == 3 and len(ns.metadata["points3D_rgb"]) > 0


# ------------------------------------------------------------------ instance masks


def _raycast_instances(scene, cams: Cameras) -> np.ndarray:
    """Independent reference: per pixel centre, the first object surface its ray hits.

    Cards and boxes are boxes in their own frame (slab test); cylinders a quadratic on the
    side and a disc at the top. [C, H, W] int (0 = none, k + 1 = object k).
    """
    h, w = cams.height, cams.width
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    out = np.zeros((cams.n, h, w), dtype=np.int64)
    c2w = cams.c2w.double().numpy()
    for c in range(cams.n):
        K = cams.Ks[c].double().numpy()
        d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        dirs = d_cam @ c2w[c, :3, :3].T
        origin = c2w[c, :3, 3]
        best = np.full(len(dirs), np.inf)
        label = np.zeros(len(dirs), dtype=np.int64)
        for k, o in enumerate(scene.objects):
            cy, sy = math.cos(o.yaw), math.sin(o.yaw)
            rot = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
            base = np.array([float(o.center[0]), float(o.center[1]), 0.0])
            ol, dl = (origin - base) @ rot, dirs @ rot  # into the object's frame
            wd, dd, hd = (float(x) for x in o.size)
            if o.shape == "card":
                # a card seen edge-on renders about two pixels wide (gsplat's eps2d blur of
                # each disc, summed along the ray): give it that thickness here
                dist = float(np.linalg.norm(np.asarray(o.center, dtype=np.float64) - origin))
                dd = max(dd, 2.0 * dist / float(K[0, 0]))
            if o.shape == "cylinder":
                r = 0.25 * (wd + dd)
                a = dl[:, 0] ** 2 + dl[:, 1] ** 2
                b = 2 * (ol[0] * dl[:, 0] + ol[1] * dl[:, 1])
                cc = ol[0] ** 2 + ol[1] ** 2 - r * r
                disc = b * b - 4 * a * cc
                t_side = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
                z = ol[2] + t_side * dl[:, 2]
                t_side = np.where((t_side > 0) & (z >= 0) & (z <= hd), t_side, np.inf)
                t_top = (hd - ol[2]) / dl[:, 2]
                p = ol[None, :2] + t_top[:, None] * dl[:, :2]
                t_top = np.where((t_top > 0) & ((p**2).sum(1) <= r * r), t_top, np.inf)
                t = np.minimum(t_side, t_top)
            else:
                lo, hi = np.array([-wd / 2, -dd / 2, 0.0]), np.array([wd / 2, dd / 2, hd])
                with np.errstate(divide="ignore", invalid="ignore"):
                    t0, t1 = (lo - ol) / dl, (hi - ol) / dl
                t_near = np.nanmax(np.minimum(t0, t1), axis=1)
                t_far = np.nanmin(np.maximum(t0, t1), axis=1)
                t = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
            closer = t < best
            best[closer], label[closer] = t[closer], k + 1
        out[c] = label.reshape(h, w)
    return out


def test_instance_masks_show_each_visible_object(written):
    """Masks against ray casting of the objects' true shapes.

    Splats blur silhouettes by about a pixel (gsplat's eps2d dilation and the discs' own
    extent; a card seen edge-on renders a few pixels wide), so the check is: the object's
    interior (the reference eroded by one pixel) is in its mask, and its mask lies within
    two pixels of the reference.
    """
    from scipy import ndimage

    scene, out = written
    gt = json.loads((out / "ground_truth.json").read_text())
    masks = np.stack([np.asarray(Image.open(out / im["instance_mask_path"])) for im in gt["images"]])
    reference = _raycast_instances(scene, scene.cameras)
    assert (masks == reference).mean() > 0.93
    checked = set()
    for c in range(scene.cameras.n):
        for k in range(len(scene.objects)):
            ref, got = reference[c] == k + 1, masks[c] == k + 1
            # the interior: a pixel inside the shape, and two pixels away from any other
            # object's shape (whose blur in front of this one may cover it)
            others = (reference[c] > 0) & ~ref
            interior = ndimage.binary_erosion(ref) & ~ndimage.binary_dilation(others, iterations=2)
            if interior.sum() >= 6:  # clearly visible in this view
                checked.add(k)
                assert (got & interior).sum() >= 0.8 * interior.sum(), f"view {c} object {k}: interior missing"
                near = ndimage.binary_dilation(ref, iterations=2)
                assert (got & near).sum() >= 0.8 * got.sum(), f"view {c} object {k}: mask off its shape"
            if ref.sum() == 0:
                assert got.sum() <= 2, f"view {c} object {k} is hidden but has {got.sum()} mask pixels"
            assert gt["images"][c]["object_pixels"][k] == int(got.sum())
    assert all((masks == k + 1).any() for k in range(len(scene.objects))), "every object shows in some view"
    assert len(checked) >= len(scene.objects) // 2  # most objects were clearly in some view


def test_the_occluded_object_is_hidden_from_camera_zero_only(written):
    """The mixed layout hides object 1 behind object 0 as seen from camera 0."""
    scene, out = written
    gt = json.loads((out / "ground_truth.json").read_text())
    pixels = [im["object_pixels"][1] for im in gt["images"]]
    assert pixels[0] == 0 and pixels[0 + scene.cameras.n // 2] > 0
    assert gt["images"][0]["object_pixels"][0] > 100  # the occluder fills the view


def test_occlusion_layout_hides_each_card_from_its_camera():
    from lang_splat_vdb.synthetic import render_views

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        scene = make_scene("ci", 5, layout="occlusion")
        _, _, inst = render_views(scene)
    finally:
        torch.set_num_threads(threads)
    n = scene.cameras.n  # 8 on one ring: azimuth 0, 90, 180 degrees are cameras 0, 2, 4
    for k, cam in enumerate((0, n // 4, n // 2)):
        card = 2 * k + 1
        assert scene.objects[card].shape == "card" and scene.objects[card - 1].shape == "box"
        seen = (inst == card + 1).sum(dim=(1, 2))
        assert int(seen[cam]) == 0, f"card {card} seen by camera {cam}"
        assert int((seen > 0).sum()) >= n // 2, f"card {card} is seen by few cameras: {seen.tolist()}"


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_a_card_shows_its_photo_upright_and_unmirrored_from_both_sides(side):
    """A camera facing the mixed layout's large card sees its photo (correlation with the
    photo itself), the right way round: better than against the photo mirrored or upside down."""
    from skimage.transform import resize

    from lang_splat_vdb.synthetic import render_views

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        scene = make_scene("ci", 0, n_gaussians=20_000)
        card = max((o for o in scene.objects if o.shape == "card"), key=lambda o: float(o.size[0] * o.size[2]))
        normal = np.array([math.sin(card.yaw), -math.cos(card.yaw), 0.0])  # the front face's normal
        centre = card.center.double().numpy()
        eye = centre + side * 1.6 * normal
        cams = Cameras.look_at(eye[None], centre, width=96, height=72, fov_x_deg=55)
        rgb, _, inst = render_views(scene, cameras=cams)
    finally:
        torch.set_num_threads(threads)
    rows, cols = np.nonzero(inst[0].numpy() == scene.objects.index(card) + 1)
    crop = rgb[0].numpy()[rows.min() + 1 : rows.max(), cols.min() + 1 : cols.max()].mean(2)
    photo = concept_image(card.label).astype(np.float64).mean(2)
    photo = resize(photo, crop.shape, anti_aliasing=True)

    def corr(a, b):
        return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])

    upright = corr(crop, photo)
    assert upright > 0.7
    assert upright > corr(crop, photo[:, ::-1]) + 0.1 and upright > corr(crop, photo[::-1]) + 0.1


def test_lsvdb_synth_command_writes_a_loadable_dataset(tmp_path, capsys):
    import argparse

    from lang_splat_vdb.synthetic import add_synth_arguments, main_synth

    parser = argparse.ArgumentParser()
    add_synth_arguments(parser)
    args = parser.parse_args([str(tmp_path / "d"), "--preset", "ci", "--seed", "2", "--layout", "duplicates",
                              "--no-render"])  # fmt: skip
    assert main_synth(args) == 0
    assert "Gaussians" in capsys.readouterr().out
    scene = load_scene(tmp_path / "d")
    assert scene.meta["layout"] == "duplicates" and scene.meta["rendered"] is False
    assert [o.label for o in scene.objects] == [o.label for o in make_scene("ci", 2, layout="duplicates").objects]


def test_load_scene_names_what_is_missing(tmp_path):
    with pytest.raises(ValueError, match="no ground_truth.json"):
        load_scene(tmp_path)
