"""The pipeline commands: index, caption, search, evaluate, sweep-alpha, demo."""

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
    console,
    load_dataset,
    out,
    progress_bars,
)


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

    cfg = build_config(config, encoder=encoder, index=index, cache_dir=cache_dir, device=device, executor=executor,
                       image_batch_size=batch_size)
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
def caption(config: ConfigOpt = None, data: DataOpt = None, split: SplitOpt = None, queries: QueriesOpt = None,
            image_root: ImageRootOpt = None, captioner: CaptionerOpt = None, prompt: PromptOpt = None,
            encoder: EncoderOpt = None, top_k: TopKOpt = None, cache_dir: CacheOpt = None, device: DeviceOpt = None,
            executor: ExecutorOpt = None,
            ray_address: Annotated[Optional[str], typer.Option("--ray-address", help="Ray cluster for --executor ray: auto, ray://host:10001, host:port (default: RAY_ADDRESS, else a new local cluster)")] = None,
            num_gpus: Annotated[Optional[float], typer.Option("--num-gpus", help="GPUs per Ray actor (--executor ray; fractions share a GPU)")] = None,
            gallery_only: Annotated[bool, typer.Option("--gallery-only", help="caption the whole gallery ahead of time (cost bounded by the gallery, not queries x K)")] = False,
            dry_run: Annotated[bool, typer.Option("--dry-run", help="say how many images would be captioned (and the token/cost bound), caption nothing")] = False,
            option: Annotated[Optional[list[str]], typer.Option("--captioner-option", "-O", help="captioner setting KEY=VALUE (repeatable)")] = None,
            concurrency: Annotated[Optional[int], typer.Option("--concurrency", help="requests in flight (API captioners)")] = None,
            rpm: Annotated[Optional[int], typer.Option("--rpm", help="requests per minute limit")] = None,
            tpm: Annotated[Optional[int], typer.Option("--tpm", help="tokens per minute limit")] = None,
            base_url: Annotated[Optional[str], typer.Option("--base-url", help="OpenAI-compatible server (vLLM, Ollama, LM Studio, llama.cpp)")] = None,
            api_key_env: Annotated[Optional[str], typer.Option("--api-key-env", help="environment variable holding the API key (default OPENAI_API_KEY)")] = None,
            batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="images per batch (local models)")] = None,
            max_tokens: Annotated[Optional[int], typer.Option("--max-tokens", help="caption length limit (the paper: 256)")] = None,
            price_table: Annotated[Optional[Path], typer.Option("--price-table", help="JSON/TOML {model: {input, output}} in dollars per 1M tokens")] = None) -> None:
    """Caption images into the caption store: the whole gallery, or the top-K candidates of the dataset's queries."""
    from ..captioners.options import parse_key_values
    from ..captioners.runner import add_cost, captioner_model, load_price_table, plan_captioning, price_for

    settings = build_config(config, captioner=captioner).captioner_options
    settings.update({k: v for k, v in {"concurrency": concurrency, "rpm": rpm, "tpm": tpm, "base_url": base_url,
                                       "api_key_env": api_key_env, "batch_size": batch_size}.items() if v is not None})
    spec = build_config(config, captioner=captioner).captioner
    if max_tokens is not None:
        settings["max_new_tokens" if spec.startswith("transformers") else "max_tokens"] = max_tokens
    settings.update(parse_key_values(option))
    from ..executors import with_options

    pipe = Pipeline(with_options(build_config(config, captioner=captioner, prompt=prompt, encoder=encoder, top_k=top_k,
                                              cache_dir=cache_dir, device=device, executor=executor,
                                              captioner_options=settings or None),
                                 {"ray_address": ray_address, "num_gpus": num_gpus}))
    dataset = load_dataset(data, split, queries, image_root)
    if gallery_only or not dataset.queries:
        images = dataset.images
        scope = "the gallery"
    else:
        with progress_bars() as bars:
            gallery = pipe.build_index(dataset.images, bars("embed gallery", pipe.pending_embeddings(dataset.images)))
        texts = [q.text for q in dataset.queries]
        candidates = pipe.coarse(gallery, pipe.encode_queries(texts), texts)
        images = [gallery.images[r] for r in sorted(set(candidates.rows.ravel().tolist()))]
        scope = f"the top-{pipe.config.top_k} candidates of {len(dataset.queries)} queries"
    cap = pipe.captioner
    price = price_for(captioner_model(cap), load_price_table(price_table)) if price_table else None
    plan = plan_captioning(cap, images, pipe.caption_store, price)
    out.print(f"{plan.requested} distinct images ({scope}); {plan.cached} already captioned by {cap.id}; "
              f"{plan.to_caption} to caption ({plan.failed_before} failed before)")
    if dry_run:
        out.print_json(json.dumps(plan.as_dict()))
        return
    with progress_bars() as bars:
        report = pipe.caption(images, bars("caption", plan.to_caption))
    if price_table and price is None:
        console.print(f"no price for model {captioner_model(cap)!r} in {price_table}: cost not computed")
    out.print_json(json.dumps(add_cost(report, price).as_dict()))
    usage = getattr(cap, "usage", None)
    if usage:
        out.print_json(json.dumps(usage if isinstance(usage, dict) else getattr(usage, "__dict__", str(usage)), default=str))
    pipe.close()


