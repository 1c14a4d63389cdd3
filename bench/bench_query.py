"""End-to-end query latency on this machine, side by side with exact search (issue 6).

1. In process, at 100k and 1M Gaussians: the whole `Scene.answer` path (store search,
   then localize's clustering into objects, then the objects' descriptions) for text-like
   queries that match about 10k Gaussians each; p50 and p99 over every query and round.
   Beside it, in the same process and interleaved query by query, the baseline: the same
   `Scene` with its store swapped for an exact numpy float32 scan (X @ q >= threshold), so
   that localization and everything after it are the same code. Text embedding is left out
   of both (the run's encoder is a lookup table of the query vectors) and measured apart:
   CLIP ViT-B-16's text tower (random weights; the architecture is what costs) and the
   project's tiny model.
2. Over HTTP: `lsvdb serve RUN` in its own process on 127.0.0.1, then 1 client and then
   8 concurrent clients, each sending its next request when the last one is answered, for
   a bounded time; p50, p99 and failed requests. Every request has its own threshold (a
   few 1e-7 apart), so the service's memory of answers never answers one. The clients are
   a bare asyncio HTTP/1.1 keep-alive loop in this process (their CPU per request is
   recorded beside the service's: they share its cores). Each setting of the service
   (--batch: shared searches; --localize-processes: clustering in worker processes) gets
   its own service process, in turn.

Data: bench/bench_store.py's synthetic lifted embeddings (512-d mixtures of mask vectors,
its text-like queries), with positions from bench/bench_viewer_latency.py's object layout
(each Gaussian near the object its embedding is closest to). Each size becomes a real run
folder (scene.ply, store/, text_table.npz, lsvdb_run.json), built once in a child process
(its peak RSS is recorded) and reused: --runs-dir (default /tmp/lsvdb_query_bench).

    .venv/bin/python bench/bench_query.py                       # 100k and 1M, ~15 min the first time
    .venv/bin/python bench/bench_query.py --sizes 100000 --http-seconds 10
    .venv/bin/python bench/bench_query.py --plot                # redraw bench/results/query.png

Writes bench/results/query.json and query.png. The machine is shared: the load average is
recorded around each part, and the comparisons that matter are ratios within one run.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import hashlib
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
RESULTS = ROOT / "bench" / "results"
PHRASE = "query {}"


def cpu_name() -> str:
    """The CPU's model name: timings of different sessions compare only on the same one."""
    try:
        return next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                    if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor()


