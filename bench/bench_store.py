"""Benchmark of the vector store on synthetic lifted embeddings.

Each Gaussian's embedding is a weighted mix of 1-5 "mask" embeddings (a few thousand masks,
grouped into objects, with a CLIP-like common direction), plus noise; Gaussians come in
patches that share a mixture, so near-duplicates abound as in real lifting. Text-like
queries point at one object and their best match is ~0.37 cosine, as CLIP text/image pairs.

Methods, each run in its own child process so that its peak RSS is its own:
- numpy: exact float32 matmul over every Gaussian (the reference for recall).
- plain: Qdrant Edge with its default HNSW over every Gaussian (the paper's set-up).
- store: lang_splat_vdb.store with its default config (Qdrant Edge + IVF beside it; on
  this machine two processes feed Qdrant, a shard each, while the IVF is built).
- qdrant_*: other Qdrant Edge engine settings (quantization with rescoring, exact scan).

    python bench/bench_store.py --n 100000 --repeats 7 --methods \
        numpy,store,plain,qdrant_int8,qdrant_binary,qdrant_binary_scan,store_wal_float32
    # 1M: ours and the plain set-up in one invocation (plain HNSW takes 8-20 minutes here);
    # store#2 runs ours again after plain, so that the two bracket the load plain ran under
    python bench/bench_store.py --n 1000000 --methods numpy,store,plain,store#2 --repeats 5
    python bench/bench_store.py --n 3000000 --methods numpy,store --repeats 3
    # where population time goes: the upsert loop per point, by Qdrant payload layout
    python bench/bench_store.py --n 1000000 --methods upsert_costs --out bench/results/store_upsert_costs.json
    python bench/bench_store.py --plot          # bench/results/store_scaling.png

Timings on a shared 2-core machine are noisy: medians of repeated queries are reported,
with the load average before, during (sampled every 5 s) and after each method, and
process CPU times (steadier than wall time; the store's includes its feeding processes').
"comparison" in the JSON puts each store run beside plain (population time as a fraction of
plain's) and exact numpy. The store's child also samples its RSS (anonymous and
file-backed) and its feeding processes' private memory through population, phase by phase.
Generated data is cached in $LSVDB_BENCH_CACHE (default /tmp/lsvdb_bench_cache: 2 GB at 1M).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


# ----------------------------------------------------------------------------- data


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def mixture_embeddings(n: int, dim: int = 512, n_masks: int = 2000, n_objects: int = 150,
                       patch_size: int = 20, noise: float = 0.15, seed: int = 0,
                       chunk: int = 65536):
    """Synthetic lifted embeddings [n, dim] float32 (unit norm) and what made them.

    Masks are CLIP-like: unit vectors sharing a common direction (pairwise cosine ~0.5),
    each belonging to an object. A patch (a surface region seen by the same masks) mixes
    1-5 masks, mostly of one object, with Dirichlet weights; each Gaussian takes its patch's
    weights jittered by ~25% and adds isotropic noise (cosine to the clean mix ~0.99).
    """
    rng = np.random.default_rng(seed)
    common = _unit(rng.standard_normal(dim))
    obj = _unit(rng.standard_normal((n_objects, dim)))
    mask_obj = rng.integers(0, n_objects, n_masks)
    specific = _unit(0.6 * obj[mask_obj] + 0.8 * _unit(rng.standard_normal((n_masks, dim))))
    masks = _unit(np.sqrt(0.5) * common + np.sqrt(0.5) * specific).astype(np.float32)
    share = rng.lognormal(0.0, 1.0, n_objects)
    share /= share.sum()
    obj_masks = [np.flatnonzero(mask_obj == o) for o in range(n_objects)]
    n_patch = max(1, n // patch_size)
    patch_obj = rng.choice(n_objects, n_patch, p=share)
    k = rng.integers(1, 6, n_patch)
    patch_idx = np.zeros((n_patch, 5), np.int64)
    patch_w = np.zeros((n_patch, 5), np.float32)
    for p in range(n_patch):
        om = obj_masks[patch_obj[p]]
        for j in range(k[p]):
            patch_idx[p, j] = rng.choice(om) if (len(om) and rng.random() < 0.85) else rng.integers(n_masks)
        patch_w[p, : k[p]] = rng.dirichlet(np.ones(k[p]))
    g_patch = rng.integers(0, n_patch, n)
    X = np.empty((n, dim), np.float32)
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        gp = g_patch[s:e]
        w = patch_w[gp] * np.exp(0.25 * rng.standard_normal((e - s, 5))).astype(np.float32)
        w /= w.sum(1, keepdims=True)
        v = _unit(np.einsum("nk,nkd->nd", w, masks[patch_idx[gp]]))
        v += noise / np.sqrt(dim) * rng.standard_normal((e - s, dim)).astype(np.float32)
        X[s:e] = _unit(v)
    text = _unit(0.45 * common + 0.9 * _unit(rng.standard_normal(dim)))
    meta = dict(obj=obj, text=text, share=share, gaussian_object=patch_obj[g_patch])
    return X, meta


def text_queries(meta: dict, n_queries: int = 20, seed: int = 1) -> np.ndarray:
    """Text-like queries [n_queries, dim] float32, each aimed at one of the larger objects."""
    rng = np.random.default_rng(seed)
    dim = meta["obj"].shape[1]
    big = np.argsort(-meta["share"])[: n_queries * 2]
    objs = rng.choice(big, n_queries, replace=False)
    q = 0.2 * meta["obj"][objs] + 0.55 * meta["text"] + 0.5 * _unit(rng.standard_normal((n_queries, dim)))
    return _unit(q).astype(np.float32)


def payload_arrays(n: int, seed: int = 2) -> dict:
    rng = np.random.default_rng(seed)
    return dict(
        xyz=rng.uniform(-2, 2, (n, 3)).astype(np.float32),
        rgb=rng.uniform(0, 1, (n, 3)).astype(np.float32),
        weight_sum=rng.gamma(2.0, 1.0, n).astype(np.float32),
        n_obs=rng.integers(1, 200, n).astype(np.int32),
        level=rng.integers(0, 3, n).astype(np.int8),
    )


def cached_data(n: int, seed: int, cache: Path) -> dict:
    """Embeddings, queries and payload, generated once per (n, seed) and memory-mapped."""
    cache.mkdir(parents=True, exist_ok=True)
    stem = cache / f"mix_n{n}_s{seed}"
    if not (stem.with_suffix(".done")).exists():
        X, meta = mixture_embeddings(n, seed=seed)
        np.save(stem.with_suffix(".X.npy"), X)
        np.savez(stem.with_suffix(".rest.npz"), Q=text_queries(meta, seed=seed + 1), **payload_arrays(n, seed + 2))
        stem.with_suffix(".done").write_text("ok")
        del X
    rest = dict(np.load(stem.with_suffix(".rest.npz")))
    rest["X"] = np.load(stem.with_suffix(".X.npy"), mmap_mode="r")
    return rest


# ----------------------------------------------------------------------------- helpers


def peak_rss_gb() -> float:
    """This process's peak RSS (VmHWM). Not ru_maxrss: Linux carries that over from the
    parent through fork and exec, so a child would report its parent's peak."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def rss_gb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 2**20
    return float("nan")