@app.command()
def search(text: Annotated[str, typer.Argument(help="the query")], config: ConfigOpt = None, data: DataOpt = None,
           split: SplitOpt = None, queries: QueriesOpt = None, image_root: ImageRootOpt = None,
           encoder: EncoderOpt = None, index: IndexOpt = None, rescorer: RescorerOpt = None,
           captioner: CaptionerOpt = None, text_encoder: TextEncoderOpt = None, top_k: TopKOpt = None,
           alpha: AlphaOpt = None, normalization: NormOpt = None, cache_dir: CacheOpt = None, device: DeviceOpt = None,
           show: Annotated[int, typer.Option("--show", "-n", help="results to print")] = 10,
           as_json: Annotated[bool, typer.Option("--json", help="print the results as JSON")] = False) -> None:
    """Search the gallery for one text: coarse and final scores, ranks and captions."""
    pipe = _pipeline(config, encoder=encoder, index=index, rescorer=rescorer, captioner=captioner,
                     text_encoder=text_encoder, top_k=top_k, alpha=alpha, normalization=normalization,
                     cache_dir=cache_dir, device=device)
    dataset = load_dataset(data, split, queries, image_root)
    with progress_bars() as bars:
        gallery = pipe.build_index(dataset.images, bars("embed gallery", pipe.pending_embeddings(dataset.images)))
    result = pipe.search(gallery, [text])[0]
    if as_json:
        out.print_json(json.dumps({"query": text, "hits": [h.as_dict() for h in result.hits[:show]],
                                   "timings_ms": result.timings_ms}))
        return
    table = Table(title=f"{text!r}  (alpha {pipe.config.alpha}, top-{pipe.config.top_k} reranked)")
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
    pipe.close()


def print_report(report) -> None:
    for direction, protocols in report.results.items():
        table = Table(title=f"{report.dataset}: {direction.replace('_', '-')}")
        for column in ("protocol", "stage", *[f"R@{k}" for k in report.ks], "mR"):
            table.add_column(column, justify="right")
        for protocol, stages in protocols.items():
            for stage, r in stages.items():
                table.add_row(protocol, stage, *[f"{r.recalls[k]:.2f}" for k in report.ks], f"{r.mean_recall:.2f}")
            if direction == "text_to_image" and protocol in report.ceiling:
                c = report.ceiling[protocol]
                table.add_row(protocol, "[dim]ceiling[/dim]", *[f"[dim]{c.get(f'R@{k}', 0):.2f}[/dim]" for k in report.ks], "")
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
             text_to_image_only: Annotated[bool, typer.Option("--t2i-only", help="skip the image-to-text direction")] = False) -> None:
    """Recall@K of the coarse, rescored and caption-reranked rankings, both directions, every protocol."""
    pipe = _pipeline(config, encoder=encoder, index=index, rescorer=rescorer, k_itm=k_itm, captioner=captioner,
                     prompt=prompt, text_encoder=text_encoder, top_k=top_k, alpha=alpha, normalization=normalization,
                     caption_pooling=caption_pooling, cache_dir=cache_dir, device=device)
    dataset = load_dataset(data, split, image_root=image_root, off_by_one=off_by_one)
    directions = ("text_to_image",) if text_to_image_only else ("text_to_image", "image_to_text")
    with progress_bars() as bars:
        report = run_evaluate(pipe, dataset, _ks(ks), bars, per_query, directions)
    print_report(report)
    out.print(f"fusion: alpha {pipe.config.alpha}, top-{pipe.config.top_k}, coarse normalisation "
              f"{pipe.config.resolved_normalization()!r}; captioner {pipe.captioner.id}")
    if output_json:
        output_json.write_text(json.dumps(report.summary(), indent=2) + "\n")
    if report_json:
        report_json.write_text(json.dumps(report.to_json(), indent=2) + "\n")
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
    pipe = _pipeline(config, encoder=encoder, rescorer=rescorer, captioner=captioner, text_encoder=text_encoder,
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

    run_demo(Pipeline(build_config(None, cache_dir=cache_dir, device=device)), output, query)
