"""Evaluation: a 3D localization benchmark on synthetic scenes with ground truth, and figures.

    lsvdb eval --out bench/results/eval                  # the README table (6 "small" scenes)
    lsvdb eval --out /tmp/eval --preset ci               # 2 tiny scenes, for CI
    lsvdb eval --out runs/eval --preset bench --device cuda   # ~1M Gaussians a scene (GPU)

Each scene comes from `lang_splat_vdb.synthetic` (one layout each: mixed, occlusion,
duplicates, sizes, periphery, random) and goes through the pipeline exactly as `lsvdb embed`
and `lsvdb query` run it (`scene.embed_ply`, then `Scene.answer`): masks -> CLIP -> contributors
+ lift -> Qdrant Edge -> query -> localize. Each concept present in a scene is queried by its
plain word ("cat"); every other concept the encoder knows is queried too, as an absent query.

Variants (`VARIANTS`), side by side:
    masks             the defaults: weight-free Felzenszwalb masks (one level), the object
                      masked on white, cosine threshold (or SAM + another CLIP, when given).
    masks-relevancy   the same run queried with LERF's relevancy.
    masks-box-crop    the mask's box crop padded square instead of the masked object.
    masks-3-levels    three mask levels (whole, part, subpart), one store each; per query
                      the level whose matches score highest answers (LangSplat's rule).
    oracle            ground-truth instance masks with one fixed vector per concept
                      (`lsvdb embed --semantics oracle`): no encoder, so it scores what
                      contributors, lifting, the store and localize can do at best.

Scores of one query q (`score_query`): its ground-truth objects G_q (the instances of its
label; box, member Gaussians), the answer's objects O_q (centroid, axis-aligned box) and
its matched Gaussians S_q. Coordinates are in the capture frame, metres.
    localization   a ground-truth object is hit when some object of O_q has its centroid
                   inside the object's box grown by HIT_MARGIN on every side. Accuracy is
                   over ground-truth objects. (A card is 1 cm thick: without a margin a
                   centroid 6 mm off its face is a miss. The JSON also has margin 0.)
    top-1          the best object's centroid lies in a grown box of q's label.
    count          |O_q| == |G_q| ("two cats give two objects").
    box IoU        axis-aligned 3D IoU after a one-to-one matching of O_q to G_q that
                   maximises the summed IoU; an unmatched ground-truth object counts 0.
                   Boxes thinner than MIN_BOX_EXTENT along an axis are widened to it about
                   their middle first (a 1 cm card's IoU otherwise measures nothing but
                   the thickness); the JSON also has the unwidened IoU.
    selection IoU  |S_q & M_q| / |S_q | M_q| with M_q the member Gaussians of G_q: the 3D
                   selection protocol of OpenGaussian and Dr. Splat. mIoU is its mean over
                   queries, mAcc@0.25 the share of queries with IoU >= 0.25.
    precision      the share of O_q whose centroid lies in a grown box of q's label.
    absent clean   the share of absent queries that return no object.

Outputs in --out: results.json (every query's scores, per scene, per concept, overall,
timings, settings, load averages; "work" is where the scenes and runs were, a temporary
folder unless --work or --keep-work), results.md (the tables) and PNG figures: figure7.png
(the paper's Figure 7: matched Gaussians sorted by cosine, shaded by n_obs, with the
threshold lines), variants.png, mapping_time.png (seconds per mapping stage) and
latency_vs_size.png (query latency against scene size, from bench/results/store_*.json and
this run's own queries), and renders/ (per concept of the first scene, the masks and oracle
answers drawn by `lang_splat_vdb.render.query_picture`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lang_splat_vdb import synthetic

HIT_MARGIN = 0.05
"""Metres added to every side of a ground-truth box before a centroid is tested against it."""
MIN_BOX_EXTENT = 0.10
"""Metres: boxes thinner than this along an axis are widened to it before the box IoU."""
SELECTION_ACC_IOU = 0.25
"""mAcc@0.25 of the 3D selection protocol (Dr. Splat's)."""


# ----------------------------------------------------------------------------- metrics


def inside_box(points, box_min, box_max, margin: float = 0.0) -> np.ndarray:
    """[M] bool: which points [M, 3] lie in the axis-aligned box [box_min - margin, box_max + margin]."""
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    lo = np.asarray(box_min, dtype=np.float64) - margin
    hi = np.asarray(box_max, dtype=np.float64) + margin
    return np.all((p >= lo) & (p <= hi), axis=1)


def widen_box(box_min, box_max, min_extent: float) -> tuple[np.ndarray, np.ndarray]:
    """The box with every side shorter than min_extent widened to it about its middle."""
    lo, hi = np.asarray(box_min, dtype=np.float64), np.asarray(box_max, dtype=np.float64)
    if np.any(hi < lo):
        raise ValueError(f"box has max {hi.tolist()} below min {lo.tolist()}; give (min, max) corners")
    mid, half = 0.5 * (lo + hi), 0.5 * np.maximum(hi - lo, min_extent)
    return mid - half, mid + half


def box_iou(a_min, a_max, b_min, b_max) -> float:
    """Intersection over union of two axis-aligned 3D boxes (corners [3] each); 0 for two
    empty boxes."""
    a_min, a_max = np.asarray(a_min, np.float64), np.asarray(a_max, np.float64)
    b_min, b_max = np.asarray(b_min, np.float64), np.asarray(b_max, np.float64)
    for lo, hi in ((a_min, a_max), (b_min, b_max)):
        if np.any(hi < lo):
            raise ValueError(f"box has max {hi.tolist()} below min {lo.tolist()}; give (min, max) corners")
    inter = np.prod(np.clip(np.minimum(a_max, b_max) - np.maximum(a_min, b_min), 0.0, None))
    union = np.prod(a_max - a_min) + np.prod(b_max - b_min) - inter
    return float(inter / union) if union > 0 else 0.0


def matched_box_ious(pred_boxes: Sequence, truth_boxes: Sequence) -> np.ndarray:
    """[G] IoU of each ground-truth box with the predicted box matched to it, one to one,
    maximising the summed IoU (Hungarian); 0 where no predicted box is left or none overlaps.

    pred_boxes, truth_boxes: sequences of (min [3], max [3]).
    """
    from scipy.optimize import linear_sum_assignment

    out = np.zeros(len(truth_boxes))
    if not len(pred_boxes) or not len(truth_boxes):
        return out
    iou = np.array([[box_iou(p[0], p[1], t[0], t[1]) for t in truth_boxes] for p in pred_boxes])
    rows, cols = linear_sum_assignment(-iou)
    out[cols] = iou[rows, cols]
    return out


def set_iou(selected, truth) -> float:
    """|S & T| / |S | T| of two sets of ids (arrays; repeats ignored); 0 when both are empty."""
    s, t = np.unique(np.asarray(selected, np.int64)), np.unique(np.asarray(truth, np.int64))
    union = np.union1d(s, t).size
    return float(np.intersect1d(s, t, assume_unique=True).size / union) if union else 0.0


def score_query(
    objects: Sequence,
    selected_ids,
    truths: Sequence,
    *,
    hit_margin: float = HIT_MARGIN,
    min_box_extent: float = MIN_BOX_EXTENT,
) -> dict:
    """The scores of one query against the ground truth of its label (module docstring).

    Args:
        objects: the answer's objects, best first; each with centroid [3], aabb_min [3],
            aabb_max [3] (e.g. `scene.Object`), capture frame.
        selected_ids: [S] Gaussian ids the query matched.
        truths: the ground-truth objects of the query's label; each with box_min [3],
            box_max [3], member_ids [M] (e.g. `synthetic.ObjectTruth`). Empty for an
            absent concept.
    Returns:
        a JSON-able dict: n_truth, n_objects, hits / hits_strict (per truth), top1, count_ok,
        box_iou / box_iou_strict (per truth), selection_iou, n_selected, n_truth_gaussians,
        n_inside (objects whose centroid is in a grown box of the label).
    """
    centroids = np.array([np.asarray(o.centroid, np.float64) for o in objects]).reshape(-1, 3)
    t_boxes = [(np.asarray(t.box_min, np.float64), np.asarray(t.box_max, np.float64)) for t in truths]
    p_boxes = [(np.asarray(o.aabb_min, np.float64), np.asarray(o.aabb_max, np.float64)) for o in objects]
    inside = np.zeros((len(objects), len(truths)), bool)
    inside_strict = np.zeros_like(inside)
    for j, (lo, hi) in enumerate(t_boxes):
        if len(objects):
            inside[:, j] = inside_box(centroids, lo, hi, hit_margin)
            inside_strict[:, j] = inside_box(centroids, lo, hi, 0.0)
    members = [np.asarray(t.member_ids, np.int64) for t in truths]
    truth_ids = np.concatenate(members) if members else np.zeros(0, np.int64)
    widen = [widen_box(lo, hi, min_box_extent) for lo, hi in p_boxes]
    t_widen = [widen_box(lo, hi, min_box_extent) for lo, hi in t_boxes]
    return {
        "n_truth": len(truths),
        "n_objects": len(objects),
        "hits": inside.any(axis=0).tolist(),
        "hits_strict": inside_strict.any(axis=0).tolist(),
        "top1": bool(len(objects) and inside[0].any()),
        "count_ok": len(objects) == len(truths),
        "box_iou": matched_box_ious(widen, t_widen).tolist(),
        "box_iou_strict": matched_box_ious(p_boxes, t_boxes).tolist(),
        "selection_iou": set_iou(selected_ids, truth_ids) if len(truths) else None,
        "n_selected": int(np.unique(np.asarray(selected_ids, np.int64)).size),
        "n_truth_gaussians": int(np.unique(truth_ids).size),
        "n_inside": int(inside.any(axis=1).sum()),
    }


def summarize(queries: Sequence[dict]) -> dict:
    """Aggregate `score_query` results: accuracies over ground-truth objects (localization,
    box IoU) or over queries (top-1, count, selection), precision over returned objects,
    absent queries apart. Metrics with nothing to average are None."""
    present = [q for q in queries if q["n_truth"] > 0]
    absent = [q for q in queries if q["n_truth"] == 0]

    def mean(values):
        values = list(values)
        return float(np.mean(values)) if values else None

    hits = [h for q in present for h in q["hits"]]
    returned = sum(q["n_objects"] for q in present)
    latencies = [q["latency_ms"] for q in queries if q.get("latency_ms") is not None]
    return {
        "n_queries": len(present),
        "n_truth_objects": len(hits),
        "loc_acc": mean(hits),
        "loc_acc_strict": mean(h for q in present for h in q["hits_strict"]),
        "top1_acc": mean(q["top1"] for q in present),
        "count_acc": mean(q["count_ok"] for q in present),
        "box_miou": mean(v for q in present for v in q["box_iou"]),
        "box_miou_strict": mean(v for q in present for v in q["box_iou_strict"]),
        "sel_miou": mean(q["selection_iou"] for q in present),
        "sel_macc25": mean(q["selection_iou"] >= SELECTION_ACC_IOU for q in present),
        "precision": (sum(q["n_inside"] for q in present) / returned) if returned else None,
        "n_absent_queries": len(absent),
        "absent_clean": mean(q["n_objects"] == 0 for q in absent),
        "latency_p50_ms": float(np.median(latencies)) if latencies else None,
    }


# ----------------------------------------------------------------------------- variants and presets


@dataclass(frozen=True)
class Variant:
    """One way of mapping and querying, as a row of the results.

    semantics: "masks" (a mask generator + the image encoder) or "oracle" (ground truth).
    levels: mask levels to compute; with several, one store per level, and each query is
        answered by the level whose matches score highest.
    crop: the encoder's crop, "masked" (object on white) or "box" (box crop padded square).
    mode: "cosine" or "relevancy" (LERF's).
    oracle_background: oracle only: pixels of no object get their own mask (False: left
        unlabelled, as SAM leaves what it finds no mask for).
    min_labelled_share: Gaussians with less of their weight on masked pixels are not stored.
    """

    name: str
    description: str
    semantics: str = "masks"
    levels: tuple = ("default",)
    crop: str = "masked"
    mode: str = "cosine"
    oracle_background: bool = True
    min_labelled_share: float = 0.5

    @property
    def mapping_key(self) -> str:
        """Variants with equal keys share their runs (they differ only in how they query)."""
        share = "" if self.min_labelled_share == 0.5 else f"-share{self.min_labelled_share:g}"
        if self.semantics == "oracle":
            return "oracle" + ("" if self.oracle_background else "-uncovered") + share
        return f"masks-{'-'.join(self.levels)}-{self.crop}" + share


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("masks", "masks, 1 level, masked crop, cosine (the defaults)"),
    Variant("masks-relevancy", "masks, 1 level, masked crop, LERF relevancy", mode="relevancy"),
    Variant("masks-box-crop", "masks, 1 level, box crop, cosine", crop="box"),
    Variant("masks-3-levels", "masks, 3 levels (whole/part/subpart), masked crop, cosine",
            levels=("whole", "part", "subpart")),
    Variant("oracle", "oracle: ground-truth masks, one vector per concept, cosine", semantics="oracle"),
    # Pixels no mask covers, as SAM leaves them: without and with the labelled-share filter.
    Variant("oracle-uncovered-all", "oracle, background unlabelled, every Gaussian a mask saw stored",
            semantics="oracle", oracle_background=False, min_labelled_share=0.0),
    Variant("oracle-uncovered", "oracle, background unlabelled, labelled share >= 0.5 (the default)",
            semantics="oracle", oracle_background=False),
)}


