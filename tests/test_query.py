"""Query: text -> embeddings -> store search, checked against brute force over the vectors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from lang_splat_vdb.query import (
    CANONICAL_NEGATIVES,
    LookupTextEncoder,
    QueryPart,
    TextEmbedder,
    check_limit,
    check_threshold,
    default_threshold,
    parse_query,
    relevancy,
    search_text,
)
from lang_splat_vdb.store import Provenance, StoreConfig, open_store

DIM = 32
PHRASES = ["chair", "table", "mug", "kettle", "the table", *CANONICAL_NEGATIVES]


def unit(a):
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def world_vectors():
    """3000 'Gaussians', each a noisy mix of concept vectors (chairs, tables, mugs, chairs
    touching tables, background), and the concept vectors."""
    rng = np.random.default_rng(0)
    common = unit(rng.standard_normal(DIM))
    concept = {p: unit(0.5 * common + unit(rng.standard_normal(DIM))) for p in PHRASES if p != "the table"}
    concept["the table"] = concept["table"]
    parts = [
        concept["chair"] + 0.35 * rng.standard_normal((600, DIM)) / np.sqrt(DIM),
        concept["table"] + 0.35 * rng.standard_normal((600, DIM)) / np.sqrt(DIM),
        concept["mug"] + 0.35 * rng.standard_normal((400, DIM)) / np.sqrt(DIM),
        0.5 * concept["chair"] + 0.5 * concept["table"] + 0.2 * rng.standard_normal((400, DIM)) / np.sqrt(DIM),
        common + 1.0 * rng.standard_normal((1000, DIM)) / np.sqrt(DIM),
    ]
    return unit(np.concatenate(parts)).astype(np.float32), concept


def world_store(path, X, **config):
    n = len(X)
    rng = np.random.default_rng(1)
    cfg = StoreConfig(path=path, progress=False, batch_size=1024, **config)
    store = open_store(cfg, Provenance(checkpoint_sha256="t", encoder_name="lookup", encoder_dim=DIM))
    store.populate(X, xyz=rng.normal(size=(n, 3)), rgb=rng.random((n, 3)), weight_sum=np.ones(n),
                   n_obs=np.ones(n, np.int32))
    return store


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The world's Gaussians in a store with an exact index (results comparable with brute
    force over the float32 vectors), and a lookup text encoder over its concept vectors."""
    X, concept = world_vectors()
    store = world_store(tmp_path_factory.mktemp("q") / "store", X, index="exact", datatype="float32")
    enc = LookupTextEncoder(list(concept), np.stack(list(concept.values())), model_name="test-lookup")
    yield store, TextEmbedder(enc), X, concept
    store.close()


@pytest.fixture(scope="module", params=["calibrated", "bound"])
def ivf_world(request, tmp_path_factory):
    """The same world in the embedded store's IVF index: with its calibrated margin (a
    statistical bound: ~2% of a narrow query's matches can be missed), or with margin 1,
    for which the bound is Cauchy-Schwarz's and the IVF misses nothing."""
    X, concept = world_vectors()
    margin = None if request.param == "calibrated" else 1.0
    store = world_store(tmp_path_factory.mktemp("qi") / "store", X, index="ivf", ivf_margin=margin)
    enc = LookupTextEncoder(list(concept), np.stack(list(concept.values())), model_name="test-lookup")
    yield request.param, store, TextEmbedder(enc), X, concept
    store.close()


def store_cosines(store, n, queries):
    """Brute force with the store's own arithmetic: every Gaussian's cosine to each query."""
    return store.score(np.arange(n), np.atleast_2d(queries))


def brute_cosine(X, q, threshold, limit=None):
    s = X @ unit(q)
    ids = np.flatnonzero(s >= threshold)
    ids = ids[np.argsort(-s[ids], kind="stable")]
    return (ids[:limit] if limit else ids), s


# ----------------------------------------------------------------------------- parsing


