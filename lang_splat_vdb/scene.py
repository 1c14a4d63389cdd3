"""A mapped run: a Gaussian scene whose Gaussians carry language embeddings in a store, on
disk (written by `embed_ply` / `embed_nerfstudio`, i.e. `lsvdb embed`) and loaded for
queries (`Scene.open(run_dir).query("bear") -> list[Object]`).

The run folder
--------------
    RUN/
      lsvdb_run.json      what the run is (below); written last, so a folder without it
                          is an embedding that did not finish
      scene.ply           the Gaussians, standard 3DGS PLY, in the model frame (PLY runs;
                          a nerfstudio run reads them from its checkpoint instead)
      store/              the vector store (Qdrant Edge + its IVF index; store.py), unless
                          lsvdb_run.json names a remote Qdrant. Point id = Gaussian id, for
                          the Gaussians some mask saw (the others have no embedding, are not
                          stored, and queries never return them)
      semantics2d/        cache of the 2D masks and mask embeddings per image
      text_table.npz      (oracle runs only) the phrase -> vector table of their encoder

    lsvdb_run.json:
      format, version     "lang-splat-vdb/mapped-run", 1
      scene               {"kind": "ply", "path": "scene.ply", "n_gaussians", "sha256"} or
                          {"kind": "nerfstudio", "config": path of config.yml (relative to
                          RUN when inside it), "step", "fingerprint", "n_gaussians"}
      frames              {"model": "capture" | "original" | "training",
                           "model_to_capture": 4x4, "capture_to_training": 4x4 or null}
      dataset             the dataset folder that was embedded (for the record)
      encoder             {"kind": "open_clip", "model_name", "pretrained", "embed_dim",
                           "name"} or {"kind": "lookup", "path", "embed_dim", "name"}
      store               {"backend", "path" (relative to RUN), "url", "collection",
                           "index"}; never an API key (give it at open, or
                           $LSVDB_QDRANT_API_KEY)
      provenance          the store's Provenance (checkpoint hash, encoder name and dim)
      n_embedded          Gaussians that carry an embedding (n_obs >= 1)
      embedded_ids        null (reserved: a store holding a subset of the Gaussians)
      mapping             how it was made: semantics, masks and encoder settings, K, level,
                          views, seconds
      query               {"cosine_threshold": null or the run's default}

A nerfstudio run of langsplat-vdb (``ns-train langsplat-vdb``, store in RUN/store, no
lsvdb_run.json) opens as a mapped run too: its config.yml says the encoder and the store.

Frames
------
- capture frame: the frame of the dataset's camera poses as written in its transforms.json
  (for COLMAP data processed by ns-process-data this *includes* its "applied_transform":
  it is transforms.json's frame, not COLMAP's). Metres if the capture was metric. Every
  coordinate the query side reports is in this frame unless the training frame is asked for.
- training frame: nerfstudio's normalised frame (dataparser_transforms.json: x_train =
  scale * (A @ x_original + t)), where a nerfstudio run's Gaussians and its viewer live.
- original frame: nerfstudio's "original data coordinates" (COLMAP's frame for COLMAP
  data): capture = applied_transform @ original.
- model frame: whatever frame the Gaussians are stored in (scene.ply or the checkpoint): one
  of the three. `model_to_capture` is a similarity (rotation, uniform scale, translation).

The maps between them are stage 1's (`lang_splat_vdb.reconstruct`): `DataparserTransform`
(dataparser_transforms.json + the dataset's applied_transform, from `applied_transform_of`)
gives `capture_to_training` as a [4, 4] matrix, which lsvdb_run.json records with its inverse;
`apply_map` and `similarity` apply and decompose such matrices. The store's payload xyz is in
the capture frame too, for PLY runs and nerfstudio runs alike (`Scene.xyz` equals it).

Query side: the xyz (capture frame), colour and opacity of every Gaussian are held in arrays
indexed by Gaussian id, so a query reads only ids and scores from the store (payload read
back per hit costs ~37 us at 1M points, design.md).

One process may own an embedded store (Qdrant Edge locks it). `Scene.open` takes the store
when it can; when another process owns it (a running `lsvdb serve`, the viewer), it reads the
store's IVF index files directly, read-only (`ReadOnlyIvfStore`), so the CLI, the service and
the viewer work side by side on one run.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import shutil
import time
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Sequence, Union

import numpy as np

from lang_splat_vdb.localize import LocalizedObject, localize
from lang_splat_vdb.query import (
    CANONICAL_NEGATIVES,
    RELEVANCY_TEMPERATURE,
    LookupTextEncoder,
    Mode,
    QueryResult,
    TextEmbedder,
    check_limit,
    check_threshold,
    default_threshold,
    parse_query,
    search_text,
)

PathLike = Union[str, os.PathLike]
RUN_FILE = "lsvdb_run.json"
RUN_FORMAT = "lang-splat-vdb/mapped-run"
RUN_VERSION = 1
Frame = Literal["capture", "training"]
ModelFrame = Literal["capture", "original", "training"]


class RunError(ValueError):
    """A run folder that cannot be opened as asked; the message says why and what to do."""


# ----------------------------------------------------------------------------- objects


@dataclass(eq=False)
class Object(LocalizedObject):
    """One object found for a query: `LocalizedObject`'s geometry (centroid, boxes, extent,
    scores, member_ids: Gaussian ids of the scene) in `frame`, plus

    label: the positive phrase it answers ("mug" of "mug; kettle").
    query: the whole query text.
    frame: "capture" (default) or "training"; lengths in that frame's units.
    index: its rank in the answer (0 = best).
    """

    label: str = ""
    query: str = ""
    frame: str = "capture"
    index: int = 0

    def to_dict(self, with_members: bool = True) -> dict:
        out = {"index": self.index, "label": self.label, "query": self.query, "frame": self.frame}
        out.update(super().to_dict(with_members=with_members))
        return out


@dataclass
class Answer:
    """Everything about one query: the objects best first, the matched Gaussians per
    positive phrase (Gaussian ids and scores), messages, and where the time went."""

    text: str
    mode: str
    threshold: float
    limit: Optional[int]
    frame: str
    objects: list[Object]
    matches: dict[str, tuple[np.ndarray, np.ndarray]]
    warnings: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)

    def to_dict(self, with_members: bool = False) -> dict:
        return {
            "text": self.text,
            "mode": self.mode,
            "threshold": self.threshold,
            "limit": self.limit,
            "frame": self.frame,
            "n_matches": {k: int(len(v[0])) for k, v in self.matches.items()},
            "objects": [o.to_dict(with_members=with_members) for o in self.objects],
            "warnings": list(self.warnings),
            "timings_ms": dict(self.timings_ms),
        }


# ----------------------------------------------------------------------------- read-only store


class ReadOnlyIvfStore:
    """An embedded store's IVF index, searched without opening its Qdrant shard.

    Qdrant Edge lets one process own a shard; the IVF index beside it (store/ivf) is plain
    files that the owner only replaces atomically, so other processes can memory-map and
    search it. Only `search` (threshold / limit, payload filters), `score` and `count`;
    anything that writes needs the owner. Refuses a store whose population is incomplete or
    whose index is older than its last population (the owner rebuilds it on its next
    search). The store's own `ReadOnlyEdgeStore` does the work.
    """

    def __init__(self, root: PathLike, provenance):
        from lang_splat_vdb.store import StoreConfig, open_store

        self._store = open_store(StoreConfig(path=Path(root), progress=False), provenance, read_only=True)
        self.root = self._store.root
        self.provenance = provenance
        self.manifest = self._store.manifest
        self.dim = self._store.dim

    def search(self, queries, *, threshold=None, limit=None, filter=None, with_payload: bool = False):
        return self._store.search(queries, threshold=threshold, limit=limit, filter=filter, with_payload=with_payload)

    def score(self, ids, queries) -> np.ndarray:
        return self._store.score(ids, queries)

    def count(self) -> int:
        return self._store.count()

    def close(self) -> None:
        self._store.close()


def _check_population(pop, where) -> None:
    from lang_splat_vdb.store import StoreError

    if pop is None:
        raise StoreError(f"the store at {where} is empty: the run was not embedded (run `lsvdb embed`)")
    if not pop.get("complete"):
        raise StoreError(f"the store at {where} holds {pop.get('done')} of {pop.get('n_total')} points: it is still being "
                         f"populated, or that was interrupted. Wait for `lsvdb embed` to finish, or run it again")


# ----------------------------------------------------------------------------- the scene


class Scene:
    """A mapped run, loaded and queryable (state: the open store, encoder and arrays).

    Attributes:
        run_dir: the run folder. info: its lsvdb_run.json (a dict).
        gaussians: the scene's Gaussians in the model frame (`model_frame`).
        xyz: [N, 3] float64 Gaussian centres in the capture frame.
        rgb: [N, 3] float32 DC colours in 0..1. opacity: [N] float32.
        store: the vector store (or ReadOnlyIvfStore). embedder: the text side of the encoder.
        embedded_ids: [M] int64 Gaussian id of each store point, for a store that holds a
            subset; None (every run today): point id = Gaussian id.
        model_to_capture: 4x4; capture_to_training: 4x4 or None (no training frame known).

    `localizer` is the function that clusters a phrase's matches into objects, called as
    `lang_splat_vdb.localize.localize` is (that function by default; the HTTP service swaps in
    `service.LocalizeProcesses`, the same function in worker processes).

    Use as a context manager, or call close(), to release the store.
    """

    def __init__(self, run_dir: Path, info: dict, gaussians, store, embedder: TextEmbedder,
                 embedded_ids: Optional[np.ndarray] = None):
        self.run_dir = run_dir
        self.info = info
        self.gaussians = gaussians
        self.store = store
        self.embedder = embedder
        self.embedded_ids = embedded_ids
        frames = info["frames"]
        self.model_frame: str = frames["model"]
        self.model_to_capture = np.asarray(frames["model_to_capture"], dtype=np.float64)
        ctt = frames.get("capture_to_training")
        self.capture_to_training = None if ctt is None else np.asarray(ctt, dtype=np.float64)
        from lang_splat_vdb.reconstruct import apply_map

        self.xyz = apply_map(self.model_to_capture, gaussians.means.detach().cpu().numpy())
        self.rgb = gaussians.rgb.detach().cpu().numpy().astype(np.float32)
        self.opacity = gaussians.opacities.detach().cpu().numpy().astype(np.float32)
        self.n_embedded = int(info.get("n_embedded") or (len(embedded_ids) if embedded_ids is not None else gaussians.n))
        self.default_cosine_threshold = (info.get("query") or {}).get("cosine_threshold")
        self.read_only = isinstance(store, ReadOnlyIvfStore)
        self.localizer = localize

    # --- opening

    @classmethod
    def open(
        cls,
        run_dir: PathLike,
        *,
        encoder=None,
        store_config=None,
        read_only: Optional[bool] = None,
        device: str = "auto",
    ) -> "Scene":
        """Load a mapped run (see the module docstring for what that is).

        Args:
            run_dir: the run folder (holding lsvdb_run.json, or a langsplat-vdb
                nerfstudio run holding config.yml and store/).
            encoder: a text encoder to use instead of the one the run names (anything with
                encode_text; it must be the one that made the embeddings).
            store_config: a `StoreConfig` instead of the run's (e.g. with a remote API key).
            read_only: None (default): own the store if possible, else read its IVF index
                read-only (another process owns it). True: always read-only. False: own it
                or fail.
            device: where the text encoder runs ("auto": CUDA if available).
        Raises:
            RunError for a folder that is not a (finished) mapped run; StoreError for a
            store that is missing, incomplete, locked (read_only=False) or another run's.
        """
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            what = "is a file, not a folder" if run_dir.exists() else "does not exist"
            raise RunError(f"run folder {run_dir} {what}; give the folder `lsvdb embed` wrote (--out)")
        if (run_dir / RUN_FILE).is_file():
            info = read_run_info(run_dir)
        elif (run_dir / "config.yml").is_file():
            info = _info_from_nerfstudio_run(run_dir)
        else:
            raise RunError(
                f"{run_dir} is not a mapped run: it has no {RUN_FILE} (nor a nerfstudio config.yml). Make one with "
                f"`lsvdb embed --ply scene.ply --data DATASET --out {run_dir}` or `lsvdb embed CONFIG.yml`; an "
                f"embedding still running writes {RUN_FILE} when it is done"
            )
        gaussians = _load_gaussians(run_dir, info)
        if info.get("embedded_ids"):
            raise RunError(f"{run_dir / RUN_FILE} stores a subset of the Gaussians ({info['embedded_ids']}), which this "
                           f"version does not read; embed the run again")
        store = _open_run_store(run_dir, info, store_config, read_only)
        try:
            if encoder is None:
                encoder = _build_encoder(run_dir, info, device)
            embedder = TextEmbedder(encoder)
            if embedder.embed_dim is not None and int(embedder.embed_dim) != int(info["provenance"]["encoder_dim"]):
                raise RunError(f"the encoder gives {embedder.embed_dim}-d embeddings but the store holds "
                               f"{info['provenance']['encoder_dim']}-d ones; use the encoder the run was embedded with")
        except BaseException:
            store.close()
            raise
        return cls(run_dir, info, gaussians, store, embedder)

    def close(self) -> None:
        if self.store is not None:
            self.store.close()
            self.store = None

    def __enter__(self) -> "Scene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- basics

    @property
    def n_gaussians(self) -> int:
        return self.gaussians.n

    @property
    def encoder_name(self) -> str:
        return str(self.info["provenance"]["encoder_name"])

    def threshold_for(self, mode: Mode) -> float:
        """The threshold a query of this mode uses when none is given."""
        if mode == "cosine" and self.default_cosine_threshold is not None:
            return float(self.default_cosine_threshold)
        return default_threshold(self.embedder.model_name, mode)

    def to_frame(self, xyz_capture, frame: Frame) -> np.ndarray:
        """Capture-frame points [M, 3] in `frame` ("capture" or "training")."""
        if frame == "capture":
            return np.asarray(xyz_capture, dtype=np.float64)
        if frame == "training":
            if self.capture_to_training is None:
                raise ValueError(
                    "this run has no training frame: it was embedded from a PLY in the capture frame without a "
                    "dataparser transform (lsvdb embed --dataparser-transforms gives one); use frame='capture'"
                )
            from lang_splat_vdb.reconstruct import apply_map

            return apply_map(self.capture_to_training, xyz_capture)
        raise ValueError(f"frame must be 'capture' or 'training', got {frame!r}")

    def gaussian_ids(self, store_ids: np.ndarray) -> np.ndarray:
        """Gaussian ids of store point ids."""
        store_ids = np.asarray(store_ids, np.int64)
        return store_ids if self.embedded_ids is None else self.embedded_ids[store_ids]

    def warm_up(self) -> None:
        """Pay the one-time costs before the first real query: SciPy's imports (~0.3 s), the
        store's index loading, and the first time on a machine, the builds of the store's
        scan kernel and of localize's voxel-grid kernel (~2 s each, `lang_splat_vdb.cbuild`)."""
        rng = np.random.default_rng(0)
        localize(rng.normal(size=(64, 3)), np.ones(64), np.arange(64))
        dim = int(self.info["provenance"]["encoder_dim"])
        self.store.search(rng.normal(size=(1, dim)).astype(np.float32), limit=1)

    # --- queries

    def query(
        self,
        text: str,
        threshold: Optional[float] = None,
        limit: Optional[int] = None,
        mode: Mode = "cosine",
        **kwargs,
    ) -> list[Object]:
        """The objects that answer a text query, best first (see `answer` for the arguments)."""
        return self.answer(text, threshold, limit, mode, **kwargs).objects

    def answer(
        self,
        text: str,
        threshold: Optional[float] = None,
        limit: Optional[int] = None,
        mode: Mode = "cosine",
        *,
        frame: Frame = "capture",
        negatives: Sequence[str] = CANONICAL_NEGATIVES,
        temperature: float = RELEVANCY_TEMPERATURE,
        filter=None,
        **localize_options,
    ) -> Answer:
        """Query the scene: text -> matched Gaussians -> objects.

        Args:
            text: "bear", "mug; kettle" (several positives: objects of each, labelled), or
                "chair but not the table" (an exclusion); see lang_splat_vdb.query.
            threshold: cosine in [-1, 1] (mode "cosine") or relevancy in [0, 1] (mode
                "relevancy"); None: the run's / encoder's default (`threshold_for`).
            limit: at most this many Gaussians per positive phrase (the best ones), 1..N.
            mode: "cosine" (the paper) or "relevancy" (LERF, against `negatives`).
            frame: coordinates of the objects: "capture" (default) or "training".
            negatives, temperature: relevancy's negative phrases and T.
            filter: a StoreFilter on the store's payload (level, min_weight_sum, min_n_obs);
                min_n_obs defaults to 1 (Gaussians that no mask saw never match).
            localize_options: passed to `lang_splat_vdb.localize.localize` (method, radius,
                n_objects, min_points, min_extent, trim, sort_by).
        Returns:
            Answer; `.objects` is what `query` returns. All objects of all positives are
            sorted together by localize's `sort_by` key (default: total score, best first)
            and numbered by `index`.
        """
        if self.store is None:
            raise ValueError("this Scene was closed; open it again")
        t0 = time.perf_counter()
        parts = parse_query(text)
        threshold = check_threshold(threshold, mode)
        if threshold is None:
            threshold = self.threshold_for(mode)
        limit = check_limit(limit, self.n_gaussians if self.embedded_ids is None else len(self.embedded_ids))
        if frame not in ("capture", "training"):
            raise ValueError(f"frame must be 'capture' or 'training', got {frame!r}")
        if frame == "training":
            self.to_frame(np.zeros((0, 3)), "training")  # fail before searching
        from lang_splat_vdb.store import StoreFilter

        filter = StoreFilter() if filter is None else filter
        if filter.min_n_obs is None:
            filter = dataclasses.replace(filter, min_n_obs=1)
        result: QueryResult = search_text(
            self.store, self.embedder, parts, mode=mode, threshold=threshold, limit=limit,
            negatives=negatives, temperature=temperature, filter=filter,
        )
        t1 = time.perf_counter()
        objects: list[Object] = []
        matches = {}
        for m in result.matches:
            gids = self.gaussian_ids(m.ids)
            matches[m.label] = (gids, m.scores)
            if len(gids) == 0:
                continue
            xyz = self.to_frame(self.xyz[gids], frame)
            for lo in self.localizer(xyz, m.scores, gids, self.opacity[gids], **localize_options):
                objects.append(Object(**{f.name: getattr(lo, f.name) for f in dataclasses.fields(LocalizedObject)},
                                      label=m.label, query=text, frame=frame))
        sort_by = localize_options.get("sort_by", "total")
        key = {"total": "total_score", "mean": "mean_score", "max": "max_score", "count": "n_gaussians"}.get(sort_by, "total_score")
        objects.sort(key=lambda o: getattr(o, key), reverse=True)
        for i, o in enumerate(objects):
            o.index = i
        t2 = time.perf_counter()
        timings = {
            "text_embedding": 1e3 * result.text_s,
            "search": 1e3 * result.search_s,
            "localize": 1e3 * (t2 - t1),
            "total": 1e3 * (t2 - t0),
        }
        return Answer(text, mode, float(threshold), limit, frame, objects, matches, result.warnings, timings)


