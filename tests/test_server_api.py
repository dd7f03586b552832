"""The HTTP API (cgrs.server): validation, image serving without path traversal, the search shape,
the caches and concurrent requests. A tiny random-weight CLIP for stage 1, the real MiniLM for
caption scores, and a deterministic test captioner over 24 real demo images."""

from __future__ import annotations

import contextlib
import io
import json
import re
import socket
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from cgrs.captioners import CAPTIONERS, Captioner, CaptionOutcome  # noqa: E402
from cgrs.data import open_dataset  # noqa: E402
from cgrs.fusion import fuse  # noqa: E402
from cgrs.pipeline import Pipeline, PipelineConfig  # noqa: E402

NO_CAPTION_SUFFIX = "82"  # the test captioner fails for these ids: fusion must cope with missing captions


class ClassNameCaptioner(Captioner):
    """Captions an image by its UCM class (the id without its number); fails for ids ending in 82."""

    id = "server-test-classname"
    prompt = "describe the scene"
    batch_size = 64

    def caption_batch(self, jobs):
        out = []
        for job in jobs:
            cls = re.sub(r"\d+$", "", job.image_id)
            if job.image_id.endswith(NO_CAPTION_SUFFIX):
                out.append(CaptionOutcome(job.key, error="test captioner: refused"))
            else:
                out.append(CaptionOutcome(job.key, text=f"an aerial photograph of {cls} seen from above"))
        return out


if "server-test" not in CAPTIONERS.names():
    CAPTIONERS.register("server-test", "test captioner: the image's class name")(ClassNameCaptioner)


@pytest.fixture(scope="module")
def pipe_and_gallery(small_gallery, tiny_clip, tmp_path_factory):
    config = PipelineConfig(encoder=f"hf:{tiny_clip}", captioner="server-test",
                            cache_dir=tmp_path_factory.mktemp("server_cache"), workers=0)
    pipe = Pipeline(config)
    dataset = open_dataset(small_gallery, None)
    gallery = pipe.build_index(dataset.images)
    yield pipe, gallery
    pipe.close()


@pytest.fixture(scope="module")
def app(pipe_and_gallery):
    from cgrs.server import ServiceLimits, create_app

    pipe, gallery = pipe_and_gallery
    return create_app(pipe, gallery, limits=ServiceLimits(max_k=50, max_query_chars=500))


@pytest.fixture(scope="module")
def client(app):
    from fastapi.testclient import TestClient

    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def live(app):
    """The same app behind a real uvicorn server on a loopback port: (host, port)."""
    with serving(app) as address:
        yield address


@contextlib.contextmanager
def serving(app):
    """``app`` behind a real uvicorn server on a loopback port: (host, port)."""
    import uvicorn

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.time() + 20
    while not server.started:
        assert time.time() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield "127.0.0.1", port
    server.should_exit = True
    thread.join(10)
    sock.close()


