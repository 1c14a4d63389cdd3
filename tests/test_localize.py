"""Localize: objects from matched Gaussians, as a user of "where is the mug?" would check them."""

import json

import numpy as np
import pytest

from lang_splat_vdb.localize import (
    LocalizedObject,
    grid_components,
    localize,
    neighbourhood_radius,
)
from lang_splat_vdb.reconstruct import DataparserTransform


def blob(rng, n, centre, sigma):
    return rng.normal(size=(n, 3)) * sigma + np.asarray(centre, dtype=np.float64)


def uniform_box(rng, n, size):
    return (rng.random((n, 3)) - 0.5) * np.asarray(size)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def query(xyz, rng, lo=0.27, hi=0.33):
    """Scores and ids for matches, as the query stage hands them over."""
    n = len(xyz)
    return rng.uniform(lo, hi, n), rng.permutation(100_000)[:n]


def test_two_separated_blobs_give_two_objects_at_the_truth():
    rng = np.random.default_rng(0)
    mug, bowl = (0.5, 0.2, 0.8), (1.3, -0.4, 0.8)  # metres, 1 m apart
    xyz = np.concatenate([blob(rng, 800, mug, 0.03), blob(rng, 500, bowl, 0.04)])
    scores, ids = query(xyz, rng)
    objs = localize(xyz, scores, ids)
    assert len(objs) == 2
    # The bigger match is the stronger evidence and comes first.
    assert objs[0].n_gaussians == 800 and objs[1].n_gaussians == 500
    np.testing.assert_allclose(objs[0].centroid, mug, atol=0.005)  # 5 mm
    np.testing.assert_allclose(objs[1].centroid, bowl, atol=0.005)
    assert set(objs[0].member_ids.tolist()) == set(ids[:800].tolist())
    assert set(objs[1].member_ids.tolist()) == set(ids[800:].tolist())
    for o in objs:
        assert np.all(o.aabb_min <= o.centroid) and np.all(o.centroid <= o.aabb_max)
        np.testing.assert_allclose(o.extent, o.aabb_max - o.aabb_min)
        assert o.mean_score == pytest.approx(np.mean(scores[np.isin(ids, o.member_ids)]))
        assert o.max_score <= 0.33 and o.total_score == pytest.approx(o.mean_score * o.n_gaussians)


@pytest.mark.parametrize("method", ["grid", "dbscan", "hdbscan"])
def test_every_density_method_finds_the_two_blobs(method):
    rng = np.random.default_rng(1)
    xyz = np.concatenate([blob(rng, 400, (0, 0, 0), 0.05), blob(rng, 300, (1, 0, 0), 0.05)])
    scores, ids = query(xyz, rng)
    objs = localize(xyz, scores, ids, method=method)
    assert len(objs) == 2
    centres = sorted(o.centroid[0] for o in objs)
    assert centres == pytest.approx([0.0, 1.0], abs=0.02)


def test_a_far_speck_below_min_points_is_dropped():
    rng = np.random.default_rng(2)
    xyz = np.concatenate([blob(rng, 600, (0, 0, 0), 0.05), blob(rng, 4, (3, 3, 0), 0.002)])
    scores, ids = query(xyz, rng)
    objs = localize(xyz, scores, ids, min_points=10)
    assert len(objs) == 1 and objs[0].n_gaussians == 600
    np.testing.assert_allclose(objs[0].centroid, 0.0, atol=0.01)
    # With the bar lowered the speck is an object of its own, and the smallest.
    objs = localize(xyz, scores, ids, min_points=3)
    assert [o.n_gaussians for o in objs] == [600, 4]
    # min_extent drops it by size instead (it is ~1 cm across, the blob ~30 cm).
    objs = localize(xyz, scores, ids, min_points=3, min_extent=0.05)
    assert [o.n_gaussians for o in objs] == [600]


def test_two_instances_of_the_same_kind_are_two_objects():
    rng = np.random.default_rng(3)
    # Two identical mugs (cylinder surfaces, 8 cm wide, 10 cm tall) 40 cm apart on a table.
    theta = rng.random(1200) * 2 * np.pi
    mug = np.stack([0.04 * np.cos(theta), 0.04 * np.sin(theta), rng.random(1200) * 0.10], axis=1)
    left, right = mug[:600] + [0.0, 0.0, 0.75], mug[600:] + [0.4, 0.0, 0.75]
    xyz = np.concatenate([left, right])
    scores = np.r_[np.full(600, 0.30), np.full(600, 0.28)]  # the left one matches better
    ids = np.arange(1200)
    objs = localize(xyz, scores, ids)
    assert len(objs) == 2
    np.testing.assert_allclose(objs[0].centroid, [0.0, 0.0, 0.80], atol=0.01)
    np.testing.assert_allclose(objs[1].centroid, [0.4, 0.0, 0.80], atol=0.01)
    for o in objs:  # each is mug-sized: 8 x 8 x 10 cm, to 1 cm
        np.testing.assert_allclose(o.extent, [0.08, 0.08, 0.10], atol=0.01)


