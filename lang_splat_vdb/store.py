"""Stage 6, store: the lifted embeddings in a Qdrant collection, and queries against it.

One collection per scene: point id = Gaussian index; vector = the lifted embedding (cosine);
payload = the Gaussian's centre x, y, z (capture frame, scene units, floats), rgb (its
colour as one integer 0xRRGGBB, 8 bits a channel), weight_sum, n_obs, level: flat scalars,
the cheapest layout for the bindings to convert (see `_payload_dicts`); a Qdrant filter can
select a box on x, y, z. Hits and retrieve() give xyz [M, 3] and rgb as floats in 0..1. The
collection records what it was built from (`Provenance`); opening it against another
checkpoint or encoder is an error.

Two implementations of one protocol (`VectorStore`), chosen by `StoreConfig.backend`:
- "edge" (default): Qdrant Edge (`qdrant_edge`), the Qdrant engine in-process, in a folder
  of the run's output directory. No server.
- "remote": a Qdrant server or cluster by URL through qdrant-client (API key, timeouts,
  retries, shard and replica counts). qdrant-client's local mode (url ":memory:" or a
  `path` without url) runs the same client calls for tests; it is a brute-force scan and
  only for small collections.

How queries are answered (`StoreConfig.index`):
- "ivf" (edge default): Qdrant holds every point (vectors and payload: the source of
  truth) and builds no HNSW graph; beside it, in `<path>/ivf/`, an inverted-file index of
  the same vectors, rebuilt from the collection whenever it is missing, damaged or stale.
  Lifted embeddings are weighted means of a few thousand mask embeddings, so they fall
  into tight clusters of near-duplicates: a two-level spherical k-means makes ~N/32
  clusters; each keeps its mean (float32) and its members' residuals from the mean
  (bfloat16, memory-mapped, in cluster order, largest residual first). A row is scored
  only when q.mean + margin * |residual| reaches the threshold: residuals of near-duplicates
  are short and nearly orthogonal to a text query. The margin is measured on the data when
  the index is built (`calibrate_margin`). Scores are q.mean (float32) + q.residual
  (bfloat16 inputs, float32 sums); those within rounding of the cut-off are recomputed
  with float32 outputs. Top-k first scores the best clusters whole to get a provisional
  k-th score, then runs the threshold search at it.
  Plain HNSW over every Gaussian builds slowly and loses recall on this data
  (near-duplicates, queries far from every point): bench/bench_store.py measures both.
- "hnsw": Qdrant's own HNSW over every point (the paper's set-up), optionally quantized
  with rescoring. The remote default.
- "exact": Qdrant's exact scan over every point, optionally quantized with rescoring.

Besides search: `score(ids, queries)` gives the cosine of given Gaussians to given vectors
without a search (LERF relevancy: one search for candidates, then one call against the
query and all its negatives), and `populate(..., ids=...)` stores only some Gaussians
(e.g. those a mask saw) under their own indices.

Population time (1M x 512, bench/bench_store.py) is almost all the bindings' conversion of
each Point to the engine's types (~23 us: ~8 for 512 floats, ~15 for the payload) and the
engine's write (~10 us), whatever the index, holding the GIL throughout: a second
upserting thread only adds switching, and a larger batch or set_payload afterwards does not
help (bench notes in _feed_shard). So a large population is fed by several forked
processes (`StoreConfig.upsert_processes`, one per core by default), each into a Qdrant
shard of its own (a shard folder has one owner), while this process builds the IVF from the
caller's arrays; reads merge the shards. Qdrant's own HNSW would add minutes: not built.

Only one process may open an edge store at a time (Qdrant Edge locks its write-ahead log):
the viewer, CLI and HTTP service share one open store, or open it read-only
(`open_store(..., read_only=True)`: the IVF files, searched beside the owner).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
import sys
import threading
import time
import warnings
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol, Sequence, runtime_checkable

import numpy as np

from lang_splat_vdb import cbuild, scan_kernel

FORMAT = "lang-splat-vdb-store/1"
PAYLOAD_FIELDS = ("xyz", "rgb", "weight_sum", "n_obs", "level")
PAYLOAD_LAYOUT = 2  # Qdrant payload keys x, y, z, rgb (0xRRGGBB), weight_sum, n_obs, level (1: xyz and rgb as lists)
_MANIFEST_KEY = "lang_splat_vdb"  # key of our record in a remote collection's metadata


# ----------------------------------------------------------------------------- config


@dataclass
class StoreConfig:
    """Where the embeddings live and how they are indexed and searched.

    Every field has a default, so `StoreConfig(path=run_dir / "store")` is a complete
    embedded store; tyro turns the fields into command-line flags.
    """

    backend: Literal["edge", "remote"] = "edge"
    """edge: Qdrant Edge in-process, in `path`. remote: a Qdrant server/cluster at `url`."""
    path: Path | None = None
    """edge: the store folder (usually <run output dir>/store). remote without url: the
    folder of qdrant-client's local mode (tests only)."""
    url: str | None = None
    """remote: http(s)://host:6333 of the server or cluster, or ":memory:" (local mode, tests)."""
    api_key: str | None = None
    collection: str = "gaussians"
    """remote: collection name on the server."""
    timeout_s: float = 10.0
    """remote: per-request timeout; an unreachable server fails within about this."""
    retries: int = 3
    """remote: attempts for a request that failed in transport (exponential backoff)."""
    shard_number: int | None = None
    """remote: shards of a new collection (None: the server decides)."""
    replication_factor: int | None = None
    """remote: replicas of each shard of a new collection."""
    write_consistency_factor: int | None = None

    index: Literal["ivf", "hnsw", "exact", "auto"] = "auto"
    """How queries are answered: see the module docstring. auto: ivf on edge, hnsw on remote."""
    hnsw_m: int = 16
    hnsw_ef_construct: int = 100
    hnsw_ef: int | None = None
    """HNSW search beam (None: Qdrant's default, at least the query limit)."""
    hnsw_full_scan_threshold: int = 10_000
    """KB of vectors below which Qdrant scans a segment instead of using its graph."""
    quantization: Literal["none", "int8", "product", "binary"] = "none"
    """Qdrant's quantization of the stored vectors (searched first, rescored with originals)."""
    product_compression: Literal["x4", "x8", "x16", "x32", "x64"] = "x16"
    binary_encoding: Literal["one_bit", "one_and_half_bits", "two_bits"] = "two_bits"
    rescore: bool = True
    oversampling: float = 2.0
    on_disk: bool | None = None
    """Original vectors on disk (memory-mapped, read on demand) instead of cached in RAM.
    None: on disk for index="ivf" (queries never read them: the IVF has its own copy),
    in RAM otherwise."""
    datatype: Literal["float32", "float16"] = "float16"
    """Element type of the vectors Qdrant stores. float16 halves disk and memory; its
    rounding (2^-11 relative) moves a cosine by ~1e-5, far below CLIP's own noise."""
    wal: bool = False
    """Qdrant's write-ahead log. Population does not need it: each batch is flushed before
    it is recorded as stored, so a kill loses nothing recorded either way; the log would
    write every vector twice and hold a copy in memory until flushed."""
    upsert_processes: int | None = None
    """Processes that feed Qdrant while populating, each into a shard of its own
    (`<path>/qdrant/<k>`); reads merge the shards. The bindings convert each point holding
    the GIL (~34 us), so one process upserts at most ~30k points/s whatever the cores.
    None: one per CPU core (at most 8) and per 50,000 points, on Linux (elsewhere 1).
    1: one shard in `<path>/qdrant`, fed by this process (the layout of older stores).
    A store keeps the shards its population began with (a resumed population too)."""
    batch_size: int = 4096
    flush_every: int = 65536
    """Without the WAL: points written between flushes to disk while populating. Progress
    is recorded at each flush, so a kill loses at most this many points, which a resumed
    population writes again. Flushing every batch of 4096 cost ~12 us a point."""
    progress: bool = True
    """Show a tqdm progress bar while populating."""
    ivf_leaf_size: int = 32
    """Mean number of Gaussians per IVF cluster."""
    ivf_margin: float | None = None
    """A Gaussian is scored when its cluster's mean score + ivf_margin * its distance from
    that mean reaches the threshold. Larger: higher recall, more Gaussians scored. None:
    the margin measured on the data when the index was built (see calibrate_margin)."""
    ivf_recall: float = 0.98
    """Recall that the built-in margin is calibrated for, on probe queries (the bench's text
    queries then reach >= 0.99: the probes are harder)."""
    seed: int = 0

    def setup(self, provenance: "Provenance") -> "VectorStore":
        """Open (creating if needed) the store this config describes."""
        return open_store(self, provenance)

    def resolved_index(self) -> str:
        if self.index != "auto":
            return self.index
        return "ivf" if self.backend == "edge" else "hnsw"


@dataclass(frozen=True)
class Provenance:
    """What a collection was built from; a store opened with a different one is refused."""

    checkpoint_sha256: str
    """Hash of the scene checkpoint (e.g. sha256 of the .ckpt file) the Gaussians come from."""
    encoder_name: str
    """Encoder that made the embeddings, e.g. "open_clip:ViT-B-16/laion2b_s34b_b88k"."""
    encoder_dim: int
    frame: str = "capture"
    """Frame of the xyz payload: "capture" (the data's own frame, not nerfstudio's)."""


@dataclass
class StoreFilter:
    """Conditions on the payload; None means no condition on that field."""

    level: int | Sequence[int] | None = None
    min_weight_sum: float | None = None
    min_n_obs: int | None = None

    def is_empty(self) -> bool:
        return self.level is None and self.min_weight_sum is None and self.min_n_obs is None

    def levels(self) -> list[int] | None:
        if self.level is None:
            return None
        return [int(self.level)] if np.isscalar(self.level) else [int(v) for v in self.level]


@dataclass
class Hits:
    """The answer to one query, best first.

    ids [M] int64 Gaussian indices; scores [M] float32 cosine similarities; payload, when
    asked for: xyz [M,3] float32, rgb [M,3] float32, weight_sum [M] float32, n_obs [M]
    int32, level [M] int32.
    """

    ids: np.ndarray
    scores: np.ndarray
    payload: dict[str, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.ids)


class StoreError(ValueError):
    """A store that cannot be used as asked; the message says why and what to do."""


@runtime_checkable
class VectorStore(Protocol):
    """What the query side needs from a store. Both implementations pass tests/test_store.py."""

    config: StoreConfig
    provenance: Provenance

    def populate(self, embeddings: np.ndarray, *, xyz: np.ndarray, rgb: np.ndarray,
                 weight_sum: np.ndarray, n_obs: np.ndarray, level: np.ndarray | int = 0,
                 ids: np.ndarray | None = None, overwrite: bool = False) -> None: ...

    def search(self, queries: np.ndarray, *, threshold: float | Sequence[float] | None = None,
               limit: int | Sequence[int] | None = None, filter: StoreFilter | None = None,
               with_payload: bool = False) -> list[Hits]: ...

    def retrieve(self, ids: Sequence[int] | np.ndarray, with_vectors: bool = False) -> dict[str, np.ndarray]: ...

    def score(self, ids: Sequence[int] | np.ndarray, queries: np.ndarray) -> np.ndarray: ...

    def count(self) -> int: ...

    def stored_ids(self) -> np.ndarray: ...

    def close(self) -> None: ...


def open_store(config: StoreConfig, provenance: Provenance, create: bool = True,
               read_only: bool = False) -> "VectorStore | ReadOnlyEdgeStore":
    """Open the store that `config` describes; if it does not exist, create it empty, or
    with create=False (the query side) raise.

    read_only=True (edge only): a `ReadOnlyEdgeStore`, which searches the store's IVF
    files while another process owns it; it never creates anything.

    Raises StoreError when it exists but was built from another checkpoint or encoder,
    when its folder is damaged, or (remote) when the server cannot be reached.
    """
    if read_only:
        if config.backend != "edge":
            raise StoreError("read_only is for an embedded (edge) store; a remote Qdrant serves many clients itself")
        return ReadOnlyEdgeStore(config.path, provenance)
    if config.backend == "edge":
        if not create and not (Path(config.path or "") / "manifest.json").exists():
            raise StoreError(f"no store at {config.path}: populate one first (or check StoreConfig.path)")
        return EdgeStore(config, provenance)
    if config.backend == "remote":
        return RemoteStore(config, provenance, create=create)
    raise StoreError(f"StoreConfig.backend={config.backend!r}: use 'edge' (embedded Qdrant Edge) or 'remote' (a server by url)")


# ----------------------------------------------------------------------------- shared helpers


def _check_provenance(found: dict, wanted: Provenance, where: str) -> None:
    want = dataclasses.asdict(wanted)
    diffs = [f"{k}: store has {found.get(k)!r}, asked for {v!r}" for k, v in want.items() if found.get(k) != v]
    if diffs:
        raise StoreError(
            f"the store at {where} was built from something else ({'; '.join(diffs)}). Its embeddings do not "
            f"belong to this scene/encoder: use another store path or collection, or delete it to rebuild.")


