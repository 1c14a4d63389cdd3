"""Stage 4, encode: one CLIP embedding per mask, and CLIP text embeddings for queries.

`OpenCLIPEncoderConfig(model_name, pretrained)` names any open_clip model: `pretrained` is
an open_clip tag (open_clip downloads and caches the weights; needs internet once) or the
path of a local checkpoint file (offline machines). Default as LangSplat: ViT-B-16 with
laion2b_s34b_b88k.

Each mask becomes one square image before the encoder (`mask_crops`):
- "masked": the object's pixels on a white background, cropped to the mask's box and padded
  to a square with the background colour (the paper's preprocessing);
- "box": the image inside the mask's box, padded to a square the same way.

Embeddings are float32, L2-normalised; `embed_dim` and `model_name` go with them.

The project's own tiny model (`TINY_CLIP_MODEL`, trained by scripts/train_tiny_clip.py on
scikit-image's photos) is an open_clip model config registered with open_clip plus a local
checkpoint, so it loads through exactly the code path of a real checkpoint:
`OpenCLIPEncoderConfig(model_name=TINY_CLIP_MODEL, pretrained=str(TINY_CLIP_CHECKPOINT))`.
"""

from __future__ import annotations

import difflib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Protocol, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from lang_splat_vdb.masks import file_fingerprint, load_error_reason, resolve_device

TINY_CLIP_DIR = Path(__file__).parent / "assets" / "tiny_clip"
TINY_CLIP_MODEL = "LSVDB-Tiny"
TINY_CLIP_CHECKPOINT = TINY_CLIP_DIR / "lsvdb_tiny_skimage.pt"

# Bump when mask_crops changes what the encoder sees: caches keyed on it are then redone.
CROP_VERSION = 1
_CHECKPOINT_SUFFIXES = (".pt", ".pth", ".bin", ".safetensors", ".ckpt", ".npz")


def _open_clip():
    """Import open_clip (slow) on first use, with the project's tiny model registered.

    open_clip imports timm, and timm 0.6 imports wandb if it is installed (nerfstudio installs
    it) only to offer logging that nothing here uses: ~3 s of every `lsvdb query`'s start on
    this machine. So wandb is hidden while open_clip is first imported (timm then does without
    it); a later `import wandb` (nerfstudio's) works as usual.
    """
    import sys

    hide = "wandb" not in sys.modules and "open_clip" not in sys.modules
    if hide:
        sys.modules["wandb"] = None  # makes `import wandb` raise ImportError
    try:
        import open_clip
    finally:
        if hide and sys.modules.get("wandb", 0) is None:
            del sys.modules["wandb"]

    if TINY_CLIP_MODEL not in open_clip.list_models():
        open_clip.add_model_config(TINY_CLIP_DIR)
    return open_clip


def mask_crops(
    image: np.ndarray | torch.Tensor,
    masks: torch.Tensor,
    size: int,
    mode: Literal["masked", "box"] = "masked",
    background: Sequence[int] = (255, 255, 255),
) -> torch.Tensor:
    """One square crop per mask, resized for the encoder.

    image: [H, W, 3] uint8 RGB. masks: [M, H, W] bool (on the device to work on).
    Returns [M, 3, size, size] float32 in [0, 1] on masks' device. The crop is the mask's
    tight box; in "masked" mode pixels outside the mask take the background colour; the
    box is padded to a square with the background colour, centred, then resized with an
    antialiased bicubic filter (what PIL does for open_clip's own preprocessing).
    """
    if mode not in ("masked", "box"):
        raise ValueError(f"crop mode {mode!r} is unknown: use 'masked' (object on background) or 'box'.")
    device = masks.device
    img = image.to(device) if torch.is_tensor(image) else torch.tensor(np.asarray(image), device=device)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[:2] != masks.shape[1:]:
        raise ValueError(f"image {tuple(img.shape)} does not fit masks {tuple(masks.shape)}: expected [H, W, 3] and [M, H, W].")
    img = img.permute(2, 0, 1).float() / 255.0
    bg = torch.tensor([float(c) / 255.0 for c in background], device=device).view(3, 1, 1)
    m = masks.shape[0]
    out = torch.empty(m, 3, size, size, device=device)
    if m == 0:
        return out
    rows, cols = masks.any(2), masks.any(1)  # [M, H], [M, W]
    h, w = masks.shape[1:]
    ar_h, ar_w = torch.arange(h, device=device), torch.arange(w, device=device)
    y0 = torch.where(rows, ar_h, h).amin(1)
    y1 = torch.where(rows, ar_h, -1).amax(1) + 1
    x0 = torch.where(cols, ar_w, w).amin(1)
    x1 = torch.where(cols, ar_w, -1).amax(1) + 1
    boxes = torch.stack([y0, y1, x0, x1], 1).tolist()
    for i, (ya, yb, xa, xb) in enumerate(boxes):
        if yb <= ya:  # empty mask: nothing to see, the background alone
            out[i] = bg.expand(3, size, size)
            continue
        patch = img[:, ya:yb, xa:xb]
        if mode == "masked":
            patch = torch.where(masks[i, ya:yb, xa:xb], patch, bg)
        ph, pw = patch.shape[1:]
        side = max(ph, pw)
        square = bg.expand(3, side, side).clone()
        oy, ox = (side - ph) // 2, (side - pw) // 2
        square[:, oy : oy + ph, ox : ox + pw] = patch
        out[i] = F.interpolate(square[None], size=(size, size), mode="bicubic", antialias=True, align_corners=False)[0]
    return out.clamp_(0.0, 1.0)


