"""The pipeline commands: index, search, evaluate, sweep-alpha, demo (``caption`` is in captions.py)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from ..pipeline import Pipeline
from ..pipeline import evaluate as run_evaluate
from ..pipeline import sweep_alpha as run_sweep
from .app import app
from .common import (
    AlphaOpt,
    CacheOpt,
    CaptionerOpt,
    ConfigOpt,
    DataOpt,
    DeviceOpt,
    EncoderOpt,
    ExecutorOpt,
    ImageRootOpt,
    IndexOpt,
    KItmOpt,
    NormOpt,
    OffByOneOpt,
    PoolingOpt,
    PromptOpt,
    QueriesOpt,
    RescorerOpt,
    SplitOpt,
    TextEncoderOpt,
    TopKOpt,
    build_config,
    check_output_dir,
    check_output_file,
    check_query_text,
    check_range,
    load_dataset,
    out,
    print_report,
    progress_bars,
)

MAX_SWEEP_STEPS = 1001  # alphas 0, 0.001, ..., 1: finer than any difference recall can show


def _pipeline(config, **flags) -> Pipeline:
    return Pipeline(build_config(config, **flags))


@app.command()
def index(config: ConfigOpt = None, data: DataOpt = None, split: SplitOpt = None, queries: QueriesOpt = None,
          image_root: ImageRootOpt = None, encoder: EncoderOpt = None, index: IndexOpt = None,
          cache_dir: CacheOpt = None, device: DeviceOpt = None, executor: ExecutorOpt = None,
          ray_address: Annotated[Optional[str], typer.Option("--ray-address", help="Ray cluster for --executor ray: auto, ray://host:10001, host:port (default: RAY_ADDRESS, else a new local cluster)")] = None,
          num_gpus: Annotated[Optional[float], typer.Option("--num-gpus", help="GPUs per Ray actor (--executor ray; fractions share a GPU)")] = None,
          batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="images per encoder batch")] = None,
          nprobe: Annotated[Optional[int], typer.Option("--nprobe", help="faiss-ivf: lists scanned per query (default from the gallery size)")] = None,
          ef_search: Annotated[Optional[int], typer.Option("--ef-search", help="faiss-hnsw: search beam width (default from the gallery size)")] = None,
          check_recall: Annotated[bool, typer.Option("--check-recall", help="report recall@10 of the configured index against exact search")] = False) -> None:
    """Embed the gallery into the embedding store (images already stored are skipped)."""
    from ..executors import with_options
    from ..index import check_recall as run_check_recall
    from ..index.faiss_index import search_options

    check_range(nprobe, "--nprobe", low=1)
    check_range(ef_search, "--ef-search", low=1)
    check_range(num_gpus, "--num-gpus", low=0)
    cfg = build_config(config, cache="write", encoder=encoder, index=index, cache_dir=cache_dir, device=device,
                       executor=executor, image_batch_size=batch_size)
    cfg = with_options(cfg, {"ray_address": ray_address, "num_gpus": num_gpus},
                       search_options(cfg.index, nprobe, ef_search))
    pipe = Pipeline(cfg)
    dataset = load_dataset(data, split, queries, image_root)
    pending = pipe.pending_embeddings(dataset.images)
    start = time.perf_counter()
    with progress_bars() as bars:
        gallery = pipe.build_index(dataset.images, bars("embed gallery", pending))
    elapsed = time.perf_counter() - start
    out.print(f"indexed {len(gallery)} images with {pipe.encoder.id} ({pending} embedded now, "
              f"{len(gallery) - pending} from the store) in {elapsed:.1f}s by executor {cfg.executor}; "
              f"index {gallery.index.describe()}; store: {pipe.embedding_store.dir}")
    if check_recall:
        texts = [q.text for q in dataset.queries][:1000]
        query_vectors = pipe.encode_queries(texts) if texts else None
        report = run_check_recall(gallery.index, gallery.vectors, query_vectors, k=10)
        source = f"{len(texts)} dataset queries" if texts else f"{report.n_queries} gallery rows as queries"
        out.print(f"{report.line()} [{source}]")


@app.command()
def search(texts: Annotated[list[str], typer.Argument(help="one or more queries (each a quoted text)", metavar="TEXT...")],
           config: ConfigOpt = None, data: DataOpt = None,
           split: SplitOpt = None, queries: QueriesOpt = None, image_root: ImageRootOpt = None,
           encoder: EncoderOpt = None, index: IndexOpt = None, rescorer: RescorerOpt = None,
           captioner: CaptionerOpt = None, text_encoder: TextEncoderOpt = None, top_k: TopKOpt = None,
           alpha: AlphaOpt = None, normalization: NormOpt = None, cache_dir: CacheOpt = None, device: DeviceOpt = None,
           show: Annotated[int, typer.Option("--show", "-n", help="results to print")] = 10,
           as_json: Annotated[bool, typer.Option("--json", help="print the results as JSON")] = False) -> None:
    """Search the gallery for one or more texts: coarse and final scores, ranks and captions (a table per
    query, or with --json one object per query: a list when several are given)."""
    for text in texts:
        check_query_text(text)
    check_range(show, "--show", low=1)
    pipe = _pipeline(config, cache="read", encoder=encoder, index=index, rescorer=rescorer, captioner=captioner,
                     text_encoder=text_encoder, top_k=top_k, alpha=alpha, normalization=normalization,
                     cache_dir=cache_dir, device=device)
    dataset = load_dataset(data, split, queries, image_root)
    with progress_bars() as bars:
        gallery = pipe.build_index(dataset.images, bars("embed gallery", pipe.pending_embeddings(dataset.images)))
    results = pipe.search(gallery, texts)
    if as_json:
        answers = [dict(result.as_dict(), hits=[h.as_dict() for h in result.hits[:show]]) for result in results]
        out.print_json(json.dumps(answers[0] if len(answers) == 1 else answers))
        pipe.close()
        return
    for result in results:
        _print_hits(result, pipe.fusion_settings().alpha, pipe.config.top_k, show)
    pipe.close()


def _print_hits(result, alpha: float, top_k: int, show: int) -> None:
    """One query's hits as a table, one row per hit."""
    text = result.query
    table = Table(title=f"{text!r}  (alpha {alpha}, top-{top_k} reranked)")
    hits = result.hits[:show]
    widths = {"#": 3, "image": max([5, *(len(h.image_id) for h in hits)]), "coarse #": 8, "coarse": 6,
              "caption": 7, "final": 6}
    for column, width in widths.items():
        table.add_column(column, no_wrap=True, min_width=width, justify="left" if column == "image" else "right")
    # one line per hit: the caption's first line, cut to what the terminal leaves (--json gives the whole text)
    room = out.width - sum(widths.values()) - 3 * (len(widths) + 1) - 1
    table.add_column("caption (first line)", no_wrap=True, overflow="ellipsis", max_width=max(room, 6))
    for hit in hits:
        table.add_row(str(hit.final_rank), hit.image_id, str(hit.coarse_rank), f"{hit.coarse_score:.3f}",
                      "-" if hit.caption_score is None else f"{hit.caption_score:.3f}", f"{hit.final_score:.3f}",
                      (hit.caption or "").strip().split("\n")[0])
    out.print(table)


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
def evaluate(config: ConfigOpt = None, data: DataOpt = None, split: SplitOpt = None, image_root: ImageRootOpt = None,
             off_by_one: OffByOneOpt = False, encoder: EncoderOpt = None, index: IndexOpt = None,
             rescorer: RescorerOpt = None, k_itm: KItmOpt = None, captioner: CaptionerOpt = None,
             prompt: PromptOpt = None, text_encoder: TextEncoderOpt = None, top_k: TopKOpt = None,
             alpha: AlphaOpt = None, normalization: NormOpt = None, caption_pooling: PoolingOpt = None,
             cache_dir: CacheOpt = None, device: DeviceOpt = None, ks: KsOpt = "1,5,10",
             output_json: Annotated[Optional[Path], typer.Option("--output-json", help="write {protocol: {stage: {R@K: ..}}} (text-to-image)")] = None,
             report_json: Annotated[Optional[Path], typer.Option("--report-json", help="write the full report (both directions, ceiling, timings, config)")] = None,
             per_query: Annotated[Optional[Path], typer.Option("--per-query", help="write one JSON line per query (top results, first-hit ranks)")] = None,
             text_to_image_only: Annotated[bool, typer.Option("--t2i-only", help="skip the image-to-text direction")] = False,
             report_dir: Annotated[Optional[Path], typer.Option("--report", help="write an HTML report into this folder (sample queries with thumbnails, recall curves, per-class recall, alpha sweep)")] = None,
             corrupt: Annotated[Optional[str], typer.Option("--corrupt", help="evaluate on the clean and on corrupted gallery images: NAME[:SEVERITY],... with NAME gaussian_noise, defocus_blur, motion_blur, jpeg, low_light, fog, contrast, occlusion, downscale or all; SEVERITY 1-5 or a range such as 2-4 (bare NAME: 1-5); text-to-image, coarse and reranked recall per corruption and the mean relative drop")] = None) -> None:
    """Recall@K of the coarse, rescored and caption-reranked rankings, both directions, every protocol."""
    _ks(ks)
    corruptions = None
    if corrupt is not None:   # checked before any work
        from ..data.corrupt import parse_corruptions

        corruptions = parse_corruptions(corrupt)
        if per_query or report_dir:
            raise typer.BadParameter("--per-query and --report do not combine with --corrupt")
    for path, flag in ((output_json, "--output-json"), (report_json, "--report-json"), (per_query, "--per-query")):
        check_output_file(path, flag)
    pipe = _pipeline(config, cache="write" if corruptions else "read", encoder=encoder, index=index, rescorer=rescorer,
                     k_itm=k_itm, captioner=captioner, prompt=prompt, text_encoder=text_encoder, top_k=top_k,
                     alpha=alpha, normalization=normalization, caption_pooling=caption_pooling, cache_dir=cache_dir,
                     device=device)
    dataset = load_dataset(data, split, image_root=image_root, off_by_one=off_by_one)
    if corruptions:
        from ..pipeline.robustness import evaluate_corruptions

        with progress_bars() as bars:
            robust = evaluate_corruptions(pipe, dataset, corruptions, _ks(ks), bars)
        out.print(robust.markdown(), markup=False)
        for path in (output_json, report_json):
            if path:
                path.write_text(json.dumps(robust.to_json(), indent=2) + "\n")
        pipe.close()
        return
    directions = ("text_to_image",) if text_to_image_only else ("text_to_image", "image_to_text")
    with progress_bars() as bars:
        report = run_evaluate(pipe, dataset, _ks(ks), bars, per_query, directions)
    print_report(report)
    out.print(f"fusion: alpha {report.fusion['alpha']} ({report.fusion['source']}), top-{pipe.config.top_k}, "
              f"coarse normalisation {report.fusion['normalization']!r}; captioner {pipe.captioner.id}")
    if output_json:
        output_json.write_text(json.dumps(report.summary(), indent=2) + "\n")
    if report_json:
        report_json.write_text(json.dumps(report.to_json(), indent=2) + "\n")
    if report_dir:
        from ..report import write_evaluation_report

        with progress_bars() as bars:
            out.print(f"report: {write_evaluation_report(pipe, dataset, report_dir, _ks(ks), bars)}")
    pipe.close()


