"""The mapping side end to end: contributors -> (2D semantics) -> lift, view by view.

The 2D semantics of a view (its label map and one embedding per mask) come from a callable,
so the same loop serves SAM + CLIP, the weight-free fallback segmenter, and ground-truth
instance masks (the synthetic scenes' oracle, which checks contributors and lifting alone).
"""

from __future__ import annotations

import time

from typing import Callable, Optional

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from gsplat_patch import contributors
from lang_splat_vdb.cameras import Cameras
from lang_splat_vdb.gaussians import Gaussians
from lang_splat_vdb.lift import EmbeddingAccumulator, LiftedEmbeddings

ViewSemantics = Callable[[int], tuple[Tensor, Tensor]]
"""view index -> (label_map [H, W] int, -1 for none; mask_embeddings [M, D])."""


def map_embeddings(
    gaussians: Gaussians,
    cameras: Cameras,
    semantics: ViewSemantics,
    dim: int,
    K: int = 8,
    device: Optional[torch.device | str] = None,
    progress: bool = True,
    seconds: Optional[dict] = None,
) -> LiftedEmbeddings:
    """Lift every view's mask embeddings onto the Gaussians.

    Args:
        gaussians: the scene (training or capture frame, the cameras' frame).
        cameras: the views; label maps must have their size (height, width).
        semantics: per view index, its label map and mask embeddings.
        dim: D, the embedding dimension.
        K: contributors kept per pixel. Pixels whose weight is spread over more than K
            Gaussians drop the smallest weights (they change the mean little).
        device: where contributors and sums run (default: the Gaussians' device).
        seconds: if given, wall seconds are added to its "contributors" and "lift" keys (the
            device is synchronised around each, which costs a little on CUDA).
    Returns:
        LiftedEmbeddings: embeddings [N, D], weight_sum [N], n_obs [N].
    """
    device = torch.device(device) if device is not None else gaussians.means.device
    g = gaussians.to(device)
    acc = EmbeddingAccumulator(g.n, dim, device)
    sync = seconds is not None and device.type == "cuda"  # async kernels: time them, not their launch

    def now() -> float:
        if sync:
            torch.cuda.synchronize(device)
        return time.perf_counter()

    t_contrib = t_lift = 0.0
    for c in tqdm(range(cameras.n), desc="lift", unit="view", disable=not progress):
        t0 = now()
        contrib = contributors(
            g.means,
            g.quats,
            g.scales,
            g.opacities,
            cameras.viewmats[c : c + 1].to(device),
            cameras.Ks[c : c + 1].to(device),
            cameras.width,
            cameras.height,
            K=K,
        )
        t1 = now()
        label_map, mask_embeddings = semantics(c)
        acc.add_view(contrib.ids[0], contrib.weights[0], label_map, mask_embeddings)
        t_contrib, t_lift = t_contrib + t1 - t0, t_lift + now() - t1
    if seconds is not None:
        seconds["contributors"] = seconds.get("contributors", 0.0) + t_contrib
        seconds["lift"] = seconds.get("lift", 0.0) + t_lift
    return acc.result()


def store_lifted(store, lifted: LiftedEmbeddings, keep: Tensor, xyz: np.ndarray, rgb: np.ndarray, level: int) -> np.ndarray:
    """Populate `store` (replacing what it held) with the Gaussians `keep` selects, each under
    its own index: point id = Gaussian id, so query hits index the model's Gaussians directly.
    The others (no mask saw them, or see LiftedEmbeddings.kept) have no embedding to store.

    Args:
        keep: [N] bool; xyz: [N, 3] centres in the store's frame; rgb: [N, 3] colours 0..1,
            for all N Gaussians.
    Returns:
        [M] int64: the ids stored, ascending.
    """
    ids = torch.nonzero(keep).flatten().cpu().numpy()
    store.populate(
        lifted.normalized()[keep].cpu().numpy(),  # rows in id order
        xyz=np.asarray(xyz, np.float32)[ids],
        rgb=np.asarray(rgb)[ids],
        weight_sum=lifted.weight_sum[keep].cpu().numpy(),
        n_obs=lifted.n_obs[keep].cpu().numpy(),
        level=int(level),
        ids=ids,
        overwrite=True,
    )
    return ids
