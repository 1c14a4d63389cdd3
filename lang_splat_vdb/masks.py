"""Stage 3, masks: one or more label maps per training image.

Two mask generators, chosen by config:

- `SAMMasksConfig` -> `SAMMaskGenerator`: Segment Anything's automatic mask generation
  (a grid of point prompts per image crop, filtered by predicted IoU and stability,
  de-duplicated by box NMS) from a checkpoint the user names, with LangSplat's settings as
  defaults. SAM answers each point with three masks; LangSplat keeps them apart as three
  levels (subpart, part, whole). Levels here: "default" pools all three answers as stock
  SAM does; "subpart", "part", "whole" keep one answer each.
- `FelzenszwalbMasksConfig` -> `FelzenszwalbMaskGenerator`: scikit-image's graph-based
  segmentation, no weights, for machines without a SAM checkpoint and for tests. Its levels
  are the same segmentation at coarser or finer scales.

Both return `Masks`: every mask of every level as a full-image boolean array (the encoder
crops the object from the whole mask), plus one label map per level, where overlapping
masks are resolved by `label_map_from_masks` (smaller masks on top; its docstring says why).

Images are numpy arrays [H, W, 3] uint8 RGB, as read from disk.
"""

from __future__ import annotations

import copy
import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Dict, List, Literal, Optional, Protocol, Sequence, Tuple, Union

import numpy as np
import torch
import tyro

from lang_splat_vdb.sam_decoder import PointPromptDecoder, layout_problem

# SAM's three answers to one point prompt, in the order of its mask tokens, named as LangSplat
# names them (its "s", "m", "l" masks): SAM learnt them as nested guesses, answer 0 usually
# the smallest region (subpart) and 2 the largest (whole object).
SAM_ANSWER_LEVELS: Dict[str, Tuple[int, ...]] = {
    "default": (0, 1, 2),
    "subpart": (0,),
    "part": (1,),
    "whole": (2,),
}
LEVEL_NAMES = tuple(SAM_ANSWER_LEVELS)

SAM_CHECKPOINT_URLS = {
    "vit_h": "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth",
    "vit_l": "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_l_0b3195.pth",
    "vit_b": "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_b_01ec64.pth",
}


@dataclass
class Masks:
    """The masks of one image.

    segmentations: [M, H, W] bool, each mask whole (overlaps included).
    scores: [M] float32, the generator's confidence (SAM: predicted IoU; fallback: 1).
    label_maps: [L, H, W] int32, per level the index (into segmentations) of the mask that
        owns each pixel, -1 where no mask of that level covers it. Every mask owns at least
        one pixel in some level; masks hidden everywhere are dropped.
    levels: [L] level names, e.g. ("default",) or ("whole", "part", "subpart").
    """

    segmentations: torch.Tensor
    scores: torch.Tensor
    label_maps: torch.Tensor
    levels: Tuple[str, ...]

    def __len__(self) -> int:
        return int(self.segmentations.shape[0])


class MaskGenerator(Protocol):
    """What the 2D-semantics stage needs from a mask generator."""

    levels: Tuple[str, ...]

    def __call__(self, image: np.ndarray) -> Masks:
        """image [H, W, 3] uint8 RGB -> Masks."""

    def settings(self) -> dict:
        """JSON-able identity of everything that decides the masks (for cache keys)."""


def mask_boxes(segmentations: torch.Tensor) -> torch.Tensor:
    """[M, H, W] bool -> [M, 4] int64 boxes x0, y0, x1, y1 (inclusive, as segment-anything's
    batched_mask_to_box), computed on the masks' device from two reductions; an empty mask
    gets (0, 0, -1, -1)."""
    m, h, w = segmentations.shape
    # max over uint8 rather than any over bool: 15-30x faster on a CPU (torch 2.14).
    u8 = segmentations.view(torch.uint8)
    rows, cols = u8.amax(2) > 0, u8.amax(1) > 0
    y0 = rows.int().argmax(1)
    y1 = h - 1 - rows.flip(1).int().argmax(1)
    x0 = cols.int().argmax(1)
    x1 = w - 1 - cols.flip(1).int().argmax(1)
    boxes = torch.stack([x0, y0, x1, y1], 1).long()
    empty = ~rows.any(1)
    boxes[empty] = torch.tensor([0, 0, -1, -1], device=boxes.device)
    return boxes


