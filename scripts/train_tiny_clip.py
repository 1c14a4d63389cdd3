"""Train the project's tiny open_clip model on scikit-image's photos (CPU, a few minutes).

The model is a real open_clip CLIP (config lang_splat_vdb/assets/tiny_clip/LSVDB-Tiny.json,
registered with open_clip.add_model_config): a ModifiedResNet image tower (RN50's design, one
block per stage, width 16, 64 x 64 input; it learnt these textures in half the steps a ViT of
the same cost needed) and a 2-layer text transformer over open_clip's usual tokenizer. It is
trained contrastively from scratch with a fixed seed so that the project's end-to-end tests
can check meaning: the text "cat" is nearest to crops of the cat photo. It knows only
CONCEPTS below; the synthetic scenes texture their objects with the same photos and name
them with the same words.

Every training view goes through the pipeline's own crop function
(lang_splat_vdb.encode.mask_crops), so the model sees what the pipeline shows it: an object
(a warped, shaded, blurred part of a photo inside a random silhouette on a random
background) cut out onto white ("masked") or its box
crop ("box"), padded square. A quarter of the views are backgrounds (checkerboard floors,
stripes, ramps, smooth noise, flat colours, white): they are trained to match LERF's
negatives and to stay below cosine 0.25 to every concept, so that floors, walls and sky do
not answer a query.

15% of every batch comes from crops of rendered synthetic scenes as the mapping makes them
(`--scenes 12 --scene-share 0.15`, the defaults): Felzenszwalb regions of the renders, cut out
by mask_crops and labelled by the object that fills at least 70% of the region (floor regions
are backgrounds); the scenes' seeds (1000 and up) are none of the evaluation's, the demo's or
the tests'. Measured (session 7), `lsvdb eval --variants masks` on the six default scenes,
loc. acc. / top-1 / count acc. / precision / absent clean: photos only (`--scenes 0`, the
checkpoint before) at its 0.50 threshold 44 / 42 / 26 / 75 / 87%; with scene crops at 0.45
(query.py) 72 / 68 / 48 / 91 / 100%; held-out photo accuracy 0.900 against 0.895.

    .venv/bin/python scripts/train_tiny_clip.py            # writes the committed checkpoint
    .venv/bin/python scripts/train_tiny_clip.py --eval-only

Prints zero-shot accuracy on held-out views (another random seed than training) and the
cosines a query threshold has to separate; writes both into training.json. Measured on the
project machine: 218 s with both cores free (~60 s to map the 12 scenes' crops, 155 s of
training), zero-shot accuracy 0.895 over 13 concepts.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Dict, Tuple

import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lang_splat_vdb.encode import TINY_CLIP_CHECKPOINT, TINY_CLIP_MODEL, _open_clip, mask_crops  # noqa: E402
from lang_splat_vdb.synthetic import CONCEPTS as SCENE_CONCEPTS  # noqa: E402

# The concepts: synthetic.CONCEPTS (word -> skimage.data photo, the scenes' object textures),
# in its order, less "gravel": at 64 x 64 and blurred it is the same grey noise as "grass",
# and the tiny model confused them half of the time.
UNTRAINED = ("gravel",)
CONCEPTS: Dict[str, str] = {word: photo for word, photo in SCENE_CONCEPTS.items() if word not in UNTRAINED}
TEMPLATES = ("{}", "a {}", "the {}", "a photo of a {}", "a picture of the {}", "a rendering of a {}", "a {} in the scene")
EVAL_TEMPLATE = "a photo of a {}"
# LERF's canonical negatives: trained as texts that match no view, so relevancy works.
NEGATIVES = ("object", "things", "stuff", "texture")

BACKGROUND_MAX_COSINE = 0.25  # background views are pushed below this cosine to every concept

CANVAS = 96  # views are composed at this size, then cropped to the model's 64 x 64
PHOTO = 192  # photos are resampled to this square before warping


def load_photo(name: str) -> np.ndarray:
    """skimage.data.<name> as [H, W, 3] uint8 RGB."""
    import skimage.data

    im = getattr(skimage.data, name)()
    if isinstance(im, tuple):  # stereo_motorcycle gives (left, right, disparity)
        im = im[0]
    im = np.asarray(im)
    if im.dtype == bool:
        im = im.astype(np.uint8) * 255
    if im.dtype != np.uint8:
        im = (np.clip(im, 0, 1) * 255).astype(np.uint8)
    if im.ndim == 2:
        im = np.stack([im] * 3, -1)
    return np.ascontiguousarray(im[..., :3])


def photo_tensor() -> torch.Tensor:
    """[K, 3, PHOTO, PHOTO] float in [0, 1], one per concept, in CONCEPTS order."""
    out = []
    for name in CONCEPTS.values():
        x = torch.from_numpy(load_photo(name)).permute(2, 0, 1).float()[None] / 255
        out.append(F.interpolate(x, size=(PHOTO, PHOTO), mode="bilinear", antialias=True, align_corners=False)[0])
    return torch.stack(out)


def photo_aspects() -> torch.Tensor:
    """[K] width / height of each concept's photo (photo_tensor squashes them square)."""
    return torch.tensor([load_photo(name).shape[1] / load_photo(name).shape[0] for name in CONCEPTS.values()])


