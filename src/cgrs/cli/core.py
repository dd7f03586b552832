"""The pipeline commands: index, caption, search, evaluate, sweep-alpha, demo."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from ..errors import DataError
from ..io import atomic_write
from ..pipeline import Pipeline, prepare
from ..pipeline import evaluate as run_evaluate
from ..pipeline import sweep_alpha as run_sweep
from .app import app
from .common import (
    build_config,
    build_gallery,
    check_output_dir,
    check_output_file,
    check_query_text,
    check_range,
    data_flags,
    load_dataset,
    open_pipeline,
    out,
    pipeline_flags,
    print_report,
    progress_bars,
)

MAX_SWEEP_STEPS = 1001  # alphas 0, 0.001, ..., 1: finer than any difference recall can show


@app.command()
@pipeline_flags
@data_flags
def index(flags: dict, data: dict,
          check_recall: Annotated[bool, typer.Option("--check-recall", help="report recall@10 of the configured index against exact search")] = False) -> None:
    """Embed the gallery into the embedding store (images already stored are skipped). Index and executor
    options: --set index_options.nprobe=8, --set executor_options.ray_address=auto, ..."""
    from ..index import check_recall as run_check_recall

    pipe = open_pipeline(flags, cache="write")
    dataset = load_dataset(data)
    pending = pipe.pending_embeddings(dataset.images)
    start = time.perf_counter()
    gallery = build_gallery(pipe, dataset)
    elapsed = time.perf_counter() - start
    out.print(f"indexed {len(gallery)} images with {pipe.encoder.id} ({pending} embedded now, "
              f"{len(gallery) - pending} from the store) in {elapsed:.1f}s by executor {pipe.config.executor}; "
              f"index {gallery.index.describe()}; store: {pipe.embedding_store.dir}")
    if check_recall:
        texts = [q.text for q in dataset.queries][:1000]
        query_vectors = pipe.encode_queries(texts) if texts else None
        report = run_check_recall(gallery.index, gallery.vectors, query_vectors, k=10)
        source = f"{len(texts)} dataset queries" if texts else f"{report.n_queries} gallery rows as queries"
        out.print(f"{report.line()} [{source}]")


FILTERS = {"near": "LAT,LON: only images taken within --within KM of this point (EXIF GPS)",
           "within": "KM: the radius of --near", "bbox": "MIN_LON,MIN_LAT,MAX_LON,MAX_LAT: only images inside this box "
           "(MIN_LON > MAX_LON crosses the antimeridian)", "after": "DATE or DATETIME (ISO): only images taken then or later",
           "before": "DATE or DATETIME (ISO): only images taken then or earlier", "folder": "SUBPATH: only images in this "
           "folder of the gallery (and below)", "platform": "drone | satellite | ground", "min_score": "X: only hits "
           "whose final score (coarse beyond the re-ranked top-k) is at least X"}


@app.command()
@pipeline_flags
@data_flags
def search(flags: dict, data: dict,
           texts: Annotated[Optional[list[str]], typer.Argument(help="one or more queries (each a quoted text); none with --image", metavar="[TEXT]...")] = None,
           k: Annotated[int, typer.Option("-k", "--k", help="results per query (the first --top-k are re-ranked with captions, the rest follow in coarse order)")] = 10,
           as_json: Annotated[bool, typer.Option("--json", help="print the results as JSON (one object per query; a list when several)")] = False,
           image: Annotated[Optional[str], typer.Option("--image", help="search by an example image (a file, or a gallery image id); with TEXT, the normalised sum of both embeddings")] = None,
           near: Annotated[Optional[str], typer.Option("--near", help=FILTERS["near"])] = None,
           within: Annotated[Optional[str], typer.Option("--within", help=FILTERS["within"])] = None,
           bbox: Annotated[Optional[str], typer.Option("--bbox", help=FILTERS["bbox"])] = None,
           after: Annotated[Optional[str], typer.Option("--after", help=FILTERS["after"])] = None,
           before: Annotated[Optional[str], typer.Option("--before", help=FILTERS["before"])] = None,
           folder: Annotated[Optional[str], typer.Option("--folder", help=FILTERS["folder"])] = None,
           platform: Annotated[Optional[str], typer.Option("--platform", help=FILTERS["platform"])] = None,
           min_score: Annotated[Optional[str], typer.Option("--min-score", help=FILTERS["min_score"])] = None,
           dedupe: Annotated[Optional[float], typer.Option("--dedupe", help="hide hits whose image embedding is within this cosine of a better hit (e.g. 0.95: overlapping drone frames)")] = None) -> None:
    """Search the gallery for one or more texts (or an example image): each hit's file, coarse and final
    scores, ranks and caption, filtered by place, time and folder where asked."""
    from ..data.filters import parse_where

    texts = texts or []
    if not texts and image is None:
        raise DataError("give a query TEXT, or --image FILE")
    for text in texts:
        check_query_text(text)
    check_range(k, "-k", low=1)
    check_range(dedupe, "--dedupe", low=-1, high=1)
    where = parse_where(**{"--near": near, "--within": within, "--bbox": bbox, "--after": after, "--before": before,
                           "--folder": folder, "--platform": platform, "--min-score": min_score})
    pipe = open_pipeline(flags)
    gallery = build_gallery(pipe, load_dataset(data))
    results = pipe.search(gallery, texts, k, where=where, image=image, dedupe=dedupe)
    if as_json:
        answers = [result.as_dict() for result in results]
        out.print_json(json.dumps(answers[0] if len(answers) == 1 else answers))
    else:
        for result in results:
            _print_hits(result, pipe.config.top_k, k)
    pipe.close()


def _print_hits(result, top_k: int, k: int) -> None:
    """One query's hits as a table, one row per hit, with the fusion that ranked them."""
    table = Table(title=f"{result.query!r}: {result.fusion.describe()}; top {top_k} re-ranked", title_justify="left")
    hits = result[:k]
    for column in ("#", "file", "coarse #", "coarse", "caption", "final"):
        table.add_column(column, no_wrap=True, justify="left" if column == "file" else "right")
    table.add_column("caption (first line)", no_wrap=True, overflow="ellipsis")
    for hit in hits:
        relative = os.path.relpath(hit.path) if hit.path else hit.image_id
        table.add_row(str(hit.final_rank), hit.path if relative.startswith("..") else relative, str(hit.coarse_rank),
                      f"{hit.coarse_score:.3f}",
                      "-" if hit.caption_score is None else f"{hit.caption_score:.3f}",
                      "-" if hit.final_score is None else f"{hit.final_score:.3f}", (hit.caption or "").strip().split("\n")[0])
    out.print(table)
    notes = [f"{len(hits)} of the {k} results asked for: no more images pass" if len(hits) < k else "",
             f"{result.hidden} near-duplicates hidden" if result.hidden else "",
             f"{result.without_meta} images lack the metadata the filters ask for" if result.without_meta else ""]
    if any(notes):
        out.print("; ".join(n for n in notes if n))


