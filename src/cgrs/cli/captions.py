"""``cgrs captions ...``: inspect, export, check, repair and import into the caption store; and the
batch side of ``cgrs caption --batch``."""

from __future__ import annotations

import datetime
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from ..captioners.store import CaptionStore, captioner_matches
from ..data.images import content_hash
from ..errors import DataError
from .app import captions_app
from .common import CacheOpt, ConfigOpt, build_config, check_output_file, out

StoreOpt = Annotated[Optional[Path], typer.Option("--store", help="caption store file (default: <cache dir>/captions.sqlite)")]
CaptionerFilterOpt = Annotated[Optional[str], typer.Option(
    "--captioner", help="only this captioner: a full id, or a name such as openai:gpt-4o (all its settings)")]


def _open_store(config: Optional[Path], cache_dir: Optional[Path], store: Optional[Path]) -> CaptionStore:
    path = store or build_config(config, cache_dir=cache_dir).caption_db
    if not path.exists():
        raise DataError(f"caption store not found: {path} (run `cgrs caption` first, or pass --store / --cache-dir)")
    return CaptionStore(path)


def _when(timestamp: float | None) -> str:
    if not timestamp:
        return "-"
    return datetime.datetime.fromtimestamp(timestamp).isoformat(sep=" ", timespec="seconds")


@captions_app.command("show")
def show(image: Annotated[str, typer.Argument(help="an image file (looked up by content) or a gallery image id")],
         config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None,
         captioner: CaptionerFilterOpt = None,
         as_json: Annotated[bool, typer.Option("--json", help="print JSON")] = False) -> None:
    """Every caption the store holds for one image (all captioners and prompts), and its failures."""
    with _open_store(config, cache_dir, store) as db:
        path = Path(image)
        if path.is_file():
            key = content_hash(path)
            rows, failures = db.for_image(key), db.failures_for(image_key=key)
        else:
            rows, failures = db.for_image_id(image), db.failures_for(image_id=image)
        if captioner:
            rows = [r for r in rows if captioner_matches(r.captioner_id, captioner)]
            failures = [f for f in failures if captioner_matches(f["captioner_id"], captioner)]
        if not rows and not failures:
            what = f"image file {path}" if path.is_file() else f"image id {image!r}"
            raise DataError(f"no caption or failure for {what} in {db.path}")
        prompts = {r.prompt_hash: db.prompt_text(r.prompt_hash) for r in rows}
        prompts.update({f["prompt_hash"]: db.prompt_text(f["prompt_hash"]) for f in failures})
    if as_json:
        out.print_json(json.dumps({
            "captions": [r.__dict__ | {"prompt": prompts.get(r.prompt_hash)} for r in rows],
            "failures": failures}, ensure_ascii=False))
        return
    for row in rows:
        table = Table(show_header=False, title=row.image_id or row.image_key[:16], title_justify="left")
        table.add_column("field", style="bold")
        table.add_column("value", overflow="fold")
        prompt = prompts.get(row.prompt_hash) or ""
        table.add_row("captioner", row.captioner_id)
        table.add_row("prompt", f"{row.prompt_hash}  {prompt[:100]}{'...' if len(prompt) > 100 else ''}")
        tokens = "-" if row.prompt_tokens is None else f"{row.prompt_tokens} prompt + {row.completion_tokens} completion"
        table.add_row("tokens", tokens)
        table.add_row("created", _when(row.created_at))
        table.add_row("image key", row.image_key)
        table.add_row("caption", row.caption)
        out.print(table)
    for failure in failures:
        out.print(f"[red]failed[/red] {failure['captioner_id']} (prompt {failure['prompt_hash']}), "
                  f"{failure['attempts']} run(s), last {_when(failure['updated_at'])}: {failure['reason']}")


@captions_app.command("export")
def export(file: Annotated[Path, typer.Argument(help="JSONL file to write ('-' for stdout)")],
           config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None,
           captioner: CaptionerFilterOpt = None,
           prompt_hash: Annotated[Optional[str], typer.Option("--prompt-hash", help="only captions of this prompt hash")] = None,
           failures: Annotated[bool, typer.Option("--failures", help="also write failures as {\"failure\": reason, ...} lines")] = False) -> None:
    """Write the caption store as JSON lines: image key and id, captioner id, prompt (hash and text),
    caption, token counts, time."""
    check_output_file(file, "FILE")
    with _open_store(config, cache_dir, store) as db:
        if str(file) == "-":
            with tempfile.TemporaryDirectory() as tmp:
                target = Path(tmp) / "captions.jsonl"
                n = db.export_jsonl(target, captioner, prompt_hash, failures)
                sys.stdout.write(target.read_text(encoding="utf-8"))
        else:
            file.parent.mkdir(parents=True, exist_ok=True)
            n = db.export_jsonl(file, captioner, prompt_hash, failures)
    if str(file) != "-":
        out.print(f"wrote {n} captions to {file}")