def test_parse_query_splits_positives_and_exclusions():
    assert parse_query("bear") == [QueryPart("bear")]
    assert parse_query("  mug ;  kettle ") == [QueryPart("mug"), QueryPart("kettle")]
    assert parse_query("chair but not the table") == [QueryPart("chair", ("the table",))]
    assert parse_query("chair BUT NOT the table, the sofa or a lamp") == [
        QueryPart("chair", ("the table", "the sofa", "a lamp"))
    ]
    assert parse_query("mug; kettle but not   the   stove; mug") == [
        QueryPart("mug"), QueryPart("kettle", ("the stove",))
    ]
    # "but" inside a word or without "not" is part of the phrase
    assert parse_query("butter knife") == [QueryPart("butter knife")]
    # control and format characters are spaces: no escape sequence reaches a terminal
    assert parse_query("cat\x1b[2J;\u200bmug\ufeff") == [QueryPart("cat [2J"), QueryPart("mug")]


@pytest.mark.parametrize("text", ["", "   ", ";", " ; ;", "x" * 10_000, "but not the table", 5, None,
                                  "\u0000", "\u200b\u200b ; \ufeff"])
def test_parse_query_refuses_bad_text_with_a_message(text):
    with pytest.raises(ValueError) as err:
        parse_query(text)
    assert len(str(err.value)) > 20


def test_thresholds_and_limits_are_checked():
    assert check_threshold(None, "cosine") is None
    assert check_threshold(-1, "cosine") == -1.0
    for bad, mode in [(1.5, "cosine"), (-1.01, "cosine"), (-0.1, "relevancy"), (float("nan"), "cosine"), ("0.3", "cosine")]:
        with pytest.raises(ValueError, match="threshold"):
            check_threshold(bad, mode)
    assert check_limit(5, 10) == 5
    for bad in [0, -3, 10**9, 2.5, True]:
        with pytest.raises(ValueError, match="limit"):
            check_limit(bad, 1000)


def test_default_thresholds_per_encoder():
    assert default_threshold("ViT-B-16") == 0.26  # the paper's
    assert default_threshold("ViT-B-16", "relevancy") == 0.5
    with pytest.warns(UserWarning, match="no calibrated cosine threshold"):
        assert default_threshold("some-new-model") == 0.26


# ----------------------------------------------------------------------------- relevancy formula


def test_relevancy_is_lerfs_min_over_negatives_of_a_pairwise_softmax():
    rng = np.random.default_rng(1)
    cq, cn = rng.uniform(-1, 1, 50), rng.uniform(-1, 1, (50, 4))
    want = np.array([min(np.exp(10 * a) / (np.exp(10 * a) + np.exp(10 * b)) for b in row) for a, row in zip(cq, cn)])
    np.testing.assert_allclose(relevancy(cq, cn), want, rtol=1e-12)
    assert relevancy([0.3], [[0.3, 0.1]])[0] == pytest.approx(0.5)  # as close to a negative as to the query
    assert relevancy([0.9], [[-0.9]], temperature=1000)[0] == pytest.approx(1.0)  # no overflow


# ----------------------------------------------------------------------------- search against brute force


def test_cosine_search_is_exactly_the_threshold_and_limit(world):
    store, emb, X, concept = world
    r = search_text(store, emb, "mug", threshold=0.8)
    want, s = brute_cosine(X, concept["mug"], 0.8)
    (m,) = r.matches
    assert m.label == "mug" and m.mode == "cosine"
    assert set(m.ids.tolist()) == set(want.tolist()) and len(m) >= 300
    np.testing.assert_allclose(m.scores, s[m.ids], atol=1e-5)
    assert np.all(np.diff(m.scores) <= 1e-7)  # best first
    top = search_text(store, emb, "mug", threshold=-1, limit=25).matches[0]
    np.testing.assert_array_equal(np.sort(top.ids), np.sort(brute_cosine(X, concept["mug"], -1, 25)[0]))


def test_several_positives_in_one_call(world):
    store, emb, X, concept = world
    r = search_text(store, emb, "mug; kettle; chair", threshold=0.75)
    assert [m.label for m in r.matches] == ["mug", "kettle", "chair"]
    for m in r.matches:
        assert set(m.ids.tolist()) == set(brute_cosine(X, concept[m.label], 0.75)[0].tolist())
    assert len(r.matches[1]) == 0  # no kettle in this world


