"""The vector store, against exact numpy search, for both backends.

The embedded store (Qdrant Edge + IVF) and the remote one (qdrant-client, here in its local
mode: no Qdrant server can run on these machines) pass the same behavioural tests, the
embedded one both with one Qdrant shard and with two fed by two processes; the edge store
also survives a real kill of the process populating it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from lang_splat_vdb.store import (
    Hits,
    Provenance,
    StoreConfig,
    StoreError,
    StoreFilter,
    VectorStore,
    open_store,
)

DIM = 64
N = 3000
PROV = Provenance(checkpoint_sha256="c0ffee", encoder_name="test-encoder", encoder_dim=DIM)


def lifted_like(n: int, dim: int = DIM, seed: int = 0):
    """Embeddings shaped like lifted ones: mixes of 1-3 of 60 "mask" vectors plus noise,
    Gaussians in patches of ~10 sharing a mix; payload arrays; and 4 queries, each near one
    mask (so that it has a few percent of clear matches)."""
    rng = np.random.default_rng(seed)
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)  # noqa: E731
    common = unit(rng.standard_normal(dim))
    masks = unit(0.7 * common + 0.7 * unit(rng.standard_normal((60, dim))))
    n_patch = n // 10
    idx = rng.integers(0, 60, (n_patch, 3))
    w = rng.dirichlet(np.ones(3), n_patch) * (rng.random((n_patch, 3)) < [1, 0.6, 0.3])
    w[w.sum(1) == 0, 0] = 1
    patch = rng.integers(0, n_patch, n)
    X = np.einsum("nk,nkd->nd", w[patch], masks[idx[patch]]) + 0.05 * rng.standard_normal((n, dim))
    X = unit(X).astype(np.float32)
    Q = unit(masks[[3, 17, 29, 41]] + 0.8 * unit(rng.standard_normal((4, dim)))).astype(np.float32)
    payload = dict(xyz=rng.uniform(-1, 1, (n, 3)).astype(np.float32), rgb=rng.random((n, 3)).astype(np.float32),
                   weight_sum=rng.gamma(2, 1, n).astype(np.float32), n_obs=rng.integers(1, 50, n).astype(np.int32),
                   level=rng.integers(0, 3, n).astype(np.int32))
    return X, Q, payload


@pytest.fixture(scope="module")
def data():
    return lifted_like(N)


def exact(X, q, threshold=None, limit=None, mask=None):
    s = X @ (q / np.linalg.norm(q))
    ids = np.arange(len(X))
    if mask is not None:
        ids = ids[mask]
    if threshold is not None:
        ids = ids[s[ids] >= threshold]
    ids = ids[np.argsort(-s[ids], kind="stable")]
    return ids[:limit] if limit is not None else ids, s


EDGE_KINDS = {"edge": {}, "edge-2": {"upsert_processes": 2}, "edge-2-exact": {"upsert_processes": 2, "index": "exact"}}


def make_config(kind: str, tmp: Path, **kw) -> StoreConfig:
    if kind in EDGE_KINDS:  # edge-2: two shards, fed by two processes; -exact: Qdrant's exact scan answers
        return StoreConfig(path=tmp / "store", progress=False, batch_size=512, **(EDGE_KINDS[kind] | kw))
    if kind == "remote-memory":
        return StoreConfig(backend="remote", url=":memory:", progress=False, batch_size=1024, **kw)
    return StoreConfig(backend="remote", path=tmp / "qdrant-local", progress=False, batch_size=512, **kw)


@pytest.fixture(scope="module", params=["edge", "edge-2", "edge-2-exact", "remote-memory"])
def populated(request, data, tmp_path_factory):
    X, Q, payload = data
    tmp = tmp_path_factory.mktemp(request.param)
    store = open_store(make_config(request.param, tmp), PROV)
    store.populate(X, **payload)
    yield request.param, store, tmp
    store.close()


def thresholds_for(X, Q, frac=0.03):
    return [float(np.quantile(X @ q, 1 - frac)) for q in Q]


# ----------------------------------------------------------------------------- shared behaviour


def test_store_implements_protocol(populated):
    _, store, _ = populated
    assert isinstance(store, VectorStore)
    assert store.count() == N


def test_threshold_query_matches_exact_search(populated, data):
    X, Q, _ = data
    _, store, _ = populated
    for q, t in zip(Q, thresholds_for(X, Q)):
        (hits,) = store.search(q, threshold=t)
        want, s = exact(X, q, threshold=t)
        assert len(want) > 30
        assert np.isin(want, hits.ids).mean() >= 0.98  # recall
        assert np.all(hits.scores >= t)
        assert np.all(np.diff(hits.scores) <= 0)  # best first
        # cosine as numpy computes it, up to the IVF's bfloat16 residual rounding (2^-9 of |q.r|)
        np.testing.assert_allclose(hits.scores, s[hits.ids], atol=2e-3)


def test_limit_query_returns_the_top_k(populated, data):
    X, Q, _ = data
    _, store, _ = populated
    for q in Q:
        (hits,) = store.search(q * 3.0, limit=25)  # queries need not be unit length
        want, _ = exact(X, q, limit=25)
        assert len(hits) == 25
        assert np.isin(want, hits.ids).mean() >= 0.96


def test_threshold_and_limit_together(populated, data):
    X, Q, _ = data
    _, store, _ = populated
    t = thresholds_for(X, Q)[0]
    (hits,) = store.search(Q[0], threshold=t, limit=10)
    want, _ = exact(X, Q[0], threshold=t, limit=10)
    assert len(hits) == 10 and np.all(hits.scores >= t)
    assert np.isin(want, hits.ids).mean() >= 0.9
    (none,) = store.search(Q[0], threshold=0.999, limit=10)
    assert len(none) == 0


def test_several_queries_in_one_call_equal_single_calls(populated, data):
    X, Q, _ = data
    _, store, _ = populated
    ts = thresholds_for(X, Q)
    batch = store.search(Q, threshold=ts)
    assert len(batch) == len(Q)
    for q, t, b in zip(Q, ts, batch):
        (single,) = store.search(q, threshold=t)
        assert set(b.ids.tolist()) == set(single.ids.tolist())


def test_payload_comes_back_with_the_hits(populated, data):
    X, Q, payload = data
    _, store, _ = populated
    (hits,) = store.search(Q[1], limit=40, with_payload=True)
    for k in ("xyz", "weight_sum"):
        np.testing.assert_allclose(hits.payload[k], payload[k][hits.ids], rtol=1e-6)
    np.testing.assert_allclose(hits.payload["rgb"], payload["rgb"][hits.ids], atol=0.5 / 255 + 1e-6)  # 8-bit
    np.testing.assert_array_equal(hits.payload["n_obs"], payload["n_obs"][hits.ids])
    np.testing.assert_array_equal(hits.payload["level"], payload["level"][hits.ids])
    (fast,) = store.search(Q[1], limit=40)
    assert fast.payload is None


@pytest.mark.parametrize("filt", [StoreFilter(level=1), StoreFilter(level=[0, 2], min_n_obs=20),
                                  StoreFilter(min_weight_sum=2.5)])
def test_filters_match_exact_search_on_the_filtered_set(populated, data, filt):
    X, Q, payload = data
    _, store, _ = populated
    mask = np.ones(N, bool)
    if filt.level is not None:
        mask &= np.isin(payload["level"], filt.levels())
    if filt.min_n_obs is not None:
        mask &= payload["n_obs"] >= filt.min_n_obs
    if filt.min_weight_sum is not None:
        mask &= payload["weight_sum"] >= filt.min_weight_sum
    t = thresholds_for(X, Q)[2]
    (hits,) = store.search(Q[2], threshold=t, filter=filt)
    want, _ = exact(X, Q[2], threshold=t, mask=mask)
    assert mask[hits.ids].all()
    assert np.isin(want, hits.ids).mean() >= 0.98
    (top,) = store.search(Q[2], limit=15, filter=filt)
    want, _ = exact(X, Q[2], limit=15, mask=mask)
    assert mask[top.ids].all() and np.isin(want, top.ids).mean() >= 0.9


def raw_payloads(kind, store, ids):
    """The payloads as a Qdrant user reads them, straight from the engine or the server."""
    if kind in EDGE_KINDS:
        return {int(r.id): r.payload for shard in store.shards
                for r in shard.retrieve(list(ids), with_payload=True, with_vector=False)}
    return {int(r.id): r.payload for r in store.client.retrieve(store.name, list(ids), with_payload=True)}


def test_qdrant_holds_the_documented_payload(populated, data):
    X, _, payload = data
    kind, store, _ = populated
    ids = [0, 7, 1500, 2999]
    raw = raw_payloads(kind, store, ids)
    for i in ids:
        p = raw[i]
        assert set(p) == {"x", "y", "z", "rgb", "weight_sum", "n_obs", "level"}
        np.testing.assert_allclose([p["x"], p["y"], p["z"]], payload["xyz"][i], rtol=1e-6)
        r, g, b = (np.rint(payload["rgb"][i] * 255)).astype(int)
        assert p["rgb"] == (r << 16) | (g << 8) | b  # 0xRRGGBB
        assert p["n_obs"] == payload["n_obs"][i] and p["level"] == payload["level"][i]
        assert p["weight_sum"] == pytest.approx(float(payload["weight_sum"][i]), rel=1e-6)


def test_a_qdrant_filter_can_select_a_box(tmp_path, data):
    """x, y, z are payload keys of their own: Qdrant itself answers "Gaussians in this box"."""
    import qdrant_edge as qe

    X, Q, payload = data
    with open_store(make_config("edge", tmp_path, index="exact"), PROV) as store:
        store.populate(X, **payload)
        box = qe.Filter(must=[qe.FieldCondition(key=k, range=qe.RangeFloat(gte=-0.5, lte=0.5)) for k in "xz"])
        got = store.shard.query(qe.QueryRequest(limit=N, query=qe.Query.Nearest(Q[0].tolist()), filter=box))
        inside = np.flatnonzero((np.abs(payload["xyz"][:, [0, 2]]) <= 0.5).all(1))
        assert len(inside) > 100
        assert sorted(int(p.id) for p in got) == inside.tolist()


def test_a_store_of_the_first_payload_layout_still_reads(tmp_path, data):
    """Stores populated before layout 2 hold xyz and rgb as 3-lists: retrieve and the IVF
    rebuilt from Qdrant still read them."""
    import shutil

    import qdrant_edge as qe

    X, Q, payload = data
    n = 600
    cfg = make_config("edge", tmp_path)
    with open_store(cfg, PROV) as store:
        store.populate(X[:n], **{k: v[:n] for k, v in payload.items()})
        rgb8 = np.rint(payload["rgb"][:n] * 255).astype(int)
        for i in range(n):  # what the first layout wrote
            old = {"xyz": payload["xyz"][i].tolist(), "rgb": rgb8[i].tolist(),
                   "weight_sum": float(payload["weight_sum"][i]), "n_obs": int(payload["n_obs"][i]),
                   "level": int(payload["level"][i])}
            store.shard.update(qe.UpdateOperation.overwrite_payload([i], old))
        store.shard.flush()
        got = store.retrieve([3, 599])
        np.testing.assert_allclose(got["xyz"], payload["xyz"][[3, 599]], rtol=1e-6)
        np.testing.assert_allclose(got["rgb"], rgb8[[3, 599]] / 255.0, rtol=1e-6)
    shutil.rmtree(tmp_path / "store" / "ivf")
    with open_store(cfg, PROV) as store:
        (hits,) = store.search(Q[0], limit=20, with_payload=True)
        np.testing.assert_allclose(hits.payload["xyz"], payload["xyz"][hits.ids], rtol=1e-6)
        np.testing.assert_array_equal(hits.payload["n_obs"], payload["n_obs"][hits.ids])


def test_retrieve_reads_payload_and_vectors_from_qdrant(populated, data):
    X, _, payload = data
    _, store, _ = populated
    got = store.retrieve([5, 0, 2999], with_vectors=True)
    np.testing.assert_array_equal(got["ids"], [5, 0, 2999])
    np.testing.assert_allclose(got["xyz"], payload["xyz"][[5, 0, 2999]], rtol=1e-6)
    # unit rows come back as stored: float16 by default (rounding 2^-11 relative)
    np.testing.assert_allclose(got["vectors"], X[[5, 0, 2999]], atol=1e-3)
    with pytest.raises(StoreError, match="not in the store"):
        store.retrieve([N + 7])


def test_score_gives_the_cosine_of_given_gaussians(populated, data):
    X, Q, _ = data
    _, store, _ = populated
    ids = np.array([17, 5, 2999, 5, 0, 1234])  # any order, repeats allowed
    got = store.score(ids, Q * 2.0)  # queries need not be unit length
    assert got.shape == (len(ids), len(Q)) and got.dtype == np.float32
    Qn = Q / np.linalg.norm(Q, axis=1, keepdims=True)
    np.testing.assert_allclose(got, X[ids] @ Qn.T, atol=2e-3)
    np.testing.assert_array_equal(got[1], got[3])
    (hits,) = store.search(Q[0], limit=50)  # the search's numbers, up to the IVF's bfloat16 rounding
    np.testing.assert_allclose(store.score(hits.ids, Q[0])[:, 0], hits.scores, atol=2e-3)
    assert store.score([], Q).shape == (0, len(Q))
    with pytest.raises(StoreError, match="not in the store"):
        store.score([3, N + 5], Q[0])
    with pytest.raises(StoreError, match=f"expected \\[{DIM}\\]"):
        store.score([3], np.ones(DIM + 1))


def test_relevancy_from_one_search_and_one_score_call(populated, data):
    """LERF relevancy against 4 negatives: the Gaussians whose relevancy reaches 0.5 are
    found by one threshold search (q - n_1 . e >= 0 holds for all of them) and then scored
    against the query and every negative at once; the same set and values as numpy."""
    X, Q, _ = data
    _, store, _ = populated
    q, negs = Q[0], Q[1:]
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)  # noqa: E731
    rel = lambda c: (1 / (1 + np.exp(-10 * (c[:, :1] - c[:, 1:])))).min(1)  # noqa: E731
    want = rel(X @ unit(np.vstack([q, negs])).T)
    (cand,) = store.search(unit(q) - unit(negs[0]), threshold=0.0)
    got = rel(store.score(cand.ids, np.vstack([q, negs])))
    keep = got >= 0.5
    truth = np.flatnonzero(want >= 0.5)
    assert len(truth) > 30
    assert np.isin(truth, cand.ids[keep]).mean() >= 0.98
    np.testing.assert_allclose(got, want[cand.ids], atol=1e-2)


def test_populate_with_ids_stores_only_those_gaussians(tmp_path, data):
    X, Q, payload = data
    seen = np.sort(np.random.default_rng(3).choice(N, 2000, replace=False))  # e.g. the Gaussians a mask saw
    for kind in ("edge", "remote-memory"):
        store = open_store(make_config(kind, tmp_path / kind), PROV)
        sub = {k: v[seen] for k, v in payload.items()}
        store.populate(X[seen], ids=seen, **sub)
        assert store.count() == len(seen)
        np.testing.assert_array_equal(store.stored_ids(), seen)
        t = thresholds_for(X, Q)[0]
        (hits,) = store.search(Q[0], threshold=t, with_payload=True)
        want, s = exact(X, Q[0], threshold=t, mask=np.isin(np.arange(N), seen))
        assert np.isin(hits.ids, seen).all() and np.isin(want, hits.ids).mean() >= 0.98
        np.testing.assert_allclose(hits.payload["xyz"], payload["xyz"][hits.ids], rtol=1e-6)
        np.testing.assert_allclose(store.score(seen[:7], Q[0])[:, 0], s[seen[:7]], atol=2e-3)
        unseen = int(np.setdiff1d(np.arange(N), seen)[0])
        for call in (lambda: store.retrieve([unseen]), lambda: store.score([unseen], Q[0])):
            with pytest.raises(StoreError, match="not in the store"):
                call()
        store.populate(X[seen], ids=seen, **sub)  # same inputs: a no-op
        assert store.count() == len(seen)
        with pytest.raises(StoreError, match="other embeddings"):  # other ids are other inputs
            store.populate(X[seen], ids=seen[::-1].copy(), **sub)
        with pytest.raises(StoreError, match="distinct non-negative"):
            store.populate(X[:3], ids=[4, 4, 5], overwrite=True, **{k: v[:3] for k, v in payload.items()})
        with pytest.raises(StoreError, match="ids has shape"):
            store.populate(X[:3], ids=[1, 2], overwrite=True, **{k: v[:3] for k, v in payload.items()})
        store.close()
    import shutil

    shutil.rmtree(tmp_path / "edge" / "store" / "ivf")  # rebuilt from Qdrant, ids and all
    with open_store(make_config("edge", tmp_path / "edge"), PROV) as store:
        (again,) = store.search(Q[0], threshold=t)
        assert np.isin(again.ids, seen).all() and np.isin(hits.ids, again.ids).mean() >= 0.98


def test_bad_queries_are_refused(populated):
    _, store, _ = populated
    with pytest.raises(StoreError, match=f"expected \\[{DIM}\\]"):
        store.search(np.ones(DIM + 1), limit=3)
    with pytest.raises(StoreError, match="threshold, a limit, or both"):
        store.search(np.ones(DIM))
    with pytest.raises(StoreError, match="NaN"):
        store.search(np.full(DIM, np.nan), limit=3)


def test_populating_again_with_the_same_inputs_is_a_no_op(populated, data):
    X, _, payload = data
    _, store, _ = populated
    store.populate(X, **payload)
    assert store.count() == N


@pytest.mark.parametrize("kind", ["edge", "remote-memory"])
def test_bad_inputs_are_refused_at_populate(kind, tmp_path):
    X, _, payload = lifted_like(600)
    store = open_store(make_config(kind, tmp_path), PROV)
    with pytest.raises(StoreError, match="shape"):
        store.populate(X[:, :10], **payload)
    bad = X.copy()
    bad[123, 7] = np.nan
    with pytest.raises(StoreError, match="Gaussian 123 contains NaN"):
        store.populate(bad, **payload)
    with pytest.raises(StoreError, match="xyz has shape"):
        store.populate(X, **dict(payload, xyz=payload["xyz"][:10]))
    with pytest.raises(StoreError, match="empty"):
        store.search(X[0], limit=1)  # bad inputs are refused before anything is stored
    store.populate(X, **payload)
    assert store.count() == 600
    other = lifted_like(600, seed=5)
    with pytest.raises(StoreError, match="other embeddings"):
        store.populate(other[0], **other[2])
    store.populate(other[0], **other[2], overwrite=True)
    (hits,) = store.search(other[1][0], limit=5)
    np.testing.assert_array_equal(np.sort(hits.ids), np.sort(exact(other[0], other[1][0], limit=5)[0]))
    store.close()


@pytest.mark.parametrize("kind", ["edge", "remote"])
def test_opening_with_another_checkpoint_or_encoder_is_an_error(kind, tmp_path):
    X, _, payload = lifted_like(300)
    cfg = make_config(kind, tmp_path)
    store = open_store(cfg, PROV)
    store.populate(X, **payload)
    store.close()
    with pytest.raises(StoreError, match="checkpoint_sha256: store has 'c0ffee', asked for 'beef'"):
        open_store(cfg, Provenance("beef", PROV.encoder_name, DIM))
    with pytest.raises(StoreError, match="encoder_name"):
        open_store(cfg, Provenance(PROV.checkpoint_sha256, "ViT-L-14", DIM))
    reopened = open_store(cfg, PROV)
    assert reopened.count() == 300
    reopened.close()


@pytest.mark.parametrize("kind", ["edge", "remote-memory"])
def test_opening_a_missing_store_for_queries_is_an_error(kind, tmp_path):
    cfg = make_config(kind, tmp_path)
    with pytest.raises(StoreError, match="populate (one|it) first"):
        open_store(cfg, PROV, create=False)


# ----------------------------------------------------------------------------- edge only


def test_unreachable_server_fails_fast_with_a_clear_message():
    cfg = StoreConfig(backend="remote", url="http://127.0.0.1:9", timeout_s=1, retries=2)
    t = time.perf_counter()
    with pytest.raises(StoreError, match="cannot reach Qdrant at http://127.0.0.1:9"):
        open_store(cfg, PROV)
    assert time.perf_counter() - t < 10


def test_edge_store_folder_layout_and_reopen(tmp_path, data):
    X, Q, payload = data
    cfg = make_config("edge", tmp_path)
    with open_store(cfg, PROV) as store:
        store.populate(X[:1000], **{k: v[:1000] for k, v in payload.items()})
        before = store.search(Q[0], limit=20)[0]
    root = tmp_path / "store"
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["provenance"]["checkpoint_sha256"] == "c0ffee"
    assert manifest["population"] == {**manifest["population"], "n_total": 1000, "done": 1000, "complete": True}
    assert manifest["shards"] == ["qdrant"]  # 1000 points: one shard, fed by this process
    assert (root / "qdrant" / "segments").is_dir() and (root / "ivf" / "meta.json").exists()
    with open_store(cfg, PROV) as store:
        after = store.search(Q[0], limit=20)[0]
    np.testing.assert_array_equal(before.ids, after.ids)
    del manifest["shards"], manifest["population"]["shards"]  # as stores made before several shards
    (root / "manifest.json").write_text(json.dumps(manifest))
    with open_store(cfg, PROV) as store:
        assert store.count() == 1000 and len(store.retrieve([999])["ids"]) == 1
        np.testing.assert_array_equal(store.search(Q[0], limit=20)[0].ids, before.ids)


def test_a_store_fed_by_two_processes_has_a_shard_each(tmp_path, data):
    import qdrant_edge as qe

    X, Q, payload = data
    seen = np.sort(np.random.default_rng(4).choice(N, 2400, replace=False))
    cfg = make_config("edge", tmp_path, upsert_processes=2)
    with open_store(cfg, PROV) as store:
        store.populate(X[seen], ids=seen, **{k: v[seen] for k, v in payload.items()})
        want = store.search(Q, limit=30)
        assert store.last_population_timings["upsert_processes"] == 2
        assert len(store.shards) == 2
        with pytest.raises(StoreError, match="2 Qdrant shards.*store.shards"):
            store.shard.count
        held = [np.sort([int(r.id) for r in s.scroll(qe.ScrollRequest(limit=N))[0]]) for s in store.shards]
    root = tmp_path / "store"
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["shards"] == ["qdrant/0", "qdrant/1"]
    assert [(s["rows"], s["done"]) for s in manifest["population"]["shards"]] == [([0, 1200], 1200), ([1200, 2400], 2400)]
    np.testing.assert_array_equal(held[0], seen[:1200])  # a contiguous slice of the rows each
    np.testing.assert_array_equal(held[1], seen[1200:])
    import shutil

    shutil.rmtree(root / "ivf")  # rebuilt from both shards
    with open_store(make_config("edge", tmp_path), PROV) as store:  # the shards the store has, whatever the config
        assert store.count() == 2400 and len(store.shards) == 2
        np.testing.assert_array_equal(store.stored_ids(), seen)
        for a, b in zip(want, store.search(Q, limit=30)):
            assert np.isin(a.ids, b.ids).mean() >= 0.9
        store.populate(X[:500], overwrite=True, **{k: v[:500] for k, v in payload.items()})  # other inputs: made anew
        assert json.loads((root / "manifest.json").read_text())["shards"] == ["qdrant"]
        assert store.count() == 500 and not (root / "qdrant" / "0").exists()


class FailingShard:
    """A shard whose third update raises, as a full disk would."""

    def __init__(self, shard):
        self.shard, self.updates = shard, 0

    def update(self, op):
        self.updates += 1
        if self.updates == 3:
            raise RuntimeError("No space left on device (simulated)")
        self.shard.update(op)

    def __getattr__(self, name):
        return getattr(self.shard, name)


def test_an_error_in_a_feeding_process_is_raised_with_its_message(tmp_path, data):
    X, Q, payload = data
    store = open_store(make_config("edge", tmp_path, upsert_processes=2), PROV)
    load = store._load_shard
    store._load_shard = lambda folder: FailingShard(load(folder)) if folder.name == "1" else load(folder)
    with pytest.raises(StoreError, match=r"qdrant/1 failed in its process \(pid \d+\): RuntimeError: No space left"):
        store.populate(X, **payload)
    del store._load_shard
    pop = json.loads((tmp_path / "store" / "manifest.json").read_text())["population"]
    # shard 1 failed before its first flush; shard 0 was stopped then, whether or not it had finished
    assert not pop["complete"] and pop["shards"][1]["done"] == 1500 and pop["shards"][0]["done"] in (0, 1500)
    with pytest.raises(StoreError, match="interrupted"):
        store.search(Q[0], limit=3)
    store.populate(X, **payload)  # resumes shard 1 only
    assert store.count() == N
    np.testing.assert_array_equal(store.stored_ids(), np.arange(N))
    store.close()


def test_edge_store_is_refused_while_open_elsewhere(tmp_path):
    cfg = make_config("edge", tmp_path)
    store = open_store(cfg, PROV)
    with pytest.raises(StoreError, match="open in another process"):
        open_store(cfg, PROV)
    store.close()


def test_a_read_only_store_answers_beside_the_owner(tmp_path, data):
    X, Q, payload = data
    cfg = make_config("edge", tmp_path)
    with open_store(cfg, PROV) as owner:
        with pytest.raises(StoreError, match="empty"):
            open_store(cfg, PROV, read_only=True)
        owner.populate(X, **payload)
        with open_store(cfg, PROV, read_only=True) as reader:  # the owner still holds the lock
            ts = thresholds_for(X, Q)
            for a, b in zip(owner.search(Q, threshold=ts, with_payload=True),
                            reader.search(Q, threshold=ts, with_payload=True)):
                np.testing.assert_array_equal(a.ids, b.ids)
                np.testing.assert_array_equal(a.payload["xyz"], b.payload["xyz"])
            np.testing.assert_array_equal(reader.score([4, 9], Q), owner.score([4, 9], Q))
            assert reader.count() == N
            np.testing.assert_array_equal(reader.stored_ids(), np.arange(N))
            filt = StoreFilter(level=1)
            np.testing.assert_array_equal(reader.search(Q[0], limit=9, filter=filt)[0].ids,
                                          owner.search(Q[0], limit=9, filter=filt)[0].ids)
        with pytest.raises(StoreError, match="closed"):
            reader.search(Q[0], limit=1)
    with pytest.raises(StoreError, match="checkpoint_sha256"):
        open_store(cfg, Provenance("beef", PROV.encoder_name, DIM), read_only=True)
    man = json.loads((tmp_path / "store" / "manifest.json").read_text())
    man["generation"] += 1  # as if repopulated after the index was built
    (tmp_path / "store" / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(StoreError, match="older than the store's last population"):
        open_store(cfg, PROV, read_only=True)
    man["population"]["complete"] = False
    (tmp_path / "store" / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(StoreError, match="still being populated"):
        open_store(cfg, PROV, read_only=True)
    with pytest.raises(StoreError, match="edge"):
        open_store(make_config("remote-memory", tmp_path), PROV, read_only=True)


def test_one_dominant_object_still_gives_exact_answers(tmp_path):
    """Most Gaussians on one object (one huge coarse cluster, which the index splits)."""
    X, Q, payload = lifted_like(6000)
    rng = np.random.default_rng(1)
    X[:5000] = X[rng.integers(0, 40, 5000)] + 0.03 * rng.standard_normal((5000, DIM)).astype(np.float32)
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    Q = np.vstack([Q, X[7] + 0.3 * rng.standard_normal(DIM).astype(np.float32)])
    with open_store(make_config("edge", tmp_path), PROV) as store:
        store.populate(X, **payload)
        meta = json.loads((tmp_path / "store" / "ivf" / "meta.json").read_text())
        assert meta["groups"] > meta["coarse"]  # the big cluster was split
        for q in Q:
            t = float(np.quantile(X @ (q / np.linalg.norm(q)), 0.97))
            (hits,) = store.search(q, threshold=t)
            assert np.isin(exact(X, q, threshold=t)[0], hits.ids).mean() >= 0.98


@pytest.mark.parametrize("kernel", [True, False], ids=["scan kernel", "torch"])
@pytest.mark.parametrize("indexed", [False, True], ids=["all rows", "indexed rows"])
@pytest.mark.parametrize("m", [1, 3])
def test_widened_products_are_float32_products_of_the_bfloat16_rows(m, indexed, kernel, monkeypatch):
    """The IVF's products on CPUs without bfloat16 instructions are those of the rows' exact
    float32 values, to float32 rounding, for every row or for given rows in the given order,
    by the scan kernel or by torch (which widens a block at a time into a recycled block, also
    for a last block that is shorter); a second call gives the same."""
    import torch

    from lang_splat_vdb import scan_kernel
    from lang_splat_vdb.store import _WIDEN_ROWS, _widened_products

    if kernel and not scan_kernel.available():
        pytest.skip("the scan kernel does not build here (no C compiler?)")
    if not kernel:
        monkeypatch.setattr(scan_kernel, "_loaded", [(None, 0)])
    rng = np.random.default_rng(0)
    rows = torch.from_numpy(rng.standard_normal((2 * _WIDEN_ROWS + 37, DIM)).astype(np.float32)).to(torch.bfloat16)
    Q = rng.standard_normal((m, DIM)).astype(np.float32)
    idx = rng.permutation(len(rows))[: _WIDEN_ROWS + 5] if indexed else None
    want = rows.double().numpy()[slice(None) if idx is None else idx] @ Q.astype(np.float64).T
    got = _widened_products(rows, Q, idx)
    assert got.shape == (len(want), m) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-4 * np.abs(want).max())
    np.testing.assert_array_equal(_widened_products(rows, Q, idx), got)


def test_ivf_index_is_rebuilt_from_qdrant_when_missing_or_damaged(tmp_path, data):
    import shutil

    X, Q, payload = data
    cfg = make_config("edge", tmp_path)
    with open_store(cfg, PROV) as store:
        store.populate(X, **payload)
        want = store.search(Q, limit=30)
    shutil.rmtree(tmp_path / "store" / "ivf")
    with open_store(cfg, PROV) as store:
        got = store.search(Q, limit=30)
    for a, b in zip(want, got):
        assert np.isin(a.ids, b.ids).mean() >= 0.9
    res = tmp_path / "store" / "ivf" / "residuals.npy"
    with open(res, "r+b") as f:
        f.truncate(res.stat().st_size // 2)
    with open_store(cfg, PROV) as store, pytest.warns(UserWarning, match="rebuilding"):
        got = store.search(Q, limit=30)
    for a, b in zip(want, got):
        assert np.isin(a.ids, b.ids).mean() >= 0.9


def test_damaged_store_folder_is_an_error_not_empty_results(tmp_path, data):
    import shutil

    X, _, payload = data
    cfg = make_config("edge", tmp_path)
    with open_store(cfg, PROV) as store:
        store.populate(X[:500], **{k: v[:500] for k, v in payload.items()})
    root = tmp_path / "store"
    for seg in (root / "qdrant" / "segments").iterdir():
        shutil.copytree(seg, tmp_path / "backup" / seg.name)
        shutil.rmtree(seg)
    with pytest.raises(StoreError, match="holds 0 points but the manifest says 500.*damaged"):
        open_store(cfg, PROV)
    for seg in (tmp_path / "backup").iterdir():  # segment files cut short
        for f in seg.rglob("*"):
            if f.is_file() and f.stat().st_size:
                with open(f, "r+b") as fh:
                    fh.truncate(f.stat().st_size // 3)
        shutil.copytree(seg, root / "qdrant" / "segments" / seg.name)
    with pytest.raises(StoreError, match="damaged"):
        open_store(cfg, PROV)
    (root / "manifest.json").write_text("{not json")
    with pytest.raises(StoreError, match="unreadable"):
        open_store(cfg, PROV)
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "notes.txt").write_text("hello")
    with pytest.raises(StoreError, match="no manifest.json"):
        open_store(StoreConfig(path=stray), PROV)


@pytest.mark.parametrize("processes", [1, 2])
@pytest.mark.parametrize("index", ["exact", "hnsw"])
def test_qdrant_side_indexes_answer_like_numpy(index, processes, tmp_path):
    X, Q, payload = lifted_like(800)
    cfg = make_config("edge", tmp_path, index=index, quantization="int8", upsert_processes=processes)
    with open_store(cfg, PROV) as store:
        store.populate(X, **payload)
        for q in Q:
            t = float(np.quantile(X @ q, 0.97))
            (hits,) = store.search(q, threshold=t, filter=StoreFilter(min_n_obs=10))
            want, _ = exact(X, q, threshold=t, mask=payload["n_obs"] >= 10)
            assert np.isin(want, hits.ids).mean() >= 0.95
        ids = [300, 3, 799, 3]  # Qdrant scores exactly these points
        np.testing.assert_allclose(store.score(ids, Q), X[ids] @ (Q / np.linalg.norm(Q, axis=1, keepdims=True)).T,
                                   atol=2e-3)
        with pytest.raises(StoreError, match="not in the store"):
            store.score([800], Q)
    with pytest.raises(StoreError, match="fixed when the store is made"):
        open_store(make_config("edge", tmp_path, index="ivf" if index == "hnsw" else "hnsw"), PROV)


def test_engine_settings_float16_on_disk_without_wal(tmp_path):
    X, Q, payload = lifted_like(500)
    cfg = make_config("edge", tmp_path, datatype="float16", on_disk=True, wal=False, index="exact")
    with open_store(cfg, PROV) as store:
        store.populate(X, **payload)
        (hits,) = store.search(Q[0], limit=10)
        np.testing.assert_array_equal(np.sort(hits.ids), np.sort(exact(X, Q[0], limit=10)[0]))
        np.testing.assert_allclose(hits.scores, (X @ Q[0])[hits.ids], atol=2e-3)


CHILD = textwrap.dedent("""
    import sys, time, numpy as np
    sys.path.insert(0, {tests!r})
    from test_store import lifted_like, PROV, make_config
    from lang_splat_vdb.store import open_store
    from pathlib import Path
    X, _, payload = lifted_like({n})
    store = open_store(make_config("edge", Path({tmp!r}), wal={wal}, upsert_processes={processes}), PROV)
    class SlowShard:  # a slow engine, so that the parent can kill us mid-population
        def __init__(self, shard):
            self.shard = shard
        def update(self, op):
            self.shard.update(op)
            time.sleep(0.05)
        def __getattr__(self, name):
            return getattr(self.shard, name)
    load = store._load_shard
    store._load_shard = lambda folder: SlowShard(load(folder))  # also in the feeding processes (forked)
    store.config.batch_size = 100
    store.config.flush_every = 300  # progress is recorded at each flush
    store.populate(X, **payload)
    print("finished")
