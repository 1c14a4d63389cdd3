"""`lsvdb eval`: the metrics on hand-made cases, and the benchmark end to end on tiny scenes."""

from __future__ import annotations

import argparse
import json
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from lang_splat_vdb.evaluate import (
    EVAL_PRESETS,
    VARIANTS,
    add_eval_arguments,
    box_iou,
    inside_box,
    main_eval,
    matched_box_ious,
    score_query,
    set_iou,
    summarize,
    widen_box,
)


def truth(box_min, box_max, members):
    return SimpleNamespace(box_min=np.array(box_min, float), box_max=np.array(box_max, float),
                           member_ids=np.array(members))


def found(centroid, half=0.1):
    c = np.array(centroid, float)
    return SimpleNamespace(centroid=c, aabb_min=c - half, aabb_max=c + half)


# ----------------------------------------------------------------------------- metrics


def test_a_centroid_is_inside_a_box_up_to_its_faces_and_the_margin():
    lo, hi = [0, 0, 0], [1, 1, 1]
    pts = [[0.5, 0.5, 0.5], [1.0, 0.0, 0.5], [1.04, 0.5, 0.5], [1.2, 0.5, 0.5], [0.5, 0.5, -0.01]]
    assert inside_box(pts, lo, hi).tolist() == [True, True, False, False, False]
    assert inside_box(pts, lo, hi, margin=0.05).tolist() == [True, True, True, False, True]


def test_iou_of_known_boxes():
    unit = ([0, 0, 0], [1, 1, 1])
    assert box_iou(*unit, *unit) == pytest.approx(1.0)
    assert box_iou(*unit, [2, 2, 2], [3, 3, 3]) == 0.0
    assert box_iou(*unit, [1, 0, 0], [2, 1, 1]) == 0.0  # touching faces share no volume
    assert box_iou(*unit, [0.5, 0, 0], [1.5, 1, 1]) == pytest.approx(0.5 / 1.5)
    assert box_iou([0, 0, 0], [2, 2, 2], *unit) == pytest.approx(1 / 8)
    with pytest.raises(ValueError, match="below min"):
        box_iou([1, 0, 0], [0, 1, 1], *unit)


def test_a_thin_card_is_widened_about_its_middle_before_the_iou():
    lo, hi = widen_box([0, 0.495, 0], [1, 0.505, 1], 0.1)
    assert np.allclose(lo, [0, 0.45, 0]) and np.allclose(hi, [1, 0.55, 1])
    # Two boxes of the same card, 6 mm apart across its 1 cm thickness: no overlap as they
    # are, most of it once both are 10 cm thick.
    a, b = ([0, 0.495, 0], [1, 0.505, 1]), ([0, 0.511, 0], [1, 0.521, 1])
    assert box_iou(*a, *b) == 0.0
    assert box_iou(*widen_box(*a, 0.1), *widen_box(*b, 0.1)) == pytest.approx(0.084 / 0.116)


def test_boxes_are_matched_one_to_one():
    t = [([0, 0, 0], [1, 1, 1]), ([5, 0, 0], [6, 1, 1])]
    p = [([5, 0, 0], [6, 1, 1]), ([0, 0, 0], [1, 1, 0.5])]  # the second truth's box comes first
    assert matched_box_ious(p, t).tolist() == pytest.approx([0.5, 1.0])
    # One box between two truths is matched to one of them only; the other scores 0.
    one = matched_box_ious([([0, 0, 0], [1, 1, 1])], t)
    assert sorted(one.tolist()) == pytest.approx([0.0, 1.0])
    assert matched_box_ious([], t).tolist() == [0.0, 0.0]


def test_iou_of_known_gaussian_sets():
    assert set_iou([1, 2, 3], [2, 3, 4]) == pytest.approx(0.5)
    assert set_iou([1, 1, 2, 2], [1, 2]) == 1.0  # repeats are ignored
    assert set_iou([], [1, 2]) == 0.0
    assert set_iou([], []) == 0.0


