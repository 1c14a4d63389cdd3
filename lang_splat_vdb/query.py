"""Stage 7, query: text -> CLIP text embeddings -> the store's search -> matched Gaussians.

Two scoring modes (`mode=`):

- "cosine" (the paper): a Gaussian matches when cos(q, e) >= threshold, where q is the text
  embedding and e the Gaussian's lifted embedding. The right threshold depends on the
  encoder (CLIP's cosines between text and image sit in a narrow band whose position differs
  between models), so it has a per-encoder default: `default_threshold`.
- "relevancy" (LERF): score = min over negatives n of softmax(T * [cos(q, e), cos(n, e)])[0],
  T = 10, negatives "object", "things", "stuff", "texture" unless others are given. It is
  in [0, 1]; 0.5 means "as much like the query as like the closest negative". A Gaussian
  matches when its relevancy >= threshold (default 0.5).

How relevancy is computed from the store alone. With unit vectors,
softmax(T * [a, b])[0] = sigmoid(T * (a - b)), so

    relevancy(e) = sigmoid(T * min_n (q - n) . e)

and relevancy(e) >= r exactly when (q - n) . e >= logit(r) / T for every negative n. So
for any one negative n, the threshold search of the store along d = q - n (the store
normalises queries, so its threshold is logit(r) / (T |d|)) returns every match, and some
Gaussians that fail another negative. The search uses the negative closest to the query
(the shortest d: the highest threshold, most often the fewest candidates); then
`store.score` gives each candidate's cosine to q and to every negative in one call, and
the relevancy formula itself decides. Exact (as exact as the store's search and scores),
no vectors read back, and it works against a remote Qdrant as well. At r = 0.5 the search
is d . e >= 0, a half-space that can hold much of the scene: the store then scans all its
rows (see IvfIndex.full_scan_fraction) and `score` reads the candidates' rows once.

Composite queries (`parse_query`):
- "mug; kettle": several positives in one call, one set of matches (and objects) each.
- "chair but not the table": an exclusion. In cosine mode a Gaussian that matched "chair" is
  dropped when cos(table, e) >= cos(chair, e) (it is more like the table); exact, with one
  extra search at the lowest matched score. In relevancy mode the excluded phrase joins the
  negatives of that positive, which at any threshold >= 0.5 implies the same.
  Several exclusions: "chair but not the table, the sofa" (comma or " or ").

Text goes through `TextEmbedder`: batched, cached, and warning when a text is longer than
the encoder's context (77 tokens for CLIP; open_clip truncates the rest, so words past it
are ignored).
"""

from __future__ import annotations

import math
import re
import threading
import unicodedata
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Literal, Optional, Sequence

import numpy as np

Mode = Literal["cosine", "relevancy"]
MODES = ("cosine", "relevancy")

CANONICAL_NEGATIVES = ("object", "things", "stuff", "texture")
"""LERF's canonical negative phrases."""
RELEVANCY_TEMPERATURE = 10.0
"""LERF's softmax temperature on cosine similarities."""

MAX_QUERY_CHARS = 1000
"""Longer texts are refused: no CLIP context holds more than a few hundred characters."""

DEFAULT_COSINE_THRESHOLDS: dict[str, float] = {
    # LangSplat / the paper's value for CLIP ViT-B-16 (0.275 in its other setting).
    "ViT-B-16": 0.26,
    # The project's tiny test model (lang_splat_vdb.encode.TINY_CLIP_MODEL, the checkpoint of
    # its training.json, trained with scene crops). Swept on the six default evaluation scenes
    # with Felzenszwalb masks (`lsvdb eval --variants masks`, session 7): see the README's
    # "Evaluation". On the "small" scene (seed 0) 0.40 and 0.45 find cat, astronaut and cells
    # inside their boxes, 0.50 loses the cat; moon and coins are found at none of them.
    # Re-sweep after retraining.
    "LSVDB-Tiny": 0.45,
    # Oracle runs (LookupTextEncoder): an object's Gaussians carry its concept's own vector
    # (cosine ~1), other concepts' vectors are random (|cosine| ~ 1 / sqrt(D)).
    "oracle-concepts": 0.5,
}
"""Default cosine threshold per open_clip model name."""
FALLBACK_COSINE_THRESHOLD = 0.26
DEFAULT_RELEVANCY_THRESHOLD = 0.5


