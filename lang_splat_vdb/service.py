"""Stage 9, deliver: the HTTP JSON service (`lsvdb serve RUN`), FastAPI + uvicorn.

    POST /query                          {text, threshold?, limit?, mode?, frame?, members?}
                                         -> {query_id, objects: [...], n_matches, warnings,
                                             timings_ms, ...}
    GET  /objects/{query_id}/{index}.ply  the object's Gaussians, standard 3DGS PLY
                                         (?frame=capture|training|model)
    GET  /health                         {status, run, n_gaussians, n_embedded, encoder, ...}
    GET  /openapi.json, /docs            the schema, and its browsable page

One `Scene` (store, encoder, arrays) is loaded at start and shared by every request; the
service owns the run's embedded store, and `lsvdb query` / the viewer can still read it
(Scene.open falls back to the read-only index). Answers are kept (the last `keep_answers`
queries, least recently used first out) so that their objects can be downloaded by id;
an identical request is answered from that memory (the scene does not change while served).

Concurrent requests share their store searches (`CoalescedSearch`): while one search runs,
the searches that arrive queue, and the next one answers all of them in one call of the
store (one pass over the IVF's cluster means for all of them), so a busy service does less
work per request; an idle one answers at once, with no waiting window. Text embedding and
the JSON run in each request's own thread; the clustering into objects runs in worker
processes while another request is clustering (`LocalizeProcesses`, one per core by
default), because one Python process runs one thread of Python at a time and clustering is
mostly short NumPy / SciPy calls that hold it. LSVDB_SERVE_BATCH=0 turns the sharing off, LSVDB_SERVE_LOCALIZE_PROCESSES=0 the
worker processes (the bench's comparisons).

`lsvdb serve --workers N` runs N processes on one port (uvicorn's workers), each with the
scene loaded and the store opened read-only (its IVF files, shared through the page cache):
Python holds one core per process, so one process cannot keep two busy. A query's id is
written to a folder the workers share, with its request, so that whichever worker gets
GET /objects/{id}/... can answer it (recomputing the query once if it did not).

Security: binds 127.0.0.1 unless told otherwise. With an API key, every endpoint but
/health, /docs and /openapi.json needs the header `X-API-Key: <key>`. Errors are JSON
`{"error": "..."}` with a 4xx status (400 bad request, 401 key, 404 unknown, 422 invalid
field, 503 store unavailable); an unexpected failure is a 500 with a one-line message,
never a stack trace.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import re
import secrets
import threading
import uuid
from collections import OrderedDict
from pathlib import Path
from typing import Callable, Literal, Optional

import numpy as np

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import APIKeyHeader
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from lang_splat_vdb.export import object_gaussians, ply_bytes
from lang_splat_vdb.query import MAX_QUERY_CHARS
from lang_splat_vdb.scene import Answer, Scene

API_KEY_HEADER = "X-API-Key"
_QUERY_ID = re.compile(r"[0-9a-f]{32}")  # fullmatch: "$" would let a trailing newline through


class QueryRequest(BaseModel):
    # A misspelt field ("treshold") is refused, not ignored, and no value is coerced into
    # another type (true is not a threshold, "10" is not a limit).
    model_config = ConfigDict(extra="forbid", strict=True)

    text: str = Field(..., max_length=MAX_QUERY_CHARS, description="what to find: 'bear', 'mug; kettle', 'chair but not the table'")
    threshold: Optional[float] = Field(None, ge=-1.0, le=1.0, allow_inf_nan=False, description="cosine in [-1, 1] (cosine mode) or relevancy in [0, 1]; none: the run's default")
    limit: Optional[int] = Field(None, ge=1, description="at most this many Gaussians per phrase (the best); none: all above the threshold")
    mode: Literal["cosine", "relevancy"] = "cosine"
    frame: Literal["capture", "training"] = "capture"
    members: bool = Field(False, description="include each object's Gaussian ids")


class OBB(BaseModel):
    center: list[float]
    axes: list[list[float]] = Field(..., description="rotation matrix, columns are the box axes")
    half_extents: list[float]


class ObjectOut(BaseModel):
    index: int
    label: str
    query: str
    frame: str
    centroid: list[float]
    aabb_min: list[float]
    aabb_max: list[float]
    extent: list[float]
    obb: OBB
    n_gaussians: int
    total_score: float
    mean_score: float
    max_score: float
    ply_url: str
    member_ids: Optional[list[int]] = None


class QueryResponse(BaseModel):
    query_id: str
    text: str
    mode: str
    threshold: float
    limit: Optional[int]
    frame: str
    n_matches: dict[str, int]
    objects: list[ObjectOut]
    warnings: list[str]
    timings_ms: dict[str, float]


class Health(BaseModel):
    status: str
    run: str
    n_gaussians: int
    n_embedded: int
    encoder: str
    store: str
    read_only_store: bool
    default_threshold: dict[str, float]
    queries_kept: int
    search_calls: int = Field(0, description="store searches the requests asked for")
    store_search_calls: int = Field(0, description="calls made to the store for them (fewer: shared by concurrent requests)")
    clusterings_in_processes: int = Field(0, description="requests clustered in the worker processes (busy moments; "
                                                         "the others in their own thread)")


class ErrorOut(BaseModel):
    error: str


# ----------------------------------------------------------------------------- shared searches


class _Search:
    """One caller's search, waiting in CoalescedSearch's queue."""

    def __init__(self, queries, threshold, limit, filter, with_payload):
        self.queries = queries
        self.threshold, self.limit, self.filter, self.with_payload = threshold, limit, filter, with_payload
        self.ready = threading.Event()
        self.lead = False  # set when this caller is to run the next batch itself
        self.hits = None
        self.error: Optional[BaseException] = None

    def rows(self) -> int:
        return len(self.queries)

    def per_row(self, value) -> list:
        if value is None or np.isscalar(value):
            return [value] * self.rows()
        value = list(value)
        if len(value) != self.rows():
            from lang_splat_vdb.store import StoreError

            raise StoreError(f"{len(value)} thresholds or limits for {self.rows()} queries")
        return value

    def result(self):
        if self.error is not None:
            raise self.error
        return self.hits


class CoalescedSearch:
    """A store whose concurrent `search` calls are answered together, in one call of the
    underlying store (`store`), same arguments per query, same answers: the same Gaussians;
    their scores the same to a bfloat16 product's error (~1e-4), since an IVF store may
    score several queries in another way than one (`store._bf16_products`).

    No window, no timer: the first caller searches at once; callers that arrive while a
    search runs queue up, and when it ends the first of them searches for the whole queue
    (up to `max_queries` query vectors at a time; calls are grouped by filter and
    with_payload). A store error caused by one caller's arguments reaches that caller only:
    a failed group is re-run caller by caller. Every other attribute is the store's.

    Args:
        store: a VectorStore (or ReadOnlyIvfStore); it must take per-query thresholds and
            limits (both do).
        max_queries: most query vectors in one underlying call.
    """

    def __init__(self, store, max_queries: int = 64):
        self.store = store
        self.max_queries = int(max_queries)
        self._lock = threading.Lock()
        self._queue: list[_Search] = []
        self._running = False
        self.calls = 0
        """searches asked for (callers)"""
        self.batches = 0
        """underlying store calls made"""

    def __getattr__(self, name):
        if name == "store":  # not set yet (copying, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.store, name)

    def search(self, queries, *, threshold=None, limit=None, filter=None, with_payload: bool = False):
        q = np.asarray(queries, dtype=np.float32)
        job = _Search(q[None] if q.ndim == 1 else q, threshold, limit, filter, with_payload)
        with self._lock:
            self.calls += 1
            self._queue.append(job)
            lead = not self._running
            self._running = True
        if not lead:
            job.ready.wait()
            if not job.lead:
                return job.result()
        self._run_next()
        return job.result()

    def _run_next(self) -> None:
        # The queue is only empty when nobody runs: the caller running this is its head.
        with self._lock:
            take, rows = 0, 0
            while take < len(self._queue) and (take == 0 or rows + self._queue[take].rows() <= self.max_queries):
                rows += self._queue[take].rows()
                take += 1
            batch, self._queue[:take] = self._queue[:take], []
        try:
            groups: dict[str, list[_Search]] = {}
            for job in batch:
                key = repr((dataclasses.asdict(job.filter) if dataclasses.is_dataclass(job.filter) else job.filter,
                            bool(job.with_payload)))
                groups.setdefault(key, []).append(job)
            for jobs in groups.values():
                self._run_group(jobs)
        finally:
            with self._lock:
                for job in batch:
                    if job.hits is None and job.error is None:  # only if _run_group itself failed
                        job.error = RuntimeError("the shared search failed; see the service log")
                    job.ready.set()
                if self._queue:
                    nxt = self._queue[0]
                    nxt.lead = True
                    nxt.ready.set()
                else:
                    self._running = False

    def _run_group(self, jobs: list[_Search]) -> None:
        first = jobs[0]
        try:
            thr = [t for job in jobs for t in job.per_row(job.threshold)]
            lim = [v for job in jobs for v in job.per_row(job.limit)]
            Q = np.concatenate([job.queries for job in jobs]) if len(jobs) > 1 else first.queries
            self.batches += 1
            hits = self.store.search(Q, threshold=thr, limit=lim, filter=first.filter, with_payload=first.with_payload)
        except Exception as e:  # noqa: BLE001  whose arguments were wrong? ask for each alone
            if len(jobs) == 1:
                first.error = e
                return
            for job in jobs:
                self._run_group([job])
            return
        start = 0
        for job in jobs:
            job.hits = list(hits[start : start + job.rows()])
            start += job.rows()

    def close(self) -> None:
        self.store.close()


# ----------------------------------------------------------------------------- clustering in processes


class LocalizeProcesses:
    """`lang_splat_vdb.localize.localize` in worker processes when the service is busy: a
    `Scene.localizer` that lets concurrent requests keep every core working.

    A Python process runs one thread of Python at a time (the GIL), and clustering is mostly
    short NumPy / SciPy calls (a k-d tree, a sort, a sparse graph, small products) that
    hold it between them. With it in the request threads, 8 concurrent clients kept 1.3-1.4
    of this machine's 2 cores busy. A request that finds no other clustering running
    clusters in its own thread (a lone client pays no hop: the hop, pickling ~0.5 MB of
    matches to a process and the objects back, added ~3 ms to its latency); while one
    runs, the others pickle their matches (xyz [M, 3], scores, ids, weights) to an idle
    process and wait, without the GIL, for the objects. The same function on the same
    arrays either way, so the same objects.

    Args:
        processes: how many (spawned, not forked: a fork would copy the service's threads
            and memory maps in whatever state they are in). A spawned process imports only
            `localize` and the service's main module (`lsvdb`'s cli, light on purpose): 75 MiB
            each (measured at 100k), not the ~710 MiB of a process that imports torch.
    """

    def __init__(self, processes: int):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from lang_splat_vdb.localize import init_localize_process

        if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
            raise ValueError(f"localize processes must be a whole number >= 1, got {processes!r}")
        self.processes = processes
        self.sent = 0
        """clusterings done in the worker processes (the others ran in a request's thread)"""
        self._lock = threading.Lock()
        self._here = False  # a request thread is clustering in this process
        self._pool = ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=init_localize_process, initargs=(os.getpid(),))
        # The pool starts a process per task while none is idle: as many tasks at once start
        # them all now, not during the first busy moment.
        for f in [self._pool.submit(os.getpid) for _ in range(processes)]:
            f.result()

    def __call__(self, xyz, scores, ids, weights=None, **options):
        from concurrent.futures.process import BrokenProcessPool

        from lang_splat_vdb.localize import localize

        with self._lock:
            here, self._here = not self._here, True
            self.sent += not here
        if here:
            try:
                return localize(xyz, scores, ids, weights, **options)
            finally:
                with self._lock:
                    self._here = False
        try:
            return self._pool.submit(localize, xyz, scores, ids, weights, **options).result()
        except BrokenProcessPool:  # a process was killed (e.g. out of memory): cluster here, not fail every request
            return localize(xyz, scores, ids, weights, **options)

    def close(self) -> None:
        self._pool.shutdown(cancel_futures=True)


