"""Stage 3, masks: SAM's mask decoder for many point prompts on one image.

Automatic mask generation asks SAM's mask decoder about a grid of single points on one
image: B prompts, one image embedding, no mask input. segment-anything's `MaskDecoder`
serves any batch of (image, prompt) pairs, so it copies the image embedding, the dense prompt
and the positional encoding B times before its two-way transformer, then projects every copy
alike. `PointPromptDecoder` gives the same answers (the three multimask answers' low-res
logits and predicted IoU) from the same weights, keeping what does not depend on the prompt
unbatched and folding the attention projections where that shrinks the per-pixel products.

Notation: C channels (256 in SAM), N = h*w image tokens (64*64; token n is pixel
(n // w, n % w)), T tokens a prompt (the IoU token, the 4 mask tokens, the prompt's points), H
heads of width d in an attention, D = H*d (C/2 in the cross attentions), s = 1/sqrt(d). Image
tensors are channels last: [N, C] when shared by all prompts, [B, N, C] once they differ.
Linear weights are torch's [out, in]; W_h is head h's d rows of a projection (d columns of an
output projection).

What is shared or folded (the same maths, rounded differently):
- The first two-way block sees one image for every prompt: the token-to-image keys and values
  and the image-to-token queries are projected once ([N, D]), and the B*T token queries attend
  to the shared keys as one sequence.
- Image-to-token attention has T keys a prompt, so its output projection and bias fold into
  the values, V'_h = V_h Wo_h^T + bo / H ([T, C] a head; a head's weights sum to 1): the image
  side is one [N, H*T] x [H*T, C] product added to the residual. After the first block the
  query projection folds into the keys too: scores_h = (x + pe) (s K_h Wq_h)^T + s K_h bq_h.
- Token-to-image attention after the first block: s Q_h Wk_h is a query in the image's own C
  channels, so the image tokens are not projected (the key bias adds a constant per query,
  which the softmax cancels); the output is sum_h (P_h x) Wv_h^T Wo_h^T + Wo bv + bo.
- Output upscaling: a 2x2 transposed convolution of stride 2 is a per-pixel linear map, done
  channels last, with its LayerNorm over the last axis; the single-mask token (the answer
  multimask output drops) gets no hypernetwork and no mask product.
At SAM's sizes (T = 7, H = 8) that is ~0.86 G multiply-adds a prompt against stock's ~1.79 G,
and no B-fold copies of the image embedding, the dense prompt or the positional encoding.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

_DECODER_PARTS = ("iou_token", "mask_tokens", "transformer", "output_upscaling", "output_hypernetworks_mlps", "iou_prediction_head")
_BLOCK_PARTS = ("self_attn", "norm1", "cross_attn_token_to_image", "norm2", "mlp", "norm3", "norm4",
                "cross_attn_image_to_token", "skip_first_layer_pe")


def layout_problem(decoder: nn.Module) -> Optional[str]:
    """None when `decoder` is laid out as segment-anything's MaskDecoder over a TwoWayTransformer
    (what `PointPromptDecoder` reads), else what differs, in words."""
    name = type(decoder).__name__
    missing = [p for p in _DECODER_PARTS if not hasattr(decoder, p)]
    if missing:
        return f"{name} has no {', '.join(missing)}"
    tr = decoder.transformer
    if not all(hasattr(tr, p) for p in ("layers", "final_attn_token_to_image", "norm_final_attn")) or not len(tr.layers):
        return f"{name}.transformer ({type(tr).__name__}) is not a TwoWayTransformer"
    for i, block in enumerate(tr.layers):
        missing = [p for p in _BLOCK_PARTS if not hasattr(block, p)]
        if missing:
            return f"{name}.transformer.layers[{i}] has no {', '.join(missing)}"
    up = decoder.output_upscaling
    convs = [up[0], up[3]] if len(up) == 5 else []
    if not convs or not all(
        isinstance(c, nn.ConvTranspose2d) and c.kernel_size == (2, 2) and c.stride == (2, 2) and c.padding == (0, 0)
        and c.output_padding == (0, 0) and c.dilation == (1, 1) and c.groups == 1 and c.bias is not None
        for c in convs
    ) or not hasattr(up[1], "eps"):
        return f"{name}.output_upscaling is not (2x2 stride-2 ConvTranspose2d, LayerNorm2d, act, ConvTranspose2d, act)"
    return None


def _linear(layer: nn.Linear, dtype: torch.dtype) -> Tuple[torch.Tensor, torch.Tensor]:
    return layer.weight.detach().to(dtype), layer.bias.detach().to(dtype)


def _attention(attn: nn.Module, dtype: torch.dtype) -> dict:
    """An Attention's projections, with the head count and width."""
    out = {"heads": attn.num_heads, "d": attn.internal_dim // attn.num_heads}
    for name in ("q", "k", "v", "out"):
        out[f"w{name[0]}"], out[f"b{name[0]}"] = _linear(getattr(attn, f"{name}_proj"), dtype)
    return out


def _fold_values_into_output(a: dict, dtype: torch.dtype) -> dict:
    """Token-to-image attention on per-prompt image tokens: M_h = Wv_h^T Wo_h^T as one
    linear weight [C, H*C], and its bias Wo bv + bo (computed in float64, stored in `dtype`)."""
    h, d = a["heads"], a["d"]
    wv, wo = a["wv"].double(), a["wo"].double()
    c = wv.shape[1]
    m = torch.einsum("hdc,ehd->hce", wv.view(h, d, c), wo.view(-1, h, d))
    return {**a, "m": m.reshape(h * c, -1).T.contiguous().to(dtype), "b_m": (wo @ a["bv"].double() + a["bo"].double()).to(dtype)}


def _layer_norm(x: torch.Tensor, norm: Tuple[torch.Tensor, torch.Tensor, float]) -> torch.Tensor:
    return F.layer_norm(x, x.shape[-1:], norm[0], norm[1], norm[2])


def _heads(x: torch.Tensor, h: int) -> torch.Tensor:
    """[..., L, H*d] -> [..., H, L, d], a view."""
    return x.unflatten(-1, (h, -1)).transpose(-3, -2)


def _self_attention(a: dict, q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Attention among a prompt's tokens (queries = keys = q): [B, T, C] -> [B, T, C]."""
    h = a["heads"]
    out = F.scaled_dot_product_attention(
        _heads(F.linear(q, a["wq"], a["bq"]), h), _heads(F.linear(q, a["wk"], a["bk"]), h),
        _heads(F.linear(v, a["wv"], a["bv"]), h),
    )
    return F.linear(out.transpose(1, 2).flatten(2), a["wo"], a["bo"])


def _token_to_shared_image(a: dict, q: torch.Tensor, k_img: torch.Tensor, v_img: torch.Tensor) -> torch.Tensor:
    """Tokens [B, T, C] attend to the one image's keys and values, projected once:
    k_img, v_img [N, D] -> [B, T, C]. All B*T queries form one sequence a head."""
    b, t, _ = q.shape
    h = a["heads"]
    queries = F.linear(q, a["wq"], a["bq"]).view(1, b * t, h, -1).transpose(1, 2)  # [1, H, B*T, d]
    # 4-d inputs: CUDA's fused attention kernels take no others
    out = F.scaled_dot_product_attention(queries, _heads(k_img, h)[None], _heads(v_img, h)[None])  # [1, H, B*T, d]
    return F.linear(out[0].transpose(0, 1).reshape(b, t, -1), a["wo"], a["bo"])


def _token_to_image(a: dict, q: torch.Tensor, kp: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Tokens [B, T, C] attend to per-prompt image tokens x [B, N, C] with keys from
    kp = x + pe [B, N, C], neither projected: -> [B, T, C]."""
    b, t, c = q.shape
    h, d = a["heads"], a["d"]
    queries = F.linear(q, a["wq"], a["bq"]).view(b, t, h, d)
    folded = torch.einsum("bthd,hdc->bhtc", queries, a["wk"].view(h, d, c)).reshape(b, h * t, c)
    pooled = F.scaled_dot_product_attention(folded[:, None], kp[:, None], x[:, None], scale=1 / math.sqrt(d))  # [B, 1, H*T, C]
    pooled = pooled.view(b, h, t, c).transpose(1, 2).reshape(b, t, h * c)
    return F.linear(pooled, a["m"], a["b_m"])


def _image_to_token(a: dict, q: torch.Tensor, v: torch.Tensor, residual: torch.Tensor, *,
                    kp: Optional[torch.Tensor] = None, image_queries: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Image tokens attend to a prompt's T tokens (keys from q, values from v, [B, T, C]):
    residual + attention -> [B, N, C]. A per-prompt residual [B, N, C] is added to in place, a
    shared one [N, C] is copied. The image side is either kp = x + pe [B, N, C] (per prompt:
    the query projection folds into the keys) or image_queries [N, D] (one image for all
    prompts, projected once)."""
    b, t, c = v.shape
    h, d = a["heads"], a["d"]
    keys = F.linear(q, a["wk"], a["bk"]).view(b, t, h, d) / math.sqrt(d)
    if image_queries is not None:
        # head h's keys in head h's columns: [B, H*T, D] x [D, N] as one product
        eye = torch.eye(h, dtype=keys.dtype, device=keys.device)
        scores = torch.einsum("bthd,hg->bhtgd", keys, eye).reshape(b, h * t, h * d) @ image_queries.T
    else:
        folded = torch.einsum("bthd,hdc->bhtc", keys, a["wq"].view(h, d, c)).reshape(b, h * t, c)
        bias = torch.einsum("bthd,hd->bht", keys, a["bq"].view(h, d)).reshape(b, h * t, 1)
        scores = torch.baddbmm(bias, folded, kp.transpose(1, 2))  # [B, H*T, N]
    weights = scores.view(b, h, t, -1).softmax(dim=2).view(b, h * t, -1)  # over each head's T keys
    values = F.linear(v, a["wv"], a["bv"]).view(b, t, h, d)
    outputs = (torch.einsum("bthd,chd->bhtc", values, a["wo"].view(c, h, d)) + a["bo"] / h).reshape(b, h * t, c)
    if residual.dim() == 3:
        return residual.baddbmm_(weights.transpose(1, 2), outputs)
    return torch.baddbmm(residual, weights.transpose(1, 2), outputs)


class PointPromptDecoder:
    """SAM's mask decoder, multimask output, for B point prompts on one image.

    Reads the weights of a segment-anything `MaskDecoder` (over a `TwoWayTransformer`) once,
    in `dtype` (default: the decoder's own; e.g. bfloat16 for a faster decoder whose answers
    differ at bfloat16 precision), on the decoder's device. A snapshot: build it again after
    changing the decoder's weights. Inference only.
    """

    def __init__(self, decoder: nn.Module, dtype: Optional[torch.dtype] = None):
        problem = layout_problem(decoder)
        if problem:
            raise TypeError(f"PointPromptDecoder reads segment-anything's MaskDecoder with a TwoWayTransformer: {problem}. "
                            "Decode with the decoder's own forward instead.")
        self.dtype = dtype or decoder.iou_token.weight.dtype
        dt = self.dtype
        tr = decoder.transformer
        self.output_tokens = torch.cat([decoder.iou_token.weight, decoder.mask_tokens.weight]).detach().to(dt)  # [5, C]

        def norm(n):
            return (n.weight.detach().to(dt), n.bias.detach().to(dt), n.eps)

        self.blocks = []
        for i, block in enumerate(tr.layers):
            t2i = _attention(block.cross_attn_token_to_image, dt)
            self.blocks.append({
                "skip_pe": bool(block.skip_first_layer_pe),
                "self": _attention(block.self_attn, dt), "norm1": norm(block.norm1),
                # the first block's image tokens are shared: it projects them (once) as stock does
                "t2i": t2i if i == 0 else _fold_values_into_output(t2i, dt), "norm2": norm(block.norm2),
                "mlp": (*_linear(block.mlp.lin1, dt), block.mlp.act, *_linear(block.mlp.lin2, dt)), "norm3": norm(block.norm3),
                "i2t": _attention(block.cross_attn_image_to_token, dt), "norm4": norm(block.norm4),
            })
        self.final = _fold_values_into_output(_attention(tr.final_attn_token_to_image, dt), dt)
        self.norm_final = norm(tr.norm_final_attn)

        up = decoder.output_upscaling
        conv1, conv2 = up[0], up[3]
        # [in, out, i, j] -> a linear map per pixel to the 2x2 output pixels, [(i, j, out), in]
        self.up1 = (conv1.weight.detach().permute(2, 3, 1, 0).flatten(0, 2).to(dt), conv1.bias.detach().repeat(4).to(dt))
        self.up_norm = norm(up[1])
        self.up2 = (conv2.weight.detach().permute(2, 3, 1, 0).flatten(0, 2).to(dt), conv2.bias.detach().repeat(4).to(dt))
        self.up_acts = (up[2], up[4])
        # Multimask output: mask tokens 1.. (token 0 is the single-mask answer).
        answers = range(1, decoder.num_mask_tokens)
        self.n_answers = len(answers)
        hyper = [decoder.output_hypernetworks_mlps[m] for m in answers]
        self.hyper = [
            (torch.stack([mlp.layers[j].weight.detach() for mlp in hyper]).to(dt),
             torch.stack([mlp.layers[j].bias.detach() for mlp in hyper]).to(dt))
            for j in range(len(hyper[0].layers))
        ]
        head = decoder.iou_prediction_head
        self.iou_layers = [_linear(layer, dt) for layer in head.layers]
        self.iou_layers[-1] = tuple(p[1:] for p in self.iou_layers[-1])  # the multimask answers' IoU
        self.iou_sigmoid = bool(getattr(head, "sigmoid_output", False))

    @torch.no_grad()
    def __call__(
        self,
        image_embedding: torch.Tensor,
        image_pe: torch.Tensor,
        sparse_prompt_embeddings: torch.Tensor,
        dense_prompt_embedding: torch.Tensor,
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """One image, B prompts -> (low-res mask logits [B, A, 4h, 4w], predicted IoU [B, A]) in
        `self.dtype`, A = 3 answers a prompt: what `MaskDecoder(..., multimask_output=True)`
        returns for the image repeated B times.

        image_embedding [1, C, h, w] (SAM's image encoder), image_pe [1, C, h, w]
        (`PromptEncoder.get_dense_pe()`), sparse_prompt_embeddings [B, P, C] (the prompt
        encoder's point embeddings), dense_prompt_embedding [1, C, h, w]: the dense prompt,
        the same for every prompt (SAM's no-mask embedding when no mask is given).
        """
        for what, x in (("image_embedding", image_embedding), ("image_pe", image_pe), ("dense_prompt_embedding", dense_prompt_embedding)):
            if x.dim() != 4 or x.shape[0] != 1:
                raise ValueError(f"PointPromptDecoder decodes one image with one dense prompt for all prompts: {what} must be "
                                 f"[1, C, h, w], got {list(x.shape)}. Call it once per image (and pass one dense prompt).")
        dt = self.dtype
        _, c, hh, ww = image_embedding.shape
        src = (image_embedding + dense_prompt_embedding).to(dt).flatten(2)[0].T.contiguous()  # [N, C]
        pe = image_pe.to(dt).flatten(2)[0].T.contiguous()  # [N, C]
        sparse = sparse_prompt_embeddings.to(dt)
        b = sparse.shape[0]
        tokens = torch.cat([self.output_tokens.expand(b, -1, -1), sparse], dim=1)  # [B, T, C], also the tokens' pe

        queries, keys = tokens, None
        for i, blk in enumerate(self.blocks):
            if blk["skip_pe"]:
                queries = _self_attention(blk["self"], queries, queries)
            else:
                queries = queries + _self_attention(blk["self"], queries + tokens, queries)
            queries = _layer_norm(queries, blk["norm1"])
            t2i, i2t = blk["t2i"], blk["i2t"]
            if i == 0:
                kp = src + pe  # [N, C], shared
                attn = _token_to_shared_image(t2i, queries + tokens, F.linear(kp, t2i["wk"], t2i["bk"]), F.linear(src, t2i["wv"], t2i["bv"]))
            else:
                kp = keys + pe  # [B, N, C]
                attn = _token_to_image(t2i, queries + tokens, kp, keys)
            queries = _layer_norm(queries + attn, blk["norm2"])
            w1, b1, act, w2, b2 = blk["mlp"]
            queries = _layer_norm(queries + F.linear(act(F.linear(queries, w1, b1)), w2, b2), blk["norm3"])
            if i == 0:
                image_queries = F.linear(kp, i2t["wq"], i2t["bq"])  # [N, D], shared
                attn = _image_to_token(i2t, queries + tokens, queries, src, image_queries=image_queries)
            else:
                attn = _image_to_token(i2t, queries + tokens, queries, keys, kp=kp)
            keys = _layer_norm(attn, blk["norm4"])

        queries = _layer_norm(queries + _token_to_image(self.final, queries + tokens, keys + pe, keys), self.norm_final)
        return self._masks(keys, queries[:, 2 : 2 + self.n_answers], hh, ww), self._iou(queries[:, 0])

    def _masks(self, keys: torch.Tensor, mask_tokens: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """Image tokens [B, N, C] upscaled 4x, times each answer's hypernetwork output:
        [B, A, 4h, 4w]."""
        b = keys.shape[0]
        up = F.linear(keys, *self.up1).view(b, h * w * 4, -1)  # pixel (2y+i, 2x+j) at row (y, x, i, j)
        up = self.up_acts[0](_layer_norm(up, self.up_norm))
        up = self.up_acts[1](F.linear(up, *self.up2).view(b, h * w * 16, -1))  # rows (y, x, i, j, k, l)
        hyper = mask_tokens.transpose(0, 1)  # [A, B, C]
        for j, (wj, bj) in enumerate(self.hyper):
            hyper = torch.baddbmm(bj[:, None], hyper, wj.transpose(1, 2))
            if j < len(self.hyper) - 1:
                hyper = F.relu(hyper)
        masks = hyper.transpose(0, 1) @ up.transpose(1, 2)  # [B, A, N*16]
        # output pixel (4y + 2i + k, 4x + 2j + l)
        a = masks.shape[1]
        return masks.view(b, a, h, w, 2, 2, 2, 2).permute(0, 1, 2, 4, 6, 3, 5, 7).reshape(b, a, 4 * h, 4 * w)

    def _iou(self, iou_token: torch.Tensor) -> torch.Tensor:
        x = iou_token
        for j, (wj, bj) in enumerate(self.iou_layers):
            x = F.linear(x, wj, bj)
            if j < len(self.iou_layers) - 1:
                x = F.relu(x)
        return torch.sigmoid(x) if self.iou_sigmoid else x