def default_threshold(model_name: str, mode: Mode = "cosine") -> float:
    """The threshold a query uses when none is given.

    cosine: DEFAULT_COSINE_THRESHOLDS[model_name], else 0.26 (CLIP's usual band) with a
    warning that it was not calibrated. relevancy: 0.5 for every encoder (the score is
    already relative to the negatives).
    """
    _check_mode(mode)
    if mode == "relevancy":
        return DEFAULT_RELEVANCY_THRESHOLD
    if model_name in DEFAULT_COSINE_THRESHOLDS:
        return DEFAULT_COSINE_THRESHOLDS[model_name]
    warnings.warn(
        f"no calibrated cosine threshold for encoder {model_name!r}; using {FALLBACK_COSINE_THRESHOLD} "
        f"(CLIP ViT-B-16's). Pass threshold= (or --threshold) chosen on a few queries of your scene."
    )
    return FALLBACK_COSINE_THRESHOLD


def relevancy(cos_query, cos_negatives, temperature: float = RELEVANCY_TEMPERATURE) -> np.ndarray:
    """LERF's relevancy from cosine similarities (the reference formula).

    Args:
        cos_query: [M] cos(q, e).
        cos_negatives: [M, K] cos(n_k, e).
    Returns:
        [M] min over k of softmax(T * [cos_query, cos_negatives[:, k]])[0].
    """
    cq = np.asarray(cos_query, dtype=np.float64)[:, None]
    cn = np.asarray(cos_negatives, dtype=np.float64)
    if cn.ndim != 2 or cn.shape[0] != cq.shape[0]:
        raise ValueError(f"cos_negatives must be [M, K] with M = {cq.shape[0]}, got shape {cn.shape}")
    if cn.shape[1] == 0:
        raise ValueError("relevancy needs at least one negative")
    a, b = temperature * cq, temperature * cn
    top = np.maximum(a, b)
    soft = np.exp(a - top) / (np.exp(a - top) + np.exp(b - top))
    return soft.min(axis=1)


# ----------------------------------------------------------------------------- parsing


@dataclass(frozen=True)
class QueryPart:
    """One positive phrase of a query and the phrases excluded from it."""

    positive: str
    excluded: tuple[str, ...] = ()


_BUT_NOT = re.compile(r"\s+but\s+not\s+", re.IGNORECASE)
_OR = re.compile(r"\s*,\s*|\s+or\s+", re.IGNORECASE)


