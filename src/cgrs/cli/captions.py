"""``cgrs caption`` (live captioning into the store) and ``cgrs captions ...``: show, export, stats,
runs, check, repair and import, and the OpenAI Batch API jobs (``cgrs captions batch submit | status
| cancel | write``).

What comes from the store, a file or a model (ids, captions, reasons, paths) is printed as plain
text, never read as rich markup; listings are one record per line (long ids are not cut, a pipe gets
the whole text)."""

from __future__ import annotations

import datetime
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer

from ..captioners.store import CaptionStore, captioner_matches
from ..errors import DataError
from .app import app, captions_app
from .common import (
    CacheOpt,
    CaptionerOpt,
    ConfigOpt,
    DataOpt,
    DeviceOpt,
    EncoderOpt,
    ImageRootOpt,
    PromptOpt,
    QueriesOpt,
    SplitOpt,
    TopKOpt,
    build_config,
    build_gallery,
    check_output_dir,
    check_output_file,
    check_range,
    data_flags,
    load_dataset,
    pipeline_flags,
    progress_bars,
)

if TYPE_CHECKING:
    from ..pipeline import Pipeline, PipelineConfig

batch_app = typer.Typer(help="Caption through the OpenAI Batch API (half price, results within 24 h) or write "
                             "requests for `vllm run-batch`.", no_args_is_help=True)
captions_app.add_typer(batch_app, name="batch")