def _rand(g: torch.Generator, n: int, lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)


def make_views(photos: torch.Tensor, labels: torch.Tensor, g: torch.Generator, size: int = 64,
               aspects: torch.Tensor | None = None) -> torch.Tensor:
    """Augmented views of the photos, cropped by the pipeline's mask_crops.

    photos: [K, 3, P, P]; labels: [B] concept index; aspects: [K] the photos' true width /
    height (None: square), so that views sample them undistorted and a fifth of the views
    show the whole photo in its own shape (as a picture pasted on a wall).
    Returns [B, 3, size, size] in [0, 1].
    """
    b = labels.shape[0]
    s = CANVAS
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, s), torch.linspace(-1, 1, s), indexing="ij")
    # Object texture: a warped part of the photo (zoom 0.25-1 of it, rotated, stretched, flipped).
    zoom = _rand(g, b, 0.35, 1.0)
    ang = _rand(g, b, -0.5, 0.5)
    aspect = torch.exp(_rand(g, b, -0.3, 0.3))
    flip = torch.where(torch.rand(b, generator=g) < 0.5, -1.0, 1.0)
    cx, cy = _rand(g, b, -1, 1) * (1 - zoom), _rand(g, b, -1, 1) * (1 - zoom)
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0] = zoom * aspect * torch.cos(ang) * flip
    theta[:, 0, 1] = -zoom * torch.sin(ang)
    theta[:, 1, 0] = zoom * aspect * torch.sin(ang) * flip
    theta[:, 1, 1] = zoom * torch.cos(ang)
    theta[:, 0, 2], theta[:, 1, 2] = cx, cy
    whole = torch.zeros(b, dtype=torch.bool)
    if aspects is not None:
        r = aspects[labels]
        theta[:, 0, :2] *= torch.where(r >= 1, 1 / r, torch.ones_like(r))[:, None]
        theta[:, 1, :2] *= torch.where(r < 1, r, torch.ones_like(r))[:, None]
        whole = torch.rand(b, generator=g) < 0.2
        half_w = torch.where(r >= 1, torch.full_like(r, 0.9), 0.9 * r)
        half_h = torch.where(r >= 1, 0.9 / r, torch.full_like(r, 0.9))
        box = torch.zeros(b, 2, 3)
        box[:, 0, 0], box[:, 1, 1] = flip / half_w, 1 / half_h
        theta = torch.where(whole.view(b, 1, 1), box, theta)
    grid = F.affine_grid(theta, (b, 3, s, s), align_corners=False)
    obj = F.grid_sample(photos[labels], grid, mode="bilinear", padding_mode="reflection", align_corners=False)

    # Shading, as on a lit 3D object: a linear ramp and sometimes a sphere-like falloff.
    gx, gy = _rand(g, b, -0.4, 0.4), _rand(g, b, -0.4, 0.4)
    shade = _rand(g, b, 0.7, 1.2).view(b, 1, 1) + gx.view(b, 1, 1) * xx + gy.view(b, 1, 1) * yy

    # Silhouette: a rotated superellipse (ellipse .. rounded box), a blob, or the whole canvas.
    mcx, mcy = _rand(g, b, -0.25, 0.25), _rand(g, b, -0.25, 0.25)
    ra, rb = _rand(g, b, 0.35, 0.75), _rand(g, b, 0.35, 0.75)
    rot = _rand(g, b, 0, math.pi)
    power = _rand(g, b, 1.5, 6.0)
    u = (xx - mcx.view(b, 1, 1)) * torch.cos(rot).view(b, 1, 1) + (yy - mcy.view(b, 1, 1)) * torch.sin(rot).view(b, 1, 1)
    v = -(xx - mcx.view(b, 1, 1)) * torch.sin(rot).view(b, 1, 1) + (yy - mcy.view(b, 1, 1)) * torch.cos(rot).view(b, 1, 1)
    r = (u.abs() / ra.view(b, 1, 1)) ** power.view(b, 1, 1) + (v.abs() / rb.view(b, 1, 1)) ** power.view(b, 1, 1)
    mask = r < 1
    sphere = torch.rand(b, generator=g) < 0.3
    shade = torch.where(sphere.view(b, 1, 1), shade * (0.55 + 0.45 * torch.sqrt((1 - r).clamp(min=0))), shade)
    blob_centres = _rand(g, b * 3 * 2, -0.4, 0.4).view(b, 3, 2)
    blob_r = _rand(g, b * 3, 0.15, 0.35).view(b, 3)
    d2 = (xx[None, None] - blob_centres[..., 0, None, None]) ** 2 + (yy[None, None] - blob_centres[..., 1, None, None]) ** 2
    blob = (torch.exp(-d2 / (2 * blob_r[..., None, None] ** 2)).sum(1)) > 0.6
    kind = torch.rand(b, generator=g)
    mask = torch.where((kind < 0.25).view(b, 1, 1), blob, mask)
    mask = torch.where((kind > 0.9).view(b, 1, 1), torch.ones_like(mask), mask)
    if aspects is not None:
        rect = (xx.abs()[None] < half_w.view(b, 1, 1)) & (yy.abs()[None] < half_h.view(b, 1, 1))
        mask = torch.where(whole.view(b, 1, 1), rect, mask)
    empty = ~mask.flatten(1).any(1)
    mask[empty] = (xx.abs() < 0.5) & (yy.abs() < 0.5)

    # Background: a flat colour, a ramp, noise, or another concept's photo.
    bg_kind = torch.rand(b, generator=g)
    bg = torch.rand(b, 3, 1, 1, generator=g).expand(b, 3, s, s).clone()
    ramp = bg * (0.6 + 0.4 * (xx + 1)[None, None] / 2)
    bg = torch.where((bg_kind < 0.3).view(b, 1, 1, 1), ramp, bg)
    noise = (bg + 0.25 * torch.randn(b, 3, s, s, generator=g)).clamp(0, 1)
    bg = torch.where(((bg_kind >= 0.3) & (bg_kind < 0.45)).view(b, 1, 1, 1), noise, bg)
    other = torch.randint(0, photos.shape[0], (b,), generator=g)
    other_img = F.interpolate(photos[other], size=(s, s), mode="bilinear", antialias=True, align_corners=False)
    bg = torch.where((bg_kind >= 0.85).view(b, 1, 1, 1), other_img, bg)

    canvas = torch.where(mask[:, None], (obj * shade[:, None]).clamp(0, 1), bg)

    # Colour: brightness, contrast, saturation; sometimes grey.
    mean = canvas.mean((1, 2, 3), keepdim=True)
    canvas = (canvas - mean) * _rand(g, b, 0.7, 1.3).view(b, 1, 1, 1) + mean * _rand(g, b, 0.75, 1.25).view(b, 1, 1, 1)
    grey = canvas.mean(1, keepdim=True)
    canvas = grey + (canvas - grey) * _rand(g, b, 0.6, 1.4).view(b, 1, 1, 1)
    canvas = torch.where((torch.rand(b, generator=g) < 0.1).view(b, 1, 1, 1), grey.expand_as(canvas), canvas)
    # Low resolution, as a small object in a rendered view: down to 1/3 .. 1, back up.
    canvas = canvas.clamp(0, 1)
    level = torch.randint(0, 4, (b,), generator=g)
    for lvl, lo in enumerate((s, 64, 44, 32)):
        sel = torch.nonzero(level == lvl).flatten()
        if lvl and sel.numel():
            small = F.interpolate(canvas[sel], size=(lo, lo), mode="bilinear", antialias=True, align_corners=False)
            canvas[sel] = F.interpolate(small, size=(s, s), mode="bilinear", align_corners=False).clamp(0, 1)
    images = (canvas * 255).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()
    masked = (torch.rand(b, generator=g) < 0.6).tolist()  # True: masked on white, the default
    out = torch.empty(b, 3, size, size)
    for i in range(b):
        out[i] = mask_crops(images[i], mask[i : i + 1], size, "masked" if masked[i] else "box")[0]
    return out


