"""The HTTP service, as a client would use it: FastAPI's TestClient on a mapped synthetic
scene, and once the real `lsvdb serve` process beside a CLI query on the same run."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from lang_splat_vdb import synthetic
from lang_splat_vdb.gaussians import Gaussians
from lang_splat_vdb.scene import EmbedConfig, Scene, embed_ply
from lang_splat_vdb.service import create_app

KEY = "s3cret-key"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("svc")
    truth = synthetic.make_scene("ci", 0)
    data = synthetic.write_scene(truth, root / "data", render=True)
    return truth, embed_ply(data / "scene.ply", data, root / "run", EmbedConfig(semantics="oracle", progress=False))


@pytest.fixture(scope="module")
def client(run):
    with Scene.open(run[1]) as scene:
        yield TestClient(create_app(scene)), scene


def test_health_and_schema(client):
    c, scene = client
    h = c.get("/health").json()
    assert h["status"] == "ok" and h["n_gaussians"] == scene.n_gaussians and h["n_embedded"] <= h["n_gaussians"]
    assert h["default_threshold"]["cosine"] == 0.5
    schema = c.get("/openapi.json").json()
    assert {"/query", "/health", "/objects/{query_id}/{index}.ply"} <= set(schema["paths"])
    assert "QueryRequest" in schema["components"]["schemas"]


def test_query_then_download_the_object(client, run):
    c, scene = client
    truth = run[0]
    cat = truth.objects[truth.instances("cat")[0]]
    r = c.post("/query", json={"text": "cat; moon", "members": True})
    assert r.status_code == 200
    body = r.json()
    assert len(body["query_id"]) == 32 and body["n_matches"].keys() == {"cat", "moon"}
    first_cat = next(o for o in body["objects"] if o["label"] == "cat")
    assert np.all(np.asarray(first_cat["centroid"]) >= cat.box_min.numpy())
    assert np.all(np.asarray(first_cat["centroid"]) <= cat.box_max.numpy())
    assert first_cat["frame"] == "capture" and len(first_cat["member_ids"]) == first_cat["n_gaussians"]
    ply = c.get(first_cat["ply_url"])
    assert ply.status_code == 200 and ply.headers["content-type"] == "application/octet-stream"
    assert 'filename="cat_' in ply.headers["content-disposition"]
    path = scene.run_dir.parent / "downloaded.ply"
    path.write_bytes(ply.content)
    g = Gaussians.read_ply(path)
    assert g.n == first_cat["n_gaussians"]
    np.testing.assert_allclose(g.means.numpy(), scene.xyz[np.sort(first_cat["member_ids"])], atol=1e-5)
    # The same request again is the same answer (kept), a different one a new id.
    again = c.post("/query", json={"text": "cat; moon", "members": True}).json()
    assert again["query_id"] == body["query_id"] and again["objects"] == body["objects"]
    other = c.post("/query", json={"text": "cat", "limit": 20}).json()
    assert other["query_id"] != body["query_id"] and other["n_matches"]["cat"] <= 20
    assert "member_ids" not in other["objects"][0] or other["objects"][0]["member_ids"] is None


@pytest.mark.parametrize(
    "body, status, words",
    [
        ({"text": ""}, 400, "empty"),
        ({"text": "     "}, 400, "empty"),
        ({"text": "x" * 10_000}, 422, "1000 characters"),
        ({"text": "cat", "threshold": 1.5}, 422, "threshold"),
        ({"text": "cat", "threshold": -2}, 422, "threshold"),
        ({"text": "cat", "mode": "relevancy", "threshold": -0.5}, 400, "threshold"),
        ({"text": "cat", "limit": 0}, 422, "limit"),
        ({"text": "cat", "limit": 1_000_000_000}, 400, "limit"),
        ({"text": "cat", "mode": "fuzzy"}, 422, "mode"),
        ({"text": "dog"}, 400, "vocabulary"),
        ({}, 422, "text"),
        ({"text": 5}, 422, "text"),
        ({"text": None}, 422, "text"),
        (b'{"text": "cat", "threshold": NaN}', 422, "threshold"),
        (b'{"text": "cat", "threshold": Infinity}', 422, "threshold"),
        ({"text": "cat", "threshold": "high"}, 422, "threshold"),
        ({"text": "cat", "mode": "relevancy", "threshold": 1.5}, 422, "threshold"),
        ({"text": "cat", "limit": 2.5}, 422, "limit"),
        ({"text": "cat", "limit": -3}, 422, "limit"),
        ({"text": "cat", "frame": "training"}, 400, "training frame"),
        ({"text": "cat", "frame": "camera"}, 422, "frame"),
        ({"text": ";;;"}, 400, "no phrase"),
        ({"text": "but not the table"}, 400, "nothing to look for"),
        ({"text": "\u200b\u200b ; \ufeff"}, 400, "no phrase"),  # nothing visible
        ({"text": "\u0000"}, 400, "empty"),
        ({"text": "cat", "treshold": -1.0}, 422, "treshold"),  # misspelt: refused, not ignored
        ({"text": "cat", "threshold": True}, 422, "threshold"),
        ({"text": "cat", "limit": "10"}, 422, "limit"),
        ({"text": "cat", "members": "yes"}, 422, "members"),
    ],
)
def test_bad_requests_get_a_json_error_not_a_stack_trace(client, body, status, words):
    c, _ = client
    if isinstance(body, bytes):  # what a JSON encoder would refuse to write (NaN)
        r = c.post("/query", content=body, headers={"content-type": "application/json"})
    else:
        r = c.post("/query", json=body)
    assert r.status_code == status, r.text
    assert words in r.json()["error"] and "Traceback" not in r.text


def test_unknown_or_malicious_object_urls_are_404(client):
    c, _ = client
    qid = c.post("/query", json={"text": "cat"}).json()["query_id"]
    for url, words in [
        ("/objects/not-an-id/0.ply", "32 hex"),
        ("/objects/" + "0" * 32 + "/0.ply", "unknown"),
        (f"/objects/{qid}%0A/0.ply", "32 hex"),  # a trailing newline is no id
        ("/objects/" + "a" * 5000 + "/0.ply", "aaa...'"),  # a long one is not echoed whole
        (f"/objects/{qid}/99.ply", "no object 99"),
        ("/objects/..%2F..%2F..%2Fetc%2Fpasswd/0.ply", "no such endpoint"),
        ("/objects/../../etc/passwd", "no such endpoint"),
    ]:
        r = c.get(url)
        assert r.status_code == 404 and words in r.json()["error"], (url, r.text)
    r = c.post("/query", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and "not valid JSON" in r.json()["error"]
    r = c.post("/query", json=["cat"])
    assert r.status_code == 422 and "Traceback" not in r.text
    for url, status, words in [
        (f"/objects/{qid}/-1.ply", 404, "no object -1"),
        (f"/objects/{qid}/{10**30}.ply", 404, "no object"),
        (f"/objects/{qid}/zero.ply", 422, "index"),
        (f"/objects/{qid}/0.ply?frame=training", 400, "training frame"),
        (f"/objects/{qid}/0.ply?frame=elsewhere", 422, "frame"),
    ]:
        r = c.get(url)
        assert r.status_code == status and words in r.json()["error"], (url, r.text)


def test_api_key_is_required_when_set(run):
    with Scene.open(run[1]) as scene:
        c = TestClient(create_app(scene, api_key=KEY))
        assert c.get("/health").status_code == 200  # health stays open for probes
        r = c.post("/query", json={"text": "cat"})
        assert r.status_code == 401 and "X-API-Key" in r.json()["error"]
        assert c.post("/query", json={"text": "cat"}, headers={"X-API-Key": "wrong"}).status_code == 401
        r = c.post("/query", json={"text": "cat"}, headers={"X-API-Key": KEY})
        assert r.status_code == 200
        url = r.json()["objects"][0]["ply_url"]
        assert c.get(url).status_code == 401
        assert c.get(url, headers={"X-API-Key": KEY}).status_code == 200
        bad_body = {"content": b"{not json", "headers": {"content-type": "application/json"}}
        assert c.post("/query", **bad_body).status_code == 401  # the key first, then the body
        bad_body["headers"]["X-API-Key"] = KEY
        assert c.post("/query", **bad_body).status_code == 422
        assert c.get(url.rsplit("/", 1)[0] + "/zero.ply").status_code == 401  # a bad index: the key first too


def test_an_unknown_run_or_one_still_being_embedded_is_refused_with_what_to_do(run, tmp_path, capsys):
    """`lsvdb serve` on a folder that is not a run, on a run whose embedding has not
    finished (no lsvdb_run.json yet), and on a run whose store is still being populated
    (its manifest says so): one line saying what is wrong, exit 2, no traceback."""
    import shutil

    from lang_splat_vdb.cli import main

    unfinished = tmp_path / "unfinished"
    shutil.copytree(run[1], unfinished)
    (unfinished / "lsvdb_run.json").unlink()
    populating = tmp_path / "populating"
    shutil.copytree(run[1], populating)
    manifest_path = populating / "store" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    n = manifest["population"]["n_total"]
    manifest["population"].update(done=n // 2, complete=False)  # what a population under way records
    manifest_path.write_text(json.dumps(manifest))
    for folder, words in [(tmp_path / "nope", "does not exist"), (unfinished, "still running writes"),
                          (populating, "still being populated")]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rc = main(["serve", str(folder), "--port", str(_free_port())])
        err = capsys.readouterr().err
        assert rc == 2 and words in err and "Traceback" not in err, (folder, err)
        assert "serving" not in err  # said only when it will


def test_concurrent_requests_share_store_searches_and_get_their_own_answers(run):
    """Requests arriving while a search runs are searched together (one store call for
    the queue), and each gets exactly the answer it gets alone."""
    from concurrent.futures import ThreadPoolExecutor

    from lang_splat_vdb.service import CoalescedSearch

    with Scene.open(run[1]) as scene:
        alone = {}
        bodies = [{"text": t, "threshold": thr} for t in ("cat", "moon", "cells", "astronaut")
                  for thr in (0.5, 0.7)]
        plain = TestClient(create_app(scene, batch_searches=False))
        for b in bodies:
            alone[(b["text"], b["threshold"])] = plain.post("/query", json=b).json()

        # A store whose first search waits until the other requests have queued behind it.
        gate, seen = threading.Event(), []

        class Gated:
            def __init__(self, store):
                self.store = store

            def search(self, queries, **kw):
                seen.append(len(queries))
                if len(seen) == 1:
                    assert gate.wait(30)
                return self.store.search(queries, **kw)

            def __getattr__(self, name):
                return getattr(self.store, name)

        real = scene.store
        scene.store = Gated(real)
        try:
            app = create_app(scene)
            c = TestClient(app)
            with ThreadPoolExecutor(len(bodies)) as pool:
                futs = [pool.submit(c.post, "/query", json=b) for b in bodies]
                deadline = time.time() + 30
                while c.get("/health").json()["search_calls"] < len(bodies) and time.time() < deadline:
                    time.sleep(0.02)
                gate.set()
                got = [f.result().json() for f in futs]
        finally:
            scene.store = real
        health = c.get("/health").json()
    assert health["search_calls"] == len(bodies)
    assert health["store_search_calls"] == 2 and seen == [1, len(bodies) - 1]  # the first alone, then the queue at once
    for b, g in zip(bodies, got):
        a = alone[(b["text"], b["threshold"])]
        assert g["n_matches"] == a["n_matches"]
        assert [o["n_gaussians"] for o in g["objects"]] == [o["n_gaussians"] for o in a["objects"]]
        for og, oa in zip(g["objects"], a["objects"]):
            np.testing.assert_allclose(og["centroid"], oa["centroid"], atol=1e-9)
    assert isinstance(CoalescedSearch(real).store, type(real))


def test_clustering_in_worker_processes_gives_each_concurrent_request_its_own_objects(run):
    """As `lsvdb serve` runs it (shared searches, clustering in worker processes), eight
    requests at once get the objects that each gets alone from the plain path: the same
    Gaussians, boxes and sizes; the scores to within a bfloat16 product's error (a lone query
    is scored in bfloat16, several at once in float32 on CPUs without bfloat16
    instructions, `store._bf16_products`)."""
    from concurrent.futures import ThreadPoolExecutor

    def same(x, y, n: int, key=""):
        """Structure, text and integers exactly; floats to 1e-4 (they are score-weighted), the
        scores to 2e-3 (total_score: n members' worth)."""
        if isinstance(x, dict):
            assert x.keys() == y.keys(), key
            for k in x.keys() - {"ply_url"}:
                same(x[k], y[k], n, k)
        elif isinstance(x, list):
            assert len(x) == len(y), key
            for u, v in zip(x, y):
                same(u, v, n, key)
        elif isinstance(x, float):
            tol = 2e-3 * n if key == "total_score" else 2e-3 if key.endswith("_score") else 1e-4
            assert abs(x - y) <= tol, (key, x, y)
        else:
            assert x == y, (key, x, y)

    bodies = [{"text": t, "threshold": thr, "members": True} for t in ("cat", "moon", "cells", "astronaut")
              for thr in (0.5, 0.7)]
    with Scene.open(run[1]) as scene:
        plain = TestClient(create_app(scene, batch_searches=False))
        alone = [plain.post("/query", json=b).json() for b in bodies]
        with TestClient(create_app(scene, localize_processes=2)) as c:
            with ThreadPoolExecutor(len(bodies)) as pool:
                got = [f.result().json() for f in [pool.submit(c.post, "/query", json=b) for b in bodies]]
    assert any(a["objects"] for a in alone)
    for a, g in zip(alone, got):
        assert g["n_matches"] == a["n_matches"] and len(g["objects"]) == len(a["objects"])
        for og, oa in zip(g["objects"], a["objects"]):
            same(og, oa, oa["n_gaussians"])


def test_localize_processes_cluster_like_localize_itself_alone_and_at_once():
    """A lone call clusters in its own thread; calls that come while one runs go to the
    worker processes; every call gets what localize itself gives, to the bit, with BLAS on
    one thread as in the service (its products sum in another order on two)."""
    from concurrent.futures import ThreadPoolExecutor

    from threadpoolctl import threadpool_limits

    from lang_splat_vdb.localize import localize
    from lang_splat_vdb.service import LocalizeProcesses

    rng = np.random.default_rng(0)
    xyz = np.concatenate([rng.normal(c, 0.05, size=(8000, 3)) for c in ((0, 0, 0), (1, 0, 0), (0, 2, 0))])
    scores, ids, weights = rng.uniform(0.3, 0.9, len(xyz)), np.arange(len(xyz)) * 3, rng.uniform(0.1, 1, len(xyz))
    with threadpool_limits(1, user_api="blas"):
        want = localize(xyz, scores, ids, weights)
        pool = LocalizeProcesses(2)
        try:
            alone = pool(xyz, scores, ids, weights)
            assert pool.sent == 0
            start = threading.Barrier(4)

            def call(_):
                start.wait()
                return pool(xyz, scores, ids, weights)

            with ThreadPoolExecutor(4) as threads:
                together = list(threads.map(call, range(4)))
            assert pool.sent >= 1
        finally:
            pool.close()
    assert len(want) == 3
    for got in [alone, *together]:
        assert len(got) == len(want)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g.member_ids, w.member_ids)
            np.testing.assert_array_equal(g.centroid, w.centroid)
            np.testing.assert_array_equal(g.obb_half_extents, w.obb_half_extents)
            np.testing.assert_array_equal(g.aabb_min, w.aabb_min)
    with pytest.raises(ValueError, match="whole number >= 1"):
        LocalizeProcesses(0)