StoreOpt = Annotated[Optional[Path], typer.Option("--store", help="caption store file (default: <cache dir>/captions.sqlite)")]
CaptionerFilterOpt = Annotated[Optional[str], typer.Option(
    "--captioner", help="only this captioner: a full id, or a name such as openai:gpt-4o (all its settings)")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print JSON")]
OptionOpt = Annotated[Optional[list[str]], typer.Option("--captioner-option", "-O", help="captioner setting KEY=VALUE (repeatable)")]
BaseUrlOpt = Annotated[Optional[str], typer.Option("--base-url", help="OpenAI-compatible server (vLLM, Ollama, LM Studio, llama.cpp)")]
ApiKeyEnvOpt = Annotated[Optional[str], typer.Option("--api-key-env", help="environment variable holding the API key (default OPENAI_API_KEY)")]
MaxTokensOpt = Annotated[Optional[int], typer.Option("--max-tokens", help="caption length limit (the paper: 256)")]
PriceTableOpt = Annotated[Optional[Path], typer.Option("--price-table", help="JSON/TOML {model: {input, output}} in dollars per 1M tokens")]
GalleryOnlyOpt = Annotated[bool, typer.Option("--gallery-only", help="caption the whole gallery ahead of time (cost bounded by the gallery, not queries x K)")]
WaitOpt = Annotated[bool, typer.Option("--wait", help="poll until every batch has finished")]
PollIntervalOpt = Annotated[float, typer.Option("--poll-interval", help="seconds between polls with --wait")]
MaxRequestsOpt = Annotated[int, typer.Option("--max-requests", help="requests per batch file (the API's limit: 50000)")]
MaxMbOpt = Annotated[float, typer.Option("--max-mb", help="megabytes per batch file (the API's limit: 200)")]
RETRY_IMPORT = ("they stay uncaptioned: `cgrs captions batch write DIR` writes their requests again, then import "
                "the new output")
RETRY_BATCH = "`cgrs captions batch submit` resubmits them"


def _print_json(data: Any) -> None:
    print(json.dumps(data, indent=2, ensure_ascii=False, default=str))


def _fail(summary: str | None) -> None:
    """Exit 1 with the failure summary of a run that left failed images (nothing when none failed)."""
    if summary:
        print(f"error: {summary}", file=sys.stderr)
        raise typer.Exit(1)


def _when(timestamp: float | None) -> str:
    if not timestamp:
        return "-"
    return datetime.datetime.fromtimestamp(timestamp).isoformat(sep=" ", timespec="seconds")


def _store_path(config: Optional[Path], cache_dir: Optional[Path], store: Optional[Path]) -> Path:
    path = store or build_config(config, cache_dir=cache_dir).caption_db
    if not path.exists():
        raise DataError(f"caption store not found: {path} (run `cgrs caption` first, or pass --store / --cache-dir)")
    return path


def _captioner_config(config: Optional[Path], captioner: Optional[str], option: Optional[list[str]],
                      max_tokens: Optional[int], settings: dict[str, Any], cache: str | None = "write",
                      **flags: Any) -> PipelineConfig:
    """The config of a captioning command: the file, then the flags; the captioner's settings from the
    file's captioner_options and --set, then ``settings`` (flags that are not None), --max-tokens and -O.
    Checked before anything is built."""
    from ..registry import parse_key_values

    check_range(max_tokens, "--max-tokens", low=1)
    base = build_config(config, captioner=captioner, set=flags.get("set"))
    options = base.captioner_options | {k: v for k, v in settings.items() if v is not None}
    if max_tokens is not None:
        options["max_new_tokens" if base.captioner.startswith("transformers") else "max_tokens"] = max_tokens
    options.update(parse_key_values(option))
    return build_config(config, cache=cache, captioner=captioner, captioner_options=options or None, **flags)


def _images(pipe: Pipeline, dataset, gallery_only: bool) -> tuple[list, str]:
    """The images to caption and what they are: the gallery, or the top-K candidates of its queries."""
    if gallery_only or not dataset.queries:
        return dataset.images, "the gallery"
    gallery = build_gallery(pipe, dataset)
    candidates = pipe.candidates(gallery, [q.text for q in dataset.queries], captions=False)
    images = [gallery.images[r] for r in sorted(set(candidates.rows.ravel().tolist()))]
    return images, f"the top-{pipe.config.top_k} candidates of {len(dataset.queries)} queries"


def _price_table(path: Optional[Path]):
    from ..captioners.runner import load_price_table

    return load_price_table(path) if path else None


def _price(cap, table, path: Optional[Path]):
    from ..captioners.runner import captioner_model, price_for

    price = price_for(captioner_model(cap), table) if table is not None else None
    if table is not None and price is None:
        print(f"no price for model {captioner_model(cap)!r} in {path}: cost not computed", file=sys.stderr)
    return price


@app.command()
@pipeline_flags
@data_flags
def caption(flags: dict, data: dict, gallery_only: GalleryOnlyOpt = False,
            dry_run: Annotated[bool, typer.Option("--dry-run", help="say how many images would be captioned (and the token/cost bound), caption nothing")] = False,
            option: OptionOpt = None,
            concurrency: Annotated[Optional[int], typer.Option("--concurrency", help="requests in flight (API captioners)")] = None,
            rpm: Annotated[Optional[int], typer.Option("--rpm", help="requests per minute limit")] = None,
            tpm: Annotated[Optional[int], typer.Option("--tpm", help="tokens per minute limit")] = None,
            base_url: BaseUrlOpt = None, api_key_env: ApiKeyEnvOpt = None,
            batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="images per batch (local models)")] = None,
            max_tokens: MaxTokensOpt = None, price_table: PriceTableOpt = None) -> None:
    """Caption images into the caption store: the whole gallery, or the top-K candidates of the dataset's
    queries. A run that leaves failed images exits 1. (The Batch API: `cgrs captions batch`.)"""
    from ..captioners.runner import add_cost, failure_summary, plan_captioning
    from ..pipeline import Pipeline

    for value, flag in ((concurrency, "--concurrency"), (rpm, "--rpm"), (tpm, "--tpm"), (batch_size, "--batch-size")):
        check_range(value, flag, low=1)
    cfg = _captioner_config(flags.pop("config"), flags.pop("captioner"), option, max_tokens,
                            {"concurrency": concurrency, "rpm": rpm, "tpm": tpm, "base_url": base_url,
                             "api_key_env": api_key_env, "batch_size": batch_size}, **flags)
    table = _price_table(price_table)
    pipe = Pipeline(cfg)
    images, scope = _images(pipe, load_dataset(data), gallery_only)
    cap = pipe.captioner
    price = _price(cap, table, price_table)
    plan = plan_captioning(cap, images, pipe.caption_store, price)
    print(f"{plan.requested} distinct images ({scope}); {plan.cached} already captioned by {cap.id}; "
          f"{plan.to_caption} to caption ({plan.failed_before} failed before)")
    if dry_run:
        _print_json(plan.as_dict())
        return
    with progress_bars() as bars:
        report = pipe.caption(images, bars("caption", plan.to_caption))
    _print_json(add_cost(report, price).as_dict())
    if usage := getattr(cap, "usage", None):
        _print_json(getattr(usage, "__dict__", usage))
    pipe.close()
    _fail(failure_summary(report))