def _ks(ks: str) -> tuple[int, ...]:
    try:
        values = tuple(int(k) for k in ks.split(",") if k.strip())
    except ValueError:
        raise typer.BadParameter(f"--ks must be comma-separated integers, got {ks!r}") from None
    if not values or min(values) < 1:
        raise typer.BadParameter("--ks must list positive integers")
    return values


KsOpt = Annotated[str, typer.Option("--ks", help="comma-separated K of Recall@K")]


@app.command()
@pipeline_flags
@data_flags
def evaluate(flags: dict, data: dict, ks: KsOpt = "1,5,10",
             output_json: Annotated[Optional[Path], typer.Option("--output-json", help="write {protocol: {stage: {R@K: ..}}} (text-to-image)")] = None,
             report_json: Annotated[Optional[Path], typer.Option("--report-json", help="write the full report (both directions, ceiling, timings, config)")] = None,
             per_query: Annotated[Optional[Path], typer.Option("--per-query", help="write one JSON line per query (top results, first-hit ranks)")] = None,
             text_to_image_only: Annotated[bool, typer.Option("--t2i-only", help="skip the image-to-text direction")] = False,
             report_dir: Annotated[Optional[Path], typer.Option("--report", help="write an HTML report into this folder (sample queries with thumbnails, recall curves, per-class recall, alpha sweep)")] = None,
             corrupt: Annotated[Optional[str], typer.Option("--corrupt", help="evaluate on the clean and on corrupted gallery images: NAME[:SEVERITY],... with NAME gaussian_noise, defocus_blur, motion_blur, jpeg, low_light, fog, contrast, occlusion, downscale or all; SEVERITY 1-5 or a range such as 2-4 (bare NAME: 1-5); text-to-image, coarse and reranked recall per corruption and the mean relative drop")] = None) -> None:
    """Recall@K of the coarse, rescored and caption-reranked rankings, both directions, every protocol."""
    ks_ = _ks(ks)
    corruptions = None
    if corrupt is not None:   # checked before any work
        from ..data.corrupt import parse_corruptions

        corruptions = parse_corruptions(corrupt)
        if per_query or report_dir:
            raise typer.BadParameter("--per-query and --report do not combine with --corrupt")
    for path, flag in ((output_json, "--output-json"), (report_json, "--report-json"), (per_query, "--per-query")):
        check_output_file(path, flag)
    if report_dir:
        check_output_dir(report_dir, "--report")
    pipe = open_pipeline(flags, cache="write" if corruptions else "read")
    dataset = load_dataset(data)
    if corruptions:
        from ..pipeline.robustness import evaluate_corruptions

        with progress_bars() as bars:
            robust = evaluate_corruptions(pipe, dataset, corruptions, ks_, bars)
        out.print(robust.markdown())
        for path in filter(None, (output_json, report_json)):
            atomic_write(path, json.dumps(robust.to_json(), indent=2) + "\n")
        pipe.close()
        return
    directions = ("text_to_image",) if text_to_image_only else ("text_to_image", "image_to_text")
    if not dataset.protocols:
        raise DataError(f"dataset {dataset.name!r} has no relevance judgements: nothing to evaluate")
    with progress_bars() as bars:
        prepared = prepare(pipe, dataset, ks_, bars, directions)
    report = run_evaluate(pipe, dataset, ks_, per_query=per_query, prepared=prepared)
    print_report(report)
    out.print(f"fusion: {pipe.fusion_settings().describe()}; top-{pipe.config.top_k}; captioner {pipe.captioner.id}")
    if output_json:
        atomic_write(output_json, json.dumps(report.summary(), indent=2) + "\n")
    if report_json:
        atomic_write(report_json, json.dumps(report.to_json(), indent=2) + "\n")
    if report_dir:
        from ..report import write_evaluation_report

        out.print(f"report: {write_evaluation_report(pipe, prepared, report_dir)}")
    pipe.close()


