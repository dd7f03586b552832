"""The FastAPI application: the search API, gallery images by id, health, and the static page.

``create_app(pipeline, gallery)`` takes a pipeline and an already built gallery index (models and
the index are loaded once, before the first request). Endpoints:

- ``GET /api/search?q=&k=&alpha=``: the top-k ranked by the fused score, with every score that
  placed each image and the fusion's inputs, so a client can re-sort for another alpha itself; each
  hit names its image by URL (``image_url``), never by the server's file path;
- ``GET /api/images/{image_id}`` (``?size=`` for a JPEG thumbnail): only images of the gallery,
  looked up by id in the gallery's id map (no part of the request path is ever joined to a file path),
  and only while the file still resolves inside the gallery root and holds the indexed content;
- ``GET /api/health``; ``GET /openapi.json`` and ``/docs`` (Swagger UI served from the
  ``swagger-ui-py`` package, no CDN); ``GET /`` the page (``static/``).

A failure answers a generic 500: what failed (a model error may name a URL) goes to the server log only.

HEAD on each of them answers like GET without the body (``HeadAsGet``).
"""

# No ``from __future__ import annotations``: FastAPI must see the endpoint annotations, which use locals.
import hashlib
import importlib.util
import io
import json
import logging
import os
from pathlib import Path
from typing import Annotated, Any, Optional

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field, create_model
from starlette.concurrency import run_in_threadpool
from starlette.convertors import Convertor, register_url_convertor

from ..data.dataset import GalleryImage
from ..data.filters import parse_where
from ..errors import CgrsError, DataError
from ..io import redact
from ..pipeline import GalleryIndex, Hit, Pipeline
from .service import PRIVATE_HIT_FIELDS, LRUCache, ProgressFactory, SearchService, ServiceLimits

STATIC = Path(__file__).resolve().parent / "static"
WEB_IMAGE_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png", ".webp": "image/webp",
                   ".gif": "image/gif"}
FAILED = {"message": "the server could not answer this request; the server log says why"}
log = logging.getLogger("cgrs.server")


class AnyText(Convertor):
    """A path parameter matching any text, new lines included (Starlette's ``path`` stops at one)."""

    regex = "(?s:.*)"
    convert = to_string = staticmethod(str)


register_url_convertor("anytext", AnyText())

# -- response models (for the OpenAPI spec) ---------------------------------------------------------
# One definition of a hit, the ranking core's (cgrs.fusion.Hit), less the server-side fields.
HitModel = create_model("ApiHit", **{name: (f.annotation, f) for name, f in Hit.model_fields.items()
                                     if name not in PRIVATE_HIT_FIELDS},
                        image_url=(str, Field(description="the image, relative to the server (?size=N: a thumbnail)")),
                        file_name=(str, Field(description="the image's file name, without its folder")))


class SearchResponse(BaseModel):
    query: str
    k: int
    alpha: float
    alpha_note: str = Field(description="the alpha and where it came from, in plain words")
    fusion: Optional[dict[str, Any]] = Field(description="how final_score was made, to re-sort for another alpha: "
                                             "normalization (none | minmax | zscore, per query over the candidates), "
                                             "coarse_input, missing_caption_score, formula; null for a filtered or "
                                             "example search (ask again with the new alpha)")
    hidden: int = Field(0, description="near-duplicates hidden (dedupe)")
    hits: list[HitModel]
    like: Optional[str] = Field(None, description="the example image's id, when the search was by example")
    cached: bool = Field(description="this exact (query, k, alpha) was answered before")
    stage1_cached: bool = Field(description="stage 1 and caption scores came from the candidate cache (or from "
                                            "another request for the same query computing them at the same time)")
    batch: int = Field(description="new queries whose models ran in the same batch as this one (0: none ran for it)")
    timings_ms: dict[str, float]


class HealthResponse(BaseModel):
    status: str
    images: int
    encoder: str
    rescorer: Optional[str]
    captioner: str
    text_encoder: str
    k: int = Field(description="the default number of results")
    top_k: int = Field(description="how many candidates the pipeline re-ranks by caption")
    max_k: int
    alpha: float
    alpha_source: str = Field(description="where the default alpha came from: flag or config, calibration, paper default")
    alpha_note: str = Field(description="the default alpha and its source in plain words")
    normalization: str
    max_query_chars: int
    cache: dict[str, Any]