def test_two_cats_must_be_two_objects():
    cats = [truth([0, 0, 0], [1, 1, 1], [0, 1, 2, 3]), truth([3, 0, 0], [4, 1, 1], [4, 5, 6, 7])]
    two = score_query([found([0.5, 0.5, 0.5]), found([3.5, 0.5, 0.5])], [0, 1, 2, 3, 4, 5, 6, 7], cats)
    assert two["hits"] == [True, True] and two["count_ok"] and two["top1"]
    assert two["selection_iou"] == 1.0 and two["n_inside"] == 2
    # One merged object between the two: its centroid lies in neither box.
    merged = score_query([found([2.0, 0.5, 0.5], half=2.0)], [0, 1, 2, 3, 4, 5, 6, 7], cats)
    assert merged["hits"] == [False, False] and not merged["count_ok"] and not merged["top1"]
    assert merged["n_inside"] == 0
    # One cat found plus a stray object: two objects for two cats counts right, one cat is missed.
    extra = score_query([found([0.5, 0.5, 0.5]), found([9, 9, 9])], [0, 1, 2, 3, 50], cats)
    assert extra["hits"] == [True, False] and extra["count_ok"] and extra["top1"]
    assert extra["selection_iou"] == pytest.approx(4 / 9)
    # The best object is the stray one: top-1 misses though a cat is hit.
    assert not score_query([found([9, 9, 9]), found([0.5, 0.5, 0.5])], [], cats)["top1"]


def test_summaries_average_over_objects_queries_and_absent_queries():
    cats = [truth([0, 0, 0], [1, 1, 1], [0, 1]), truth([3, 0, 0], [4, 1, 1], [2, 3])]
    moon = [truth([0, 3, 0], [1, 4, 1], [10, 11])]
    qs = [
        dict(score_query([found([0.5, 0.5, 0.5])], [0, 1], cats), latency_ms=2.0),          # 1 of 2 cats
        dict(score_query([found([0.5, 3.5, 0.5])], [10, 11], moon), latency_ms=4.0),         # the moon
        dict(score_query([], [], []), latency_ms=1.0),                                       # absent: clean
        dict(score_query([found([7, 7, 7])], [99], []), latency_ms=3.0),                     # absent: not clean
    ]
    s = summarize(qs)
    assert s["n_queries"] == 2 and s["n_truth_objects"] == 3 and s["n_absent_queries"] == 2
    assert s["loc_acc"] == pytest.approx(2 / 3)  # over ground-truth objects
    assert s["top1_acc"] == 1.0 and s["count_acc"] == 0.5  # over queries
    assert s["sel_miou"] == pytest.approx((0.5 + 1.0) / 2) and s["sel_macc25"] == 1.0
    assert s["precision"] == 1.0 and s["absent_clean"] == 0.5
    assert s["latency_p50_ms"] == pytest.approx(2.5)
    empty = summarize([])
    assert empty["loc_acc"] is None and empty["absent_clean"] is None


# ----------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def ci_eval(tmp_path_factory):
    """`lsvdb eval --preset ci`: 2 tiny scenes, the defaults, relevancy and the oracle."""
    out = tmp_path_factory.mktemp("eval")
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    threads = torch.get_num_threads()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main_eval(parser.parse_args(["--out", str(out), "--preset", "ci", "--quiet"])) == 0
    torch.set_num_threads(threads)
    return out, json.loads((out / "results.json").read_text())


def test_the_oracle_scores_perfectly_on_a_simple_scene(ci_eval):
    """Ground-truth masks on a scene whose objects stand apart: every object is found where
    it is, once, and nothing is found for concepts that are not there."""
    _, results = ci_eval
    scene = next(s for s in results["scenes"] if s["layout"] == "periphery")
    oracle = scene["variants"]["oracle"]["summary"]
    assert oracle["n_truth_objects"] == len(scene["objects"]) >= 4
    assert oracle["loc_acc"] == 1.0 and oracle["loc_acc_strict"] == 1.0
    assert oracle["top1_acc"] == 1.0 and oracle["count_acc"] == 1.0 and oracle["precision"] == 1.0
    assert oracle["absent_clean"] == 1.0 and oracle["n_absent_queries"] >= 5
    assert oracle["box_miou"] > 0.7 and oracle["sel_miou"] > 0.5