def parse_query(text: str, max_chars: int = MAX_QUERY_CHARS) -> list[QueryPart]:
    """Split a query into positives and exclusions.

    "mug; kettle" -> [QueryPart("mug"), QueryPart("kettle")];
    "chair but not the table" -> [QueryPart("chair", ("the table",))];
    "chair but not the table, the sofa" -> two exclusions (comma or " or " between them).
    Whitespace is collapsed; repeated positives are kept once.

    Raises ValueError for text that is not a string, is empty or only spaces, longer than
    max_chars, or has a part with nothing before "but not".
    """
    if not isinstance(text, str):
        raise ValueError(f"query text must be a string, got {type(text).__name__}")
    if len(text) > max_chars:
        raise ValueError(
            f"query text is {len(text)} characters; at most {max_chars} are accepted (CLIP reads only its first "
            f"~77 tokens, a few hundred characters). Ask for one thing at a time, or several separated by ';'."
        )
    # Control and format characters (NUL, escape sequences, zero-width spaces, BOMs) are
    # taken as spaces: nothing invisible counts as text, and none reaches a terminal. (After
    # the length check: a 5 MB text is refused without a pass over its characters.)
    text = "".join(" " if unicodedata.category(c) in ("Cc", "Cf") else c for c in text)
    if not text.strip():
        raise ValueError("query text is empty; give what to look for, e.g. 'bear' or 'mug; kettle'")
    parts, seen = [], set()
    for raw in text.split(";"):
        raw = " ".join(raw.split())
        if not raw:
            continue
        pieces = _BUT_NOT.split(" " + raw + " ", maxsplit=1) if _BUT_NOT.search(" " + raw + " ") else [raw]
        positive = pieces[0].strip()
        excluded: tuple[str, ...] = ()
        if len(pieces) == 2:
            excluded = tuple(dict.fromkeys(p.strip() for p in _OR.split(pieces[1]) if p.strip()))
        if not positive:
            raise ValueError(f"query part {raw!r} has nothing to look for before 'but not'; write e.g. 'chair but not the table'")
        if positive.lower() in seen:
            continue
        seen.add(positive.lower())
        parts.append(QueryPart(positive, excluded))
    if not parts:
        raise ValueError(f"query text {text!r} holds no phrase (only separators); give e.g. 'mug; kettle'")
    return parts


# ----------------------------------------------------------------------------- text embeddings


class TextEmbedder:
    """Text -> unit embeddings through an encoder's text tower, batched and cached.

    Args:
        encoder: anything with `encode_text(list[str]) -> [T, D]` (e.g.
            `lang_splat_vdb.encode.OpenCLIPEncoder`), and ideally `tokenizer` (for the token
            limit), `model_name` and `embed_dim`.
        batch_size: texts per forward pass.
        cache_size: texts whose embeddings are kept (LRU); the canonical negatives and
            repeated queries then cost nothing.

    Thread-safe: one lock around the encoder (its forward pass is not re-entrant on every
    device) and the cache.
    """

    def __init__(self, encoder, batch_size: int = 64, cache_size: int = 1024):
        self.encoder = encoder
        self.batch_size = int(batch_size)
        self.model_name = str(getattr(encoder, "model_name", type(encoder).__name__))
        self.embed_dim = getattr(encoder, "embed_dim", None)
        tok = getattr(encoder, "tokenizer", None)
        self.tokenizer = tok
        self.context_length = getattr(tok, "context_length", None)
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._cache_size = int(cache_size)
        self._lock = threading.Lock()

    def token_count(self, text: str) -> Optional[int]:
        """Tokens the text takes in the context, start and end tokens included (None when the
        tokenizer cannot tell)."""
        encode = getattr(self.tokenizer, "encode", None)
        if encode is None:
            return None
        try:
            return len(encode(text)) + 2
        except Exception:  # noqa: BLE001  a tokenizer without a plain encode(str)
            return None

    def length_warnings(self, texts: Sequence[str]) -> list[str]:
        """A message per text longer than the encoder's context (it would be truncated)."""
        out = []
        if not self.context_length:
            return out
        for t in texts:
            n = self.token_count(t)
            if n is not None and n > self.context_length:
                out.append(
                    f"{t[:60]!r}{'...' if len(t) > 60 else ''} is {n} tokens; {self.model_name} reads "
                    f"{self.context_length} (start and end included), so the rest is ignored"
                )
        return out

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        """[T] texts -> [T, D] float32 unit vectors (rows in the order given)."""
        texts = [texts] if isinstance(texts, str) else list(texts)
        with self._lock:
            missing = list(dict.fromkeys(t for t in texts if t not in self._cache))
            for msg in self.length_warnings(missing):
                warnings.warn(msg)
            for s in range(0, len(missing), self.batch_size):
                chunk = missing[s : s + self.batch_size]
                emb = self.encoder.encode_text(chunk)
                if hasattr(emb, "detach"):
                    emb = emb.detach().float().cpu().numpy()
                emb = np.asarray(emb, dtype=np.float32)
                if emb.ndim != 2 or emb.shape[0] != len(chunk):
                    raise ValueError(f"the encoder returned shape {emb.shape} for {len(chunk)} texts; expected [T, D]")
                emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
                for t, e in zip(chunk, emb):
                    self._cache[t] = e
            out = np.stack([self._cache[t] for t in texts]) if texts else np.zeros((0, self.embed_dim or 0), np.float32)
            for t in texts:
                self._cache.move_to_end(t)
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        if self.embed_dim is None and len(out):
            self.embed_dim = int(out.shape[1])
        return out