@captions_app.command("stats")
def stats(config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None,
          as_json: Annotated[bool, typer.Option("--json", help="print JSON")] = False) -> None:
    """Captions, failures and token sums per captioner and prompt in the store."""
    with _open_store(config, cache_dir, store) as db:
        rows = db.captioners()
        path = db.path
    if as_json:
        out.print_json(json.dumps(rows))
        return
    table = Table(title=str(path))
    for column in ("captioner", "prompt", "captions", "failures", "prompt tokens", "completion tokens"):
        table.add_column(column, overflow="fold", justify="left" if column in ("captioner", "prompt") else "right")
    for row in rows:
        table.add_row(row["captioner_id"], row["prompt_hash"], str(row["captions"]), str(row["failures"]),
                      str(row["prompt_tokens"]), str(row["completion_tokens"]))
    out.print(table)


def _store_path(config: Optional[Path], cache_dir: Optional[Path], store: Optional[Path]) -> Path:
    path = store or build_config(config, cache_dir=cache_dir).caption_db
    if not path.exists():
        raise DataError(f"caption store not found: {path} (pass --store or --cache-dir)")
    return path


@captions_app.command("check")
def check(config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None) -> None:
    """Check the caption store file (SQLite integrity check, every row read); changes nothing.
    A damaged store exits 2 and says how to recover."""
    from ..captioners.store import CaptionStoreError, check_store

    result = check_store(_store_path(config, cache_dir, store))
    if not result.ok:
        raise CaptionStoreError(result.line())
    out.print(result.line())


@captions_app.command("repair")
def repair(config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None) -> None:
    """Rebuild a damaged caption store from every row still readable (the damaged file is kept
    beside it as <name>.damaged-<time>); the next `cgrs caption` makes what was lost."""
    from ..captioners.store import repair_store

    out.print(repair_store(_store_path(config, cache_dir, store)).line())


@captions_app.command("import")
def import_(file: Annotated[Path, typer.Argument(help="a Batch API or `vllm run-batch` output JSONL file")],
            config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None,
            captioner: Annotated[Optional[str], typer.Option(
                "--captioner", help="for requests cgrs did not record: the captioner spec they were written with")] = None,
            option: Annotated[Optional[list[str]], typer.Option("--captioner-option", "-O", help="its settings KEY=VALUE")] = None,
            prompt: Annotated[Optional[str], typer.Option("--prompt", help="its prompt text or @file (default: the paper's)")] = None) -> None:
    """Commit the result lines of a batch output file (OpenAI Batch API or `vllm run-batch`) to the
    caption store, first write wins; the requests cgrs wrote (`cgrs caption --batch-write DIR`) say
    which captioner and prompt each line belongs to."""
    from ..captioners import CAPTIONERS, resolve_prompt
    from ..captioners.openai_batch import import_results
    from ..captioners.runner import failure_summary
    from ..registry import parse_key_values

    if not file.is_file():
        raise DataError(f"{file}: batch output file not found")
    captioner_id = prompt_hash = None
    if captioner:
        options = parse_key_values(option)
        if prompt is not None:
            options["prompt"] = resolve_prompt(prompt)
        cap = CAPTIONERS.create(captioner, **options)
        captioner_id, prompt_hash = cap.id, cap.prompt_hash
    with _open_store(config, cache_dir, store) as db:
        if captioner:
            db.remember_prompt(cap.prompt_hash, cap.prompt)
        report = import_results(file, db, captioner_id, prompt_hash)
    out.print(f"imported {file}: {report.lines} lines, {report.captioned} new captions, {report.already} already "
              f"captioned, {report.failed} failures recorded ({', '.join(report.captioners)})")
    out.print_json(json.dumps(report.as_dict()))
    summary = failure_summary(report)
    if summary:
        print(f"error: {summary}", file=sys.stderr)
        raise typer.Exit(1)


@captions_app.command("runs")
def runs(config: ConfigOpt = None, cache_dir: CacheOpt = None, store: StoreOpt = None,
         captioner: CaptionerFilterOpt = None,
         as_json: Annotated[bool, typer.Option("--json", help="print JSON")] = False) -> None:
    """The run ledger: every live run, finished batch and import, with counts and token usage."""
    with _open_store(config, cache_dir, store) as db:
        rows = db.runs(captioner)
        path = db.path
    if as_json:
        out.print_json(json.dumps(rows))
        return
    table = Table(title=f"runs in {path}")
    for column in ("#", "kind", "captioner", "finished", "requested", "captioned", "failed", "prompt tok",
                   "completion tok", "batch / note"):
        table.add_column(column, overflow="fold")
    for row in rows:
        table.add_row(str(row["run_id"]), row["kind"], row["captioner_id"], _when(row["finished_at"]),
                      str(row["requested"]), str(row["captioned"]), str(row["failed"]), str(row["prompt_tokens"]),
                      str(row["completion_tokens"]), row["batch_id"] or row["note"] or "")
    out.print(table)


