"""The lift against a brute-force loop, and the properties a user relies on."""

import pytest
import torch

from lang_splat_vdb.lift import EmbeddingAccumulator, lift_embeddings


def random_view(gen, n_gaussians, n_masks, dim, h=7, w=5, k=3):
    ids = torch.randint(-1, n_gaussians, (h, w, k), generator=gen)
    weights = torch.rand(h, w, k, generator=gen) * (ids >= 0)
    labels = torch.randint(-1, n_masks, (h, w), generator=gen)
    emb = torch.nn.functional.normalize(torch.randn(n_masks, dim, generator=gen), dim=-1)
    return ids, weights, labels, emb


def brute_force(views, n, dim):
    sums = torch.zeros(n, dim, dtype=torch.float64)
    wsum = torch.zeros(n, dtype=torch.float64)
    seen = [set() for _ in range(n)]
    for v, (ids, weights, labels, emb) in enumerate(views):
        h, w, k = ids.shape
        for y in range(h):
            for x in range(w):
                m = int(labels[y, x])
                if m < 0:
                    continue
                for j in range(k):
                    g = int(ids[y, x, j])
                    wt = float(weights[y, x, j])
                    if g < 0 or wt <= 0:
                        continue
                    sums[g] += wt * emb[m].double()
                    wsum[g] += wt
                    seen[g].add((v, m))
    mean = torch.where(wsum[:, None] > 0, sums / wsum.clamp_min(1e-300)[:, None], 0.0)
    return mean, wsum, torch.tensor([len(s) for s in seen], dtype=torch.int32)