def _invalid_body(errors: list[dict]) -> dict:
    """A 422 body: a message naming each parameter, and the errors without the (possibly 10 kB) input echoed."""
    plain = (lambda ctx: {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in ctx.items()})
    detail = [{k: plain(v) if k == "ctx" else v for k, v in e.items() if k in ("loc", "msg", "type", "ctx")} for e in errors]
    return {"message": "invalid request: " + "; ".join(f"{(e.get('loc') or ['request'])[-1]}: {e.get('msg', 'invalid value')}"
                                                      for e in errors), "detail": detail}


def create_app(pipeline: Pipeline, gallery: GalleryIndex, *, limits: ServiceLimits | None = None,
               warm_up: bool = True, caption_gallery: bool = False, thumbnail_cache: int = 1024,
               title: str = "cgrs", progress: ProgressFactory | None = None) -> FastAPI:
    """The app over one pipeline and one built gallery index.

    ``warm_up`` loads every model and embeds the stored captions now rather than on the first
    requests; ``caption_gallery`` captions the whole gallery at start-up (otherwise captions the
    store lacks are made on demand, for the top-k of each new query). ``progress(label, total)``
    returns an ``advance(n)`` callback for the start-up steps.
    """
    service = SearchService(pipeline, gallery, limits)
    if warm_up:
        service.warm_up(caption_gallery=caption_gallery, progress=progress)
    lim = service.limits
    thumbnails: LRUCache[bytes] = LRUCache(thumbnail_cache)

    app = FastAPI(title=f"{title} search API", version="1", docs_url=None, redoc_url=None,
                  description="Caption-guided text-to-image retrieval over one gallery: stage-1 dual-encoder "
                              "search, then the top-k re-ranked by caption similarity.")
    app.state.service = service

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content=_invalid_body(list(exc.errors())))

    @app.exception_handler(Exception)
    async def _failed(request: Request, exc: Exception) -> JSONResponse:
        log.error("%s %s failed: %s: %s", request.method, request.url.path, type(exc).__name__, redact(str(exc)))
        return JSONResponse(status_code=500, content=FAILED)

    app.add_exception_handler(CgrsError, _failed)  # answered here; any other exception is re-raised to the log

    def reject(name: str, message: str) -> RequestValidationError:
        return RequestValidationError([{"loc": ("query", name), "msg": message, "type": "value_error"}])

    @app.get("/api/search", response_model=SearchResponse, tags=["search"],
             responses={422: {"description": "a parameter outside its bounds (the message names it)"}})
    async def search(
        q: Annotated[Optional[str], Query(min_length=1, max_length=lim.max_query_chars, description="the query text (q, like, or both)")] = None,
        k: Annotated[Optional[int], Query(ge=1, le=service.max_k, description=f"how many results (default {service.default_k})")] = None,
        alpha: Annotated[Optional[float], Query(ge=0.0, le=1.0, allow_inf_nan=False, description=f"weight of the coarse score (default {service.fusion.alpha})")] = None,
        near: Annotated[Optional[str], Query(description="LAT,LON: with within, only images taken within that many km")] = None,
        within: Annotated[Optional[float], Query(gt=0, allow_inf_nan=False, description="km around near")] = None,
        bbox: Annotated[Optional[str], Query(description="MIN_LON,MIN_LAT,MAX_LON,MAX_LAT (min_lon > max_lon: across the antimeridian)")] = None,
        after: Annotated[Optional[str], Query(description="ISO date: taken on or after it")] = None,
        before: Annotated[Optional[str], Query(description="ISO date: taken before it")] = None,
        folder: Annotated[Optional[str], Query(max_length=1000, description="only images under this sub-folder of the gallery")] = None,
        platform: Annotated[Optional[str], Query(description="drone | satellite | ground")] = None,
        min_score: Annotated[Optional[float], Query(allow_inf_nan=False, description="a cut-off on the fused score (the stage-1 score beyond the re-ranked top_k)")] = None,
        like: Annotated[Optional[str], Query(max_length=1000, description="a gallery image id: search by that image")] = None,
        dedupe: Annotated[Optional[float], Query(gt=0, le=1, description="hide hits within this cosine of a better hit")] = None,
    ) -> Response:
        """The top-k of the query, ranked by the fused score (``hits`` in final order); filters restrict
        the gallery before the top-k is taken."""
        if not (q or "").strip() and like is None:
            raise reject("q", "Field required: a query text with at least one non-space character, or like=<image id>")
        if like is not None and like not in gallery.row_of:
            raise reject("like", "not a gallery image id")
        try:
            where = parse_where(near=near, within=within, bbox=bbox, after=after, before=before, folder=folder,
                                platform=platform, min_score=min_score)
        except DataError as exc:  # "<parameter> <value>: <why>"
            name, _, why = str(exc).partition(" ")
            raise reject(name.rstrip(":"), why) from None
        options = {"where": where if where.model_fields_set else None, "image": like, "dedupe": dedupe}
        options = {name: value for name, value in options.items() if value is not None}
        answer = service.lookup(q or "", k, alpha, **options)  # a cache hit is answered on the event loop
        cached = answer is not None
        if answer is None:  # models run in the thread pool, one computation at a time
            answer, cached = await run_in_threadpool(service.search, q or "", k, alpha, **options)
        body = dict(answer, like=like, cached=cached)
        return Response(json.dumps(body), media_type="application/json",  # ASCII: any id serialises
                        headers={"X-Cache": "hit" if cached else "miss"})

    root = gallery_root(gallery.images)

    @app.get("/api/images/{image_id:anytext}", tags=["images"],
             responses={200: {"content": {"image/jpeg": {}, "image/png": {}}}, 404: {"description": "not a gallery image"}})
    def image(image_id: str,
              size: Annotated[Optional[int], Query(ge=16, le=1024, description="longest side of a JPEG thumbnail")] = None) -> Response:
        """A gallery image by id (the original file, or a thumbnail with ``size``)."""
        row = gallery.row_of.get(image_id)
        image = gallery.images[row] if row is not None else None
        headers = {"Cache-Control": "public, max-age=3600", "X-Content-Type-Options": "nosniff"}
        data = thumbnails.get((row, size)) if image else None
        if data is None:
            data = indexed_bytes(image, root) if image else None
            if data is None:  # not an id, or its file changed since indexing: nothing about the file is said
                return JSONResponse(status_code=404, content={"message": f"no gallery image with id {image_id[:200]!r}"})
            web_type = WEB_IMAGE_TYPES.get(image.path.suffix.lower())
            if size is None and web_type:
                return Response(data, media_type=web_type, headers=headers)
            data = _jpeg(data, size)  # an ImageLoadError is a generic 500 (its message names the file)
            thumbnails.put((row, size), data)
        return Response(data, media_type="image/jpeg", headers=headers)

    @app.get("/api/health", response_model=HealthResponse, tags=["service"])
    def health() -> dict:
        """Liveness, what is loaded, the defaults and bounds of /api/search, and cache counters."""
        return {"status": "ok", **service.describe(), "cache": service.stats()}

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    swagger = importlib.util.find_spec("swagger_ui")  # swagger-ui-py: the Swagger UI files, no CDN
    if swagger is not None and swagger.origin:
        app.mount("/docs-assets", StaticFiles(directory=Path(swagger.origin).parent / "static"), name="docs-assets")

        @app.get("/docs", include_in_schema=False)
        def docs() -> Response:
            return get_swagger_ui_html(openapi_url=app.openapi_url, title=app.title, swagger_favicon_url="data:,",
                                       swagger_js_url="/docs-assets/swagger-ui-bundle.js",
                                       swagger_css_url="/docs-assets/swagger-ui.css",
                                       swagger_ui_parameters={"validatorUrl": None})
    app.add_middleware(HeadAsGet)
    return app