def label_map_from_masks(
    segmentations: torch.Tensor, scores: torch.Tensor, method: Literal["auto", "paint", "rank"] = "auto"
) -> torch.Tensor:
    """Resolve overlapping masks into one label map: smaller masks on top.

    segmentations: [M, H, W] bool; scores: [M]. Returns [H, W] int64: the index of the
    smallest mask covering each pixel, -1 where none does. Ties in area go to the higher
    score, then to the lower index, so the result depends only on the inputs.

    Why area and not score: SAM's masks nest (a mug on a table, a label on the mug). With
    the smallest mask on top every pixel carries the most specific object that covers it,
    and a small object keeps its own pixels instead of vanishing under a larger mask that
    scored higher; the large mask still owns the rest of its area. Predicted IoUs are also
    close together and noisy (most masks pass a 0.7 threshold by a few hundredths), so
    ordering by them would let noise decide which object a pixel belongs to.

    method: "paint" paints the masks bottom to top, each within its box (on a CPU the
    faster: it touches only the boxes' pixels); "rank" takes per pixel the highest rank of
    the masks covering it in one reduction over all masks (on a GPU: no per-mask kernels
    and syncs); "auto" picks by the masks' device. Both give the same map.
    """
    if method not in ("auto", "paint", "rank"):
        raise ValueError(f"label map method {method!r}: expected 'auto', 'paint' or 'rank'")
    m = int(segmentations.shape[0])
    device = segmentations.device
    if m == 0:
        return torch.full(segmentations.shape[1:], -1, dtype=torch.int64, device=device)
    if method == "auto":
        method = "rank" if device.type == "cuda" else "paint"
    boxes = mask_boxes(segmentations).cpu().numpy()
    windows = [(int(y0), int(y1) + 1, int(x0), int(x1) + 1) for x0, y0, x1, y1 in boxes]
    u8 = segmentations.view(torch.uint8)
    areas = torch.stack([u8[i, ya:yb, xa:xb].sum() for i, (ya, yb, xa, xb) in enumerate(windows)]).cpu().numpy()
    sc = scores.detach().float().cpu().numpy()
    # Bottom to top: largest first; among equal areas lower score first, and among equal
    # scores higher index first, so the lowest index ends on top.
    order = np.lexsort((-np.arange(m), sc, -areas))
    if method == "paint":
        label = torch.full(segmentations.shape[1:], -1, dtype=torch.int64, device=device)
        for i in order.tolist():
            ya, yb, xa, xb = windows[i]
            if yb > ya:
                label[ya:yb, xa:xb][segmentations[i, ya:yb, xa:xb]] = i
        return label
    # rank: the topmost mask at a pixel is the one latest in `order`.
    rank = torch.empty(m, dtype=torch.int32, device=device)
    rank[torch.as_tensor(order, device=device)] = torch.arange(1, m + 1, dtype=torch.int32, device=device)
    h, w = segmentations.shape[1:]
    top = torch.empty(h, w, dtype=torch.int32, device=device)
    rows = max(1, (1 << 26) // max(m * w, 1))  # bound the [M, rows, W] product to 64M elements
    for r0 in range(0, h, rows):
        top[r0 : r0 + rows] = (segmentations[:, r0 : r0 + rows] * rank[:, None, None]).amax(0)
    by_rank = torch.as_tensor(np.concatenate([[-1], order]), dtype=torch.int64, device=device)
    return by_rank[top.long()]


def assemble_masks(
    segmentations: torch.Tensor,
    scores: torch.Tensor,
    members: torch.Tensor,
    levels: Sequence[str],
) -> Masks:
    """Label maps per level, and drop masks that own no pixel in any level.

    segmentations: [M, H, W] bool; scores: [M]; members: [M, L] bool, whether mask m is one
    of level l's masks (a mask may belong to several levels, e.g. "default" and "whole").
    """
    m, h, w = segmentations.shape
    device = segmentations.device
    label_maps = torch.full((len(levels), h, w), -1, dtype=torch.int64, device=device)
    for lvl in range(len(levels)):
        idx = torch.nonzero(members[:, lvl].to(device), as_tuple=False).flatten()
        if idx.numel() == m:  # the level has every mask: no copy of the masks
            label_maps[lvl] = label_map_from_masks(segmentations, scores)
        elif idx.numel():
            local = label_map_from_masks(segmentations[idx], scores[idx.to(scores.device)])
            label_maps[lvl] = torch.where(local >= 0, idx[local.clamp(min=0)], local)
    visible = torch.zeros(m + 1, dtype=torch.bool, device=device)
    visible[label_maps.flatten() + 1] = True
    keep = torch.nonzero(visible[1:], as_tuple=False).flatten()
    remap = torch.full((m + 1,), -1, dtype=torch.int64, device=device)
    remap[keep + 1] = torch.arange(keep.numel(), device=device)
    return Masks(
        segmentations=segmentations if keep.numel() == m else segmentations[keep],
        scores=scores[keep.to(scores.device)].float(),
        label_maps=remap[label_maps + 1].to(torch.int32),
        levels=tuple(levels),
    )


def _check_levels(levels: Sequence[str]) -> Tuple[str, ...]:
    levels = tuple(levels)
    bad = [lv for lv in levels if lv not in LEVEL_NAMES]
    if not levels or bad or len(set(levels)) != len(levels):
        raise ValueError(
            f"mask levels {levels!r} are not valid: give one or more distinct names from "
            f"{LEVEL_NAMES}, e.g. ('default',) or ('whole', 'part', 'subpart')."
        )
    return levels


def resolve_device(device: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; anything else as torch names it. ValueError
    for a name torch does not know and for CUDA on a machine without it."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device {device!r} is not a torch device: give auto, cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: CUDA is not available on this machine (no GPU or driver); "
                         "give cpu or auto") from None
    return dev


def file_fingerprint(path: Path) -> str:
    """Identity of a checkpoint file for caches, without reading gigabytes.

    Name, size and the first and last MiB: a different file of the same name (another
    model type, a truncated download) changes it.
    """
    path = Path(path)
    size = path.stat().st_size
    h = hashlib.sha256(f"{path.name}:{size}".encode())
    with open(path, "rb") as f:
        h.update(f.read(1 << 20))
        if size > (1 << 21):
            f.seek(-(1 << 20), os.SEEK_END)
            h.update(f.read(1 << 20))
    return f"{path.name}:{size}:{h.hexdigest()[:16]}"


def load_error_reason(e: BaseException) -> str:
    """Why a checkpoint failed to load, in one line: for torch.load(weights_only=True) the
    unpickler's own reason, not torch's advice to turn weights_only off (unsafe, and wrong
    for a file that is no checkpoint at all)."""
    text = str(e)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    first = next((line.strip() for line in text.splitlines() if line.strip()), "")
    return f"{type(e).__name__}: {first}" if first else type(e).__name__


# --------------------------------------------------------------------------------------------
# SAM


def load_sam(model_type: str, checkpoint: Optional[Path], random_init: bool = False):
    """Build segment-anything's model and load a checkpoint, with errors that say what to do.

    random_init=True (tests, benchmarks: same compute, meaningless masks) skips the weights.
    """
    from segment_anything import sam_model_registry

    if model_type not in SAM_CHECKPOINT_URLS:
        raise ValueError(f"SAM model type {model_type!r} is unknown: use one of {sorted(SAM_CHECKPOINT_URLS)}.")
    url = SAM_CHECKPOINT_URLS[model_type]
    if checkpoint is None:
        if random_init:
            return sam_model_registry[model_type](checkpoint=None)
        raise ValueError(
            f"SAM needs a checkpoint: download the {model_type} weights from {url} and pass "
            "its path (`lsvdb embed --sam-checkpoint PATH`, ns-train's --pipeline.model.semantics.masks.checkpoint PATH), or choose the weight-free fallback segmenter "
            "(FelzenszwalbMasksConfig) explicitly."
        )
    path = Path(checkpoint).expanduser()
    if not path.is_file():
        raise ValueError(
            f"SAM checkpoint {path} does not exist. Download the {model_type} weights from "
            f"{url} (or pick the model type of the file you have: {sorted(SAM_CHECKPOINT_URLS)})."
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling errors come in many types
        raise ValueError(
            f"{path} is not a SAM checkpoint: torch.load failed ({load_error_reason(e)}). "
            f"Download the {model_type} weights from {url}."
        ) from e
    if not isinstance(state, dict):
        raise ValueError(f"{path} is not a SAM checkpoint (holds a {type(state).__name__}, not a state dict). Download the {model_type} weights from {url}.")
    sam = sam_model_registry[model_type](checkpoint=None)
    expected = sam.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong_shape = sorted(k for k in set(state) & set(expected) if getattr(state[k], "shape", None) != expected[k].shape)
    if missing or unexpected or wrong_shape:
        what = "; ".join(
            f"{len(keys)} {label} (e.g. {keys[0]})"
            for keys, label in ((missing, "weights missing"), (unexpected, "unknown weights"), (wrong_shape, "of the wrong shape"))
            if keys
        )
        raise ValueError(
            f"{path} is not a SAM {model_type} checkpoint: {what}. Check the model type ("
            f"`lsvdb embed --sam-model`, ns-train's --pipeline.model.semantics.masks.model-type) against the file "
            f"(vit_h, vit_l, vit_b), or download the {model_type} weights from {url}."
        )
    sam.load_state_dict(state)
    return sam


def default_points_per_batch(device: torch.device) -> int:
    """SAM point prompts decoded together when SAMMasksConfig.points_per_batch is None.

    On an H100 (80 GB), LangSplat's settings with the bfloat16 settings and TF32: 1024 took
    0.71 s an image against 0.78 s at 256, at 18.9 against 7.6 GiB peak; the float32 decoder
    alone peaks at 32 GiB for 1024 prompts (bench/results/sam_decoder_gpu_h100.json). So 1024
    where the card has room for float32 too (70 GiB or more), 256 on smaller cards, 32 on a
    CPU (the batch's masks are in memory at once and a CPU gains nothing from larger ones).
    """
    if device.type != "cuda":
        return 32
    total = torch.cuda.get_device_properties(device).total_memory
    return 1024 if total >= 70 * 2**30 else 256


@dataclass
class SAMMasksConfig:
    """Segment Anything automatic masks. Defaults as LangSplat's preprocessing uses them."""

    model_type: Literal["vit_h", "vit_l", "vit_b"] = "vit_h"
    """SAM backbone; must match the checkpoint."""
    checkpoint: Optional[Path] = None
    """Path of the SAM checkpoint (e.g. sam_vit_h_4b8939.pth); required unless random_init."""
    random_init: bool = False
    """Random weights instead of a checkpoint: same compute, meaningless masks. Tests and benchmarks only."""
    levels: Tuple[str, ...] = ("default",)
    """Label maps to make: 'default' (all of SAM's answers pooled) and/or 'whole', 'part', 'subpart'."""
    points_per_side: int = 32
    points_per_batch: Optional[int] = None
    """Point prompts decoded together; None = `default_points_per_batch(device)`: 1024 on a GPU of
    70 GiB or more, 256 on smaller GPUs, 32 on CPU (memory ~ batch x 3 x image size)."""
    pred_iou_thresh: float = 0.7
    stability_score_thresh: float = 0.85
    stability_score_offset: float = 1.0
    box_nms_thresh: float = 0.7
    crop_n_layers: int = 1
    crop_nms_thresh: float = 0.7
    crop_overlap_ratio: float = 512 / 1500
    crop_n_points_downscale_factor: int = 1
    min_mask_region_area: int = 100
    """Holes and islands smaller than this (pixels) are removed from each mask."""
    device: str = "auto"
    image_encoder: Literal["sdpa", "stock"] = "sdpa"
    """SAM's image encoder: 'sdpa' = lang_splat_vdb.sam_encoder (segment-anything's ImageEncoderViT maths with fused
    attention and weights read once; an encoder of another layout, e.g. MobileSAM's, runs its own forward), 'stock' =
    segment-anything's forward. In float32 both give the same embeddings to ~1e-6."""
    image_encoder_bf16: bool = False
    """Image encoder in bfloat16 (faster on GPUs; masks may differ slightly). With image_encoder='sdpa': bfloat16 weights
    cast once, residual stream and norms in float32, on any device; with 'stock': bfloat16 autocast, on CUDA only."""
    encoder_batch: int = 1
    """Crops encoded in one call by image_encoder='sdpa' (every crop is resized to SAM's 1024 px input); 5 takes
    LangSplat's image and its 4 crops together. Memory ~ 0.6 GB a crop (vit_h, bfloat16). 1 until a GPU shows that
    batching pays (vit_h's 4096 tokens a crop may already fill one)."""
    mask_decoder_bf16: bool = False
    """Run SAM's mask decoder on a bfloat16 copy of its weights (cast once, no autocast; the prompt
    encoder stays float32), logits and IoU back in float32. Faster on GPUs; masks may differ slightly."""
    filter_on_low_res: bool = False
    """Compute the stability scores, the empty-mask and crop-edge filters and the boxes for NMS on the
    decoder's 256x256 logits instead of on logits upsampled to the crop (stock SAM). Faster: only the
    masks that survive NMS are upsampled. Scores and boxes move by a fraction of a low-res pixel."""

    def setup(self) -> "SAMMaskGenerator":
        return SAMMaskGenerator(self)

    def settings(self) -> dict:
        """What decides the masks, for cache keys (not device or batch size)."""
        if self.checkpoint is not None:
            weights = file_fingerprint(Path(self.checkpoint).expanduser()) if Path(self.checkpoint).expanduser().is_file() else str(self.checkpoint)
        else:
            weights = "random-init" if self.random_init else None
        return {
            "generator": "sam",
            "model_type": self.model_type,
            "weights": weights,
            "levels": list(_check_levels(self.levels)),
            "points_per_side": self.points_per_side,
            "pred_iou_thresh": self.pred_iou_thresh,
            "stability_score_thresh": self.stability_score_thresh,
            "stability_score_offset": self.stability_score_offset,
            "box_nms_thresh": self.box_nms_thresh,
            "crop_n_layers": self.crop_n_layers,
            "crop_nms_thresh": self.crop_nms_thresh,
            "crop_overlap_ratio": self.crop_overlap_ratio,
            "crop_n_points_downscale_factor": self.crop_n_points_downscale_factor,
            "min_mask_region_area": self.min_mask_region_area,
            "image_encoder": self.image_encoder,
            "image_encoder_bf16": self.image_encoder_bf16,
            "mask_decoder_bf16": self.mask_decoder_bf16,
            "filter_on_low_res": self.filter_on_low_res,
        }


def _check_fields(config, rules) -> None:
    """ValueError naming the config's first field that breaks its rule. Rules are (name, int
    or float, ok(value), what to give); a name ending in "?" may also be None."""
    for name, kind, ok, want in rules:
        optional = name.endswith("?")
        name = name.rstrip("?")
        value = getattr(config, name)
        if optional and value is None:
            continue
        number = isinstance(value, (int, np.integer)) if kind is int else isinstance(value, (int, float, np.number))
        if isinstance(value, bool) or not number or not np.isfinite(value) or not ok(value):
            raise ValueError(f"{type(config).__name__}.{name}={value!r}: give {want}.")


_SAM_FIELD_RULES = (
    ("points_per_side", int, lambda v: v >= 1, "a whole number of 1 or more (32, LangSplat's, is the default)"),
    ("points_per_batch?", int, lambda v: v >= 1, "a whole number of 1 or more, or None for the device's default"),
    ("encoder_batch", int, lambda v: v >= 1, "a whole number of 1 or more"),
    ("pred_iou_thresh", float, lambda v: 0 <= v <= 1, "a number in [0, 1] (0.7 is the default)"),
    ("stability_score_thresh", float, lambda v: 0 <= v <= 1, "a number in [0, 1] (0.85 is the default)"),
    ("stability_score_offset", float, lambda v: v >= 0, "0 or more (1.0 is the default)"),
    ("box_nms_thresh", float, lambda v: 0 < v <= 1, "an IoU in (0, 1] (0.7 is the default)"),
    ("crop_n_layers", int, lambda v: v >= 0, "a whole number of 0 or more (1 is the default)"),
    ("crop_nms_thresh", float, lambda v: 0 < v <= 1, "an IoU in (0, 1] (0.7 is the default)"),
    ("crop_overlap_ratio", float, lambda v: 0 <= v < 1, "a fraction in [0, 1)"),
    ("crop_n_points_downscale_factor", int, lambda v: v >= 1, "a whole number of 1 or more"),
    ("min_mask_region_area", float, lambda v: v >= 0, "0 or more pixels (100 is the default)"),
)


class SAMMaskGenerator:
    """SAM automatic masks, with SAM's three answers per point kept apart as levels.

    The same steps as segment-anything's SamAutomaticMaskGenerator (crops, point grid,
    IoU and stability filters, crop-edge filter, box NMS per crop, NMS across crops
    preferring smaller crops, small-region clean-up), written so that the masks stay boolean
    tensors on the device and candidates are kept as SAM's 256x256 low-resolution logits
    until NMS has chosen the survivors: full-resolution masks are made only for those.
    """

    def __init__(self, config: SAMMasksConfig, model=None):
        """model: an already built segment_anything `Sam` (or a compatible one, e.g.
        MobileSAM's) to use instead of loading config.model_type / config.checkpoint."""
        from segment_anything import SamPredictor
        from segment_anything.utils.amg import build_all_layer_point_grids

        self.config = config
        self.levels = _check_levels(config.levels)
        _check_fields(config, _SAM_FIELD_RULES)
        self.device = resolve_device(config.device)
        self._injected = None if model is None else type(model).__name__
        sam = model if model is not None else load_sam(config.model_type, config.checkpoint, config.random_init)
        sam.to(self.device).eval()
        self.predictor = SamPredictor(sam)
        # SAM's image encoder with fused attention (sam_encoder.py); in bfloat16 on its own copy of the weights, so a
        # model shared with other generators keeps its float32 ones. Another layout runs its own forward.
        from lang_splat_vdb import sam_encoder

        self.encoder = None
        if config.image_encoder == "sdpa" and sam_encoder.layout_problem(sam.image_encoder) is None:
            self.encoder = sam_encoder.SDPAImageEncoder(sam.image_encoder, torch.bfloat16 if config.image_encoder_bf16 else None)
        # SAM's decoder specialised to many points on one image (sam_decoder.py), reading its own
        # copy of the weights: a model shared with other generators keeps its float32 ones.
        self._points_decoder = layout_problem(sam.mask_decoder) is None
        if self._points_decoder:
            self.decoder = PointPromptDecoder(sam.mask_decoder, torch.bfloat16 if config.mask_decoder_bf16 else None)
            self.decoder_dtype = self.decoder.dtype
        else:  # a decoder of another layout (e.g. a test's stand-in) runs its own forward
            self.decoder = copy.deepcopy(sam.mask_decoder).to(torch.bfloat16) if config.mask_decoder_bf16 else sam.mask_decoder
            self.decoder_dtype = next(self.decoder.parameters(), torch.empty(0)).dtype
        # The positional encoding of the image tokens: the same for every prompt and crop.
        self._dense_pe = sam.prompt_encoder.get_dense_pe().to(self.decoder_dtype)
        self.points_per_batch = config.points_per_batch or default_points_per_batch(self.device)
        self.point_grids = build_all_layer_point_grids(
            config.points_per_side, config.crop_n_layers, config.crop_n_points_downscale_factor
        )

    def settings(self) -> dict:
        out = self.config.settings()
        if self._injected:
            out.update(model_type=None, weights=f"injected {self._injected} (not identified: do not share caches)")
        return out

    @torch.no_grad()
    def __call__(self, image: np.ndarray) -> Masks:
        from segment_anything.utils.amg import generate_crop_boxes

        image = _check_image(image)
        h, w = image.shape[:2]
        crop_boxes, layer_idxs = generate_crop_boxes((h, w), self.config.crop_n_layers, self.config.crop_overlap_ratio)
        encoded = self._encode_crops([np.ascontiguousarray(image[y0:y1, x0:x1]) for x0, y0, x1, y1 in crop_boxes])
        crops: List[dict] = []
        for crop_id, (box, layer) in enumerate(zip(crop_boxes, layer_idxs)):
            crops.append(self._crop_candidates(image, box, layer, crop_id, encoded[crop_id]))
        cand = {k: torch.cat([c[k] for c in crops]) for k in crops[0] if k not in ("input_size", "crop_size", "box")}
        if len(crop_boxes) > 1 and cand["boxes"].shape[0]:
            cand = self._nms_across_crops(cand, crop_boxes)
        segs = self._full_masks(cand, crops, h, w)
        if self.config.min_mask_region_area > 0 and segs.shape[0]:
            thresh = max(self.config.box_nms_thresh, self.config.crop_nms_thresh)
            segs, members, keep = remove_small_regions(segs, cand["iou"], cand["members"], self.config.min_mask_region_area, thresh)
            cand = {**{k: v[keep] for k, v in cand.items()}, "members": members}
        return assemble_masks(segs, cand["iou"].float(), cand["members"], self.levels)

    def _encode_crops(self, crops: List[np.ndarray]) -> List[Optional[tuple]]:
        """Per crop [h, w, 3] uint8 RGB its (image embedding [1, C, h', w'], input size), encoded
        encoder_batch crops a call; None per crop when the stock encoder runs (in _set_image)."""
        from lang_splat_vdb.sam_encoder import sam_input

        if self.encoder is None:
            return [None] * len(crops)
        batch = self.config.encoder_batch
        out = []
        for start in range(0, len(crops), batch):
            images, sizes = sam_input(crops[start : start + batch], self.predictor)
            features = self.encoder(images)
            out += [(features[i : i + 1], size) for i, size in enumerate(sizes)]
        return out

    def _set_image(self, crop: np.ndarray, encoded: Optional[tuple] = None) -> None:
        """SamPredictor's state for one crop [h, w, 3] uint8 RGB (features, input_size,
        original_size), as SamPredictor.set_image leaves it; encoded = the crop's entry of
        _encode_crops, if it was encoded already."""
        if self.encoder is None:
            use_bf16 = self.config.image_encoder_bf16 and self.device.type == "cuda"
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_bf16):
                self.predictor.set_image(crop)
        else:
            features, input_size = encoded or self._encode_crops([crop])[0]
            self.predictor.reset_image()
            self.predictor.features = features
            self.predictor.original_size, self.predictor.input_size = crop.shape[:2], input_size
            self.predictor.is_image_set = True
        # The mask decoder takes its own dtype (float32 unless mask_decoder_bf16); its logits come
        # back in float32 either way (the post-processing thresholds them at 0).
        self.predictor.features = self.predictor.features.to(self.decoder_dtype)

    def _decode(self, coords: torch.Tensor, labels: torch.Tensor):
        """Point prompts [B, 1, 2] (input frame) -> SAM's 3 answers a point: low-res logits
        [B, 3, 256, 256] and predicted IoU [B, 3], float32 (SamPredictor.predict_torch without
        its upsampling to the crop, which only the survivors need)."""
        sparse, dense = self.predictor.model.prompt_encoder(points=(coords, labels), boxes=None, masks=None)
        if self._points_decoder:
            # No mask input: the dense prompt is the no-mask embedding, one for every point.
            lowres, iou = self.decoder(self.predictor.features, self._dense_pe, sparse, dense[:1])
        else:
            lowres, iou = self.decoder(
                image_embeddings=self.predictor.features, image_pe=self._dense_pe,
                sparse_prompt_embeddings=sparse.to(self.decoder_dtype), dense_prompt_embeddings=dense.to(self.decoder_dtype),
                multimask_output=True,
            )
        return lowres.float(), iou.float()

    def _crop_candidates(self, image: np.ndarray, box: List[int], layer: int, crop_id: int, encoded: Optional[tuple] = None) -> dict:
        """Masks of one crop that pass the filters and the per-crop NMS, as low-res logits
        (encoded: the crop's entry of _encode_crops, if it was encoded already)."""
        from segment_anything.utils.amg import (
            batched_mask_to_box,
            calculate_stability_score,
            is_box_near_crop_edge,
            uncrop_boxes_xyxy,
        )
        from torchvision.ops.boxes import batched_nms

        cfg = self.config
        x0, y0, x1, y1 = box
        crop = np.ascontiguousarray(image[y0:y1, x0:x1])
        ch, cw = crop.shape[:2]
        self._set_image(crop, encoded)
        thr = self.predictor.model.mask_threshold
        points = self.point_grids[layer] * np.array([[cw, ch]])
        parts: Dict[str, List[torch.Tensor]] = {k: [] for k in ("boxes", "iou", "answer", "lowres")}
        for start in range(0, len(points), self.points_per_batch):
            pts = points[start : start + self.points_per_batch]
            coords = torch.as_tensor(
                self.predictor.transform.apply_coords(pts, (ch, cw)), dtype=torch.float32, device=self.device
            )[:, None, :]
            labels = torch.ones(coords.shape[0], 1, dtype=torch.int, device=self.device)
            lowres, iou = self._decode(coords, labels)
            n_ans = lowres.shape[1]
            iou, lowres = iou.flatten(0, 1), lowres.flatten(0, 1)
            answer = torch.arange(n_ans, device=self.device).repeat(coords.shape[0])
            keep = iou > cfg.pred_iou_thresh if cfg.pred_iou_thresh > 0 else torch.ones_like(iou, dtype=torch.bool)
            iou, lowres, answer = iou[keep], lowres[keep], answer[keep]
            if cfg.filter_on_low_res:
                logits = _valid_low_res(lowres, self.predictor.input_size, self.predictor.model.image_encoder.img_size)
            else:
                logits = self.predictor.model.postprocess_masks(lowres[:, None], self.predictor.input_size, (ch, cw))[:, 0]
            stab = calculate_stability_score(logits, thr, cfg.stability_score_offset)
            binary = logits > thr
            keep = binary.flatten(1).any(1)
            if cfg.stability_score_thresh > 0:
                keep &= stab >= cfg.stability_score_thresh
            binary, iou, lowres, answer = binary[keep], iou[keep], lowres[keep], answer[keep]
            boxes = batched_mask_to_box(binary)
            if cfg.filter_on_low_res:
                boxes = _low_res_boxes_to_crop(boxes, logits.shape[-2:], (ch, cw))
            keep = ~is_box_near_crop_edge(boxes, box, [0, 0, image.shape[1], image.shape[0]])
            parts["boxes"].append(uncrop_boxes_xyxy(boxes[keep], box).float())
            parts["iou"].append(iou[keep])
            parts["answer"].append(answer[keep])
            parts["lowres"].append(lowres[keep])
            del logits, binary
        cand = {k: torch.cat(v) for k, v in parts.items()}
        n = cand["iou"].shape[0]
        members = torch.zeros(n, len(self.levels), dtype=torch.bool, device=self.device)
        for lvl, name in enumerate(self.levels):
            sel = torch.nonzero(torch.isin(cand["answer"], torch.tensor(SAM_ANSWER_LEVELS[name], device=self.device))).flatten()
            if sel.numel():
                kept = batched_nms(cand["boxes"][sel], cand["iou"][sel], torch.zeros_like(sel), cfg.box_nms_thresh)
                members[sel[kept], lvl] = True
        any_level = members.any(1)
        cand = {k: v[any_level] for k, v in cand.items()}
        cand["members"] = members[any_level]
        cand["crop_id"] = torch.full((cand["iou"].shape[0],), crop_id, dtype=torch.int64, device=self.device)
        cand["crop_area"] = torch.full((cand["iou"].shape[0],), float(cw * ch), device=self.device)
        input_size = self.predictor.input_size
        self.predictor.reset_image()
        return {**cand, "input_size": input_size, "crop_size": (ch, cw), "box": box}

    def _nms_across_crops(self, cand: dict, crop_boxes) -> dict:
        """Duplicates between crops: keep the mask from the smaller crop (it saw more detail)."""
        from torchvision.ops.boxes import batched_nms

        # Rank of crop size (0 = whole image) dominates; predicted IoU only breaks ties so the
        # choice between two masks of the same crop is deterministic.
        areas = cand["crop_area"]
        distinct = torch.unique(areas)  # ascending
        rank = (distinct.numel() - 1 - torch.searchsorted(distinct, areas)).float()
        priority = 2 * rank + cand["iou"].clamp(0, 1)
        members = cand["members"].clone()
        for lvl in range(members.shape[1]):
            sel = torch.nonzero(members[:, lvl]).flatten()
            members[:, lvl] = False
            if sel.numel():
                kept = batched_nms(cand["boxes"][sel], priority[sel], torch.zeros_like(sel), self.config.crop_nms_thresh)
                members[sel[kept], lvl] = True
        keep = members.any(1)
        out = {k: v[keep] for k, v in cand.items()}
        out["members"] = members[keep]
        return out

    def _full_masks(self, cand: dict, crops: List[dict], h: int, w: int) -> torch.Tensor:
        """[M, H, W] bool from the survivors' low-res logits, each placed back in its crop."""
        model = self.predictor.model
        segs = torch.zeros(cand["iou"].shape[0], h, w, dtype=torch.bool, device=self.device)
        for crop_id, crop in enumerate(crops):
            idx = torch.nonzero(cand["crop_id"] == crop_id).flatten()
            x0, y0, x1, y1 = crop["box"]
            for start in range(0, idx.numel(), self.points_per_batch):
                sub = idx[start : start + self.points_per_batch]
                logits = model.postprocess_masks(cand["lowres"][sub][:, None], crop["input_size"], crop["crop_size"])[:, 0]
                segs[sub, y0:y1, x0:x1] = logits > model.mask_threshold
        return segs


def remove_small_regions(segs: torch.Tensor, iou: torch.Tensor, members: torch.Tensor, min_area: int, nms_thresh: float):
    """Fill holes and drop islands smaller than min_area pixels in every mask, then NMS again
    per level, unchanged masks first (as stock SAM's post-processing).

    segs: [M, H, W] bool (changed in place); iou: [M] predicted IoU (breaks ties); members:
    [M, L] bool level membership. Returns (segs, members) of the kept masks and keep [M] bool.
    Only each mask's box plus a one-pixel margin goes to the CPU, all of them in one copy, and
    only the windows that changed come back.
    """
    from torchvision.ops.boxes import batched_nms

    m, h, w = segs.shape
    if m == 0:
        return segs, members, torch.zeros(0, dtype=torch.bool, device=members.device)
    boxes = mask_boxes(segs)
    windows = [_window(b, h, w) if b[2] >= 0 else (0, 0, 0, 0) for b in boxes.cpu().numpy()]
    flat = torch.cat([segs[i, ya:yb, xa:xb].reshape(-1) for i, (ya, yb, xa, xb) in enumerate(windows)]).cpu().numpy()
    offsets = np.cumsum([0] + [(yb - ya) * (xb - xa) for ya, yb, xa, xb in windows])

    def clean(i: int) -> Optional[np.ndarray]:
        ya, yb, xa, xb = windows[i]
        if yb == ya:
            return None
        win = flat[offsets[i] : offsets[i + 1]].reshape(yb - ya, xb - xa)
        cleaned, changed = clean_window(win, min_area, (ya > 0, yb < h, xa > 0, xb < w))
        return cleaned if changed else None

    changed = np.zeros(m, dtype=bool)
    with ThreadPoolExecutor(max_workers=max(1, min(8, torch.get_num_threads()))) as pool:
        for i, cleaned in enumerate(pool.map(clean, range(m))):
            if cleaned is None:
                continue
            changed[i] = True
            ya, yb, xa, xb = windows[i]
            segs[i, ya:yb, xa:xb] = torch.from_numpy(cleaned).to(segs.device)
            ys, xs = np.nonzero(cleaned.any(1))[0], np.nonzero(cleaned.any(0))[0]
            boxes[i] = torch.tensor([xa + xs[0], ya + ys[0], xa + xs[-1], ya + ys[-1]] if ys.size else [0, 0, -1, -1])
    # Unchanged masks first (as stock SAM); predicted IoU breaks ties deterministically.
    priority = 2 * torch.as_tensor(~changed, device=iou.device).float() + iou.clamp(0, 1)
    boxes = boxes.to(iou.device)
    members = members & (boxes[:, 2] >= 0)[:, None].to(members.device)
    nms_boxes = boxes.clamp(min=0).float()
    for lvl in range(members.shape[1]):
        sel = torch.nonzero(members[:, lvl]).flatten()
        members[:, lvl] = False
        if sel.numel():
            kept = batched_nms(nms_boxes[sel], priority[sel], torch.zeros_like(sel), nms_thresh)
            members[sel[kept], lvl] = True
    keep = members.any(1)
    return segs[keep], members[keep], keep


def _valid_low_res(lowres: torch.Tensor, input_size, encoder_size: int) -> torch.Tensor:
    """[M, 256, 256] decoder logits -> the part that covers the resized crop (SAM resizes the
    crop's longer side to encoder_size, 1024, and pads the rest at the bottom/right)."""
    scale = lowres.shape[-1] / encoder_size
    h, w = (int(np.ceil(s * scale)) for s in input_size)
    return lowres[:, :h, :w]


def _low_res_boxes_to_crop(boxes: torch.Tensor, low_res_hw, crop_hw) -> torch.Tensor:
    """XYXY boxes in low-res pixels (inclusive) -> XYXY in crop pixels (inclusive, clamped)."""
    lh, lw = low_res_hw
    ch, cw = crop_hw
    sx, sy = cw / lw, ch / lh
    out = boxes.float().clone()
    out[:, 0] = boxes[:, 0] * sx
    out[:, 2] = (boxes[:, 2] + 1) * sx - 1
    out[:, 1] = boxes[:, 1] * sy
    out[:, 3] = (boxes[:, 3] + 1) * sy - 1
    out[:, 0::2] = out[:, 0::2].clamp(0, cw - 1)
    out[:, 1::2] = out[:, 1::2].clamp(0, ch - 1)
    return out.round().to(boxes.dtype)


def clean_small_regions(mask: np.ndarray, min_area: int) -> Tuple[np.ndarray, bool]:
    """Fill holes and drop islands smaller than min_area pixels (8-connected), as stock SAM.

    mask: [H, W] bool. Returns (mask, changed). Islands are removed unless all are small,
    then the largest stays. See clean_window, which does the work on the mask's box.
    """
    ys, xs = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    if ys.size == 0:
        return mask, False
    h, w = mask.shape
    ya, yb, xa, xb = _window((xs[0], ys[0], xs[-1], ys[-1]), h, w)
    win, changed = clean_window(mask[ya:yb, xa:xb], min_area, (ya > 0, yb < h, xa > 0, xb < w))
    if not changed:
        return mask, False
    out = mask.copy()
    out[ya:yb, xa:xb] = win
    return out, True


def _window(box, h: int, w: int) -> Tuple[int, int, int, int]:
    """An inclusive x0, y0, x1, y1 box -> rows ya:yb, columns xa:xb of the box plus a
    one-pixel margin, clipped to the image."""
    x0, y0, x1, y1 = (int(v) for v in box)
    return max(y0 - 1, 0), min(y1 + 2, h), max(x0 - 1, 0), min(x1 + 2, w)


def clean_window(win: np.ndarray, min_area: int, margins: Tuple[bool, bool, bool, bool]) -> Tuple[np.ndarray, bool]:
    """clean_small_regions on a mask's window: its box plus a one-pixel margin where the
    image allows. margins: whether the top, bottom, left, right edge of the window is such a
    margin (inside the image) rather than the image border. A background region that reaches
    a margin is part of the background around the mask, never a hole; regions at the image
    border are judged as in the full image. Returns (window, changed)."""
    import cv2

    changed = False
    n, lab, stats, _ = cv2.connectedComponentsWithStats((~win).astype(np.uint8), connectivity=8)
    outside = set()
    for is_margin, edge in zip(margins, (lab[0], lab[-1], lab[:, 0], lab[:, -1])):
        if is_margin:
            outside.update(np.unique(edge).tolist())
    holes = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] < min_area and i not in outside]
    if holes:
        win = win | np.isin(lab, holes)
        changed = True
    n, lab, stats, _ = cv2.connectedComponentsWithStats(win.astype(np.uint8), connectivity=8)
    sizes = stats[1:, cv2.CC_STAT_AREA]
    if (sizes < min_area).any():
        keep = [i + 1 for i in np.nonzero(sizes >= min_area)[0]] or [int(np.argmax(sizes)) + 1]
        win = np.isin(lab, keep)
        changed = True
    return win, changed