@app.command("sweep-alpha")
def sweep_alpha(config: ConfigOpt = None, data: DataOpt = None, split: SplitOpt = None,
                image_root: ImageRootOpt = None, encoder: EncoderOpt = None, rescorer: RescorerOpt = None,
                captioner: CaptionerOpt = None, text_encoder: TextEncoderOpt = None, top_k: TopKOpt = None,
                normalization: NormOpt = None, caption_pooling: PoolingOpt = None, cache_dir: CacheOpt = None,
                device: DeviceOpt = None, ks: KsOpt = "1,5,10",
                steps: Annotated[int, typer.Option("--steps", help="alphas from 0 to 1 inclusive")] = 21,
                output: Annotated[Path, typer.Option("--output", "-o", help="folder for alpha_sweep.png and alpha_sweep.md")] = Path("alpha-sweep")) -> None:
    """Recall of the reranked ranking over alpha in [0, 1] on one split: a table and a plot."""
    _ks(ks)
    check_range(steps, "--steps", low=2, high=MAX_SWEEP_STEPS)
    check_output_dir(output, "--output")
    pipe = _pipeline(config, cache="read", encoder=encoder, rescorer=rescorer, captioner=captioner, text_encoder=text_encoder,
                     top_k=top_k, normalization=normalization, caption_pooling=caption_pooling,
                     cache_dir=cache_dir, device=device)
    dataset = load_dataset(data, split, image_root=image_root)
    alphas = [round(i / (steps - 1), 4) for i in range(steps)] if steps > 1 else [pipe.config.alpha]
    with progress_bars() as bars:
        result = run_sweep(pipe, dataset, alphas, _ks(ks), bars)
    output.mkdir(parents=True, exist_ok=True)
    result.plot(output / "alpha_sweep.png", dataset.name)
    (output / "alpha_sweep.md").write_text(f"# Alpha sweep on {dataset.name}\n\n{result.markdown()}\n")
    out.print(result.markdown())
    out.print(f"wrote {output / 'alpha_sweep.png'} and {output / 'alpha_sweep.md'}")
    pipe.close()


@app.command()
def demo(cache_dir: CacheOpt = None, device: DeviceOpt = None,
         output: Annotated[Path, typer.Option("--output", "-o", help="folder for the report and plot")] = Path("cgrs-demo"),
         query: Annotated[str, typer.Option("--query", help="an example search")] = "many buildings and green trees are in a dense residential area") -> None:
    """The embedded default on the shipped demo gallery (UCM-Captions val): coarse vs reranked, a report and a plot."""
    from .demo import run_demo

    check_query_text(query, "--query")
    check_output_dir(output, "--output")
    run_demo(Pipeline(build_config(None, cache="read", cache_dir=cache_dir, device=device)), output, query)