class MaskEncoder(Protocol):
    """What the pipeline needs from an image-text encoder."""

    model_name: str
    embed_dim: int

    def settings(self) -> dict:
        """JSON-able identity of everything that decides the embeddings (for cache keys)."""

    def encode_masks(self, image: np.ndarray, masks: torch.Tensor) -> torch.Tensor:
        """image [H, W, 3] uint8, masks [M, H, W] bool -> [M, D] float32, L2-normalised."""

    def encode_text(self, texts: Sequence[str]) -> torch.Tensor:
        """[T] strings -> [T, D] float32, L2-normalised."""


@dataclass
class OpenCLIPEncoderConfig:
    """An open_clip image-text model and how masks are shown to it."""

    model_name: str = "ViT-B-16"
    """open_clip architecture name (open_clip.list_models())."""
    pretrained: Optional[str] = "laion2b_s34b_b88k"
    """open_clip pretrained tag (downloaded once, needs internet) or path of a local checkpoint; None = random weights (tests)."""
    crop: Literal["masked", "box"] = "masked"
    """'masked': the object on the background colour (the paper); 'box': the box crop as it is. Both padded square."""
    background: Tuple[int, int, int] = (255, 255, 255)
    """RGB of the background and of the square padding."""
    batch_size: int = 64
    """Crops encoded together."""
    device: str = "auto"
    precision: Literal["auto", "fp32", "fp16"] = "auto"
    """auto = fp16 on CUDA, fp32 on CPU."""
    download_dir: Optional[Path] = None
    """Where open_clip caches downloaded weights (default: the Hugging Face cache)."""

    def setup(self) -> "OpenCLIPEncoder":
        return OpenCLIPEncoder(self)

    def settings(self) -> dict:
        """What decides the embeddings, for cache keys (not device, precision or batch size)."""
        oc = _open_clip()
        cfg = oc.get_model_config(self.model_name)
        if self.pretrained and Path(self.pretrained).expanduser().is_file():
            weights = file_fingerprint(Path(self.pretrained).expanduser())
        else:
            weights = self.pretrained or "random-init"
        return {
            "encoder": "open_clip",
            "model_name": self.model_name,
            "weights": weights,
            "embed_dim": int(cfg["embed_dim"]) if cfg else None,
            "crop": self.crop,
            "background": list(self.background),
            "crop_version": CROP_VERSION,
        }


def _resolve_pretrained(model_name: str, pretrained: Optional[str]) -> Optional[str]:
    """Check a model name and a tag-or-path before open_clip sees them; say what to do."""
    oc = _open_clip()
    if oc.get_model_config(model_name) is None:
        close = difflib.get_close_matches(model_name, oc.list_models(), n=5)
        raise ValueError(
            f"open_clip has no model {model_name!r}" + (f"; did you mean one of {close}?" if close else ".")
            + " See open_clip.list_models()."
        )
    if not pretrained:
        warnings.warn(f"open_clip {model_name} with random weights: embeddings mean nothing (fine for tests).")
        return None
    tags = oc.list_pretrained_tags_by_model(model_name)
    if pretrained in tags:
        return pretrained
    path = Path(pretrained).expanduser()
    if path.is_file():
        return str(path)
    if tags:
        example = "laion2b_s34b_b88k" if "laion2b_s34b_b88k" in tags else tags[0]
        how = (
            f"Give one of open_clip's tags for {model_name} ({', '.join(tags)}) to download it (needs internet), "
            f"or for offline use run `python -c \"import open_clip; open_clip.create_model('{model_name}', "
            f"pretrained='{example}')\"` on a machine with internet and copy the file it downloads into the "
            "Hugging Face cache (~/.cache/huggingface/hub/models--*/snapshots/*/open_clip_*) here."
        )
    else:
        how = f"open_clip knows no pretrained tags for {model_name}: give a checkpoint file of that architecture."
    if os.sep in pretrained or path.suffix in _CHECKPOINT_SUFFIXES:
        raise ValueError(f"open_clip checkpoint {path} does not exist. {how}")
    raise ValueError(f"{pretrained!r} is neither a pretrained tag of open_clip {model_name} nor an existing checkpoint file. {how}")