def raw_get(host: str, port: int, target: str) -> tuple[int, bytes]:
    """Send the request target byte for byte (no client-side normalisation of ``..``)."""
    with socket.create_connection((host, port), timeout=10) as s:
        s.sendall(f"GET {target} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    status = int(data.split(b" ", 2)[1])
    return status, data.partition(b"\r\n\r\n")[2]


# -- search ----------------------------------------------------------------------------------------
def test_health_names_models_and_bounds(client, pipe_and_gallery):
    pipe, _ = pipe_and_gallery
    body = client.get("/api/health").json()
    assert body["status"] == "ok"
    assert body["images"] == 24
    assert body["captioner"] == "server-test-classname"
    assert body["k"] == body["top_k"] == 20 and body["max_k"] == 24  # bounded by the gallery too
    assert body["alpha"] == 0.3 and body["normalization"] == pipe.fusion_settings().normalization
    assert body["alpha_source"].startswith("the paper's default") and body["alpha_note"].startswith("alpha 0.3 (")


def test_search_shape_and_agreement_with_the_pipeline(client, pipe_and_gallery):
    pipe, gallery = pipe_and_gallery
    r = client.get("/api/search", params={"q": "an airplane parked on the tarmac", "k": 12, "alpha": 0.4})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["query"] == "an airplane parked on the tarmac" and body["k"] == 12 and body["alpha"] == 0.4
    assert body["fusion"]["normalization"] == "none" and body["fusion"]["coarse_input"] == "coarse_score"
    hits = body["hits"]
    assert len(hits) == 12
    assert set(hits[0]) >= {"image_id", "coarse_score", "caption_score", "final_score", "coarse_rank",
                            "final_rank", "caption", "image_url", "file_name"}
    assert [h["final_rank"] for h in hits] == list(range(1, 13))
    assert sorted(h["coarse_rank"] for h in hits) == list(range(1, 13))
    finals = [h["final_score"] for h in hits]
    assert finals == sorted(finals, reverse=True)
    for h in hits:
        expected_sem = -1.0 if h["caption_score"] is None else h["caption_score"]
        assert h["final_score"] == pytest.approx(0.4 * h["coarse_score"] + 0.6 * expected_sem, abs=1e-5)
        assert (h["caption"] is None) == h["image_id"].endswith(NO_CAPTION_SUFFIX)
    # the same answer as the library's one-call search
    ref = pipe.search(gallery, ["an airplane parked on the tarmac"], k=12, alpha=0.4)[0]
    assert [h["image_id"] for h in hits] == [h.image_id for h in ref.hits]
    assert finals == pytest.approx([h.final_score for h in ref.hits], abs=1e-6)
    assert [h["caption"] for h in hits] == [h.caption for h in ref.hits]


def test_defaults_and_the_gallery_bound(client):
    body = client.get("/api/search", params={"q": "a beach"}).json()
    assert body["k"] == 20 and body["alpha"] == 0.3 and len(body["hits"]) == 20
    body = client.get("/api/search", params={"q": "a beach", "k": 24}).json()
    assert len(body["hits"]) == 24


# -- validation ------------------------------------------------------------------------------------
@pytest.mark.parametrize("params, name, fragment", [
    ({"q": "x", "k": 0}, "k", "greater than or equal to 1"),
    ({"q": "x", "k": 25}, "k", "less than or equal to 24"),
    ({"q": "x", "k": 10**12}, "k", "less than or equal to 24"),
    ({"q": "x", "k": "many"}, "k", "valid integer"),
    ({"q": "x", "alpha": -0.1}, "alpha", "greater than or equal to 0"),
    ({"q": "x", "alpha": 1.5}, "alpha", "less than or equal to 1"),
    ({"q": "x", "alpha": "nan"}, "alpha", "finite"),
    ({"q": ""}, "q", "at least 1 character"),
    ({"q": "   \t "}, "q", "non-space"),
    ({"q": "x" * 10_000}, "q", "at most 500 characters"),
    ({}, "q", "required"),
])
def test_bad_parameters_get_422_with_a_clear_message(client, params, name, fragment):
    r = client.get("/api/search", params=params)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["message"].startswith(f"invalid request: {name}: "), body["message"]
    assert fragment in body["message"], body["message"]
    assert len(r.content) < 2000  # a 10 kB query is not echoed back


# -- images ----------------------------------------------------------------------------------------
def test_gallery_image_bytes_and_thumbnail(client, pipe_and_gallery):
    from PIL import Image

    _, gallery = pipe_and_gallery
    image = gallery.images[0]
    r = client.get(f"/api/images/{image.image_id}")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert r.content == image.path.read_bytes()
    r = client.get(f"/api/images/{image.image_id}", params={"size": 64})
    assert r.status_code == 200
    assert max(Image.open(io.BytesIO(r.content)).size) == 64
    assert client.get(f"/api/images/{image.image_id}", params={"size": 0}).status_code == 422


@pytest.mark.parametrize("target", [
    "/api/images/nosuchimage",
    "/api/images/images/agricultural90.jpg",      # the file's path, not its id
    "/api/images/..%2F..%2Fetc%2Fpasswd",
    "/api/images/%2e%2e%2f%2e%2e%2fetc%2fpasswd",
    "/api/images/%2E%2E/%2E%2E/etc/passwd",
    "/api/images/%252e%252e%252f%252e%252e%252fetc%252fpasswd",  # double-encoded
    "/api/images/%2fetc%2fpasswd",
    "/api/images//etc/passwd",
    "/api/images/..%5c..%5cetc%5cpasswd",
    "/api/images/captions.jsonl",
])
def test_no_request_path_reaches_the_file_system(client, target):
    r = client.get(target)
    assert r.status_code == 404, (target, r.status_code)
    assert b"root:" not in r.content


@pytest.mark.parametrize("target", [
    "/api/images/../../etc/passwd",
    "/api/images/../../../../../../etc/passwd",
    "/api/images/..%2f..%2f..%2fetc%2fpasswd",
    "/api/images/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
    "/static/../../../../etc/passwd",
    "/static/..%2f..%2f..%2f..%2fetc%2fpasswd",
])
def test_raw_traversal_targets_over_a_real_socket(live, target):
    status, body = raw_get(*live, target)
    assert status in (400, 404), (target, status)
    assert b"root:" not in body
    if target.startswith("/api/images/"):
        assert b"no gallery image with id" in body  # it reached the handler, which only looks up ids


def test_image_ids_with_slashes_are_looked_up_not_joined(pipe_and_gallery, tmp_path):
    """GeoText ids look like "0839/image-43.jpeg": the id map, never the request path, finds the file."""
    from fastapi.testclient import TestClient

    from cgrs.data.dataset import GalleryImage
    from cgrs.pipeline import GalleryIndex
    from cgrs.server import create_app

    pipe, gallery = pipe_and_gallery
    renamed = [GalleryImage(f"0839/{image.image_id}.jpeg", image.path) for image in gallery.images]
    other = GalleryIndex(renamed, gallery.vectors, gallery.index)
    with TestClient(create_app(pipe, other, warm_up=False)) as c:
        r = c.get("/api/images/" + "0839%2F" + gallery.images[3].image_id + ".jpeg")
        assert r.status_code == 200 and r.content == gallery.images[3].path.read_bytes()
        assert c.get("/api/images/0839/" + gallery.images[3].image_id + ".jpeg").status_code == 200


# -- caches and concurrency ---------------------------------------------------------------------------
def test_answer_cache_and_candidate_cache(client, app, pipe_and_gallery):
    service = app.state.service
    params = {"q": "a baseball field with a diamond", "k": 10, "alpha": 0.3}
    before = service.computed
    first = client.get("/api/search", params=params)
    assert first.headers["x-cache"] == "miss" and first.json()["cached"] is False
    assert service.computed == before + 1
    second = client.get("/api/search", params=params)
    assert second.headers["x-cache"] == "hit" and second.json()["cached"] is True
    assert second.json()["hits"] == first.json()["hits"]
    # surrounding white space does not make a new query
    assert client.get("/api/search", params=dict(params, q="  " + params["q"] + " ")).headers["x-cache"] == "hit"
    # a new alpha re-fuses the cached candidates: stage 1 does not run again
    third = client.get("/api/search", params=dict(params, alpha=0.9)).json()
    assert third["cached"] is False and third["stage1_cached"] is True
    assert service.computed == before + 1
    hits = sorted(first.json()["hits"], key=lambda h: h["coarse_rank"])
    coarse = np.array([h["coarse_score"] for h in hits], np.float32)
    sem = np.array([-1.0 if h["caption_score"] is None else h["caption_score"] for h in hits], np.float32)
    order = np.argsort(-fuse(coarse, sem, 0.9, "none"), kind="stable")
    assert [h["image_id"] for h in third["hits"]] == [hits[i]["image_id"] for i in order]
    # a new k is a new candidate list
    client.get("/api/search", params=dict(params, k=11))
    assert service.computed == before + 2


def test_concurrent_requests_are_safe_and_computed_once(live, app, pipe_and_gallery):
    import httpx

    service = app.state.service
    host, port = live
    queries = [f"concurrency check {i}: tennis courts and a road" for i in range(6)]
    alphas = [0.0, 0.25, 0.5, 1.0]
    jobs = [(q, a) for q in queries for a in alphas] * 3  # 72 requests, 24 distinct answers
    before = service.computed

    def get(job):
        q, a = job
        r = http.get("/api/search", params={"q": q, "k": 15, "alpha": a})
        return job, r.status_code, r.json()

    limits = httpx.Limits(max_connections=16)
    with httpx.Client(base_url=f"http://{host}:{port}", timeout=60, limits=limits) as http, ThreadPoolExecutor(16) as pool:
        results = list(pool.map(get, jobs))
    assert all(status == 200 for _, status, _ in results)
    assert service.computed == before + len(queries)  # stage 1 once per (query, k), whatever the concurrency
    seen: dict = {}
    for job, _, body in results:
        assert body["query"] == job[0] and body["alpha"] == job[1] and len(body["hits"]) == 15
        ids = [h["image_id"] for h in body["hits"]]
        assert seen.setdefault(job, ids) == ids
    assert max(body["batch"] for _, _, body in results) > 1  # new queries waiting on the lock share a batch
    # batched answers equal one-query-at-a-time answers of the library
    pipe, gallery = pipe_and_gallery
    for q in queries:
        ref = pipe.search(gallery, [q], k=15, alpha=0.25)[0]
        assert seen[(q, 0.25)] == [h.image_id for h in ref.hits]
    # each query's 15 candidates are the same set at every alpha; alpha 1 is the coarse order
    for q in queries:
        sets = {frozenset(seen[(q, a)]) for a in alphas}
        assert len(sets) == 1
        coarse_order = [h["image_id"] for h in sorted(
            next(b for j, _, b in results if j == (q, 1.0))["hits"], key=lambda h: h["coarse_rank"])]
        assert seen[(q, 1.0)] == coarse_order


def test_page_and_openapi(client):
    page = client.get("/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    for asset in ("/static/app.js", "/static/style.css"):
        assert client.get(asset).status_code == 200
    spec = client.get("/openapi.json").json()
    assert {"/api/search", "/api/images/{image_id}", "/api/health"} <= set(spec["paths"])
    params = {p["name"]: p for p in spec["paths"]["/api/search"]["get"]["parameters"]}
    assert params["k"]["schema"]["anyOf"][0]["maximum"] == 24
    assert "SearchResponse" in spec["components"]["schemas"]


SECRET_ERROR = "captioner at http://user:PASS@127.0.0.1:9/v1 answered 401 (Authorization: Bearer sk-test-SECRETKEY)"


@pytest.mark.parametrize("error", ["ModelLoadError", "RuntimeError"])
def test_a_failure_answers_a_generic_500_logs_the_details_and_does_not_wedge(app, pipe_and_gallery, monkeypatch,
                                                                             caplog, error):
    """Issue 18.10: the client never sees what failed (a URL with userinfo, a key); the server log does."""
    from fastapi.testclient import TestClient

    from cgrs import errors

    pipe, _ = pipe_and_gallery
    real = pipe.encode_queries
    exc = getattr(errors, error, None) or RuntimeError
    monkeypatch.setattr(pipe, "encode_queries", lambda texts: (_ for _ in ()).throw(exc(SECRET_ERROR)))
    query = f"a failing query ({error})"
    with TestClient(app, raise_server_exceptions=False) as c, caplog.at_level("ERROR", logger="cgrs.server"):
        r = c.get("/api/search", params={"q": query})
        assert r.status_code == 500 and r.json()["message"] == "the server could not answer this request; the server log says why"
        assert "PASS" not in r.text and "SECRETKEY" not in r.text and "127.0.0.1" not in r.text
        assert error in caplog.text and "answered 401" in caplog.text  # the log says what failed, redacted
        assert "SECRETKEY" not in caplog.text and "PASS" not in caplog.text
        monkeypatch.setattr(pipe, "encode_queries", real)
        r = c.get("/api/search", params={"q": query})
        assert r.status_code == 200 and len(r.json()["hits"]) == 20


def test_a_vanished_gallery_file_is_a_404_that_does_not_leak_its_path(pipe_and_gallery, tmp_path):
    from fastapi.testclient import TestClient

    from cgrs.data.dataset import GalleryImage
    from cgrs.pipeline import GalleryIndex
    from cgrs.server import create_app

    pipe, gallery = pipe_and_gallery
    images = list(gallery.images)
    (tmp_path / "gone.jpg").write_bytes(images[0].path.read_bytes())
    images[0] = GalleryImage(images[0].image_id, tmp_path / "gone.jpg")
    with TestClient(create_app(pipe, GalleryIndex(images, gallery.vectors, gallery.index), warm_up=False)) as c:
        (tmp_path / "gone.jpg").unlink()
        for params in ({}, {"size": 64}):
            r = c.get(f"/api/images/{images[0].image_id}", params=params)
            assert r.status_code == 404 and "no gallery image" in r.json()["message"]
            assert str(tmp_path) not in r.text


def _client_over(pipe, gallery, images, **kwargs):
    """A TestClient over the same vectors with other ids or files (row i is still gallery row i)."""
    from fastapi.testclient import TestClient

    from cgrs.pipeline import GalleryIndex
    from cgrs.server import create_app

    return TestClient(create_app(pipe, GalleryIndex(images, gallery.vectors, gallery.index), warm_up=False, **kwargs))


def test_hits_name_their_image_by_url_never_by_server_path(client, pipe_and_gallery, small_gallery):
    """Issue 19.1: each hit has a relative image URL and its file name; no server path anywhere."""
    _, gallery = pipe_and_gallery
    r = client.get("/api/search", params={"q": "a river crossing a forest", "k": 5})
    assert r.status_code == 200 and str(small_gallery) not in r.text and "/images/" not in r.text.replace("/api/images/", "")
    for hit in r.json()["hits"]:
        assert "path" not in hit
        image = gallery.images[gallery.row_of[hit["image_id"]]]
        assert hit["file_name"] == image.path.name and hit["image_url"].startswith("/api/images/")
        assert client.get(hit["image_url"]).content == image.path.read_bytes()


def test_a_replaced_gallery_file_is_not_served(pipe_and_gallery, tmp_path):
    """Issue 18.11: a file swapped for a symlink to /etc/hostname, or rewritten, after start-up is a 404;
    so is a symlink to an identical copy outside the gallery folder."""
    from cgrs.data.dataset import GalleryImage

    pipe, gallery = pipe_and_gallery
    folder = tmp_path / "g"
    folder.mkdir()
    images = []
    for image in gallery.images:
        (folder / image.path.name).write_bytes(image.path.read_bytes())
        images.append(GalleryImage(image.image_id, folder / image.path.name))
    swapped, rewritten, moved, kept = images[0], images[1], images[2], images[3]
    with _client_over(pipe, gallery, images) as c:
        swapped.path.unlink()
        swapped.path.symlink_to("/etc/hostname")
        rewritten.path.write_bytes(kept.path.read_bytes())
        (tmp_path / "outside.jpg").write_bytes(moved.path.read_bytes())
        moved.path.unlink()
        moved.path.symlink_to(tmp_path / "outside.jpg")
        for image in (swapped, rewritten, moved):
            for params in ({}, {"size": 32}):
                r = c.get(f"/api/images/{image.image_id}", params=params)
                assert r.status_code == 404, (image.image_id, params)
                assert Path("/etc/hostname").read_bytes() not in r.content and str(tmp_path) not in r.text
        assert c.get(f"/api/images/{kept.image_id}").content == kept.path.read_bytes()


def test_odd_ids_are_served_and_serialised(pipe_and_gallery):
    """Issues 18.12 and 18.2, over a real socket: an id with a new line (or ?, #, %2F) has a working image
    URL; an id holding a lone surrogate (an undecodable file name) does not crash the JSON answer."""
    import httpx

    from cgrs.data.dataset import GalleryImage
    from cgrs.pipeline import GalleryIndex
    from cgrs.server import create_app

    pipe, gallery = pipe_and_gallery
    odd = ["two\nlines ", "caf\udce9 ", "a?b#c&d=%2F "]
    images = [GalleryImage(odd[i % 3] + image.image_id, image.path) for i, image in enumerate(gallery.images)]
    path_of = {image.image_id: image.path for image in images}
    app = create_app(pipe, GalleryIndex(images, gallery.vectors, gallery.index), warm_up=False)
    with serving(app) as (host, port), httpx.Client(base_url=f"http://{host}:{port}", timeout=60) as c:
        r = c.get("/api/search", params={"q": "a beach with waves", "k": 24})
        assert r.status_code == 200, r.text[:300]
        r.content.decode("ascii")  # the body is plain ASCII JSON
        hits = r.json()["hits"]
        assert {h["image_id"] for h in hits} == set(path_of)
        for hit in hits:
            if "\udce9" not in hit["image_id"]:
                served = c.get(hit["image_url"])
                assert served.status_code == 200, hit["image_url"]
                assert served.content == path_of[hit["image_id"]].read_bytes()


def test_health_names_the_alpha_source_without_a_file_path(pipe_and_gallery, monkeypatch):
    """Issues 18.12 and 19.2: a calibrated alpha is said in plain words; the calibration file's path is not."""
    from cgrs.pipeline import FusionSettings

    pipe, gallery = pipe_and_gallery
    calibrated = FusionSettings(1.0, "none", "calibrated for caption transfer",
                                "/usr/lib/python3/site-packages/cgrs/assets/calibration.json")
    monkeypatch.setattr(pipe, "fusion_settings", lambda alpha=None: calibrated if alpha is None else FusionSettings(alpha, "none", "argument"))
    monkeypatch.setattr(type(pipe.captioner), "id", "retrieval:test@ref-0123", raising=False)
    with _client_over(pipe, gallery, gallery.images) as c:
        body = c.get("/api/health").json()
        assert "site-packages" not in json.dumps(body) and "calibration.json" not in json.dumps(body)
        assert body["alpha_source"] == "calibrated for caption transfer"
        assert body["alpha_note"] == "alpha 1 (calibrated for caption transfer: captions do not change the order)"
        answer = c.get("/api/search", params={"q": "a harbor", "alpha": 0.25}).json()
        assert answer["alpha_note"].startswith("alpha 0.25 (set in the request")


def test_each_request_alpha_takes_alpha_and_normalisation_from_the_library(pipe_and_gallery, monkeypatch):
    """Issue 20.1: the service fuses with what ``Pipeline.fusion_settings(alpha)`` returns for that alpha."""
    from cgrs.pipeline import FusionSettings

    pipe, gallery = pipe_and_gallery
    asked = []

    def settings(alpha=None):
        asked.append(alpha)
        return FusionSettings(0.3, "none", "paper default") if alpha is None else FusionSettings(alpha, "zscore", "argument")

    monkeypatch.setattr(pipe, "fusion_settings", settings)
    with _client_over(pipe, gallery, gallery.images) as c:
        body = c.get("/api/search", params={"q": "tennis courts beside a road", "k": 12, "alpha": 0.6}).json()
    assert 0.6 in asked and body["fusion"]["normalization"] == "zscore"
    hits = sorted(body["hits"], key=lambda h: h["coarse_rank"])
    coarse = np.array([h["coarse_score"] for h in hits], np.float32)
    sem = np.array([-1.0 if h["caption_score"] is None else h["caption_score"] for h in hits], np.float32)
    final = fuse(coarse, sem, 0.6, "zscore")
    order = np.argsort(-final, kind="stable")
    assert [h["image_id"] for h in body["hits"]] == [hits[i]["image_id"] for i in order]
    assert [h["final_score"] for h in body["hits"]] == pytest.approx(final[order].tolist(), abs=1e-5)


def test_docs_work_offline(client):
    """Issue 19.10: /docs loads Swagger UI from this server (the swagger-ui-py package), not from a CDN."""
    pytest.importorskip("swagger_ui")
    page = client.get("/docs")
    assert page.status_code == 200 and "swagger-ui" in page.text
    assert not re.search(r"(src|href)=[\"']?(https?:)?//", page.text), page.text
    for asset in re.findall(r"(?:src|href)=\"(/docs-assets/[^\"]+)\"", page.text):
        assert client.get(asset).status_code == 200, asset
    assert len(re.findall("/docs-assets/", page.text)) == 2


@pytest.fixture
def where_model(monkeypatch):
    """``cgrs.data.filters.Where``; until the library has it, a stand-in with the contract's fields."""
    import types
    from datetime import date
    from typing import Literal, Optional

    from pydantic import BaseModel, ConfigDict

    try:
        from cgrs.data.filters import Where
    except ImportError:
        class Where(BaseModel):
            model_config = ConfigDict(frozen=True, extra="forbid")
            near: Optional[tuple[float, float]] = None
            within_km: Optional[float] = None
            bbox: Optional[tuple[float, float, float, float]] = None
            after: Optional[date] = None
            before: Optional[date] = None
            folder: Optional[str] = None
            platform: Optional[Literal["drone", "satellite", "ground"]] = None
            min_score: Optional[float] = None

        monkeypatch.setitem(sys.modules, "cgrs.data.filters", types.ModuleType("cgrs.data.filters"))
        sys.modules["cgrs.data.filters"].Where = Where
    return Where


def test_filters_example_and_dedupe_reach_the_library(pipe_and_gallery, monkeypatch, where_model):
    """Issue 22's query parameters become one ``Where`` and the ``image`` / ``dedupe`` arguments of
    ``Pipeline.search_candidates`` (recorded here; the filtering itself is the library's,
    tests/test_search_filters.py), whose candidates are kept and re-fused for another alpha."""
    pipe, gallery = pipe_and_gallery
    calls, real = [], pipe.search_candidates

    def search_candidates(gallery, texts, k=None, **options):
        calls.append((texts, k, options))
        return real(gallery, texts or "an example", k)

    monkeypatch.setattr(pipe, "search_candidates", search_candidates)
    like = gallery.images[5].image_id
    with _client_over(pipe, gallery, gallery.images) as c:
        params = {"q": "a parking lot", "near": "47.37,8.54", "within": 2, "bbox": "170,-10,-170,10", "after": "2024-05-01",
                  "before": "2024-06-01", "folder": "drone/day1", "platform": "drone", "min_score": 0.1, "dedupe": 0.97}
        r = c.get("/api/search", params=params)
        assert r.status_code == 200 and r.json()["fusion"] is None, r.text  # the page asks again for another alpha
        assert calls[-1] == ("a parking lot", 20, {"dedupe": 0.97, "where": where_model(
            near=(47.37, 8.54), within_km=2, bbox=(170, -10, -170, 10), after="2024-05-01", before="2024-06-01",
            folder="drone/day1", platform="drone", min_score=0.1)})
        assert c.get("/api/search", params=params).headers["x-cache"] == "hit"
        assert c.get("/api/search", params=dict(params, folder="drone/day2")).headers["x-cache"] == "miss"
        again = c.get("/api/search", params=dict(params, alpha=0.5)).json()
        assert len(calls) == 2 and again["stage1_cached"] is True and again["alpha"] == 0.5
        r = c.get("/api/search", params={"like": like, "k": 5})
        assert r.status_code == 200 and r.json()["like"] == like and calls[-1] == (None, 5, {"image": like})
        body = c.get("/api/search", params={"q": "a parking lot"}).json()
        assert len(calls) == 3 and body["fusion"] is not None  # no filter: the plain candidates, fusion on the page
        for bad, name in [({"near": "47.3"}, "near"), ({"near": "a,b"}, "near"), ({"platform": "boat"}, "platform"),
                          ({"after": "last week"}, "after"), ({"within": -1}, "within"), ({"like": "nosuchimage"}, "like"),
                          ({"dedupe": 1.5}, "dedupe")]:
            r = c.get("/api/search", params={"q": "x", **bad})
            assert r.status_code == 422 and r.json()["message"].startswith(f"invalid request: {name}: "), (bad, r.text)
        assert c.get("/api/search", params={"folder": "x"}).status_code == 422  # q or like is required


def test_filters_and_example_over_a_library_that_has_them(pipe_and_gallery, tmp_path):
    """With the library's filters (issue 22; skipped before they exist): a folder or box filter returns
    only the matching images, whatever the query; like=<id> finds that image first; hits carry their
    place; dedupe says how many near-duplicates it hid."""
    import inspect

    from PIL import Image

    from cgrs.pipeline import GalleryIndex, Pipeline
    from cgrs.server import create_app

    if "where" not in inspect.signature(Pipeline.search).parameters:
        pytest.skip("this library has no search filters yet")
    from fastapi.testclient import TestClient

    from cgrs.data import open_dataset
    from cgrs.data.filters import parse_where

    pipe, gallery = pipe_and_gallery
    root = tmp_path / "g"
    for i, image in enumerate(gallery.images):
        folder = root / ("site-a" if i < 6 else "rest")
        folder.mkdir(parents=True, exist_ok=True)
        exif = Image.Exif()
        if i < 6:  # 47.0..47.005 N, 8.5 E
            exif.get_ifd(0x8825).update({1: "N", 2: (47.0, 0.0, i * 3.0), 3: "E", 4: (8.0, 30.0, 0.0)})
        Image.open(image.path).convert("RGB").save(folder / f"{image.image_id}.jpg", exif=exif, quality=95)
    (root / "rest" / "copy.jpg").write_bytes((root / "rest" / f"{gallery.images[10].image_id}.jpg").read_bytes())
    dataset = open_dataset(root)
    built = pipe.build_index(dataset.images, root=dataset.root)
    site = {image.image_id for image in dataset.images if image.path.parent.name == "site-a"}
    with TestClient(create_app(pipe, GalleryIndex(built.images, built.vectors, built.index, built.metas, built.root),
                               warm_up=False)) as c:
        for params in ({"folder": "site-a"}, {"bbox": "8.4,46.9,8.6,47.1"}, {"near": "47.0,8.5", "within": 2}):
            hits = c.get("/api/search", params={"q": "a harbor with boats", "k": 10, **params}).json()["hits"]
            assert {h["image_id"] for h in hits} == site, params
            assert all(h["lat"] == pytest.approx(47.0, abs=0.01) and h["lon"] == pytest.approx(8.5) for h in hits)
        # another alpha re-fuses the filtered candidates the server keeps: stage 1 does not run again
        reranked = c.get("/api/search", params={"q": "a harbor with boats", "k": 10, "folder": "site-a", "alpha": 0.2}).json()
        assert reranked["stage1_cached"] is True and reranked["alpha"] == 0.2
        assert {h["image_id"] for h in reranked["hits"]} == site
        one = pipe.search(built, "a harbor with boats", 10, 0.2, where=parse_where(**{"--folder": "site-a"}))[0]
        assert [h["image_id"] for h in reranked["hits"]] == [h.image_id for h in one]   # as the library ranks them
        example = sorted(site)[2]
        hits = c.get("/api/search", params={"like": example, "k": 3}).json()["hits"]
        assert hits[0]["image_id"] == example and "path" not in hits[0]
        answer = c.get("/api/search", params={"q": "a harbor with boats", "k": 25, "dedupe": 0.9999}).json()
        assert answer["hidden"] >= 1 and len({h["image_id"] for h in answer["hits"]} & {"rest/copy", f"rest/{gallery.images[10].image_id}"}) == 1


# -- HEAD answers like GET, without a body -----------------------------------------------------------
def _head_targets(pipe_and_gallery) -> list[str]:
    _, gallery = pipe_and_gallery
    image = gallery.images[0].image_id
    return ["/api/health", "/api/search?q=a%20dense%20forest&k=5", f"/api/images/{image}",
            f"/api/images/{image}?size=32", "/", "/openapi.json", "/static/app.js", "/api/images/nosuchimage",
            "/api/search?q=%20%20"]


def test_head_on_get_endpoints_is_get_without_a_body(client, pipe_and_gallery):
    for target in _head_targets(pipe_and_gallery):
        got, head = client.get(target), client.head(target)
        assert head.status_code == got.status_code, (target, head.status_code, got.status_code)
        assert head.content == b"", target
        same = ("content-type",) if target.startswith("/api/search") else ("content-type", "content-length")
        for name in same:  # (a search answer says whether it was cached: its length may differ by a byte)
            assert head.headers.get(name) == got.headers.get(name), (target, name)
    assert client.post("/api/health").status_code == 405  # only HEAD is added


def test_head_over_a_real_socket(live, pipe_and_gallery):
    host, port = live
    for target in ("/api/health", f"/api/images/{pipe_and_gallery[1].images[0].image_id}"):
        with socket.create_connection((host, port), timeout=10) as s:
            s.sendall(f"HEAD {target} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
            data = b""
            while chunk := s.recv(65536):
                data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        assert head.split(b" ", 2)[1] == b"200" and body == b"", (target, data[:200])
        assert int(re.search(rb"content-length: (\d+)", head, re.I).group(1)) > 0
