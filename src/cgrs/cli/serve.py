"""``cgrs serve``: the HTTP API and the search page over one indexed gallery."""

from __future__ import annotations

import time
from typing import Annotated

import typer

from ..errors import DataError
from .app import app
from .common import build_gallery, check_range, console, data_flags, load_dataset, open_pipeline, pipeline_flags, progress_bars

LOG_LEVELS = ("critical", "error", "warning", "info", "debug", "trace")  # uvicorn's


@app.command()
@pipeline_flags
@data_flags
def serve(flags: dict, data: dict,
          host: Annotated[str, typer.Option("--host", help="interface to listen on (0.0.0.0 for every interface)")] = "127.0.0.1",
          port: Annotated[int, typer.Option("--port", "-p", help="TCP port")] = 8000,
          max_k: Annotated[int, typer.Option("--max-k", help="largest k /api/search accepts")] = 100,
          max_query_chars: Annotated[int, typer.Option("--max-query-chars", help="longest query /api/search accepts")] = 1000,
          caption_gallery: Annotated[bool, typer.Option("--caption-gallery/--caption-on-demand", help="caption the whole gallery at start-up, or only each new query's top-k when it is asked")] = False,
          log_level: Annotated[str, typer.Option("--log-level", help="uvicorn log level")] = "info") -> None:
    """Serve the search API and page: models and the index load once, then answers are cached."""
    try:
        import uvicorn

        from ..server import ServiceLimits, create_app
    except ImportError as exc:
        if (exc.name or "").split(".")[0] not in ("uvicorn", "fastapi", "starlette", "swagger_ui"):
            raise
        raise DataError(f"cgrs serve needs the server extra ({exc.name} is missing): pip install 'cgrs[server]'") from None

    check_range(port, "--port", low=1, high=65535)
    check_range(max_k, "--max-k", low=1)
    check_range(max_query_chars, "--max-query-chars", low=1)
    log_level = log_level.lower()
    if log_level not in LOG_LEVELS:
        raise DataError(f"--log-level {log_level!r}: use one of {', '.join(LOG_LEVELS)}")
    started = time.perf_counter()
    pipe = open_pipeline(flags)
    dataset = load_dataset(data)
    limits = ServiceLimits(max_k=max_k, max_query_chars=max_query_chars)
    with progress_bars() as bars:
        gallery = build_gallery(pipe, dataset, bars)
        web = create_app(pipe, gallery, limits=limits, caption_gallery=caption_gallery, progress=bars,
                         title=f"cgrs: {dataset.name}")
    shown = f"[{host}]" if ":" in host else host
    console.print(f"{len(gallery)} images of {dataset.name} ready in {time.perf_counter() - started:.1f}s "
                  f"(stage 1 {pipe.encoder.id}, captions {pipe.captioner.id}); "
                  f"page: http://{shown}:{port}/  API docs: http://{shown}:{port}/docs")
    try:
        uvicorn.run(web, host=host, port=port, log_level=log_level)
    finally:
        pipe.close()


__all__ = ["serve"]
