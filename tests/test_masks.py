"""Masks: overlap resolution, SAM automatic masks (tiny random SAM), the fallback, bad input."""

from functools import partial

import numpy as np
import pytest
import torch

from lang_splat_vdb.masks import (
    FelzenszwalbMasksConfig,
    SAMMaskGenerator,
    SAMMasksConfig,
    assemble_masks,
    clean_small_regions,
    label_map_from_masks,
    load_sam,
    mask_boxes,
    remove_small_regions,
)

LABEL_MAP_METHODS = ("paint", "rank")


def tiny_sam(seed: int = 0):
    """segment-anything's Sam with its own classes, shrunk: 256 px input, one block."""
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    torch.manual_seed(seed)
    dim, size = 32, 256
    sam = Sam(
        image_encoder=ImageEncoderViT(
            img_size=size, patch_size=16, embed_dim=32, depth=1, num_heads=2, mlp_ratio=2,
            out_chans=dim, qkv_bias=True, norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            use_rel_pos=True, window_size=4, global_attn_indexes=(0,),
        ),
        prompt_encoder=PromptEncoder(embed_dim=dim, image_embedding_size=(size // 16, size // 16),
                                     input_image_size=(size, size), mask_in_chans=4),
        mask_decoder=MaskDecoder(num_multimask_outputs=3, transformer=TwoWayTransformer(depth=1, embedding_dim=dim, mlp_dim=64, num_heads=2),
                                 transformer_dim=dim, iou_head_depth=2, iou_head_hidden_dim=32),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    )
    return sam.eval()


class _PoolEncoder(torch.nn.Module):
    """Image 'embedding' = the normalised image pooled 4x (so the decoder can see colours)."""

    img_size = 256

    def forward(self, x):
        return torch.nn.functional.avg_pool2d(x, 4)


class _PointPrompts(torch.nn.Module):
    """Hands the point coordinates through to the decoder."""

    def forward(self, points, boxes, masks):
        return points[0].float(), torch.zeros(points[0].shape[0], 1)  # tensors, as SAM's PromptEncoder gives

    def get_dense_pe(self):
        return torch.zeros(1)


class _ColourRegions(torch.nn.Module):
    """Three answers per point: its colour region within 6 px, within 16 px, and anywhere
    (low-res pixels), as sharp logits; predicted IoU 0.95 / 0.9 / 0.85 minus a tiny
    position term so that no two masks tie."""

    def forward(self, image_embeddings, image_pe, sparse_prompt_embeddings, dense_prompt_embeddings, multimask_output):
        f = image_embeddings[0]  # [3, 64, 64]
        pts = sparse_prompt_embeddings[:, 0, :] / 4  # [B, 2] x, y in low-res pixels
        xi = pts[:, 0].long().clamp(0, f.shape[2] - 1)
        yi = pts[:, 1].long().clamp(0, f.shape[1] - 1)
        colour = f[:, yi, xi].T  # [B, 3]
        d = (f[None] - colour[:, :, None, None]).norm(dim=1)  # [B, 64, 64]
        yy, xx = torch.meshgrid(torch.arange(f.shape[1]) + 0.5, torch.arange(f.shape[2]) + 0.5, indexing="ij")
        r = ((xx[None] - pts[:, 0, None, None]) ** 2 + (yy[None] - pts[:, 1, None, None]) ** 2).sqrt()
        same = 0.5 - d
        logits = torch.stack([torch.minimum(same, (6 - r) / 6), torch.minimum(same, (16 - r) / 16), same], 1) * 50
        iou = torch.tensor([0.95, 0.9, 0.85])[None] - 1e-3 * (pts[:, :1] + pts[:, 1:] / 97) / 64
        return logits, iou


def colour_sam():
    """A stand-in SAM with real SAM plumbing (Sam, SamPredictor, pre/post-processing) whose
    answers are colour regions around the point: masks a test can predict."""
    from segment_anything.modeling import Sam

    return Sam(image_encoder=_PoolEncoder(), prompt_encoder=_PointPrompts(), mask_decoder=_ColourRegions(),
               pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375]).eval()