@dataclass(frozen=True)
class EvalPreset:
    """Scenes (synthetic preset; (layout, seed) pairs) and the variants to run on them."""

    scene_preset: str
    scenes: tuple
    variants: tuple
    description: str = ""


_ALL_LAYOUTS = tuple((layout, seed) for seed, layout in enumerate(synthetic.LAYOUTS))
EVAL_PRESETS: dict[str, EvalPreset] = {
    # periphery: objects apart on a sparse floor (the oracle finds each one); duplicates:
    # instances side by side (at this density the oracle merges two of them)
    "ci": EvalPreset("ci", (("periphery", 4), ("duplicates", 2)), ("masks", "masks-relevancy", "oracle"),
                     "2 scenes of ~5k Gaussians at 64x48, 8 views; the defaults, relevancy and the oracle"),
    "default": EvalPreset("small", _ALL_LAYOUTS, tuple(VARIANTS),
                          "6 scenes (one per layout) of ~30k Gaussians at 256x192, 24 views; every variant"),
    "bench": EvalPreset("bench", _ALL_LAYOUTS, tuple(VARIANTS),
                        "6 scenes of ~1M Gaussians at 1296x840, 180 views (a GPU machine); every variant"),
}


# ----------------------------------------------------------------------------- stage timing


class _TimedStage:
    """A built mask generator or encoder whose work is timed into `seconds[key]`.

    The mapping records masks + CLIP as one figure (`semantics2d`); timing the two calls
    where they happen splits it without running anything twice.
    """

    def __init__(self, inner, seconds: dict, key: str):
        self._inner, self._seconds, self._key = inner, seconds, key

    def _timed(self, fn, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self._seconds[self._key] = self._seconds.get(self._key, 0.0) + time.perf_counter() - t0

    def __call__(self, *args, **kwargs):  # a mask generator
        return self._timed(self._inner, *args, **kwargs)

    def encode_masks(self, *args, **kwargs):  # an encoder
        return self._timed(self._inner.encode_masks, *args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._inner, name)


class _TimedConfig:
    """A masks or encoder config that builds a `_TimedStage`; everything else (settings, so
    the cache key and the run's record) is the wrapped config's."""

    def __init__(self, inner, seconds: dict, key: str):
        self._inner, self._seconds, self._key = inner, seconds, key

    def setup(self):
        return _TimedStage(self._inner.setup(), self._seconds, self._key)

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._inner, name)