""")


def _children_of(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(k) for k in (task / "children").read_text().split()]
    return kids


def _gone(pid: int) -> bool:
    """Exited (a zombie holds no files or locks)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


@pytest.mark.parametrize("processes,wal", [(1, True), (1, False), (2, False), (2, True)])
def test_population_resumes_after_a_kill_without_losing_or_duplicating_points(tmp_path, processes, wal):
    """A real SIGKILL of the populating process; with two shards, its two feeding
    processes die with it (none is left writing a shard)."""
    n = 4000
    code = CHILD.format(tests=str(Path(__file__).parent), n=n, tmp=str(tmp_path), wal=wal, processes=processes)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    manifest = tmp_path / "store" / "manifest.json"
    deadline = time.time() + 120
    done = 0
    while time.time() < deadline and proc.poll() is None:
        try:
            done = (json.loads(manifest.read_text()).get("population") or {}).get("done", 0)
        except (OSError, json.JSONDecodeError):
            done = 0
        if done >= 1000:
            break
        time.sleep(0.01)
    assert proc.poll() is None, f"child ended before it could be killed: {proc.communicate()}"
    feeders = _children_of(proc.pid)
    assert len(feeders) == (processes if processes > 1 else 0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate()  # reaps it and closes its pipes
    deadline = time.time() + 10
    while not all(_gone(k) for k in feeders) and time.time() < deadline:
        time.sleep(0.05)
    assert all(_gone(k) for k in feeders), "a feeding process outlived the population it belonged to"
    killed_at = json.loads(manifest.read_text())["population"]
    assert not killed_at["complete"] and 1000 <= killed_at["done"] < n
    assert len(killed_at["shards"]) == processes

    X, Q, payload = lifted_like(n)
    store = open_store(make_config("edge", tmp_path, wal=wal, upsert_processes=processes), PROV)
    assert store.count() >= killed_at["done"]  # nothing acknowledged was lost
    store.populate(X, **payload)
    assert store.count() == n
    import qdrant_edge as qe

    ids = []
    for shard in store.shards:
        offset = None
        while True:
            recs, offset = shard.scroll(qe.ScrollRequest(offset=offset, limit=1000, with_vector=False))
            ids += [int(r.id) for r in recs]
            if offset is None:
                break
    assert sorted(ids) == list(range(n))  # every Gaussian once, in one shard
    got = store.retrieve(np.arange(0, n, 7), with_vectors=True)
    np.testing.assert_allclose(got["vectors"], X[::7], atol=1e-3)  # float16 storage
    np.testing.assert_allclose(got["xyz"], payload["xyz"][::7])
    (hits,) = store.search(Q[0], limit=10)
    assert np.isin(exact(X, Q[0], limit=10)[0], hits.ids).mean() >= 0.9
    store.close()


def test_hits_is_a_plain_container():
    h = Hits(np.array([3, 1]), np.array([0.5, 0.2], np.float32))
    assert len(h) == 2 and h.payload is None


@pytest.mark.parametrize("setting,want", [("", None), ("6", 6), (" 1 ", 1), ("0", ValueError), ("many", ValueError)])
def test_search_threads_come_from_the_environment(setting, want, monkeypatch):
    """LSVDB_SEARCH_THREADS sizes the threads of an IVF search (default min(4, cores))."""
    import os

    from lang_splat_vdb.store import search_threads

    monkeypatch.setenv("LSVDB_SEARCH_THREADS", setting)
    if want is ValueError:
        with pytest.raises(ValueError, match=f"LSVDB_SEARCH_THREADS must be a positive number of threads, got {setting!r}"):
            search_threads()
    else:
        assert search_threads() == (want or max(1, min(4, os.cpu_count() or 1)))