def make_image(h=96, w=128, seed=0):
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 200, np.uint8)
    img[10:60, 15:70] = (200, 40, 40)
    img[50:90, 80:120] = (30, 60, 200)
    return np.clip(img.astype(int) + rng.integers(-10, 10, img.shape), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- overlap rule


def reference_label_map(segs: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Per pixel, by hand: the covering mask of smallest area, then highest score, then lowest index."""
    m, h, w = segs.shape
    areas = segs.reshape(m, -1).sum(1)
    out = np.full((h, w), -1)
    for y in range(h):
        for x in range(w):
            cover = [i for i in range(m) if segs[i, y, x]]
            if cover:
                out[y, x] = min(cover, key=lambda i: (areas[i], -scores[i], i))
    return out


@pytest.mark.parametrize("method", LABEL_MAP_METHODS)
def test_smaller_masks_on_top_matches_per_pixel_reference(method):
    rng = np.random.default_rng(1)
    h, w = 24, 30
    segs = []
    for _ in range(12):
        y0, x0 = rng.integers(0, h - 4), rng.integers(0, w - 4)
        y1, x1 = rng.integers(y0 + 1, h + 1), rng.integers(x0 + 1, w + 1)
        s = np.zeros((h, w), bool)
        s[y0:y1, x0:x1] = True
        segs.append(s)
    segs.append(segs[3].copy())  # an exact duplicate: a tie in area
    segs = np.stack(segs)
    scores = rng.random(len(segs)).astype(np.float32)
    scores[-1] = scores[3]  # and in score: the lower index wins
    segs[5] = False  # an empty mask owns nothing
    got = label_map_from_masks(torch.from_numpy(segs), torch.from_numpy(scores), method=method).numpy()
    np.testing.assert_array_equal(got, reference_label_map(segs, scores))


@pytest.mark.parametrize("method", LABEL_MAP_METHODS)
def test_small_object_inside_large_one_keeps_its_pixels(method):
    table = np.zeros((20, 20), bool)
    table[2:18, 2:18] = True
    mug = np.zeros((20, 20), bool)
    mug[8:12, 8:12] = True
    # The table scores higher, but the mug stays visible on top of it.
    label = label_map_from_masks(torch.from_numpy(np.stack([table, mug])), torch.tensor([0.99, 0.71]), method=method).numpy()
    assert (label[mug] == 1).all()
    assert (label[table & ~mug] == 0).all()
    assert (label[~table] == -1).all()


@pytest.mark.parametrize("method", LABEL_MAP_METHODS)
def test_label_map_does_not_depend_on_mask_order(method):
    rng = np.random.default_rng(2)
    segs = rng.random((8, 16, 16)) < 0.3
    scores = rng.random(8)
    perm = rng.permutation(8)
    a = label_map_from_masks(torch.from_numpy(segs), torch.from_numpy(scores), method=method).numpy()
    b = label_map_from_masks(torch.from_numpy(segs[perm]), torch.from_numpy(scores[perm]), method=method).numpy()
    # Same owner mask per pixel, whatever order the masks came in.
    np.testing.assert_array_equal(np.where(b >= 0, perm[b], -1), a)


def test_label_map_rejects_an_unknown_method():
    with pytest.raises(ValueError, match="'paint' or 'rank'"):
        label_map_from_masks(torch.ones(1, 2, 2, dtype=torch.bool), torch.ones(1), method="fast")


def test_mask_boxes_match_segment_anything_and_mark_empty_masks():
    from segment_anything.utils.amg import batched_mask_to_box

    rng = np.random.default_rng(4)
    segs = torch.from_numpy(rng.random((9, 13, 17)) < 0.05)
    segs[2] = False
    segs[4, 0, 0] = True  # a one-pixel mask in the corner
    got = mask_boxes(segs)
    nonempty = segs.flatten(1).any(1)
    assert torch.equal(got[nonempty], batched_mask_to_box(segs)[nonempty])
    assert got[2].tolist() == [0, 0, -1, -1]


def test_hidden_masks_are_dropped_and_levels_share_rows():
    big = np.zeros((10, 10), bool)
    big[:, :] = True
    small = np.zeros((10, 10), bool)
    small[2:4, 2:4] = True
    dup_small = small.copy()
    segs = torch.from_numpy(np.stack([big, small, dup_small]))
    members = torch.tensor([[True, True], [True, False], [True, False]])  # levels ("default", "whole")
    masks = assemble_masks(segs, torch.tensor([0.9, 0.8, 0.7]), members, ("default", "whole"))
    # dup_small is hidden under small (same area, lower score): dropped. big owns all of "whole".
    assert len(masks) == 2
    assert masks.label_maps.shape == (2, 10, 10) and masks.label_maps.dtype == torch.int32
    assert (masks.label_maps[1] == 0).all()
    assert (masks.label_maps[0][torch.from_numpy(small)] == 1).all()


def test_small_region_clean_up_matches_stock_sam_on_the_full_image():
    from segment_anything.utils.amg import remove_small_regions

    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[:60, :80]
    for trial in range(30):
        cy, cx, r = rng.integers(0, 60), rng.integers(0, 80), rng.integers(3, 25)
        mask = (yy - cy) ** 2 + (xx - cx) ** 2 < r**2  # a disc, often cut by the image border
        mask ^= rng.random(mask.shape) < 0.02  # speckle: small holes and small islands
        mask[max(cy - 2, 0) : cy + 2, max(cx - 2, 0) : cx + 2] = False  # a hole of 16 px
        area = int(rng.choice([5, 20, 100]))
        expected, _ = remove_small_regions(mask, area, "holes")
        expected, _ = remove_small_regions(expected, area, "islands")
        got, changed = clean_small_regions(mask, area)
        np.testing.assert_array_equal(got, expected, err_msg=f"trial {trial}")
        assert changed == (not np.array_equal(expected, mask))


def test_small_region_clean_up_cleans_each_mask_within_its_box():
    """The generator's clean-up (windows to the CPU, only changed ones back) gives every
    kept mask exactly as clean_small_regions on the full image does, and drops masks that
    end up empty."""
    rng = np.random.default_rng(6)
    h, w, area = 50, 70, 30
    yy, xx = np.mgrid[:h, :w]
    segs = []
    for _ in range(14):
        cy, cx, r = rng.integers(0, h), rng.integers(0, w), rng.integers(4, 20)
        mask = (yy - cy) ** 2 + (xx - cx) ** 2 < r**2  # often cut by the image border
        mask ^= rng.random(mask.shape) < 0.03  # holes and islands
        segs.append(mask)
    segs.append(np.zeros((h, w), bool))  # empty
    speck = np.zeros((h, w), bool)
    speck[3:5, 3:5] = True
    segs.append(speck)  # one small island: stays (the largest island is kept)
    segs = torch.from_numpy(np.stack(segs))
    m = segs.shape[0]
    # Box NMS at IoU 1.0 drops only exact duplicates: none here, so every non-empty mask stays.
    out, members, keep = remove_small_regions(segs.clone(), torch.linspace(0.9, 0.8, m), torch.ones(m, 1, dtype=torch.bool), area, 1.0)
    assert torch.nonzero(keep).flatten().tolist() == [i for i in range(m) if segs[i].any()]
    assert members.shape == (len(out), 1) and members.all()
    for mask, i in zip(out.numpy(), torch.nonzero(keep).flatten().tolist()):
        expected, _ = clean_small_regions(segs[i].numpy(), area)
        np.testing.assert_array_equal(mask, expected, err_msg=f"mask {i}")
    none = remove_small_regions(torch.zeros(0, h, w, dtype=torch.bool), torch.zeros(0), torch.zeros(0, 1, dtype=torch.bool), area, 1.0)
    assert [tuple(t.shape) for t in none] == [(0, h, w), (0, 1), (0,)]


# --------------------------------------------------------------------------- SAM


def test_sam_levels_shapes_and_ownership():
    cfg = SAMMasksConfig(levels=("default", "whole", "part", "subpart"), points_per_side=8, crop_n_layers=1,
                         min_mask_region_area=20, device="cpu")
    img = make_image()
    masks = SAMMaskGenerator(cfg, model=colour_sam())(img)
    m = len(masks)
    assert masks.segmentations.shape == (m, 96, 128) and masks.segmentations.dtype == torch.bool
    assert masks.label_maps.shape == (4, 96, 128) and masks.label_maps.dtype == torch.int32
    assert masks.levels == ("default", "whole", "part", "subpart")
    assert masks.label_maps.min() >= -1 and masks.label_maps.max() < m
    # Every pixel's owner covers it, and every kept mask owns some pixel.
    rows, cols = torch.arange(96)[:, None], torch.arange(128)[None]
    for lvl in range(4):
        lab = masks.label_maps[lvl].long()
        assert masks.segmentations[lab.clamp(min=0), rows, cols][lab >= 0].all()
    owned = torch.zeros(m, dtype=torch.bool)
    owned[masks.label_maps[masks.label_maps >= 0].long()] = True
    assert owned.all()
    # "whole" is SAM's largest answer: at the red square's centre it is the red square.
    red = torch.zeros(96, 128, dtype=torch.bool)
    red[10:60, 15:70] = True
    whole_red = masks.segmentations[masks.label_maps[1, 35, 42]]
    assert (whole_red & red).sum() / (whole_red | red).sum() > 0.9
    # Levels order by size: subpart masks are smaller than part masks, part than whole.
    area = masks.segmentations.flatten(1).sum(1).float()
    mean_area = [area[torch.unique(masks.label_maps[lvl][masks.label_maps[lvl] >= 0]).long()].mean() for lvl in (1, 2, 3)]
    assert mean_area[0] > mean_area[1] > mean_area[2]
    # Deterministic: the same image gives the same label maps.
    again = SAMMaskGenerator(cfg, model=colour_sam())(img)
    assert torch.equal(again.label_maps, masks.label_maps)


def test_sam_default_level_matches_stock_generator():
    """Same masks and the same pixel owners as segment-anything's SamAutomaticMaskGenerator."""
    from segment_anything import SamAutomaticMaskGenerator

    kw = dict(points_per_side=8, crop_n_layers=0, pred_iou_thresh=0.7, stability_score_thresh=0.85)
    img = make_image(seed=3)
    stock = SamAutomaticMaskGenerator(colour_sam(), points_per_batch=16, min_mask_region_area=0, **kw).generate(img)
    ours = SAMMaskGenerator(SAMMasksConfig(points_per_batch=16, min_mask_region_area=0, device="cpu", **kw), model=colour_sam())(img)
    stock_masks = np.stack([a["segmentation"] for a in stock])
    assert len(stock_masks) > 20
    ids = {}
    key = lambda mask: ids.setdefault(np.packbits(mask).tobytes(), len(ids))  # noqa: E731
    stock_ids = np.array([key(mk) for mk in stock_masks] + [-1])
    ours_ids = np.array([key(mk) for mk in ours.segmentations.numpy()] + [-1])
    # Ours keeps only stock's masks (those hidden under smaller ones are dropped)...
    assert set(ours_ids[:-1]) <= set(stock_ids[:-1])
    # ...and every pixel belongs to the same mask as when stock's masks go through our rule.
    expected = label_map_from_masks(torch.from_numpy(stock_masks), torch.tensor([a["predicted_iou"] for a in stock])).numpy()
    np.testing.assert_array_equal(ours_ids[ours.label_maps[0].numpy()], stock_ids[expected])


def test_low_res_filters_keep_nearly_the_same_masks():
    """filter_on_low_res scores and boxes candidates on the 256x256 logits: the masks it keeps
    match the crop-resolution path's one to one and the label maps agree almost everywhere."""
    kw = dict(points_per_side=8, crop_n_layers=1, min_mask_region_area=20, points_per_batch=16, device="cpu")
    img = make_image(seed=3)
    full = SAMMaskGenerator(SAMMasksConfig(**kw), model=colour_sam())(img)
    low = SAMMaskGenerator(SAMMasksConfig(filter_on_low_res=True, **kw), model=colour_sam())(img)
    assert len(full) > 5 and abs(len(low) - len(full)) <= max(1, len(full) // 10)
    a, b = full.segmentations.flatten(1).float(), low.segmentations.flatten(1).float()
    inter = b @ a.T
    iou = inter / (b.sum(1)[:, None] + a.sum(1)[None] - inter)
    assert (iou.max(1).values > 0.9).float().mean() >= 0.9
    assert (full.label_maps >= 0).eq(low.label_maps >= 0).float().mean() > 0.97


def test_random_weights_sam_runs():
    cfg = SAMMasksConfig(points_per_side=4, crop_n_layers=1, pred_iou_thresh=0.0, stability_score_thresh=0.0, device="cpu")
    masks = SAMMaskGenerator(cfg, model=tiny_sam())(make_image())
    assert masks.label_maps.shape == (1, 96, 128)
    assert masks.segmentations.shape[1:] == (96, 128)


def test_bfloat16_decoder_gives_nearly_the_same_logits_and_leaves_the_shared_model_alone():
    """mask_decoder_bf16 decodes with a bfloat16 copy of SAM's decoder: the low-res logits and
    IoU predictions match the float32 decoder's to bfloat16 precision, and the model passed in
    (which other generators may share) keeps its float32 weights."""
    sam = tiny_sam(seed=1)
    kw = dict(points_per_side=4, crop_n_layers=0, pred_iou_thresh=0.0, stability_score_thresh=0.0, device="cpu")
    full = SAMMaskGenerator(SAMMasksConfig(**kw), model=sam)
    half = SAMMaskGenerator(SAMMasksConfig(mask_decoder_bf16=True, **kw), model=sam)
    assert half.decoder_dtype == torch.bfloat16
    assert all(p.dtype == torch.float32 for p in sam.mask_decoder.parameters())
    crop = make_image(seed=2)
    coords = torch.tensor([[[40.0, 30.0]], [[200.0, 120.0]], [[128.0, 100.0]]])
    labels = torch.ones(3, 1, dtype=torch.int)
    out = []
    for gen in (full, half):
        gen._set_image(crop)
        out.append(gen._decode(gen.predictor.transform.apply_coords_torch(coords, crop.shape[:2]), labels))
        gen.predictor.reset_image()
    (lo32, iou32), (lo16, iou16) = out
    assert lo16.dtype == torch.float32 and lo16.shape == lo32.shape == (3, 3, 64, 64)
    scale = lo32.abs().max()
    assert (lo16 - lo32).abs().max() < 0.05 * scale
    assert torch.corrcoef(torch.stack([lo16.flatten(), lo32.flatten()]))[0, 1] > 0.999
    assert (iou16 - iou32).abs().max() < 0.05 * iou32.abs().max()
    assert len(half(make_image())) > 0


def test_random_sam_with_default_thresholds_gives_no_masks_not_an_error():
    gen = SAMMaskGenerator(SAMMasksConfig(points_per_side=4, crop_n_layers=0, device="cpu"), model=tiny_sam())
    masks = gen(make_image())
    assert len(masks) == 0
    assert masks.label_maps.shape == (1, 96, 128) and (masks.label_maps == -1).all()


def test_sam_vit_b_random_init_builds():
    sam = load_sam("vit_b", None, random_init=True)
    assert sum(p.numel() for p in sam.image_encoder.parameters()) > 80_000_000


def test_missing_sam_checkpoint_names_file_and_download(tmp_path):
    missing = tmp_path / "sam_vit_h_4b8939.pth"
    with pytest.raises(ValueError, match="does not exist") as e:
        load_sam("vit_h", missing)
    assert str(missing) in str(e.value) and "dl.fbaipublicfiles.com" in str(e.value)


def test_no_sam_checkpoint_points_to_fallback():
    with pytest.raises(ValueError, match="Felzenszwalb"):
        load_sam("vit_b", None)


def test_garbage_file_is_not_a_sam_checkpoint(tmp_path):
    bad = tmp_path / "sam.pth"
    bad.write_bytes(b"this is not a checkpoint" * 10)
    with pytest.raises(ValueError, match="is not a SAM checkpoint") as e:
        load_sam("vit_b", bad)
    assert str(bad) in str(e.value)
    assert "weights_only" not in str(e.value)  # torch's advice to unpickle it unsafely is not passed on


@pytest.mark.parametrize("field, value", [
    ("points_per_side", 0), ("points_per_side", -4), ("points_per_side", 8.5), ("pred_iou_thresh", 1.5),
    ("stability_score_thresh", 2.0), ("box_nms_thresh", -1.0), ("crop_n_layers", -1), ("crop_overlap_ratio", 1.0),
    ("min_mask_region_area", -1), ("points_per_batch", 0), ("encoder_batch", True),
])
def test_bad_sam_settings_are_refused_by_name_before_any_image(field, value):
    with pytest.raises(ValueError, match=rf"SAMMasksConfig\.{field}={value!r}: give "):
        SAMMaskGenerator(SAMMasksConfig(device="cpu", **{field: value}), model=tiny_sam())


def test_other_weights_are_not_a_sam_checkpoint(tmp_path):
    other = tmp_path / "clip.pt"
    torch.save({"visual.conv1.weight": torch.zeros(2, 3)}, other)
    with pytest.raises(ValueError, match="is not a SAM vit_b checkpoint") as e:
        load_sam("vit_b", other)
    assert "sam_vit_b_01ec64.pth" in str(e.value)


def test_bad_levels_and_image():
    with pytest.raises(ValueError, match="mask levels"):
        FelzenszwalbMasksConfig(levels=("wholes",)).setup()
    with pytest.raises(ValueError, match=r"\[H, W, 3\] uint8"):
        FelzenszwalbMasksConfig().setup()(np.zeros((8, 8), np.float32))
    for field, value in (("scale", 0), ("scale", float("nan")), ("sigma", -1.0), ("min_area_fraction", 1.0)):
        with pytest.raises(ValueError, match=f"FelzenszwalbMasksConfig.{field}={value!r}"):
            FelzenszwalbMasksConfig(**{field: value}).setup()


# --------------------------------------------------------------------------- fallback


def test_fallback_separates_objects_and_levels_get_coarser():
    img = make_image(seed=4)
    masks = FelzenszwalbMasksConfig(levels=("whole", "part", "subpart"), scale=100).setup()(img)
    assert masks.label_maps.shape == (3, 96, 128)
    assert (masks.label_maps >= 0).all()  # a partition: every pixel has a region
    red = masks.label_maps[1][15:55, 20:65]
    blue = masks.label_maps[1][55:85, 85:115]
    red_id = torch.mode(red.flatten()).values
    blue_id = torch.mode(blue.flatten()).values
    assert red_id != blue_id
    assert (red == red_id).float().mean() > 0.9 and (blue == blue_id).float().mean() > 0.9
    from skimage import data

    photo = data.coffee()[::2, ::2].copy()
    levels = FelzenszwalbMasksConfig(levels=("whole", "part", "subpart")).setup()(photo).label_maps
    counts = [len(torch.unique(levels[i])) for i in range(3)]
    assert counts[0] < counts[1] < counts[2]


def test_points_per_batch_default_follows_the_device(monkeypatch):
    """1024 prompts a batch on a GPU with room for it, 256 on a smaller card, 32 on a CPU."""
    from types import SimpleNamespace

    from lang_splat_vdb.masks import default_points_per_batch

    assert default_points_per_batch(torch.device("cpu")) == 32
    for gib, want in ((80, 1024), (141, 1024), (40, 256), (24, 256)):
        monkeypatch.setattr(torch.cuda, "get_device_properties", lambda d, gib=gib: SimpleNamespace(total_memory=gib * 2**30))
        assert default_points_per_batch(torch.device("cuda", 0)) == want, gib


def test_device_names_torch_does_not_know_are_refused_with_the_choices():
    from lang_splat_vdb.masks import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="'bogus' is not a torch device: give auto, cpu, cuda"):
        resolve_device("bogus")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")