class RssSampler:
    """RSS of this process every `every` seconds on a thread, split into anonymous memory
    (heap: arrays, torch, the engine's buffers) and file-backed pages (memory-mapped input,
    the IVF's and Qdrant's files), so that a peak can be put down to a phase; and, every
    `children_every` seconds (reading smaps_rollup costs ~20 ms), the private memory of
    its child processes (the store's feeding processes): what they hold that this process
    does not also map (their RSS counts the input and the pages forked from this process,
    shared with it). This RSS plus that is the population's footprint."""

    def __init__(self, every: float = 0.1, children_every: float = 2.0):
        import threading

        self.every, self.children_every, self.samples, self._stop = every, children_every, [], threading.Event()
        self.t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @staticmethod
    def _children_private_kb() -> int:
        total = 0
        for pid in [pid for task in Path("/proc/self/task").iterdir() for pid in (task / "children").read_text().split()]:
            try:
                with open(f"/proc/{pid}/smaps_rollup") as f:
                    total += sum(int(line.split()[1]) for line in f if line.startswith(("Private_Clean", "Private_Dirty")))
            except OSError:  # it has just exited
                pass
        return total

    def _run(self):
        kids_kb, kids_at = 0, -float("inf")
        while not self._stop.is_set():
            kb = {}
            with open("/proc/self/status") as f:
                for line in f:
                    key = line.split(":")[0]
                    if key in ("VmRSS", "RssAnon", "RssFile", "RssShmem"):
                        kb[key] = int(line.split()[1])
            now = time.perf_counter() - self.t0
            if now - kids_at >= self.children_every:
                kids_kb, kids_at = self._children_private_kb(), now
            self.samples.append((now, kb.get("VmRSS", 0) / 2**20, kb.get("RssAnon", 0) / 2**20,
                                 (kb.get("RssFile", 0) + kb.get("RssShmem", 0)) / 2**20, kids_kb / 2**20))
            self._stop.wait(self.every)

    def stop(self):
        self._stop.set()
        self._thread.join()
        return self

    def peaks(self, start: float = 0.0, end: float = float("inf")) -> dict:
        """Peak total / anonymous / file-backed RSS (GB) between start and end seconds, the
        children's private memory, and this process's RSS plus that (the footprint)."""
        win = [s for s in self.samples if start <= s[0] <= end] or self.samples[-1:]
        return {"rss_gb": max(s[1] for s in win), "anon_gb": max(s[2] for s in win), "file_gb": max(s[3] for s in win),
                "children_private_gb": max(s[4] for s in win),
                "rss_with_children_private_gb": max(s[1] + s[4] for s in win)}

    def timeline(self, step: float = 1.0) -> list:
        """Samples thinned to about one per `step` seconds: [s, rss, anon, file, children's
        private] (GB)."""
        out, last = [], -step
        for s in self.samples:
            if s[0] - last >= step:
                out.append([round(v, 3) for v in s])
                last = s[0]
        return out


def children_cpu_s() -> float:
    """CPU seconds of this process's children that have been waited for."""
    t = os.times()
    return t.children_user + t.children_system


def du_gb(path: Path) -> float:
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            try:
                total += os.stat(os.path.join(dirpath, f)).st_blocks * 512
            except FileNotFoundError:
                pass
    return total / 2**30


CPU_TIMES: list[float] = []  # process CPU seconds of every timed call, for the *_cpu_* figures