# -- `cgrs caption --batch ...` (the command lives in core.py; the batch work is here) --------------

BatchOpt = Annotated[bool, typer.Option("--batch", help="openai captioner: submit what the store lacks to the Batch API "
                                                    "(half price, results within 24 h); rerun to poll and commit")]
BatchStatusOpt = Annotated[bool, typer.Option("--batch-status", help="poll the recorded batches, commit finished ones, submit nothing")]
BatchCancelOpt = Annotated[bool, typer.Option("--batch-cancel", help="cancel the running batches of this captioner")]
BatchWriteOpt = Annotated[Optional[Path], typer.Option("--batch-write", help="write the Batch JSONL requests into DIR "
                                                                           "for `vllm run-batch` (uploads nothing)")]
WaitOpt = Annotated[bool, typer.Option("--wait", help="with --batch / --batch-status: poll until every batch has finished")]
PollIntervalOpt = Annotated[float, typer.Option("--poll-interval", help="seconds between polls with --wait")]
BatchMaxRequestsOpt = Annotated[int, typer.Option("--batch-max-requests", help="requests per batch file (the API's limit: 50000)")]
BatchMaxMbOpt = Annotated[float, typer.Option("--batch-max-mb", help="megabytes per batch file (the API's limit: 200)")]


def caption_batch(pipe, images, scope: str, price, *, dry_run: bool = False, status_only: bool = False,
                  cancel: bool = False, write_dir: Optional[Path] = None, wait: bool = False,
                  poll_interval: float = 30.0, max_requests: int = 50_000, max_mb: float = 200.0) -> None:
    """`cgrs caption --batch` and friends: plan, submit, poll, cancel or write batch files, and print
    what happened; exits 1 when results left failed images."""
    from ..captioners.openai_batch import BatchConfig, BatchJob
    from ..captioners.runner import failure_summary
    from .common import progress_bars

    cap = pipe.captioner
    job = BatchJob(cap, pipe.caption_store, BatchConfig(max_requests_per_file=max_requests,
                                                        max_bytes_per_file=int(max_mb * 1e6), poll_interval_s=poll_interval))
    if dry_run:
        plan = job.plan(images, price)
        costs = "" if plan.est_cost_batch is None else (
            f"; at most ${plan.est_cost_batch:,.2f} at batch rates (${plan.est_cost_live:,.2f} live)")
        out.print(f"{plan.requested} distinct images ({scope}); {plan.cached} already captioned by {cap.id}; "
                  f"{plan.in_open_batches} in running batches; {plan.to_submit} requests to submit in {plan.files} "
                  f"file(s) of about {plan.est_bytes / 1e6:,.1f} MB{costs}")
        out.print_json(json.dumps(plan.as_dict()))
        return
    if write_dir is not None:
        with progress_bars() as bars:
            paths = job.write_request_files(images, write_dir, bars("write requests", job.to_submit(images)))
        for path in paths:
            out.print(f"wrote {path}")
        out.print(f"{len(paths)} request file(s) for {cap.id}; run e.g. `vllm run-batch -i {paths[0] if paths else 'FILE'} "
                  f"-o results.jsonl --model {cap.config.model}`, then `cgrs captions import results.jsonl`")
        return
    if cancel:
        ids = job.cancel()
        out.print(f"cancelling {len(ids)} batch(es): {', '.join(ids) or '-'}; `cgrs caption --batch-status` commits what they finished")
        return
    if status_only:
        report = job.poll()
    else:
        with progress_bars() as bars:
            report = job.submit(images, bars("write batches", job.to_submit(images)))

    def progress_line(step) -> None:
        out.print(f"{time.strftime('%H:%M:%S')} {step.open_batches} batch(es) running ({step.open_requests} requests); "
                  f"{step.finished_batches} finished now: {step.captioned} captioned, {step.failed} failed")

    if wait:
        report = job.wait(report, on_poll=progress_line)
    rows = job.status()
    table = Table(title=f"batches of {cap.id}")
    for column in ("file", "state", "batch", "status", "requests", "reason"):
        table.add_column(column, overflow="fold")
    for row in rows[-20:]:
        table.add_row(row["file_key"], row["state"], row["batch_id"] or "-", row["batch_status"] or "-",
                      str(row["n_requests"]), row["reason"] or "")
    out.print(table)
    if price is not None:
        report.cost = price.batch_cost(report.prompt_tokens, report.completion_tokens)
    out.print_json(json.dumps(report.as_dict()))
    summary = failure_summary(report)
    if summary:
        print(f"error: {summary}", file=sys.stderr)
        raise typer.Exit(1)
