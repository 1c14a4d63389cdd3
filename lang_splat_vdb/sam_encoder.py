"""Stage 3, masks: SAM's image encoder with fused attention and weights in one dtype.

segment-anything's `ImageEncoderViT` (a ViTDet backbone: patch embedding, transformer blocks
that attend within 14x14 windows except a few global ones, a convolutional neck) computes each
attention as an explicit [L, L] score matrix, adds the decomposed relative-position term to it,
and takes the softmax; under bfloat16 autocast every layer also casts its float32 weights on
every call. `SDPAImageEncoder` gives the same image embedding from the same weights with:

- attention through `torch.nn.functional.scaled_dot_product_attention` (fused kernels, no
  float32 score matrix), the relative-position term passed as its additive `attn_mask`;
- the weights read once in the encoder's dtype or in bfloat16, not cast per call;
- any number of images a call ([B, 3, S, S]), each independent of the others.

Notation: C channels (1280 in vit_h), H heads of width d = C/H, a token grid h x w (64 x 64
for SAM's 1024 px input), windows of s x s tokens (s = 14; the grid is padded with zero
tokens at the bottom and right to a multiple of s, as stock pads it, and the padded tokens
are attended to, as in stock). Token tensors are channels last, [B, h, w, C].

The relative-position term (MViTv2's decomposed form, as segment-anything adds it): for a
query at grid position (y, x) with (unscaled) query vector q and a key at (y', x'),
    bias = q . Rh[y, y'] + q . Rw[x, x'],
Rh [h_q, h_k, d] and Rw [w_q, w_k, d] gathered once from the block's rel_pos_h / rel_pos_w
(segment-anything's `get_rel_pos`). Per query it is two small products ([h_k] and [w_k]
numbers), broadcast to the [h_k * w_k] keys: the bias is built in the compute dtype
(bfloat16: 0.5 GB a global block per 1024 px image at H = 16), never in float32 unless the
encoder runs in float32.

Precision in bfloat16: matmuls, attention and convolutions in bfloat16, as autocast runs them;
the residual stream, the layer norms and the neck's norms in float32 (under autocast the
residual adds and the blocks' LayerNorms run in float32 too), so rounding does not accumulate
over the 32 blocks.
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

_BLOCK_PARTS = ("norm1", "attn", "norm2", "mlp", "window_size")
_ATTENTION_PARTS = ("qkv", "proj", "num_heads", "use_rel_pos", "scale")


def layout_problem(encoder: nn.Module) -> Optional[str]:
    """None when `encoder` is laid out as segment-anything's ImageEncoderViT (what
    `SDPAImageEncoder` reads), else what differs, in words."""
    name = type(encoder).__name__
    missing = [p for p in ("img_size", "patch_embed", "pos_embed", "blocks", "neck") if not hasattr(encoder, p)]
    if missing:
        return f"{name} has no {', '.join(missing)}"
    proj = getattr(encoder.patch_embed, "proj", None)
    if not (isinstance(proj, nn.Conv2d) and proj.kernel_size == proj.stride and proj.padding == (0, 0)
            and proj.dilation == (1, 1) and proj.groups == 1 and proj.bias is not None):
        return f"{name}.patch_embed is not a patch convolution (Conv2d with kernel = stride, no padding, a bias)"
    if not len(encoder.blocks):
        return f"{name} has no blocks"
    for i, block in enumerate(encoder.blocks):
        missing = [p for p in _BLOCK_PARTS if not hasattr(block, p)]
        missing += [f"attn.{p}" for p in _ATTENTION_PARTS if not hasattr(getattr(block, "attn", None), p)]
        missing += [f"mlp.{p}" for p in ("lin1", "lin2", "act") if not hasattr(getattr(block, "mlp", None), p)]
        if missing:
            return f"{name}.blocks[{i}] has no {', '.join(missing)}"
        if not all(isinstance(n, nn.LayerNorm) for n in (block.norm1, block.norm2)):
            return f"{name}.blocks[{i}]'s norms are not LayerNorms"
        if block.attn.use_rel_pos and not all(hasattr(block.attn, p) for p in ("rel_pos_h", "rel_pos_w")):
            return f"{name}.blocks[{i}].attn uses relative positions but has no rel_pos_h / rel_pos_w"
    neck = encoder.neck
    convs = [neck[0], neck[2]] if isinstance(neck, nn.Sequential) and len(neck) == 4 else []
    if not (convs and all(isinstance(c, nn.Conv2d) and c.bias is None and c.groups == 1 and c.stride == (1, 1)
                          and c.dilation == (1, 1) for c in convs)
            and convs[0].kernel_size == (1, 1) and convs[1].kernel_size == (3, 3) and convs[1].padding == (1, 1)
            and all(hasattr(neck[j], a) for j in (1, 3) for a in ("weight", "bias", "eps"))):
        return f"{name}.neck is not (1x1 Conv2d, LayerNorm2d, 3x3 Conv2d, LayerNorm2d), all convolutions without bias"
    return None


def _norm(n: nn.Module) -> Tuple[torch.Tensor, torch.Tensor, float]:
    """A layer norm's affine weights, kept in float32 (the norms run in float32)."""
    return n.weight.detach().float(), n.bias.detach().float(), float(n.eps)