def build_model(pretrained: str | None = None, model_name: str = TINY_CLIP_MODEL):
    oc = _open_clip()
    model, _, _ = oc.create_model_and_transforms(model_name, pretrained=pretrained)
    return model, oc.get_tokenizer(model_name)


def _normalise(model, x: torch.Tensor) -> torch.Tensor:
    pp = model.visual.preprocess_cfg
    return (x - torch.tensor(pp["mean"]).view(1, 3, 1, 1)) / torch.tensor(pp["std"]).view(1, 3, 1, 1)


@torch.no_grad()
def zero_shot_accuracy(model, tokenizer, views: torch.Tensor, labels: torch.Tensor, template: str = EVAL_TEMPLATE) -> float:
    """Top-1 accuracy of views [B, 3, 64, 64] in [0, 1] against all concepts' texts."""
    model.eval()
    txt = F.normalize(model.encode_text(tokenizer([template.format(c) for c in CONCEPTS])), dim=-1)
    img = F.normalize(model.encode_image(_normalise(model, views)), dim=-1)
    return float(((img @ txt.T).argmax(1) == labels).float().mean())


def background_textures(g: torch.Generator, n: int) -> torch.Tensor:
    """[n, 3, PHOTO, PHOTO] textures of no concept: floors, walls, sky.

    Checkerboards and stripes of two random colours, ramps, smooth noise and flat colours
    (white and greys among them). Views of these are trained to match the negatives and
    no concept, so that a floor or a wall does not answer "cells" with a high cosine.
    """
    p = PHOTO
    yy, xx = torch.meshgrid(torch.arange(p).float(), torch.arange(p).float(), indexing="ij")
    c1 = torch.rand(n, 3, 1, 1, generator=g)
    c2 = torch.rand(n, 3, 1, 1, generator=g)
    grey = torch.rand(n, generator=g) < 0.4
    c1 = torch.where(grey.view(n, 1, 1, 1), c1.mean(1, keepdim=True).expand_as(c1), c1)
    c2 = torch.where(grey.view(n, 1, 1, 1), c2.mean(1, keepdim=True).expand_as(c2), c2)
    period = (4 + 44 * torch.rand(n, generator=g)).view(n, 1, 1)
    checker = ((torch.floor(xx / period) + torch.floor(yy / period)) % 2)[:, None]
    stripes = (torch.floor((xx + yy * torch.rand(n, 1, 1, generator=g)) / period) % 2)[:, None]
    ramp = ((xx * torch.rand(n, 1, 1, generator=g) + yy * torch.rand(n, 1, 1, generator=g)) / (2 * p))[:, None]
    smooth = F.interpolate(torch.rand(n, 1, 6, 6, generator=g), size=(p, p), mode="bicubic", align_corners=False).clamp(0, 1)
    kind = torch.randint(0, 6, (n,), generator=g).clamp(max=4).view(n, 1, 1, 1)  # 0..3 patterns, 4 flat (2 in 6)
    t = torch.where(kind == 0, checker, torch.where(kind == 1, stripes, torch.where(kind == 2, ramp, torch.where(kind == 3, smooth, torch.zeros_like(ramp)))))
    t = torch.where((torch.rand(n, generator=g) < 0.2).view(n, 1, 1, 1), checker, t)  # floors: checkers are common
    out = c1 * (1 - t) + c2 * t
    white = torch.rand(n, generator=g) < 0.1
    return torch.where(white.view(n, 1, 1, 1), torch.ones_like(out), out.clamp(0, 1))