class OpenCLIPEncoder:
    """open_clip image and text towers on one device; embeddings as float32 unit vectors."""

    def __init__(self, config: OpenCLIPEncoderConfig):
        oc = _open_clip()
        self.config = config
        self.model_name = config.model_name
        self.device = resolve_device(config.device)
        pretrained = _resolve_pretrained(config.model_name, config.pretrained)
        precision = config.precision
        if precision == "auto":
            precision = "fp16" if self.device.type == "cuda" else "fp32"
        try:
            model, _, _ = oc.create_model_and_transforms(
                config.model_name,
                pretrained=pretrained,
                precision=precision,
                device=self.device,
                cache_dir=str(config.download_dir) if config.download_dir else None,
            )
        except Exception as e:
            reason = load_error_reason(e)
            if pretrained and Path(pretrained).is_file():
                raise ValueError(
                    f"{pretrained} is not an open_clip {config.model_name} checkpoint ({reason}). "
                    f"Give a checkpoint of that architecture, or the model name it was trained as."
                ) from e
            if pretrained:
                raise ValueError(
                    f"could not get open_clip weights {config.model_name}/{pretrained} ({reason}). "
                    "Without internet, download the checkpoint elsewhere and pass its path as pretrained."
                ) from e
            raise
        model.eval()
        self.model = model
        self.tokenizer = oc.get_tokenizer(config.model_name)
        pp = model.visual.preprocess_cfg
        size = pp["size"]
        self.image_size = int(size if isinstance(size, int) else size[0])
        self.mean = torch.tensor(pp["mean"], device=self.device).view(1, 3, 1, 1)
        self.std = torch.tensor(pp["std"], device=self.device).view(1, 3, 1, 1)
        # The dtype the image tower's first layer takes: under open_clip's fp16/bf16 precision the
        # weights are converted but embeddings such as class_embedding stay float32.
        self.dtype = next(
            (m.weight.dtype for m in model.visual.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))),
            next(model.visual.parameters()).dtype,
        )
        with torch.no_grad():
            probe = self.model.encode_text(self.tokenizer(["a"]).to(self.device))
        self.embed_dim = int(probe.shape[-1])

    def settings(self) -> dict:
        return self.config.settings()

    @torch.no_grad()
    def encode_images(self, crops: torch.Tensor) -> torch.Tensor:
        """crops [B, 3, S, S] float in [0, 1] (S = image_size) -> [B, D] float32, unit norm."""
        out = []
        for start in range(0, crops.shape[0], self.config.batch_size):
            x = crops[start : start + self.config.batch_size].to(self.device)
            x = ((x - self.mean) / self.std).to(self.dtype)
            out.append(self.model.encode_image(x).float())
        if not out:
            return torch.empty(0, self.embed_dim, device=self.device)
        return F.normalize(torch.cat(out), dim=-1)

    @torch.no_grad()
    def encode_masks(self, image: np.ndarray, masks: torch.Tensor) -> torch.Tensor:
        """image [H, W, 3] uint8, masks [M, H, W] bool -> [M, D] float32, unit norm.

        Crops are made in chunks of batch_size so memory stays at one batch of crops.
        """
        masks = masks.to(self.device)
        img = torch.tensor(np.asarray(image), device=self.device)  # a copy: arrays from PIL are read-only
        out = []
        for start in range(0, masks.shape[0], self.config.batch_size):
            crops = mask_crops(img, masks[start : start + self.config.batch_size], self.image_size,
                               self.config.crop, self.config.background)
            out.append(self.encode_images(crops))
        if not out:
            return torch.empty(0, self.embed_dim, device=self.device)
        return torch.cat(out)

    @torch.no_grad()
    def encode_text(self, texts: Sequence[str]) -> torch.Tensor:
        """[T] strings -> [T, D] float32, unit norm."""
        if isinstance(texts, str):
            texts = [texts]
        tokens = self.tokenizer(list(texts)).to(self.device)
        return F.normalize(self.model.encode_text(tokens).float(), dim=-1)


def tiny_clip_config(**overrides) -> OpenCLIPEncoderConfig:
    """The project's tiny trained model (scikit-image concepts) as an encoder config."""
    return OpenCLIPEncoderConfig(model_name=TINY_CLIP_MODEL, pretrained=str(TINY_CLIP_CHECKPOINT), **overrides)