def timed(fn, repeats: int):
    """Run fn repeats times after one warm-up; return (median seconds, all seconds, last result).

    Also appends the median process CPU time to CPU_TIMES: on a machine shared with other
    work, CPU time is a steadier measure of the cost than wall time."""
    out = fn()
    ts, cs = [], []
    for _ in range(repeats):
        c = time.process_time()
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    CPU_TIMES.append(float(np.median(cs)))
    return float(np.median(ts)), ts, out


def cpu_ms_since(mark: int) -> float:
    """Median of the per-call CPU medians recorded since CPU_TIMES had `mark` entries, in ms."""
    return 1e3 * float(np.median(CPU_TIMES[mark:]))


def recall(found_ids, true_ids) -> float:
    true_ids = np.asarray(true_ids)
    if len(true_ids) == 0:
        return 1.0
    return float(np.isin(true_ids, np.asarray(found_ids)).mean())


def exact_truth(X, Q, frac: float, ks=(10, 1000)):
    """Per query: the threshold that returns `frac` of the points, and exact top-k ids."""
    n = X.shape[0]
    S = np.empty((n, Q.shape[0]), np.float32)
    for s in range(0, n, 131072):
        S[s : s + 131072] = X[s : s + 131072] @ Q.T
    n_hit = max(1, int(round(frac * n)))
    truth = []
    for j in range(Q.shape[0]):
        col = S[:, j]
        order = np.argpartition(-col, max(ks + (n_hit,)))[: max(ks + (n_hit,)) + 1]
        order = order[np.argsort(-col[order], kind="stable")]
        thr = float(col[order[n_hit - 1]])
        truth.append(dict(threshold=thr, hit_ids=np.flatnonzero(col >= thr),
                          top={k: order[:k] for k in ks}))
    return truth


# ----------------------------------------------------------------------------- methods


def run_numpy(data, truth, args):
    X = np.ascontiguousarray(data["X"])
    Q = data["Q"]
    res = {}
    lat = []
    mark = len(CPU_TIMES)
    for j, tr in enumerate(truth):
        med, _, ids = timed(lambda: np.flatnonzero(X @ Q[j] >= tr["threshold"]), args.repeats)
        lat.append(med)
    res["threshold_p50_ms"] = 1e3 * float(np.median(lat))
    res["threshold_cpu_p50_ms"] = cpu_ms_since(mark)  # both threads' time: ~2x the wall time when idle

    def topk(q, k):
        s = X @ q
        i = np.argpartition(-s, k)[:k]
        return i[np.argsort(-s[i])]

    for k in (10, 1000):
        res[f"top{k}_p50_ms"] = 1e3 * float(np.median([timed(lambda: topk(Q[j], k), args.repeats)[0] for j in range(len(truth))]))
    res["peak_rss_gb"] = peak_rss_gb()
    return res


def _edge_config(qe, dim, kind):
    """plain: Qdrant Edge's defaults (HNSW m=16, ef_construct=100). qdrant_int8 / qdrant_binary:
    HNSW over int8 / 2-bit binary codes. qdrant_binary_scan: no graph, a scan of the binary
    codes, rescored with the originals."""
    vp = dict(size=dim, distance=qe.Distance.Cosine)
    cfg = dict()
    binary = qe.BinaryQuantizationConfig(always_ram=True, encoding=qe.BinaryQuantizationEncoding.TwoBits,
                                         query_encoding=qe.BinaryQuantizationQueryEncoding.Scalar8Bits)
    if kind == "qdrant_int8":
        cfg["quantization_config"] = qe.ScalarQuantizationConfig(type=qe.ScalarType.Int8, quantile=0.99, always_ram=True)
    elif kind == "qdrant_binary":
        cfg["quantization_config"] = binary
    elif kind == "qdrant_binary_scan":
        cfg["quantization_config"] = binary
        cfg["hnsw_config"] = qe.HnswIndexConfig(m=0, ef_construct=100, full_scan_threshold=10_000)
    return qe.EdgeConfig(vectors=qe.EdgeVectorParams(**vp), **cfg)