def test_kmeans_splits_touching_objects_into_the_count_asked_for():
    rng = np.random.default_rng(4)
    # Two blobs that touch: the density methods see one object.
    xyz = np.concatenate([blob(rng, 500, (0, 0, 0), 0.1), blob(rng, 500, (0.35, 0, 0), 0.1)])
    scores, ids = query(xyz, rng)
    assert len(localize(xyz, scores, ids)) == 1
    objs = localize(xyz, scores, ids, n_objects=2)
    assert len(objs) == 2
    assert sorted(o.centroid[0] for o in objs) == pytest.approx([0.0, 0.35], abs=0.03)


def test_kmeans_chooses_the_count_by_silhouette_within_a_range():
    rng = np.random.default_rng(5)
    centres = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    xyz = np.concatenate([blob(rng, 300, c, 0.05) for c in centres])
    scores, ids = query(xyz, rng)
    objs = localize(xyz, scores, ids, method="kmeans", n_objects=(2, 6))
    assert len(objs) == 3
    assert sorted(o.n_gaussians for o in objs) == [300, 300, 300]


def test_oriented_box_recovers_the_axes_of_a_rotated_elongated_object():
    rng = np.random.default_rng(6)
    size = np.array([1.0, 0.3, 0.1])  # a plank
    rot = random_rotation(rng)
    centre = np.array([2.0, -1.0, 0.5])
    xyz = uniform_box(rng, 5000, size) @ rot.T + centre
    scores, ids = query(xyz, rng)
    (obj,) = localize(xyz, scores, ids, trim=0.0)
    axes = obj.obb_axes
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-9)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    for c in range(3):  # each box axis is the plank's axis, up to sign
        assert abs(axes[:, c] @ rot[:, c]) > 0.999
    np.testing.assert_allclose(2 * obj.obb_half_extents, size, rtol=0.02)
    np.testing.assert_allclose(obj.obb_center, centre, atol=0.01)
    # Every point lies in the oriented box; the axis-aligned box of a tilted plank is larger.
    local = (xyz - obj.obb_center) @ axes
    assert np.all(np.abs(local) <= obj.obb_half_extents + 1e-9)
    assert np.prod(obj.extent) > 2 * np.prod(size)


def test_trimmed_boxes_ignore_a_few_floaters():
    rng = np.random.default_rng(7)
    xyz = np.concatenate([uniform_box(rng, 3000, (0.5, 0.5, 0.5)), [[0.0, 0.0, 0.6], [0.0, 0.0, 0.65]]])
    scores, ids = query(xyz, rng)
    (obj,) = localize(xyz, scores, ids, radius=0.3)  # one object, floaters included
    assert obj.n_gaussians == 3002
    assert obj.aabb_max[2] == pytest.approx(0.25, abs=0.01)
    (raw,) = localize(xyz, scores, ids, radius=0.3, trim=0.0)
    assert raw.aabb_max[2] == pytest.approx(0.65)