# ----------------------------------------------------------------------------- the benchmark


@dataclass
class EvalSettings:
    """What `evaluate` runs (the command line fills it)."""

    preset: str = "default"
    scenes: Optional[tuple] = None
    """(layout, seed) pairs instead of the preset's."""
    variants: Optional[tuple] = None
    """Variant names instead of the preset's."""
    device: str = "auto"
    contributors_k: int = 8
    sam_checkpoint: Optional[str] = None
    """SAM masks (vit_h) instead of the weight-free fallback."""
    felzenszwalb_scale: Optional[float] = None
    """The fallback segmenter's scale (None: FelzenszwalbMasksConfig's default)."""
    encoder_model: Optional[str] = None
    encoder_pretrained: Optional[str] = None
    """An open_clip model and its weights instead of the tiny test model."""
    store_results: Optional[Path] = None
    """Folder of bench/bench_store.py's store_*.json (the latency figure)."""
    figure_query: Optional[str] = None
    """Concept of Figure 7 (default: the best-found concept of the first scene)."""
    progress: bool = True


@dataclass
class _Encoder:
    """The encoder side of the masks variants: config builder, text encoder, known concepts."""

    name: str
    config: object
    concepts: list
    text: object = None


def _encoder_for(settings: EvalSettings, device: str) -> _Encoder:
    from lang_splat_vdb.encode import TINY_CLIP_DIR, OpenCLIPEncoderConfig, tiny_clip_config

    if settings.encoder_model or settings.encoder_pretrained:
        cfg = OpenCLIPEncoderConfig(model_name=settings.encoder_model or "ViT-B-16",
                                    pretrained=settings.encoder_pretrained or "laion2b_s34b_b88k", device=device)
        return _Encoder(cfg.model_name, cfg, list(synthetic.CONCEPTS))
    trained = json.loads((TINY_CLIP_DIR / "training.json").read_text())["concepts"]
    # Scenes are drawn from the words the tiny model was trained on: an untrained word
    # (gravel) would measure nothing but that it is untrained.
    return _Encoder("LSVDB-Tiny", tiny_clip_config(device=device), [c for c in synthetic.CONCEPTS if c in trained])