def test_clustering_processes_stay_light():
    """The service's clustering processes import neither torch nor the service (a spawned
    process imports the parent's main module first: `lsvdb`'s cli must not bring torch)."""
    from lang_splat_vdb.service import LocalizeProcesses

    pool = LocalizeProcesses(1)
    try:
        loaded = pool._pool.submit(eval, "[m for m in ('torch', 'lang_splat_vdb.service') if m in __import__('sys').modules]")
        assert loaded.result() == []
    finally:
        pool.close()
    cli = subprocess.run([sys.executable, "-c", "import sys, lang_splat_vdb.cli; print('torch' in sys.modules)"],
                         capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1], check=True)
    assert cli.stdout.strip() == "False"


def test_a_bad_search_in_a_shared_batch_fails_only_its_own_request(run):
    from lang_splat_vdb.service import CoalescedSearch
    from lang_splat_vdb.store import StoreError

    with Scene.open(run[1]) as scene:
        shared = CoalescedSearch(scene.store)
        dim = int(scene.info["provenance"]["encoder_dim"])
        good = np.random.default_rng(0).normal(size=(2, dim)).astype(np.float32)
        jobs = [dict(queries=good[0], threshold=0.0), dict(queries=np.zeros(dim, np.float32), threshold=0.0),
                dict(queries=good[1], threshold=None, limit=7)]
        from lang_splat_vdb.service import _Search

        batch = [_Search(np.atleast_2d(j["queries"]), j.get("threshold"), j.get("limit"), None, False) for j in jobs]
        shared._run_group(batch)
        assert isinstance(batch[1].error, StoreError) and "zero" in str(batch[1].error)
        direct = scene.store.search(good, threshold=[0.0, None], limit=[None, 7])
        for job, want in zip((batch[0], batch[2]), direct):
            assert job.error is None
            np.testing.assert_array_equal(job.hits[0].ids, want.ids)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serving(run_dir, *args, env):
    """`lsvdb serve RUN ARGS` in a child process; yields (its URL, the process) once /health answers."""
    import httpx

    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "lang_splat_vdb.cli", "serve", str(run_dir), "--port", str(port),
                             "--log-level", "warning", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.time() + 240
        while True:
            try:
                if httpx.get(url + "/health", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None or time.time() > deadline:
                out = proc.stdout.read().decode(errors="replace") if proc.poll() is not None else ""
                pytest.fail(f"lsvdb serve {' '.join(args)} did not come up (exit {proc.poll()}): {out[-2000:]}")
            time.sleep(0.5)
        yield url, proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_lsvdb_serve_runs_beside_a_cli_query_of_the_same_run(run, capsys):
    """The service owns the run's store; `lsvdb query` on the same run still answers (it
    reads the store's index read-only) and both give the same objects."""
    import httpx

    from lang_splat_vdb.cli import main

    with serving(run[1], env=dict(os.environ, LSVDB_API_KEY=KEY, OMP_NUM_THREADS="1")) as (url, _):
        served = httpx.post(url + "/query", json={"text": "cat"}, headers={"X-API-Key": KEY}, timeout=60).json()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert main(["query", str(run[1]), "cat", "--json"]) == 0
        local = json.loads(capsys.readouterr().out)
        assert [o["n_gaussians"] for o in local["objects"]] == [o["n_gaussians"] for o in served["objects"]]
        np.testing.assert_allclose(local["objects"][0]["centroid"], served["objects"][0]["centroid"], atol=1e-9)


def test_an_object_url_works_on_any_worker(run, tmp_path):
    """With several worker processes the download may reach another worker than the query
    did: it finds the query's request in the shared folder and answers with the same object."""
    shared = tmp_path / "queries"
    shared.mkdir()
    with Scene.open(run[1], read_only=True) as a, Scene.open(run[1], read_only=True) as b:
        first = TestClient(create_app(a, shared_queries=shared))
        second = TestClient(create_app(b, shared_queries=shared))
        body = first.post("/query", json={"text": "cat"}).json()
        assert body["objects"], body
        url = body["objects"][0]["ply_url"]
        assert second.get(url).content == first.get(url).content
        assert second.get(f"/objects/{'0' * 32}/0.ply").status_code == 404  # asked of no worker


@pytest.mark.slow
def test_lsvdb_serve_with_two_workers_answers_and_serves_objects(run):
    import httpx

    with serving(run[1], "--workers", "2", env=dict(os.environ, OMP_NUM_THREADS="1")) as (url, _):
        assert httpx.get(url + "/health", timeout=10).json()["read_only_store"] is True
        body = httpx.post(url + "/query", json={"text": "cat"}, timeout=60).json()
        assert body["objects"]
        ply_url = url + body["objects"][0]["ply_url"]
        sizes = {len(httpx.get(ply_url, timeout=60).content) for _ in range(6)}  # whichever worker answers
        assert len(sizes) == 1 and sizes.pop() > 100


@pytest.mark.slow
def test_a_killed_service_leaves_no_clustering_process_behind(run):
    """The clustering processes die with the service, also when it is killed outright
    (SIGKILL: no shutdown handler runs), so nothing goes on holding memory."""
    import psutil

    with serving(run[1], "--localize-processes", "2", env=dict(os.environ, OMP_NUM_THREADS="1")) as (url, proc):
        children = psutil.Process(proc.pid).children(recursive=True)
        workers = [c for c in children if "spawn_main" in " ".join(c.cmdline())]
        assert len(workers) == 2, [c.cmdline() for c in children]
        proc.kill()
        proc.wait()
        gone, alive = psutil.wait_procs(children, timeout=20)
        assert not alive, [c.cmdline() for c in alive]