@app.command("sweep-alpha")
@pipeline_flags
@data_flags
def sweep_alpha(flags: dict, data: dict, ks: KsOpt = "1,5,10",
                steps: Annotated[int, typer.Option("--steps", help="alphas from 0 to 1 inclusive")] = 21,
                output: Annotated[Path, typer.Option("--output", "-o", help="folder for alpha_sweep.png and alpha_sweep.md")] = Path("alpha-sweep")) -> None:
    """Recall of the reranked ranking over alpha in [0, 1] on one split: a table and a plot."""
    ks_ = _ks(ks)
    check_range(steps, "--steps", low=2, high=MAX_SWEEP_STEPS)
    check_output_dir(output, "--output")
    pipe = open_pipeline(flags)
    dataset = load_dataset(data)
    alphas = [round(i / (steps - 1), 4) for i in range(steps)]
    with progress_bars() as bars:
        result = run_sweep(pipe, dataset, alphas, ks_, bars)
    from ..report.plots import alpha_sweep as plot_sweep

    plot_sweep(result, output / "alpha_sweep.png", dataset.name)
    atomic_write(output / "alpha_sweep.md", f"# Alpha sweep on {dataset.name}\n\n{result.markdown()}\n")
    out.print(result.markdown())
    out.print(f"wrote {output / 'alpha_sweep.png'} and {output / 'alpha_sweep.md'}")
    pipe.close()


@app.command()
def demo(cache_dir: Annotated[Optional[Path], typer.Option("--cache-dir", help="where the embedding and caption stores live")] = None,
         device: Annotated[Optional[str], typer.Option("--device", help="cpu | cuda | ...")] = None,
         output: Annotated[Path, typer.Option("--output", "-o", help="folder for the report and plot")] = Path("cgrs-demo"),
         query: Annotated[str, typer.Option("--query", help="an example search")] = "many buildings and green trees are in a dense residential area") -> None:
    """The embedded default on the shipped demo gallery (UCM-Captions val): coarse vs reranked, a report and a plot."""
    from .demo import run_demo

    check_query_text(query, "--query")
    check_output_dir(output, "--output")
    run_demo(Pipeline(build_config(None, cache="read", cache_dir=cache_dir, device=device)), output, query)