def _log(settings: EvalSettings, msg: str) -> None:
    if settings.progress:
        print(msg, flush=True)


def _embed_variant(variant: Variant, data: Path, runs: Path, encoder: _Encoder, settings: EvalSettings,
                   device: str) -> tuple[list[Path], dict]:
    """Map the scene for `variant` (one run per mask level); returns the runs and the
    seconds per stage (from the runs' records, plus masks and CLIP timed apart)."""
    from lang_splat_vdb.masks import FelzenszwalbMasksConfig, SAMMasksConfig
    from lang_splat_vdb.scene import EmbedConfig, embed_ply, read_run_info

    seconds: dict = {}
    base = dict(contributors_k=settings.contributors_k, device=device, progress=False,
                min_labelled_share=variant.min_labelled_share)
    if variant.semantics == "oracle":
        configs = [EmbedConfig(semantics="oracle", oracle_background=variant.oracle_background, **base)]
    else:
        if settings.sam_checkpoint:
            masks = SAMMasksConfig(checkpoint=settings.sam_checkpoint, levels=variant.levels, device=device)
        else:
            scale = {} if settings.felzenszwalb_scale is None else {"scale": settings.felzenszwalb_scale}
            masks = FelzenszwalbMasksConfig(levels=variant.levels, **scale)
        enc = dataclasses.replace(encoder.config, crop=variant.crop)
        configs = [EmbedConfig(masks=_TimedConfig(masks, seconds, "masks"), encoder=_TimedConfig(enc, seconds, "encode"),
                               level=i, **base) for i in range(len(variant.levels))]
    out, t0 = [], time.perf_counter()
    for i, cfg in enumerate(configs):
        run = runs / (variant.mapping_key if len(configs) == 1 else f"{variant.mapping_key}-L{i}")
        if i > 0:  # the levels share one 2D semantics cache: masks and CLIP run once
            shutil.copytree(out[0] / "semantics2d", run / "semantics2d", copy_function=os.link, dirs_exist_ok=True)
        embed_ply(data / "scene.ply", data, run, cfg)
        for k, v in read_run_info(run)["mapping"]["seconds"].items():
            seconds[k] = seconds.get(k, 0.0) + float(v)
        out.append(run)
    seconds["total"] = time.perf_counter() - t0
    return out, seconds


def _answer_levels(scenes: list, label: str, variant: Variant):
    """The answer of the level whose matches score highest (one level: its answer), the
    level's index, and the summed query milliseconds."""
    best, best_level, best_score, ms = None, 0, -np.inf, 0.0
    for i, s in enumerate(scenes):
        a = s.answer(label, mode=variant.mode)
        ms += a.timings_ms["total"]
        scores = a.matches[label][1]
        top = float(scores.max()) if len(scores) else -np.inf
        if best is None or top > best_score:
            best, best_level, best_score = a, i, top
    return best, best_level, ms


def _query_variant(variant: Variant, runs: list[Path], truth, concepts: list, text_encoder) -> list[dict]:
    from lang_splat_vdb.scene import Scene

    scenes = []
    try:
        for run in runs:
            scenes.append(Scene.open(run, encoder=text_encoder if variant.semantics == "masks" else None))
            scenes[-1].warm_up()
        out = []
        present = set(truth.concepts)
        for label in list(truth.concepts) + [c for c in concepts if c not in present]:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                answer, level, ms = _answer_levels(scenes, label, variant)
            ids = answer.matches[label][0]
            q = score_query(answer.objects, ids, [truth.objects[k] for k in truth.instances(label)])
            q.update(label=label, latency_ms=ms, threshold=answer.threshold,
                     objects=[{"centroid": o.centroid.tolist(), "aabb_min": o.aabb_min.tolist(),
                               "aabb_max": o.aabb_max.tolist(), "n_gaussians": o.n_gaussians,
                               "mean_score": float(o.mean_score)} for o in answer.objects[:5]])
            if len(runs) > 1:
                q["level"] = variant.levels[level]
            out.append(q)
        return out
    finally:
        for s in scenes:
            s.close()