# --------------------------------------------------------------------------------------------
# Weight-free fallback


@dataclass
class FelzenszwalbMasksConfig:
    """scikit-image's Felzenszwalb segmentation: no weights, regions instead of objects.

    Each level is a partition of the image; coarser levels use a larger scale
    (whole = 4 x scale, part = scale, subpart = scale / 4, default = scale).
    """

    levels: Tuple[str, ...] = ("default",)
    scale: float = 300.0
    """Felzenszwalb's scale: higher means larger regions."""
    sigma: float = 0.8
    """Gaussian smoothing (pixels) before segmenting."""
    min_area_fraction: float = 0.002
    """Smallest region, as a fraction of the image area (merged into a neighbour below it)."""

    def setup(self) -> "FelzenszwalbMaskGenerator":
        return FelzenszwalbMaskGenerator(self)

    def settings(self) -> dict:
        return {
            "generator": "felzenszwalb",
            "levels": list(_check_levels(self.levels)),
            "scale": self.scale,
            "sigma": self.sigma,
            "min_area_fraction": self.min_area_fraction,
        }


_FELZENSZWALB_LEVEL_SCALE = {"default": 1.0, "whole": 4.0, "part": 1.0, "subpart": 0.25}


class FelzenszwalbMaskGenerator:
    """Fallback segmenter: every region of a Felzenszwalb partition is a mask (score 1)."""

    def __init__(self, config: FelzenszwalbMasksConfig):
        _check_fields(config, (
            ("scale", float, lambda v: v > 0, "a positive number (300 is the default; higher, larger regions)"),
            ("sigma", float, lambda v: v >= 0, "0 or more pixels"),
            ("min_area_fraction", float, lambda v: 0 <= v < 1, "a fraction in [0, 1)"),
        ))
        self.config = config
        self.levels = _check_levels(config.levels)

    def settings(self) -> dict:
        return self.config.settings()

    def __call__(self, image: np.ndarray) -> Masks:
        from skimage.segmentation import felzenszwalb

        image = _check_image(image)
        h, w = image.shape[:2]
        min_size = max(1, int(round(self.config.min_area_fraction * h * w)))
        segs, members = [], []
        for lvl, name in enumerate(self.levels):
            regions = felzenszwalb(
                image, scale=self.config.scale * _FELZENSZWALB_LEVEL_SCALE[name], sigma=self.config.sigma, min_size=min_size
            )
            regions = torch.as_tensor(regions.astype(np.int64))
            ids = torch.unique(regions)
            segs.append(regions[None] == ids[:, None, None])
            mem = torch.zeros(ids.numel(), len(self.levels), dtype=torch.bool)
            mem[:, lvl] = True
            members.append(mem)
        segmentations = torch.cat(segs)
        return assemble_masks(segmentations, torch.ones(segmentations.shape[0]), torch.cat(members), self.levels)


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(
            f"expected an RGB image as a [H, W, 3] uint8 array, got shape {image.shape} and dtype "
            f"{image.dtype}; convert it first (e.g. PIL.Image.open(path).convert('RGB'))."
        )
    return np.ascontiguousarray(image)


# The config type of a mask generator, for fields that choose one: on the command line
# `masks:sam ...` or `masks:felzenszwalb ...`.
MasksConfig = Union[
    Annotated[SAMMasksConfig, tyro.conf.subcommand("sam")],
    Annotated[FelzenszwalbMasksConfig, tyro.conf.subcommand("felzenszwalb")],
]
