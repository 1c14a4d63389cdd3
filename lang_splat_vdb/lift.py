"""Stage 5, lift: one embedding per Gaussian, the contribution-weighted mean of 2D embeddings.

For Gaussian i, over every view v and pixel p that carries a mask label:

    e_i = sum_{v,p} w_i(p) * E_v[label_v(p)]  /  sum_{v,p} w_i(p)

where w_i(p) = alpha_i(p) * T_i(p) is the Gaussian's blending weight at the pixel (from
`gsplat_patch.contributors`) and E_v[m] the embedding of mask m in view v. No optimisation:
this is one pass of sums.

Pixels with no mask (label -1: SAM covers only part of an image) do not vote, but their weight
is kept apart as `unlabelled_weight`: a Gaussian of the background, seen once through an
object's outline and otherwise only on unlabelled pixels, would take that object's embedding
from a sliver of its weight. `LiftedEmbeddings.kept(min_labelled_share)` drops such Gaussians.

The sums are accumulated sparsely: per view the (Gaussian, mask) pairs that occur are found
with one `torch.unique`, their weights summed, and only then multiplied by the mask
embeddings. Memory is O(N * D) for the running sums plus the pairs of one view; a dense
N x masks array is never formed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import torch
from torch import Tensor

# Rows of the pair x D product formed at once; bounds the transient memory of a large view
# (1296x840 pixels x K=16 can give millions of pairs) to about 256 MB in float32.
_PAIR_ELEMENT_BUDGET = 1 << 26


@dataclass
class LiftedEmbeddings:
    """Per-Gaussian lifted embeddings.

    embeddings: [N, D] float32, the weighted mean (not re-normalised; the store normalises).
        Rows of Gaussians that no mask saw are zero: check `observed`, never trust a zero row.
    weight_sum: [N] float32, sum of w_i(p) over all labelled pixels of all views.
    n_obs: [N] int32, how many (view, mask) embeddings were averaged into the Gaussian.
    unlabelled_weight: [N] float32, sum of w_i(p) over pixels that no mask covers.
    """

    embeddings: Tensor
    weight_sum: Tensor
    n_obs: Tensor
    unlabelled_weight: Tensor

    @property
    def observed(self) -> Tensor:
        """[N] bool: Gaussians that at least one mask saw."""
        return self.weight_sum > 0

    @property
    def labelled_share(self) -> Tensor:
        """[N] float32 in [0, 1]: the share of a Gaussian's weight that fell on masked pixels
        (0 for Gaussians that contribute to no pixel)."""
        total = self.weight_sum + self.unlabelled_weight
        return torch.where(total > 0, self.weight_sum / total.clamp(min=1e-30), torch.zeros_like(total))

    def kept(self, min_labelled_share: float) -> Tensor:
        """[N] bool: observed Gaussians with at least this share of their weight on masks."""
        check_min_labelled_share(min_labelled_share)
        return self.observed & (self.labelled_share >= min_labelled_share)

    def normalized(self) -> Tensor:
        """[N, D] unit-length embeddings (zero rows stay zero), as the cosine store wants them."""
        return torch.nn.functional.normalize(self.embeddings, dim=-1)


def check_min_labelled_share(value: float) -> None:
    """Raise ValueError unless value is a share in [0, 1] (see LiftedEmbeddings.kept)."""
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"min_labelled_share must be in [0, 1] (0 keeps every observed Gaussian); got {value}")


class EmbeddingAccumulator:
    """Running sums of the lift, fed one view at a time (state: the sums, so a class).

    Args:
        n_gaussians: N, the number of Gaussians in the scene.
        dim: D, the embedding dimension.
        device: where the sums live; views are moved there.
    """

    def __init__(self, n_gaussians: int, dim: int, device: torch.device | str = "cpu"):
        if n_gaussians < 0:
            raise ValueError(f"n_gaussians must be >= 0, got {n_gaussians}")
        if dim < 1:
            raise ValueError(f"embedding dim must be >= 1, got {dim}")
        self.n_gaussians = n_gaussians
        self.dim = dim
        self.device = torch.device(device)
        self.weighted_sum = torch.zeros(n_gaussians, dim, dtype=torch.float32, device=self.device)
        self.weight_sum = torch.zeros(n_gaussians, dtype=torch.float32, device=self.device)
        self.n_obs = torch.zeros(n_gaussians, dtype=torch.int32, device=self.device)
        self.unlabelled_weight = torch.zeros(n_gaussians, dtype=torch.float32, device=self.device)
        self.n_views = 0

    def add_view(self, ids: Tensor, weights: Tensor, label_map: Tensor, mask_embeddings: Tensor) -> None:
        """Accumulate one view.

        Args:
            ids: [H, W, K] int64 Gaussian ids per pixel, -1 where fewer than K contribute.
            weights: [H, W, K] float32 blending weights w = alpha * T.
            label_map: [H, W] int, the mask id of each pixel, -1 for no mask.
            mask_embeddings: [M, D] one embedding per mask id 0..M-1.
        """
        ids, weights, label_map, mask_embeddings = self._checked(ids, weights, label_map, mask_embeddings)
        n_masks = mask_embeddings.shape[0]
        self.n_views += 1
        labels = label_map.unsqueeze(-1).expand_as(ids)
        valid = (ids >= 0) & (weights > 0)
        unlabelled = valid & (labels < 0)
        self.unlabelled_weight.index_add_(0, ids[unlabelled], weights[unlabelled].to(torch.float32))
        if n_masks == 0:
            return
        keep = valid & (labels >= 0)
        gauss = ids[keep]
        if gauss.numel() == 0:
            return
        pair_key = gauss * n_masks + labels[keep].to(torch.int64)
        pairs, inverse = torch.unique(pair_key, return_inverse=True)
        pair_weight = torch.zeros(pairs.shape[0], dtype=torch.float32, device=self.device)
        pair_weight.index_add_(0, inverse, weights[keep].to(torch.float32))
        pair_gauss = pairs // n_masks
        pair_mask = pairs % n_masks

        self.weight_sum.index_add_(0, pair_gauss, pair_weight)
        self.n_obs.index_add_(0, pair_gauss, torch.ones_like(pair_gauss, dtype=torch.int32))
        rows = max(1, _PAIR_ELEMENT_BUDGET // self.dim)
        for start in range(0, pairs.shape[0], rows):
            sl = slice(start, start + rows)
            contribution = pair_weight[sl, None] * mask_embeddings[pair_mask[sl]]
            self.weighted_sum.index_add_(0, pair_gauss[sl], contribution)

    def result(self) -> LiftedEmbeddings:
        """The weighted means so far; the accumulator can keep taking views afterwards."""
        observed = self.weight_sum > 0
        embeddings = torch.zeros_like(self.weighted_sum)
        embeddings[observed] = self.weighted_sum[observed] / self.weight_sum[observed, None]
        return LiftedEmbeddings(embeddings, self.weight_sum.clone(), self.n_obs.clone(), self.unlabelled_weight.clone())

    def _checked(self, ids: Tensor, weights: Tensor, label_map: Tensor, mask_embeddings: Tensor):
        if ids.dim() != 3 or weights.shape != ids.shape:
            raise ValueError(
                f"ids and weights must both be [H, W, K] for one view, got {tuple(ids.shape)} and "
                f"{tuple(weights.shape)}; index one camera of contributors(...) output, e.g. ids[c]"
            )
        if label_map.shape != ids.shape[:2]:
            raise ValueError(
                f"label map is {tuple(label_map.shape)} but the view's contributors are "
                f"{tuple(ids.shape[:2])} (H, W); render contributors at the label map's resolution "
                f"or resize the label map with nearest-neighbour sampling"
            )
        if mask_embeddings.dim() != 2 or mask_embeddings.shape[1] != self.dim:
            raise ValueError(
                f"mask embeddings must be [M, {self.dim}], got {tuple(mask_embeddings.shape)}"
            )
        dev = self.device
        ids, weights = ids.to(dev), weights.to(dev)
        label_map = label_map.to(dev)
        mask_embeddings = mask_embeddings.to(device=dev, dtype=torch.float32)
        if label_map.numel():
            top = int(label_map.max())
            if top >= mask_embeddings.shape[0]:
                raise ValueError(
                    f"label map uses mask id {top} but only {mask_embeddings.shape[0]} mask "
                    f"embeddings were given (ids 0..{mask_embeddings.shape[0] - 1}); every mask id "
                    f"in the label map needs an embedding row"
                )
            if int(label_map.min()) < -1:
                raise ValueError(
                    f"label map holds {int(label_map.min())}; ids must be >= 0, or -1 for no mask"
                )
        if ids.numel() and int(ids.max()) >= self.n_gaussians:
            raise ValueError(
                f"contributor id {int(ids.max())} is out of range for {self.n_gaussians} Gaussians; "
                f"were the contributors computed on another scene?"
            )
        return ids, weights, label_map, mask_embeddings


def lift_embeddings(
    views: Iterable[tuple[Tensor, Tensor, Tensor, Tensor]],
    n_gaussians: int,
    dim: int,
    device: torch.device | str = "cpu",
) -> LiftedEmbeddings:
    """Lift 2D mask embeddings onto Gaussians.

    Args:
        views: iterable of (ids [H,W,K], weights [H,W,K], label_map [H,W], mask_embeddings [M,D]),
            one per view; consumed lazily, so views can be produced on the fly.
        n_gaussians: N.
        dim: D.
    Returns:
        LiftedEmbeddings with embeddings [N, D], weight_sum [N], n_obs [N].
    """
    acc = EmbeddingAccumulator(n_gaussians, dim, device)
    for ids, weights, label_map, mask_embeddings in views:
        acc.add_view(ids, weights, label_map, mask_embeddings)
    return acc.result()