def test_but_not_drops_gaussians_more_like_the_excluded_phrase(world):
    store, emb, X, concept = world
    t = 0.6
    plain = search_text(store, emb, "chair", threshold=t).matches[0]
    r = search_text(store, emb, "chair but not the table", threshold=t).matches[0]
    assert r.excluded == ("the table",)
    s_chair, s_table = X @ concept["chair"], X @ concept["table"]
    want = np.flatnonzero((s_chair >= t) & (s_chair > s_table))
    assert set(r.ids.tolist()) == set(want.tolist())
    # The chair-table mixtures (rows 1600..1999) matched "chair" and are what goes.
    dropped = set(plain.ids.tolist()) - set(r.ids.tolist())
    assert len(dropped) > 50 and all(1600 <= i < 2000 for i in dropped)
    # Also exact when the match set is limited: the exclusion searches down to its lowest score.
    lim = search_text(store, emb, "chair but not the table", threshold=-1, limit=700).matches[0]
    top = np.argsort(-s_chair, kind="stable")[:700]
    assert set(lim.ids.tolist()) == set(top[s_chair[top] > s_table[top]].tolist())


@pytest.mark.parametrize("r", [0.5, 0.7, 0.95])
def test_relevancy_search_equals_brute_force_relevancy(world, r):
    store, emb, X, concept = world
    res = search_text(store, emb, "mug", mode="relevancy", threshold=r).matches[0]
    negs = np.stack([concept[n] for n in CANONICAL_NEGATIVES])
    rel = relevancy(X @ concept["mug"], X @ negs.T)
    want = np.flatnonzero(rel >= r)
    assert res.mode == "relevancy"
    # Exact up to float32 scores at the border.
    border = np.abs(rel - r) < 1e-4
    assert set(res.ids.tolist()) ^ set(want.tolist()) <= set(np.flatnonzero(border).tolist())
    np.testing.assert_allclose(res.scores, rel[res.ids], atol=1e-4)
    assert len(res) > 100 and np.all(np.diff(res.scores) <= 1e-7)


def test_relevancy_with_an_exclusion_counts_it_as_a_negative(world):
    store, emb, X, concept = world
    res = search_text(store, emb, "chair but not the table", mode="relevancy", threshold=0.5, limit=50).matches[0]
    negs = np.stack([concept[n] for n in (*CANONICAL_NEGATIVES, "table")])
    rel = relevancy(X @ concept["chair"], X @ negs.T)
    np.testing.assert_allclose(res.scores, rel[res.ids], atol=1e-4)
    assert len(res) == 50 and res.scores.min() >= np.sort(rel)[-50] - 1e-4
    assert np.all((X[res.ids] @ concept["chair"]) > (X[res.ids] @ concept["table"]))


@pytest.mark.parametrize("r", [0.5, 0.6, 0.8])
@pytest.mark.parametrize("text", ["mug", "chair but not the table"])
def test_relevancy_on_the_ivf_store_equals_brute_force_over_every_gaussian(ivf_world, r, text):
    kind, store, emb, X, concept = ivf_world
    res = search_text(store, emb, text, mode="relevancy", threshold=r).matches[0]
    q = concept[res.label]
    negs = np.stack([concept[n] for n in (*CANONICAL_NEGATIVES, *res.excluded)])
    S = store_cosines(store, len(X), np.concatenate([q[None], negs]))
    rel = relevancy(S[:, 0], S[:, 1:])
    want = np.flatnonzero(rel >= r)
    assert len(want) > 50
    np.testing.assert_allclose(res.scores, rel[res.ids], atol=1e-5)
    assert np.all(res.scores >= r) and np.all(np.diff(res.scores) <= 1e-7)
    found = set(res.ids.tolist())
    border = set(np.flatnonzero(np.abs(rel - r) < 1e-4).tolist())
    if kind == "bound":  # an IVF that misses nothing: every match, nothing else
        assert found ^ set(want.tolist()) <= border
    else:  # nothing outside the matches; at most the IVF's few statistical misses
        assert found - set(want.tolist()) <= border
        assert len(found & set(want.tolist())) >= 0.97 * len(want)
    # The same relevancy that the float32 vectors give, up to the IVF's bfloat16 residuals.
    rel_f32 = relevancy(X @ q, X @ negs.T)
    np.testing.assert_allclose(res.scores, rel_f32[res.ids], atol=0.02)