@captions_app.command("show")
def show(image: Annotated[str, typer.Argument(help="an image file (looked up by content), a gallery image id, or its file name (beach00.jpg)")],
         config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None,
         captioner: CaptionerFilterOpt = None, as_json: JsonOpt = False) -> None:
    """Every caption the store holds for one image (all captioners and prompts), and its failures."""
    from ..data.images import content_hash

    path = Path(image)
    with CaptionStore(_store_path(config, cache_dir, store)) as db:
        if path.is_file():
            key = content_hash(path)
            rows, failures = db.captions(image_key=key), db.failures(image_key=key)
        else:  # an id as given, else the file name without its suffix (ids of a folder have none)
            for image_id in dict.fromkeys([image, str(path.with_suffix("")) if path.suffix else image]):
                rows, failures = db.captions(image_id=image_id), db.failures(image_id=image_id)
                if rows or failures:
                    break
        if captioner:
            rows = [r for r in rows if captioner_matches(r.captioner_id, captioner)]
            failures = [f for f in failures if captioner_matches(f["captioner_id"], captioner)]
        if not rows and not failures:
            what = f"image file {path}" if path.is_file() else f"image id or file name {image!r}"
            raise DataError(f"no caption or failure for {what} in {db.path}")
        prompts = {r.prompt_hash: db.prompt_text(r.prompt_hash) for r in rows}
    # caption transfer takes no prompt (its key carries the paper's hash only so that keys have one shape)
    transfer = [r.captioner_id.startswith("retrieval:") for r in rows]
    if as_json:
        _print_json({"captions": [r.__dict__ | {"prompt": None if t else prompts[r.prompt_hash]} for r, t in zip(rows, transfer)],
                     "failures": failures})
        return
    for row, no_prompt in zip(rows, transfer):
        prompt = prompts[row.prompt_hash] or ""
        tokens = "-" if row.prompt_tokens is None else f"{row.prompt_tokens} prompt + {row.completion_tokens} completion"
        print(f"{row.image_id or row.image_key[:16]}\n  captioner  {row.captioner_id}")
        print("  prompt     " + ("none (caption transfer takes no prompt)" if no_prompt else
                                 f"{row.prompt_hash}  {prompt[:100]}{'...' if len(prompt) > 100 else ''}"))
        print(f"  tokens     {tokens}\n  created    {_when(row.created_at)}\n  image key  {row.image_key}")
        print("  caption    " + row.caption.replace("\n", "\n             "))
    for failure in failures:
        print(f"failed {failure['captioner_id']} (prompt {failure['prompt_hash']}), {failure['attempts']} run(s), "
              f"last {_when(failure['updated_at'])}: {failure['reason']}")


@captions_app.command("export")
def export(file: Annotated[Path, typer.Argument(help="JSONL file to write ('-' for stdout)")],
           config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None,
           captioner: CaptionerFilterOpt = None,
           prompt_hash: Annotated[Optional[str], typer.Option("--prompt-hash", help="only captions of this prompt hash")] = None,
           failures: Annotated[bool, typer.Option("--failures", help="also write failures as {\"failure\": reason, ...} lines")] = False) -> None:
    """Write the caption store as JSON lines: image key and id, captioner id, prompt (hash and text),
    caption, token counts, time."""
    check_output_file(file, "FILE")
    with CaptionStore(_store_path(config, cache_dir, store)) as db:
        n = db.export_jsonl(file, captioner, prompt_hash, failures)
    if str(file) != "-":
        print(f"wrote {n} captions to {file}")


@captions_app.command("stats")
def stats(config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None, as_json: JsonOpt = False) -> None:
    """Captions, failures and token sums per captioner and prompt in the store."""
    with CaptionStore(_store_path(config, cache_dir, store)) as db:
        rows, path = db.captioners(), db.path
    if as_json:
        _print_json(rows)
        return
    print(f"caption store {path}: {len(rows)} captioner and prompt pair(s)")
    for row in rows:
        print(f"{row['captioner_id']}\n  prompt {row['prompt_hash']}: {row['captions']} captions, {row['failures']} "
              f"failures, tokens {row['prompt_tokens']} prompt + {row['completion_tokens']} completion")


