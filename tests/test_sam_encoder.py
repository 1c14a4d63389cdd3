"""SDPAImageEncoder embeds images as segment-anything's ImageEncoderViT does, on shrunk and
full-width random encoders, in float32 and bfloat16, alone or in a batch, and inside the mask
generator."""

from functools import partial

import numpy as np
import pytest
import torch

from lang_splat_vdb.masks import SAMMaskGenerator, SAMMasksConfig
from lang_splat_vdb.sam_encoder import SDPAImageEncoder, layout_problem, relative_position_bias, sam_input

from test_masks import _PoolEncoder, make_image, tiny_sam


def random_encoder(dim, depth, heads, size, window, global_blocks, rel_pos=True, abs_pos=True, out_chans=32, seed=0):
    """segment-anything's ImageEncoderViT with random weights, its relative and absolute position
    embeddings and norms randomised too (they start as zeros and ones, which would hide errors)."""
    from segment_anything.modeling import ImageEncoderViT

    torch.manual_seed(seed)
    encoder = ImageEncoderViT(img_size=size, patch_size=16, embed_dim=dim, depth=depth, num_heads=heads, mlp_ratio=4,
                              out_chans=out_chans, qkv_bias=True, norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
                              use_abs_pos=abs_pos, use_rel_pos=rel_pos, window_size=window, global_attn_indexes=global_blocks).eval()
    with torch.no_grad():
        for name, p in encoder.named_parameters():
            if "rel_pos" in name or "pos_embed" in name:
                p.normal_(0, 0.5)
            elif "norm" in name or "neck.1" in name or "neck.3" in name:
                p.add_(0.2 * torch.randn_like(p))
    return encoder


def images(b, size, seed=1):
    return torch.randn(b, 3, size, size, generator=torch.Generator().manual_seed(seed))


def stock(encoder, x):
    with torch.no_grad():
        return encoder(x)


def relative_error(got, want):
    return ((got.float() - want.float()).abs().max() / want.float().abs().max()).item()


@pytest.mark.parametrize("dim, depth, heads, size, window, global_blocks, rel_pos, abs_pos", [
    (32, 1, 2, 256, 4, (0,), True, True),  # tiny_sam's encoder: one global block
    (32, 3, 2, 256, 6, (1,), True, True),  # 16x16 tokens in 6x6 windows: padded to 18x18
    (64, 2, 4, 192, 14, (), True, True),  # 12x12 tokens in one padded 14x14 window
    (48, 2, 3, 128, 3, (0,), False, False),  # no position embeddings at all
    (1280, 2, 16, 512, 14, (1,), True, True),  # vit_h's width and heads, 2 blocks, 32x32 tokens
])
def test_float32_embeddings_match_stock_encoder(dim, depth, heads, size, window, global_blocks, rel_pos, abs_pos):
    encoder = random_encoder(dim, depth, heads, size, window, global_blocks, rel_pos, abs_pos)
    x = images(2, size)
    want = stock(encoder, x)
    got = SDPAImageEncoder(encoder)(x)
    assert got.shape == want.shape == (2, 32, size // 16, size // 16) and got.dtype == torch.float32
    assert relative_error(got, want) < 1e-5


def test_relative_position_bias_is_the_term_stock_adds_to_the_scores():
    """On a non-square grid (3 x 5 tokens), with 2 heads of width 4: our attention mask equals the
    decomposed relative-position term segment-anything adds to the attention scores."""
    from segment_anything.modeling.image_encoder import add_decomposed_rel_pos, get_rel_pos

    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 2, 15, 4, generator=g)  # [N, H, L, d]
    rel_h, rel_w = torch.randn(5, 4, generator=g), torch.randn(9, 4, generator=g)
    want = add_decomposed_rel_pos(torch.zeros(4, 15, 15), q.flatten(0, 1), rel_h, rel_w, (3, 5), (3, 5))
    got = relative_position_bias(q, get_rel_pos(3, 3, rel_h), get_rel_pos(5, 5, rel_w), (3, 5))
    assert got.shape == (2, 2, 15, 15)
    torch.testing.assert_close(got.flatten(0, 1), want)


def test_each_image_embeds_alone_as_in_a_batch():
    """Images do not see each other: one embedded in a batch of 3 gets what it gets alone."""
    encoder = random_encoder(32, 3, 2, 256, 6, (1,))
    ours = SDPAImageEncoder(encoder)
    x = images(3, 256)
    batch = ours(x)
    for i in range(3):
        torch.testing.assert_close(ours(x[i : i + 1]), batch[i : i + 1], rtol=1e-5, atol=1e-6)