# ----------------------------------------------------------------------------- run info


def read_run_info(run_dir: PathLike) -> dict:
    """lsvdb_run.json of a run folder, checked for format and version."""
    path = Path(run_dir) / RUN_FILE
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise RunError(f"{path} does not exist; is {run_dir} a run folder written by `lsvdb embed`?") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunError(f"{path} is unreadable ({e}); embed the run again") from e
    if not isinstance(info, dict):
        raise RunError(f"{path} is not a lang-splat-vdb run file (a JSON {type(info).__name__}, not an object); "
                       "embed the run again")
    if info.get("format") != RUN_FORMAT:
        raise RunError(f"{path} is not a lang-splat-vdb run file (format {info.get('format')!r})")
    if int(info.get("version", 0)) > RUN_VERSION:
        raise RunError(f"{path} has version {info.get('version')}, newer than this lang-splat-vdb reads ({RUN_VERSION}); "
                       f"upgrade lang-splat-vdb")
    return info


def _write_json_atomic(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def _load_gaussians(run_dir: Path, info: dict):
    from lang_splat_vdb.gaussians import Gaussians

    scene = info["scene"]
    if scene["kind"] == "ply":
        path = run_dir / scene["path"]
        if not path.is_file():
            raise RunError(f"the run's Gaussians {path} are missing; embed the run again")
        g = Gaussians.read_ply(path)
    elif scene["kind"] == "nerfstudio":
        from lang_splat_vdb.reconstruct import load_run

        cfg = Path(scene["config"])
        cfg = cfg if cfg.is_absolute() else run_dir / cfg
        rec = load_run(cfg, step=scene.get("step"), with_cameras=False)
        want = scene.get("fingerprint")
        if want and rec.fingerprint != want:
            raise RunError(f"the checkpoint {rec.checkpoint_path} is not the one that was embedded (its Gaussians "
                           f"changed); embed the run again: lsvdb embed {cfg}")
        g = rec.gaussians
    else:
        raise RunError(f"unknown scene kind {scene['kind']!r} in {run_dir / RUN_FILE}")
    n = scene.get("n_gaussians")
    if n is not None and g.n != int(n):
        raise RunError(f"the run's scene has {g.n} Gaussians, but {int(n)} were embedded; embed the run again")
    return g


def _open_run_store(run_dir: Path, info: dict, store_config, read_only: Optional[bool]):
    from lang_splat_vdb.store import Provenance, StoreConfig, StoreError, open_store, read_manifest

    prov = Provenance(**info["provenance"])
    if store_config is None:
        s = info["store"]
        path = s.get("path")
        store_config = StoreConfig(
            backend=s.get("backend", "edge"),
            path=None if path is None else (Path(path) if Path(path).is_absolute() else run_dir / path),
            url=s.get("url"),
            collection=s.get("collection", "gaussians"),
            index=s.get("index", "auto"),
            api_key=os.environ.get("LSVDB_QDRANT_API_KEY") or None,
            progress=False,
        )
    edge = store_config.backend == "edge"
    if edge and (store_config.path is None or not (Path(store_config.path) / "manifest.json").is_file()):
        raise StoreError(f"the run's store {store_config.path} does not exist (no manifest.json); embed the run again")
    if read_only and not edge:
        raise ValueError("read_only is for an embedded (edge) store; a remote Qdrant serves many clients by itself")
    if read_only:
        return ReadOnlyIvfStore(store_config.path, prov)
    if edge:
        # Refuse an unfinished store before taking its lock, so that `lsvdb embed` keeps it.
        manifest = read_manifest(store_config.path)
        _check_population(manifest.get("population"), store_config.path)
        store_config = _with_engine_of(store_config, manifest)
    try:
        store = open_store(store_config, prov)
    except StoreError as e:
        if edge and read_only is None and "another process" in str(e):
            return ReadOnlyIvfStore(store_config.path, prov)
        raise
    try:
        _check_population(getattr(store, "manifest", {}).get("population"), getattr(store, "root", store_config.url))
    except StoreError:
        store.close()
        raise
    return store


def _with_engine_of(config, manifest: dict):
    """`config` with the settings an edge store was built with (they are fixed at creation,
    and StoreConfig's defaults may have changed since)."""
    engine = dict(manifest.get("engine") or {})
    names = {f.name for f in dataclasses.fields(config)}
    changes = {k: v for k, v in engine.items() if k in names}
    return dataclasses.replace(config, **changes) if changes else config


def _build_encoder(run_dir: Path, info: dict, device: str):
    enc = info["encoder"]
    if enc.get("kind") == "lookup":
        return LookupTextEncoder.load(run_dir / enc["path"])
    from lang_splat_vdb.encode import OpenCLIPEncoderConfig

    pretrained = enc.get("pretrained")
    cfg = OpenCLIPEncoderConfig(model_name=enc["model_name"], pretrained=pretrained, device=device)
    with warnings.catch_warnings():
        if not pretrained:
            warnings.simplefilter("ignore")  # random weights were the run's choice (tests)
        return cfg.setup()


def _info_from_nerfstudio_run(run_dir: Path) -> dict:
    """lsvdb_run.json's content for an ``ns-train langsplat-vdb`` run (store in RUN/store)."""
    from lang_splat_vdb.reconstruct import DataparserTransform, applied_transform_of, dataset_of, read_config

    config, config_path = read_config(run_dir)
    model = config.pipeline.model
    enc = getattr(getattr(model, "semantics", None), "encoder", None) or getattr(model, "encoder", None)
    store_cfg = getattr(model, "store", None)
    if enc is None or store_cfg is None:
        raise RunError(
            f"{run_dir} is a nerfstudio run of {getattr(config, 'method_name', '?')!r} without language embeddings; "
            f"embed it: lsvdb embed {config_path}"
        )
    frames = DataparserTransform.read(run_dir, applied_transform_of(dataset_of(config), warn=True))
    path = store_cfg.path if store_cfg.path is not None else run_dir / "store"
    manifest_path = Path(path) / "manifest.json"
    if store_cfg.backend != "edge":
        raise RunError(f"{run_dir}'s store is remote; embed it with `lsvdb embed {config_path}` to make a run file")
    if not manifest_path.is_file():
        raise RunError(f"{run_dir} has no store yet ({manifest_path} is missing): training embeds at its end, or run "
                       f"`lsvdb embed {config_path}`")
    prov = json.loads(manifest_path.read_text())["provenance"]
    return {
        "format": RUN_FORMAT,
        "version": RUN_VERSION,
        "scene": {"kind": "nerfstudio", "config": "config.yml", "step": None, "fingerprint": prov.get("checkpoint_sha256")},
        "frames": {"model": "training", "model_to_capture": frames.training_to_capture.tolist(),
                   "capture_to_training": frames.capture_to_training.tolist()},
        "encoder": {"kind": "open_clip", "model_name": enc.model_name, "pretrained": enc.pretrained,
                    "embed_dim": prov.get("encoder_dim"), "name": prov.get("encoder_name")},
        "store": {"backend": "edge", "path": str(path), "url": None, "collection": store_cfg.collection,
                  "index": store_cfg.index},
        "provenance": prov,
        "n_embedded": None,
        "embedded_ids": None,
        "query": {"cosine_threshold": getattr(model, "query_threshold", None)},
    }


# ----------------------------------------------------------------------------- embedding (writing a run)


@dataclass
class EmbedConfig:
    """How `lsvdb embed` maps a scene: 2D semantics, lifting and the store."""

    semantics: Literal["masks", "oracle"] = "masks"
    """masks: a mask generator + the image encoder. oracle: a synthetic scene's ground-truth
    instance masks, each object's mask carrying its concept's fixed vector (checks geometry
    alone; needs a dataset from `lsvdb synth`)."""
    masks: object = None
    """SAMMasksConfig or FelzenszwalbMasksConfig (None: SAM's defaults, needs a checkpoint)."""
    encoder: object = None
    """OpenCLIPEncoderConfig (None: ViT-B-16 / laion2b_s34b_b88k)."""
    store: object = None
    """StoreConfig (None: Qdrant Edge in RUN/store)."""
    contributors_k: int = 8
    """K: Gaussians kept per pixel when lifting."""
    min_labelled_share: float = 0.5
    """Store a Gaussian only if at least this share of its blending weight fell on pixels that
    some mask covers. SAM leaves pixels uncovered: a background Gaussian seen once through an
    object's outline would otherwise take that object's embedding. 0 keeps every Gaussian a
    mask saw."""
    level: int = 0
    """Which of the mask generator's levels to lift (index into its levels)."""
    device: str = "auto"
    """Where contributors and the lift run ("auto": CUDA if available)."""
    query_threshold: Optional[float] = None
    """A default cosine threshold to record in the run (None: the encoder's default)."""
    oracle_dim: int = 64
    oracle_background: bool = True
    """Oracle only: pixels of no object form one more mask, as a segmenter that covers the
    image gives them. False leaves them unlabelled, as SAM leaves what it finds no mask for."""
    progress: bool = True


def embed_ply(
    ply: PathLike,
    data: PathLike,
    out: PathLike,
    config: Optional[EmbedConfig] = None,
    *,
    ply_frame: ModelFrame = "capture",
    dataparser_transforms: Optional[PathLike] = None,
    copy_ply: bool = True,
) -> Path:
    """Map any 3DGS PLY scene with a nerfstudio-format dataset of its images and poses.

    Args:
        ply: the scene, standard 3DGS PLY.
        data: the dataset folder (transforms.json + the images it lists) or its transforms.json.
        out: the run folder to write (see the module docstring).
        ply_frame: the PLY's frame: "capture" (transforms.json's, the default), "original"
            (COLMAP's, before the dataset's applied_transform) or "training" (e.g.
            ``ns-export gaussian-splat``; needs dataparser_transforms).
        dataparser_transforms: a nerfstudio run's dataparser_transforms.json: needed for
            ply_frame "training", and gives the run a training frame in any case.
        copy_ply: hard-link (or copy) the PLY into the run as scene.ply.
    Returns:
        out.
    """
    from lang_splat_vdb.cameras import Cameras
    from lang_splat_vdb.gaussians import Gaussians
    from lang_splat_vdb.reconstruct import DataparserTransform, applied_transform_of, homogeneous

    config = config or EmbedConfig()
    ply, out = Path(ply), Path(out)
    data = Path(data)
    transforms = data if data.suffix == ".json" else data / "transforms.json"
    if not transforms.is_file():
        raise RunError(f"{transforms} does not exist; --data must be a nerfstudio dataset (transforms.json + images)")
    root = transforms.parent
    if not ply.is_file():
        raise RunError(f"PLY {ply} does not exist")
    gaussians = Gaussians.read_ply(ply)
    try:
        meta = json.loads(transforms.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunError(f"{transforms} is not valid JSON ({e}); --data must be a nerfstudio dataset") from None
    cameras = Cameras.from_nerfstudio_frames(meta, source=str(transforms))  # capture frame
    applied = applied_transform_of(data)
    ctt = None
    if dataparser_transforms is not None:
        ctt = DataparserTransform.read(dataparser_transforms, applied).capture_to_training
    if ply_frame == "capture":
        m2c = np.eye(4)
    elif ply_frame == "original":
        m2c = np.eye(4) if applied is None else homogeneous(applied)
    elif ply_frame == "training":
        if ctt is None:
            raise RunError("ply_frame 'training' needs the nerfstudio run's dataparser_transforms.json "
                           "(--dataparser-transforms) to map the PLY back to the capture frame")
        m2c = np.linalg.inv(ctt)
    else:
        raise ValueError(f"ply_frame must be 'capture', 'original' or 'training', got {ply_frame!r}")
    images = [root / name for name in cameras.image_names]
    cameras = _fit_to_images(cameras, images)
    cameras_model = cameras_in_frame(cameras, np.linalg.inv(m2c))
    out.mkdir(parents=True, exist_ok=True)
    scene_rec = {"kind": "ply", "path": "scene.ply" if copy_ply else str(ply.resolve())}
    sha = _file_sha256(ply)
    scene_rec.update(n_gaussians=gaussians.n, sha256=sha)
    frames = {"model": ply_frame, "model_to_capture": m2c.tolist(),
              "capture_to_training": None if ctt is None else ctt.tolist()}
    return _embed(out, gaussians, cameras_model, images, root, scene_rec, frames, sha, config,
                  scene_ply=ply if copy_ply else None)


def embed_config_of_run(trainer_config) -> EmbedConfig:
    """The embedding settings of a langsplat-vdb run (masks, encoder, K, level, store,
    threshold), as `lsvdb embed CONFIG.yml` re-runs them; EmbedConfig() for other methods."""
    model = trainer_config.pipeline.model
    sem = getattr(model, "semantics", None)
    if sem is None or getattr(sem, "encoder", None) is None:
        return EmbedConfig()
    store = copy.deepcopy(getattr(model, "store", None))
    return EmbedConfig(
        masks=copy.deepcopy(sem.masks),
        encoder=copy.deepcopy(sem.encoder),
        store=store,
        contributors_k=int(getattr(model, "contributors_k", 8)),
        level=int(getattr(model, "embed_level", 0)),
        query_threshold=getattr(model, "query_threshold", None),
    )


def embed_nerfstudio(
    config_path: PathLike,
    out: Optional[PathLike] = None,
    config: Optional[EmbedConfig] = None,
    *,
    data: Optional[PathLike] = None,
    step: Optional[int] = None,
) -> Path:
    """Map a trained nerfstudio run (splatfacto, splatfacto-big, langsplat-vdb).

    Args:
        config_path: the run's config.yml (or its folder).
        out: the run folder to write; default: the nerfstudio run folder itself (its store
            goes to RUN/store, as langsplat-vdb's own embedding does).
        data: the dataset folder, if it moved since training.
        step: which checkpoint (default: the latest).
    """
    from lang_splat_vdb.reconstruct import dataset_of, load_run

    rec = load_run(config_path, step=step, data=data, with_cameras=True)
    config = config or embed_config_of_run(rec.config)
    dataset = dataset_of(rec.config, data)
    out = Path(out) if out is not None else rec.run_dir
    out.mkdir(parents=True, exist_ok=True)
    try:
        cfg_rel = os.path.relpath(rec.config_path.resolve(), out.resolve())
    except ValueError:  # another drive
        cfg_rel = str(rec.config_path.resolve())
    if cfg_rel.startswith(".."):
        cfg_rel = str(rec.config_path.resolve())
    scene_rec = {"kind": "nerfstudio", "config": cfg_rel, "step": rec.step, "fingerprint": rec.fingerprint,
                 "n_gaussians": rec.gaussians.n}
    frames = {"model": "training", "model_to_capture": rec.transform.training_to_capture.tolist(),
              "capture_to_training": rec.transform.capture_to_training.tolist()}
    images = [Path(p) for p in rec.cameras.image_names]
    cameras = _fit_to_images(rec.cameras, images)
    return _embed(out, rec.gaussians, cameras, images, dataset, scene_rec, frames, rec.fingerprint, config)


def cameras_in_frame(cameras, capture_to_model):
    """The cameras (capture frame) seen from a frame x' = s R x + t (`capture_to_model`).

    World -> camera becomes [Rv R^T | s tv - Rv R^T t]: camera coordinates scale by s, which
    leaves the projection unchanged, and the Gaussians of that frame are s times larger too.
    """
    import torch

    from lang_splat_vdb.cameras import Cameras
    from lang_splat_vdb.reconstruct import similarity

    s, rot, t = similarity(capture_to_model)
    v = cameras.viewmats.detach().cpu().double().numpy()
    rv, tv = v[:, :3, :3], v[:, :3, 3]
    new = np.zeros_like(v)
    new[:, :3, :3] = rv @ rot.T
    new[:, :3, 3] = s * tv - np.einsum("cij,j->ci", rv @ rot.T, t)
    new[:, 3, 3] = 1.0
    return Cameras(viewmats=torch.from_numpy(new), Ks=cameras.Ks, width=cameras.width, height=cameras.height,
                   image_names=list(cameras.image_names), distortion=cameras.distortion)


def _fit_to_images(cameras, images: Sequence[Path]):
    """Cameras at the images' resolution (datasets often hold downscaled images)."""
    from PIL import Image

    from lang_splat_vdb.cameras import Cameras

    sizes: dict = {}  # (w, h) -> paths; headers only. Unreadable images are skipped later, with a warning.
    for p in images:
        try:
            with Image.open(p) as im:
                sizes.setdefault(im.size, []).append(p)
        except (OSError, ValueError):
            continue
    if not sizes:
        raise RunError(f"none of the dataset's {len(images)} images exist or can be read (first: "
                       f"{images[0] if images else None}); check --data")
    if len(sizes) > 1:  # now, not after the 2D stage has run over all of them
        found = "; ".join(f"{w}x{h}: {len(ps)} (e.g. {ps[0]})"
                          for (w, h), ps in sorted(sizes.items(), key=lambda kv: -len(kv[1])))
        raise RunError(f"the dataset's images have {len(sizes)} sizes ({found}); all images of a dataset must "
                       "have one size")
    (w, h), = sizes
    if (w, h) == (cameras.width, cameras.height):
        return cameras
    Ks = cameras.Ks.clone().double()
    Ks[:, 0, :] *= w / cameras.width
    Ks[:, 1, :] *= h / cameras.height
    return Cameras(viewmats=cameras.viewmats, Ks=Ks, width=w, height=h, image_names=list(cameras.image_names),
                   distortion=cameras.distortion)


def _link_scene(ply: Path, out: Path) -> None:
    """The PLY as RUN/scene.ply: a hard link where the file system allows, else a copy."""
    scene_path = out / "scene.ply"
    if scene_path.exists() or scene_path.is_symlink():
        scene_path.unlink()
    try:
        os.link(ply, scene_path)
    except OSError:
        shutil.copy2(ply, scene_path)


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _resolve_device(device: str):
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _embed(out: Path, gaussians, cameras, images, dataset, scene_rec, frames, fingerprint, config: EmbedConfig,
           scene_ply: Optional[Path] = None) -> Path:
    """2D semantics -> contributors + lift -> store, then the run file (last).

    An earlier run in `out` stays whole and usable until the lift has succeeded (bad
    settings, missing weights or unreadable data fail before it changes): only then are its
    run file removed, its scene replaced by `scene_ply` (if given) and its store rebuilt, and
    until the new run file is written the folder is unfinished."""
    from lang_splat_vdb.lift import check_min_labelled_share
    from lang_splat_vdb.mapping import map_embeddings, store_lifted
    from lang_splat_vdb.store import Provenance, StoreConfig, open_store

    t0 = time.perf_counter()
    if config.contributors_k < 1:
        raise ValueError(f"contributors_k must be >= 1, got {config.contributors_k}")
    check_min_labelled_share(config.min_labelled_share)  # now, not after the 2D semantics
    store_cfg = copy.deepcopy(config.store) if config.store is not None else StoreConfig()
    if store_cfg.backend == "edge" and store_cfg.path is None:
        store_cfg.path = out / "store"
    store_cfg.progress = config.progress
    # The run's own store from an earlier embedding (maybe of another encoder) is replaced,
    # unless a process still has it open (a running `lsvdb serve` or viewer): checked first.
    own_store = store_cfg.backend == "edge" and Path(store_cfg.path).resolve().is_relative_to(out.resolve()) \
        and (Path(store_cfg.path) / "manifest.json").is_file()
    if own_store:
        _check_not_in_use(store_cfg)
    if config.semantics == "oracle":
        view, dim, encoder_rec, mapping_rec = _oracle_semantics(out, dataset, cameras, images, config)
    elif config.semantics == "masks":
        view, dim, encoder_rec, mapping_rec = _mask_semantics(out, cameras, images, config)
    else:
        raise ValueError(f"semantics must be 'masks' or 'oracle', got {config.semantics!r}")
    t_sem = time.perf_counter() - t0
    device = _resolve_device(config.device)
    stage_seconds: dict = {}
    lifted = map_embeddings(gaussians, cameras, view, dim, K=config.contributors_k, device=device,
                            progress=config.progress, seconds=stage_seconds)
    kept = lifted.kept(config.min_labelled_share)
    n_seen = int(kept.sum())
    if n_seen == 0:
        raise RunError(f"no Gaussian was seen by any mask (with at least {config.min_labelled_share:.0%} of its weight "
                       "on masked pixels): check that the PLY and the dataset's poses are in the frame given "
                       "(--ply-frame), and that the images show the scene")
    t_lift = time.perf_counter() - t0 - t_sem

    provenance = Provenance(checkpoint_sha256=fingerprint, encoder_name=encoder_rec["name"], encoder_dim=int(dim),
                            frame="capture")
    if own_store:
        _check_not_in_use(store_cfg)  # it may have been opened since the start
    (out / RUN_FILE).unlink(missing_ok=True)  # from here on the folder is unfinished
    if scene_ply is not None:
        _link_scene(scene_ply, out)
    if own_store:
        shutil.rmtree(store_cfg.path, ignore_errors=True)
    from lang_splat_vdb.reconstruct import apply_map

    store = open_store(store_cfg, provenance)
    try:
        store_lifted(store, lifted, kept, apply_map(frames["model_to_capture"], gaussians.means.detach().cpu().numpy()),
                     gaussians.rgb.detach().cpu().numpy(), config.level)
    finally:
        store.close()
    store_path = None
    if store_cfg.backend == "edge":
        p = Path(store_cfg.path).resolve()
        store_path = os.path.relpath(p, out.resolve()) if p.is_relative_to(out.resolve()) else str(p)
    mapping_rec.update(
        contributors_k=int(config.contributors_k),
        min_labelled_share=float(config.min_labelled_share),
        n_stored=n_seen,
        n_observed=int(lifted.observed.sum()),
        level=int(config.level),
        n_views=int(cameras.n),
        image_size=[int(cameras.width), int(cameras.height)],
        # contributors + lift as map_embeddings timed them (the per-view semantics lookups, if
        # any are left uncached, count in lift).
        seconds={"semantics2d": t_sem, **stage_seconds, "store": time.perf_counter() - t0 - t_sem - t_lift},
    )
    info = {
        "format": RUN_FORMAT,
        "version": RUN_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "scene": scene_rec,
        "frames": frames,
        "dataset": None if dataset is None else str(Path(dataset).resolve()),
        "encoder": encoder_rec,
        "store": {"backend": store_cfg.backend, "path": store_path, "url": store_cfg.url,
                  "collection": store_cfg.collection, "index": store_cfg.index},
        "provenance": dataclasses.asdict(provenance),
        "n_embedded": n_seen,
        "embedded_ids": None,
        "mapping": mapping_rec,
        "query": {"cosine_threshold": config.query_threshold},
    }
    _write_json_atomic(out / RUN_FILE, info)
    return out


def _check_not_in_use(store_cfg) -> None:
    """Raise RunError if another process has the edge store at store_cfg.path open."""
    from lang_splat_vdb.store import Provenance, StoreError, open_store

    try:
        manifest = json.loads((Path(store_cfg.path) / "manifest.json").read_text())
        prov = Provenance(**manifest["provenance"])
        cfg = _with_engine_of(dataclasses.replace(store_cfg, progress=False), manifest)
    except (OSError, ValueError, KeyError, TypeError):
        return  # damaged: nothing can be using it
    try:
        open_store(cfg, prov).close()
    except StoreError as e:
        if "another process" in str(e):
            raise RunError(f"the run's store {store_cfg.path} is open in another process (a running `lsvdb serve` or "
                           f"viewer?); stop it before embedding this run again") from None


def _mask_semantics(out: Path, cameras, images, config: EmbedConfig):
    import torch

    from lang_splat_vdb.encode import OpenCLIPEncoderConfig
    from lang_splat_vdb.masks import SAMMasksConfig
    from lang_splat_vdb.semantics2d import Semantics2DConfig

    masks_cfg = config.masks if config.masks is not None else SAMMasksConfig()
    enc_cfg = config.encoder if config.encoder is not None else OpenCLIPEncoderConfig()
    if getattr(masks_cfg, "checkpoint", "n/a") is None and not getattr(masks_cfg, "random_init", False):
        raise RunError("SAM masks need a checkpoint (--sam-checkpoint sam_vit_h_4b8939.pth, from "
                       "https://github.com/facebookresearch/segment-anything); or use --masks felzenszwalb (no weights)")
    sem = Semantics2DConfig(masks=masks_cfg, encoder=enc_cfg, cache_dir=out / "semantics2d").setup()
    n_levels = len(masks_cfg.levels)
    if not 0 <= config.level < n_levels:
        raise ValueError(f"level {config.level} does not exist: the masks have levels {tuple(masks_cfg.levels)} "
                         f"(indices 0..{n_levels - 1})")
    summary = sem.run([str(p) for p in images], progress=config.progress)
    if len(summary.unreadable) == len(images):
        raise RunError(f"none of the {len(images)} images could be read (first: {next(iter(summary.unreadable.items()))})")
    dim = None
    for p in images:
        if str(p) in summary.hashes:
            dim = summary.load(str(p)).embeddings.shape[1]
            break
    settings = enc_cfg.settings()
    dim = int(dim or settings.get("embed_dim") or 0)

    def view(c: int):
        key = str(images[c])
        if key not in summary.hashes:
            return torch.full((cameras.height, cameras.width), -1, dtype=torch.int64), torch.zeros(0, dim)
        entry = summary.load(key)
        label = entry.label_maps[config.level]
        if label.shape != (cameras.height, cameras.width):
            raise RunError(f"image {key} is {label.shape[1]}x{label.shape[0]} but its camera is "
                           f"{cameras.width}x{cameras.height}; all images of a dataset must have one size")
        return torch.from_numpy(label.astype(np.int64)), torch.from_numpy(entry.embeddings)

    encoder_rec = {"kind": "open_clip", "model_name": enc_cfg.model_name, "pretrained": enc_cfg.pretrained,
                   "embed_dim": dim, "name": f"open_clip:{enc_cfg.model_name}/{settings['weights']}"}
    mapping_rec = {"semantics": "masks", "masks": masks_cfg.settings(), "encoder": settings,
                   "images": {"computed": len(summary.computed), "cached": len(summary.cached),
                              "unreadable": len(summary.unreadable), "no_masks": len(summary.no_masks)}}
    return view, dim, encoder_rec, mapping_rec


def oracle_vector(phrase: str, dim: int) -> np.ndarray:
    """The fixed unit vector of a phrase in oracle runs (seeded by the phrase's CRC-32)."""
    v = np.random.default_rng(zlib.crc32(phrase.encode("utf-8"))).standard_normal(dim)
    return (v / np.linalg.norm(v)).astype(np.float32)


def _oracle_semantics(out: Path, dataset, cameras, images, config: EmbedConfig):
    import torch

    from lang_splat_vdb import synthetic

    dataset = Path(dataset) if dataset is not None else None
    gt_path = None if dataset is None else dataset / "ground_truth.json"
    if gt_path is None or not gt_path.is_file():
        raise RunError(f"oracle semantics need a synthetic dataset with ground_truth.json (from `lsvdb synth`); "
                       f"{dataset} has none")
    gt = json.loads(gt_path.read_text())
    if not gt.get("rendered"):
        raise RunError(f"{dataset} was written without renders (--no-render): it has no instance masks")
    dim = int(config.oracle_dim)
    labels = [o["label"] for o in gt["objects"]]
    phrases = list(dict.fromkeys(list(synthetic.CONCEPTS) + labels + list(CANONICAL_NEGATIVES)))
    table = np.stack([oracle_vector(p, dim) for p in phrases])
    # Pixels of no object form one more mask with its own vector, as a segmenter that covers
    # the image gives them. Unlabelled pixels do not vote in the lift, so without it a floor
    # Gaussian seen once through an object's silhouette would take that object's vector alone.
    background = len(labels)
    object_vectors = torch.from_numpy(np.stack([oracle_vector(lbl, dim) for lbl in labels] + [oracle_vector("background", dim)]))
    mask_of = {img["file_path"]: img["instance_mask_path"] for img in gt["images"]}
    LookupTextEncoder(phrases, table, model_name="oracle-concepts").save(out / "text_table.npz")

    def view(c: int):
        name = cameras.image_names[c]
        if Path(name).is_absolute():  # a nerfstudio dataparser's image paths
            try:
                name = Path(name).resolve().relative_to(dataset.resolve()).as_posix()
            except ValueError:
                pass
        if name not in mask_of:
            raise RunError(f"{name} has no instance mask in {gt_path}")
        inst = synthetic.read_instance_mask(dataset / mask_of[name]).to(torch.int64) - 1
        return torch.where(inst < 0, background if config.oracle_background else -1, inst), object_vectors

    encoder_rec = {"kind": "lookup", "path": "text_table.npz", "embed_dim": dim, "name": f"oracle-concepts/{dim}"}
    return view, dim, encoder_rec, {"semantics": "oracle", "oracle_background": bool(config.oracle_background)}