@pytest.mark.parametrize("products", ["scan kernel", "torch widening", "bfloat16 instructions"])
def test_wide_searches_scan_every_row_and_miss_nothing(ivf_world, monkeypatch, products):
    """A threshold search whose IVF candidates are most of the store reads every row in
    order instead: with the calibrated (statistical) margin too, it finds every Gaussian
    above the threshold. Scanning and gathering agree wherever both are exact, and several
    queries scanned together get the answers each gets alone. On CPUs with bfloat16
    instructions and without (where the scan kernel, or else torch for several queries,
    takes float32 products of the widened rows, whose scores are the exact cosines to
    float32 rounding)."""
    from lang_splat_vdb import scan_kernel
    from lang_splat_vdb import store as store_module
    from lang_splat_vdb.store import IvfIndex

    bf16_instructions = products == "bfloat16 instructions"
    monkeypatch.setattr(store_module, "bf16_instructions", lambda: ("avx512_bf16",) if bf16_instructions else ())
    if products == "scan kernel" and not scan_kernel.available():
        pytest.skip("the scan kernel does not build here (no C compiler?)")
    if products == "torch widening":
        monkeypatch.setattr(scan_kernel, "_loaded", [(None, 0)])

    kind, store, emb, X, concept = ivf_world
    Q = np.stack([concept["mug"], concept["chair"], concept["table"]])
    S = store_cosines(store, len(X), Q)
    wide = [float(np.quantile(S[:, j], 0.4)) for j in range(len(Q))]  # 60% of the Gaussians match
    for j, t in enumerate(wide):
        (hits,) = store.search(Q[j], threshold=t)
        want = np.flatnonzero(S[:, j] >= t)
        border = set(np.flatnonzero(np.abs(S[:, j] - t) < 1e-5).tolist())
        assert set(hits.ids.tolist()) ^ set(want.tolist()) <= border
        # bfloat16 products keep their output rounding (2^-9 of q . residual) away from the threshold
        np.testing.assert_allclose(hits.scores, S[hits.ids, j], atol=2e-3)
        assert np.all(np.diff(hits.scores) <= 0)
    together = store.search(Q, threshold=wide)
    for j, t in enumerate(wide):
        alone = store.search(Q[j], threshold=t)[0]
        # the same Gaussians (the order of near-ties may differ: one product vs three)
        np.testing.assert_array_equal(np.sort(together[j].ids), np.sort(alone.ids))
        if not bf16_instructions:  # several queries: float32 products of the widened rows
            np.testing.assert_allclose(together[j].scores, S[together[j].ids, j], atol=1e-5)
        if products == "scan kernel":  # one query too, and the kernel sums each pair alike
            np.testing.assert_array_equal(together[j].scores, alone.scores)
    # Forced to scan (and forced never to): narrow queries too, with filters.
    from lang_splat_vdb.store import StoreFilter

    narrow = [float(np.quantile(S[:, j], 0.97)) for j in range(len(Q))]
    monkeypatch.setattr(IvfIndex, "full_scan_fraction", 0.0)
    scanned = store.search(Q, threshold=narrow, filter=StoreFilter(min_n_obs=1))
    for j, t in enumerate(narrow):
        assert set(scanned[j].ids.tolist()) ^ set(np.flatnonzero(S[:, j] >= t).tolist()) <= \
            set(np.flatnonzero(np.abs(S[:, j] - t) < 1e-5).tolist())
    assert all(len(h) == 0 for h in store.search(Q, threshold=narrow, filter=StoreFilter(min_n_obs=2)))
    monkeypatch.setattr(IvfIndex, "full_scan_fraction", np.inf)
    gathered = store.search(Q, threshold=narrow)
    for j in range(len(Q)):
        assert set(gathered[j].ids.tolist()) <= set(scanned[j].ids.tolist())
        if kind == "bound":
            np.testing.assert_array_equal(np.sort(gathered[j].ids), np.sort(scanned[j].ids))