def test_bfloat16_embeddings_are_as_close_to_float32_as_stock_autocast_ones():
    """vit_h's width, bfloat16 weights: within bfloat16 precision of the float32 embedding, no
    further off than segment-anything's encoder under bfloat16 autocast (CPU autocast here; the
    generator uses CUDA's), and the encoder passed in keeps its float32 weights."""
    encoder = random_encoder(1280, 3, 16, 448, 14, (1,), out_chans=256)
    x = images(1, 448)
    want = stock(encoder, x)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        autocast = encoder(x)
    got = SDPAImageEncoder(encoder, torch.bfloat16)(x)
    assert got.dtype == torch.bfloat16
    assert all(p.dtype == torch.float32 for p in encoder.parameters())
    assert relative_error(got, want) < max(0.02, 1.5 * relative_error(autocast, want))
    assert torch.corrcoef(torch.stack([got.float().flatten(), want.flatten()]))[0, 1] > 0.9995


def test_mask_generator_sets_the_image_as_stock_predictor_does():
    """SAMMaskGenerator encodes with SDPAImageEncoder: after _set_image the predictor holds what
    segment-anything's SamPredictor.set_image computes (features, input and original size)."""
    from segment_anything import SamPredictor

    sam = tiny_sam(seed=3)
    with torch.no_grad():  # non-zero relative positions, so that they are checked
        for blk in sam.image_encoder.blocks:
            blk.attn.rel_pos_h.normal_(0, 0.5)
            blk.attn.rel_pos_w.normal_(0, 0.5)
    gen = SAMMaskGenerator(SAMMasksConfig(points_per_side=4, crop_n_layers=0, device="cpu"), model=sam)
    assert isinstance(gen.encoder, SDPAImageEncoder)
    crop = make_image(h=70, w=110, seed=4)
    gen._set_image(crop)
    predictor = SamPredictor(sam)
    predictor.set_image(crop)
    assert gen.predictor.input_size == predictor.input_size and gen.predictor.original_size == predictor.original_size
    assert gen.predictor.is_image_set
    assert relative_error(gen.predictor.features, predictor.features) < 1e-5


def test_masks_are_the_same_with_either_encoder():
    """The generator (1 + 4 crops) keeps the same candidates in every crop (boxes, predicted IoU,
    low-res logits) and gives the same masks and label maps through our encoder as through
    segment-anything's, on the random tiny SAM (no NMS, so that candidates are many)."""
    from segment_anything.utils.amg import generate_crop_boxes

    sam = tiny_sam(seed=1)
    kw = dict(points_per_side=6, crop_n_layers=1, pred_iou_thresh=0.0, stability_score_thresh=0.0, box_nms_thresh=1.0, device="cpu")
    img = make_image(seed=5)
    ours = SAMMaskGenerator(SAMMasksConfig(image_encoder="sdpa", **kw), model=sam)
    theirs = SAMMaskGenerator(SAMMasksConfig(image_encoder="stock", **kw), model=sam)
    assert ours.encoder is not None and theirs.encoder is None
    boxes, layers = generate_crop_boxes(img.shape[:2], 1, ours.config.crop_overlap_ratio)
    total = 0
    for crop_id, (box, layer) in enumerate(zip(boxes, layers)):
        a, b = ours._crop_candidates(img, box, layer, crop_id), theirs._crop_candidates(img, box, layer, crop_id)
        assert torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["members"], b["members"])
        torch.testing.assert_close(a["iou"], b["iou"], rtol=1e-5, atol=1e-6)
        scale = b["lowres"].abs().max().item() if b["lowres"].numel() else 1.0  # random SAM: crops may keep none
        torch.testing.assert_close(a["lowres"], b["lowres"], rtol=1e-4, atol=1e-4 * scale)
        total += a["iou"].numel()
    assert total > 50
    a, b = ours(img), theirs(img)
    assert len(b) > 0
    assert torch.equal(a.segmentations, b.segmentations) and torch.equal(a.label_maps, b.label_maps)


def test_bfloat16_generator_encodes_on_a_copy_and_gives_masks():
    sam = tiny_sam(seed=1)
    kw = dict(points_per_side=4, crop_n_layers=0, pred_iou_thresh=0.0, stability_score_thresh=0.0, device="cpu")
    gen = SAMMaskGenerator(SAMMasksConfig(image_encoder_bf16=True, **kw), model=sam)
    assert gen.encoder.dtype == torch.bfloat16
    assert all(p.dtype == torch.float32 for p in sam.image_encoder.parameters())
    full = SAMMaskGenerator(SAMMasksConfig(**kw), model=sam)
    crop = make_image(seed=2)
    gen._set_image(crop)
    full._set_image(crop)
    assert gen.predictor.features.dtype == torch.float32  # the decoder's dtype
    assert relative_error(gen.predictor.features, full.predictor.features) < 0.05
    assert len(gen(make_image())) > 0