@pytest.mark.parametrize("n", [1, 2, 3, 10, 101, 2000])
def test_box_quantiles_are_numpys_bit_for_bit(n):
    """The boxes' per-column quantiles (computed on the columns as rows, for speed) are the
    values np.quantile gives, to the last bit, ties and one-point objects included; trim 0
    gives the columns' minima and maxima."""
    from lang_splat_vdb.localize import _column_range

    rng = np.random.default_rng(n)
    a = rng.standard_normal((n, 6))
    a[: n // 3, 2] = 0.5  # ties
    for trim in (0.0025, 0.01, 0.05, 0.3, 0.5):
        lo, hi = _column_range(a, trim)
        want_lo, want_hi = np.quantile(a, (trim, 1.0 - trim), axis=0)
        np.testing.assert_array_equal(lo, want_lo)
        np.testing.assert_array_equal(hi, want_hi)
    lo, hi = _column_range(a, 0.0)
    np.testing.assert_array_equal(lo, a.min(axis=0))
    np.testing.assert_array_equal(hi, a.max(axis=0))


@pytest.mark.parametrize("n_labels", [5, 40_000])
def test_groups_hold_each_labels_points_in_input_order(n_labels):
    """Few labels take a 16-bit radix sort, more than 32k the 64-bit one: either way, one
    group per label with at least min_points points, in label order, each in input order."""
    from lang_splat_vdb.localize import _groups

    labels = np.random.default_rng(0).integers(-1, n_labels, 3 * n_labels)
    got = _groups(labels, min_points=3)
    sizes = np.bincount(labels[labels >= 0], minlength=n_labels)
    kept = np.flatnonzero(sizes >= 3)
    assert len(got) == len(kept) > 0
    for label in (0, len(kept) // 2, len(kept) - 1):
        np.testing.assert_array_equal(got[label], np.flatnonzero(labels == kept[label]))


def test_centroid_is_weighted_by_score_and_opacity():
    rng = np.random.default_rng(8)
    xyz = np.concatenate([blob(rng, 200, (0, 0, 0), 0.01), blob(rng, 200, (0.05, 0, 0), 0.01)])
    scores = np.full(400, 0.3)
    weights = np.r_[np.full(200, 0.9), np.full(200, 0.1)]  # the left half is nearly opaque
    (obj,) = localize(xyz, scores, np.arange(400), weights)
    expected = (weights[:, None] * xyz).sum(0) / weights.sum()
    np.testing.assert_allclose(obj.centroid, expected, atol=1e-12)
    assert obj.total_score == pytest.approx(float(scores @ weights))


def test_grid_components_match_a_dense_labelling():
    ndimage = pytest.importorskip("scipy.ndimage")
    rng = np.random.default_rng(9)
    xyz = rng.random((3000, 3)) * [3.0, 2.0, 1.0]  # ~5% of voxels occupied: many components
    radius = 0.045
    labels = grid_components(xyz, radius)
    # Reference: label the dense occupancy grid with 26-connectivity.
    cell = np.floor((xyz - xyz.min(0)) / radius).astype(int)
    occupied = np.zeros(cell.max(0) + 1, dtype=bool)
    occupied[tuple(cell.T)] = True
    dense, n = ndimage.label(occupied, structure=np.ones((3, 3, 3)))
    ref = dense[tuple(cell.T)]
    assert labels.max() + 1 == n > 10
    # Same partition: the label pairs map one to one.
    pairs = np.unique(np.stack([labels, ref], 1), axis=0)
    assert len(pairs) == n
    # And points closer than the radius always share an object.
    from scipy.spatial import cKDTree

    i, j = cKDTree(xyz).query_pairs(radius * 0.999, output_type="ndarray").T
    assert np.all(labels[i] == labels[j])


def test_derived_radius_follows_the_scale_of_the_scene():
    rng = np.random.default_rng(10)
    xyz = np.concatenate([blob(rng, 500, (0, 0, 0), 0.05), blob(rng, 500, (1, 0, 0), 0.05)])
    r = neighbourhood_radius(xyz)
    assert neighbourhood_radius(xyz * 0.01) == pytest.approx(r * 0.01)
    scores, ids = query(xyz, rng)
    a = localize(xyz, scores, ids)
    b = localize(xyz * 100.0, scores, ids)  # the same scene in centimetres
    assert [o.n_gaussians for o in a] == [o.n_gaussians for o in b]
    np.testing.assert_allclose(b[0].extent, 100 * a[0].extent, rtol=1e-9)


def test_the_same_matches_in_another_order_give_the_same_objects():
    """Matches arrive sorted by score, and scores that round differently (another CPU, a
    shared search) reorder them: the derived radius, so the objects, depend on the points
    only. Many points (above the radius's 512-point subset) in loose blobs with specks near
    min_points, where a few per cent of radius decide which specks survive."""
    rng = np.random.default_rng(14)
    xyz = np.concatenate([blob(rng, 4000, (0, 0, 0), 0.1), blob(rng, 3000, (1, 0, 0), 0.2)]
                         + [blob(rng, 12, c, 0.03) for c in rng.uniform(-1.5, 2.5, (20, 3))])
    scores, ids = query(xyz, rng)
    order = rng.permutation(len(xyz))
    assert neighbourhood_radius(xyz[order], ids[order]) == neighbourhood_radius(xyz, ids)
    a = localize(xyz, scores, ids)
    b = localize(xyz[order], scores[order], ids[order])
    assert len(a) == len(b) > 2
    for oa, ob in zip(a, b):
        assert set(oa.member_ids.tolist()) == set(ob.member_ids.tolist())
        np.testing.assert_allclose(ob.centroid, oa.centroid, rtol=0, atol=1e-12)


def test_boxes_are_computed_in_the_capture_frame_with_capture_units():
    rng = np.random.default_rng(13)
    transform = np.c_[random_rotation(rng), [0.3, -0.2, 0.1]]
    scale = 0.25  # a scene 4 m across fits the unit box
    size = np.array([0.4, 0.2, 0.1])
    capture = uniform_box(rng, 5000, size) + [1.0, 2.0, 0.5]
    frames = DataparserTransform(transform, scale)
    train = frames.to_training(capture)
    scores, ids = query(capture, rng)
    (obj,) = localize(frames.to_capture(train), scores, ids, trim=0.0)
    # The capture-frame AABB is the object's, in metres; the training-frame AABB is not.
    np.testing.assert_allclose(obj.extent, size, rtol=0.02)
    # PCA axes of a sample tilt by a degree or so, which widens the oriented box a little.
    np.testing.assert_allclose(np.sort(2 * obj.obb_half_extents), np.sort(size), rtol=0.05)
    (in_train,) = localize(train, scores, ids, trim=0.0)
    assert not np.allclose(in_train.extent, size * scale, rtol=0.1)  # rotated: not this box
    # Same members, so the same oriented box, scaled by the dataparser's scale.
    np.testing.assert_allclose(in_train.obb_half_extents, obj.obb_half_extents * scale, rtol=1e-6)


def test_empty_matches_give_no_objects():
    empty = np.zeros((0, 3))
    assert localize(empty, np.zeros(0), np.zeros(0, dtype=np.int64)) == []
    assert localize(empty, np.zeros(0), np.zeros(0, dtype=np.int64), n_objects=3) == []
    assert localize(empty, [], []) == []


def test_objects_serialise_to_json():
    rng = np.random.default_rng(14)
    xyz = blob(rng, 100, (0, 0, 0), 0.05)
    scores, ids = query(xyz, rng)
    (obj,) = localize(xyz, scores, ids)
    assert isinstance(obj, LocalizedObject)
    out = json.loads(json.dumps(obj.to_dict()))
    assert out["n_gaussians"] == 100 and sorted(out["member_ids"]) == sorted(ids.tolist())
    assert "member_ids" not in obj.to_dict(with_members=False)
    assert (obj.width, obj.height, obj.depth) == tuple(obj.extent)


def test_torch_tensors_are_accepted():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(15)
    xyz = blob(rng, 100, (0, 0, 0), 0.05)
    (obj,) = localize(torch.from_numpy(xyz).float(), torch.full((100,), 0.3), torch.arange(100))
    assert obj.n_gaussians == 100


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(xyz=np.zeros((5, 2))), r"\[M, 3\].*\(5, 2\)"),
        (dict(scores=np.zeros(4)), r"scores must be \[M\] = \[5\].*\(4,\)"),
        (dict(ids=np.zeros((5, 1), dtype=int)), r"ids must be \[M\]"),
        (dict(ids=np.zeros(5)), r"integer Gaussian ids.*float64"),
        (dict(xyz=np.array([[0, 0, 0]] * 4 + [[np.nan, 0, 0]])), r"NaN or inf.*row 4"),
        (dict(scores=np.array([0.3, np.inf, 0.3, 0.3, 0.3])), r"scores must be finite.*index 1"),
        (dict(weights=np.array([1.0, 1.0, -0.5, 1.0, 1.0])), r"weights must be finite and >= 0.*-0.5"),
        (dict(weights=np.ones(3)), r"weights must be \[M\] = \[5\]"),
        (dict(method="optics"), r"method must be.*'optics'"),
        (dict(method="kmeans"), r"k-means needs n_objects.*None"),
        (dict(n_objects=(1, 4)), r"2 <= lo <= hi"),
        (dict(method="grid", n_objects=2), r"n_objects=2 is for k-means"),
        (dict(radius=0.0), r"radius must be a positive length"),
        (dict(radius=float("nan")), r"radius must be a positive length"),
        (dict(min_points=0), r"min_points must be an integer >= 1"),
        (dict(trim=0.5), r"trim must be in \[0, 0.5\)"),
        (dict(sort_by="size"), r"sort_by must be"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(kwargs, message):
    args = dict(xyz=np.random.default_rng(0).random((5, 3)), scores=np.full(5, 0.3), ids=np.arange(5))
    args.update(kwargs)
    xyz, scores, ids = args.pop("xyz"), args.pop("scores"), args.pop("ids")
    with pytest.raises(ValueError, match=message):
        localize(xyz, scores, ids, **args)