def evaluate(out: Path, settings: EvalSettings, work: Path) -> dict:
    """Run the benchmark: scenes and runs into `work`; results.json, results.md and the
    figures into `out`. Returns the results dict (what results.json holds)."""
    import torch

    from lang_splat_vdb.scene import read_run_info

    if settings.preset not in EVAL_PRESETS:
        raise ValueError(f"unknown eval preset {settings.preset!r}; choose from {sorted(EVAL_PRESETS)}")
    preset = EVAL_PRESETS[settings.preset]
    scene_list = tuple(settings.scenes or preset.scenes)
    names = tuple(settings.variants or preset.variants)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; choose from {sorted(VARIANTS)}")
    for layout, _ in scene_list:
        if layout not in synthetic.LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; choose from {synthetic.LAYOUTS}")
    variants = [VARIANTS[n] for n in names]
    if settings.felzenszwalb_scale is not None:
        from lang_splat_vdb.masks import FelzenszwalbMasksConfig

        FelzenszwalbMasksConfig(scale=settings.felzenszwalb_scale).setup()  # a bad scale fails now, not after the scenes
    device = settings.device if settings.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    encoder = _encoder_for(settings, device)
    needs_text = any(v.semantics == "masks" for v in variants)
    if needs_text:
        encoder.text = encoder.config.setup()

    t_start = time.perf_counter()
    load_start = os.getloadavg()
    results = {"work": str(work), "scenes": [], "embed_dims": {}, "settings": {
        "preset": settings.preset, "scene_preset": preset.scene_preset, "scenes": [list(s) for s in scene_list],
        "variants": {v.name: dataclasses.asdict(v) for v in variants}, "encoder": encoder.name,
        "masks": "sam" if settings.sam_checkpoint else (
            "felzenszwalb" if settings.felzenszwalb_scale is None else f"felzenszwalb (scale {settings.felzenszwalb_scale:g})"),
        "concepts": encoder.concepts,
        "contributors_k": settings.contributors_k, "device": device, "hit_margin_m": HIT_MARGIN,
        "min_box_extent_m": MIN_BOX_EXTENT, "selection_acc_iou": SELECTION_ACC_IOU,
    }}
    for si, (layout, seed) in enumerate(scene_list):
        name = f"{layout}-{seed}"
        t0 = time.perf_counter()
        truth = synthetic.make_scene(preset.scene_preset, seed, layout=layout, concepts=encoder.concepts)
        data = synthetic.write_scene(truth, work / name / "data", render=True, device=device)
        t_render = time.perf_counter() - t0
        _log(settings, f"[{si + 1}/{len(scene_list)}] {name}: {truth.gaussians.n:,} Gaussians, "
                       f"{len(truth.objects)} objects ({', '.join(o.label for o in truth.objects)}), "
                       f"{truth.cameras.n} views at {truth.cameras.width}x{truth.cameras.height} ({t_render:.1f} s)")
        scene_rec = {
            "name": name, "layout": layout, "seed": seed, "n_gaussians": truth.gaussians.n,
            "n_views": truth.cameras.n, "image_size": [truth.cameras.width, truth.cameras.height],
            "objects": [o.to_json(k) for k, o in enumerate(truth.objects)],
            "seconds": {"render": t_render}, "mapping_seconds": {}, "runs": {}, "variants": {},
        }
        mapped: dict = {}
        for v in variants:
            if v.mapping_key not in mapped:
                runs, secs = _embed_variant(v, data, work / name / "runs", encoder, settings, device)
                results["embed_dims"][v.semantics] = int(read_run_info(runs[0])["provenance"]["encoder_dim"])
                mapped[v.mapping_key] = runs
                scene_rec["mapping_seconds"][v.mapping_key] = secs
                scene_rec["runs"][v.mapping_key] = [os.path.relpath(r, work) for r in runs]
            queries = _query_variant(v, mapped[v.mapping_key], truth, encoder.concepts, encoder.text)
            scene_rec["variants"][v.name] = {"queries": queries, "summary": summarize(queries)}
            s = scene_rec["variants"][v.name]["summary"]
            _log(settings, f"    {v.name:<16} loc {_pct(s['loc_acc'])}  count {_pct(s['count_acc'])}  "
                           f"box IoU {_num(s['box_miou'])}  sel mIoU {_num(s['sel_miou'])}  "
                           f"absent clean {_pct(s['absent_clean'])}")
        results["scenes"].append(scene_rec)

    results["overall"] = {v.name: summarize([q for s in results["scenes"] for q in s["variants"][v.name]["queries"]])
                          for v in variants}
    results["per_concept"] = _per_concept(results, variants)
    results["machine"] = {
        "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(), "platform": platform.platform(),
        "python": platform.python_version(), "load_avg_start": list(load_start), "load_avg_end": list(os.getloadavg()),
    }
    results["wall_s"] = time.perf_counter() - t_start
    results["command"] = _command_line()
    out.mkdir(parents=True, exist_ok=True)
    t_fig = time.perf_counter()
    results["figures"] = write_figures(results, out, settings, encoder.text)
    results["figures_s"] = time.perf_counter() - t_fig
    (out / "results.json").write_text(_json_text(results))
    (out / "results.md").write_text(results_markdown(results))
    return results


def _json_text(results: dict) -> str:
    """results.json's text: indented, floats rounded, flat lists of numbers on one line."""
    import re

    text = json.dumps(_rounded(results), indent=1)
    flat = re.compile(r"\[\s*((?:-?[\d.eE+-]+|true|false|null)(?:,\s*(?:-?[\d.eE+-]+|true|false|null))*)\s*\]")
    return flat.sub(lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]", text) + "\n"


def _rounded(obj, digits: int = 4):
    """The results with floats to `digits` decimals (millimetres, 1e-4 of a score)."""
    if isinstance(obj, float):
        return round(obj, digits)
    if isinstance(obj, dict):
        return {k: _rounded(v, digits) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_rounded(v, digits) for v in obj]
    return obj


def _command_line() -> str:
    prog = Path(sys.argv[0]).name
    if prog == "evaluate.py":
        prog = "python -m lang_splat_vdb.evaluate"
    elif prog == "lsvdb":
        prog = "lsvdb"
    return " ".join([prog] + sys.argv[1:])


def _per_concept(results: dict, variants: list) -> dict:
    """Per variant, per concept: the summary of that concept's present queries over all scenes."""
    out = {}
    for v in variants:
        by: dict = {}
        for s in results["scenes"]:
            for q in s["variants"][v.name]["queries"]:
                if q["n_truth"]:
                    by.setdefault(q["label"], []).append(q)
        out[v.name] = {label: summarize(qs) for label, qs in sorted(by.items())}
    return out


# ----------------------------------------------------------------------------- tables


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.0f}%"


