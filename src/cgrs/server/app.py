"""The FastAPI application: the search API, gallery images by id, health, and the static page.

``create_app(pipeline, gallery)`` takes a pipeline and an already built gallery index (models and
the index are loaded once, before the first request). Endpoints:

- ``GET /api/search?q=&k=&alpha=``: the top-k ranked by the fused score, with every score that
  placed each image and the fusion's inputs, so a client can re-sort for another alpha itself;
- ``GET /api/images/{image_id}`` (``?size=`` for a JPEG thumbnail): only images of the gallery,
  looked up by id in the gallery's id map; no part of the request path is ever joined to a file path;
- ``GET /api/health``; ``GET /openapi.json`` and ``/docs``; ``GET /`` the page (``static/``).

HEAD on each of them answers like GET without the body (``HeadAsGet``).
"""

# No ``from __future__ import annotations``: FastAPI must see the endpoint annotations, which use locals.
import io
import json
from pathlib import Path
from typing import Annotated, Any, Optional

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from ..errors import CgrsError, ImageLoadError
from ..pipeline import GalleryIndex, Pipeline
from ..pipeline.ranking import Hit
from .service import LRUCache, ProgressFactory, SearchService, ServiceLimits

STATIC = Path(__file__).resolve().parent / "static"
WEB_IMAGE_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png", ".webp": "image/webp",
                   ".gif": "image/gif"}


# -- response models (for the OpenAPI spec) ---------------------------------------------------------
HitModel = Hit  # one definition of a hit: the ranking core's (cgrs.pipeline.ranking.Hit)


class FusionModel(BaseModel):
    normalization: str = Field(description="none | minmax | zscore, applied per query over the k candidates")
    coarse_input: str = Field(description="which hit field fusion uses as the coarse score: coarse_score or rescore")
    missing_caption_score: float = Field(description="the caption score fusion uses for an image without a caption")
    formula: str


class SearchResponse(BaseModel):
    query: str
    k: int
    alpha: float
    fusion: FusionModel
    hits: list[Hit]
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
    top_k: int
    max_k: int
    alpha: float
    alpha_source: str = Field(description="where the default alpha came from: flag or config, calibration, paper default")
    normalization: str
    max_query_chars: int
    cache: dict[str, Any]


def _validation_message(errors: list[dict]) -> str:
    parts = []
    for error in errors:
        loc = error.get("loc", ())
        name = loc[-1] if loc else "request"
        parts.append(f"{name}: {error.get('msg', 'invalid value')}")
    return "invalid request: " + "; ".join(parts)


def _clean(errors: list[dict]) -> list[dict]:
    """Validation errors without the (possibly 10 kB) offending input echoed back."""
    out = []
    for error in errors:
        item = {k: v for k, v in error.items() if k in ("loc", "msg", "type")}
        if "ctx" in error:
            item["ctx"] = {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in error["ctx"].items()}
        out.append(item)
    return out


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

    app = FastAPI(title=f"{title} search API", version="1",
                  description="Caption-guided text-to-image retrieval over one gallery: stage-1 dual-encoder "
                              "search, then the top-k re-ranked by caption similarity.")
    app.state.service = service

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = list(exc.errors())
        return JSONResponse(status_code=422, content={"message": _validation_message(errors), "detail": _clean(errors)})

    @app.exception_handler(CgrsError)
    async def _failed(_request: Request, exc: CgrsError) -> JSONResponse:
        return JSONResponse(status_code=500, content={"message": str(exc), "detail": type(exc).__name__})

    def reject(name: str, message: str) -> RequestValidationError:
        return RequestValidationError([{"loc": ("query", name), "msg": message, "type": "value_error"}])

    @app.get("/api/search", response_model=SearchResponse, tags=["search"],
             responses={422: {"description": "a parameter outside its bounds (the message names it)"}})
    async def search(
        q: Annotated[str, Query(min_length=1, max_length=lim.max_query_chars, description="the query text")],
        k: Annotated[Optional[int], Query(ge=1, le=service.max_k, description=f"candidates re-ranked (default {service.default_k})")] = None,
        alpha: Annotated[Optional[float], Query(ge=0.0, le=1.0, allow_inf_nan=False, description=f"weight of the coarse score (default {service.fusion.alpha})")] = None,
    ) -> Response:
        """The top-k of the query, ranked by the fused score (``hits`` in final order)."""
        if not q.strip():
            raise reject("q", "String should contain at least one non-space character")
        answer = service.lookup(q, k, alpha)  # a cache hit is answered on the event loop
        cached = answer is not None
        if answer is None:  # models run in the thread pool, one computation at a time
            answer, cached = await run_in_threadpool(service.search, q, k, alpha)
        body = dict(answer, cached=cached)
        return Response(json.dumps(body, ensure_ascii=False), media_type="application/json",
                        headers={"X-Cache": "hit" if cached else "miss"})

    @app.get("/api/images/{image_id:path}", tags=["images"],
             responses={200: {"content": {"image/jpeg": {}, "image/png": {}}}, 404: {"description": "not a gallery image"}})
    def image(image_id: str,
              size: Annotated[Optional[int], Query(ge=16, le=1024, description="longest side of a JPEG thumbnail")] = None) -> Response:
        """A gallery image by id (the original file, or a thumbnail with ``size``)."""
        row = gallery.row_of.get(image_id)
        if row is None:
            return JSONResponse(status_code=404, content={"message": f"no gallery image with id {image_id[:200]!r}"})
        path = gallery.images[row].path
        web_type = WEB_IMAGE_TYPES.get(path.suffix.lower())
        headers = {"Cache-Control": "public, max-age=3600", "X-Content-Type-Options": "nosniff"}
        unreadable = JSONResponse(status_code=500, content={"message": f"gallery image {image_id!r} cannot be read on the server"})
        if size is None and web_type:
            return FileResponse(path, media_type=web_type, headers=headers) if path.is_file() else unreadable
        key = (row, size)
        data = thumbnails.get(key)
        if data is None:
            try:
                data = _jpeg(path, size)
            except ImageLoadError:  # its message names the server's file path: not for the client
                return unreadable
            thumbnails.put(key, data)
        return Response(data, media_type="image/jpeg", headers=headers)

    @app.get("/api/health", response_model=HealthResponse, tags=["service"])
    def health() -> dict:
        """Liveness, what is loaded, the defaults and bounds of /api/search, and cache counters."""
        return {"status": "ok", **service.describe(), "cache": service.stats()}

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    app.add_middleware(HeadAsGet)
    return app


class HeadAsGet:
    """ASGI middleware: HEAD on any GET endpoint answers as GET does (status, headers, Content-Length),
    without the body. FastAPI routes declare GET only, so HEAD would otherwise be 405."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return

        async def headers_only(message) -> None:
            if message["type"] == "http.response.body":
                if message.get("more_body", False):
                    return
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        await self.app(dict(scope, method="GET"), receive, headers_only)


def _jpeg(path: Path, size: int | None) -> bytes:
    """The image as JPEG bytes, its longest side at most ``size``."""
    from ..data.images import load_image

    image = load_image(path).convert("RGB")
    if size:
        image.thumbnail((size, size))
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=85)
    return buffer.getvalue()


__all__ = ["create_app", "SearchResponse", "HitModel", "HealthResponse"]
