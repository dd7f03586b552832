"""``cgrs serve``: the HTTP API and the search page over one indexed gallery."""

from __future__ import annotations

import time
from typing import Annotated

import typer

from ..errors import DataError
from ..pipeline import Pipeline
from .app import app
from .common import (
    AlphaOpt,
    CacheOpt,
    CaptionerOpt,
    ConfigOpt,
    DataOpt,
    DeviceOpt,
    EncoderOpt,
    ImageRootOpt,
    IndexOpt,
    KItmOpt,
    NormOpt,
    PoolingOpt,
    PromptOpt,
    QueriesOpt,
    RescorerOpt,
    SplitOpt,
    TextEncoderOpt,
    TopKOpt,
    build_config,
    check_range,
    console,
    load_dataset,
    progress_bars,
)

LOG_LEVELS = ("critical", "error", "warning", "info", "debug", "trace")  # uvicorn's


@app.command()
def serve(config: ConfigOpt = None, data: DataOpt = None, split: SplitOpt = None, queries: QueriesOpt = None,
          image_root: ImageRootOpt = None, encoder: EncoderOpt = None, index: IndexOpt = None,
          rescorer: RescorerOpt = None, k_itm: KItmOpt = None, captioner: CaptionerOpt = None,
          prompt: PromptOpt = None, text_encoder: TextEncoderOpt = None, top_k: TopKOpt = None,
          alpha: AlphaOpt = None, normalization: NormOpt = None, caption_pooling: PoolingOpt = None,
          cache_dir: CacheOpt = None, device: DeviceOpt = None,
          host: Annotated[str, typer.Option("--host", help="interface to listen on (0.0.0.0 for every interface)")] = "127.0.0.1",
          port: Annotated[int, typer.Option("--port", "-p", help="TCP port")] = 8000,
          max_k: Annotated[int, typer.Option("--max-k", help="largest k /api/search accepts")] = 100,
          max_query_chars: Annotated[int, typer.Option("--max-query-chars", help="longest query /api/search accepts")] = 1000,
          caption_gallery: Annotated[bool, typer.Option("--caption-gallery/--caption-on-demand", help="caption the whole gallery at start-up, or only each new query's top-k when it is asked")] = False,
          log_level: Annotated[str, typer.Option("--log-level", help="uvicorn log level")] = "info") -> None:
    """Serve the search API and page: models and the index load once, then answers are cached."""
    import uvicorn

    from ..server import ServiceLimits, create_app

    check_range(port, "--port", low=1, high=65535)
    check_range(max_k, "--max-k", low=1)
    check_range(max_query_chars, "--max-query-chars", low=1)
    log_level = log_level.lower()
    if log_level not in LOG_LEVELS:
        raise DataError(f"--log-level {log_level!r}: use one of {', '.join(LOG_LEVELS)}")
    started = time.perf_counter()
    pipe = Pipeline(build_config(config, cache="read", encoder=encoder, index=index, rescorer=rescorer, k_itm=k_itm,
                                 captioner=captioner, prompt=prompt, text_encoder=text_encoder, top_k=top_k,
                                 alpha=alpha, normalization=normalization, caption_pooling=caption_pooling,
                                 cache_dir=cache_dir, device=device))
    dataset = load_dataset(data, split, queries, image_root)
    limits = ServiceLimits(max_k=max_k, max_query_chars=max_query_chars)
    with progress_bars() as bars:
        gallery = pipe.build_index(dataset.images, bars("embed gallery", pipe.pending_embeddings(dataset.images)))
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