def _fingerprint(embeddings: np.ndarray, xyz: np.ndarray, ids: np.ndarray | None = None) -> str:
    """Cheap identity of a population input: shape plus 64 rows spread over it (and the
    point ids, when they are not 0..N-1)."""
    n = embeddings.shape[0]
    rows = np.unique(np.linspace(0, n - 1, min(n, 64)).astype(np.int64))
    h = hashlib.sha256(repr(embeddings.shape).encode())
    h.update(np.ascontiguousarray(embeddings[rows], dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(xyz[rows], dtype=np.float32).tobytes())
    if ids is not None:
        h.update(np.ascontiguousarray(ids, dtype=np.int64).tobytes())
    return h.hexdigest()[:32]

def _prior_population(manifest: dict, fingerprint: str, n: int, overwrite: bool, holder: str, hint: str):
    """The manifest's population record if it is of these inputs (to resume or keep), else
    None: a record of other embeddings is an error unless overwrite, when the caller must
    empty the store before populating again."""
    pop = manifest.get("population")
    if pop is None or (pop["fingerprint"] == fingerprint and pop["n_total"] == n):
        return pop
    if not overwrite:
        state = "complete" if pop.get("complete") else f"partial ({pop['done']} of {pop['n_total']})"
        raise StoreError(f"{holder} holds a {state} population of other embeddings "
                         f"(N={pop['n_total']}); pass overwrite=True to replace it{hint}")
    return None


def _start_population(manifest: dict, pop, fingerprint: str, n: int) -> int:
    """Record a population of n points as begun; returns the first index still to write."""
    start = 0 if pop is None else int(pop["done"])
    manifest["population"] = {"n_total": n, "fingerprint": fingerprint, "done": start, "complete": False}
    manifest["generation"] = int(manifest.get("generation", 0)) + 1
    return start


def _validated_inputs(embeddings, xyz, rgb, weight_sum, n_obs, level, dim: int, ids=None):
    """(embeddings, payload arrays, point ids or None) checked for shape and finiteness,
    before anything is stored."""
    emb = np.asarray(embeddings)
    if emb.ndim != 2 or emb.shape[1] != dim:
        raise StoreError(f"embeddings have shape {emb.shape}; this store holds {dim}-d vectors ([N, {dim}]). "
                         f"Check the encoder, or use a store built for this encoder.")
    n = emb.shape[0]
    arrays = {"xyz": np.asarray(xyz, np.float32), "rgb": np.asarray(rgb, np.float32),
              "weight_sum": np.asarray(weight_sum, np.float32), "n_obs": np.asarray(n_obs, np.int32)}
    lv = np.asarray(level)
    arrays["level"] = np.full(n, int(lv), np.int32) if lv.ndim == 0 else lv.astype(np.int32)
    want = {"xyz": (n, 3), "rgb": (n, 3), "weight_sum": (n,), "n_obs": (n,), "level": (n,)}
    for k, shape in want.items():
        if arrays[k].shape != shape:
            raise StoreError(f"{k} has shape {arrays[k].shape}, expected {shape} for {n} Gaussians")
    for k in ("xyz", "rgb", "weight_sum"):
        bad = ~np.isfinite(arrays[k]).reshape(n, -1).all(1)
        if bad.any():
            raise StoreError(f"{k} of Gaussian {int(np.flatnonzero(bad)[0])} is not finite ({int(bad.sum())} such Gaussians)")
    # Colours are stored as 8-bit integers: as in PLY files, and the bindings convert an int
    # several times faster than a float (a 1M-point population saves ~6 s).
    arrays["rgb"] = np.clip(np.rint(arrays["rgb"] * 255.0), 0, 255).astype(np.uint8)
    if ids is not None:
        ids = np.asarray(ids)
        if ids.shape != (n,) or not np.issubdtype(ids.dtype, np.integer):
            raise StoreError(f"ids has shape {ids.shape} and dtype {ids.dtype}; expected ({n},) integers: the "
                             f"Gaussian index of each embedding row")
        ids = ids.astype(np.int64)
        if n and (ids.min() < 0 or len(np.unique(ids)) != n):
            raise StoreError(f"ids must be distinct non-negative Gaussian indices (got min {ids.min()}, "
                             f"{n - len(np.unique(ids))} repeated)")
    for s in range(0, n, 16384):  # all checked before anything is stored (~0.5 s at 1M x 512)
        _clean_block(emb[s:s + 16384], s)
    return emb, arrays, ids


def _clean_block(block: np.ndarray, start: int) -> np.ndarray:
    """float32, finite, non-zero rows; raises on NaN/inf (Qdrant would store them silently)."""
    block = np.ascontiguousarray(block, dtype=np.float32)
    norms = np.einsum("nd,nd->n", block, block)  # NaN/inf anywhere in a row make its norm non-finite
    bad = ~np.isfinite(norms)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise StoreError(f"embedding of Gaussian {start + i} contains NaN or inf ({int(bad.sum())} in rows "
                         f"{start}..{start + len(block) - 1}); fix the lifting (a Gaussian with weight_sum 0?) before storing")
    if (norms == 0).any():
        i = int(np.flatnonzero(norms == 0)[0])
        raise StoreError(f"embedding of Gaussian {start + i} is all zeros: cosine similarity is undefined for it; "
                         f"drop never-observed Gaussians (n_obs 0) or give them an embedding")
    return block


def _as_queries(queries, dim: int) -> np.ndarray:
    q = np.asarray(queries, dtype=np.float32)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != dim:
        raise StoreError(f"queries have shape {np.shape(queries)}; expected [{dim}] or [Q, {dim}] (the encoder's dimension)")
    if not np.isfinite(q).all():
        raise StoreError("a query vector contains NaN or inf")
    norms = np.linalg.norm(q, axis=1, keepdims=True)
    if (norms == 0).any():
        raise StoreError("a query vector is all zeros")
    return q / norms


def _as_ids(ids) -> np.ndarray:
    a = np.asarray(ids)
    if a.ndim != 1 or (a.size and not np.issubdtype(a.dtype, np.integer)):
        raise StoreError(f"ids must be a 1-d sequence of Gaussian indices, got shape {a.shape} dtype {a.dtype}")
    return a.astype(np.int64)


def _scores_by_id(ids: np.ndarray, n_queries: int, query_chunk, chunk: int = 8192) -> np.ndarray:
    """[len(ids), n_queries] scores from an engine that scores a set of ids per query:
    query_chunk(list of ids) returns, per query, points with .id and .score."""
    uniq, inverse = np.unique(ids, return_inverse=True)
    got = np.full((len(uniq), n_queries), np.nan, np.float32)
    for a in range(0, len(uniq), chunk):
        part = uniq[a:a + chunk]
        for j, points in enumerate(query_chunk(part.tolist())):
            pid = np.fromiter((int(p.id) for p in points), np.int64, len(points))
            sc = np.fromiter((p.score for p in points), np.float32, len(points))
            got[a + np.searchsorted(part, pid), j] = sc
    missing = uniq[np.isnan(got).any(1)] if n_queries else uniq[:0]
    if len(missing):
        raise StoreError(f"Gaussian ids not in the store: {missing[:10].tolist()}{' ...' if len(missing) > 10 else ''}")
    return got[inverse]


def _search_args(queries, threshold, limit, dim: int):
    """(unit queries [Q, D], one threshold and one limit per query), checked."""
    Q = _as_queries(queries, dim)
    thr = _per_query(threshold, len(Q), "threshold")
    lim = _per_query(limit, len(Q), "limit")
    for t, l in zip(thr, lim):
        if t is None and l is None:
            raise StoreError("give a threshold, a limit, or both (a query with neither would return every Gaussian)")
        if l is not None and int(l) < 1:
            raise StoreError(f"limit must be >= 1, got {l}")
    return Q, thr, lim


def _per_query(value, n: int, name: str):
    if value is None or np.isscalar(value):
        return [value] * n
    value = list(value)
    if len(value) != n:
        raise StoreError(f"{name} has {len(value)} entries for {n} queries")
    return value


def read_manifest(root: Path) -> dict:
    """A store's manifest.json as a dict; StoreError naming the file if it cannot be read or
    is not a JSON object (the store is then damaged)."""
    path = Path(root) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
        if not isinstance(manifest, dict):
            raise ValueError(f"a JSON {type(manifest).__name__}, not an object")
    except (OSError, UnicodeDecodeError, ValueError) as e:  # json.JSONDecodeError is a ValueError
        raise StoreError(f"{path} is unreadable ({e}): the store is damaged; delete {Path(root)} and populate it "
                         "again (for a run: embed it again)") from None
    return manifest


def _write_json_atomic(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _progress_bar(total: int, initial: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, unit="pt", unit_scale=True, desc=desc)


def _payload_from_arrays(arrays: dict, rows) -> dict[str, np.ndarray]:
    out = {k: np.asarray(arrays[k][rows]) for k in PAYLOAD_FIELDS}
    out["rgb"] = out["rgb"].astype(np.float32) / 255.0
    out["level"] = out["level"].astype(np.int32)
    return out


def _payload_dicts(arrays: dict, s: int, e: int) -> list[dict]:
    """Qdrant payloads of rows [s, e): x, y, z, rgb (0xRRGGBB), weight_sum, n_obs, level.

    Flat scalars because the bindings convert each payload value by trying bool, then
    unsigned, signed, float, string, list, dict in turn, and every failed try costs ~1 us:
    an int costs one failure, a float three, a list five before its items (measured a value:
    bool 0.09 us, unsigned int 0.9, float 2.1, str 2.8, a list of 3 floats 10.4). Nothing
    in qdrant-edge-py 0.9.0 takes a payload another way (no JSON or bytes payload, no
    typed payload object; set_payload gives many points one payload). This layout
    (4 floats and 3 ints) costs ~15 us a point against ~25 us for xyz and rgb as lists
    (bench_store.py --methods upsert_costs); x, y, z as keys also let Qdrant filter a box.
    """
    xyz = arrays["xyz"][s:e]
    x, y, z = xyz[:, 0].tolist(), xyz[:, 1].tolist(), xyz[:, 2].tolist()
    c = arrays["rgb"][s:e].astype(np.int64)
    rgb = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).tolist()
    ws = arrays["weight_sum"][s:e].tolist()
    no = arrays["n_obs"][s:e].tolist()
    lv = arrays["level"][s:e].tolist()
    return [{"x": a, "y": b, "z": cz, "rgb": col, "weight_sum": w, "n_obs": o, "level": v}
            for a, b, cz, col, w, o, v in zip(x, y, z, rgb, ws, no, lv)]


def _decoded_payload(d: dict | None) -> tuple:
    """(xyz, rgb 0..255, weight_sum, n_obs, level) of one Qdrant payload, in this layout or
    the first one (xyz and rgb as 3-lists, stores populated before layout 2); NaN / -1 for
    what is missing."""
    d = d or {}
    if "x" in d:
        xyz = (d["x"], d.get("y", np.nan), d.get("z", np.nan))
    else:
        xyz = d.get("xyz", (np.nan,) * 3)
    c = d.get("rgb", (np.nan,) * 3)
    if isinstance(c, int):
        c = ((c >> 16) & 255, (c >> 8) & 255, c & 255)
    return xyz, c, d.get("weight_sum", np.nan), d.get("n_obs", -1), d.get("level", -1)


def _hits_from_points(points, with_payload: bool) -> Hits:
    ids = np.fromiter((int(p.id) for p in points), np.int64, len(points))
    scores = np.fromiter((p.score for p in points), np.float32, len(points))
    payload = None
    if with_payload:
        xyz, rgb, ws, no, lv = zip(*(_decoded_payload(p.payload) for p in points)) if len(points) else ((),) * 5
        payload = {
            "xyz": np.asarray(xyz, np.float32).reshape(-1, 3),
            "rgb": np.asarray(rgb, np.float32).reshape(-1, 3) / 255.0,
            "weight_sum": np.asarray(ws, np.float32),
            "n_obs": np.asarray(no, np.int32),
            "level": np.asarray(lv, np.int32),
        }
    return Hits(ids, scores, payload)


# ----------------------------------------------------------------------------- IVF index


def _spherical_kmeans(X, k: int, iters: int, seed: int):
    """Centroids [k, D] float32 (unit) of the rows of X [n, D] (unit, float32 torch)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    n = X.shape[0]
    k = max(1, min(k, n))
    C = X[torch.randperm(n, generator=g)[:k]].clone()
    Xb = X.to(torch.bfloat16)
    for _ in range(iters):
        a = _nearest(Xb, C)
        S = torch.zeros_like(C).index_add_(0, a, X)
        cnt = torch.bincount(a, minlength=k)
        C = S / S.norm(dim=1, keepdim=True).clamp_min(1e-12)
        empty = cnt == 0
        if empty.any():  # re-seed empty clusters on random points
            C[empty] = X[torch.randint(n, (int(empty.sum()),), generator=g)]
    return C


_ROWS = 4096  # rows per matrix product in _nearest


def _nearest(Xb, C):
    """Index of the best centroid for each row; Xb bfloat16 [n, D], C [k, D].

    torch's bfloat16 products on CPU go through oneDNN, which keeps a compiled kernel and
    its buffers for every matrix shape it meets: one per cluster size, thousands in a
    build, held ~0.2 GB. Rows therefore go in blocks of _ROWS (the last one padded to a
    multiple of 512) and the centroids are padded to a multiple of 64 with copies of the
    first (which map back to it), so that a build meets at most a few hundred shapes.
    """
    import torch

    n, k = Xb.shape[0], C.shape[0]
    Cb = C.to(torch.bfloat16)
    pad = -k % 64
    if pad:
        Cb = torch.cat([Cb, Cb[:1].expand(pad, -1)])
    Ct = Cb.T
    out = torch.empty(n, dtype=torch.int64)
    for s in range(0, n, _ROWS):
        blk = Xb[s:s + _ROWS]
        m = blk.shape[0]
        if m % 512:
            blk = torch.cat([blk, blk.new_zeros(-m % 512, blk.shape[1])])
        # max(1) over float32 is ~2x faster than argmax(1) over bfloat16 on this CPU
        out[s:s + m] = torch.max((blk @ Ct).float(), 1).indices[:m]
    if pad:
        out[out >= k] = 0
    return out


def _assign(X, C, chunk: int = 8 * _ROWS):
    import torch

    return torch.cat([_nearest(X[s:s + chunk].to(torch.bfloat16), C) for s in range(0, X.shape[0], chunk)])


def build_ivf(embeddings: np.ndarray, out_dir: Path, *, ids: np.ndarray | None = None, leaf_size: int = 32,
              seed: int = 0, recall: float = 0.98, payload: dict[str, np.ndarray] | None = None,
              meta: dict | None = None) -> None:
    """Write an IVF index of `embeddings` [N, D] (cosine; any float dtype, normalised here)
    into out_dir, atomically. ids [N]: the point id of each row (default 0..N-1).

    Two-level spherical k-means: sqrt(N / leaf_size) coarse clusters, each split into
    ~size / leaf_size fine ones, so each point meets ~2 sqrt(N / leaf_size) centroids
    instead of N / leaf_size, and fine clusters of one coarse cluster sit together on disk.
    Coarse clusters of lifted embeddings are very unequal (objects differ in size), and the
    fine k-means costs the square of a cluster's size: clusters over twice the mean size are
    split first (`_bounded_groups`), which bounds both its time and its memory.
    Rows are in cluster order, and within a cluster by decreasing residual norm, so the rows
    a query must score form a prefix of each cluster. Files: centroids.npy [K, D] float32
    (member means, not unit), offsets.npy [K+1] (row range of each cluster), ids.npy [N]
    (point id of each row), norms.npy [N] (residual norm of each row), residuals.npy
    [N, D] (row minus its cluster mean, bfloat16 bits as uint16), the payload arrays in row
    order, and meta.json (with the calibrated margin, see calibrate_margin), written last:
    a folder without it is incomplete and is rebuilt.

    Memory beyond the input: ~10 bytes a row plus ~100 MB of working blocks; the residuals
    are written through a memory map whose pages are dropped as it goes.
    """
    import torch

    n, d = embeddings.shape
    point_ids = np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids, np.int64)
    if point_ids.shape != (n,):
        raise StoreError(f"ids has shape {point_ids.shape}, expected ({n},): one point id per embedding row")
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    g = torch.Generator().manual_seed(seed)
    k1 = max(1, int(round(math.sqrt(n / leaf_size))))
    sample = np.sort(torch.randperm(n, generator=g)[: min(n, max(64 * k1, 20_000))].numpy())
    C1 = _spherical_kmeans(torch.from_numpy(_unit_rows(embeddings[sample])), k1, iters=10, seed=seed)
    coarse = np.empty(n, np.int32)
    inv_norm = np.empty(n, np.float32)
    for s in range(0, n, _BLOCK):
        block = torch.from_numpy(np.array(embeddings[s:s + _BLOCK], dtype=np.float32))
        # vector_norm: ~14x faster than einsum("nd,nd->n") here (1.6 against 23 ms a block)
        inv = torch.linalg.vector_norm(block, dim=1).clamp_min(1e-12).reciprocal()
        inv_norm[s:s + len(block)] = inv.numpy()
        coarse[s:s + len(block)] = _nearest(block.mul_(inv[:, None]).to(torch.bfloat16), C1).numpy()
        del block
    order = np.argsort(coarse, kind="stable")
    bounds = np.searchsorted(coarse[order], np.arange(k1 + 1))
    del coarse

    def rows_of(members):  # unit float32 rows of these embedding rows
        return torch.from_numpy(np.asarray(embeddings[members], dtype=np.float32) * inv_norm[members, None])

    cap = max(2 * leaf_size, int(2 * n / k1))
    groups = []
    for gi in range(k1):
        groups += _bounded_groups(order[bounds[gi]:bounds[gi + 1]], rows_of, cap, seed + gi + 1)
    del order

    res_mm = np.lib.format.open_memmap(tmp / "residuals.npy", mode="w+", dtype=np.uint16, shape=(n, d))
    rows_to_emb = np.empty(n, np.int64)
    norms = np.empty(n, np.float32)
    # k2 rounds m / leaf_size (at least 1): at most n / leaf_size + one per group in all.
    centroids = np.empty((n // leaf_size + len(groups), d), np.float32)
    sizes = np.empty(len(centroids), np.int64)
    row = k = undropped = 0
    for gi, members in enumerate(groups):
        m = len(members)
        Xg = rows_of(members)
        k2 = max(1, int(round(m / leaf_size)))
        if k2 > 1:
            sub = Xg[torch.randperm(m, generator=g)[: min(m, _FINE_SAMPLE * k2)]]
            fine = _assign(Xg, _spherical_kmeans(sub, k2, iters=_FINE_ITERS, seed=seed + gi + 1))
            fine = torch.unique(fine, return_inverse=True)[1]  # drop empty labels
        else:
            fine = torch.zeros(m, dtype=torch.int64)
        kf = int(fine.max()) + 1
        cnt = torch.bincount(fine, minlength=kf)
        mu = torch.zeros(kf, d).index_add_(0, fine, Xg).div_(cnt[:, None])
        r = Xg.sub_(mu[fine])
        rn = torch.linalg.vector_norm(r, dim=1).numpy()
        within = np.lexsort((-rn, fine.numpy()))  # by cluster, then decreasing residual norm
        res_mm[row:row + m] = r[torch.from_numpy(within)].to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
        rows_to_emb[row:row + m] = members[within]
        norms[row:row + m] = rn[within]
        centroids[k:k + kf] = mu.numpy()
        sizes[k:k + kf] = cnt.numpy()
        row, k, undropped = row + m, k + kf, undropped + m
        if undropped >= _BLOCK:  # written pages count in this process's RSS until dropped
            _drop_pages(res_mm)
            undropped = 0
    assert row == n
    res_mm.flush()
    n_groups = len(groups)
    del res_mm, groups
    centroids, sizes = centroids[:k], sizes[:k]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    np.save(tmp / "centroids.npy", centroids)
    np.save(tmp / "offsets.npy", offsets)
    np.save(tmp / "ids.npy", point_ids[rows_to_emb])
    np.save(tmp / "norms.npy", norms)
    if payload is not None:
        for name in PAYLOAD_FIELDS:
            np.save(tmp / f"{name}.npy", np.asarray(payload[name])[rows_to_emb])
    margin = calibrate_margin(embeddings, rows_to_emb, norms, centroids, offsets, recall=recall, seed=seed)
    info = dict(meta or {}, n=int(n), dim=int(d), clusters=len(sizes), coarse=k1, groups=n_groups,
                leaf_size=leaf_size, margin=margin, calibrated_for_recall=recall, build_s=time.perf_counter() - t0,
                has_payload=payload is not None)
    _write_json_atomic(tmp / "meta.json", info)
    shutil.rmtree(out_dir, ignore_errors=True)
    os.replace(tmp, out_dir)


_BLOCK = 16384  # rows per working block of the IVF build (~32 MB of float32 at 512-d)
_FINE_SAMPLE = 16  # the fine k-means runs on this many rows per cluster (at most the group)
_FINE_ITERS = 6


def _bounded_groups(members: np.ndarray, rows_of, cap: int, seed: int) -> list[np.ndarray]:
    """A coarse cluster's rows (ascending indices) split into groups of at most `cap` rows,
    by spherical k-means into parts of ~cap/2, recursively; rows_of(indices) gives their unit
    float32 rows. Each part stays in ascending order."""
    import torch

    m = len(members)
    if m <= cap:
        return [members] if m else []
    k = int(math.ceil(2 * m / cap))
    g = torch.Generator().manual_seed(seed)
    sample = np.sort(members[torch.randperm(m, generator=g)[: min(m, 64 * k)].numpy()])
    C = _spherical_kmeans(rows_of(sample), k, iters=8, seed=seed)
    part = np.concatenate([_nearest(rows_of(members[s:s + _BLOCK]).to(torch.bfloat16), C).numpy()
                           for s in range(0, m, _BLOCK)])
    parts = [members[part == j] for j in range(k)]
    if max(len(p) for p in parts) == m:  # k-means cannot split it (identical rows): cut it by position
        return [members[s:s + cap] for s in range(0, m, cap)]
    out = []
    for j, p in enumerate(parts):
        out += _bounded_groups(p, rows_of, cap, (seed * 7919 + j + 1) % 2**31)
    return out


def _drop_pages(mm: np.memmap) -> None:
    """Write a memory map's dirty pages out and drop them from this process's RSS (the
    kernel keeps them in its page cache); a no-op where madvise is missing."""
    import mmap as _mmap

    raw = getattr(mm, "_mmap", None)
    if raw is None or not hasattr(_mmap, "MADV_DONTNEED"):
        return
    raw.flush()
    raw.madvise(_mmap.MADV_DONTNEED)


def _residual_score_err(rs: np.ndarray, norms: np.ndarray) -> np.ndarray:
    """Bound on the error of a residual score q . r computed in bfloat16 (rs, as returned):
    the output's rounding (8-bit mantissa: half an ulp is 2^-9 |x|, doubled for safety) plus
    the query's (<= 2^-8 a component, so <= 2^-8 |r| by Cauchy-Schwarz; norms = |r|)."""
    return np.abs(rs) * 2.0**-8 + 1e-6 + 2.0**-8 * norms


def calibrate_margin(embeddings: np.ndarray, emb_rows: np.ndarray, norms: np.ndarray, centroids: np.ndarray,
                     offsets: np.ndarray, *, recall: float = 0.98, n_probes: int = 32, frac: float = 0.01,
                     sample: int = 50_000, seed: int = 0) -> float:
    """The margin m for which a row is scored when q.mean + m |residual| >= threshold.

    How far a residual leans towards a query depends on the data (its dimension, how
    clusters spread), so m is measured, not assumed: probe queries like text queries
    (cosine 0.3-0.5 to a random cluster mean, the rest a random direction) and data-like
    ones (a cluster mean) each take the threshold that keeps `frac` of a sample of rows;
    a hit row i needs m >= (threshold - q.mean_i) / |r_i|. The answer is the largest, over
    text-like probes, of the `recall` quantile of that need, and at least the median of it
    over data-like probes. emb_rows [N]: the embedding row of each index row.
    """
    rng = np.random.default_rng(seed)
    n, d = embeddings.shape
    rows = rng.choice(n, min(n, sample), replace=False)
    x = np.array(embeddings[emb_rows[rows]], dtype=np.float32)
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    sizes = np.diff(offsets)
    cl = np.repeat(np.arange(len(sizes)), sizes)[rows]
    r = np.maximum(norms[rows], 1e-9)

    def need(q):
        s = x @ q
        t = np.quantile(s, 1 - frac)
        hit = s >= t
        return float(np.quantile((t - centroids[cl[hit]] @ q) / r[hit], recall))

    far, near = [], []
    for p in range(n_probes):
        a = centroids[rng.integers(len(centroids))]
        a = a / max(float(np.linalg.norm(a)), 1e-12)
        g = rng.standard_normal(d).astype(np.float32)
        g -= (g @ a) * a
        g /= np.linalg.norm(g)
        c = rng.uniform(0.3, 0.5)
        far.append(need(c * a + np.sqrt(1 - c * c) * g))
        near.append(need(a))
    return float(max(max(far), float(np.median(near)), 0.0))


@contextmanager
def _torch_threads(n: int):
    """Run torch with n intra-op threads inside the block.

    On a loaded machine an OpenMP region waits for its slowest thread: a 2-thread matvec of
    100 rows took 12 ms beside a busy core, 0.03 ms with one thread. Queries therefore run
    their many small kernels single-threaded (and split large ones over Python threads).
    The setting is process-wide, so other torch work in the process shares it meanwhile.
    """
    import torch

    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if old != n:
            torch.set_num_threads(old)


_POOL = None


def search_threads() -> int:
    """Threads that score one IVF search's rows (`_pool`): ``$LSVDB_SEARCH_THREADS``, else
    min(4, cores). Raises ValueError for a setting that is not a positive integer."""
    setting = os.environ.get("LSVDB_SEARCH_THREADS", "").strip()
    if not setting:
        return max(1, min(4, os.cpu_count() or 1))
    try:
        n = int(setting)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"LSVDB_SEARCH_THREADS must be a positive number of threads, got {setting!r}")
    return n