class LookupTextEncoder:
    """A text encoder of a fixed vocabulary: each phrase's vector from a table.

    The text side of oracle semantics (`lsvdb embed --semantics oracle`, synthetic scenes:
    ground-truth masks, one fixed vector per concept), so that queries can be checked
    without any trained model. Phrases match case-insensitively, whitespace collapsed and a
    leading article ("a", "an", "the") dropped; an unknown phrase is a ValueError that
    lists the vocabulary.
    """

    def __init__(self, phrases: Sequence[str], vectors, model_name: str = "lookup"):
        vectors = np.asarray(vectors, dtype=np.float32)
        if vectors.ndim != 2 or vectors.shape[0] != len(phrases):
            raise ValueError(f"vectors must be [len(phrases)={len(phrases)}, D], got shape {vectors.shape}")
        self.phrases = [str(p) for p in phrases]
        self.vectors = vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)
        self.index = {self._key(p): i for i, p in enumerate(self.phrases)}
        self.model_name = model_name
        self.embed_dim = int(vectors.shape[1])
        self.tokenizer = None

    @staticmethod
    def _key(text: str) -> str:
        words = text.lower().split()
        if len(words) > 1 and words[0] in ("a", "an", "the"):
            words = words[1:]
        return " ".join(words)

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        rows = []
        for t in texts:
            k = self._key(t)
            if k not in self.index:
                raise ValueError(f"{t!r} is not in this run's vocabulary (an oracle run knows only {self.phrases})")
            rows.append(self.index[k])
        return self.vectors[rows]

    def save(self, path) -> None:
        np.savez(path, phrases=np.array(self.phrases), vectors=self.vectors, model_name=np.array(self.model_name))

    @classmethod
    def load(cls, path) -> "LookupTextEncoder":
        with np.load(path, allow_pickle=False) as z:
            return cls([str(p) for p in z["phrases"]], z["vectors"], str(z["model_name"]))


# ----------------------------------------------------------------------------- search


@dataclass
class Matches:
    """The Gaussians that matched one positive phrase, best first.

    label: the positive phrase. excluded: phrases excluded from it ("but not").
    ids: [M] int64 point ids of the store. scores: [M] float32 (cosine or relevancy, see mode).
    """

    label: str
    excluded: tuple[str, ...]
    ids: np.ndarray
    scores: np.ndarray
    mode: str
    threshold: float

    def __len__(self) -> int:
        return len(self.ids)


@dataclass
class QueryResult:
    """`search_text`'s answer: one Matches per positive, in the order of the query, plus the
    messages a user should see (truncated texts) and where the time went (seconds)."""

    matches: list[Matches]
    warnings: list[str] = field(default_factory=list)
    text_s: float = 0.0
    search_s: float = 0.0


def check_threshold(threshold, mode: Mode) -> Optional[float]:
    """The threshold as a float (None stays None), or ValueError saying the valid range."""
    if threshold is None:
        return None
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float, np.floating, np.integer)):
        raise ValueError(f"threshold must be a number, got {threshold!r}")
    t = float(threshold)
    lo, hi = (-1.0, 1.0) if mode == "cosine" else (0.0, 1.0)
    if not (math.isfinite(t) and lo <= t <= hi):
        what = "a cosine similarity" if mode == "cosine" else "a relevancy score"
        raise ValueError(f"threshold {threshold!r} is outside [{lo:g}, {hi:g}] ({what}, mode {mode!r})")
    return t


