"""A mapped run end to end: embed a synthetic scene, open it, ask for things, check where
they are against the scene's ground truth."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import torch

from lang_splat_vdb import synthetic
from lang_splat_vdb.export import transform_gaussians
from lang_splat_vdb.gaussians import Gaussians
from lang_splat_vdb.scene import (
    EmbedConfig,
    Object,
    RunError,
    Scene,
    embed_ply,
    read_run_info,
)
from lang_splat_vdb.reconstruct import DataparserTransform, apply_map
from lang_splat_vdb.store import StoreError


def inside(point, truth, margin=0.0) -> bool:
    p = np.asarray(point)
    return bool(np.all(p >= truth.box_min.numpy() - margin) and np.all(p <= truth.box_max.numpy() + margin))


@pytest.fixture(scope="module")
def ci(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("scene")
    scene = synthetic.make_scene("ci", 0)
    data = synthetic.write_scene(scene, root / "data", render=True)
    return scene, data, root


@pytest.fixture(scope="module")
def oracle_run(ci):
    """The ci scene mapped with oracle semantics (ground-truth masks, one vector per concept),
    which checks contributors, lifting, store and localization without any model."""
    scene, data, root = ci
    run = embed_ply(data / "scene.ply", data, root / "run", EmbedConfig(semantics="oracle", progress=False))
    return scene, data, run


def test_the_cat_is_where_the_ground_truth_says(oracle_run):
    truth, _, run = oracle_run
    cat = truth.objects[truth.instances("cat")[0]]
    with Scene.open(run) as scene:
        objects = scene.query("cat")
        assert objects and isinstance(objects[0], Object)
        best = objects[0]
        assert best.label == "cat" and best.query == "cat" and best.frame == "capture" and best.index == 0
        assert inside(best.centroid, cat)
        assert np.linalg.norm(best.centroid - cat.center.numpy()) < 0.1  # metres
        assert np.all(best.aabb_min <= cat.center.numpy()) and np.all(cat.center.numpy() <= best.aabb_max)
        # Its Gaussians are the cat's (ids of the scene, not of the store): all of them, plus
        # floor Gaussians at its foot that the 64x48 renders blend with it.
        # Edge Gaussians seen as much against the floor as on the card take a mixed vector
        # (background pixels have their own mask) and may fall under the threshold.
        assert np.isin(cat.member_ids.numpy(), best.member_ids).mean() > 0.8
        assert np.isin(best.member_ids, cat.member_ids.numpy()).mean() > 0.5
        d = best.to_dict()
        assert d["label"] == "cat" and len(d["member_ids"]) == best.n_gaussians
        json.dumps(d)


def test_two_instances_of_a_concept_are_two_objects(oracle_run):
    truth, _, run = oracle_run
    cells = [truth.objects[k] for k in truth.instances("cells")]
    with Scene.open(run) as scene:
        objects = scene.query("cells")
    big = [o for o in objects if o.n_gaussians >= 100]
    assert len(big) == 2
    for t in cells:
        assert sum(inside(o.centroid, t) for o in big) == 1


def test_several_phrases_in_one_query_are_labelled_and_ranked(oracle_run):
    truth, _, run = oracle_run
    with Scene.open(run) as scene:
        answer = scene.answer("cat; moon")
        assert set(answer.matches) == {"cat", "moon"}
        labels = {o.label for o in answer.objects}
        assert labels == {"cat", "moon"}
        totals = [o.total_score for o in answer.objects]
        assert totals == sorted(totals, reverse=True) and [o.index for o in answer.objects] == list(range(len(totals)))
        moon = truth.objects[truth.instances("moon")[0]]
        assert inside(next(o for o in answer.objects if o.label == "moon").centroid, moon)
        assert set(answer.timings_ms) == {"text_embedding", "search", "localize", "total"}
        # A limit keeps the best Gaussians of each phrase.
        limited = scene.answer("cat; moon", limit=30)
        assert all(len(ids) <= 30 for ids, _ in limited.matches.values())
        # Relevancy mode answers too (oracle negatives are random directions).
        rel = scene.query("cat", mode="relevancy", threshold=0.9)
        cat = truth.objects[truth.instances("cat")[0]]
        assert rel and inside(rel[0].centroid, cat) and 0.9 <= rel[0].mean_score <= 1.0


def test_a_scene_stored_in_the_training_frame_answers_in_the_capture_frame(oracle_run, tmp_path):
    """The same scene given as a PLY in nerfstudio's training frame (as ns-export writes it):
    the answers in the capture frame are the same, and the training frame is on request."""
    truth, data, run = oracle_run
    angle = np.deg2rad(35.0)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]) @ np.diag([1, -1, -1])
    transform = np.concatenate([rot, [[0.4], [-0.2], [0.1]]], axis=1)
    (tmp_path / "dataparser_transforms.json").write_text(json.dumps({"transform": transform.tolist(), "scale": 0.37}))
    ctt = DataparserTransform(transform, 0.37).capture_to_training
    g = Gaussians.read_ply(data / "scene.ply")
    transform_gaussians(g, ctt).write_ply(tmp_path / "training.ply")
    run_t = embed_ply(tmp_path / "training.ply", data, tmp_path / "run_t", EmbedConfig(semantics="oracle", progress=False),
                      ply_frame="training", dataparser_transforms=tmp_path / "dataparser_transforms.json")
    assert read_run_info(run_t)["frames"]["model"] == "training"
    with Scene.open(run) as a, Scene.open(run_t) as b:
        np.testing.assert_allclose(b.xyz, a.xyz, atol=1e-5)
        oa, ob = a.query("moon")[0], b.query("moon")[0]
        np.testing.assert_allclose(ob.centroid, oa.centroid, atol=2e-3)
        assert abs(ob.n_gaussians - oa.n_gaussians) <= 0.02 * oa.n_gaussians
        ot = b.query("moon", frame="training")[0]
        assert ot.frame == "training"
        # Localized in that frame (its voxel grid is rotated, so specks may fall differently).
        np.testing.assert_allclose(ot.centroid, apply_map(ctt, ob.centroid[None])[0], atol=0.01 * 0.37)  # 1 cm
        assert np.isin(ot.member_ids, ob.member_ids).mean() > 0.95
        # Axis-aligned extents change with the frame's rotation; the oriented box's do not.
        np.testing.assert_allclose(np.sort(ot.obb_half_extents)[1:], 0.37 * np.sort(ob.obb_half_extents)[1:], rtol=0.2)
        with pytest.raises(ValueError, match="no training frame"):
            a.query("moon", frame="training")


def test_a_second_process_reads_the_store_while_another_owns_it(oracle_run):
    _, _, run = oracle_run
    with Scene.open(run) as owner:
        assert not owner.read_only
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Scene.open(run) as reader:  # Qdrant Edge refuses a second handle: the IVF files serve it
                assert reader.read_only
                a, b = owner.answer("cat; cells"), reader.answer("cat; cells")
                for k in a.matches:
                    np.testing.assert_array_equal(np.sort(a.matches[k][0]), np.sort(b.matches[k][0]))
            with pytest.raises(StoreError, match="another process"):
                Scene.open(run, read_only=False)


def test_bad_runs_and_bad_queries_say_what_to_do(oracle_run, tmp_path):
    _, _, run = oracle_run
    with pytest.raises(RunError, match="does not exist"):
        Scene.open(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunError, match="lsvdb embed"):
        Scene.open(tmp_path / "empty")
    # A store whose population did not finish (an embedding still running, or killed).
    half = tmp_path / "half"
    shutil.copytree(run, half)
    man = json.loads((half / "store" / "manifest.json").read_text())
    man["population"]["complete"] = False
    (half / "store" / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(StoreError, match="still being populated"):
        Scene.open(half)
    with Scene.open(run) as scene:
        for kwargs, what in [({"text": ""}, "empty"), ({"text": "cat", "threshold": 1.5}, "threshold"),
                             ({"text": "cat", "limit": 0}, "limit"), ({"text": "cat", "limit": 10**9}, "limit"),
                             ({"text": "cat", "mode": "fuzzy"}, "mode"), ({"text": "x" * 10_000}, "characters")]:
            with pytest.raises(ValueError, match=what):
                scene.answer(**kwargs)
    with pytest.raises(ValueError, match="closed"):
        scene.query("cat")


@pytest.mark.slow
def test_tiny_clip_and_fallback_masks_find_the_cat(tmp_path):
    """The real mapping path: Felzenszwalb masks + the project's tiny CLIP on the renders of
    the "small" scene (24 views of 256x192), then plain text queries at the tiny model's
    default threshold. About a minute on one core."""
    from lang_splat_vdb.encode import TINY_CLIP_CHECKPOINT, TINY_CLIP_MODEL, tiny_clip_config
    from lang_splat_vdb.masks import FelzenszwalbMasksConfig
    from lang_splat_vdb.query import DEFAULT_COSINE_THRESHOLDS

    assert TINY_CLIP_MODEL in DEFAULT_COSINE_THRESHOLDS  # renamed model: calibrate its threshold
    if not TINY_CLIP_CHECKPOINT.is_file():
        pytest.skip(f"the tiny CLIP checkpoint {TINY_CLIP_CHECKPOINT} is not there yet (scripts/train_tiny_clip.py)")
    torch.set_num_threads(1)
    truth = synthetic.make_scene("small", 0)
    data = synthetic.write_scene(truth, tmp_path / "data", render=True)
    cfg = EmbedConfig(masks=FelzenszwalbMasksConfig(), encoder=tiny_clip_config(device="cpu"), device="cpu", progress=False)
    run = embed_ply(data / "scene.ply", data, tmp_path / "run", cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with Scene.open(run, device="cpu") as scene:
            assert scene.threshold_for("cosine") == DEFAULT_COSINE_THRESHOLDS[TINY_CLIP_MODEL]
            # The three concepts the tiny model finds at its default threshold (query.py).
            for label in ("cat", "astronaut", "cells"):
                best = scene.query(label)[0]
                assert any(inside(best.centroid, truth.objects[i]) for i in truth.instances(label)), (label, best.centroid)


def test_embedding_again_while_the_run_is_served_is_refused(oracle_run):
    _, data, run = oracle_run
    with Scene.open(run) as served:
        with pytest.raises(RunError, match="open in another process"):
            embed_ply(data / "scene.ply", data, run, EmbedConfig(semantics="oracle", progress=False))
        assert served.query("cat")  # untouched
    assert read_run_info(run)["n_embedded"] > 0


def test_a_failed_embedding_leaves_the_earlier_run_whole(oracle_run, tmp_path):
    """Bad settings or data fail before the run folder changes: the earlier run still opens
    and answers, with its run file, scene and store."""
    _, data, run = oracle_run
    keep = tmp_path / "keep"
    shutil.copytree(run, keep)
    before = read_run_info(keep)
    for config in (EmbedConfig(semantics="oracle", contributors_k=0, progress=False),
                   EmbedConfig(semantics="oracle", min_labelled_share=2.0, progress=False),
                   EmbedConfig(semantics="masks", masks=None, progress=False)):  # SAM without a checkpoint
        with pytest.raises((ValueError, RunError)):
            embed_ply(data / "scene.ply", data, keep, config)
        assert read_run_info(keep) == before
    with Scene.open(keep) as scene:
        assert scene.query("cat")


def _dataset_copy(data, dest):
    shutil.copytree(data, dest)
    return dest, json.loads((dest / "transforms.json").read_text())


def test_a_damaged_first_image_is_skipped_like_any_other(oracle_run, tmp_path):
    _, data, _ = oracle_run
    d, meta = _dataset_copy(data, tmp_path / "data")
    (d / meta["frames"][0]["file_path"]).write_bytes(b"")  # zero bytes
    from lang_splat_vdb.encode import tiny_clip_config
    from lang_splat_vdb.masks import FelzenszwalbMasksConfig

    cfg = EmbedConfig(masks=FelzenszwalbMasksConfig(), encoder=tiny_clip_config(device="cpu"), device="cpu", progress=False)
    with pytest.warns(UserWarning, match="skipping unreadable image .*frame_00001"):
        run = embed_ply(d / "scene.ply", d, tmp_path / "run", cfg)
    info = read_run_info(run)
    assert info["n_embedded"] > 0 and info["mapping"]["images"]["unreadable"] == 1


def test_images_of_two_sizes_are_refused_before_the_2d_stage_naming_them(oracle_run, tmp_path):
    from PIL import Image

    _, data, _ = oracle_run
    d, meta = _dataset_copy(data, tmp_path / "data")
    odd = d / meta["frames"][0]["file_path"]
    with Image.open(odd) as im:
        im.resize((im.width * 2, im.height * 2)).save(odd)
    with pytest.raises(RunError, match=r"2 sizes .*1 \(e\.g\. .*frame_00001"):
        embed_ply(d / "scene.ply", d, tmp_path / "run", EmbedConfig(semantics="oracle", progress=False))
    assert not (tmp_path / "run" / "semantics2d").exists()


@pytest.mark.parametrize("text, what", [
    ('{"frames": [', "is not valid JSON"),
    ("[1, 2]", "holds a JSON list"),
    ('{"frames": [{"transform_matrix": []}]}', "frame 0 needs a 'file_path'"),
])
def test_a_malformed_transforms_json_is_named(oracle_run, tmp_path, text, what):
    _, data, _ = oracle_run
    d, _ = _dataset_copy(data, tmp_path / "data")
    (d / "transforms.json").write_text(text)
    with pytest.raises((RunError, ValueError), match=what) as e:
        embed_ply(d / "scene.ply", d, tmp_path / "run", EmbedConfig(semantics="oracle", progress=False))
    assert "transforms.json" in str(e.value)