def _pool():
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=search_threads(), thread_name_prefix="ivf-search")
    return _POOL


_GATHER_BUFFERS: dict = {}


@contextmanager
def _gather_buffer(rows: int, dim: int, dtype=None):
    """A [rows, dim] block (bfloat16 unless told) to gather or widen residual rows into,
    lent for the block and then kept for the next caller (one per concurrent caller).

    A new tensor of tens of MB is new memory each time (glibc maps blocks above 32 MB
    afresh, smaller ones depending on its heap's state), and a page fault here costs
    2-13 us: a query gathering 27-54 MB of rows spent 20-100 ms on ~7-13k faults, beside
    5-9 ms of work. A recycled block of ~1 MB faults once, and stays in the L2 cache
    between the gather and the product."""
    import queue

    import torch

    dtype = torch.bfloat16 if dtype is None else dtype
    free = _GATHER_BUFFERS.setdefault((rows, dim, dtype), queue.SimpleQueue())
    try:
        buf = free.get_nowait()
    except queue.Empty:
        buf = torch.empty(rows, dim, dtype=dtype)
    try:
        yield buf
    finally:
        free.put(buf)


@functools.cache
def bf16_instructions() -> tuple[str, ...]:
    """The bfloat16 dot-product instruction sets that /proc/cpuinfo lists for this CPU
    (avx512_bf16, amx_bf16); () where it lists none or cannot be read. `_bf16_products` picks
    its way by it."""
    return tuple(sorted(cbuild.cpu_flags() & {"avx512_bf16", "amx_bf16"}))


def _bf16_products(rows, Q: np.ndarray) -> tuple[np.ndarray, bool]:
    """rows [R, D] bfloat16 (a tensor) . queries Q [M, D] float32 -> ([R, M] float32, whether
    they are bfloat16 products), in the way this CPU computes fastest, one thread
    (`bench/bench_bf16_products.py`, 16k rows of 512-d):
    - with bfloat16 instructions (avx512_bf16 / amx_bf16; the device hosts' Xeons), several
      queries: bfloat16 products, the queries as the right side's columns: 0.83-1.43 ms for
      2-8 queries on the faster Xeon, against 1.18-3.12 for the scan kernel
      (`bench/results/bf16_products_h100host_fast_s10.json`). The queries are rounded to
      bfloat16, the sums are float32 and the outputs bfloat16: error bound
      `_residual_score_err`.
    - everywhere else: float32 products of the widened rows, `_widened_products` (the scan
      kernel). Widening is exact (a bfloat16 is a float32's upper half), so the scores are
      `IvfIndex._exact`'s, bar the order of the float32 sums. One query on that Xeon: 0.70 ms
      against torch's best 0.95; on this 2-core AMD EPYC (no bfloat16 instructions: torch's
      bfloat16 kernels convert every element on the way) 1 query 2.5 ms against 3.7, 8
      queries 5.0 against 11.2.
    - where the scan kernel cannot be built: the columns product with bfloat16 instructions;
      without, one query takes torch's bfloat16 matrix-vector product (3.8 ms; torch's
      widening 5.1) and several torch's widening.
    """
    import torch

    kernel = scan_kernel.available()
    if bf16_instructions() and (len(Q) > 1 or not kernel):
        Qb = torch.from_numpy(Q).to(torch.bfloat16)
        return (rows @ Qb.T.contiguous()).float().numpy(), True
    if len(Q) == 1 and not kernel:
        return torch.mv(rows, torch.from_numpy(Q[0]).to(torch.bfloat16))[:, None].float().numpy(), True
    return _widened_products(rows, Q), False