def check_limit(limit, n_max: Optional[int] = None) -> Optional[int]:
    """The limit as an int (None stays None), or ValueError: it must be in [1, n_max]."""
    if limit is None:
        return None
    if isinstance(limit, bool) or not isinstance(limit, (int, np.integer)):
        raise ValueError(f"limit must be a whole number of Gaussians, got {limit!r}")
    if limit < 1:
        raise ValueError(f"limit must be >= 1 (the most Gaussians to return), got {limit}")
    if n_max is not None and limit > n_max:
        raise ValueError(f"limit {limit} is more than the {n_max} Gaussians the store holds; give at most {n_max} (or none)")
    return int(limit)


def search_text(
    store,
    embedder: TextEmbedder,
    text: str | Sequence[QueryPart],
    *,
    mode: Mode = "cosine",
    threshold: Optional[float] = None,
    limit: Optional[int] = None,
    negatives: Sequence[str] = CANONICAL_NEGATIVES,
    temperature: float = RELEVANCY_TEMPERATURE,
    filter=None,
) -> QueryResult:
    """Search the store for each positive of a query (see the module docstring).

    Args:
        store: a `lang_splat_vdb.store.VectorStore` (only its `search` is used).
        embedder: the text side of the encoder that made the store's embeddings.
        text: the query ("bear", "mug; kettle", "chair but not the table") or parsed parts.
        mode: "cosine" or "relevancy".
        threshold: cosine in [-1, 1] or relevancy in [0, 1]; None: `default_threshold`.
            For a pure top-`limit` query in cosine mode pass -1.
        limit: at most this many Gaussians per positive (the best ones); None: all that pass.
        negatives: relevancy's negative phrases.
        temperature: relevancy's T.
        filter: a `lang_splat_vdb.store.StoreFilter` on the payload, or None.
    Returns:
        QueryResult with one Matches per positive.
    """
    import time

    _check_mode(mode)
    parts = parse_query(text) if isinstance(text, str) else list(text)
    threshold = check_threshold(threshold, mode)
    if threshold is None:
        threshold = default_threshold(embedder.model_name, mode)
    limit = check_limit(limit)
    negatives = tuple(negatives)
    if mode == "relevancy":
        if not negatives and not any(p.excluded for p in parts):
            raise ValueError("relevancy needs at least one negative phrase (the canonical ones are "
                             f"{CANONICAL_NEGATIVES}); use mode='cosine' for none")
        if not (math.isfinite(temperature) and temperature > 0):
            raise ValueError(f"temperature must be > 0, got {temperature!r}")

    t0 = time.perf_counter()
    texts = [p.positive for p in parts] + [x for p in parts for x in p.excluded]
    if mode == "relevancy":
        texts += list(negatives)
    warn = embedder.length_warnings(list(dict.fromkeys(texts)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the messages are returned instead
        vec = dict(zip(texts, embedder(texts)))
    t1 = time.perf_counter()
    if mode == "cosine":
        matches = _cosine_matches(store, parts, vec, threshold, limit, filter)
    else:
        matches = _relevancy_matches(store, parts, vec, negatives, threshold, limit, temperature, filter)
    return QueryResult(matches, warn, text_s=t1 - t0, search_s=time.perf_counter() - t1)


def _cosine_matches(store, parts, vec, threshold, limit, filt) -> list[Matches]:
    Q = np.stack([vec[p.positive] for p in parts])
    hits = store.search(Q, threshold=threshold, limit=limit, filter=filt)
    ids = [np.asarray(h.ids, np.int64) for h in hits]
    scores = [np.asarray(h.scores, np.float32) for h in hits]
    # Exclusions: a match e of positive p is dropped when cos(x, e) >= cos(p, e). Searching x
    # down to the lowest score among p's matches finds every such e (any e it misses has
    # cos(x, e) below all of p's scores), with its exact cos(x, e).
    jobs = [(i, x) for i, p in enumerate(parts) for x in p.excluded if len(ids[i])]
    if jobs:
        Qx = np.stack([vec[x] for _, x in jobs])
        floors = [float(max(scores[i].min(), -1.0)) for i, _ in jobs]
        for (i, _), h in zip(jobs, store.search(Qx, threshold=floors, filter=filt)):
            common, a, b = np.intersect1d(ids[i], np.asarray(h.ids, np.int64), assume_unique=True, return_indices=True)
            beaten = a[np.asarray(h.scores, np.float32)[b] >= scores[i][a]]
            if len(beaten):
                keep = np.ones(len(ids[i]), bool)
                keep[beaten] = False
                ids[i], scores[i] = ids[i][keep], scores[i][keep]
    return [Matches(p.positive, p.excluded, ids[i], scores[i], "cosine", threshold) for i, p in enumerate(parts)]


def _relevancy_matches(store, parts, vec, negatives, threshold, limit, temperature, filt) -> list[Matches]:
    # logit(r) / T: the margin every (q - n) . e must reach. r = 0 passes everything, r = 1 nothing.
    if threshold <= 0.0:
        margin = -np.inf
    elif threshold >= 1.0:
        margin = np.inf
    else:
        margin = math.log(threshold / (1.0 - threshold)) / temperature
    # One search per positive, along d = q - n for its closest negative n: relevancy >= r
    # needs d . e >= margin, so every match is among the candidates it returns; the
    # closest negative gives the shortest d, the highest cosine threshold margin / |d| and
    # so (most often) the fewest candidates. The candidates' exact relevancy then comes
    # from their cosines to q and every negative, in one `store.score` call.
    plans, vectors, thresholds = [], [], []
    for p in parts:
        q = vec[p.positive]
        # A negative spelled like the query would score 0.5 everywhere: it is skipped.
        negs = [n for n in dict.fromkeys(tuple(negatives) + p.excluded) if n.strip().lower() != p.positive.lower()]
        N = np.stack([vec[n] for n in negs]) if negs else np.zeros((0, len(q)), np.float32)
        d_norm = np.linalg.norm(q[None] - N, axis=1)
        # a negative that embeds like the query caps relevancy at 0.5 (its softmax is even)
        capped = bool((d_norm < 1e-6).any())
        if margin == np.inf or (capped and threshold > 0.5) or not negs:
            plans.append((N, None))
            continue
        far = np.flatnonzero(d_norm >= 1e-6)
        if len(far) == 0 or margin == -np.inf:  # nothing to cut on: every Gaussian is a candidate
            d, cut = q, -1.0
        else:
            k = far[np.argmin(d_norm[far])]
            d, cut = (q - N[k]) / d_norm[k], float(np.clip(margin / d_norm[k], -1.0, 1.0))
        plans.append((N, len(vectors)))
        vectors.append(d)
        thresholds.append(cut)
    hits = store.search(np.stack(vectors), threshold=thresholds, filter=filt) if vectors else []
    out = []
    for p, (N, j) in zip(parts, plans):
        ids, score = np.empty(0, np.int64), np.empty(0)
        if j is not None and len(hits[j]):
            ids = np.asarray(hits[j].ids, np.int64)
            S = store.score(ids, np.concatenate([vec[p.positive][None], N]))  # [M, 1 + K] cosines
            score = relevancy(S[:, 0], S[:, 1:], temperature)
            keep = np.flatnonzero(score >= threshold)
            ids, score = ids[keep], score[keep]
        order = np.argsort(-score, kind="stable")
        if limit is not None:
            order = order[:limit]
        out.append(Matches(p.positive, p.excluded, ids[order], score[order].astype(np.float32), "relevancy", threshold))
    return out


def _check_mode(mode) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be 'cosine' or 'relevancy', got {mode!r}")