def test_other_encoders_run_their_own_forward():
    """A SAM whose encoder is not laid out as ImageEncoderViT (e.g. MobileSAM's, a test's
    stand-in) falls back to the stock path; SDPAImageEncoder refuses it, saying what differs."""
    from test_masks import colour_sam

    gen = SAMMaskGenerator(SAMMasksConfig(points_per_side=4, crop_n_layers=0, device="cpu"), model=colour_sam())
    assert gen.encoder is None
    assert len(gen(make_image())) > 0
    assert "_PoolEncoder has no patch_embed" in layout_problem(_PoolEncoder())
    with pytest.raises(TypeError, match="_PoolEncoder has no patch_embed.*own forward"):
        SDPAImageEncoder(_PoolEncoder())
    encoder = random_encoder(32, 1, 2, 64, 2, ())
    encoder.neck = torch.nn.Sequential(torch.nn.Identity())
    with pytest.raises(TypeError, match=r"neck is not \(1x1 Conv2d"):
        SDPAImageEncoder(encoder)


def test_bad_images_are_refused_with_the_shape_expected():
    ours = SDPAImageEncoder(random_encoder(32, 1, 2, 64, 2, ()))
    with pytest.raises(ValueError, match=r"encodes \[B, 3, 64, 64\] float images .* got \[3, 64, 64\]"):
        ours(torch.zeros(3, 64, 64))
    with pytest.raises(ValueError, match=r"got \[1, 3, 48, 64\] torch.float32: resize the longest side to 64"):
        ours(torch.zeros(1, 3, 48, 64))
    with pytest.raises(ValueError, match=r"got \[1, 3, 64, 64\] torch.uint8"):
        ours(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match="weights are on cpu, the images on meta"):
        ours(torch.zeros(1, 3, 64, 64, device="meta"))


def test_sam_input_is_what_the_predictor_feeds_its_encoder():
    from segment_anything import SamPredictor

    sam = tiny_sam()
    predictor = SamPredictor(sam)
    crops = [make_image(h=60, w=128, seed=1), make_image(h=128, w=90, seed=2)]
    batch, sizes = sam_input(crops, predictor)
    assert batch.shape == (2, 3, 256, 256) and batch.dtype == torch.float32
    for crop, x, size in zip(crops, batch, sizes):
        resized = torch.as_tensor(predictor.transform.apply_image(crop)).permute(2, 0, 1)[None]
        assert size == tuple(resized.shape[-2:])
        torch.testing.assert_close(x[None], sam.preprocess(resized))
    assert np.all(batch[0, :, sizes[0][0]:].numpy() == 0)  # padded below the resized crop


def test_crops_encoded_together_give_the_masks_of_crops_encoded_one_by_one():
    """encoder_batch=5 encodes the image and its 4 crops in one call: the same embeddings and
    masks as one crop a call."""
    sam = tiny_sam(seed=1)
    kw = dict(points_per_side=6, crop_n_layers=1, pred_iou_thresh=0.0, stability_score_thresh=0.0, box_nms_thresh=1.0, device="cpu")
    img = make_image(seed=5)
    gen = SAMMaskGenerator(SAMMasksConfig(encoder_batch=5, **kw), model=sam)
    crops = [np.ascontiguousarray(img[y0:y1, x0:x1]) for x0, y0, x1, y1 in ([0, 0, 128, 96], [0, 0, 80, 64], [40, 30, 128, 96])]
    together, alone = gen._encode_crops(crops), [gen._encode_crops([c])[0] for c in crops]
    for (f, size), (g, size_alone) in zip(together, alone):
        assert size == size_alone
        torch.testing.assert_close(f, g, rtol=1e-5, atol=1e-6)
    a, b = gen(img), SAMMaskGenerator(SAMMasksConfig(encoder_batch=1, **kw), model=sam)(img)
    assert len(b) > 0
    assert torch.equal(a.segmentations, b.segmentations) and torch.equal(a.label_maps, b.label_maps)


@pytest.mark.parametrize("name", ["points_per_batch", "encoder_batch"])
def test_batch_sizes_below_one_are_refused(name):
    with pytest.raises(ValueError, match=f"{name}=0"):
        SAMMaskGenerator(SAMMasksConfig(device="cpu", **{name: 0}), model=tiny_sam(seed=1))