@captions_app.command("runs")
def runs(config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None,
         captioner: CaptionerFilterOpt = None, as_json: JsonOpt = False) -> None:
    """The run ledger: every live run, finished batch and import, with counts and token usage."""
    with CaptionStore(_store_path(config, cache_dir, store)) as db:
        rows, path = db.runs(captioner), db.path
    if as_json:
        _print_json(rows)
        return
    print(f"runs in {path}: {len(rows)}")
    for row in rows:
        extra = "; ".join(x for x in (row["batch_id"] and f"batch {row['batch_id']}", row["note"]) if x)
        print(f"#{row['run_id']} {row['kind']} {_when(row['finished_at'])} {row['captioner_id']}\n"
              f"  prompt {row['prompt_hash']}: requested {row['requested']}, captioned {row['captioned']}, failed "
              f"{row['failed']}; tokens {row['prompt_tokens']} prompt + {row['completion_tokens']} completion"
              + (f"; {extra}" if extra else ""))


@captions_app.command("check")
def check(config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None) -> None:
    """Check the caption store file (SQLite integrity check, every row read); changes nothing.
    A damaged store exits 2 and says how to recover."""
    from ..captioners.store import CaptionStoreError, check_store

    result = check_store(_store_path(config, cache_dir, store))
    if not result.ok:
        raise CaptionStoreError(result.line())
    print(result.line())


@captions_app.command("repair")
def repair(config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None) -> None:
    """Rebuild a damaged caption store from every row still readable (the damaged file is kept
    beside it as <name>.damaged-<time>); an intact store is left as it is. The next `cgrs caption`
    makes what was lost."""
    from ..captioners.store import repair_store

    print(repair_store(_store_path(config, cache_dir, store)).line())


@captions_app.command("import")
def import_(file: Annotated[Path, typer.Argument(help="a Batch API or `vllm run-batch` output JSONL file")],
            config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None,
            captioner: Annotated[Optional[str], typer.Option(
                "--captioner", help="for requests cgrs did not record: the captioner spec they were written with")] = None,
            option: Annotated[Optional[list[str]], typer.Option("--captioner-option", "-O", help="its settings KEY=VALUE")] = None,
            prompt: Annotated[Optional[str], typer.Option("--prompt", help="its prompt text or @file (default: the paper's)")] = None,
            any_model: Annotated[bool, typer.Option("--any-model", help="file captions whatever model the result lines name")] = False) -> None:
    """Commit the result lines of a batch output file (OpenAI Batch API or `vllm run-batch`) to the
    caption store, first write wins; the requests cgrs wrote (`cgrs captions batch write DIR`) say
    which captioner and prompt each line belongs to. Every line is checked before anything is committed."""
    from ..captioners import CAPTIONERS, resolve_prompt
    from ..captioners.openai_batch import import_results
    from ..captioners.runner import failure_summary
    from ..registry import parse_key_values

    if not file.is_file():
        raise DataError(f"{file}: batch output file not found")
    path = _store_path(config, cache_dir, store)
    cap = None
    if captioner:
        cap = CAPTIONERS.create(captioner, **parse_key_values(option) | ({} if prompt is None else {"prompt": resolve_prompt(prompt)}))
    with CaptionStore(path) as db:
        if cap:
            db.remember_prompt(cap.prompt_hash, cap.prompt)
        report = import_results(file, db, cap and cap.id, cap and cap.prompt_hash, any_model)
    print(f"imported {file}: {report.lines} lines, {report.captioned} new captions, {report.already} already "
          f"captioned, {report.failed} failures recorded ({', '.join(report.captioners)})")
    _print_json(report.as_dict())
    _fail(failure_summary(report, retry=RETRY_IMPORT))


# -- the Batch API: `cgrs captions batch ...` -------------------------------------------------------