def run_qdrant_edge(data, truth, args, kind):
    """Qdrant Edge alone over every Gaussian (HNSW, optionally quantized), as the paper does."""
    import qdrant_edge as qe

    X, Q, n = data["X"], data["Q"], data["X"].shape[0]
    root = Path(tempfile.mkdtemp(prefix=f"bench_{kind}_", dir=args.workdir))
    shard = qe.EdgeShard.create(str(root), _edge_config(qe, X.shape[1], kind))
    res = {}
    pay = {k: data[k].tolist() for k in ("xyz", "rgb", "weight_sum", "n_obs", "level")}
    t0 = time.perf_counter()
    c0 = time.process_time()
    bs = 4096
    for s in range(0, n, bs):
        e = min(n, s + bs)
        block = np.ascontiguousarray(X[s:e], dtype=np.float32)
        pts = [qe.Point(i, memoryview(block[i - s]),
                        {"xyz": pay["xyz"][i], "rgb": pay["rgb"][i], "weight_sum": pay["weight_sum"][i],
                         "n_obs": pay["n_obs"][i], "level": pay["level"][i]}) for i in range(s, e)]
        shard.update(qe.UpdateOperation.upsert_points(pts))
    shard.flush()
    res["upsert_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    shard.optimize()
    res["index_build_s"] = time.perf_counter() - t1
    res["population_s"] = res["upsert_s"] + res["index_build_s"]
    res["population_cpu_s"] = time.process_time() - c0
    res["peak_rss_build_gb"] = peak_rss_gb()
    res["disk_gb"] = du_gb(root)
    info = shard.info()
    res["indexed_vectors"] = info.indexed_vectors_count

    def query(q, limit, thr=None, payload=False, params=None):
        return shard.query(qe.QueryRequest(limit=limit, query=qe.Query.Nearest(q.tolist()), score_threshold=thr,
                                           with_payload=payload, params=params))

    params = None
    if kind != "plain":
        params = qe.SearchParams(quantization=qe.QuantizationSearchParams(rescore=True, oversampling=args.oversampling))
    lat, rec, got = [], [], []
    n_hit = len(truth[0]["hit_ids"])
    mark = len(CPU_TIMES)
    for j, tr in enumerate(truth):
        med, _, out = timed(lambda: query(Q[j], 2 * n_hit, tr["threshold"], params=params), args.repeats)
        lat.append(med)
        rec.append(recall([p.id for p in out], tr["hit_ids"]))
        got.append(len(out))
    res["threshold_cpu_p50_ms"] = cpu_ms_since(mark)
    res["threshold_limit"] = 2 * n_hit
    res["threshold_p50_ms"] = 1e3 * float(np.median(lat))
    res["threshold_recall_median"] = float(np.median(rec))
    res["threshold_recall_min"] = float(np.min(rec))
    res["threshold_returned_median"] = float(np.median(got))
    for k in (10, 1000):
        lat, rec = [], []
        for j, tr in enumerate(truth):
            med, _, out = timed(lambda: query(Q[j], k, params=params), args.repeats)
            lat.append(med)
            rec.append(recall([p.id for p in out], tr["top"][k]))
        res[f"top{k}_p50_ms"] = 1e3 * float(np.median(lat))
        res[f"top{k}_recall_median"] = float(np.median(rec))
    lat = [timed(lambda: query(Q[j], 10000, payload=True, params=params), max(1, args.repeats // 2))[0] for j in range(min(5, len(truth)))]
    res["top10000_payload_p50_ms"] = 1e3 * float(np.median(lat))
    res["peak_rss_gb"] = peak_rss_gb()
    shard.close()
    shutil.rmtree(root, ignore_errors=True)
    return res


def run_store(data, truth, args, variant="default"):
    """lang_splat_vdb.store with its default config (or a variant): populate here, then
    answer the queries in a fresh process, as a viewer or service would, so that the
    serving RSS is the store's alone (not the lifted arrays the population was given)."""
    sys.path.insert(0, str(ROOT))
    from lang_splat_vdb import store as st

    X = data["X"]
    root = Path(tempfile.mkdtemp(prefix="bench_store_", dir=args.workdir))
    cfg = st.StoreConfig(path=root / "store", progress=args.progress, **_store_variant(variant))
    prov = st.Provenance(checkpoint_sha256="bench", encoder_name="synthetic", encoder_dim=X.shape[1])
    res = {"config": {k: str(v) for k, v in vars(cfg).items()}}
    rss0 = rss_gb()
    sampler = RssSampler()
    t0 = time.perf_counter()
    c0 = time.process_time()
    k0 = children_cpu_s()
    store = st.open_store(cfg, prov)
    p0 = time.perf_counter() - sampler.t0
    store.populate(X, xyz=data["xyz"], rgb=data["rgb"], weight_sum=data["weight_sum"], n_obs=data["n_obs"],
                   level=data["level"])
    res["population_s"] = time.perf_counter() - t0
    res["population_cpu_s"] = time.process_time() - c0 + children_cpu_s() - k0  # all threads, and the feeders
    sampler.stop()
    tm = store.last_population_timings
    res.update({f"population_{k}": v for k, v in tm.items()})
    res["peak_rss_build_gb"] = peak_rss_gb()
    res["peak_rss_build_with_children_gb"] = sampler.peaks()["rss_with_children_private_gb"]
    res["rss_before_populate_gb"] = rss0  # torch and the payload arrays; the embeddings are not touched yet
    res["peak_rss_build_minus_input_gb"] = res["peak_rss_build_gb"] - rss0
    # Where the memory goes, phase by phase (seconds from the start of populate): the
    # input check touches every embedding (the memory-mapped input joins the RSS as file
    # pages, as an in-RAM array would be there from the start); then Qdrant's upsert and
    # the IVF build run side by side, then the IVF build's tail, if any.
    v, u, b = (p0 + tm.get("validate_s", 0.0)), tm.get("upsert_s", 0.0), tm.get("ivf_build_s", 0.0)
    res["rss_by_phase_gb"] = {
        "before_populate": sampler.peaks(0.0, p0),
        "validate": sampler.peaks(p0, v),
        "upsert_and_ivf_build": sampler.peaks(v, v + (min(u, b) if b else u)),
        "upsert_or_ivf_alone": sampler.peaks(v + min(u, b), v + max(u, b)) if b else None,
        "after": sampler.peaks(v + max(u, b), float("inf")),
    }
    res["rss_timeline_gb"] = sampler.timeline()
    res["disk_gb"] = du_gb(root)
    res["disk_breakdown_gb"] = {p.name: du_gb(p) for p in (root / "store").iterdir() if p.is_dir()}
    res["ivf_meta"] = json.loads((root / "store" / "ivf" / "meta.json").read_text())
    store.close()
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        frag = f.name
    cmd = [sys.executable, __file__, "--child", "store_query", "--child-out", frag, "--store-dir", str(root / "store"),
           "--variant", variant, "--n", str(args.n), "--seed", str(args.seed), "--repeats", str(args.repeats),
           "--threads", str(args.threads), "--cache", args.cache, "--frac", str(args.frac)]
    subprocess.run(cmd, check=True)
    res.update(json.loads(Path(frag).read_text()))
    os.unlink(frag)
    shutil.rmtree(root, ignore_errors=True)
    return res


def run_store_query(data, truth, args):
    sys.path.insert(0, str(ROOT))
    from lang_splat_vdb import store as st

    Q = data["Q"]
    del data["X"]  # the serving process has no lifted arrays
    cfg = st.StoreConfig(path=Path(args.store_dir), progress=False, **_store_variant(args.variant))
    prov = st.Provenance(checkpoint_sha256="bench", encoder_name="synthetic", encoder_dim=Q.shape[1])
    res = {"query_process_rss_start_gb": rss_gb()}
    t0 = time.perf_counter()
    store = st.open_store(cfg, prov, create=False)
    store.search(Q[0], limit=1)  # loads the IVF
    res["open_s"] = time.perf_counter() - t0
    lat, rec, got = [], [], []
    mark = len(CPU_TIMES)
    for j, tr in enumerate(truth):
        med, _, out = timed(lambda: store.search(Q[j], threshold=tr["threshold"])[0], args.repeats)
        lat.append(med)
        rec.append(recall(out.ids, tr["hit_ids"]))
        got.append(len(out.ids))
    res["threshold_cpu_p50_ms"] = cpu_ms_since(mark)
    res["threshold_p50_ms"] = 1e3 * float(np.median(lat))
    res["threshold_p90_ms"] = 1e3 * float(np.percentile(lat, 90))
    res["threshold_recall_median"] = float(np.median(rec))
    res["threshold_recall_min"] = float(np.min(rec))
    res["threshold_returned_median"] = float(np.median(got))
    med, _, outs = timed(lambda: store.search(Q, threshold=[tr["threshold"] for tr in truth]), max(1, args.repeats // 2))
    res["threshold_batch_all_queries_ms"] = 1e3 * med
    for k in (10, 1000):
        lat, rec = [], []
        for j, tr in enumerate(truth):
            med, _, out = timed(lambda: store.search(Q[j], limit=k)[0], args.repeats)
            lat.append(med)
            rec.append(recall(out.ids, tr["top"][k]))
        res[f"top{k}_p50_ms"] = 1e3 * float(np.median(lat))
        res[f"top{k}_recall_median"] = float(np.median(rec))
    lat = [timed(lambda: store.search(Q[j], limit=10000, with_payload=True), max(1, args.repeats // 2))[0]
           for j in range(min(5, len(truth)))]
    res["top10000_payload_p50_ms"] = 1e3 * float(np.median(lat))
    lat = [timed(lambda: store.search(Q[j], threshold=tr["threshold"], filter=st.StoreFilter(level=1, min_n_obs=20)),
                 args.repeats)[0] for j, tr in enumerate(truth)]
    res["threshold_filtered_p50_ms"] = 1e3 * float(np.median(lat))
    res.update(relevancy_figures(store, Q, args.repeats))
    for m in (1000, 10_000, 100_000):  # score(): given ids against 5 vectors (a query and 4 negatives)
        ids = np.random.default_rng(m).choice(args.n, min(m, args.n), replace=False)
        res[f"score_{m}_ids_x5_p50_ms"] = 1e3 * timed(lambda: store.score(ids, Q[:5]), args.repeats)[0]
    res["query_process_peak_rss_gb"] = peak_rss_gb()
    store.close()
    return res


def relevancy_figures(store, Q, repeats: int) -> dict:
    """LERF relevancy (T = 10) against 4 negatives, here four other text-like queries, at
    relevancy thresholds 0.5 and 0.6, computed two ways from the store alone:
    - per_negative: one threshold search per negative n with the vector q - n (what
      query.py does without score()), the answers intersected;
    - score: one threshold search with the negative closest to q for the candidates, then
      store.score(candidates, [q, negatives]) and LERF's formula on the cosines.
    Both are exact up to the IVF's rounding; "agreement" is the fraction of the first's
    matches that the second finds."""
    T = 10.0
    out = {}
    for r in (0.5, 0.6):
        margin = float(np.log(r / (1 - r)) / T)
        lat_a, lat_b, agree, n_match = [], [], [], []
        for j in range(min(10, len(Q))):
            q = Q[j]
            negs = Q[[(j + k) % len(Q) for k in range(1, 5)]]
            D = q - negs
            norms = np.linalg.norm(D, axis=1)

            def per_negative():
                hits = store.search(D / norms[:, None], threshold=list(np.clip(margin / norms, -1, 1)))
                order = np.argsort(hits[0].ids)
                ids, m = hits[0].ids[order], hits[0].scores[order] * norms[0]
                for h, nm in zip(hits[1:], norms[1:]):
                    ids, a, b = np.intersect1d(ids, h.ids, assume_unique=True, return_indices=True)
                    m = np.minimum(m[a], h.scores[b] * nm)
                return ids[1 / (1 + np.exp(-T * m)) >= r]

            def with_score():
                k = int(np.argmax(negs @ q))  # the closest negative gives the smallest half-space
                (cand,) = store.search(D[k] / norms[k], threshold=float(np.clip(margin / norms[k], -1, 1)))
                C = store.score(cand.ids, np.vstack([q, negs]))
                rel = (1 / (1 + np.exp(-T * (C[:, :1] - C[:, 1:])))).min(1)
                return cand.ids[rel >= r]

            ta, _, a = timed(per_negative, max(1, repeats // 2))
            tb, _, b = timed(with_score, max(1, repeats // 2))
            lat_a.append(ta)
            lat_b.append(tb)
            agree.append(recall(b, a))
            n_match.append(len(a))
        key = f"relevancy_r{int(r * 100)}"
        out[f"{key}_per_negative_p50_ms"] = 1e3 * float(np.median(lat_a))
        out[f"{key}_score_p50_ms"] = 1e3 * float(np.median(lat_b))
        out[f"{key}_agreement_min"] = float(np.min(agree))
        out[f"{key}_matches_median"] = float(np.median(n_match))
    return out


def run_upsert_costs(data, truth, args):
    """Where population time goes: the store's upsert loop alone (Points built as
    EdgeStore._feed_shard builds them, batches of 4096, a flush every 65536) over the
    first min(N, 200k) Gaussians, per point, for the payload the store writes and for
    smaller ones; and the Points' construction alone (the bindings' conversion, no engine).
    Not store settings: what a smaller Qdrant payload would save. Also the conversion's
    cost per payload value by Python type, and how much of `shard.update` leaves the GIL
    to other threads."""
    sys.path.insert(0, str(ROOT))
    import qdrant_edge as qe

    from lang_splat_vdb import store as st

    n = min(args.n, 200_000)
    emb, A, _ = st._validated_inputs(np.ascontiguousarray(data["X"][:n]), data["xyz"][:n], data["rgb"][:n],
                                     data["weight_sum"][:n], data["n_obs"][:n], data["level"][:n], data["X"].shape[1])

    def payloads(kind, s, e):
        if kind == "none":
            return [None] * (e - s)
        if kind == "store":
            return st._payload_dicts(A, s, e)
        xyz, rgb = A["xyz"][s:e].tolist(), A["rgb"][s:e].tolist()
        ws, no, lv = A["weight_sum"][s:e].tolist(), A["n_obs"][s:e].tolist(), A["level"][s:e].tolist()
        if kind == "lists":
            return [{"xyz": p, "rgb": c, "weight_sum": w, "n_obs": o, "level": v}
                    for p, c, w, o, v in zip(xyz, rgb, ws, no, lv)]
        if kind == "packed_list":
            return [{"g": p + c + [w, o, v]} for p, c, w, o, v in zip(xyz, rgb, ws, no, lv)]
        return [{"weight_sum": w, "n_obs": o, "level": v} for w, o, v in zip(ws, no, lv)]  # "filters"

    shell = st.EdgeStore.__new__(st.EdgeStore)  # only for its engine config
    shell._qe, shell.config, shell.dim = qe, st.StoreConfig(), emb.shape[1]
    res = {"points": n, "us_per_point": {}}
    for kind in ("store", "lists", "packed_list", "filters", "none"):
        for engine in (True, False):
            if not engine and kind in ("packed_list", "filters"):
                continue
            root = Path(tempfile.mkdtemp(prefix="bench_upsert_", dir=args.workdir))
            shard = qe.EdgeShard.create(str(root / "q"), shell._edge_config())
            t, c = time.perf_counter(), time.process_time()
            for k, s in enumerate(range(0, n, 4096)):
                e = min(n, s + 4096)
                pts = [qe.Point(i, memoryview(v), p) for i, v, p in zip(range(s, e), emb[s:e], payloads(kind, s, e))]
                if engine:
                    shard.update(qe.UpdateOperation.upsert_points(pts))
                    if k % 16 == 15:
                        shard.flush()
            shard.flush()
            key = f"{kind}_payload" + ("" if engine else "_points_only")
            res["us_per_point"][key] = {"wall": 1e6 * (time.perf_counter() - t) / n,
                                        "cpu": 1e6 * (time.process_time() - c) / n}
            shard.close()
            shutil.rmtree(root, ignore_errors=True)
    res["us_per_payload_value"] = payload_value_costs(qe)
    res["update_share_gil_free"] = update_share_gil_free(qe, shell._edge_config(), emb, A, args.workdir)
    res["layouts"] = {"store": "x, y, z, rgb (0xRRGGBB), weight_sum, n_obs, level as scalars (what the store writes)",
                      "lists": "xyz [3 floats], rgb [3 ints], weight_sum, n_obs, level (the store's first layout)",
                      "packed_list": "one key: [x, y, z, r, g, b, weight_sum, n_obs, level]",
                      "filters": "weight_sum, n_obs, level only (the fields Qdrant-side filters use)",
                      "none": "no payload"}
    return res


def payload_value_costs(qe, keys: int = 10, reps: int = 20000) -> dict:
    """CPU microseconds the bindings take to convert one payload value, by Python type:
    Points with `keys` values of one type, less a Point with an empty payload."""
    vec = memoryview(np.ones(4, np.float32))

    def cost(payload):
        for _ in range(reps // 10):
            qe.Point(0, vec, payload)
        c = time.process_time()
        for _ in range(reps):
            qe.Point(0, vec, payload)
        return 1e6 * (time.process_time() - c) / reps

    empty = cost({})
    values = {"bool": True, "unsigned_int": 7, "negative_int": -7, "float": 1.5, "str": "abc",
              "list_of_3_floats": [1.5, 2.5, 3.5], "dict_of_1_int": {"a": 7}}
    return {name: (cost({f"k{i}": v for i in range(keys)}) - empty) / keys for name, v in values.items()}


def update_share_gil_free(qe, config, emb, A, workdir, batches: int = 8) -> float:
    """Share of `shard.update`'s wall time during which another Python thread ran: a
    thread counts in a loop beside the updates, against its count in the same time alone
    (1: update releases the GIL throughout; 0: it holds it)."""
    import threading

    from lang_splat_vdb import store as st

    root = Path(tempfile.mkdtemp(prefix="bench_gil_", dir=workdir))
    shard = qe.EdgeShard.create(str(root / "q"), config)
    ops = [qe.UpdateOperation.upsert_points([qe.Point(i, memoryview(v), p) for i, v, p in
                                             zip(range(s, s + 4096), emb[s:s + 4096], st._payload_dicts(A, s, s + 4096))])
           for s in range(0, batches * 4096, 4096)]
    count, stop = [0], threading.Event()

    def spin():
        while not stop.is_set():
            count[0] += 1

    th = threading.Thread(target=spin)
    th.start()
    time.sleep(0.2)
    c0, t0 = count[0], time.perf_counter()
    time.sleep(0.2)  # the spinner alone
    rate_alone = (count[0] - c0) / (time.perf_counter() - t0)
    c0, t0 = count[0], time.perf_counter()
    for op in ops:
        shard.update(op)
    rate_beside = (count[0] - c0) / (time.perf_counter() - t0)
    stop.set()
    th.join()
    shard.close()
    shutil.rmtree(root, ignore_errors=True)
    return float(rate_beside / rate_alone)


def _store_variant(variant: str) -> dict:
    return {"default": {}, "wal_float32": {"wal": True, "datatype": "float32"}}[variant]


METHODS = {
    "numpy": run_numpy,
    "plain": lambda d, t, a: run_qdrant_edge(d, t, a, "plain"),
    "qdrant_int8": lambda d, t, a: run_qdrant_edge(d, t, a, "qdrant_int8"),
    "qdrant_binary": lambda d, t, a: run_qdrant_edge(d, t, a, "qdrant_binary"),
    "qdrant_binary_scan": lambda d, t, a: run_qdrant_edge(d, t, a, "qdrant_binary_scan"),
    "store": run_store,
    "store_wal_float32": lambda d, t, a: run_store(d, t, a, "wal_float32"),
    "store_query": run_store_query,
    "upsert_costs": run_upsert_costs,
}


# ----------------------------------------------------------------------------- plots


def plot(results_dir: Path = RESULTS) -> Path:
    """Threshold-query latency and population time against N, from store_<N>.json files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = []
    for f in sorted(results_dir.glob("store_*.json")):
        try:
            rep = json.loads(f.read_text())
        except json.JSONDecodeError:
            continue
        if isinstance(rep.get("n"), int) and f.stem == f"store_{rep['n']}":  # not store_plain_*, store_*_queries
            runs.append(rep)
    runs.sort(key=lambda r: r["n"])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    labels = {"numpy": "exact numpy float32", "plain": "Qdrant Edge HNSW (plain)", "store": "store (Qdrant Edge + IVF)",
              "qdrant_int8": "HNSW + int8", "qdrant_binary": "HNSW + binary", "qdrant_binary_scan": "binary scan"}
    for i, (m, label) in enumerate(labels.items()):
        style = dict(color=f"C{i}", marker="o", label=label)
        pts = [(r["n"], r["methods"][m]) for r in runs if m in r["methods"] and "threshold_p50_ms" in r["methods"][m]]
        if pts:
            ax1.plot([p[0] for p in pts], [p[1]["threshold_p50_ms"] for p in pts], **style)
        pts = [(n, v) for n, v in pts if "population_s" in v]
        if pts:
            ax2.plot([p[0] for p in pts], [p[1]["population_s"] for p in pts], **style)
    ax1.axhline(20, color="grey", ls=":", lw=1)
    ax1.set(xscale="log", yscale="log", xlabel="Gaussians", ylabel="ms (p50)",
            title="threshold query returning 1% (ids + scores)\n(HNSW: limit = 2x the hits)")
    ax2.set(xscale="log", yscale="log", xlabel="Gaussians", ylabel="s", title="population (upsert + index)")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("lang-splat-vdb store, 512-d synthetic lifted embeddings, shared 2-core CPU", fontsize=10)
    fig.tight_layout()
    out = results_dir / "store_scaling.png"
    fig.savefig(out, dpi=110)
    return out


# ----------------------------------------------------------------------------- driver


def child(args):
    import torch  # noqa: F401  (thread limits must be set before the first matmul)

    torch.set_num_threads(args.threads)
    data = cached_data(args.n, args.seed, Path(args.cache))
    truth_file = Path(args.cache) / f"truth_n{args.n}_s{args.seed}_f{args.frac}.pkl"
    if truth_file.exists():  # the query process must not touch the embeddings (its RSS)
        truth = pickle.loads(truth_file.read_bytes())
    else:
        truth = exact_truth(np.asarray(data["X"]), data["Q"], args.frac)
        truth_file.write_bytes(pickle.dumps(truth))
    t = time.perf_counter()
    out = METHODS[args.child](data, truth, args)
    out["wall_s"] = time.perf_counter() - t
    Path(args.child_out).write_text(json.dumps(out, indent=1))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", default="numpy,store,plain")
    ap.add_argument("--frac", type=float, default=0.01, help="fraction of points a threshold query returns")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2, help="torch/numpy threads in each child")
    ap.add_argument("--oversampling", type=float, default=4.0)
    ap.add_argument("--cache", default=os.environ.get("LSVDB_BENCH_CACHE", "/tmp/lsvdb_bench_cache"))
    ap.add_argument("--workdir", default=None, help="where stores are built (default: system temp)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--reuse", action="append", default=[], help="JSON of an earlier run whose methods are merged in")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--store-dir", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--variant", default="default", help=argparse.SUPPRESS)
    ap.add_argument("--plot", action="store_true", help="only redraw bench/results/store_scaling.png")
    args = ap.parse_args(argv)
    if args.child:
        return child(args)
    if args.plot:
        print(plot())
        return

    out_path = Path(args.out or RESULTS / f"store_{args.n}.json")
    report = {"n": args.n, "dim": 512, "seed": args.seed, "frac": args.frac, "repeats": args.repeats,
              "threads": args.threads, "machine": {"cpus": os.cpu_count(), "load_avg_start": os.getloadavg()},
              "command": " ".join([os.path.relpath(sys.executable, ROOT)] + sys.argv), "methods": {}}
    for path in args.reuse:
        old = json.loads(Path(path).read_text())
        if old["n"] != args.n or old["seed"] != args.seed:
            raise SystemExit(f"--reuse {path}: it was run at n={old['n']} seed={old['seed']}, not n={args.n} seed={args.seed}")
        for name, res in old["methods"].items():
            res["reused_from"] = {"file": path, "command": old.get("command")}
            report["methods"][name] = res
    cached_data(args.n, args.seed, Path(args.cache))  # generate once, before the children
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads),
               OPENBLAS_NUM_THREADS=str(args.threads))
    for name in args.methods.split(","):
        method = name.split("#")[0]  # "store#2": the store method again (e.g. after plain, to bracket it)
        if method not in METHODS:
            raise SystemExit(f"--methods: unknown method {method!r}; known: {', '.join(METHODS)}")
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            frag = f.name
        cmd = [sys.executable, __file__, "--child", method, "--child-out", frag] + [
            a for a in (argv if argv is not None else sys.argv[1:])]
        print(f"[bench] {name} at n={args.n} ({time.strftime('%H:%M:%S')}) ...", flush=True)
        t = time.perf_counter()
        load_start = os.getloadavg()
        with _LoadSampler() as load:
            proc = subprocess.run(cmd, env=env)
        if proc.returncode != 0:
            report["methods"][name] = {"error": f"child exited {proc.returncode}"}
        else:
            report["methods"][name] = json.loads(Path(frag).read_text())
        report["methods"][name]["load_avg_before"] = load_start
        report["methods"][name]["load_avg_after"] = os.getloadavg()
        report["methods"][name]["load_1min_during"] = load.summary()
        report["methods"][name]["started"] = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(time.time() - (time.perf_counter() - t)))
        print(f"[bench] {name}: {time.perf_counter() - t:.0f} s  {json.dumps(report['methods'][name])[:400]}", flush=True)
        os.unlink(frag)
        report["comparison"] = compare(report["methods"])
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps(report, indent=1))
    print(f"[bench] {json.dumps(report['comparison'], indent=1)}")
    print(f"[bench] wrote {out_path}")


class _LoadSampler:
    """The machine's 1-minute load average every 5 s while a method's child runs."""

    def __enter__(self):
        import threading

        self.values, self._stop = [os.getloadavg()[0]], threading.Event()

        def run():
            while not self._stop.wait(5.0):
                self.values.append(os.getloadavg()[0])

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def summary(self) -> dict:
        v = np.asarray(self.values)
        return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max()), "samples": len(v)}


def compare(methods: dict) -> dict:
    """The issue's figures side by side: population time against plain HNSW's (measured in
    the same invocation, or merged in with --reuse, which the entry then says), and the
    threshold query against exact numpy and plain HNSW."""
    out = {}
    plain = methods.get("plain", {})
    for name, m in methods.items():
        if name.split("#")[0] != "store" or "population_s" not in m:
            continue
        row = {"population_s": m["population_s"], "population_cpu_s": m.get("population_cpu_s"),
               "peak_rss_build_gb": m.get("peak_rss_build_gb"), "threshold_p50_ms": m.get("threshold_p50_ms"),
               "threshold_recall_median": m.get("threshold_recall_median"),
               "threshold_recall_min": m.get("threshold_recall_min"),
               "load_1min_during": m.get("load_1min_during")}
        if "population_s" in plain:
            row["plain_population_s"] = plain["population_s"]
            row["population_fraction_of_plain"] = m["population_s"] / plain["population_s"]
            if plain.get("population_cpu_s") and m.get("population_cpu_s"):
                row["population_cpu_fraction_of_plain"] = m["population_cpu_s"] / plain["population_cpu_s"]
            row["plain_same_invocation"] = "reused_from" not in plain
            row["plain_load_1min_during"] = plain.get("load_1min_during")
        if "threshold_p50_ms" in methods.get("numpy", {}):
            row["numpy_threshold_p50_ms"] = methods["numpy"]["threshold_p50_ms"]
        if "threshold_p50_ms" in plain:
            row["plain_threshold_p50_ms"] = plain["threshold_p50_ms"]
            row["plain_threshold_recall_median"] = plain.get("threshold_recall_median")
        out[name] = row
    return out


if __name__ == "__main__":
    main()