def pct(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else float("nan")


def peak_rss_gb() -> float:
    import bench_store

    return bench_store.peak_rss_gb()


# ----------------------------------------------------------------------------- the run folders


def run_path(runs_dir: Path, n: int, seed: int) -> Path:
    return runs_dir / f"mixture_n{n}_s{seed}"


def build_run(n: int, seed: int, cache: Path, run: Path) -> dict:
    """A mapped run folder of bench_store's n synthetic embeddings (child process)."""
    import bench_store
    import torch
    from bench_viewer_latency import object_layout

    from lang_splat_vdb.gaussians import Gaussians
    from lang_splat_vdb.query import LookupTextEncoder
    from lang_splat_vdb.scene import RUN_FILE, RUN_FORMAT, RUN_VERSION
    from lang_splat_vdb.store import Provenance, StoreConfig, open_store

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    data = bench_store.cached_data(n, seed, cache)
    X, Q = data["X"], np.asarray(data["Q"], np.float32)
    data_s = time.perf_counter() - t0
    run.mkdir(parents=True, exist_ok=True)
    (run / RUN_FILE).unlink(missing_ok=True)  # written last: until then the folder is unfinished
    t0 = time.perf_counter()
    xyz = object_layout(X, X.shape[1], seed)
    g = torch.Generator().manual_seed(seed)
    gaussians = Gaussians.from_rgb(
        means=torch.from_numpy(xyz), quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        scales=torch.full((n, 3), 0.012), opacities=torch.full((n,), 0.8), rgb=torch.from_numpy(data["rgb"]),
    )  # fmt: skip
    ply = gaussians.write_ply(run / "scene.ply")
    del gaussians
    sha = hashlib.sha256(ply.read_bytes()).hexdigest()
    name = f"bench-queries/{X.shape[1]}"
    LookupTextEncoder([PHRASE.format(i) for i in range(len(Q))], Q, model_name="bench-queries").save(run / "text_table.npz")
    layout_s = time.perf_counter() - t0
    prov = Provenance(checkpoint_sha256=sha, encoder_name=name, encoder_dim=int(X.shape[1]), frame="capture")
    cfg = StoreConfig(path=run / "store", progress=True)
    t0 = time.perf_counter()
    store = open_store(cfg, prov)
    try:
        store.populate(X, xyz=xyz, rgb=data["rgb"], weight_sum=data["weight_sum"], n_obs=np.maximum(data["n_obs"], 1),
                       level=0, overwrite=True)
    finally:
        store.close()
    store_s = time.perf_counter() - t0
    info = {
        "format": RUN_FORMAT, "version": RUN_VERSION, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "scene": {"kind": "ply", "path": "scene.ply", "n_gaussians": n, "sha256": sha},
        "frames": {"model": "capture", "model_to_capture": np.eye(4).tolist(), "capture_to_training": None},
        "dataset": None,
        "encoder": {"kind": "lookup", "path": "text_table.npz", "embed_dim": int(X.shape[1]), "name": name},
        "store": {"backend": "edge", "path": "store", "url": None, "collection": "gaussians", "index": "auto"},
        "provenance": dataclasses.asdict(prov),
        "n_embedded": n, "embedded_ids": None,
        "mapping": {"semantics": "bench_store.mixture_embeddings", "n": n, "seed": seed},
        "query": {"cosine_threshold": None},
    }  # fmt: skip
    out = {"n": n, "data_s": data_s, "layout_and_ply_s": layout_s, "store_population_s": store_s,
           "peak_rss_gb": peak_rss_gb(), "load_avg_end": list(os.getloadavg())}
    (run / "bench_build.json").write_text(json.dumps(out, indent=1))
    (run / RUN_FILE).write_text(json.dumps(info, indent=2))
    return out


def ensure_run(n: int, args) -> tuple[Path, dict]:
    """The run folder of size n, built in a child process if missing (its RSS is its own)."""
    run = run_path(Path(args.runs_dir), n, args.seed)
    if not (run / "lsvdb_run.json").is_file():
        print(f"[bench] building the run of {n:,} Gaussians in {run} (once) ...", flush=True)
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        subprocess.run([sys.executable, __file__, "--child-build", str(n), "--seed", str(args.seed), "--cache",
                        args.cache, "--runs-dir", args.runs_dir], check=True, env=env)
    return run, json.loads((run / "bench_build.json").read_text())


def query_thresholds(X, Q, target: int, chunk: int = 131072) -> tuple[np.ndarray, np.ndarray]:
    """Per query: the cosine of its target-th best Gaussian (exact), and the scores' shape."""
    n = X.shape[0]
    S = np.empty((n, Q.shape[0]), np.float32)
    for s in range(0, n, chunk):
        S[s : s + chunk] = np.asarray(X[s : s + chunk]) @ Q.T
    k = min(target, n)
    return np.partition(S, n - k, axis=0)[n - k], S.max(axis=0)


# ----------------------------------------------------------------------------- in process


class ExactNumpyStore:
    """The baseline: every embedding in RAM (float32), each query a full matrix-vector
    product and a comparison. Only what Scene.answer uses of a store (search, count)."""

    def __init__(self, X: np.ndarray, n_obs: np.ndarray):
        self.X = np.ascontiguousarray(X, dtype=np.float32)
        self.n_obs = np.asarray(n_obs)

    def search(self, queries, *, threshold=None, limit=None, filter=None, with_payload=False):
        from lang_splat_vdb.store import Hits

        Q = np.atleast_2d(np.asarray(queries, np.float32))
        Q = Q / np.linalg.norm(Q, axis=1, keepdims=True)
        thr = [threshold] * len(Q) if threshold is None or np.isscalar(threshold) else list(threshold)
        lim = [limit] * len(Q) if limit is None or np.isscalar(limit) else list(limit)
        out = []
        for q, t, l in zip(Q, thr, lim):
            s = self.X @ q
            ok = s >= (-np.inf if t is None else t)
            if filter is not None and filter.min_n_obs is not None:
                ok &= self.n_obs >= filter.min_n_obs
            ids = np.flatnonzero(ok)
            order = np.argsort(-s[ids], kind="stable")
            if l is not None:
                order = order[:l]
            out.append(Hits(ids[order], s[ids[order]]))
        return out

    def count(self) -> int:
        return len(self.X)

    def close(self) -> None:
        pass


def bench_in_process(n: int, run: Path, args) -> dict:
    import bench_store

    from lang_splat_vdb.scene import Scene

    data = bench_store.cached_data(n, args.seed, Path(args.cache))
    Q = np.asarray(data["Q"], np.float32)[: args.queries]
    thresholds, best = query_thresholds(data["X"], Q, args.matches)
    t0 = time.perf_counter()
    scene = Scene.open(run, read_only=False)
    scene.warm_up()
    open_s = time.perf_counter() - t0
    exact = Scene(scene.run_dir, scene.info, scene.gaussians, ExactNumpyStore(data["X"], np.maximum(data["n_obs"], 1)),
                  scene.embedder)
    phrases = [PHRASE.format(i) for i in range(len(Q))]
    from lang_splat_vdb.store import IvfIndex

    scan_fraction = IvfIndex.full_scan_fraction
    # "store_gather": the same store with its full scan switched off (the IVF always gathers
    # its candidate rows), the read path before the scan existed.
    contenders = [("store", scene, scan_fraction), ("exact", exact, scan_fraction)]
    if args.compare_gather:
        contenders.insert(1, ("store_gather", scene, np.inf))
    for i in range(len(Q)):  # warm every path (pages of the index and of X)
        for _, sc, frac in contenders:
            IvfIndex.full_scan_fraction = frac
            sc.answer(phrases[i], float(thresholds[i]))
    load0 = list(os.getloadavg())
    rows = {name: [] for name, _, _ in contenders}
    agree = []
    for r in range(args.rounds):
        for i in range(len(Q)):
            pair = {}
            k = (r + i) % len(contenders)
            for name, sc, frac in contenders[k:] + contenders[:k]:
                IvfIndex.full_scan_fraction = frac
                t, c = time.perf_counter(), time.process_time()
                ans = sc.answer(phrases[i], float(thresholds[i]))
                wall, cpu = 1e3 * (time.perf_counter() - t), 1e3 * (time.process_time() - c)
                tm = ans.timings_ms
                rows[name].append({"wall_ms": wall, "no_text_ms": wall - tm["text_embedding"], "cpu_ms": cpu, **tm,
                                   "matches": int(sum(len(v[0]) for v in ans.matches.values())),
                                   "objects": len(ans.objects)})
                pair[name] = ans
            if r == 0:
                a, b = pair["store"].matches[phrases[i]][0], pair["exact"].matches[phrases[i]][0]
                # Beyond the store's bfloat16 rounding of the residuals (~1e-3): misses that are not
                # a rounding of the threshold but the index's.
                clear = b[pair["exact"].matches[phrases[i]][1] >= thresholds[i] + 2e-3]
                agree.append({"recall": float(np.isin(b, a).mean()) if len(b) else 1.0,
                              "recall_clear": float(np.isin(clear, a).mean()) if len(clear) else 1.0,
                              "objects_store": len(pair["store"].objects), "objects_exact": len(pair["exact"].objects),
                              "best_centroid_gap": float(np.linalg.norm(pair["store"].objects[0].centroid
                                                                        - pair["exact"].objects[0].centroid))
                              if pair["store"].objects and pair["exact"].objects else None})
    out = {"n": n, "queries": len(Q), "rounds": args.rounds, "open_s": open_s, "load_avg_start": load0,
           "load_avg_end": list(os.getloadavg()), "best_cosine_median": float(np.median(best)),
           "threshold_median": float(np.median(thresholds))}
    for name, rs in rows.items():
        out[name] = {
            "matches_median": int(statistics.median(x["matches"] for x in rs)),
            "objects_median": int(statistics.median(x["objects"] for x in rs)),
            **{f"{k}_p50": pct([x[k] for x in rs], 50) for k in ("no_text_ms", "search", "localize", "text_embedding",
                                                                  "cpu_ms")},
            **{f"{k}_p99": pct([x[k] for x in rs], 99) for k in ("no_text_ms", "search", "localize")},
            "no_text_ms_all": [round(x["no_text_ms"], 3) for x in rs],
        }
    IvfIndex.full_scan_fraction = scan_fraction
    out["full_scan_fraction"] = scan_fraction
    out["ratio_p50_exact_over_store"] = out["exact"]["no_text_ms_p50"] / out["store"]["no_text_ms_p50"]
    if "store_gather" in out:
        out["ratio_p50_gather_over_store"] = out["store_gather"]["no_text_ms_p50"] / out["store"]["no_text_ms_p50"]
    out["agreement"] = {"recall_median": float(np.median([a["recall"] for a in agree])),
                        "recall_min": float(np.min([a["recall"] for a in agree])),
                        "recall_clear_min": float(np.min([a["recall_clear"] for a in agree])),
                        "best_centroid_gap_max_m": max((a["best_centroid_gap"] or 0.0) for a in agree),
                        "same_object_count": int(sum(a["objects_store"] == a["objects_exact"] for a in agree)),
                        "of": len(agree)}
    s, e = out["store"], out["exact"]
    print(f"  n={n:,}: ~{s['matches_median']:,} matches, {s['objects_median']} objects; Scene.answer without text: "
          f"store p50 {s['no_text_ms_p50']:.1f} ms (search {s['search_p50']:.1f} + localize {s['localize_p50']:.1f}), "
          f"p99 {s['no_text_ms_p99']:.1f}; exact numpy p50 {e['no_text_ms_p50']:.1f} (search {e['search_p50']:.1f}), "
          f"p99 {e['no_text_ms_p99']:.1f}; process CPU p50 {s['cpu_ms_p50']:.1f} vs {e['cpu_ms_p50']:.1f} ms; recall "
          f"{out['agreement']['recall_median']:.4f} (min {out['agreement']['recall_min']:.4f}; of matches 2e-3 clear of "
          f"the threshold, min {out['agreement']['recall_clear_min']:.4f}); load {load0[0]:.1f}", flush=True)
    if "store_gather" in out:
        g = out["store_gather"]
        print(f"    store without the full scan (always gathering): p50 {g['no_text_ms_p50']:.1f} ms (search "
              f"{g['search_p50']:.1f}), p99 {g['no_text_ms_p99']:.1f}; gather / store p50 "
              f"{out['ratio_p50_gather_over_store']:.2f}", flush=True)
    exact.store = None
    scene.close()
    return out


def candidate_fraction(ivf, q, t: float, margin: float) -> float:
    """Share of the index's rows that the IVF bound leaves to score for threshold t (as
    IvfIndex._above counts them, before merging runs)."""
    ub = ivf.centroids @ q + margin * ivf.radius + 4e-3
    cl = np.flatnonzero(ub >= t)
    need = (t - ivf.centroids[cl] @ q) / margin
    rows = 0
    for c, nd in zip(cl, need):  # norms decrease within a cluster
        seg = ivf.norms[ivf.offsets[c]:ivf.offsets[c + 1]]
        rows += int(np.searchsorted(-seg, -nd, side="right"))
    return rows / ivf.n


def bench_crossover(n: int, run: Path, args) -> dict:
    """Where a full scan of the IVF's rows in order beats gathering the candidate rows:
    threshold searches matching 1k .. 30% of the Gaussians, each timed both ways
    (IvfIndex.full_scan_fraction forced to 0 and to infinity), interleaved, with the
    Scene's filter (n_obs >= 1). The time ratio is reported against the candidate share."""
    import bench_store

    from lang_splat_vdb.store import IvfIndex, StoreFilter

    data = bench_store.cached_data(n, args.seed, Path(args.cache))
    Q = np.asarray(data["Q"], np.float32)[: args.crossover_queries]
    Q = Q / np.linalg.norm(Q, axis=1, keepdims=True)
    targets = [k for k in (1_000, 1_500, 2_000, 3_000, 5_000, 10_000, 30_000, 100_000, 300_000) if k <= 0.3 * n]
    thr = {k: query_thresholds(data["X"], Q, k)[0] for k in targets}
    del data
    ivf = IvfIndex(run / "store" / "ivf")
    margin, filt = float(ivf.meta["margin"]), StoreFilter(min_n_obs=1)
    load0 = list(os.getloadavg())
    points = []
    for k in targets:
        for j in range(len(Q)):
            t = float(thr[k][j])
            ms = {"gather": [], "scan": []}
            for rep in range(args.crossover_repeats + 1):
                for way in (("gather", "scan") if (rep + j) % 2 == 0 else ("scan", "gather")):
                    ivf.full_scan_fraction = np.inf if way == "gather" else 0.0
                    t0 = time.perf_counter()
                    (rows, _), = ivf.search(Q[j:j + 1], [t], [None], filt, margin)
                    if rep:  # the first round warms the pages
                        ms[way].append(1e3 * (time.perf_counter() - t0))
            points.append({"matches_target": k, "matches": len(rows), "candidates": candidate_fraction(ivf, Q[j], t, margin),
                           "gather_ms": float(np.median(ms["gather"])), "scan_ms": float(np.median(ms["scan"]))})
    ivf.full_scan_fraction = IvfIndex.full_scan_fraction
    by_target = []
    for k in targets:
        ps = [p for p in points if p["matches_target"] == k]
        by_target.append({"matches_target": k, "candidates_median": float(np.median([p["candidates"] for p in ps])),
                          "gather_ms_p50": float(np.median([p["gather_ms"] for p in ps])),
                          "scan_ms_p50": float(np.median([p["scan_ms"] for p in ps])),
                          "gather_over_scan_p50": float(np.median([p["gather_ms"] / p["scan_ms"] for p in ps]))})
        b = by_target[-1]
        print(f"  crossover n={n:,}, ~{k:,} matches: candidates {b['candidates_median']:.3f} of the rows, gather "
              f"{b['gather_ms_p50']:.1f} ms, full scan {b['scan_ms_p50']:.1f} ms (ratio {b['gather_over_scan_p50']:.2f})",
              flush=True)
    # The share of candidate rows above which scanning wins: the first match count whose
    # median ratio passes 1, interpolated between it and the one before on the candidates.
    cross = None
    for a, b in zip(by_target, by_target[1:]):
        if a["gather_over_scan_p50"] < 1 <= b["gather_over_scan_p50"]:
            w = (1 - a["gather_over_scan_p50"]) / (b["gather_over_scan_p50"] - a["gather_over_scan_p50"])
            cross = a["candidates_median"] + w * (b["candidates_median"] - a["candidates_median"])
            break
    print(f"  crossover n={n:,}: scanning wins above ~{cross:.2f} of the rows" if cross is not None else
          f"  crossover n={n:,}: no crossing within the match counts tried", flush=True)
    return {"n": n, "margin": margin, "chosen_full_scan_fraction": IvfIndex.full_scan_fraction, "crossover": cross,
            "by_target": by_target,
            "points": points, "load_avg_start": load0, "load_avg_end": list(os.getloadavg())}


def relevancy_by_intersection(store, q, N, threshold: float, temperature: float, filt):
    """The relevancy search before `store.score` was used (the baseline): one threshold
    search per negative n along q - n, the matches being the Gaussians every search found,
    with their relevancy from the searches' own scores. Returns (ids, relevancy)."""
    margin = np.log(threshold / (1 - threshold)) / temperature
    D = q[None] - N
    norms = np.linalg.norm(D, axis=1)
    hits = store.search(D / norms[:, None], threshold=[float(np.clip(margin / v, -1, 1)) for v in norms], filter=filt)
    ids, m = np.asarray(hits[0].ids, np.int64), np.asarray(hits[0].scores, np.float64) * norms[0]
    order = np.argsort(ids, kind="stable")
    ids, m = ids[order], m[order]
    for h, v in zip(hits[1:], norms[1:]):
        ids, a, b = np.intersect1d(ids, np.asarray(h.ids, np.int64), assume_unique=True, return_indices=True)
        m = np.minimum(m[a], np.asarray(h.scores, np.float64)[b] * v)
    rel = 1 / (1 + np.exp(-temperature * m))
    keep = rel >= threshold
    return ids[keep], rel[keep]


def bench_relevancy(n: int, run: Path, args) -> dict:
    """LERF relevancy mode, the store search alone (no clustering): `search_text` (one
    search along q minus the closest negative, then `store.score` of its candidates against
    the query and every negative) against the baseline `relevancy_by_intersection` (one
    search per negative), interleaved, at relevancy thresholds 0.5 (the default) and 0.6.
    The negatives are the last 4 of bench_store's 20 text-like queries (phrases of other
    objects: a generic "object" would be the text direction alone, which these synthetic
    embeddings all lean to, so nothing would pass 0.5); the queries are the first ones.
    About 4% of the Gaussians reach 0.5."""
    import bench_store

    from lang_splat_vdb.query import RELEVANCY_TEMPERATURE, LookupTextEncoder, TextEmbedder, search_text
    from lang_splat_vdb.scene import Scene
    from lang_splat_vdb.store import StoreFilter

    data = bench_store.cached_data(n, args.seed, Path(args.cache))
    N = np.asarray(data["Q"], np.float32)[-4:]
    Q = np.asarray(data["Q"], np.float32)[: min(args.relevancy_queries, len(data["Q"]) - 4)]
    del data
    neg_names = [f"negative {k}" for k in range(len(N))]
    phrases = [PHRASE.format(i) for i in range(len(Q))]
    embedder = TextEmbedder(LookupTextEncoder(phrases + neg_names, np.concatenate([Q, N]), model_name="bench"))
    scene = Scene.open(run, read_only=False)
    store, filt = scene.store, StoreFilter(min_n_obs=1)
    out = {"n": n, "queries": len(Q), "rounds": args.relevancy_rounds, "load_avg_start": list(os.getloadavg()),
           "by_threshold": []}
    for r in args.relevancy_thresholds:
        ms = {"score": [], "intersection": []}
        matches, agree = [], []
        for rnd in range(args.relevancy_rounds + 1):
            for i in range(len(Q)):
                got = {}
                for way in (("score", "intersection") if (rnd + i) % 2 == 0 else ("intersection", "score")):
                    t = time.perf_counter()
                    if way == "score":
                        m = search_text(store, embedder, phrases[i], mode="relevancy", threshold=r, negatives=neg_names,
                                        filter=filt).matches[0]
                        got[way] = m.ids
                    else:
                        got[way] = relevancy_by_intersection(store, Q[i] / np.linalg.norm(Q[i]), N, r,
                                                             RELEVANCY_TEMPERATURE, filt)[0]
                    if rnd:  # round 0 warms the pages
                        ms[way].append(1e3 * (time.perf_counter() - t))
                if rnd == 1:
                    a, b = set(got["score"].tolist()), set(got["intersection"].tolist())
                    matches.append(len(a))
                    agree.append(len(a & b) / max(len(a | b), 1))
        row = {"threshold": r, "matches_median": int(np.median(matches)), "same_matches_min": float(np.min(agree)),
               **{f"{w}_ms_p50": pct(v, 50) for w, v in ms.items()}, **{f"{w}_ms_p99": pct(v, 99) for w, v in ms.items()}}
        row["ratio_p50_intersection_over_score"] = row["intersection_ms_p50"] / row["score_ms_p50"]
        out["by_threshold"].append(row)
        print(f"  relevancy n={n:,}, threshold {r}: ~{row['matches_median']:,} matches; search + score p50 "
              f"{row['score_ms_p50']:.1f} ms (p99 {row['score_ms_p99']:.1f}), one search per negative p50 "
              f"{row['intersection_ms_p50']:.1f} ms (p99 {row['intersection_ms_p99']:.1f}); ratio "
              f"{row['ratio_p50_intersection_over_score']:.2f}; same matches (Jaccard) >= {row['same_matches_min']:.4f}",
              flush=True)
    out["load_avg_end"] = list(os.getloadavg())
    scene.close()
    return out


def bench_text(args) -> dict:
    """Text embedding alone: one new phrase at a time through TextEmbedder (its cache off)."""
    import torch

    from lang_splat_vdb.encode import OpenCLIPEncoderConfig, tiny_clip_config
    from lang_splat_vdb.query import TextEmbedder

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as `lsvdb serve` runs it
    out = {}
    for name, cfg in (("ViT-B-16 (random weights)", OpenCLIPEncoderConfig(model_name="ViT-B-16", pretrained=None,
                                                                           device="cpu")),
                      ("LSVDB-Tiny", tiny_clip_config(device="cpu"))):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            enc = TextEmbedder(cfg.setup(), cache_size=0)
        enc(["warm up"])
        ms = []
        for i in range(args.text_repeats):
            t = time.perf_counter()
            enc([f"a photo of a thing number {i}"])
            ms.append(1e3 * (time.perf_counter() - t))
        out[name] = {"p50_ms": pct(ms, 50), "p99_ms": pct(ms, 99), "ms": ms, "torch_threads": torch.get_num_threads()}
        print(f"  text embedding, {name}: p50 {out[name]['p50_ms']:.1f} ms", flush=True)
    torch.set_num_threads(threads)
    return out


# ----------------------------------------------------------------------------- HTTP


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a process and its live child processes (`serve --workers
    N`) have used, all their threads, from /proc."""
    total, parents = 0.0, {pid}
    for entry in [pid] + [int(p) for p in os.listdir("/proc") if p.isdigit() and int(p) != pid]:
        try:
            fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # gone meanwhile
            continue
        if entry == pid or int(fields[1]) in parents:
            parents.add(entry)
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_service(run: Path, port: int, extra: list[str], batch: bool, localize_processes: bool):
    """`lsvdb serve RUN` with shared searches on or off and clustering in worker processes
    (one per core, the default) or in the request threads."""
    import httpx

    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               LSVDB_SERVE_BATCH="1" if batch else "0")
    env.pop("LSVDB_SERVE_LOCALIZE_PROCESSES", None)
    if not localize_processes:
        env["LSVDB_SERVE_LOCALIZE_PROCESSES"] = "0"
    proc = subprocess.Popen([sys.executable, "-m", "lang_splat_vdb.cli", "serve", str(run), "--port", str(port),
                             "--log-level", "warning", *extra], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    deadline = time.time() + 600
    while True:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).status_code == 200:
                return proc
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.time() > deadline:
            out = proc.stdout.read().decode(errors="replace") if proc.poll() is not None else ""
            proc.kill()
            raise RuntimeError(f"lsvdb serve did not come up (exit {proc.poll()}): {out[-2000:]}")
        time.sleep(0.5)


async def _post(reader, writer, head: bytes, body: bytes) -> tuple[int, bytes]:
    """One POST on a kept-alive HTTP/1.1 connection: (status, body). The service always
    answers with a Content-Length (uvicorn, whole bodies), which is all this reads."""
    writer.write(head + str(len(body)).encode() + b"\r\n\r\n" + body)
    lines = (await reader.readuntil(b"\r\n\r\n")).split(b"\r\n")
    status = int(lines[0].split(b" ", 2)[1])
    length = next((int(v) for k, _, v in (ln.partition(b":") for ln in lines[1:]) if k.strip().lower() == b"content-length"),
                  None)
    if length is None:
        raise ConnectionError(f"answer without a Content-Length: {lines[:6]}")
    return status, await reader.readexactly(length)


async def _load(url: str, clients: int, seconds: float, thresholds, counter: list) -> dict:
    """`clients` closed-loop clients for `seconds`, one kept-alive connection each:
    latencies of answered requests, failures.

    A bare asyncio HTTP/1.1 client (request line, headers, Content-Length body), not httpx:
    the clients run on the same 2 cores as the service, and httpx's ~1.5-1.9 ms of CPU a
    request was CPU taken from the service."""
    host, port = url.split("//", 1)[1].rsplit(":", 1)
    head = f"POST /query HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\nContent-Length: ".encode()
    lat, server, failures, errors = [], [], 0, []
    stop = time.perf_counter() + seconds

    async def client(c: int):
        nonlocal failures
        reader = writer = None
        while time.perf_counter() < stop:
            k = counter[0]
            counter[0] += 1
            i = k % len(thresholds)
            # A threshold of its own per request (1e-7 apart): never answered from memory.
            body = json.dumps({"text": PHRASE.format(i), "threshold": float(thresholds[i]) - 1e-7 * (k // len(thresholds))})
            t = time.perf_counter()
            try:
                if writer is None:
                    reader, writer = await asyncio.open_connection(host, int(port))
                status, answer = await asyncio.wait_for(_post(reader, writer, head, body.encode()), 60)
                ms = 1e3 * (time.perf_counter() - t)
                if status == 200:
                    lat.append(ms)
                    server.append(json.loads(answer)["timings_ms"])
                else:
                    failures += 1
                    errors.append(f"{status}: {answer[:200].decode(errors='replace')}")
            except (OSError, asyncio.IncompleteReadError, asyncio.TimeoutError, ValueError) as e:
                failures += 1
                errors.append(repr(e)[:200])
                if writer is not None:
                    writer.close()
                reader = writer = None
        if writer is not None:
            writer.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(client(c) for c in range(clients)))
    wall = time.perf_counter() - t0
    return {"clients": clients, "seconds": wall, "requests": len(lat) + failures, "failed": failures,
            "errors": errors[:5], "throughput_rps": len(lat) / wall, "p50_ms": pct(lat, 50), "p90_ms": pct(lat, 90),
            "p99_ms": pct(lat, 99), "max_ms": max(lat) if lat else float("nan"),
            "server_search_p50_ms": pct([s["search"] for s in server], 50),
            "server_localize_p50_ms": pct([s["localize"] for s in server], 50),
            "server_total_p50_ms": pct([s["total"] for s in server], 50),
            "server_total_p99_ms": pct([s["total"] for s in server], 99),
            "ms": [round(v, 2) for v in lat]}


def _setting_name(setting) -> str:
    batch, procs = setting
    return f"shared searches {'on' if batch else 'off'}, clustering in {'processes' if procs else 'threads'}"


def bench_http(n: int, run: Path, args) -> list[dict]:
    """Services in each setting (shared searches on / off, clustering in worker processes
    or in the request threads), started in turn --http-repeats times (the machine's load
    drifts: alternating spreads it over all), each through the client phases; latencies
    pooled per setting and client count."""
    import bench_store
    import httpx

    data = bench_store.cached_data(n, args.seed, Path(args.cache))
    Q = np.asarray(data["Q"], np.float32)[: args.queries]
    thresholds, _ = query_thresholds(data["X"], Q, args.matches)
    del data
    pooled: dict[tuple, list] = {}
    starts: dict[bool, list] = {}
    counter = [0]
    for rep in range(args.http_repeats):
        for setting in args.settings:
            batch, procs = setting
            port = free_port()
            t0 = time.perf_counter()
            proc = start_service(run, port, args.serve_args.split() if args.serve_args else [], batch, procs)
            starts.setdefault(setting, []).append(time.perf_counter() - t0)
            try:
                url = f"http://127.0.0.1:{port}"
                asyncio.run(_load(url, 1, 2.0, thresholds, counter))  # warm-up
                for clients in args.clients:
                    before = httpx.get(url + "/health").json()
                    load0 = list(os.getloadavg())
                    # Where the machine's time goes: the service's CPU and this process's (the
                    # clients'), per answered request, beside the wall time of the phase.
                    srv0, cli0 = cpu_seconds(proc.pid), time.process_time()
                    ph = asyncio.run(_load(url, clients, args.http_seconds, thresholds, counter))
                    srv1, cli1 = cpu_seconds(proc.pid), time.process_time()
                    after = httpx.get(url + "/health").json()
                    ph["load_avg_start"], ph["load_avg_end"] = load0, list(os.getloadavg())
                    done = max(ph["requests"] - ph["failed"], 1)
                    ph["server_cpu_ms_per_request"] = 1e3 * (srv1 - srv0) / done
                    ph["client_cpu_ms_per_request"] = 1e3 * (cli1 - cli0) / done
                    ph["server_cores_busy"] = (srv1 - srv0) / ph["seconds"]
                    ph["client_cores_busy"] = (cli1 - cli0) / ph["seconds"]
                    calls = after["search_calls"] - before["search_calls"]
                    ph["store_calls_per_search"] = (after["store_search_calls"] - before["store_search_calls"]) / calls \
                        if calls and batch else 1.0
                    ph["share_clustered_in_processes"] = (after.get("clusterings_in_processes", 0)
                                                          - before.get("clusterings_in_processes", 0)) / done
                    ph["repeat"] = rep
                    pooled.setdefault((setting, clients), []).append(ph)
                    print(f"  HTTP n={n:,}, {_setting_name(setting)}, {clients} client(s), "
                          f"{ph['seconds']:.0f} s: {ph['requests']} requests, {ph['failed']} failed, p50 "
                          f"{ph['p50_ms']:.1f} ms, p99 {ph['p99_ms']:.1f} ms, {ph['throughput_rps']:.1f} req/s (server: "
                          f"search {ph['server_search_p50_ms']:.1f}, localize {ph['server_localize_p50_ms']:.1f}; store "
                          f"calls per search {ph['store_calls_per_search']:.2f}, clustered in processes "
                          f"{ph['share_clustered_in_processes']:.2f}); CPU per request: service "
                          f"{ph['server_cpu_ms_per_request']:.1f} ms, clients {ph['client_cpu_ms_per_request']:.1f} ms "
                          f"({ph['server_cores_busy']:.2f} + {ph['client_cores_busy']:.2f} cores busy); load {load0[0]:.1f}",
                          flush=True)
            finally:
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    out = []
    for setting in args.settings:
        batch, procs = setting
        res = {"n": n, "batch_searches": batch, "localize_processes": procs, "service_start_s": starts[setting],
               "serve_args": args.serve_args,
               "repeats": args.http_repeats, "phases": []}
        for clients in args.clients:
            runs = pooled[(setting, clients)]
            ms = [v for r in runs for v in r["ms"]]
            secs = sum(r["seconds"] for r in runs)
            res["phases"].append({
                "clients": clients, "seconds": secs, "requests": sum(r["requests"] for r in runs),
                "failed": sum(r["failed"] for r in runs), "errors": [e for r in runs for e in r["errors"]][:5],
                "throughput_rps": len(ms) / secs, "p50_ms": pct(ms, 50), "p90_ms": pct(ms, 90), "p99_ms": pct(ms, 99),
                "max_ms": max(ms) if ms else float("nan"),
                "store_calls_per_search": float(np.mean([r["store_calls_per_search"] for r in runs])),
                **{k: float(np.mean([r[k] for r in runs])) for k in ("server_cpu_ms_per_request",
                   "client_cpu_ms_per_request", "server_cores_busy", "client_cores_busy")},
                "load_avg_start": [r["load_avg_start"] for r in runs], "runs": [
                    {k: v for k, v in r.items() if k != "ms"} for r in runs], "ms": ms,
            })  # fmt: skip
        one = next((p for p in res["phases"] if p["clients"] == 1), None)
        for p in res["phases"]:
            if one is not None and p["clients"] > 1:
                p["p99_over_single_p50"] = p["p99_ms"] / one["p50_ms"]
                p["p50_over_single_p50"] = p["p50_ms"] / one["p50_ms"]
        out.append(res)
        for p in res["phases"]:
            print(f"  pooled n={n:,}, {_setting_name(setting)}, {p['clients']} client(s): "
                  f"{p['requests']} requests, {p['failed']} failed, p50 {p['p50_ms']:.1f}, p99 {p['p99_ms']:.1f} ms, "
                  f"{p['throughput_rps']:.1f} req/s" + (f", p99 / p50(1 client) {p['p99_over_single_p50']:.1f}"
                                                       if "p99_over_single_p50" in p else ""), flush=True)
    return out


# ----------------------------------------------------------------------------- plot


def plot(result: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    sizes = [r["n"] for r in result.get("in_process", [])]
    for j, (name, label) in enumerate((("store", "Scene.answer, store (Qdrant Edge + IVF)"),
                                       ("exact", "Scene.answer, exact numpy search"))):
        rs = result.get("in_process", [])
        x = np.arange(len(rs)) + (j - 0.5) * 0.35
        p50 = [r[name]["no_text_ms_p50"] for r in rs]
        p99 = [r[name]["no_text_ms_p99"] for r in rs]
        search = [r[name]["search_p50"] for r in rs]
        ax1.bar(x, p50, 0.35, color=f"C{j}", alpha=0.85, label=f"{label}: p50")
        ax1.bar(x, search, 0.35, color="none", edgecolor="k", hatch="//", lw=0.5)
        ax1.scatter(x, p99, color=f"C{j}", marker="_", s=300, zorder=3)
    ax1.axhline(30, color="grey", ls=":", lw=1)
    ax1.set_xticks(range(len(sizes)), [f"{n:,}" for n in sizes])
    ax1.set(yscale="log", xlabel="Gaussians (512-d)", ylabel="ms",
            title="query -> objects, ~10k matches, text excluded\n(hatched: search part; dash: p99; dotted: 30 ms)")
    ax1.legend(fontsize=7)
    for k, h in enumerate(result.get("http", [])):
        for p in h["phases"]:
            ms = np.sort(p["ms"])
            ax2.plot(ms, np.linspace(0, 1, len(ms)), color=f"C{2 + k}", ls="-" if p["clients"] == 1 else "--", lw=1,
                     label=f"n={h['n']:,}, {_setting_name((h.get('batch_searches'), h.get('localize_processes', False)))}, "
                           f"{p['clients']} client(s): p50 {p['p50_ms']:.0f}, p99 {p['p99_ms']:.0f} ms")
    ax2.set(xscale="log", xlabel="ms per POST /query", ylabel="fraction of requests",
            title="lsvdb serve under load (closed-loop clients)")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=7)
    fig.suptitle(f"lang-splat-vdb query latency, shared {os.cpu_count()}-core CPU "
                 f"(1-min load average {result.get('load_avg_start', [0])[0]:.1f} at the start, "
                 f"{result.get('load_avg_end', [0])[0]:.1f} at the end)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- main


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="100000,1000000", help="Gaussians per run (comma-separated)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--matches", type=int, default=10_000, help="Gaussians each query matches (its threshold)")
    ap.add_argument("--queries", type=int, default=20, help="distinct queries (bench_store's text-like vectors)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds over the queries in process")
    ap.add_argument("--text-repeats", type=int, default=20)
    ap.add_argument("--http-sizes", default=None, help="sizes to serve over HTTP (default: all of --sizes)")
    ap.add_argument("--clients", default="1,8", help="concurrent clients, one phase each")
    ap.add_argument("--http-seconds", type=float, default=15.0, help="length of each HTTP phase")
    ap.add_argument("--http-repeats", type=int, default=2, help="services started per setting, in turn")
    ap.add_argument("--serve-args", default="", help="extra `lsvdb serve` flags")
    ap.add_argument("--batch", default="on,off", help="shared searches in the service (LSVDB_SERVE_BATCH): on, off or both")
    ap.add_argument("--localize-processes", default="on,off",
                    help="the service's clustering in worker processes (LSVDB_SERVE_LOCALIZE_PROCESSES: one per core) or "
                         "in the request threads: on, off or both (with --batch: every combination)")
    ap.add_argument("--skip", default="", help="parts to skip: text, crossover, relevancy, in_process, http")
    ap.add_argument("--relevancy-queries", type=int, default=8)
    ap.add_argument("--relevancy-rounds", type=int, default=2)
    ap.add_argument("--relevancy-thresholds", default="0.5,0.6", type=lambda v: [float(x) for x in v.split(",")])
    ap.add_argument("--crossover-queries", type=int, default=8, help="queries per match count in the crossover part")
    ap.add_argument("--crossover-repeats", type=int, default=3)
    ap.add_argument("--no-compare-gather", dest="compare_gather", action="store_false",
                    help="in process, leave out the store with its full scan off")
    ap.add_argument("--threads", type=int, default=2, help="torch / BLAS threads of this process (the baseline's)")
    ap.add_argument("--cache", default=os.environ.get("LSVDB_BENCH_CACHE", "/tmp/lsvdb_bench_cache"),
                    help="bench_store.py's embedding cache")
    ap.add_argument("--runs-dir", default=os.environ.get("LSVDB_QUERY_BENCH_RUNS", "/tmp/lsvdb_query_bench"))
    ap.add_argument("--out", default=str(RESULTS / "query.json"))
    ap.add_argument("--plot", action="store_true", help="only redraw the png from --out")
    ap.add_argument("--child-build", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_build is not None:
        res = build_run(args.child_build, args.seed, Path(args.cache), run_path(Path(args.runs_dir), args.child_build,
                                                                                args.seed))
        print(f"[bench] built: {res}", flush=True)
        return res
    out_path = Path(args.out)
    if args.plot:
        print(plot(json.loads(out_path.read_text()), out_path.with_suffix(".png")))
        return {}

    import torch

    torch.set_num_threads(args.threads)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    http_sizes = sizes if args.http_sizes is None else [int(s) for s in args.http_sizes.split(",") if s]
    args.clients = [int(c) for c in args.clients.split(",") if c]
    args.batch = [{"on": True, "off": False}[b.strip()] for b in args.batch.split(",") if b.strip()]
    args.settings = [(b, {"on": True, "off": False}[p.strip()]) for b in args.batch
                     for p in args.localize_processes.split(",") if p.strip()]
    skip = set(filter(None, args.skip.split(",")))
    result = {
        "command": " ".join([os.path.relpath(sys.executable, ROOT), *sys.argv]) if argv is None else str(argv),
        "machine": {"cpus": os.cpu_count(), "cpu": cpu_name(), "python": platform.python_version(),
                    "torch": torch.__version__, "numpy": np.__version__},
        "threads": args.threads, "matches_target": args.matches,
        "load_avg_start": list(os.getloadavg()),
        "builds": {}, "in_process": [], "http": [],
    }  # fmt: skip
    runs = {}
    for n in sorted(set(sizes) | set(http_sizes)):
        runs[n], result["builds"][str(n)] = ensure_run(n, args)
    if "text" not in skip:
        print("text embedding (reported apart):", flush=True)
        result["text_embedding"] = bench_text(args)
    if "crossover" not in skip:
        print("IVF: gathering candidate rows vs scanning every row:", flush=True)
        result["crossover"] = [bench_crossover(n, runs[n], args) for n in sizes]
    if "relevancy" not in skip:
        print("LERF relevancy, store search only:", flush=True)
        result["relevancy"] = [bench_relevancy(n, runs[n], args) for n in sizes]
    if "in_process" not in skip:
        print("in process, Scene.answer:", flush=True)
        for n in sizes:
            result["in_process"].append(bench_in_process(n, runs[n], args))
    if "http" not in skip:
        print("HTTP, lsvdb serve:", flush=True)
        for n in http_sizes:
            result["http"].extend(bench_http(n, runs[n], args))
    result["load_avg_end"] = list(os.getloadavg())
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=1) + "\n")
    print(f"-> {out_path}\n-> {plot(result, out_path.with_suffix('.png'))}")
    return result


if __name__ == "__main__":
    main()
