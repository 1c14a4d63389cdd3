"""PointPromptDecoder answers as segment-anything's MaskDecoder does (multimask output), on
shrunk and full-size random decoders, in float32 and bfloat16, and inside the mask generator."""

import copy

import pytest
import torch

from lang_splat_vdb.masks import SAMMaskGenerator, SAMMasksConfig
from lang_splat_vdb.sam_decoder import PointPromptDecoder

from test_masks import make_image, tiny_sam


def random_decoder(dim, depth, heads, mlp_dim, grid, iou_depth=3, iou_hidden=256, seed=0):
    """segment-anything's MaskDecoder + PromptEncoder with random weights; grid = the image
    embedding's side (64 for SAM's 1024 px input)."""
    from segment_anything.modeling import MaskDecoder, PromptEncoder, TwoWayTransformer

    torch.manual_seed(seed)
    decoder = MaskDecoder(num_multimask_outputs=3, transformer=TwoWayTransformer(depth=depth, embedding_dim=dim, mlp_dim=mlp_dim, num_heads=heads),
                          transformer_dim=dim, iou_head_depth=iou_depth, iou_head_hidden_dim=iou_hidden).eval()
    prompts = PromptEncoder(embed_dim=dim, image_embedding_size=(grid, grid), input_image_size=(16 * grid, 16 * grid), mask_in_chans=16).eval()
    return decoder, prompts


def point_prompts(prompts, b, points=1, seed=1):
    """b prompts of `points` points each (the first positive, the others negative), as the
    automatic generator asks: -> (image embedding, image pe, sparse [B, P, C], dense [B, C, h, w])."""
    g = torch.Generator().manual_seed(seed)
    h, w = prompts.image_embedding_size
    image = torch.randn(1, prompts.embed_dim, h, w, generator=g)
    coords = torch.rand(b, points, 2, generator=g) * torch.tensor(prompts.input_image_size[::-1], dtype=torch.float32)
    labels = torch.zeros(b, points, dtype=torch.int)
    labels[:, 0] = 1
    with torch.no_grad():
        sparse, dense = prompts(points=(coords, labels), boxes=None, masks=None)
        return image, prompts.get_dense_pe(), sparse, dense


def stock(decoder, image, pe, sparse, dense):
    with torch.no_grad():
        return decoder(image_embeddings=image, image_pe=pe, sparse_prompt_embeddings=sparse,
                       dense_prompt_embeddings=dense, multimask_output=True)


def relative_error(got, want):
    return ((got.float() - want.float()).abs().max() / want.float().abs().max()).item()


@pytest.mark.parametrize("dim, depth, heads, mlp_dim, grid, iou_depth, iou_hidden, points", [
    (32, 1, 2, 64, 16, 2, 32, 1),  # tiny_sam's decoder
    (32, 2, 2, 64, 16, 2, 32, 1),
    (32, 3, 4, 64, 16, 3, 32, 3),  # more blocks, more heads, 3 points a prompt
    (256, 2, 8, 2048, 64, 3, 256, 1),  # SAM's decoder (the same for vit_b, vit_l, vit_h)
])
def test_float32_answers_match_stock_decoder(dim, depth, heads, mlp_dim, grid, iou_depth, iou_hidden, points):
    decoder, prompts = random_decoder(dim, depth, heads, mlp_dim, grid, iou_depth, iou_hidden)
    image, pe, sparse, dense = point_prompts(prompts, b=5, points=points)
    want_logits, want_iou = stock(decoder, image, pe, sparse, dense)
    logits, iou = PointPromptDecoder(decoder)(image, pe, sparse, dense[:1])
    assert logits.shape == want_logits.shape == (5, 3, 4 * grid, 4 * grid) and iou.shape == want_iou.shape == (5, 3)
    assert logits.dtype == iou.dtype == torch.float32
    assert relative_error(logits, want_logits) < 1e-4
    assert relative_error(iou, want_iou) < 1e-4


def test_each_prompt_answers_alone_as_in_a_batch():
    """Prompts do not see each other: a prompt decoded in a batch of 6 gets what it gets alone."""
    decoder, prompts = random_decoder(32, 2, 2, 64, 16, 2, 32)
    image, pe, sparse, dense = point_prompts(prompts, b=6)
    ours = PointPromptDecoder(decoder)
    logits, iou = ours(image, pe, sparse, dense[:1])
    alone_logits, alone_iou = ours(image, pe, sparse[4:5], dense[:1])
    torch.testing.assert_close(alone_logits, logits[4:5], rtol=1e-5, atol=1e-5 * logits.abs().max().item())
    torch.testing.assert_close(alone_iou, iou[4:5], rtol=1e-5, atol=1e-6)