def create_app(scene: Scene, api_key: Optional[str] = None, keep_answers: int = 256,
               batch_searches: Optional[bool] = None, shared_queries: Optional[Path] = None,
               localize_processes: int = 0) -> FastAPI:
    """The FastAPI app serving one loaded scene (see the module docstring).

    batch_searches: answer concurrent requests' store searches together (`CoalescedSearch`);
    None: on unless the environment sets LSVDB_SERVE_BATCH=0. The caller's `scene` is not
    changed: the app queries a shallow copy of it whose store (and localizer) are wrapped.
    shared_queries: a folder where each query id's request is written (several worker
    processes: any of them can then serve the id's objects).
    localize_processes: cluster the matches in this many worker processes
    (`LocalizeProcesses`; stopped with the app); 0: in the request's thread.
    """
    if batch_searches is None:
        batch_searches = os.environ.get("LSVDB_SERVE_BATCH", "1").strip().lower() not in ("0", "false", "no", "off")
    store_name = type(scene.store).__name__
    scene = copy.copy(scene)
    if batch_searches:
        scene.store = CoalescedSearch(scene.store)
    localizer = None
    if localize_processes > 0:
        localizer = scene.localizer = LocalizeProcesses(localize_processes)
    app = FastAPI(
        title="lang-splat-vdb",
        description=f"Open-vocabulary queries on the Gaussian scene of {scene.run_dir}. Coordinates in the capture frame "
                    f"(the dataset's transforms.json frame) unless frame='training'.",
        version="1",
    )
    if localizer is not None:
        app.router.on_shutdown.append(localizer.close)
    answers: OrderedDict[str, tuple[tuple, Answer]] = OrderedDict()  # query id -> (request, answer)
    by_request: dict[tuple, str] = {}
    lock = threading.Lock()
    header = APIKeyHeader(name=API_KEY_HEADER, auto_error=False)
    errors = {400: {"model": ErrorOut}, 401: {"model": ErrorOut}, 404: {"model": ErrorOut},
              422: {"model": ErrorOut}, 503: {"model": ErrorOut}}

    def remember(qid: str, key: tuple, answer: Answer) -> None:
        """Keep the answer under its id (and request), forgetting the least recently used."""
        with lock:
            answers[qid] = (key, answer)
            by_request[key] = qid
            while len(answers) > keep_answers:
                old, (old_key, _) = answers.popitem(last=False)
                if by_request.get(old_key) == old:
                    del by_request[old_key]

    unauthorized = f"missing or wrong API key: send the header {API_KEY_HEADER}"

    def key_ok(key: Optional[str]) -> bool:
        return api_key is None or (key is not None and secrets.compare_digest(key.encode(), api_key.encode()))

    def check_key(key: Optional[str] = Depends(header)) -> None:
        if not key_ok(key):
            raise _Error(401, unauthorized)

    @app.exception_handler(_Error)
    async def _on_error(request: Request, exc: _Error):
        return JSONResponse({"error": exc.message}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _on_invalid(request: Request, exc: RequestValidationError):
        # FastAPI checks the body before the key: a stranger learns nothing of the schema
        if not key_ok(request.headers.get(API_KEY_HEADER)):
            return JSONResponse({"error": unauthorized}, status_code=401)
        msgs = []
        for e in exc.errors():
            if e.get("type") == "json_invalid":
                msgs.append(f"the request body is not valid JSON ({e.get('ctx', {}).get('error', 'decode error')})")
                continue
            where = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
            msgs.append(f"{where or 'body'}: {e.get('msg')}")
        return JSONResponse({"error": "; ".join(msgs) or "invalid request"}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _on_http(request: Request, exc: StarletteHTTPException):
        msg = exc.detail if isinstance(exc.detail, str) else "error"
        if exc.status_code == 404 and msg == "Not Found":
            msg = f"no such endpoint {request.url.path}; see /docs"
        return JSONResponse({"error": msg}, status_code=exc.status_code)

    @app.exception_handler(Exception)
    async def _on_crash(request: Request, exc: Exception):
        return JSONResponse({"error": f"internal error ({type(exc).__name__}); the service log has details"},
                            status_code=500)

    @app.get("/health", response_model=Health)
    def health() -> Health:
        return Health(
            status="ok",
            run=str(scene.run_dir),
            n_gaussians=scene.n_gaussians,
            n_embedded=scene.n_embedded,
            encoder=scene.encoder_name,
            store=store_name,
            read_only_store=scene.read_only,
            default_threshold={"cosine": scene.threshold_for("cosine"), "relevancy": scene.threshold_for("relevancy")},
            queries_kept=len(answers),
            search_calls=getattr(scene.store, "calls", 0),
            store_search_calls=getattr(scene.store, "batches", 0),
            clusterings_in_processes=0 if localizer is None else localizer.sent,
        )

    @app.post("/query", response_model=QueryResponse, responses=errors, dependencies=[Depends(check_key)])
    def query(req: QueryRequest) -> Response:
        from lang_splat_vdb.store import StoreError

        key = (req.text, req.threshold, req.limit, req.mode, req.frame)
        with lock:
            qid = by_request.get(key)
            answer = answers[qid][1] if qid in answers else None
            if answer is not None:
                answers.move_to_end(qid)
        if answer is None:
            try:
                answer = scene.answer(req.text, req.threshold, req.limit, req.mode, frame=req.frame)
            except StoreError as e:
                raise _Error(503, str(e)) from None
            except ValueError as e:
                raise _Error(400, str(e)) from None
            qid = uuid.uuid4().hex
            if shared_queries is not None:
                _write_request(shared_queries, qid, key)
            remember(qid, key, answer)
        # Encoded here by pydantic's own serializer: returned as a Response, the body skips
        # FastAPI's second validation of the model and its encoding through Python objects.
        return Response(_response(qid, answer, req.members).model_dump_json(), media_type="application/json")

    @app.get("/objects/{query_id}/{index}.ply", responses={200: {"content": {"application/octet-stream": {}}}, **errors},
             dependencies=[Depends(check_key)], response_class=Response)
    def object_ply(query_id: str, index: int, frame: Literal["capture", "training", "model"] = "capture") -> Response:
        if not _QUERY_ID.fullmatch(query_id):
            shown = query_id if len(query_id) <= 40 else query_id[:40] + "..."
            raise _Error(404, f"no query {shown!r}: query ids are the 32 hex digits that POST /query returns")
        with lock:
            entry = answers.get(query_id)
        answer = entry[1] if entry is not None else None
        if answer is None and shared_queries is not None:
            key = _read_request(shared_queries, query_id)  # asked of another worker
            if key is not None:
                answer = scene.answer(*key[:4], frame=key[4])
                remember(query_id, key, answer)
        if answer is None:
            raise _Error(404, f"no query {query_id}: unknown, or forgotten (the service keeps the last {keep_answers}); "
                              f"POST /query again")
        if not 0 <= index < len(answer.objects):
            which = f"indices 0..{len(answer.objects) - 1}" if answer.objects else "it found nothing"
            raise _Error(404, f"query {query_id} has {len(answer.objects)} objects ({which}); no object {index}")
        try:
            data = ply_bytes(object_gaussians(scene, answer.objects[index], frame))
        except ValueError as e:
            raise _Error(400, str(e)) from None
        name = f"{_slug(answer.objects[index].label)}_{index}.ply"
        return Response(data, media_type="application/octet-stream",
                        headers={"Content-Disposition": f'attachment; filename="{name}"'})

    return app


def _write_request(folder: Path, qid: str, key: tuple) -> None:
    tmp = folder / f".{qid}.tmp"
    tmp.write_text(json.dumps(list(key)))
    os.replace(tmp, folder / f"{qid}.json")  # whole or absent, for a worker reading it


def _read_request(folder: Path, qid: str) -> Optional[tuple]:
    try:
        return tuple(json.loads((folder / f"{qid}.json").read_text()))
    except FileNotFoundError:
        return None


def _response(qid: str, answer: Answer, members: bool) -> QueryResponse:
    objs = []
    for o in answer.objects:
        d = o.to_dict(with_members=members)
        d["ply_url"] = f"/objects/{qid}/{o.index}.ply"
        objs.append(ObjectOut(**d))
    base = answer.to_dict(with_members=False)
    base.pop("objects")
    return QueryResponse(query_id=qid, objects=objs, **base)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")[:40] or "object"


class _Error(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def serve(run_dir, host: str = "127.0.0.1", port: int = 8000, api_key: Optional[str] = None,
          log_level: str = "info", batch_searches: Optional[bool] = None, workers: int = 1,
          localize_processes: Optional[int] = None, on_ready: Optional[Callable[[], None]] = None) -> None:
    """Load the run and serve it until interrupted.

    on_ready: called once the run has opened and the settings are checked, just before the
    server starts (e.g. to say where it listens only when it will).

    workers: 1 (default) serves from this process, which owns the store; N > 1 starts N
    processes (`worker_app`), each reading the store read-only.
    batch_searches: see `create_app` (None: on unless LSVDB_SERVE_BATCH=0).
    localize_processes: processes clustering the matches for a single-process service
    (`LocalizeProcesses`); None: $LSVDB_SERVE_LOCALIZE_PROCESSES, else one per core; 0: in
    the request threads. Several workers cluster in their own threads."""
    import uvicorn

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if localize_processes is None:
        setting = os.environ.get("LSVDB_SERVE_LOCALIZE_PROCESSES", "").strip()
        try:
            localize_processes = int(setting) if setting else (os.cpu_count() or 1)
        except ValueError:
            raise ValueError(f"LSVDB_SERVE_LOCALIZE_PROCESSES={setting!r}: give a whole number (0: cluster in the "
                             "request threads)") from None
    if localize_processes < 0:
        raise ValueError(f"localize processes must be 0 (in the request threads) or more, got {localize_processes}")
    _one_thread_kernels()
    if workers > 1:
        import shutil
        import tempfile

        Scene.open(run_dir, read_only=True).close()  # a bad run fails here, once, with its message
        shared = Path(tempfile.mkdtemp(prefix="lsvdb-serve-queries-"))
        os.environ[_WORKER_ENV] = json.dumps({"run": str(run_dir), "api_key": api_key, "batch": batch_searches,
                                              "shared": str(shared)})
        if on_ready:
            on_ready()
        try:
            uvicorn.run("lang_splat_vdb.service:worker_app", factory=True, host=host, port=port,
                        log_level=log_level, workers=workers)
        finally:
            shutil.rmtree(shared, ignore_errors=True)
        return
    scene = Scene.open(run_dir)
    try:
        scene.warm_up()
        app = create_app(scene, api_key=api_key, batch_searches=batch_searches, localize_processes=localize_processes)
        if on_ready:
            on_ready()
        uvicorn.run(app, host=host, port=port, log_level=log_level, workers=1)
    finally:
        scene.close()


_WORKER_ENV = "LSVDB_SERVE_WORKER"


def _one_thread_kernels() -> None:
    """torch and numpy's BLAS on one thread each, for the whole process.

    Requests run in parallel threads; each is many small kernels (text tower, IVF scoring,
    the clustering's 3-d products) that gain nothing from intra-op threads and, on a busy
    machine, wait on them: with numpy's OpenBLAS on its default two threads a query at 1M
    Gaussians took 57 ms of CPU for 29 ms of wall time, with one 34 ms for 31 ms."""
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    threadpool_limits(1, user_api="blas")


def worker_app() -> FastAPI:
    """The app of one `lsvdb serve --workers N` process (uvicorn imports it by name; the
    settings come from the parent through the environment)."""
    cfg = json.loads(os.environ[_WORKER_ENV])
    _one_thread_kernels()
    scene = Scene.open(cfg["run"], read_only=True)
    scene.warm_up()
    app = create_app(scene, api_key=cfg["api_key"], batch_searches=cfg["batch"], shared_queries=Path(cfg["shared"]))
    app.router.on_shutdown.append(scene.close)
    return app