def _batch_job(config, cache_dir, captioner, prompt, option, base_url, api_key_env, max_tokens, *,
               max_requests: int = 50_000, max_mb: float = 200.0, poll_interval: float = 30.0, need_store: bool = False,
               data_flags: dict | None = None):
    """(pipeline, BatchJob, dataset or None) of the openai captioner the flags name: every flag is
    checked and, with ``data_flags``, the dataset opened before the captioner is built."""
    from ..captioners.openai_batch import BatchConfig, BatchJob
    from ..pipeline import Pipeline

    check_range(poll_interval, "--poll-interval", low=0.001)
    check_range(max_mb, "--max-mb", low=0.001)
    batch = BatchConfig(max_requests_per_file=max_requests, max_bytes_per_file=int(max_mb * 1e6),
                        poll_interval_s=poll_interval)
    flags = {k: data_flags.pop(k) for k in ("encoder", "top_k", "device")} if data_flags else {}
    cfg = _captioner_config(config, captioner, option, max_tokens, {"base_url": base_url, "api_key_env": api_key_env},
                            prompt=prompt, cache_dir=cache_dir, **flags)
    if cfg.captioner.split(":", 1)[0] != "openai":
        raise DataError(f"--captioner {cfg.captioner}: the Batch API takes the openai captioner (openai:<model>)")
    if need_store and not cfg.caption_db.exists():
        raise DataError(f"caption store not found: {cfg.caption_db} (no batch submitted there: pass --cache-dir)")
    dataset = load_dataset(data_flags) if data_flags else None
    pipe = Pipeline(cfg)
    return pipe, BatchJob(pipe.captioner, pipe.caption_store, batch), dataset


def _print_batches(job, report, price) -> None:
    """Where the batches of this job stand (the last 20 files), this call's report; exit 1 on failures."""
    from ..captioners.runner import failure_summary

    rows = job.status()
    print(f"batches of {job.captioner.id}: {len(rows)} file(s)")
    for row in rows[-20:]:
        print(f"  {row['file_key']}  {row['state']}  batch {row['batch_id'] or '-'} ({row['batch_status'] or '-'})  "
              f"{row['n_requests']} requests" + (f"  {row['reason']}" if row["reason"] else ""))
    if price is not None:
        report.cost = price.batch_cost(report.prompt_tokens, report.completion_tokens)
    _print_json(report.as_dict())
    _fail(failure_summary(report, retry=RETRY_BATCH))


def _wait(job, report, wait: bool):
    def progress_line(step) -> None:
        print(f"{time.strftime('%H:%M:%S')} {step.open_batches} batch(es) running ({step.open_requests} requests); "
              f"{step.finished_batches} finished now: {step.captioned} captioned, {step.failed} failed", flush=True)

    return job.wait(report, on_poll=progress_line) if wait else report


@batch_app.command("submit")
def batch_submit(config: ConfigOpt = None, data: DataOpt = None, split: SplitOpt = None, queries: QueriesOpt = None,
                 image_root: ImageRootOpt = None, gallery_only: GalleryOnlyOpt = False, encoder: EncoderOpt = None,
                 top_k: TopKOpt = None, device: DeviceOpt = None, cache_dir: CacheOpt = None,
                 captioner: CaptionerOpt = None, prompt: PromptOpt = None, option: OptionOpt = None,
                 base_url: BaseUrlOpt = None, api_key_env: ApiKeyEnvOpt = None, max_tokens: MaxTokensOpt = None,
                 dry_run: Annotated[bool, typer.Option("--dry-run", help="say what would be submitted (requests, files, price at batch and live rates), send nothing")] = False,
                 price_table: PriceTableOpt = None, wait: WaitOpt = False, poll_interval: PollIntervalOpt = 30.0,
                 max_requests: MaxRequestsOpt = 50_000, max_mb: MaxMbOpt = 200.0) -> None:
    """Submit every image the store lacks (not already in a running batch) to the Batch API, after
    committing what finished; rerun (or `status`) to poll. The openai captioner only."""
    table = _price_table(price_table)
    pipe, job, dataset = _batch_job(config, cache_dir, captioner, prompt, option, base_url, api_key_env, max_tokens,
                                    max_requests=max_requests, max_mb=max_mb, poll_interval=poll_interval,
                                    data_flags={"data": data, "split": split, "queries": queries, "image_root": image_root,
                                                "encoder": encoder, "top_k": top_k, "device": device})
    images, scope = _images(pipe, dataset, gallery_only)
    price = _price(job.captioner, table, price_table)
    if dry_run:
        plan = job.plan(images, price)
        costs = "" if plan.est_cost_batch is None else (
            f"; at most ${plan.est_cost_batch:,.2f} at batch rates (${plan.est_cost_live:,.2f} live)")
        print(f"{plan.requested} distinct images ({scope}); {plan.cached} already captioned by {job.captioner.id}; "
              f"{plan.in_open_batches} in running batches; {plan.to_submit} requests to submit in {plan.files} "
              f"file(s) of about {plan.est_bytes / 1e6:,.1f} MB{costs}")
        _print_json(plan.as_dict())
        return
    with progress_bars() as bars:
        report = job.submit(images, bars("write batches", job.to_submit(images)))
    _print_batches(job, _wait(job, report, wait), price)


