"""Encoders: mask crops, open_clip loading (random ViT-B-16, the tiny trained model), errors."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from lang_splat_vdb.encode import (
    TINY_CLIP_CHECKPOINT,
    TINY_CLIP_MODEL,
    OpenCLIPEncoderConfig,
    mask_crops,
    tiny_clip_config,
)

ROOT = Path(__file__).resolve().parents[1]


def training_script():
    spec = importlib.util.spec_from_file_location("train_tiny_clip", ROOT / "scripts" / "train_tiny_clip.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny():
    return tiny_clip_config(device="cpu").setup()


# --------------------------------------------------------------------------- crops


def reference_crop(image: np.ndarray, mask: np.ndarray, size: int, mode: str, bg=(255, 255, 255)) -> np.ndarray:
    """The same crop by hand with PIL: box, background outside the mask, square pad, resize."""
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    patch = image[y0:y1, x0:x1].copy()
    if mode == "masked":
        patch[~mask[y0:y1, x0:x1]] = bg
    side = max(patch.shape[:2])
    square = Image.new("RGB", (side, side), tuple(bg))
    square.paste(Image.fromarray(patch), ((side - patch.shape[1]) // 2, (side - patch.shape[0]) // 2))
    return np.asarray(square.resize((size, size), Image.BICUBIC)).astype(np.float32) / 255


def test_masked_crop_is_object_on_white_padded_square():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    image[10:30, 10:50] = (220, 30, 30)
    mask = np.zeros((60, 80), bool)
    mask[10:30, 10:50] = True  # a 20 x 40 box: padded to 40 x 40
    mask[20:22, 10:20] = False  # a notch: shows white in masked mode
    crop = mask_crops(image, torch.from_numpy(mask)[None], 40, "masked")[0].permute(1, 2, 0).numpy()
    assert crop.shape == (40, 40, 3)
    np.testing.assert_allclose(crop[:8], 1.0, atol=1e-6)  # padding above the box
    np.testing.assert_allclose(crop[-8:], 1.0, atol=1e-6)  # and below
    np.testing.assert_allclose(crop[20, 30], np.array([220, 30, 30]) / 255, atol=0.02)
    np.testing.assert_allclose(crop[20, 3], 1.0, atol=0.02)  # the notch
    np.testing.assert_allclose(crop, reference_crop(image, mask, 40, "masked"), atol=0.05)


def test_box_crop_keeps_the_box_and_matches_pil():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, (50, 70, 3), dtype=np.uint8)
    mask = np.zeros((50, 70), bool)
    mask[5:45, 20:30] = True
    mask[5:10, 20:25] = False
    for size in (32, 224):
        crop = mask_crops(image, torch.from_numpy(mask)[None], size, "box")[0].permute(1, 2, 0).numpy()
        ref = reference_crop(image, mask, size, "box")
        assert np.abs(crop - ref).mean() < 0.02
    # In box mode the pixels under the notch are the image's own, not white.
    crop = mask_crops(image, torch.from_numpy(mask)[None], 40, "box")[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(crop[0, 15], image[5, 20] / 255, atol=1e-6)


def test_background_colour_and_empty_mask():
    image = np.zeros((10, 10, 3), np.uint8)
    masks = torch.zeros(2, 10, 10, dtype=torch.bool)
    masks[0, 4:6, 2:8] = True
    crops = mask_crops(image, masks, 16, "masked", background=(0, 128, 255))
    np.testing.assert_allclose(crops[0, :, 0, 0].numpy(), [0, 128 / 255, 1], atol=1e-6)
    np.testing.assert_allclose(crops[1].numpy(), np.array([0, 128 / 255, 1])[:, None, None].repeat(16, 1).repeat(16, 2), atol=1e-6)
    with pytest.raises(ValueError, match="crop mode"):
        mask_crops(image, masks, 16, "cutout")


# --------------------------------------------------------------------------- open_clip, random weights


def test_random_vit_b_16_embeds_masks_and_text():
    enc = OpenCLIPEncoderConfig(pretrained=None, device="cpu", batch_size=2).setup()
    assert enc.model_name == "ViT-B-16" and enc.embed_dim == 512 and enc.image_size == 224
    rng = np.random.default_rng(2)
    image = rng.integers(0, 255, (40, 60, 3), dtype=np.uint8)
    masks = torch.from_numpy(rng.random((3, 40, 60)) < 0.3)
    emb = enc.encode_masks(image, masks)
    assert emb.shape == (3, 512) and emb.dtype == torch.float32
    torch.testing.assert_close(emb.norm(dim=1), torch.ones(3))
    # Batching does not change the result.
    enc.config.batch_size = 64
    torch.testing.assert_close(enc.encode_masks(image, masks), emb, atol=1e-4, rtol=0)
    txt = enc.encode_text(["a cat", "a mug"])
    assert txt.shape == (2, 512)
    torch.testing.assert_close(txt.norm(dim=1), torch.ones(2))
    assert enc.encode_masks(image, masks[:0]).shape == (0, 512)


def test_half_precision_tower_takes_its_own_input_dtype():
    # fp16 is what "auto" picks on CUDA; open_clip converts the layers' weights but keeps
    # class_embedding in float32, so the input dtype must come from the first layer.
    rng = np.random.default_rng(5)
    image = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    masks = torch.from_numpy(rng.random((2, 48, 64)) < 0.4)
    half = tiny_clip_config(precision="fp16", device="cpu").setup()
    full = tiny_clip_config(precision="fp32", device="cpu").setup()
    assert half.dtype == torch.float16
    emb = half.encode_masks(image, masks)
    assert emb.dtype == torch.float32
    assert torch.all((emb * full.encode_masks(image, masks)).sum(1) > 0.99)


def test_settings_identify_what_changes_embeddings():
    a = OpenCLIPEncoderConfig().settings()
    assert a == OpenCLIPEncoderConfig(device="cpu", batch_size=7, precision="fp32").settings()
    assert a["model_name"] == "ViT-B-16" and a["weights"] == "laion2b_s34b_b88k" and a["embed_dim"] == 512
    assert a != OpenCLIPEncoderConfig(crop="box").settings()
    assert a != OpenCLIPEncoderConfig(pretrained="openai").settings()


# --------------------------------------------------------------------------- bad input


def test_missing_checkpoint_names_file_and_how_to_get_one(tmp_path):
    missing = tmp_path / "open_clip_model.safetensors"
    with pytest.raises(ValueError, match="does not exist") as e:
        OpenCLIPEncoderConfig(pretrained=str(missing)).setup()
    assert str(missing) in str(e.value) and "laion2b_s34b_b88k" in str(e.value)


def test_unknown_tag_and_model(tmp_path):
    with pytest.raises(ValueError, match="neither a pretrained tag") as e:
        OpenCLIPEncoderConfig(pretrained="laion5b").setup()
    assert "laion2b_s34b_b88k" in str(e.value)
    with pytest.raises(ValueError, match="did you mean"):
        OpenCLIPEncoderConfig(model_name="ViT-B16").setup()


def test_file_that_is_not_a_clip_checkpoint(tmp_path):
    garbage = tmp_path / "weights.pt"
    garbage.write_bytes(b"\x00not a checkpoint" * 100)
    with pytest.raises(ValueError, match="is not an open_clip LSVDB-Tiny checkpoint") as e:
        OpenCLIPEncoderConfig(model_name=TINY_CLIP_MODEL, pretrained=str(garbage)).setup()
    assert str(garbage) in str(e.value)
    sam_like = tmp_path / "sam_vit_b.pth"
    torch.save({"image_encoder.patch_embed.proj.weight": torch.zeros(4, 3, 16, 16)}, sam_like)
    with pytest.raises(ValueError, match="is not an open_clip"):
        OpenCLIPEncoderConfig(model_name=TINY_CLIP_MODEL, pretrained=str(sam_like)).setup()


# --------------------------------------------------------------------------- the tiny trained model


def test_tiny_model_loads_through_open_clip_like_a_real_checkpoint():
    import open_clip

    import lang_splat_vdb.encode as encode

    encode._open_clip()
    assert TINY_CLIP_MODEL in open_clip.list_models()
    model, _, preprocess = open_clip.create_model_and_transforms(TINY_CLIP_MODEL, pretrained=str(TINY_CLIP_CHECKPOINT))
    state = torch.load(TINY_CLIP_CHECKPOINT, weights_only=True)
    torch.testing.assert_close(model.logit_scale.detach(), state["logit_scale"].float())
    assert TINY_CLIP_CHECKPOINT.stat().st_size < 8e6


def test_tiny_model_zero_shot_accuracy_on_held_out_views(tiny):
    script = training_script()
    meta = json.loads((TINY_CLIP_CHECKPOINT.parent / "training.json").read_text())
    assert list(meta["concepts"]) == list(script.CONCEPTS) and len(script.CONCEPTS) >= 8
    views, labels = script.held_out_views(script.photo_tensor(), per_concept=12)
    acc = script.zero_shot_accuracy(tiny.model, tiny.tokenizer, views, labels)
    assert acc >= 0.85, acc


def test_tiny_model_keeps_backgrounds_away_from_every_concept(tiny):
    """Floors, walls and sky (textures of no concept) score well below a concept's own views,
    so a cosine threshold can tell them apart."""
    script = training_script()
    views, labels = script.held_out_views(script.photo_tensor(), per_concept=8)
    q = script.cosine_report(tiny.model, tiny.tokenizer, views, labels, script.held_out_backgrounds(48))
    right_median, background_median = q["right_concept"][1], q["best_concept_on_background"][1]
    assert background_median < right_median - 0.2, q


def test_text_cat_is_nearest_the_cat_crop(tiny):
    """Whole photos, cut out by a circular mask, in one image: each word finds its photo."""
    script = training_script()
    names = list(script.CONCEPTS)
    tile = 96
    cols = (len(names) + 1) // 2
    image = np.full((tile * 2, tile * cols, 3), 127, np.uint8)
    yy, xx = np.mgrid[:tile, :tile]
    disc = (yy - tile / 2) ** 2 + (xx - tile / 2) ** 2 < (tile / 2 - 4) ** 2
    masks = []
    for i, name in enumerate(names):
        photo = np.asarray(Image.fromarray(script.load_photo(script.CONCEPTS[name])).resize((tile, tile), Image.BILINEAR))
        r, c = divmod(i, cols)
        image[r * tile : (r + 1) * tile, c * tile : (c + 1) * tile][disc] = photo[disc]
        m = np.zeros(image.shape[:2], bool)
        m[r * tile : (r + 1) * tile, c * tile : (c + 1) * tile] = disc
        masks.append(m)
    emb = tiny.encode_masks(image, torch.from_numpy(np.stack(masks)))
    txt = tiny.encode_text(names)
    assert emb.shape == (len(names), 64) and tiny.embed_dim == 64
    sim = txt @ emb.T  # [words, crops]
    assert sim[names.index("cat")].argmax() == names.index("cat")
    correct = (sim.argmax(1) == torch.arange(len(names))).float().mean()
    assert correct >= 11 / 13, sim.argmax(1)


def test_open_clip_is_imported_without_wandb_which_stays_importable():
    """timm would import wandb (3 s) on open_clip's import; the encoder keeps it out, and a
    later `import wandb` (nerfstudio's) still works."""
    import subprocess
    import sys

    code = ("import sys; from lang_splat_vdb.encode import _open_clip; _open_clip(); "
            "print('wandb' in sys.modules); import wandb; print(wandb.__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.split() == ["False", "wandb"]
