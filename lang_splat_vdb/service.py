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

Security: binds 127.0.0.1 unless told otherwise. With an API key, every endpoint but
/health, /docs and /openapi.json needs the header `X-API-Key: <key>`. Errors are JSON
`{"error": "..."}` with a 4xx status (400 bad request, 401 key, 404 unknown, 422 invalid
field, 503 store unavailable); an unexpected failure is a 500 with a one-line message,
never a stack trace.
"""

from __future__ import annotations

import re
import secrets
import threading
import uuid
from collections import OrderedDict
from typing import Literal, Optional

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import APIKeyHeader
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from lang_splat_vdb.export import object_gaussians, ply_bytes
from lang_splat_vdb.query import MAX_QUERY_CHARS
from lang_splat_vdb.scene import Answer, Scene

API_KEY_HEADER = "X-API-Key"
_QUERY_ID = re.compile(r"^[0-9a-f]{32}$")


class QueryRequest(BaseModel):
    text: str = Field(..., max_length=MAX_QUERY_CHARS, description="what to find: 'bear', 'mug; kettle', 'chair but not the table'")
    threshold: Optional[float] = Field(None, ge=-1.0, le=1.0, description="cosine in [-1, 1] (cosine mode) or relevancy in [0, 1]; none: the run's default")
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


class ErrorOut(BaseModel):
    error: str


def create_app(scene: Scene, api_key: Optional[str] = None, keep_answers: int = 256) -> FastAPI:
    """The FastAPI app serving one loaded scene (see the module docstring)."""
    app = FastAPI(
        title="lang-splat-vdb",
        description=f"Open-vocabulary queries on the Gaussian scene of {scene.run_dir}. Coordinates in the capture frame "
                    f"(the dataset's transforms.json frame) unless frame='training'.",
        version="1",
    )
    answers: OrderedDict[str, tuple[tuple, Answer]] = OrderedDict()  # query id -> (request, answer)
    by_request: dict[tuple, str] = {}
    lock = threading.Lock()
    header = APIKeyHeader(name=API_KEY_HEADER, auto_error=False)
    errors = {400: {"model": ErrorOut}, 401: {"model": ErrorOut}, 404: {"model": ErrorOut},
              422: {"model": ErrorOut}, 503: {"model": ErrorOut}}

    def check_key(key: Optional[str] = Depends(header)) -> None:
        if api_key is None:
            return
        if key is None or not secrets.compare_digest(key.encode(), api_key.encode()):
            raise _Error(401, f"missing or wrong API key: send the header {API_KEY_HEADER}")

    @app.exception_handler(_Error)
    async def _on_error(request: Request, exc: _Error):
        return JSONResponse({"error": exc.message}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _on_invalid(request: Request, exc: RequestValidationError):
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
            store=type(scene.store).__name__,
            read_only_store=scene.read_only,
            default_threshold={"cosine": scene.threshold_for("cosine"), "relevancy": scene.threshold_for("relevancy")},
            queries_kept=len(answers),
        )

    @app.post("/query", response_model=QueryResponse, responses=errors, dependencies=[Depends(check_key)])
    def query(req: QueryRequest) -> QueryResponse:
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
            with lock:
                answers[qid] = (key, answer)
                by_request[key] = qid
                while len(answers) > keep_answers:
                    old, (old_key, _) = answers.popitem(last=False)
                    if by_request.get(old_key) == old:
                        del by_request[old_key]
        return _response(qid, answer, req.members)

    @app.get("/objects/{query_id}/{index}.ply", responses={200: {"content": {"application/octet-stream": {}}}, **errors},
             dependencies=[Depends(check_key)], response_class=Response)
    def object_ply(query_id: str, index: int, frame: Literal["capture", "training", "model"] = "capture") -> Response:
        if not _QUERY_ID.match(query_id):
            raise _Error(404, f"no query {query_id!r}: query ids are the 32 hex digits that POST /query returns")
        with lock:
            entry = answers.get(query_id)
        answer = entry[1] if entry is not None else None
        if answer is None:
            raise _Error(404, f"no query {query_id}: unknown, or forgotten (the service keeps the last {keep_answers}); "
                              f"POST /query again")
        if not 0 <= index < len(answer.objects):
            raise _Error(404, f"query {query_id} has {len(answer.objects)} objects (indices 0..{len(answer.objects) - 1}); "
                              f"no object {index}")
        try:
            data = ply_bytes(object_gaussians(scene, answer.objects[index], frame))
        except ValueError as e:
            raise _Error(400, str(e)) from None
        name = f"{_slug(answer.objects[index].label)}_{index}.ply"
        return Response(data, media_type="application/octet-stream",
                        headers={"Content-Disposition": f'attachment; filename="{name}"'})

    return app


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
          log_level: str = "info") -> None:
    """Load the run and serve it until interrupted (one process, one worker: it owns the store)."""
    import torch
    import uvicorn

    # Requests run in parallel threads; each is a few small kernels (text tower, IVF
    # scoring) that gain nothing from intra-op threads and, on a busy machine, wait on them.
    torch.set_num_threads(1)
    scene = Scene.open(run_dir)
    try:
        scene.warm_up()
        app = create_app(scene, api_key=api_key)
        uvicorn.run(app, host=host, port=port, log_level=log_level, workers=1)
    finally:
        scene.close()