def _widened_products(rows, Q: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
    """rows [R, D] bfloat16 (a tensor) . Q [M, D] float32 -> [R, M] float32 (or only the rows
    idx, in that order), the rows widened exactly to float32 and the sums float32.

    `scan_kernel` where it builds: widened in registers, indexed rows read in place, memory
    read once for all queries (per 16k rows of 512-d on the 2-core machine, one thread:
    1 query 2.5 ms, 8 queries 5.0; a query's 4k scattered rows 0.85 ms against 2.2 gathered
    for torch's bfloat16 mv). Else torch: the rows (gathered first, with idx) widened
    `_WIDEN_ROWS` at a time into a recycled block that stays in the cache, and multiplied in
    float32 (1 query 5.1 ms, 8 queries 11.2)."""
    got = scan_kernel.products(rows, Q, idx)
    return _torch_widened_products(rows, Q, idx) if got is None else got


def _torch_widened_products(rows, Q: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
    """`_widened_products` with torch, where the scan kernel is not available."""
    import torch

    R, d = (rows.shape[0] if idx is None else len(idx)), rows.shape[1]
    Qt = torch.from_numpy(np.ascontiguousarray(Q, np.float32))
    out = torch.empty(R, len(Q))
    step = _WIDEN_ROWS
    with _gather_buffer(step, d, torch.float32) as buf, \
            (nullcontext() if idx is None else _gather_buffer(step, d)) as gathered:
        for a in range(0, R, step):
            b = buf[: min(step, R - a)]
            if idx is None:
                b.copy_(rows[a:a + len(b)])
            else:
                r = torch.from_numpy(np.ascontiguousarray(idx[a:a + len(b)], np.int64))
                b.copy_(torch.index_select(rows, 0, r, out=gathered[:len(b)]))
            torch.mm(b, Qt.T, out=out[a:a + len(b)])
    return out.numpy()


_WIDEN_ROWS = 1024  # rows widened to float32 at a time (2 MiB at 512-d)


def _gathered_mv(rows, q: np.ndarray, idx: np.ndarray, block: int) -> np.ndarray:
    """rows[idx] . q [len(idx)] as torch scores a query's scattered rows where the scan kernel
    cannot be built: `block` rows at a time gathered into a recycled block (a contiguous
    run read in place), a bfloat16 matrix-vector product each (error bound
    `_residual_score_err`); float32 copies of the bfloat16 outputs."""
    import torch

    q_b = torch.from_numpy(q).to(torch.bfloat16)
    rs_b = torch.empty(len(idx), dtype=torch.bfloat16)
    with _gather_buffer(block, rows.shape[1]) as buf:
        for a in range(0, len(idx), block):
            c = idx[a:a + block]
            if c[-1] - c[0] + 1 == len(c):  # one contiguous run: no gather
                part = rows[int(c[0]):int(c[-1]) + 1]
            else:
                part = torch.index_select(rows, 0, torch.from_numpy(c), out=buf[:len(c)])
            torch.mv(part, q_b, out=rs_b[a:a + len(c)])
    return rs_b.float().numpy()


def _unit_rows(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32)
    return a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)


class IvfIndex:
    """A loaded IVF index (see build_ivf). Searches are read-only and thread-safe.

    Score of a row: q . mean (float32) + q . residual (bfloat16 residual; a bfloat16 product
    with float32 sums and a bfloat16 output: error <= 2^-8 (|q . residual| + |residual|),
    ~1e-4 at 512-d, and rows within that of the cut-off are rescored with float32 outputs;
    or, where `_bf16_products` widens the rows, a float32 product). A row is scored only if its bound
    q . mean + margin * |residual| reaches the floor (threshold, or the k-th best so far);
    margin < 1 makes this a statistical bound, not Cauchy-Schwarz: residuals of unrelated
    Gaussians are nearly orthogonal to a text query. The bench measures what it costs.
    """

    merge_gap = 32  # score up to this many unneeded rows rather than split a run
    parallel_rows = 32768  # below this many rows, thread hand-off costs more than it saves
    full_scan_fraction = 0.3  # more candidate rows than this share of all: score every row in order (_scan)
    scan_rows = 16384  # rows per matrix product of _scan
    gather_rows = 1024  # rows gathered per matrix-vector product of _above (into a recycled block)

    def __init__(self, folder: Path):
        import torch

        self.folder = folder
        self.meta = json.loads((folder / "meta.json").read_text())
        n, d = int(self.meta["n"]), int(self.meta["dim"])
        self.centroids = np.load(folder / "centroids.npy")
        self.centroids_b = torch.from_numpy(self.centroids).to(torch.bfloat16)
        self.offsets = np.load(folder / "offsets.npy")
        self.ids = np.load(folder / "ids.npy", mmap_mode="r")
        self.norms = np.load(folder / "norms.npy")
        # Copy-on-write mapping: torch wants a writable array, and nothing ever writes.
        res = np.load(folder / "residuals.npy", mmap_mode="c")
        if res.shape != (n, d) or self.ids.shape != (n,) or self.norms.shape != (n,) or self.offsets[-1] != n \
                or self.centroids.shape != (len(self.offsets) - 1, d):
            raise StoreError(f"IVF index in {folder} is inconsistent (residuals {res.shape}, ids {self.ids.shape}, "
                             f"offsets end {self.offsets[-1]}, meta n={n})")
        self.residuals = torch.from_numpy(res.view(np.int16)).view(torch.bfloat16)
        self.sizes = np.diff(self.offsets)
        self.radius = self.norms[self.offsets[:-1]]  # rows are sorted by decreasing norm
        self.row_cluster = np.repeat(np.arange(len(self.sizes), dtype=np.int32), self.sizes)
        self.payload = None
        if self.meta.get("has_payload"):
            self.payload = {k: np.load(folder / f"{k}.npy", mmap_mode="r") for k in PAYLOAD_FIELDS}
        self._row_of_id = None

    @property
    def n(self) -> int:
        return int(self.meta["n"])

    def payload_at(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Payload of the given rows as Hits carries it (rgb as floats in 0..1)."""
        if self.payload is None:
            raise StoreError(f"the IVF index in {self.folder} was built without payload arrays; delete it to rebuild")
        return _payload_from_arrays(self.payload, rows)

    def rows_of_ids(self, ids: np.ndarray) -> np.ndarray:
        """Row of each point id; raises StoreError for ids the index does not hold."""
        if self._row_of_id is None:
            r = np.full(int(self.ids.max()) + 1 if self.n else 0, -1, np.int64)
            r[np.asarray(self.ids)] = np.arange(self.n)
            self._row_of_id = r
        ids = np.asarray(ids, np.int64)
        inside = (ids >= 0) & (ids < len(self._row_of_id))
        rows = np.full(len(ids), -1, np.int64)
        rows[inside] = self._row_of_id[ids[inside]]
        if (rows < 0).any():
            missing = ids[rows < 0]
            raise StoreError(f"Gaussian ids not in the store: {missing[:10].tolist()}{' ...' if len(missing) > 10 else ''} "
                             f"(it holds {self.n} points)")
        return rows

    def score(self, ids: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """Cosine of each given point to each query: [len(ids), M] float32; Q [M, D] unit.

        q . mean (float32) + q . residual (bfloat16 residual, float32 sums and output), as
        search scores them after its border rescoring. Rows are read in disk order, in
        blocks, on the worker threads when there are many.
        """
        rows = self.rows_of_ids(ids)
        out = np.empty((len(rows), Q.shape[0]), np.float32)
        if len(rows) == 0:
            return out
        by_row = np.argsort(rows, kind="stable")
        rows_sorted = rows[by_row]
        clusters, inverse = np.unique(self.row_cluster[rows_sorted], return_inverse=True)
        mean_scores = self.centroids[clusters] @ Q.T  # [C, M]
        Q = np.ascontiguousarray(Q, np.float32)
        step = 4096

        def block(a: int) -> None:
            res = _widened_products(self.residuals, Q, rows_sorted[a:a + step])
            out[by_row[a:a + step]] = res + mean_scores[inverse[a:a + step]]

        starts = range(0, len(rows), step)
        with _torch_threads(1):
            if len(rows) < self.parallel_rows or _pool()._max_workers < 2:
                for a in starts:
                    block(a)
            else:  # torch releases the GIL: blocks score in parallel threads
                for f in [_pool().submit(block, a) for a in starts]:
                    f.result()
        return out

    def _rows_mask(self, rows: np.ndarray, filt: StoreFilter) -> np.ndarray:
        if self.payload is None:
            raise StoreError("this IVF index was built without payload arrays, so it cannot filter; delete it to rebuild")
        m = np.ones(len(rows), bool)
        if filt.levels() is not None:
            m &= np.isin(self.payload["level"][rows], filt.levels())
        if filt.min_weight_sum is not None:
            m &= self.payload["weight_sum"][rows] >= filt.min_weight_sum
        if filt.min_n_obs is not None:
            m &= self.payload["n_obs"][rows] >= filt.min_n_obs
        return m

    def search(self, Q: np.ndarray, thresholds, limits, filt: StoreFilter | None, margin: float):
        """Per query (rows, scores), best first. Q [M, D] unit float32."""
        with _torch_threads(1):
            return self._search(Q, thresholds, limits, filt, margin)

    def _search(self, Q, thresholds, limits, filt, margin):
        # Cluster bounds from bfloat16 centroids (output error < 2e-3, hence the slack),
        # exact float32 mean scores only for the clusters that pass; without bfloat16
        # instructions, float32 products of every centroid are cheaper and serve as both.
        m = Q.shape[0]
        if bf16_instructions():
            cs_b, means = _bf16_products(self.centroids_b, Q)[0], None  # [K, M]
        else:
            cs_b = means = self._mean_scores(Q)
        ub_all = cs_b + margin * self.radius[:, None] + 4e-3
        # Threshold queries whose candidates cover much of the index are scored by one scan
        # of every row for all of them: one pass over memory, and one product per block for
        # all of them (`_bf16_products`).
        found = {j: self._above(Q[j], ub_all[:, j], float(thresholds[j]), margin, filt, defer_scan=True,
                                means=None if means is None else means[:, j])
                 for j in range(m) if limits[j] is None}
        wide = [j for j, f in found.items() if f is None]
        if wide:
            found.update(zip(wide, self._scan(Q[wide], [float(thresholds[j]) for j in wide], filt,
                                              means=None if means is None else means[:, wide])))
        out = []
        for j in range(Q.shape[0]):
            q = Q[j]
            thr, lim = thresholds[j], limits[j]
            ub = ub_all[:, j]
            if lim is None:
                rows, sc, err = found[j]
                cut = float(thr)
            else:
                rows, sc, err = self._top(q, ub, cs_b[:, j], -np.inf if thr is None else float(thr), int(lim), margin, filt,
                                          None if means is None else means[:, j])
                cut = float(np.partition(sc, len(sc) - lim)[len(sc) - lim]) if len(sc) > lim else -np.inf
            # Scores within their bfloat16 error of the cut-off are recomputed with a float32
            # query and outputs, so that membership does not hinge on a rounding error.
            # (float32 products have no error bound: err 0, nothing to recompute)
            border = np.flatnonzero((err > 0) & (np.abs(sc - cut) <= err))
            if len(border):
                sc[border] = self._exact(rows[border], q)
            keep = np.flatnonzero(sc >= (-np.inf if thr is None else float(thr)))
            rows, sc = rows[keep], sc[keep]
            order = np.argsort(-sc, kind="stable")
            if lim is not None:
                order = order[:lim]
            out.append((rows[order], sc[order]))
        return out

    def _mean_scores(self, Q: np.ndarray) -> np.ndarray:
        """[K, M] float32 cosines of every cluster mean to each query, one matrix-vector
        product per query: a query's scores are then the same bits whichever queries it is
        searched with (BLAS sums a matrix product of 1 and of 3 queries in other orders, and
        among the ties of identical embeddings, a top-k then picked other Gaussians)."""
        return np.stack([self.centroids @ q for q in np.asarray(Q, np.float32)], axis=1)

    def _exact(self, rows: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Scores of rows with float32 sums and outputs (residual inputs still bfloat16)."""
        return _widened_products(self.residuals, q[None], rows)[:, 0] + self.centroids[self.row_cluster[rows]] @ q

    def _top(self, q, ub, cs_b, floor, k, margin, filt, means=None):
        """Top-k above floor, in two passes: score whole clusters until 2k rows are in hand
        (their k-th score is a lower bound of the true k-th), then run a threshold search
        at that score."""
        # Clusters with the best mean scores hold most of the true top-k: 2k of their rows
        # give a provisional k-th score close to the true one.
        order = np.argsort(-cs_b, kind="stable")
        take = order[: int(np.searchsorted(np.cumsum(self.sizes[order]), 2 * k)) + 1]
        rows, sc, err = self._above(q, ub, floor, margin, filt, clusters=take, means=means)
        # k-th of the scores' lower bounds: a score that rounded up must not lift the floor
        # above rows that tie with it (identical embeddings have no residual to lean on).
        sc_ok = (sc - err)[sc >= floor]
        if len(sc_ok) >= k:
            t1 = max(float(np.partition(sc_ok, len(sc_ok) - k)[len(sc_ok) - k]), floor)
        else:  # a selective filter: fall back to everything above the floor
            t1 = floor
        if t1 == -np.inf:
            t1 = float(np.min(ub)) - 1.0  # every bound passes: scan everything
        rows2, sc2, err2 = self._above(q, ub, t1, margin, filt, means=means)
        # Rows the first pass scored stay, also where the (statistical) bound of the second
        # skips them: rows of one object in a mixed cluster lean towards its query.
        extra = ~np.isin(rows, rows2) & (sc >= t1 - err)
        return (np.concatenate([rows2, rows[extra]]), np.concatenate([sc2, sc[extra]]),
                np.concatenate([err2, err[extra]]))

    def _above(self, q, ub, t: float, margin: float, filt, clusters=None, defer_scan: bool = False, means=None):
        """Rows whose bound reaches t (or every row of `clusters`), scored; returns
        (rows, scores, error bounds) of those with score >= t less its error bound.

        The residual score q . r is `_widened_products`'s float32 product, the rows read in
        place by the scan kernel (error bound 0). Where the kernel cannot be built, a bfloat16
        product: the query rounded to bfloat16 (relative error <= 2^-8 a component, so
        <= 2^-8 |r| in all: Cauchy-Schwarz) and the output rounded (<= 2^-8 |q . r|); float32
        sums. `_search` rescores the rows within that bound of its cut-off with `_exact`.

        When the rows to score (threshold search) are more than `full_scan_fraction` of the
        index, gathering them costs more than reading every row in order: the answer then
        comes from `_scan` (every row scored, so nothing the bound would skip is missed), or
        is None with defer_scan (the caller scans several queries at once).
        means: q's exact mean score of every cluster, where the caller has them.
        """
        cl = np.flatnonzero(ub >= t) if clusters is None else np.sort(clusters)
        if len(cl) == 0:
            return np.empty(0, np.int64), np.empty(0, np.float32), np.empty(0, np.float32)
        cs = self.centroids[cl] @ q if means is None else means[cl]  # exact mean scores of the candidate clusters
        # a row needs |residual| >= need
        if clusters is not None:
            need = np.full(len(cl), -np.inf, np.float32)
        elif margin > 0:
            need = (t - cs) / margin
        else:  # residuals cannot move a score (e.g. one-hot data): the cluster mean decides
            need = np.where(cs >= t, -np.inf, np.inf).astype(np.float32)
        start, size = self.offsets[cl], self.sizes[cl]
        # Vectorised binary search of each cluster's decreasing norms for its prefix length.
        lo, hi = np.zeros(len(cl), np.int64), size.copy()
        while True:
            active = lo < hi
            if not active.any():
                break
            mid = (lo + hi) // 2
            ok = self.norms[np.minimum(start + mid, self.n - 1)] >= need
            lo = np.where(active & ok, mid + 1, lo)
            hi = np.where(active & ~ok, mid, hi)
        keep = lo > 0
        cl, cs, s, e = cl[keep], cs[keep], start[keep], start[keep] + lo[keep]
        if len(cl) == 0:
            return np.empty(0, np.int64), np.empty(0, np.float32), np.empty(0, np.float32)
        row_cs = np.zeros(len(self.sizes), np.float32)
        row_cs[cl] = cs
        in_run = np.zeros(len(self.sizes), bool)
        in_run[cl] = True
        # Prefixes close together on disk merge into one run (the rows between are scored
        # and dropped: cheaper than another call); the runs' rows are then scored in place
        # by the scan kernel, or gathered `gather_rows` at a time into a recycled block and
        # scored with a matvec each (on the worker threads when there are many).
        brk = np.flatnonzero(s[1:] - e[:-1] > self.merge_gap)
        run_s = np.concatenate([s[:1], s[brk + 1]])
        run_e = np.concatenate([e[brk], e[-1:]])
        lens = run_e - run_s
        if clusters is None and int(lens.sum()) > self.full_scan_fraction * self.n:
            return None if defer_scan else self._scan(q[None], [t], filt, None if means is None else means[:, None])[0]
        rows = np.repeat(run_s - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens) + np.arange(int(lens.sum()))
        widened = scan_kernel.available()  # in place: 3.9x faster than gathering on a Xeon, 2.6x here

        def residual_scores(r) -> np.ndarray:
            if widened:  # float32 products, the rows read in place (`_widened_products`)
                return _widened_products(self.residuals, q[None], r)[:, 0]
            return _gathered_mv(self.residuals, q, r, self.gather_rows)

        def score(r):
            if len(r) == 0:
                return r, np.empty(0, np.float32), np.empty(0, np.float32)
            rs = residual_scores(r)
            rc = self.row_cluster[r]
            sc = rs + row_cs[rc]
            err = np.zeros_like(rs) if widened else _residual_score_err(rs, self.norms[r])
            keep = (sc >= t - err) & in_run[rc]  # gap rows (not of a candidate cluster) never count
            if filt is not None and not filt.is_empty():
                keep &= self._rows_mask(r, filt)
            idx = np.flatnonzero(keep)
            return r[idx], sc[idx], err[idx]

        workers = _pool()._max_workers
        if len(rows) < self.parallel_rows or workers < 2:
            rows_out, scores_out, res_out = score(rows)
        else:  # torch releases the GIL: chunks score in parallel threads
            parts = [f.result() for f in [_pool().submit(score, c) for c in np.array_split(rows, workers)]]
            rows_out, scores_out, res_out = (np.concatenate([p[i] for p in parts]) for i in range(3))
        return rows_out.astype(np.int64), scores_out.astype(np.float32), res_out

    def _scan(self, Q: np.ndarray, thresholds, filt, means=None):
        """Every row scored for each query, in disk order, `scan_rows` rows per product
        (`_bf16_products`; on the worker threads in contiguous slices).
        Q [M, D] unit float32, thresholds [M]. Returns per query (rows, scores, error
        bounds) of the rows with score >= t less its error bound, as `_above`."""
        m = Q.shape[0]
        t = np.asarray(thresholds, np.float32)
        cs = (self._mean_scores(Q) if means is None else means).astype(np.float32)  # [K, M] exact mean scores
        Q = np.ascontiguousarray(Q, np.float32)
        filtered = filt is not None and not filt.is_empty()

        def part(a: int, b: int):
            got = [[] for _ in range(m)]
            for s in range(a, b, self.scan_rows):
                e = min(s + self.scan_rows, b)
                rs, rounded = _bf16_products(self.residuals[s:e], Q)
                sc = rs + cs[self.row_cluster[s:e]]
                # float32 products of the widened rows are as exact as `_exact`'s: no bound
                err = _residual_score_err(rs, self.norms[s:e, None]) if rounded else None
                ok = sc >= (t if err is None else t - err)
                if filtered:
                    ok &= self._rows_mask(np.arange(s, e), filt)[:, None]
                for j in range(m):
                    idx = np.flatnonzero(ok[:, j])
                    got[j].append((idx + s, sc[idx, j], np.zeros(len(idx), np.float32) if err is None else err[idx, j]))
            return got

        workers = _pool()._max_workers
        if self.n < self.parallel_rows or workers < 2:
            parts = [part(0, self.n)]
        else:  # torch releases the GIL: slices score in parallel threads
            cuts = np.linspace(0, self.n, workers + 1).astype(np.int64)
            parts = [f.result() for f in [_pool().submit(part, int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:])]]
        out = []
        for j in range(m):
            pieces = [p for got in parts for p in got[j]]
            out.append((np.concatenate([p[0] for p in pieces]).astype(np.int64),
                        np.concatenate([p[1] for p in pieces]).astype(np.float32),
                        np.concatenate([p[2] for p in pieces]).astype(np.float32)))
        return out


def _ivf_hits(ivf: IvfIndex, Q, thr, lim, filt, margin: float, with_payload: bool) -> list[Hits]:
    out = []
    for rows, sc in ivf.search(Q, thr, lim, filt, margin):
        ids = np.asarray(ivf.ids[rows], np.int64)
        out.append(Hits(ids, sc, ivf.payload_at(rows) if with_payload else None))
    return out


# ----------------------------------------------------------------------------- Qdrant Edge


_POINTS_PER_PROCESS = 50_000  # a population gets no more feeder processes than this many points each


def _upsert_process_count(setting: int | None, n: int) -> int:
    """How many processes, and shards, a population of n points gets (see
    StoreConfig.upsert_processes)."""
    if setting is None:
        if not sys.platform.startswith("linux"):  # no PR_SET_PDEATHSIG: a child could outlive us
            return 1
        setting = min(8, os.cpu_count() or 1, n // _POINTS_PER_PROCESS)
    elif int(setting) < 1:
        raise StoreError(f"StoreConfig.upsert_processes={setting}: give 1 or more, or None (one per core)")
    return max(1, min(int(setting), n))


def _population_parts(manifest: dict) -> list[dict]:
    """Each shard's part of the manifest's population: its folder, its rows [start, end),
    and `done` (the rows before it are stored). A population recorded before stores had
    several shards is one part."""
    pop = manifest.get("population") or {}
    if "shards" in pop:
        return [dict(part) for part in pop["shards"]]
    rels = manifest.get("shards") or ["qdrant"]
    return [{"path": rels[0], "rows": [0, int(pop.get("n_total", 0))], "done": int(pop.get("done", 0))}]


def die_with_parent(parent: int) -> None:
    """Have the kernel kill this child process when its parent (pid `parent`) dies (Linux's
    PR_SET_PDEATHSIG), so that no orphan goes on holding memory, writing a shard or holding
    its lock. Elsewhere: only the check that the parent is still there."""
    import ctypes
    import signal

    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before that took effect
        os._exit(1)


def _stop_feeders(children: dict) -> None:
    """Kill and reap the feeder processes still in `children` ({pipe: (k, process)})."""
    for conn, (_, proc) in list(children.items()):
        if proc.is_alive():
            proc.kill()
        proc.join()
        conn.close()
    children.clear()


def _peak_rss_gb() -> float | None:
    """This process's peak resident memory (VmHWM), GiB; None where /proc is missing."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return None


def _claim(root: Path):
    """An exclusive lock on the store folder, held while the store is open.

    Qdrant Edge locks its write-ahead log, but with the log off (the default) nothing
    would stop two handles writing one shard. flock is released when the process dies,
    so a killed population leaves no stale lock.
    """
    import fcntl

    f = open(root / ".lock", "a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise StoreError(f"the store at {root} is open in another process (or twice in this one): a store has one "
                         f"owner. Close it there, or query through that owner.") from None
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


class EdgeStore:
    """The embedded store: Qdrant Edge shards, plus the IVF index in `<path>/ivf`.

    One shard in `<path>/qdrant`, or, when several processes fed it
    (`StoreConfig.upsert_processes`), one per process in `<path>/qdrant/<k>`, each holding
    a contiguous slice of the population's rows; every read merges them. `self.shards`
    are the open shards (`self.shard` the only one of a one-shard store).
    `<path>/manifest.json` records the provenance, the engine settings, the shard folders
    and how far the population got in each; it is rewritten atomically whenever a shard
    has persisted more points.
    """

    def __init__(self, config: StoreConfig, provenance: Provenance):
        import qdrant_edge as qe

        if config.path is None:
            raise StoreError("StoreConfig.path is required for the edge backend: a folder in the run's output "
                             "directory, e.g. outputs/<scene>/store")
        self._qe = qe
        self.config = config
        self.provenance = provenance
        self.dim = int(provenance.encoder_dim)
        self.root = Path(config.path)
        self.manifest_path = self.root / "manifest.json"
        self.ivf_path = self.root / "ivf"
        self._ivf: IvfIndex | None = None
        self._lock = threading.Lock()
        self.last_population_timings: dict[str, float] = {}
        self._owner = None
        self.shards: list = []
        self._reopen_points = 131_072  # see _feed_shard: ~1.2 KB a point stays mapped until a reopen
        if self.manifest_path.exists() or not (self.root.exists() and any(self.root.iterdir())):
            self.root.mkdir(parents=True, exist_ok=True)
            self._owner = _claim(self.root)
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        provenance = self.provenance
        if self.manifest_path.exists():
            self.manifest = read_manifest(self.root)
            if self.manifest.get("format") != FORMAT:
                raise StoreError(f"{self.root} is not a lang-splat-vdb store (format {self.manifest.get('format')!r})")
            _check_provenance(self.manifest["provenance"], provenance, str(self.root))
            self._check_engine()
            self.manifest.setdefault("shards", ["qdrant"])  # stores made before upsert_processes: one shard
            for rel in self.manifest["shards"]:
                if not (self.root / rel).is_dir():
                    raise StoreError(f"{self.root} has a manifest but no Qdrant shard folder {self.root / rel}: the "
                                     f"store is damaged; delete {self.root} and populate it again")
            self._load_shards()
            self._check_count()
        else:
            if self._owner is None:
                raise StoreError(f"{self.root} exists, is not empty and has no manifest.json: not a store (or a damaged "
                                 f"one). Point StoreConfig.path at an empty or new folder.")
            # The shards are made when a population begins: their number depends on its size.
            self.manifest = {"format": FORMAT, "provenance": dataclasses.asdict(provenance), "dim": self.dim,
                             "distance": "cosine", "payload_layout": PAYLOAD_LAYOUT, "engine": self._engine_record(),
                             "generation": 0, "shards": [], "population": None}
            _write_json_atomic(self.manifest_path, self.manifest)

    @property
    def shard(self):
        """The Qdrant shard of a one-shard store (for direct engine calls)."""
        if len(self.shards) != 1:
            raise StoreError(f"the store at {self.root} has {len(self.shards)} Qdrant shards, not one "
                             f"({self.manifest.get('shards')}): use store.shards")
        return self.shards[0]

    # --- engine settings

    def _engine_record(self) -> dict:
        c = self.config
        return {"index": c.resolved_index()} | {k: getattr(c, k) for k in ("hnsw_m", "hnsw_ef_construct", "hnsw_full_scan_threshold",
                                           "quantization", "product_compression", "binary_encoding", "on_disk",
                                           "datatype", "wal")}

    def _check_engine(self) -> None:
        """Refuse settings that the shard on disk cannot serve (they are fixed at creation)."""
        built = self.manifest.get("engine", {})
        built_index = built.get("index", "auto")
        built_index = "ivf" if built_index == "auto" else built_index
        now = self.config.resolved_index()
        graph = {"hnsw": True, "ivf": False, "exact": False}
        fixed = ("quantization", "datatype", "wal") + (("hnsw_m", "hnsw_ef_construct") if now == "hnsw" else ())
        diffs = [f"{k}={built.get(k)!r} (asked {getattr(self.config, k)!r})" for k in fixed
                 if k in built and built[k] != getattr(self.config, k)]
        if graph[now] != graph[built_index]:
            diffs.insert(0, f"index={built_index!r} (asked {now!r})")
        if diffs:
            raise StoreError(f"the store at {self.root} was built with {', '.join(diffs)}; these are fixed when the "
                             f"store is made. Use the settings it was built with, or populate a new store with "
                             f"overwrite=True / another path. (Switching between 'ivf' and 'exact' is allowed.)")

    def _edge_config(self):
        qe, c = self._qe, self.config
        index = c.resolved_index()
        quant = None
        if c.quantization == "int8":
            quant = qe.ScalarQuantizationConfig(type=qe.ScalarType.Int8, quantile=0.99, always_ram=True)
        elif c.quantization == "product":
            quant = qe.ProductQuantizationConfig(compression=getattr(qe.CompressionRatio, c.product_compression.upper()),
                                                 always_ram=True)
        elif c.quantization == "binary":
            enc = {"one_bit": "OneBit", "one_and_half_bits": "OneAndHalfBits", "two_bits": "TwoBits"}[c.binary_encoding]
            quant = qe.BinaryQuantizationConfig(always_ram=True, encoding=getattr(qe.BinaryQuantizationEncoding, enc),
                                                query_encoding=qe.BinaryQuantizationQueryEncoding.Scalar8Bits)
        on_disk = (index == "ivf") if c.on_disk is None else c.on_disk
        vec = qe.EdgeVectorParams(size=self.dim, distance=qe.Distance.Cosine,
                                  memory=qe.Memory.Cold if on_disk else qe.Memory.Cached,
                                  datatype=qe.VectorStorageDatatype.Float16 if c.datatype == "float16" else None)
        # ivf and exact build no graph (m=0): its cost is what the IVF avoids. Without
        # quantization they never run the optimizer either (it would only rewrite segments).
        hnsw = qe.HnswIndexConfig(m=c.hnsw_m if index == "hnsw" else 0, ef_construct=c.hnsw_ef_construct,
                                  full_scan_threshold=c.hnsw_full_scan_threshold)
        opt = None
        if index != "hnsw" and quant is None:
            opt = qe.EdgeOptimizersConfig(indexing_threshold=2**40)
        return qe.EdgeConfig(vectors=vec, hnsw_config=hnsw, quantization_config=quant, optimizers=opt,
                             wal_enabled=c.wal)

    def _load_shard(self, folder: Path):
        try:
            return self._qe.EdgeShard.load(str(folder))
        except Exception as e:  # noqa: BLE001  (the bindings raise plain Exception subclasses)
            msg = str(e)
            if "WouldBlock" in msg or "lock" in msg.lower():
                raise StoreError(f"the store at {self.root} is open in another process (or twice in this one): "
                                 f"Qdrant Edge allows one owner. Close it there, or query through that owner.") from e
            raise StoreError(f"cannot load the Qdrant shard in {folder} ({msg}): the store is damaged; delete "
                             f"{self.root} and populate it again") from e

    def _load_shards(self) -> None:
        self._close_shards()
        for rel in self.manifest["shards"]:
            self.shards.append(self._load_shard(self.root / rel))

    def _close_shards(self) -> None:
        while self.shards:
            self.shards.pop().close()

    def _shard_count(self, shard) -> int:
        return int(shard.count(self._qe.CountRequest(exact=True)))

    def _scrolled(self, with_payload: bool, with_vector: bool, limit: int):
        """Every point of every shard, in batches of up to `limit` records."""
        qe = self._qe
        for shard in self.shards:
            offset = None
            while True:
                recs, offset = shard.scroll(qe.ScrollRequest(offset=offset, limit=limit, with_payload=with_payload,
                                                             with_vector=with_vector))
                yield recs
                if offset is None or not recs:
                    break

    def _check_count(self) -> None:
        for rel, part, shard in zip(self.manifest["shards"], _population_parts(self.manifest), self.shards):
            done = part["done"] - part["rows"][0]
            have = self._shard_count(shard)
            if have < done:
                raise StoreError(f"the Qdrant shard in {self.root / rel} holds {have} points but the manifest says "
                                 f"{done} were stored there: the store is damaged; delete {self.root} and populate "
                                 f"it again")

    # --- population

    def populate(self, embeddings, *, xyz, rgb, weight_sum, n_obs, level=0, ids=None,
                 overwrite: bool = False) -> None:
        """Store N Gaussians in batches; resumes an interrupted population.

        embeddings [N, D] (any float dtype; normalised by the cosine metric); xyz [N, 3]
        capture frame; rgb [N, 3] in 0..1; weight_sum [N]; n_obs [N]; level [N] or one int.
        ids [N]: the Gaussian index of each row (distinct, >= 0), to store only some
        Gaussians (e.g. those a mask saw); default 0..N-1. Point id = Gaussian index either way.
        Calling it again with the same inputs after a crash or kill continues each shard
        after its last flushed batch (a re-sent batch overwrites the same ids: nothing is
        duplicated). A complete store with the same inputs is left as it is; different
        inputs need overwrite=True (or another path).

        With several shards (StoreConfig.upsert_processes), a forked child process feeds
        each, sharing the inputs copy-on-write, while this process builds the IVF; a child
        dies with this process (no orphan keeps a shard), and its error is raised here.
        """
        t0, c0 = time.perf_counter(), time.thread_time()
        emb, arrays, point_ids = _validated_inputs(embeddings, xyz, rgb, weight_sum, n_obs, level, self.dim, ids)
        n = emb.shape[0]
        fp = _fingerprint(emb, arrays["xyz"], point_ids)
        pop = _prior_population(self.manifest, fp, n, overwrite, f"the store at {self.root}", ", or use another path")
        if pop is None and self.manifest.get("population") is not None:
            self._reset()
        if pop is not None and pop.get("complete"):
            if self.config.resolved_index() == "ivf":
                self._ensure_ivf(emb, arrays, point_ids)
            return
        parts = self._new_shards(n) if pop is None else _population_parts(self.manifest)
        _start_population(self.manifest, pop, fp, n)
        self.manifest["population"]["shards"] = parts
        _write_json_atomic(self.manifest_path, self.manifest)
        timings: dict = {"validate_s": time.perf_counter() - t0, "upsert_processes": len(parts)}
        index_in_qdrant = self.config.resolved_index() != "ivf" or self.config.quantization != "none"
        todo = [k for k, p in enumerate(parts) if p["done"] < p["rows"][1] or index_in_qdrant]
        pop_now = self.manifest["population"]

        def stored(k: int, done: int) -> None:  # shard k holds rows up to `done` for good
            parts[k]["done"] = done
            pop_now["done"] = sum(p["done"] - p["rows"][0] for p in parts)
            _write_json_atomic(self.manifest_path, self.manifest)

        self._close_shards()  # each shard is written by one handle: its feeder's
        ivf_thread, ivf_error = None, []
        try:
            # The IVF takes the cores the feeders leave (one at least).
            with _torch_threads(max(1, (os.cpu_count() or 1) - len(parts))):
                t1 = time.perf_counter()
                if len(parts) == 1:
                    ivf_thread, ivf_error = self._start_ivf_build(emb, arrays, point_ids, timings)
                    with _progress_bar(n, pop_now["done"], self.config.progress, "store") as bar:
                        c1 = time.thread_time()
                        for k in todo:
                            self._feed_shard(self.root / parts[k]["path"], emb, arrays, point_ids, parts[k]["done"],
                                             parts[k]["rows"][1], index_in_qdrant,
                                             lambda kind, v, k=k: bar.update(v) if kind == "upserted" else stored(k, v))
                        timings["upsert_cpu_s"] = time.thread_time() - c1  # this thread only
                else:  # fork before the IVF thread starts: a child gets no lock that thread holds
                    children = self._start_feeders(todo, parts, emb, arrays, point_ids, index_in_qdrant)
                    ivf_thread, ivf_error = self._start_ivf_build(emb, arrays, point_ids, timings)
                    with _progress_bar(n, pop_now["done"], self.config.progress, "store") as bar:
                        stats = self._wait_for_feeders(children, parts, lambda k, kind, v: (
                            bar.update(v) if kind == "upserted" else stored(k, v)))
                    timings["upsert_cpu_s"] = sum(s["cpu_s"] for s in stats)  # the children's
                    timings["upsert_children"] = stats
                timings["upsert_s"] = time.perf_counter() - t1
        finally:
            # Also after a failure: a build left running would race the next populate's for ivf.tmp.
            if ivf_thread is not None:
                t = time.perf_counter()
                ivf_thread.join()
                timings["ivf_wait_s"] = time.perf_counter() - t
            self._load_shards()  # reopened: writing's pages leave the RSS (~1 KB a point otherwise)
        if ivf_error:
            raise ivf_error[0]
        pop_now["complete"] = True
        _write_json_atomic(self.manifest_path, self.manifest)
        timings["total_s"] = time.perf_counter() - t0
        timings["total_cpu_s_main_thread"] = time.thread_time() - c0
        self.last_population_timings = timings

    def _new_shards(self, n: int) -> list[dict]:
        """Empty shards for a population of n rows, recorded in the manifest; returns each
        shard's record: folder, its slice of rows [start, end), rows stored (`done`)."""
        p = _upsert_process_count(self.config.upsert_processes, n)
        self._close_shards()
        shutil.rmtree(self.root / "qdrant", ignore_errors=True)
        rels = ["qdrant"] if p == 1 else [f"qdrant/{k}" for k in range(p)]
        for rel in rels:
            self._qe.EdgeShard.create(str(self.root / rel), self._edge_config()).close()
        self.manifest["shards"] = rels
        cuts = np.linspace(0, n, p + 1).astype(int).tolist()
        return [{"path": rel, "rows": [a, b], "done": a} for rel, a, b in zip(rels, cuts[:-1], cuts[1:])]

    def _start_ivf_build(self, emb, arrays, point_ids, timings):
        """The IVF is built from the caller's arrays on a second thread while Qdrant is fed:
        torch and numpy release the GIL, the bindings' conversions hold it."""
        if self.config.resolved_index() != "ivf":
            return None, []
        errors: list[BaseException] = []
        generation = self.manifest["generation"]

        def build():
            try:
                t, c = time.perf_counter(), time.thread_time()
                build_ivf(emb, self.ivf_path, ids=point_ids, leaf_size=self.config.ivf_leaf_size,
                          seed=self.config.seed, recall=self.config.ivf_recall, payload=arrays,
                          meta={"generation": generation})
                timings["ivf_build_s"] = time.perf_counter() - t
                timings["ivf_build_cpu_s"] = time.thread_time() - c
            except BaseException as e:  # noqa: BLE001  (re-raised on the main thread)
                errors.append(e)

        self._ivf = None
        thread = threading.Thread(target=build, name="ivf-build", daemon=True)
        thread.start()
        return thread, errors

    def _feed_shard(self, folder: Path, emb, arrays, point_ids, start: int, end: int, index_in_qdrant: bool,
                    report) -> None:
        """Rows [start, end) into the shard in `folder`, in batches, then Qdrant's own index
        if the config has one. report("upserted", m) after each batch of m points;
        report("stored", e) once the rows before e survive a kill.

        Where the time goes (bench_store.py --methods upsert_costs, CPU per point at 100k):
        the bindings' conversion of each Point, ~8 us for its 512 floats (a memoryview; a
        list or an ndarray row costs 20-27 us) and ~15 us for its payload (see
        _payload_dicts), then ~10 us in the engine, flushes included, all but ~13% of it
        holding the GIL: hence one process per shard. Measured and not taken: batches of
        16384 (no faster), payload set afterwards with one set_payload per level value (the
        engine's set_payload costs more than the conversion saved), payload storage in RAM
        (no faster), upserting from a second thread (slower), a writer thread that applies
        each batch while this one converts the next (400k points with the IVF beside them
        took 17.8-18.4 s against 17.7-18.6 s), a GIL switch interval of 20-100 ms instead
        of 5 (within the run-to-run noise)."""
        qe, c = self._qe, self.config
        bs = max(1, int(c.batch_size))
        flush_every = max(bs, int(c.flush_every))
        unflushed = 0
        shard = self._load_shard(folder)
        try:
            for s in range(start, end, bs):
                e = min(end, s + bs)
                block = np.ascontiguousarray(emb[s:e], dtype=np.float32)  # checked by _validated_inputs
                pays = _payload_dicts(arrays, s, e)
                pids = range(s, e) if point_ids is None else point_ids[s:e].tolist()
                # memoryview: the bindings read the float32 buffer (~7 us a point, against
                # ~20 us for a Python list of 512 floats).
                pts = [qe.Point(i, memoryview(v), p) for i, v, p in zip(pids, block, pays)]
                shard.update(qe.UpdateOperation.upsert_points(pts))
                unflushed += e - s
                report("upserted", e - s)
                # With the WAL every acknowledged batch survives a kill; without it only
                # flushed ones do, so progress is recorded at flushes.
                if c.wal or unflushed >= flush_every or e == end:
                    if not c.wal:
                        shard.flush()
                    report("stored", e)
                    unflushed = 0
                if (e - start) // self._reopen_points > (s - start) // self._reopen_points and e < end:
                    # Pages the engine wrote stay mapped, and count in RSS, until the shard is
                    # closed (~1.2 KB a point): reopening now and then bounds the peak.
                    if unflushed and not c.wal:
                        shard.flush()
                    shard.close()
                    shard = self._load_shard(folder)
            shard.flush()
            if index_in_qdrant:
                self._index_in_qdrant(shard)
        finally:
            shard.close()

    def _start_feeders(self, todo: list[int], parts: list[dict], emb, arrays, point_ids, index_in_qdrant: bool):
        """One forked child process per shard in `todo`, each running _feed_shard on its rows;
        returns {pipe it reports through: (k, process)}."""
        import multiprocessing as mp

        ctx = mp.get_context("fork")  # the inputs are shared copy-on-write, not copied
        children = {}
        try:
            for k in todo:
                part = parts[k]
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=self._feeder, name=f"lsvdb-store-{k}", daemon=True,
                                   args=(self.root / part["path"], emb, arrays, point_ids, part["done"],
                                         part["rows"][1], index_in_qdrant, send, os.getpid()))
                proc.start()
                send.close()  # the child's copy is the only writer: its exit reads as EOF here
                children[recv] = (k, proc)
        except BaseException:
            _stop_feeders(children)
            raise
        return children

    def _feeder(self, folder: Path, emb, arrays, point_ids, start: int, end: int, index_in_qdrant: bool,
                conn, parent: int) -> None:
        """Body of a feeder child: its rows into its shard; progress, then ("finished",
        stats) or ("error", message) through conn."""
        die_with_parent(parent)
        c0 = time.process_time()
        try:
            self._feed_shard(folder, emb, arrays, point_ids, start, end, index_in_qdrant,
                             lambda kind, v: conn.send((kind, v)))
        except BaseException as e:  # noqa: BLE001  (reported to the parent, which raises it)
            import traceback

            conn.send(("error", (f"{type(e).__name__}: {e}", traceback.format_exc())))
            raise SystemExit(1) from None
        conn.send(("finished", {"cpu_s": time.process_time() - c0, "peak_rss_gb": _peak_rss_gb(),
                                "rows": [start, end]}))

    def _wait_for_feeders(self, children: dict, parts: list[dict], report) -> list[dict]:
        """Relay the children's progress to report(k, kind, value) until all have finished;
        a child's error or death raises StoreError here (the others are stopped)."""
        from multiprocessing.connection import wait

        stats = {}
        try:
            while children:
                for conn in wait(list(children)):
                    k, proc = children[conn]
                    try:
                        kind, value = conn.recv()
                    except EOFError:  # the child has exited
                        proc.join()
                        del children[conn]
                        conn.close()
                        if k not in stats:
                            raise StoreError(
                                f"the process populating {self.root / parts[k]['path']} (pid {proc.pid}) ended with "
                                f"exit code {proc.exitcode} before it finished (killed, or out of memory?). What "
                                f"was stored is recorded: call populate() again with the same inputs to resume") from None
                        continue
                    if kind == "error":
                        message, trace = value
                        err = StoreError(f"populating {self.root / parts[k]['path']} failed in its process (pid "
                                         f"{proc.pid}): {message}. What was stored is recorded: fix the cause and "
                                         f"call populate() again with the same inputs to resume")
                        err.add_note(f"in the child process:\n{trace}")
                        raise err
                    if kind == "finished":
                        stats[k] = value
                    else:
                        report(k, kind, value)
        finally:
            _stop_feeders(children)
        return [stats[k] for k in sorted(stats)]

    def _index_in_qdrant(self, shard) -> None:
        """Payload indexes for Qdrant-side filters, then the optimizer (HNSW and/or quantization)."""
        qe = self._qe
        for fname, schema in (("level", qe.PayloadSchemaType.Integer), ("n_obs", qe.PayloadSchemaType.Integer),
                              ("weight_sum", qe.PayloadSchemaType.Float)):
            shard.update(qe.UpdateOperation.create_field_index(fname, schema))
        shard.optimize()

    def _reset(self) -> None:
        self._close_shards()
        shutil.rmtree(self.root / "qdrant", ignore_errors=True)
        shutil.rmtree(self.ivf_path, ignore_errors=True)
        self._ivf = None
        self.manifest["shards"] = []
        self.manifest["population"] = None
        _write_json_atomic(self.manifest_path, self.manifest)

    # --- the IVF beside the collection

    def _ensure_ivf(self, emb=None, arrays=None, point_ids=None) -> IvfIndex:
        """The loaded IVF, (re)built when missing or stale: from the given arrays, else from Qdrant."""
        if self._ivf is not None:
            return self._ivf
        with self._lock:
            if self._ivf is not None:
                return self._ivf
            gen = self.manifest.get("generation")
            meta_path = self.ivf_path / "meta.json"
            fresh = False
            if meta_path.exists():
                try:
                    fresh = json.loads(meta_path.read_text()).get("generation") == gen
                except (OSError, json.JSONDecodeError):
                    fresh = False
            if fresh:
                try:
                    self._ivf = IvfIndex(self.ivf_path)
                    return self._ivf
                except (StoreError, OSError, ValueError) as e:
                    warnings.warn(f"IVF index in {self.ivf_path} is unusable ({e}); rebuilding it from the Qdrant collection")
            if emb is None:
                emb, arrays, point_ids = self._read_all()
            build_ivf(emb, self.ivf_path, ids=point_ids, leaf_size=self.config.ivf_leaf_size, seed=self.config.seed,
                      recall=self.config.ivf_recall, payload=arrays, meta={"generation": gen})
            self._ivf = IvfIndex(self.ivf_path)
            return self._ivf

    def _read_all(self):
        """Every point's vector, payload and id, read back from Qdrant (the source of truth)."""
        n = self.count()
        point_ids = np.empty(n, np.int64)
        emb = np.empty((n, self.dim), np.float32)
        arrays = {"xyz": np.empty((n, 3), np.float32), "rgb": np.empty((n, 3), np.uint8),
                  "weight_sum": np.empty(n, np.float32), "n_obs": np.empty(n, np.int32), "level": np.empty(n, np.int32)}
        seen = 0
        with _progress_bar(n, 0, self.config.progress, "rebuild ivf from qdrant") as bar:
            for recs in self._scrolled(with_payload=True, with_vector=True, limit=4096):
                if seen + len(recs) > n:
                    raise StoreError(f"the Qdrant shards in {self.root} hold more points than they count ({n}): "
                                     f"the store is damaged")
                for i, r in enumerate(recs, start=seen):
                    point_ids[i] = int(r.id)
                    v = r.vector[""] if isinstance(r.vector, dict) else r.vector
                    emb[i] = v
                    (arrays["xyz"][i], arrays["rgb"][i], arrays["weight_sum"][i], arrays["n_obs"][i],
                     arrays["level"][i]) = _decoded_payload(r.payload)
                seen += len(recs)
                bar.update(len(recs))
        if seen != n:
            raise StoreError(f"read {seen} points back from the Qdrant shards in {self.root}, expected {n}: the store "
                             f"is damaged")
        return emb, arrays, point_ids

    # --- queries

    def search(self, queries, *, threshold=None, limit=None, filter: StoreFilter | None = None,
               with_payload: bool = False) -> list[Hits]:
        """Gaussians whose cosine similarity to each query reaches `threshold`, best first,
        at most `limit` of them (at least one of the two must be given).

        queries [D] or [Q, D]; threshold and limit: one value or one per query. Returns one
        Hits per query. with_payload adds xyz, rgb, weight_sum, n_obs, level.
        """
        Q, thr, lim = _search_args(queries, threshold, limit, self.dim)
        self._require_complete()
        if self.config.resolved_index() == "ivf":
            ivf = self._ensure_ivf()
            margin = ivf.meta["margin"] if self.config.ivf_margin is None else self.config.ivf_margin
            return _ivf_hits(ivf, Q, thr, lim, filter, margin, with_payload)
        return self._qdrant_search(Q, thr, lim, filter, with_payload)

    def _require_complete(self):
        pop = self.manifest.get("population")
        if pop is None:
            raise StoreError(f"the store at {self.root} is empty: populate it first")
        if not pop.get("complete"):
            raise StoreError(f"the store at {self.root} was populated {pop['done']} of {pop['n_total']} points and "
                             f"then interrupted: call populate() again with the same inputs to finish it")

    def _qdrant_filter(self, filt: StoreFilter | None):
        qe = self._qe
        if filt is None or filt.is_empty():
            return None
        must = []
        if filt.levels() is not None:
            must.append(qe.FieldCondition(key="level", match=qe.MatchAny(filt.levels())))
        if filt.min_weight_sum is not None:
            must.append(qe.FieldCondition(key="weight_sum", range=qe.RangeFloat(gte=float(filt.min_weight_sum))))
        if filt.min_n_obs is not None:
            must.append(qe.FieldCondition(key="n_obs", range=qe.RangeFloat(gte=float(filt.min_n_obs))))
        return qe.Filter(must=must)

    def _search_params(self):
        qe, c = self._qe, self.config
        quant = None
        if c.quantization != "none":
            quant = qe.QuantizationSearchParams(rescore=c.rescore, oversampling=c.oversampling)
        return qe.SearchParams(hnsw_ef=c.hnsw_ef, exact=c.resolved_index() == "exact", quantization=quant)

    def _qdrant_search(self, Q, thr, lim, filt, with_payload):
        """Each shard answers every query; per query, their best `limit` together."""
        qe = self._qe
        f = self._qdrant_filter(filt)
        params = self._search_params()
        per_shard = []
        for shard in self.shards:
            n = self._shard_count(shard)
            reqs = [qe.QueryRequest(limit=int(l) if l is not None else max(n, 1), query=qe.Query.Nearest(q.tolist()),
                                    score_threshold=None if t is None else float(t), filter=f, params=params,
                                    with_payload=with_payload)
                    for q, t, l in zip(Q, thr, lim)]
            per_shard.append(shard.query_batch(qe.QueryBatchRequest(reqs)))
        out = []
        for j, l in enumerate(lim):
            points = [p for answers in per_shard for p in answers[j]]
            if len(per_shard) > 1:
                points.sort(key=lambda p: -p.score)
                points = points[:l] if l is not None else points
            out.append(_hits_from_points(points, with_payload))
        return out

    def retrieve(self, ids, with_vectors: bool = False) -> dict[str, np.ndarray]:
        """Payload (and vectors) of the given Gaussians, read from Qdrant. Unknown ids raise."""
        ids = np.asarray(ids, np.int64).ravel()
        asked = [int(i) for i in ids]
        by_id = {int(r.id): r for shard in self.shards
                 for r in shard.retrieve(asked, with_payload=True, with_vector=with_vectors)}
        missing = [int(i) for i in ids if int(i) not in by_id]
        if missing:
            raise StoreError(f"Gaussian ids not in the store: {missing[:10]}{' ...' if len(missing) > 10 else ''} "
                             f"(it holds {self.count()} points)")
        ordered = [by_id[int(i)] for i in ids]
        out = _hits_from_points([_Scored(r) for r in ordered], True).payload
        out["ids"] = ids
        if with_vectors:
            out["vectors"] = np.asarray([r.vector[""] if isinstance(r.vector, dict) else r.vector for r in ordered],
                                        np.float32).reshape(len(ids), self.dim)
        return out

    def score(self, ids, queries) -> np.ndarray:
        """Cosine similarity of the given Gaussians to each query, without a search.

        ids [M] (Gaussian indices in the store); queries [D] or [Q, D] (any length).
        Returns [M, Q] float32, row i for ids[i]. Unknown ids raise. Use it to score known
        candidates against more vectors: LERF relevancy searches once for candidates, then
        scores them against the query and every negative in one call. index="ivf" scores
        from the IVF files (as search does); "hnsw" / "exact" let Qdrant score those ids.
        """
        Q = _as_queries(queries, self.dim)
        ids = _as_ids(ids)
        self._require_complete()
        if self.config.resolved_index() == "ivf":
            return self._ensure_ivf().score(ids, Q)
        qe = self._qe
        params = qe.SearchParams(exact=True)

        def query_chunk(chunk: list[int]):
            f = qe.Filter(must=[qe.HasIdCondition(set(chunk))])
            reqs = [qe.QueryRequest(limit=len(chunk), query=qe.Query.Nearest(q.tolist()), filter=f, params=params,
                                    with_payload=False) for q in Q]
            per_shard = [shard.query_batch(qe.QueryBatchRequest(reqs)) for shard in self.shards]
            return [[p for answers in per_shard for p in answers[j]] for j in range(len(Q))]

        return _scores_by_id(ids, Q.shape[0], query_chunk)

    def count(self) -> int:
        return sum(self._shard_count(shard) for shard in self.shards)

    def stored_ids(self) -> np.ndarray:
        """[M] int64, ascending: the Gaussian ids the store holds (read from Qdrant)."""
        got = [np.fromiter((int(r.id) for r in recs), np.int64, len(recs))
               for recs in self._scrolled(with_payload=False, with_vector=False, limit=65536)]
        return np.sort(np.concatenate([np.empty(0, np.int64), *got]))

    def info(self) -> dict:
        infos = [shard.info() for shard in self.shards]
        return {"backend": "edge", "path": str(self.root), "shards": self.manifest.get("shards"),
                "points": sum(i.points_count for i in infos), "segments": sum(i.segments_count for i in infos),
                "indexed_vectors": sum(i.indexed_vectors_count for i in infos), "index": self.config.resolved_index(),
                "provenance": self.manifest["provenance"], "population": self.manifest.get("population")}

    def close(self) -> None:
        self._close_shards()
        self._ivf = None
        if getattr(self, "_owner", None) is not None:
            self._owner.close()  # releases the lock
            self._owner = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ReadOnlyEdgeStore:
    """An embedded store's IVF index, searched without opening its Qdrant shard.

    Qdrant Edge lets one process own a shard; the IVF index beside it (`<path>/ivf`) is
    plain files that the owner only ever replaces atomically, so any number of other
    processes can memory-map and search it while the owner runs. It answers `search`
    (threshold / limit, payload filters), `score` and `count` exactly as the owner does;
    anything that writes, and `retrieve` (which reads Qdrant), need the owner.
    Open it with `open_store(config, provenance, read_only=True)`.

    Refused (StoreError): a folder that is not a store, another checkpoint or encoder, an
    unfinished population, a store indexed inside Qdrant ("hnsw" / "exact": only its owner
    can search it), and an IVF index older than the last population (the owner rebuilds
    it on its first search).
    """

    def __init__(self, path, provenance: Provenance):
        self.root = Path(path)
        self.provenance = provenance
        manifest = read_manifest(self.root)
        if manifest.get("format") != FORMAT:
            raise StoreError(f"{self.root} is not a lang-splat-vdb store (format {manifest.get('format')!r})")
        _check_provenance(manifest.get("provenance") or {}, provenance, str(self.root))
        pop = manifest.get("population")
        if pop is None:
            raise StoreError(f"the store at {self.root} is empty: populate it first")
        if not pop.get("complete"):
            raise StoreError(f"the store at {self.root} holds {pop.get('done')} of {pop.get('n_total')} points: it is "
                             f"still being populated, or that was interrupted. Let the population finish, or run it "
                             f"again with the same inputs")
        index = (manifest.get("engine") or {}).get("index", "ivf")
        if index not in ("ivf", "auto"):
            raise StoreError(f"the store at {self.root} is indexed with {index!r} inside Qdrant, which only its owning "
                             f"process can search; query through that process (e.g. a running `lsvdb serve`)")
        try:
            meta = json.loads((self.root / "ivf" / "meta.json").read_text())
        except (OSError, json.JSONDecodeError):
            meta = None
        if meta is None or meta.get("generation") != manifest.get("generation"):
            raise StoreError(f"the IVF index in {self.root / 'ivf'} is missing or older than the store's last "
                             f"population; its owner rebuilds it on its first search: search through the owner "
                             f"once, or close it")
        self.manifest = manifest
        self.dim = int(manifest["dim"])
        try:
            self._ivf: IvfIndex | None = IvfIndex(self.root / "ivf")
        except StoreError:
            raise
        except (OSError, ValueError) as e:
            raise StoreError(f"the IVF index in {self.root / 'ivf'} is damaged ({e}); its owner rebuilds it on its "
                             f"first search") from e
        self.margin = float(self._ivf.meta["margin"])

    def _index(self) -> IvfIndex:
        if self._ivf is None:
            raise StoreError(f"the read-only store at {self.root} is closed")
        return self._ivf

    def search(self, queries, *, threshold=None, limit=None, filter: StoreFilter | None = None,
               with_payload: bool = False) -> list[Hits]:
        """As EdgeStore.search."""
        Q, thr, lim = _search_args(queries, threshold, limit, self.dim)
        return _ivf_hits(self._index(), Q, thr, lim, filter, self.margin, with_payload)

    def score(self, ids, queries) -> np.ndarray:
        """As EdgeStore.score."""
        return self._index().score(_as_ids(ids), _as_queries(queries, self.dim))

    def count(self) -> int:
        return self._index().n

    def stored_ids(self) -> np.ndarray:
        """As EdgeStore.stored_ids (from the IVF files)."""
        return np.sort(np.asarray(self._index().ids, np.int64))

    def close(self) -> None:
        self._ivf = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass
class _Scored:
    """A retrieved record seen as a scored point (score 1), to share the payload decoding."""

    rec: object
    score: float = 1.0

    @property
    def id(self):
        return self.rec.id

    @property
    def payload(self):
        return self.rec.payload


# ----------------------------------------------------------------------------- remote Qdrant


class RemoteStore:
    """A Qdrant server or cluster through qdrant-client (or its local mode, for tests).

    The provenance and population progress live in the collection's metadata. Queries use
    the server's own index (HNSW by default, or exact), with its quantization if configured.
    """

    def __init__(self, config: StoreConfig, provenance: Provenance, create: bool = True):
        from qdrant_client import QdrantClient

        self.config = config
        self.provenance = provenance
        self.dim = int(provenance.encoder_dim)
        self.name = config.collection
        self.last_population_timings: dict[str, float] = {}
        if config.resolved_index() == "ivf":
            raise StoreError("index='ivf' is for the edge backend (its files sit beside the shard); a remote store "
                             "uses the server's index: index='hnsw' or 'exact'")
        timeout = max(1, int(math.ceil(config.timeout_s)))
        if config.url and config.url.startswith(("http://", "https://")):
            self.where = config.url
            self.client = QdrantClient(url=config.url, api_key=config.api_key, timeout=timeout,
                                       check_compatibility=False)
        elif config.url == ":memory:":
            self.where = ":memory:"
            self.client = QdrantClient(location=":memory:")
        elif config.url is None and config.path is not None:
            self.where = str(config.path)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.client = QdrantClient(path=str(config.path))
        else:
            raise StoreError(f"StoreConfig.url={config.url!r}: give http(s)://host:port of a Qdrant server, ':memory:', "
                             f"or no url and a path (qdrant-client's local mode, for tests)")
        exists = self._call("check the collection", self.client.collection_exists, self.name)
        if exists:
            meta = (self._call("read the collection", self.client.get_collection, self.name).config.metadata or {})
            rec = meta.get(_MANIFEST_KEY)
            if rec is None:
                raise StoreError(f"collection {self.name!r} at {self.where} was not made by lang-splat-vdb (no "
                                 f"'{_MANIFEST_KEY}' metadata); choose another StoreConfig.collection")
            _check_provenance(rec["provenance"], provenance, f"{self.where} collection {self.name!r}")
            self.manifest = rec
            pop = rec.get("population") or {}
            have = self.count()
            if have < int(pop.get("done", 0)):
                raise StoreError(f"collection {self.name!r} holds {have} points but its record says {pop['done']} were "
                                 f"stored: it was changed outside lang-splat-vdb; delete it and populate again")
        elif not create:
            raise StoreError(f"no collection {self.name!r} at {self.where}: populate it first (or check "
                             f"StoreConfig.collection)")
        else:
            self.manifest = {"format": FORMAT, "provenance": dataclasses.asdict(provenance), "dim": self.dim,
                             "distance": "cosine", "payload_layout": PAYLOAD_LAYOUT, "generation": 0,
                             "population": None}
            self._create()

    def _call(self, what: str, fn, *args, **kwargs):
        """fn(*args, **kwargs) with retries on transport errors, and a clear error at the end."""
        import httpx
        from qdrant_client.http.exceptions import ResponseHandlingException, UnexpectedResponse

        delay = 0.2
        for attempt in range(max(1, self.config.retries)):
            try:
                return fn(*args, **kwargs)
            except (ResponseHandlingException, httpx.TransportError, ConnectionError) as e:
                last = e
                if attempt + 1 < self.config.retries:
                    time.sleep(delay)
                    delay *= 2
            except UnexpectedResponse as e:
                if e.status_code in (401, 403):
                    raise StoreError(f"Qdrant at {self.where} refused the API key ({e.status_code}) while trying to "
                                     f"{what}: check StoreConfig.api_key") from e
                raise StoreError(f"Qdrant at {self.where} answered {e.status_code} while trying to {what}: "
                                 f"{e.content[:300]!r}") from e
        raise StoreError(f"cannot reach Qdrant at {self.where} to {what} after {self.config.retries} attempts "
                         f"(timeout {self.config.timeout_s:g} s each): {last}. Is the server running and the url right?") from last

    def _create(self):
        from qdrant_client import models

        c = self.config
        quant = None
        if c.quantization == "int8":
            quant = models.ScalarQuantization(scalar=models.ScalarQuantizationConfig(type=models.ScalarType.INT8,
                                                                                       quantile=0.99, always_ram=True))
        elif c.quantization == "product":
            quant = models.ProductQuantization(product=models.ProductQuantizationConfig(
                compression=models.CompressionRatio(c.product_compression), always_ram=True))
        elif c.quantization == "binary":
            quant = models.BinaryQuantization(binary=models.BinaryQuantizationConfig(always_ram=True))
        vectors = models.VectorParams(size=self.dim, distance=models.Distance.COSINE, on_disk=c.on_disk,
                                      datatype=models.Datatype.FLOAT16 if c.datatype == "float16" else None)
        hnsw = models.HnswConfigDiff(m=c.hnsw_m if c.resolved_index() == "hnsw" else 0,
                                     ef_construct=c.hnsw_ef_construct, full_scan_threshold=c.hnsw_full_scan_threshold)
        self._call("create the collection", self.client.create_collection, self.name, vectors_config=vectors,
                   shard_number=c.shard_number, replication_factor=c.replication_factor,
                   write_consistency_factor=c.write_consistency_factor, hnsw_config=hnsw,
                   quantization_config=quant, metadata={_MANIFEST_KEY: self.manifest})
        for fname, schema in (("level", models.PayloadSchemaType.INTEGER), ("n_obs", models.PayloadSchemaType.INTEGER),
                              ("weight_sum", models.PayloadSchemaType.FLOAT)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # local mode warns that it has no payload indexes
                self._call("index the payload", self.client.create_payload_index, self.name, fname, schema)

    def _save_manifest(self):
        self._call("record progress", self.client.update_collection, self.name, metadata={_MANIFEST_KEY: self.manifest})

    def populate(self, embeddings, *, xyz, rgb, weight_sum, n_obs, level=0, ids=None,
                 overwrite: bool = False) -> None:
        """As EdgeStore.populate; progress is recorded in the collection metadata per batch
        (the server acknowledges a batch once it is in its write-ahead log)."""
        from qdrant_client import models

        emb, arrays, point_ids = _validated_inputs(embeddings, xyz, rgb, weight_sum, n_obs, level, self.dim, ids)
        n = emb.shape[0]
        fp = _fingerprint(emb, arrays["xyz"], point_ids)
        pop = _prior_population(self.manifest, fp, n, overwrite, f"collection {self.name!r} at {self.where}", "")
        if pop is None and self.manifest.get("population") is not None:
            self._call("drop the collection", self.client.delete_collection, self.name)
            self.manifest["population"] = None
            self._create()
        if pop is not None and pop.get("complete"):
            return
        start = _start_population(self.manifest, pop, fp, n)
        self._save_manifest()
        t0 = time.perf_counter()
        bs = int(self.config.batch_size)
        with _progress_bar(n, start, self.config.progress, "store") as bar:
            for s in range(start, n, bs):
                e = min(n, s + bs)
                block = _clean_block(emb[s:e], s)
                pids = list(range(s, e)) if point_ids is None else point_ids[s:e].tolist()
                batch = models.Batch(ids=pids, vectors=block.tolist(), payloads=_payload_dicts(arrays, s, e))
                self._call("upsert points", self.client.upsert, self.name, points=batch, wait=True)
                self.manifest["population"]["done"] = e
                self._save_manifest()
                bar.update(e - s)
        self.manifest["population"]["complete"] = True
        self._save_manifest()
        self.last_population_timings = {"upsert_s": time.perf_counter() - t0}

    def _filter(self, filt: StoreFilter | None):
        from qdrant_client import models

        if filt is None or filt.is_empty():
            return None
        must = []
        if filt.levels() is not None:
            must.append(models.FieldCondition(key="level", match=models.MatchAny(any=filt.levels())))
        if filt.min_weight_sum is not None:
            must.append(models.FieldCondition(key="weight_sum", range=models.Range(gte=float(filt.min_weight_sum))))
        if filt.min_n_obs is not None:
            must.append(models.FieldCondition(key="n_obs", range=models.Range(gte=float(filt.min_n_obs))))
        return models.Filter(must=must)

    def search(self, queries, *, threshold=None, limit=None, filter: StoreFilter | None = None,
               with_payload: bool = False) -> list[Hits]:
        """As EdgeStore.search."""
        from qdrant_client import models

        Q, thr, lim = _search_args(queries, threshold, limit, self.dim)
        self._require_complete()
        n = self.count()
        c = self.config
        quant = models.QuantizationSearchParams(rescore=c.rescore, oversampling=c.oversampling) \
            if c.quantization != "none" else None
        params = models.SearchParams(hnsw_ef=c.hnsw_ef, exact=c.resolved_index() == "exact", quantization=quant)
        f = self._filter(filter)
        reqs = [models.QueryRequest(query=q.tolist(), limit=int(l) if l is not None else max(n, 1),
                                    score_threshold=None if t is None else float(t), filter=f, params=params,
                                    with_payload=with_payload)
                for q, t, l in zip(Q, thr, lim)]
        res = self._call("search", self.client.query_batch_points, self.name, requests=reqs)
        return [_hits_from_points(r.points, with_payload) for r in res]

    def _require_complete(self):
        pop = self.manifest.get("population")
        if pop is None or not pop.get("complete"):
            raise StoreError(f"collection {self.name!r} at {self.where} is not fully populated "
                             f"({'empty' if pop is None else str(pop['done']) + ' of ' + str(pop['n_total'])}): "
                             f"call populate() (again, with the same inputs) first")

    def retrieve(self, ids, with_vectors: bool = False) -> dict[str, np.ndarray]:
        """As EdgeStore.retrieve."""
        ids = np.asarray(ids, np.int64).ravel()
        recs = self._call("retrieve points", self.client.retrieve, self.name, [int(i) for i in ids],
                          with_payload=True, with_vectors=with_vectors)
        by_id = {int(r.id): r for r in recs}
        missing = [int(i) for i in ids if int(i) not in by_id]
        if missing:
            raise StoreError(f"Gaussian ids not in the store: {missing[:10]}{' ...' if len(missing) > 10 else ''}")
        ordered = [by_id[int(i)] for i in ids]
        out = _hits_from_points([_Scored(r) for r in ordered], True).payload
        out["ids"] = ids
        if with_vectors:
            out["vectors"] = np.asarray([r.vector for r in ordered], np.float32).reshape(len(ids), self.dim)
        return out

    def score(self, ids, queries) -> np.ndarray:
        """As EdgeStore.score: the server scores the given ids (a has-id filter, exact), so no
        vectors travel."""
        from qdrant_client import models

        Q = _as_queries(queries, self.dim)
        ids = _as_ids(ids)
        self._require_complete()
        params = models.SearchParams(exact=True)

        def query_chunk(chunk: list[int]):
            f = models.Filter(must=[models.HasIdCondition(has_id=chunk)])
            reqs = [models.QueryRequest(query=q.tolist(), limit=len(chunk), filter=f, params=params, with_payload=False)
                    for q in Q]
            return [r.points for r in self._call("score points", self.client.query_batch_points, self.name,
                                                  requests=reqs)]

        return _scores_by_id(ids, Q.shape[0], query_chunk)

    def count(self) -> int:
        return int(self._call("count points", self.client.count, self.name, exact=True).count)

    def stored_ids(self) -> np.ndarray:
        """As EdgeStore.stored_ids."""
        got, offset = [], None
        while True:
            recs, offset = self._call("list the points", self.client.scroll, self.name, offset=offset, limit=65536,
                                      with_payload=False, with_vectors=False)
            got.append(np.fromiter((int(r.id) for r in recs), np.int64, len(recs)))
            if offset is None or not recs:
                return np.sort(np.concatenate(got))

    def info(self) -> dict:
        return {"backend": "remote", "url": self.where, "collection": self.name, "points": self.count(),
                "index": self.config.resolved_index(), "provenance": self.manifest["provenance"],
                "population": self.manifest.get("population")}

    def close(self) -> None:
        if getattr(self, "client", None) is not None:
            self.client.close()
            self.client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