@batch_app.command("status")
def batch_status(config: ConfigOpt = None, cache_dir: CacheOpt = None, captioner: CaptionerOpt = None,
                 prompt: PromptOpt = None, option: OptionOpt = None, base_url: BaseUrlOpt = None,
                 api_key_env: ApiKeyEnvOpt = None, max_tokens: MaxTokensOpt = None, price_table: PriceTableOpt = None,
                 wait: WaitOpt = False, poll_interval: PollIntervalOpt = 30.0) -> None:
    """Poll the recorded batches of this captioner and prompt and commit the finished ones; submits
    nothing. Exits 1 when committed results left failed images."""
    table = _price_table(price_table)
    _, job, _ = _batch_job(config, cache_dir, captioner, prompt, option, base_url, api_key_env, max_tokens,
                           poll_interval=poll_interval, need_store=True)
    price = _price(job.captioner, table, price_table)
    _print_batches(job, _wait(job, job.poll(), wait), price)


@batch_app.command("cancel")
def batch_cancel(config: ConfigOpt = None, cache_dir: CacheOpt = None, captioner: CaptionerOpt = None,
                 prompt: PromptOpt = None, option: OptionOpt = None, base_url: BaseUrlOpt = None,
                 api_key_env: ApiKeyEnvOpt = None, max_tokens: MaxTokensOpt = None) -> None:
    """Cancel the running batches of this captioner and prompt (`status` then commits what they finished)."""
    _, job, _ = _batch_job(config, cache_dir, captioner, prompt, option, base_url, api_key_env, max_tokens,
                           need_store=True)
    ids = job.cancel()
    print(f"cancelling {len(ids)} batch(es): {', '.join(ids) or '-'}; `cgrs captions batch status` commits what they finished")


@batch_app.command("write")
def batch_write(folder: Annotated[Path, typer.Argument(help="folder for the request files (created if missing)")],
                config: ConfigOpt = None, data: DataOpt = None, split: SplitOpt = None, queries: QueriesOpt = None,
                image_root: ImageRootOpt = None, gallery_only: GalleryOnlyOpt = False, encoder: EncoderOpt = None,
                top_k: TopKOpt = None, device: DeviceOpt = None, cache_dir: CacheOpt = None,
                captioner: CaptionerOpt = None, prompt: PromptOpt = None, option: OptionOpt = None,
                max_tokens: MaxTokensOpt = None, max_requests: MaxRequestsOpt = 50_000, max_mb: MaxMbOpt = 200.0) -> None:
    """Write the Batch JSONL requests of every image the store lacks into FOLDER for `vllm run-batch`
    (uploads nothing); `cgrs captions import` then commits its output."""
    check_output_dir(folder, "FOLDER")
    pipe, job, dataset = _batch_job(config, cache_dir, captioner, prompt, option, None, None, max_tokens,
                                    max_requests=max_requests, max_mb=max_mb,
                                    data_flags={"data": data, "split": split, "queries": queries, "image_root": image_root,
                                                "encoder": encoder, "top_k": top_k, "device": device})
    images, _ = _images(pipe, dataset, gallery_only)
    with progress_bars() as bars:
        paths = job.write_request_files(images, folder, bars("write requests", job.to_submit(images)))
    for path in paths:
        print(f"wrote {path}")
    print(f"{len(paths)} request file(s) for {job.captioner.id}; run e.g. `vllm run-batch -i {paths[0] if paths else 'FILE'} "
          f"-o results.jsonl --model {job.captioner.config.model}`, then `cgrs captions import results.jsonl`")