def _layer_norm(x: torch.Tensor, norm: Tuple[torch.Tensor, torch.Tensor, float], dtype: torch.dtype) -> torch.Tensor:
    """LayerNorm over the last axis of the float32 x, the result in `dtype`."""
    return F.layer_norm(x, x.shape[-1:], norm[0], norm[1], norm[2]).to(dtype)


def _masked_width(n: int) -> int:
    # CUDA's memory-efficient attention wants the mask's row stride a multiple of 8 elements
    # (it copies a mask that is not): rows are allocated that wide, the mask is a view.
    return -(-n // 8) * 8


def relative_position_bias(q: torch.Tensor, rh: torch.Tensor, rw: torch.Tensor, grid: Tuple[int, int]) -> torch.Tensor:
    """The decomposed relative-position term as an additive attention mask.

    q [N, H, L, d] (unscaled queries of N windows or images, L = h*w tokens of the grid,
    row-major), rh [h, h, d], rw [w, w, d] -> [N, H, L, L] in q's dtype: entry
    (query (y, x), key (y', x')) = q . rh[y, y'] + q . rw[x, x'].
    """
    n, heads, length, _ = q.shape
    h, w = grid
    qg = q.unflatten(2, grid)  # [N, H, h, w, d]
    along_h = torch.einsum("nayxc,ykc->nayxk", qg, rh)  # [N, H, h, w, h']
    along_w = torch.einsum("nayxc,xkc->nayxk", qg, rw)  # [N, H, h, w, w']
    bias = q.new_empty(n, heads, length, _masked_width(length))[..., :length]
    torch.add(along_h[..., :, None], along_w[..., None, :], out=bias.view(n, heads, h, w, h, w))
    return bias


def sam_input(crops: Sequence[np.ndarray], predictor) -> Tuple[torch.Tensor, List[Tuple[int, int]]]:
    """uint8 RGB crops [h_i, w_i, 3] -> SAM's encoder input [B, 3, S, S] float32 on the model's
    device and each crop's resized size (h, w), as segment-anything's SamPredictor.set_image
    prepares one image: longest side resized to S, normalised, padded at the bottom/right."""
    model = predictor.model
    batch, sizes = [], []
    for crop in crops:
        if model.image_format != "RGB":
            crop = crop[..., ::-1]
        resized = torch.as_tensor(predictor.transform.apply_image(crop), device=predictor.device)
        sizes.append(tuple(resized.shape[:2]))
        batch.append(model.preprocess(resized.permute(2, 0, 1)[None]))
    return torch.cat(batch), sizes


class SDPAImageEncoder:
    """SAM's image encoder (segment-anything's ImageEncoderViT) for inference.

    Reads the encoder's weights once, in `dtype` (default: the encoder's own; bfloat16 for a
    faster encoder whose embeddings differ at bfloat16 precision; the norms stay float32), on
    the encoder's device. A snapshot: build it again after changing the encoder's weights. In
    the encoder's own dtype its linear and convolution weights are shared, not copied.
    """

    def __init__(self, encoder: nn.Module, dtype: Optional[torch.dtype] = None):
        problem = layout_problem(encoder)
        if problem:
            raise TypeError(f"SDPAImageEncoder reads segment-anything's ImageEncoderViT: {problem}. "
                            "Encode with the encoder's own forward instead.")
        from segment_anything.modeling.image_encoder import get_rel_pos

        proj = encoder.patch_embed.proj
        self.dtype = dt = dtype or proj.weight.dtype
        self.device = proj.weight.device
        self.img_size = int(encoder.img_size)
        self.patch = proj.kernel_size
        self.in_chans = proj.in_channels
        self.grid = (self.img_size // self.patch[0], self.img_size // self.patch[1])
        self.patch_embed = (proj.weight.detach().to(dt), proj.bias.detach().to(dt))
        self.pos_embed = None if encoder.pos_embed is None else encoder.pos_embed.detach().float()  # [1, h, w, C]

        def linear(layer: nn.Linear):
            return layer.weight.detach().to(dt), None if layer.bias is None else layer.bias.detach().to(dt)

        self.blocks = []
        for block in encoder.blocks:
            attn = block.attn
            window = int(block.window_size)
            grid = (window, window) if window > 0 else self.grid
            rel = None
            if attn.use_rel_pos:
                rel = tuple(get_rel_pos(s, s, r.detach()).to(dt) for s, r in zip(grid, (attn.rel_pos_h, attn.rel_pos_w)))
            self.blocks.append({
                "norm1": _norm(block.norm1), "qkv": linear(attn.qkv), "proj": linear(attn.proj),
                "heads": int(attn.num_heads), "scale": float(attn.scale), "window": window, "rel": rel,
                "norm2": _norm(block.norm2), "lin1": linear(block.mlp.lin1), "act": block.mlp.act, "lin2": linear(block.mlp.lin2),
            })
        neck = encoder.neck
        self.neck_1x1 = neck[0].weight.detach()[:, :, 0, 0].to(dt)  # [C_out, C] as a linear map
        self.neck_norm1 = _norm(neck[1])
        self.neck_3x3 = neck[2].weight.detach().to(dt)
        self.neck_norm2 = _norm(neck[3])

    @torch.no_grad()
    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """images [B, 3, S, S] (SAM's encoder input: normalised and padded, e.g. `sam_input`)
        -> image embeddings [B, C_out, h, w] in `self.dtype` (C_out = 256, h = w = S / 16 for
        SAM): what `ImageEncoderViT.forward` returns, image by image."""
        s = self.img_size
        if images.dim() != 4 or tuple(images.shape[1:]) != (self.in_chans, s, s) or not images.is_floating_point():
            raise ValueError(f"SDPAImageEncoder encodes [B, {self.in_chans}, {s}, {s}] float images (SAM's preprocessed, "
                             f"padded input), got {list(images.shape)} {images.dtype}: resize the longest side to {s}, "
                             "normalise and pad first (sam_input does, as SamPredictor.set_image).")
        if images.device != self.device:
            raise ValueError(f"SDPAImageEncoder's weights are on {self.device}, the images on {images.device}: "
                             f"move the images (images.to('{self.device}')).")
        dt = self.dtype
        x = F.conv2d(images.to(dt), *self.patch_embed, stride=self.patch).permute(0, 2, 3, 1).float()  # the residual stream [B, h, w, C]
        if self.pos_embed is not None:
            x = x + self.pos_embed
        for blk in self.blocks:
            x = x + self._attention(blk, _layer_norm(x, blk["norm1"], dt))
            hidden = blk["act"](F.linear(_layer_norm(x, blk["norm2"], dt), *blk["lin1"]))
            x = x + F.linear(hidden, *blk["lin2"])
        x = _layer_norm(F.linear(x.to(dt), self.neck_1x1).float(), self.neck_norm1, dt)
        x = F.conv2d(x.permute(0, 3, 1, 2), self.neck_3x3, padding=1).permute(0, 2, 3, 1)
        return _layer_norm(x.float(), self.neck_norm2, dt).permute(0, 3, 1, 2).contiguous()

    def _attention(self, blk: dict, x: torch.Tensor) -> torch.Tensor:
        """A block's attention (windowed or global) and output projection: [B, h, w, C] -> same."""
        b, h, w, c = x.shape
        heads, s = blk["heads"], blk["window"]
        if s > 0:  # zero tokens at the bottom/right up to whole windows, then [B * windows, s, s, C]
            hp, wp = -(-h // s) * s, -(-w // s) * s
            x = F.pad(x, (0, 0, 0, wp - w, 0, hp - h))
            x = x.view(b, hp // s, s, wp // s, s, c).transpose(2, 3).reshape(-1, s, s, c)
        n, gh, gw, _ = x.shape
        q, k, v = F.linear(x, *blk["qkv"]).view(n, gh * gw, 3, heads, -1).permute(2, 0, 3, 1, 4)  # [N, H, L, d] each
        bias = None if blk["rel"] is None else relative_position_bias(q, *blk["rel"], (gh, gw))
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=blk["scale"])  # [N, H, L, d]
        if s > 0:  # back to the grid, padding dropped: the projection runs on real tokens only
            out = out.view(b, hp // s, wp // s, heads, s, s, -1).permute(0, 1, 4, 2, 5, 3, 6).reshape(b, hp, wp, c)[:, :h, :w]
        else:
            out = out.transpose(1, 2).reshape(b, h, w, c)
        return F.linear(out, *blk["proj"])