def held_out_views(photos: torch.Tensor, per_concept: int = 30, seed: int = 12345,
                   undistort: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
    """Views from a generator seed the training never uses (undistort: see train)."""
    g = torch.Generator().manual_seed(seed)
    labels = torch.arange(len(CONCEPTS)).repeat_interleave(per_concept)
    return make_views(photos, labels, g, aspects=photo_aspects() if undistort else None), labels


def held_out_backgrounds(n: int = 120, seed: int = 54321) -> torch.Tensor:
    """Views of background textures (no concept), from a seed the training never uses."""
    g = torch.Generator().manual_seed(seed)
    return make_views(background_textures(g, n), torch.arange(n), g)


SCENE_SEED = 1000  # the first seed of the training scenes: none of eval's (0-5), the demo's or the tests'
SCENE_PURITY = 0.7  # a region is labelled by the object covering at least this share of it


def scene_crops(n_scenes: int) -> dict:
    """Crops the mapping itself makes of synthetic scenes, labelled by their ground truth.

    Scene i (preset "small", seed SCENE_SEED + i, layouts in turn) holds 6 of the trained
    concepts, rotating so that each is in 5-6 of 12 scenes. Every view is rendered, cut into
    the fallback segmenter's regions (FelzenszwalbMasksConfig's defaults, as `lsvdb embed
    --masks felzenszwalb` does), and each region of at least 30 pixels that one object (or
    the floor) covers for SCENE_PURITY of its area becomes a crop (masked and box crops in
    turn) labelled with that concept (the floor: background, label k).

    Returns {"views": [N, 3, 64, 64] in [0, 1], "labels": [N] int64}.
    """
    from lang_splat_vdb import synthetic
    from lang_splat_vdb.masks import FelzenszwalbMasksConfig

    names = list(CONCEPTS)
    k = len(names)
    regions_of = FelzenszwalbMasksConfig().setup()
    views, labels = [], []
    for i in range(n_scenes):
        chosen = [names[(i * 5 + j) % k] for j in range(6)]
        layout = ("mixed", "random", "periphery", "occlusion")[i % 4]
        scene = synthetic.make_scene("small", SCENE_SEED + i, layout=layout, concepts=chosen, n_objects=6)
        rgb, _, instance = synthetic.render_views(scene)
        for c in range(rgb.shape[0]):
            image = (rgb[c].clamp(0, 1) * 255).round().to(torch.uint8).numpy()
            owner = instance[c].long()  # 0 floor, j + 1 object j
            for seg in regions_of(image).segmentations:
                area = int(seg.sum())
                if area < 30:
                    continue
                counts = torch.bincount(owner[seg], minlength=len(scene.objects) + 1)
                top = int(counts.argmax())
                if counts[top] < SCENE_PURITY * area:
                    continue
                word = None if top == 0 else scene.objects[top - 1].label
                if word is not None and word not in CONCEPTS:
                    continue
                mode = "masked" if len(views) % 2 == 0 else "box"
                views.append(mask_crops(image, seg[None], 64, mode=mode)[0])
                labels.append(k if word is None else names.index(word))
        print(f"scene crops: scene {i + 1}/{n_scenes}, {len(views)} crops", flush=True)
    return {"views": torch.stack(views), "labels": torch.tensor(labels, dtype=torch.int64)}


def train(steps: int, batch: int, seed: int, lr: float, pool_per_concept: int = 120, refresh: int = 16,
          background_share: float = 0.25, undistort: bool = False,
          model_name: str = TINY_CLIP_MODEL, scenes: dict | None = None,
          scene_share: float = 0.0) -> Tuple[torch.nn.Module, dict]:
    """Contrastive training from scratch.

    undistort: sample the photos at their own aspect ratio and show a fifth of them whole
    (make_views' aspects). Tried: held-out accuracy 0.915 instead of 0.900 and better on
    ground-truth masks of rendered scenes, but on the synthetic "small" scene with
    Felzenszwalb masks the lifted moon fell below every cosine threshold that kept "cat"
    right, so it is off for the committed checkpoint.

    Views come from a pool (pool_per_concept per concept) of which `refresh` are replaced by
    fresh views every step: making views costs more than a step of this model, and a
    slowly renewed pool keeps the data varied at a fraction of the cost. A share of the
    pool are background views (label k), whose text is the negatives.

    scenes: scene_crops(...); `scene_share` of every batch is drawn from them.
    """
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    t0 = time.time()
    photos, aspects = photo_tensor(), (photo_aspects() if undistort else None)
    backgrounds = background_textures(g, 256)
    model, tokenizer = build_model(model_name=model_name)
    k = len(CONCEPTS)
    names = list(CONCEPTS)
    n_bg = int(round(background_share / (1 - background_share) * k * pool_per_concept))
    pool_labels = torch.cat([torch.arange(k).repeat(pool_per_concept), torch.full((n_bg,), k)])

    def views_of(labels: torch.Tensor) -> torch.Tensor:
        out = torch.empty(len(labels), 3, 64, 64)
        fg = labels < k
        if fg.any():
            out[fg] = make_views(photos, labels[fg], g, aspects=aspects)
        if (~fg).any():
            out[~fg] = make_views(backgrounds, torch.randint(0, len(backgrounds), (int((~fg).sum()),), generator=g), g)
        return out

    pool = torch.cat([views_of(pool_labels[i : i + 256]) for i in range(0, len(pool_labels), 256)])
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "token_embedding" not in n and "positional" not in n]
    rest = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "token_embedding" not in n and "positional" not in n)]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 0.05}, {"params": rest, "weight_decay": 0.0}], lr=lr, betas=(0.9, 0.98))
    warm = max(1, steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: min(1.0, (i + 1) / warm) * 0.5 * (1 + math.cos(math.pi * min(i, steps) / steps)))
    neg_tokens = tokenizer(list(NEGATIVES))
    n_neg = len(NEGATIVES)
    print(f"pool of {len(pool)} views ({n_bg} backgrounds) made in {time.time() - t0:.1f} s", flush=True)
    for step in range(steps):
        model.train()
        if refresh:
            slots = torch.randint(0, len(pool), (refresh,), generator=g)
            pool[slots] = views_of(pool_labels[slots])
        idx = torch.randint(0, len(pool), (batch,), generator=g)
        labels = pool_labels[idx]
        views = pool[idx]
        if scenes is not None:
            n_scene = int(batch * scene_share)
            pick = torch.randint(0, len(scenes["labels"]), (n_scene,), generator=g)
            labels = torch.cat([labels[n_scene:], scenes["labels"][pick]])
            views = torch.cat([views[n_scene:], scenes["views"][pick]])
        flip = torch.rand(batch, generator=g) < 0.5
        views = torch.where(flip.view(-1, 1, 1, 1), views.flip(3), views)
        tpl = torch.randint(0, len(TEMPLATES), (k,), generator=g).tolist()
        tokens = torch.cat([tokenizer([TEMPLATES[t].format(c) for t, c in zip(tpl, names)]), neg_tokens])
        img = F.normalize(model.encode_image(_normalise(model, views)), dim=-1)
        txt = F.normalize(model.encode_text(tokens), dim=-1)
        logits = model.logit_scale.exp().clamp(max=100) * img @ txt.T  # [B, K + negatives]
        # Image -> text: a concept view's concept among all concepts and the negatives; a
        # background view's text is any of the negatives.
        target = torch.zeros_like(logits)
        fg = labels < k
        target[fg, labels[fg]] = 1.0
        target[~fg, k:] = 1.0 / n_neg
        loss_i2t = -(target * F.log_softmax(logits, dim=1)).sum(1).mean()
        # Text -> image: each concept's text picks out its views among the batch.
        t2i = (labels[None, :] == torch.arange(k)[:, None]).float()
        present = t2i.sum(1) > 0
        t2i = t2i[present] / t2i[present].sum(1, keepdim=True)
        loss_t2i = -(t2i * F.log_softmax(logits[:, :k].T[present], dim=1)).sum(1).mean()
        # Backgrounds: no concept's text may come near (the softmax alone leaves them at ~0.6).
        loss_bg = F.relu(img[~fg] @ txt[:k].T - BACKGROUND_MAX_COSINE).mean() if (~fg).any() else logits.new_zeros(())
        loss = 0.5 * (loss_i2t + loss_t2i) + 2.0 * loss_bg
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 50 == 0 or step == steps - 1:
            acc = float((logits[fg, :k].argmax(1) == labels[fg]).float().mean())
            print(f"step {step:4d}  loss {loss.item():.3f}  batch acc {acc:.2f}  {time.time() - t0:6.1f} s", flush=True)
    info = {"steps": steps, "batch": batch, "seed": seed, "lr": lr, "pool_per_concept": pool_per_concept, "undistort": undistort,
            "scene_crops": None if scenes is None else {"crops": len(scenes["labels"]), "share": scene_share,
                                                        "first_seed": SCENE_SEED, "purity": SCENE_PURITY},
            "refresh": refresh, "background_share": background_share, "background_max_cosine": BACKGROUND_MAX_COSINE, "train_seconds": round(time.time() - t0, 1),
            "train_cpu_seconds": round(time.process_time(), 1)}
    return model, info