def test_eval_writes_results_tables_and_figures(ci_eval):
    out, results = ci_eval
    for name in ("results.json", "results.md", "figure7.png", "variants.png", "mapping_time.png", "latency_vs_size.png"):
        assert (out / name).stat().st_size > 0, name
    assert set(results["overall"]) == set(EVAL_PRESETS["ci"].variants)
    assert [s["layout"] for s in results["scenes"]] == [layout for layout, _ in EVAL_PRESETS["ci"].scenes]
    # Overall numbers are the scenes' queries pooled, and every concept present was asked.
    for name, overall in results["overall"].items():
        pooled = [q for s in results["scenes"] for q in s["variants"][name]["queries"]]
        assert overall == pytest.approx(summarize(pooled), abs=1e-3)  # results.json rounds to 1e-4
        for s in results["scenes"]:
            asked = {q["label"] for q in s["variants"][name]["queries"] if q["n_truth"]}
            assert asked == {o["label"] for o in s["objects"]}
    # The oracle is the upper bound of the tiny model's masks on every score.
    o, m = results["overall"]["oracle"], results["overall"]["masks"]
    assert o["loc_acc"] > m["loc_acc"] and o["sel_miou"] > m["sel_miou"]
    # Mapping seconds per stage, with masks and CLIP apart.
    secs = results["scenes"][0]["mapping_seconds"]["masks-default-masked"]
    assert {"masks", "encode", "semantics2d", "lift", "store"} <= set(secs) and secs["masks"] > 0
    table = (out / "results.md").read_text()
    assert "| variant | loc. acc." in table and VARIANTS["oracle"].description in table


def test_unknown_variants_and_scenes_say_what_exists(tmp_path):
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    with pytest.raises(ValueError, match="masks-3-levels"):
        main_eval(parser.parse_args(["--out", str(tmp_path), "--preset", "ci", "--variants", "sam", "--quiet"]))
    with pytest.raises(ValueError, match="occlusion"):
        main_eval(parser.parse_args(["--out", str(tmp_path), "--preset", "ci", "--scenes", "kitchen:0", "--quiet"]))
    with pytest.raises(ValueError, match="LAYOUT:SEED"):
        main_eval(parser.parse_args(["--out", str(tmp_path), "--preset", "ci", "--scenes", "mixed:x", "--quiet"]))
    with pytest.raises(ValueError, match="FelzenszwalbMasksConfig.scale=-5.0"):
        main_eval(parser.parse_args(["--out", str(tmp_path), "--preset", "ci", "--felzenszwalb-scale", "-5", "--quiet"]))


def test_lsvdb_eval_runs_the_lerf_ovs_protocols_when_given_a_label_folder(tmp_path, capsys):
    from lang_splat_vdb.cli import main

    rc = main(["eval", "--lerf-ovs", str(tmp_path / "label" / "teatime"), "--run", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2 and "label folder" in err and "teatime" in err


def test_uncovered_pixels_leak_objects_onto_the_floor_unless_the_labelled_share_is_kept(tmp_path):
    """SAM leaves pixels without a mask. With the oracle's background left unlabelled, floor
    Gaussians seen through an object's outline take the object's vector and stretch its box;
    keeping only Gaussians with half their weight on masked pixels (the default) stops it."""
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    threads = torch.get_num_threads()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main_eval(parser.parse_args(["--out", str(tmp_path), "--preset", "ci", "--quiet",
                                            "--variants", "oracle-uncovered-all,oracle-uncovered"])) == 0
    torch.set_num_threads(threads)
    overall = json.loads((tmp_path / "results.json").read_text())["overall"]
    leak, kept = overall["oracle-uncovered-all"], overall["oracle-uncovered"]
    assert kept["loc_acc"] == 1.0 and kept["precision"] == 1.0
    assert kept["box_miou"] > leak["box_miou"] + 0.1
    assert kept["count_acc"] > leak["count_acc"]