def test_bfloat16_answers_are_as_close_to_float32_as_stock_bfloat16_ones():
    """On SAM's full-size decoder, bfloat16 weights: our answers are within bfloat16 precision of
    the float32 ones, no further off than the stock decoder's own bfloat16 copy."""
    decoder, prompts = random_decoder(256, 2, 8, 2048, 64)
    image, pe, sparse, dense = point_prompts(prompts, b=4)
    want_logits, want_iou = stock(decoder, image, pe, sparse, dense)
    bf = torch.bfloat16
    half = copy.deepcopy(decoder).to(bf)
    stock_logits, stock_iou = stock(half, image.to(bf), pe.to(bf), sparse.to(bf), dense.to(bf))
    ours = PointPromptDecoder(decoder, dtype=bf)
    assert all(p.dtype == torch.float32 for p in decoder.parameters())  # read, not cast
    logits, iou = ours(image.to(bf), pe.to(bf), sparse.to(bf), dense[:1].to(bf))
    assert logits.dtype == iou.dtype == bf
    assert relative_error(logits, want_logits) < max(0.03, 1.5 * relative_error(stock_logits, want_logits))
    assert relative_error(iou, want_iou) < max(0.03, 1.5 * relative_error(stock_iou, want_iou))
    assert torch.corrcoef(torch.stack([logits.float().flatten(), want_logits.flatten()]))[0, 1] > 0.999


def test_mask_generator_decodes_what_stock_predictor_answers():
    """SAMMaskGenerator decodes with PointPromptDecoder: its candidates (low-res logits and
    predicted IoU of SAM's three answers) are what segment-anything's SamPredictor, running the
    stock decoder, answers for the same points."""
    from segment_anything import SamPredictor

    gen = SAMMaskGenerator(SAMMasksConfig(points_per_side=4, crop_n_layers=0, device="cpu"), model=tiny_sam(seed=2))
    assert isinstance(gen.decoder, PointPromptDecoder)
    crop = make_image(seed=2)
    points = torch.tensor([[[40.0, 30.0]], [[120.0, 80.0]], [[64.0, 50.0]], [[5.0, 90.0]]])
    labels = torch.ones(4, 1, dtype=torch.int)
    gen._set_image(crop)
    coords = gen.predictor.transform.apply_coords_torch(points, crop.shape[:2])
    logits, iou = gen._decode(coords, labels)
    predictor = SamPredictor(tiny_sam(seed=2))
    predictor.set_image(crop)
    with torch.no_grad():
        _, want_iou, want_logits = predictor.predict_torch(coords, labels, multimask_output=True, return_logits=True)
    assert logits.shape == want_logits.shape == (4, 3, 64, 64)
    assert relative_error(logits, want_logits) < 1e-4
    assert relative_error(iou, want_iou) < 1e-4


def test_two_images_or_one_dense_prompt_per_point_is_refused():
    decoder, prompts = random_decoder(32, 1, 2, 64, 16, 2, 32)
    image, pe, sparse, dense = point_prompts(prompts, b=3)
    ours = PointPromptDecoder(decoder)
    with pytest.raises(ValueError, match=r"image_embedding must be \[1, C, h, w\], got \[2, 32, 16, 16\]"):
        ours(image.expand(2, -1, -1, -1), pe, sparse, dense[:1])
    with pytest.raises(ValueError, match=r"dense_prompt_embedding must be \[1, C, h, w\], got \[3, 32, 16, 16\]"):
        ours(image, pe, sparse, dense)


def test_decoder_of_another_layout_is_refused_with_what_differs():
    decoder, _ = random_decoder(32, 1, 2, 64, 16, 2, 32)
    decoder.output_upscaling = torch.nn.Sequential(torch.nn.Upsample(scale_factor=4))
    with pytest.raises(TypeError, match="output_upscaling is not .*own forward"):
        PointPromptDecoder(decoder)
    with pytest.raises(TypeError, match="Linear has no iou_token"):
        PointPromptDecoder(torch.nn.Linear(2, 2))