def _num(v, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def results_markdown(results: dict) -> str:
    """The tables of a results dict: overall per variant, per scene, per concept."""
    st = results["settings"]
    variants = list(st["variants"])
    lines = [
        f"Preset `{st['preset']}`: {len(results['scenes'])} scenes (synthetic preset `{st['scene_preset']}`), "
        f"encoder {st['encoder']}, masks {st['masks']}, K={st['contributors_k']}, device {st['device']}; "
        f"hit = centroid inside the ground-truth box grown by {100 * st['hit_margin_m']:.0f} cm; "
        f"wall {results['wall_s']:.0f} s, load average {results['machine']['load_avg_start'][0]:.2f} at the start, "
        f"{results['machine']['load_avg_end'][0]:.2f} at the end.",
        "",
        "| variant | loc. acc. | top-1 | count acc. | box IoU | sel. mIoU | mAcc@0.25 | precision | absent clean | query p50 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name in variants:
        s = results["overall"][name]
        lines.append(
            f"| {st['variants'][name]['description']} | {_pct(s['loc_acc'])} | {_pct(s['top1_acc'])} | "
            f"{_pct(s['count_acc'])} | {_num(s['box_miou'])} | {_num(s['sel_miou'])} | {_pct(s['sel_macc25'])} | "
            f"{_pct(s['precision'])} | {_pct(s['absent_clean'])} | {_num(s['latency_p50_ms'], 1)} ms |"
        )
    n_obj = results["overall"][variants[0]]["n_truth_objects"]
    n_q = results["overall"][variants[0]]["n_queries"]
    n_abs = results["overall"][variants[0]]["n_absent_queries"]
    lines += ["", f"{n_obj} ground-truth objects, {n_q} present and {n_abs} absent queries.", ""]

    lines += ["Per scene (loc. acc. / count acc. / sel. mIoU):", "",
              "| scene | Gaussians | objects | " + " | ".join(variants) + " |",
              "| --- | --- | --- | " + " | ".join("---" for _ in variants) + " |"]
    for sc in results["scenes"]:
        cells = []
        for name in variants:
            s = sc["variants"][name]["summary"]
            cells.append(f"{_pct(s['loc_acc'])} / {_pct(s['count_acc'])} / {_num(s['sel_miou'])}")
        lines.append(f"| {sc['name']} | {sc['n_gaussians']:,} | {len(sc['objects'])} | " + " | ".join(cells) + " |")

    lines += ["", "Per concept (loc. acc. / sel. mIoU), over all scenes:", "",
              "| concept | objects | " + " | ".join(variants) + " |",
              "| --- | --- | " + " | ".join("---" for _ in variants) + " |"]
    concepts = sorted({c for v in variants for c in results["per_concept"][v]})
    for c in concepts:
        cells, n = [], 0
        for name in variants:
            s = results["per_concept"][name].get(c)
            n = s["n_truth_objects"] if s else n
            cells.append("-" if s is None else f"{_pct(s['loc_acc'])} / {_num(s['sel_miou'])}")
        lines.append(f"| {c} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- figures


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _figure_query(results: dict, variant: str) -> tuple[dict, str]:
    """The first scene and its concept with the best selection IoU under `variant`."""
    scene = results["scenes"][0]
    present = [q for q in scene["variants"][variant]["queries"] if q["n_truth"]]
    best = max(present, key=lambda q: (q["selection_iou"] or 0.0, sum(q["hits"])))
    return scene, best["label"]


def figure7(results: dict, path: Path, query: Optional[str] = None, text_encoder=None) -> Optional[Path]:
    """The paper's Figure 7 for one query of the first scene: its best Gaussians sorted by
    cosine score, coloured by n_obs (embeddings averaged), with the threshold lines; a rug
    below marks the ground-truth members. One panel per run (masks, oracle) available."""
    from matplotlib.colors import LogNorm
    from matplotlib.ticker import FuncFormatter

    from lang_splat_vdb.scene import Scene
    from lang_splat_vdb.store import StoreFilter

    panels = [k for k in ("masks-default-masked", "oracle") if k in results["scenes"][0]["runs"]]
    if not panels:
        return None
    variant = "masks" if "masks" in results["overall"] else "oracle"
    scene_rec, label = _figure_query(results, variant)
    label = query or label
    truth = synthetic.load_scene(Path(results["work"]) / scene_rec["name"] / "data")
    if label not in truth.concepts:
        raise ValueError(f"--figure-query {label!r} is not in scene {scene_rec['name']} (it has {truth.concepts})")
    members = np.concatenate([truth.objects[k].member_ids.numpy() for k in truth.instances(label)])
    plt = _pyplot()
    fig, axes = plt.subplots(2, len(panels), figsize=(6.2 * len(panels), 4.8), squeeze=False,
                             gridspec_kw={"height_ratios": [6, 1]}, sharex="col", layout="constrained")
    for col, key in enumerate(panels):
        run = Path(results["work"]) / scene_rec["runs"][key][0]
        with Scene.open(run, encoder=text_encoder if key != "oracle" else None) as s:
            q = s.embedder([label])
            limit = int(min(s.n_gaussians, max(3 * len(members), 2000)))
            hits = s.store.search(q, limit=limit, filter=StoreFilter(min_n_obs=1), with_payload=True)[0]
            thr = s.threshold_for("cosine")
        order = np.argsort(-hits.scores, kind="stable")
        scores, n_obs, ids = hits.scores[order], hits.payload["n_obs"][order], hits.ids[order]
        ax, rug = axes[0, col], axes[1, col]
        sc = ax.scatter(np.arange(len(scores)), scores, c=np.maximum(n_obs, 1), s=3, cmap="viridis",
                        norm=LogNorm(vmin=1, vmax=max(2, int(n_obs.max()))), rasterized=True)
        ax.axhline(thr, color="crimson", lw=1.2, label=f"threshold {thr:g} (default)")
        for i, d in enumerate((-0.05, 0.05)):
            ax.axhline(thr + d, color="crimson", lw=0.8, ls="--", label="threshold +- 0.05" if i == 0 else None)
        n_pass = int((scores >= thr).sum())
        ax.axvline(n_pass, color="grey", lw=0.6, ls=":")
        ax.set_ylabel("cosine to the query")
        ax.set_title(f"{'masks + ' + results['settings']['encoder'] if key != 'oracle' else 'oracle'}: "
                     f"'{label}' in {scene_rec['name']}\n{n_pass:,} pass the threshold; "
                     f"{len(members):,} ground-truth Gaussians", fontsize=9)
        ax.legend(loc="upper right", fontsize=8)
        bar = fig.colorbar(sc, ax=[ax, rug], label="n_obs (embeddings averaged)")
        bar.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        bar.ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if v in (2, 3, 5, 20, 30, 50) else ""))
        is_member = np.isin(ids, members)
        rug.vlines(np.nonzero(is_member)[0], 0, 1, color="black", lw=0.3)
        rug.set_yticks([])
        rug.set_ylabel("truth", fontsize=8)
        rug.set_xlabel(f"Gaussians sorted by cosine (top {limit:,})")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def variants_figure(results: dict, path: Path) -> Path:
    """Grouped bars: the overall metrics of each variant."""
    plt = _pyplot()
    metrics = [("loc_acc", "loc. acc."), ("top1_acc", "top-1"), ("count_acc", "count acc."), ("box_miou", "box IoU"),
               ("sel_miou", "sel. mIoU"), ("absent_clean", "absent clean")]
    names = list(results["settings"]["variants"])
    fig, ax = plt.subplots(figsize=(9, 3.6))
    width = 0.8 / len(names)
    x = np.arange(len(metrics))
    for i, n in enumerate(names):
        vals = [results["overall"][n][m] or 0.0 for m, _ in metrics]
        ax.bar(x + (i - (len(names) - 1) / 2) * width, vals, width, label=n)
    ax.set_xticks(x, [t for _, t in metrics])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("score (0..1)")
    ax.set_title(f"{len(results['scenes'])} synthetic scenes, preset {results['settings']['preset']}, "
                 f"encoder {results['settings']['encoder']}", fontsize=9)
    ax.legend(fontsize=8, ncol=len(names), loc="upper center", bbox_to_anchor=(0.5, -0.12))
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def mapping_time_figure(results: dict, path: Path) -> Path:
    """Seconds per mapping stage for each scene: render, then the masks run (masks, CLIP,
    the rest of the 2D stage, contributors, lift, store), and the oracle's lift and store."""
    plt = _pyplot()
    stages = [("render", "render (synthetic)"), ("masks", "masks"), ("encode", "CLIP on masks"),
              ("semantics_rest", "2D stage: reading, hashing, cache"), ("contributors", "contributors"),
              ("lift", "lift (weighted sums)"),
              ("store", "store (Qdrant Edge + index)")]
    rows = []
    for sc in results["scenes"]:
        first = True  # the scene is rendered once, before its first run
        for key, secs in sc["mapping_seconds"].items():
            if key.startswith("masks-default-") or key == "oracle":
                rest = max(secs.get("semantics2d", 0.0) - secs.get("masks", 0.0) - secs.get("encode", 0.0), 0.0)
                vals = dict(secs, semantics_rest=rest if key != "oracle" else secs.get("semantics2d", 0.0),
                            render=sc["seconds"]["render"] if first else 0.0)
                first = False
                rows.append((f"{sc['name']} ({key.split('-')[-1] if key != 'oracle' else 'oracle'})", vals))
    fig, ax = plt.subplots(figsize=(9, 0.36 * len(rows) + 2.0))
    left = np.zeros(len(rows))
    for key, label in stages:
        vals = np.array([r[1].get(key, 0.0) for r in rows])
        ax.barh(np.arange(len(rows)), vals, left=left, label=label)
        left += vals
    for i, total in enumerate(left):
        ax.text(total, i, f" {total:.1f} s", va="center", fontsize=7)
    ax.set_yticks(np.arange(len(rows)), [r[0] for r in rows], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("seconds")
    ax.set_title(f"Mapping time per stage ({results['settings']['device']}, {results['machine']['torch_threads']} "
                 f"torch thread(s), load average {results['machine']['load_avg_start'][0]:.1f} at the start)",
                 fontsize=9, pad=46)
    ax.legend(fontsize=7, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.02))
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _store_latency_points(store_results: Path) -> dict:
    """{series: [(n, p50 ms)]} for a threshold query returning 1%, from store_*.json."""
    series: dict = {}
    names = {"store": "this store (Qdrant Edge + IVF index)", "numpy": "exact numpy float32",
             "plain": "plain Qdrant Edge HNSW"}
    seen = set()
    for f in sorted(store_results.glob("store_*.json")):
        d = json.loads(f.read_text())
        for method, label in names.items():
            m = d.get("methods", {}).get(method)
            if m and m.get("threshold_p50_ms") is not None and (method, d["n"]) not in seen:
                seen.add((method, d["n"]))
                series.setdefault(label, []).append((int(d["n"]), float(m["threshold_p50_ms"])))
    return {k: sorted(v) for k, v in series.items()}


def latency_figure(results: dict, path: Path, store_results: Path) -> Optional[Path]:
    """Query latency against scene size: the store benchmark's threshold queries (1% of the
    points returned, 512-d) and this run's whole queries (text + search + localize)."""
    series = _store_latency_points(store_results) if store_results.is_dir() else {}
    ours = []
    for sc in results["scenes"]:
        for name, v in sc["variants"].items():
            if name in ("masks", "oracle"):
                lat = [q["latency_ms"] for q in v["queries"]]
                ours.append((name, sc["n_gaussians"], float(np.median(lat))))
    if not series and not ours:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for label, pts in series.items():
        n, ms = zip(*pts)
        ax.plot(n, ms, marker="o", label=f"{label} (bench_store, search only)")
    dims = "; ".join(f"{n}: {d}-d" for n, d in results.get("embed_dims", {}).items())
    for name, marker, colour in (("masks", "s", "black"), ("oracle", "^", "grey")):
        pts = [(n, ms) for v, n, ms in ours if v == name]
        if pts:
            n, ms = zip(*pts)
            ax.scatter(n, ms, marker=marker, color=colour, zorder=3,
                       label=f"whole query, this eval ({name}: text + search + localize, median per scene)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("Gaussians in the scene")
    ax.set_ylabel("query latency p50 (ms)")
    ax.set_title("Query latency against scene size (shared 2-core CPU); bench_store: 512-d, 1% returned"
                 + (f"\nthis eval: {dims}" if dims else ""), fontsize=8)
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=6.5)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def query_renders(results: dict, out: Path, text_encoder=None) -> list[Path]:
    """Per concept of the first scene, for the masks and oracle runs: the view that shows the
    matches best, matches recoloured and boxes drawn (`lang_splat_vdb.render.query_picture`),
    as renders/<scene>_<variant>_<concept>.png."""
    from lang_splat_vdb.render import query_picture
    from lang_splat_vdb.scene import Scene

    scene_rec = results["scenes"][0]
    written = []
    for variant, key in (("masks", "masks-default-masked"), ("oracle", "oracle")):
        if variant not in scene_rec["variants"]:
            continue
        scale = max(1.0, 256.0 / scene_rec["image_size"][0])  # the ci preset's 64 px views, enlarged
        run = Path(results["work"]) / scene_rec["runs"][key][0]
        with Scene.open(run, encoder=text_encoder if variant == "masks" else None) as s:
            for q in scene_rec["variants"][variant]["queries"]:
                if not q["n_truth"]:
                    continue
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    answer = s.answer(q["label"])
                path = out / "renders" / f"{scene_rec['name']}_{variant}_{q['label']}.png"
                written.append(query_picture(s, answer, path, scale=scale))
    return written


def write_figures(results: dict, out: Path, settings: EvalSettings, text_encoder=None) -> dict:
    """Every figure into `out`; returns {name: file name or None, with why in 'notes'}."""
    store_results = settings.store_results or Path(__file__).resolve().parents[1] / "bench" / "results"
    figs, notes = {}, []
    f7 = figure7(results, out / "figure7.png", settings.figure_query, text_encoder)
    figs["figure7"] = f7.name if f7 else None
    figs["variants"] = variants_figure(results, out / "variants.png").name
    figs["mapping_time"] = mapping_time_figure(results, out / "mapping_time.png").name
    lat = latency_figure(results, out / "latency_vs_size.png", store_results)
    figs["latency_vs_size"] = lat.name if lat else None
    figs["renders"] = [str(p.relative_to(out)) for p in query_renders(results, out, text_encoder)]
    if not store_results.is_dir():
        notes.append(f"no store benchmark results at {store_results}: the latency figure shows this run's queries only")
    return {"files": figs, "notes": notes}


# ----------------------------------------------------------------------------- command line


def add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``lsvdb eval``."""
    parser.add_argument("--out", type=Path, default=Path("outputs/eval"),
                        help="folder for results.json, results.md and the figures")
    parser.add_argument("--preset", default="default", choices=sorted(EVAL_PRESETS),
                        help="; ".join(f"{k}: {p.description}" for k, p in EVAL_PRESETS.items()))
    parser.add_argument("--scenes", default=None,
                        help="LAYOUT:SEED,... instead of the preset's scenes, e.g. mixed:0,duplicates:2")
    parser.add_argument("--variants", default=None, help=f"comma-separated, from {', '.join(VARIANTS)}")
    parser.add_argument("--work", type=Path, default=None,
                        help="folder for the scenes and runs (default: a temporary folder, removed at the end)")
    parser.add_argument("--keep-work", action="store_true", help="keep the temporary scenes and runs")
    parser.add_argument("--device", default="auto", help="torch device (auto: cuda if available)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: shared machines)")
    parser.add_argument("--k", type=int, default=8, help="contributors kept per pixel")
    parser.add_argument("--sam-checkpoint", default=None, help="SAM (vit_h) masks instead of the fallback segmenter")
    parser.add_argument("--felzenszwalb-scale", type=float, default=None,
                        help="the fallback segmenter's scale (default: FelzenszwalbMasksConfig's, 300)")
    parser.add_argument("--encoder-model", default=None, help="open_clip model instead of the tiny test model")
    parser.add_argument("--encoder-pretrained", default=None, help="its open_clip tag or a local checkpoint")
    parser.add_argument("--store-results", type=Path, default=None,
                        help="folder of bench/bench_store.py's store_*.json (default: the repository's bench/results)")
    parser.add_argument("--figure-query", default=None, help="concept for Figure 7 (default: the best-found one)")
    parser.add_argument("--quiet", action="store_true")
    # The published protocols on a mapped run: `lsvdb eval --lerf-ovs LABEL_DIR --run RUN`.
    from lang_splat_vdb import lerf_ovs

    lerf_ovs.add_lerf_ovs_arguments(parser)


def _parse_scenes(text: Optional[str]) -> Optional[tuple]:
    if not text:
        return None
    out = []
    for part in text.split(","):
        layout, _, seed = part.strip().partition(":")
        try:
            out.append((layout, int(seed or 0)))
        except ValueError:
            raise ValueError(f"--scenes entry {part!r} is not LAYOUT:SEED (e.g. mixed:0)") from None
    return tuple(out)


def main_eval(args: argparse.Namespace) -> int:
    """``lsvdb eval``: the benchmark; writes results.json, results.md and the figures to --out.
    With --lerf-ovs LABEL_DIR: the LERF-OVS protocols on --run instead (lang_splat_vdb.lerf_ovs)."""
    import torch

    if args.lerf_ovs is not None:
        from lang_splat_vdb import lerf_ovs

        return lerf_ovs.main_lerf_ovs(args)

    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    settings = EvalSettings(
        preset=args.preset, scenes=_parse_scenes(args.scenes),
        variants=tuple(v.strip() for v in args.variants.split(",") if v.strip()) if args.variants else None,
        device=args.device, contributors_k=args.k, sam_checkpoint=args.sam_checkpoint,
        felzenszwalb_scale=args.felzenszwalb_scale,
        encoder_model=args.encoder_model, encoder_pretrained=args.encoder_pretrained,
        store_results=args.store_results, figure_query=args.figure_query, progress=not args.quiet,
    )
    out = Path(args.out)
    temporary = args.work is None
    work = Path(tempfile.mkdtemp(prefix="lsvdb_eval_")) if temporary else Path(args.work)
    try:
        results = evaluate(out, settings, work)
    finally:
        if temporary and not args.keep_work:
            shutil.rmtree(work, ignore_errors=True)
    if settings.progress:
        print(results_markdown(results))
        print(f"results.json, results.md and figures -> {out} ({results['wall_s']:.0f} s)")
    return 0


def main(argv: Optional[list] = None) -> int:
    """``python -m lang_splat_vdb.evaluate ...`` (the same as ``lsvdb eval ...``)."""
    parser = argparse.ArgumentParser(prog="lsvdb eval", description=__doc__.split("\n\n")[0])
    add_eval_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return main_eval(args)
    except ValueError as e:
        print(f"lsvdb eval: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