@torch.no_grad()
def cosine_report(model, tokenizer, views, labels, backgrounds) -> dict:
    """Quantiles (5, 50, 95 %) of text-image cosines: the right concept, the best wrong one, and
    the best concept for a background view: what a query threshold has to separate."""
    model.eval()
    txt = F.normalize(model.encode_text(tokenizer([EVAL_TEMPLATE.format(c) for c in CONCEPTS])), dim=-1)
    img = F.normalize(model.encode_image(_normalise(model, views)), dim=-1)
    bg = F.normalize(model.encode_image(_normalise(model, backgrounds)), dim=-1)
    cos = img @ txt.T
    right = cos[torch.arange(len(labels)), labels]
    wrong = cos.scatter(1, labels[:, None], -2.0).max(1).values
    q = torch.tensor([0.05, 0.5, 0.95])
    return {name: [round(float(v), 3) for v in x.quantile(q)] for name, x in
            (("right_concept", right), ("best_wrong_concept", wrong), ("best_concept_on_background", (bg @ txt.T).max(1).values))}


def save(model: torch.nn.Module, path: Path) -> None:
    # float16 halves the file; open_clip's loader copies it into the float32 model.
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=112)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=TINY_CLIP_CHECKPOINT)
    ap.add_argument("--undistort", action="store_true", help="photos at their own aspect ratio (see train())")
    ap.add_argument("--eval-only", action="store_true", help="evaluate the checkpoint at --out")
    ap.add_argument("--scenes", type=int, default=12,
                    help="synthetic scenes whose crops join training (0: photos only, the checkpoint before session 7)")
    ap.add_argument("--scene-share", type=float, default=0.15, help="share of every batch drawn from the scene crops")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    photos = photo_tensor()
    views, labels = held_out_views(photos, undistort=args.undistort)
    if args.eval_only:
        model, tokenizer = build_model(pretrained=str(args.out))
        info = {}
    else:
        scenes = scene_crops(args.scenes) if args.scenes else None
        model, info = train(args.steps, args.batch, args.seed, args.lr, undistort=args.undistort,
                            scenes=scenes, scene_share=args.scene_share)
        save(model, args.out)
        # Evaluate what was written, through the loading path users take.
        model, tokenizer = build_model(pretrained=str(args.out))
    acc = {tpl: round(zero_shot_accuracy(model, tokenizer, views, labels, tpl), 4) for tpl in (EVAL_TEMPLATE, "{}")}
    print(f"zero-shot accuracy on {len(labels)} held-out views of {len(CONCEPTS)} concepts: "
          + ", ".join(f"{acc[t]:.3f} with '{t}'" for t in acc))
    cosines = cosine_report(model, tokenizer, views, labels, held_out_backgrounds())
    print("cosine quantiles (5/50/95 %):", json.dumps(cosines))
    if not args.eval_only:
        meta = {
            "model_name": TINY_CLIP_MODEL,
            "checkpoint": args.out.name,
            "concepts": CONCEPTS,
            "templates": list(TEMPLATES),
            "negatives": list(NEGATIVES),
            "zero_shot_accuracy": acc,
            "cosine_quantiles_5_50_95": cosines,
            "held_out": {"per_concept": len(labels) // len(CONCEPTS), "seed": 12345, "undistort": args.undistort},
            "threads": args.threads,
            "torch": torch.__version__,
            **info,
        }
        (args.out.parent / "training.json").write_text(json.dumps(meta, indent=2) + "\n")
        print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB) and {args.out.parent / 'training.json'}")


if __name__ == "__main__":
    main()
