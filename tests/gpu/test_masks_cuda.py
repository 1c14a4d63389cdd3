"""SAM's per-mask work on CUDA tensors gives what it gives on the CPU: the label maps of both
methods ("rank", CUDA's default, and "paint") and the small-region clean-up."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lang_splat_vdb.masks import assemble_masks, label_map_from_masks, remove_small_regions


def speckled_discs(m: int, h: int, w: int, seed: int) -> torch.Tensor:
    """[m, h, w] bool discs, often cut by the image border, with holes and islands."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    out = []
    for _ in range(m):
        cy, cx, r = rng.integers(0, h), rng.integers(0, w), rng.integers(4, max(h, w) // 2)
        mask = (yy - cy) ** 2 + (xx - cx) ** 2 < r**2
        mask ^= rng.random(mask.shape) < 0.01
        out.append(mask)
    return torch.from_numpy(np.stack(out))


@pytest.mark.parametrize("method", ["auto", "rank", "paint"])
def test_label_maps_on_cuda_equal_the_cpu_ones(method):
    segs = speckled_discs(40, 90, 130, seed=1)
    scores = torch.rand(40, generator=torch.Generator().manual_seed(1))
    want = label_map_from_masks(segs, scores, method="paint")
    got = label_map_from_masks(segs.cuda(), scores.cuda(), method=method)
    assert got.is_cuda and torch.equal(got.cpu(), want)


def test_small_region_clean_up_on_cuda_equals_the_cpu_one():
    segs = speckled_discs(30, 90, 130, seed=2)
    iou = torch.rand(30, generator=torch.Generator().manual_seed(2))
    members = torch.ones(30, 2, dtype=torch.bool)
    members[::3, 1] = False
    want = remove_small_regions(segs.clone(), iou, members.clone(), 50, 0.7)
    got = remove_small_regions(segs.cuda(), iou.cuda(), members.cuda(), 50, 0.7)
    for g, w in zip(got, want):
        assert torch.equal(g.cpu(), w)
    masks_cpu = assemble_masks(want[0], iou[want[2]], want[1], ("a", "b"))
    masks_cuda = assemble_masks(got[0], iou.cuda()[got[2]], got[1], ("a", "b"))
    assert torch.equal(masks_cuda.label_maps.cpu(), masks_cpu.label_maps)