def test_gathered_rows_score_the_same_in_any_block_size_and_in_a_shared_call(ivf_world, monkeypatch):
    """The IVF gathers a query's candidate rows a block at a time, and a call with several
    queries scores them one after another in the same recycled blocks: neither changes an answer. Blocks of
    7 rows and one block for everything give the same Gaussians with the same scores, and
    three queries searched together get what each gets alone. (Torch's way: the scan kernel
    reads the rows in place and has no blocks.)"""
    from lang_splat_vdb import scan_kernel
    from lang_splat_vdb.store import IvfIndex

    monkeypatch.setattr(scan_kernel, "_loaded", [(None, 0)])
    kind, store, emb, X, concept = ivf_world
    Q = np.stack([concept["mug"], concept["chair"], concept["table"]])
    S = store_cosines(store, len(X), Q)
    narrow = [float(np.quantile(S[:, j], 0.9)) for j in range(len(Q))]  # ~300 matches each
    monkeypatch.setattr(IvfIndex, "full_scan_fraction", np.inf)  # always gather
    answers = {}
    for rows in (7, len(X)):
        monkeypatch.setattr(IvfIndex, "gather_rows", rows)
        answers[rows] = ([store.search(Q[j], threshold=t)[0] for j, t in enumerate(narrow)],
                         store.search(Q, threshold=narrow))
    for j, t in enumerate(narrow):
        small, whole = answers[7][0][j], answers[len(X)][0][j]
        assert len(small) > 200
        np.testing.assert_array_equal(small.ids, whole.ids)
        np.testing.assert_array_equal(small.scores, whole.scores)
        for together in (answers[7][1][j], answers[len(X)][1][j]):
            np.testing.assert_array_equal(np.sort(together.ids), np.sort(small.ids))
        if kind == "bound":  # and they are the matches
            border = set(np.flatnonzero(np.abs(S[:, j] - t) < 1e-5).tolist())
            assert set(small.ids.tolist()) ^ set(np.flatnonzero(S[:, j] >= t).tolist()) <= border


def test_relevancy_refuses_no_negatives(world):
    store, emb, X, concept = world
    with pytest.raises(ValueError, match="negative"):
        search_text(store, emb, "mug", mode="relevancy", negatives=())


# ----------------------------------------------------------------------------- text embeddings


class CountingEncoder:
    model_name = "counting"
    embed_dim = 8

    def __init__(self, tokenizer=None):
        self.calls = []
        self.tokenizer = tokenizer

    def encode_text(self, texts):
        self.calls.append(list(texts))
        return np.stack([np.random.default_rng(abs(hash(t)) % 2**32).standard_normal(8) for t in texts])


def test_text_embeddings_are_batched_cached_and_unit():
    enc = CountingEncoder()
    emb = TextEmbedder(enc, batch_size=4)
    texts = [f"thing {i}" for i in range(10)]
    out = emb(texts + ["thing 3"])
    assert out.shape == (11, 8)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-6)
    np.testing.assert_array_equal(out[3], out[10])
    assert [len(c) for c in enc.calls] == [4, 4, 2]  # each distinct text once, in batches
    emb(["thing 0", "thing 9"])
    assert len(enc.calls) == 3  # from the cache


def test_text_longer_than_the_clip_context_warns():
    import open_clip

    tok = open_clip.get_tokenizer("ViT-B-16")  # CLIP's 77-token context
    emb = TextEmbedder(CountingEncoder(tok))
    assert emb.context_length == 77
    long = " ".join(["red"] * 100)
    with pytest.warns(UserWarning, match="77"):
        emb([long])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        emb(["a short one"])
    assert emb.token_count("a short one") == 5
    assert emb.length_warnings([long, "ok"])[0].startswith("'red red")


def test_lookup_encoder_knows_its_vocabulary_only(tmp_path):
    enc = LookupTextEncoder(["cat", "moon"], np.eye(2, 4) * 3, model_name="oracle-concepts")
    np.testing.assert_allclose(enc.encode_text(["the Cat", "moon"]), np.eye(2, 4))
    enc.save(tmp_path / "t.npz")
    again = LookupTextEncoder.load(tmp_path / "t.npz")
    assert again.model_name == "oracle-concepts" and again.phrases == ["cat", "moon"]
    with pytest.raises(ValueError, match="vocabulary"):
        again.encode_text(["dog"])