class HeadAsGet:
    """ASGI middleware: HEAD on any GET endpoint answers as GET does (status, headers, Content-Length),
    without the body. FastAPI routes declare GET only, so HEAD would otherwise be 405."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            return await self.app(scope, receive, send)

        async def headers_only(message) -> None:
            if message["type"] == "http.response.body":
                if message.get("more_body", False):
                    return
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        await self.app(dict(scope, method="GET"), receive, headers_only)


def gallery_root(images: list[GalleryImage]) -> Path:
    """The folder holding every gallery file, symlinks resolved, recorded at start-up with each file's
    content hash (its key: computed once, when the gallery was indexed)."""
    for image in images:
        _ = image.key
    return Path(os.path.commonpath([os.path.dirname(os.path.realpath(image.path)) for image in images] or ["/"]))


def indexed_bytes(image: GalleryImage, root: Path) -> bytes | None:
    """The image file's bytes while it resolves inside ``root`` and holds the content that was indexed
    (its content hash is the image's key), else None. The bytes checked are the bytes served."""
    try:
        path = image.path.resolve(strict=True)
        data = path.read_bytes() if path.is_relative_to(root) else None
    except OSError:
        return None
    return data if data is not None and hashlib.sha256(data).hexdigest() == image.key else None


def _jpeg(data: bytes, size: int | None) -> bytes:
    """The image as JPEG bytes, its longest side at most ``size``."""
    from ..data.images import load_image

    image = load_image(io.BytesIO(data)).convert("RGB")
    if size:
        image.thumbnail((size, size))
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=85)
    return buffer.getvalue()


__all__ = ["create_app", "SearchResponse", "HitModel", "HealthResponse"]