def test_equals_brute_force_loop():
    gen = torch.Generator().manual_seed(0)
    n, dim = 40, 6
    views = [random_view(gen, n, n_masks=4, dim=dim) for _ in range(5)]
    lifted = lift_embeddings(views, n, dim)
    mean, wsum, n_obs = brute_force(views, n, dim)
    torch.testing.assert_close(lifted.embeddings.double(), mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(lifted.weight_sum.double(), wsum, rtol=1e-5, atol=1e-6)
    assert torch.equal(lifted.n_obs, n_obs)
    assert torch.equal(lifted.observed, wsum > 0)


def test_gaussian_seen_inside_one_mask_gets_that_embedding():
    # Gaussian 0 sits only inside mask 1 (three pixels, several views, varying weights);
    # Gaussian 1 straddles masks 0 and 1.
    emb = torch.nn.functional.normalize(torch.randn(2, 8, generator=torch.Generator().manual_seed(1)), dim=-1)
    labels = torch.tensor([[0, 1, 1, 1]])
    ids = torch.tensor([[[1, -1], [0, 1], [0, -1], [0, -1]]])
    weights = torch.tensor([[[0.5, 0.0], [0.2, 0.3], [0.7, 0.0], [0.01, 0.0]]])
    views = [(ids, weights, labels, emb), (ids, weights * 0.5, labels, emb)]
    lifted = lift_embeddings(views, n_gaussians=3, dim=8)
    torch.testing.assert_close(lifted.embeddings[0], emb[1])
    assert lifted.n_obs.tolist() == [2, 4, 0]  # (view, mask) pairs: 2 views x 1 mask; 2 x 2
    expected_1 = (0.5 * emb[0] + 0.3 * emb[1]) / 0.8
    torch.testing.assert_close(lifted.embeddings[1], expected_1)
    # Gaussian 2 was never seen: marked, with no made-up embedding.
    assert not lifted.observed[2] and lifted.weight_sum[2] == 0
    assert torch.count_nonzero(lifted.embeddings[2]) == 0


def test_view_order_does_not_matter():
    gen = torch.Generator().manual_seed(2)
    views = [random_view(gen, 30, 5, 4, h=9, w=9) for _ in range(6)]
    a = lift_embeddings(views, 30, 4)
    b = lift_embeddings(list(reversed(views)), 30, 4)
    torch.testing.assert_close(a.embeddings, b.embeddings, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a.weight_sum, b.weight_sum, rtol=1e-5, atol=1e-6)
    assert torch.equal(a.n_obs, b.n_obs)


def test_chunked_pairs_equal_one_pass(monkeypatch):
    import lang_splat_vdb.lift as lift

    gen = torch.Generator().manual_seed(3)
    views = [random_view(gen, 50, 6, 16, h=12, w=10, k=4) for _ in range(3)]
    whole = lift_embeddings(views, 50, 16)
    monkeypatch.setattr(lift, "_PAIR_ELEMENT_BUDGET", 16 * 3)  # three pairs per chunk
    chunked = lift_embeddings(views, 50, 16)
    torch.testing.assert_close(whole.embeddings, chunked.embeddings)


def test_view_without_masks_changes_nothing():
    acc = EmbeddingAccumulator(4, 3)
    ids = torch.zeros(2, 2, 1, dtype=torch.int64)
    acc.add_view(ids, torch.ones(2, 2, 1), torch.full((2, 2), -1), torch.zeros(0, 3))
    acc.add_view(ids, torch.ones(2, 2, 1), torch.full((2, 2), -1), torch.ones(1, 3))
    assert acc.n_views == 2 and not acc.result().observed.any()


def test_bad_input_is_explained():
    acc = EmbeddingAccumulator(10, 4)
    ids = torch.zeros(3, 3, 2, dtype=torch.int64)
    w = torch.ones(3, 3, 2)
    with pytest.raises(ValueError, match=r"label map is \(4, 3\).*\(3, 3\)"):
        acc.add_view(ids, w, torch.zeros(4, 3, dtype=torch.int64), torch.ones(1, 4))
    with pytest.raises(ValueError, match="mask id 2 but only 2 mask embeddings"):
        acc.add_view(ids, w, torch.full((3, 3), 2), torch.ones(2, 4))
    with pytest.raises(ValueError, match=r"mask embeddings must be \[M, 4\]"):
        acc.add_view(ids, w, torch.zeros(3, 3, dtype=torch.int64), torch.ones(2, 5))
    with pytest.raises(ValueError, match="out of range for 10 Gaussians"):
        acc.add_view(ids + 10, w, torch.zeros(3, 3, dtype=torch.int64), torch.ones(1, 4))
    with pytest.raises(ValueError, match=r"\[H, W, K\]"):
        acc.add_view(ids[None], w[None], torch.zeros(3, 3, dtype=torch.int64), torch.ones(1, 4))


def test_weight_on_unlabelled_pixels_is_kept_apart_and_filters_slivers():
    # Gaussian 0 is an object's: all its weight on mask 0. Gaussian 1 is the floor behind the
    # object's outline: a sliver on the mask's edge pixel, the rest on pixels no mask covers.
    emb = torch.nn.functional.normalize(torch.randn(1, 4, generator=torch.Generator().manual_seed(3)), dim=-1)
    labels = torch.tensor([[0, 0, -1, -1, -1]])
    ids = torch.tensor([[[0, -1], [0, 1], [1, -1], [1, -1], [1, -1]]])
    weights = torch.tensor([[[0.9, 0.0], [0.8, 0.05], [0.6, 0.0], [0.6, 0.0], [0.6, 0.0]]])
    lifted = lift_embeddings([(ids, weights, labels, emb)], n_gaussians=3, dim=4)
    torch.testing.assert_close(lifted.unlabelled_weight, torch.tensor([0.0, 1.8, 0.0]))
    # The sliver alone gives the floor Gaussian the object's embedding...
    assert lifted.observed.tolist() == [True, True, False]
    torch.testing.assert_close(lifted.embeddings[1], emb[0])
    # ...which the labelled share shows (0.05 of 1.85) and kept() drops.
    torch.testing.assert_close(lifted.labelled_share, torch.tensor([1.0, 0.05 / 1.85, 0.0]))
    assert lifted.kept(0.5).tolist() == [True, False, False]
    assert lifted.kept(0.0).tolist() == [True, True, False]
    with pytest.raises(ValueError, match="min_labelled_share"):
        lifted.kept(1.5)
