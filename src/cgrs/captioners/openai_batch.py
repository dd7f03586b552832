"""Caption a gallery through the OpenAI Batch API: half the price of live calls, its own (much
higher) rate limits, results within 24 hours, resumable across days.

Every image the store lacks becomes one line of Batch JSONL (``custom_id`` = the image's content
hash, ``method``, ``url``, and ``body``: exactly the request body a live ``openai`` call sends).
Lines are split into files under the API's limits (50,000 requests, 200 MB per file). Each step is
recorded in the caption store before the next one is taken, so a kill at any point loses nothing
and submits no image twice:

1. the file is written and recorded (its sha256, its keys) -- state ``planned``;
2. it is uploaded (``files.create(purpose="batch")``, file name ``cgrs-<sha>-<n>.jsonl``) -- ``uploaded``;
   a rerun that finds a planned file first looks for that name among the uploaded files;
3. the batch is created (``/v1/chat/completions``, 24 h window, metadata ``cgrs_file``) -- ``submitted``;
   a rerun that finds an uploaded file first looks for a batch on it;
4. a finished batch's output and error files are downloaded and every line committed through the
   store (first write wins), a ledger row records its usage -- ``done``. Failed lines, and every
   request of an expired, cancelled or failed batch without a result, are recorded as failures with
   their reason, and the next ``cgrs captions batch submit`` submits them again.

``vllm run-batch`` reads the same JSONL and writes the same output lines: ``write_request_files``
writes them for it and ``import_results`` commits its output (``cgrs captions import FILE``). Every
result line is validated (``ResultLine``) before anything of its file is committed.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, Iterable, Iterator

from pydantic import AfterValidator, BaseModel, Field, ValidationError

from ..data.dataset import GalleryImage
from ..errors import DataError, ImageLoadError
from ..io import atomic_file, file_sha256, lone_surrogate
from .base import CaptionJob, CaptionOutcome
from .openai_api import OpenAICaptioner, image_data_url, status_reason
from .runner import CaptionAbort, CaptionRunReport, Price, Progress, commit_outcomes, jobs_for, pending_jobs
from .store import OPEN_BATCH_STATES, CaptionStore

ENDPOINT = "/v1/chat/completions"
MAX_REQUESTS_PER_FILE = 50_000       # the Batch API's limits per input file
MAX_BYTES_PER_FILE = 200_000_000
TERMINAL = ("completed", "failed", "expired", "cancelled")


@dataclass
class BatchConfig:
    """How batch jobs are split, submitted and polled (the captioner's own options make the requests)."""

    max_requests_per_file: int = MAX_REQUESTS_PER_FILE
    max_bytes_per_file: int = MAX_BYTES_PER_FILE
    completion_window: str = "24h"
    poll_interval_s: float = 30.0        # between polls with ``wait``
    request_timeout_s: float = 600.0     # per Files / Batches call (uploads of 200 MB included)
    work_dir: Path | None = None         # where request files are written; default <store folder>/batches
    workers: int = 4                     # threads encoding images

    def __post_init__(self) -> None:
        if not 1 <= self.max_requests_per_file <= MAX_REQUESTS_PER_FILE:
            raise DataError(f"--max-requests must be in 1..{MAX_REQUESTS_PER_FILE}, got {self.max_requests_per_file}")
        if not 1_000 <= self.max_bytes_per_file <= MAX_BYTES_PER_FILE:
            raise DataError(f"--max-mb must be in 0.001..{MAX_BYTES_PER_FILE / 1e6:g}, got {self.max_bytes_per_file / 1e6:g}")
        if self.poll_interval_s <= 0 or self.request_timeout_s <= 0 or self.workers < 1:
            raise DataError("batch poll interval and timeout must be > 0 and workers >= 1")


# -- lines ----------------------------------------------------------------------------------------

def request_line(captioner: OpenAICaptioner, job: CaptionJob) -> bytes:
    """One Batch JSONL line for ``job``: the live request body of ``captioner`` (same prompt, image
    data URL, max tokens and sampling settings) under ``custom_id`` = the image's content hash."""
    c = captioner.config
    data_url, _ = image_data_url(job.path, c.longest_side, c.jpeg_quality)
    line = {"custom_id": job.key, "method": "POST", "url": ENDPOINT, "body": captioner._request(data_url)}
    return json.dumps(line, ensure_ascii=False, separators=(",", ":")).encode("utf-8") + b"\n"


def _text(value: str) -> str:
    if bad := lone_surrogate(value):
        raise ValueError(f"holds {bad}, which is not text")
    return value


Text = Annotated[str, AfterValidator(_text)]


class _Usage(BaseModel):
    prompt_tokens: int | None = Field(None, ge=0)
    completion_tokens: int | None = Field(None, ge=0)


class _Message(BaseModel):
    content: Text | None = None


class _Choice(BaseModel):
    message: _Message | None = None
    finish_reason: str | None = None


class _Body(BaseModel):
    choices: list[_Choice] | None = None
    usage: _Usage | None = None
    model: Text | None = None
    error: dict[str, Any] | str | None = None
    message: Any = None


class _Response(BaseModel):
    status_code: int | None = None
    body: _Body | str | None = None


class ResultLine(BaseModel):
    """One line of a Batch API output or error file, or of ``vllm run-batch`` output (other fields are
    ignored). A line that does not fit (``"response": "oops"``, a token count that is not a number, a
    caption holding a lone surrogate) is refused whole: none of it is committed."""

    custom_id: Text
    response: _Response | None = None
    error: dict[str, Any] | str | None = None


def _validation_line(exc: ValidationError) -> str:
    """The first problem of a refused line: ``response.body.usage.prompt_tokens: Input should be ...``."""
    error = exc.errors()[0]
    where = ".".join(str(part) for part in error["loc"] if not str(part).startswith("_") and part != "str")
    return f"{where or 'the line'}: " + re.sub(r" or instance of \w+", "", error["msg"])


def parse_result_line(record: Any) -> tuple[str, CaptionOutcome]:
    """``(custom_id, outcome)`` of one result line: the caption, token usage and model of a 200
    body, else the reason it failed. The outcome's key is the custom id (the caller maps it to the
    image key). A malformed line raises ``ValueError`` (a pydantic ``ValidationError``)."""
    line = ResultLine.model_validate(record)
    response, error = line.response or _Response(), line.error
    body = response.body
    if isinstance(body, str):
        try:
            body = _Body.model_validate_json(body)
        except ValueError:
            body = _Body(message=body[:300])
    status = response.status_code if response.status_code is not None else (200 if body else None)
    custom_id = line.custom_id
    if status == 200 and body is not None and not error:
        choice = body.choices[0] if body.choices else None
        text = choice.message.content if choice and choice.message else None
        usage = body.usage or _Usage()
        tokens = {"prompt_tokens": usage.prompt_tokens, "completion_tokens": usage.completion_tokens}
        finish = choice.finish_reason if choice else None
        if text is None:
            return custom_id, CaptionOutcome(custom_id, error="malformed response: no choices[0].message.content", **tokens)
        if not text.strip():
            return custom_id, CaptionOutcome(custom_id, error=f"empty caption (finish_reason={finish})", **tokens)
        return custom_id, CaptionOutcome(custom_id, text=text.strip(), extra={"finish_reason": finish, "model": body.model},
                                         **tokens)
    if body is not None and (body.error or body.message):  # an error body (vLLM's: {"object": "error", "message": ...})
        err = body.error if isinstance(body.error, dict) else {"message": body.error or body.message}
        code = f" ({err['code']})" if err.get("code") else ""
        return custom_id, CaptionOutcome(custom_id, error=f"HTTP {status}: {str(err.get('message') or '')[:300]}{code}")
    if error:  # a line without a response (batch_expired, batch_cancelled, ...)
        err = error if isinstance(error, dict) else {"message": error}
        return custom_id, CaptionOutcome(custom_id, error=f"{err.get('code') or 'error'}: {str(err.get('message') or '')[:300]}")
    return custom_id, CaptionOutcome(custom_id, error=f"no result (status {status})")


def _jsonl(raw: bytes, where: str, errors: str = "strict") -> Iterator[tuple[str, Any]]:
    """(``<where> line <n>``, record) of each line that is not blank; a line that is not UTF-8 (with
    ``errors="strict"``) or not JSON raises ``DataError`` naming it."""
    for number, line in enumerate(raw.split(b"\n"), 1):
        if line.strip():
            try:
                yield f"{where} line {number}", json.loads(line.decode("utf-8", errors))
            except UnicodeDecodeError as exc:
                raise DataError(f"{where} line {number}: not UTF-8 ({exc.reason} at byte {exc.start})") from None
            except ValueError as exc:
                raise DataError(f"{where} line {number}: not JSON ({exc})") from None


# -- reports ----------------------------------------------------------------------------------------

@dataclass
class BatchReport(CaptionRunReport):
    """What one ``submit`` / ``poll`` call did, and where the job stands: the counts of a live run
    (``requested`` and ``cached`` by submit; captions, failures, tokens and the cost at batch rates of
    the results this call committed), and the batches."""

    submitted_files: int = 0            # batches created by this call
    submitted_requests: int = 0
    finished_batches: int = 0           # batches whose results this call committed
    open_batches: int = 0               # batches still running after this call
    open_requests: int = 0


@dataclass
class BatchPlan:
    """What ``cgrs captions batch submit --dry-run`` would submit: requests, files, tokens, live and batch price."""

    captioner_id: str
    requested: int
    cached: int
    in_open_batches: int
    to_submit: int
    files: int
    est_bytes: int
    est_prompt_tokens: int
    est_completion_tokens: int
    est_cost_live: float | None = None
    est_cost_batch: float | None = None
    example_request: dict | None = None

    def as_dict(self) -> dict:
        return dict(self.__dict__)


# -- the job ----------------------------------------------------------------------------------------

class BatchJob:
    """The Batch API job of one ``openai`` captioner and prompt over one caption store.

    Example::

        job = BatchJob(CAPTIONERS.create("openai:gpt-4o"), CaptionStore("captions.sqlite"))
        job.submit(images)          # later, or in another process:
        job.poll()                  # commits what has finished
    """

    def __init__(self, captioner: OpenAICaptioner, store: CaptionStore, config: BatchConfig | None = None,
                 client: Any = None) -> None:
        if not isinstance(captioner, OpenAICaptioner):
            raise DataError(f"batch captioning needs the openai captioner (openai:<model>), not {captioner.id}")
        self.captioner, self.store = captioner, store
        self.config = config or BatchConfig()
        self._client = client
        self.work_dir = Path(self.config.work_dir or store.path.parent / "batches")

    # -- client -------------------------------------------------------------------------------
    @property
    def client(self) -> Any:
        if self._client is None:
            from openai import OpenAI

            self._client = OpenAI(api_key=self.captioner._api_key(), base_url=self.captioner.config.base_url,
                                  timeout=self.config.request_timeout_s, max_retries=2)
        return self._client

    def _call(self, what: str, fn: Callable, *args, **kwargs) -> Any:
        """One Files / Batches call; a failure stops with one (redacted) line (what is recorded stays: rerun)."""
        import openai

        try:
            return fn(*args, **kwargs)
        except openai.APIConnectionError as exc:
            cause = f" ({exc.__cause__})" if exc.__cause__ else ""
            raise CaptionAbort(self.captioner.redact(
                f"openai batch: cannot reach {self.captioner.url} to {what}: {exc}{cause}; everything done so far "
                f"is recorded, rerun the same command to go on")) from None
        except openai.APIStatusError as exc:
            hint = f"; check the key in ${self.captioner.config.api_key_env}" if exc.status_code in (401, 403) else ""
            raise CaptionAbort(self.captioner.redact(f"openai batch: {what} failed: {status_reason(exc)[0]}{hint}")) from None

    # -- planning -------------------------------------------------------------------------------
    def _todo(self, images: Iterable[GalleryImage]) -> tuple[list[CaptionJob], list[CaptionJob], list[CaptionJob]]:
        """(each distinct image, those the store lacks, those of them in no open batch)."""
        jobs = jobs_for(images)
        missing = pending_jobs(self.captioner, jobs, self.store)
        covered = self.store.covered_keys(self.captioner.id, self.captioner.prompt_hash)
        return jobs, missing, [j for j in missing if j.key not in covered]

    def to_submit(self, images: Iterable[GalleryImage]) -> int:
        """How many images ``submit`` would encode now (not in the store, not in an open batch)."""
        return len(self._todo(images)[2])

    def plan(self, images: Iterable[GalleryImage], price: Price | None = None, sample: int = 16) -> BatchPlan:
        """Count what ``submit`` would send, estimate its files from a sample of encoded lines, and
        price it at batch and live rates. Sends nothing, writes nothing."""
        jobs, missing, todo = self._todo(images)
        lines, example = [], None
        for job in todo[:sample]:
            try:
                lines.append(len(line := request_line(self.captioner, job)))
            except ImageLoadError:
                continue
            if example is None:
                example = json.loads(line)
                part = example["body"]["messages"][0]["content"][1]["image_url"]
                part["url"] = part["url"][:40] + f"...({len(part['url'])} characters)"
        per_line = sum(lines) / len(lines) if lines else 0
        est_bytes = int(per_line * len(todo))
        per_file = max(1, min(self.config.max_requests_per_file, int(self.config.max_bytes_per_file // per_line) if per_line else 1))
        files = -(-len(todo) // per_file)
        prompt_tokens, completion_tokens = self.captioner.estimate_tokens()
        plan = BatchPlan(self.captioner.id, len(jobs), len(jobs) - len(missing), len(missing) - len(todo),
                         len(todo), files, est_bytes, prompt_tokens * len(todo), completion_tokens * len(todo),
                         example_request=example)
        if price is not None:
            plan.est_cost_live = price.cost(plan.est_prompt_tokens, plan.est_completion_tokens)
            plan.est_cost_batch = price.batch_cost(plan.est_prompt_tokens, plan.est_completion_tokens)
        return plan

    def _parts(self, todo: list[CaptionJob], report: BatchReport, progress: Progress | None) -> Iterator[tuple[Path, list]]:
        """Encode ``todo`` in order into request files under the limits; yields (temporary file, requests).
        Images that cannot be read (or whose line alone passes the byte limit) are recorded as failures."""
        self.work_dir.mkdir(parents=True, exist_ok=True)
        limit_n, limit_bytes = self.config.max_requests_per_file, self.config.max_bytes_per_file
        tmp = self.work_dir / f".part-{os.getpid()}.jsonl"
        handle, requests, size = None, [], 0

        def encode(job: CaptionJob) -> bytes | str:
            try:
                return request_line(self.captioner, job)
            except ImageLoadError as exc:
                return str(exc)

        with concurrent.futures.ThreadPoolExecutor(self.config.workers) as pool:
            for start in range(0, len(todo), 256):
                chunk = todo[start:start + 256]
                bad: list[tuple[CaptionOutcome, str]] = []
                for job, line in zip(chunk, pool.map(encode, chunk)):
                    if isinstance(line, str) or len(line) > limit_bytes:
                        reason = line if isinstance(line, str) else (
                            f"batch request of {len(line)} bytes is over the per-file limit of {limit_bytes} bytes")
                        bad.append((CaptionOutcome(job.key, error=reason), job.image_id))
                        continue
                    if handle is not None and (len(requests) >= limit_n or size + len(line) > limit_bytes):
                        handle.close()
                        yield tmp, requests
                        handle, requests, size = None, [], 0
                    if handle is None:
                        handle = open(tmp, "wb")
                    handle.write(line)
                    requests.append((job.key, job.key, job.image_id))
                    size += len(line)
                if bad:
                    commit_outcomes(self.store, self.captioner.id, self.captioner.prompt_hash, bad, report)
                if progress:
                    progress(len(chunk))
        if handle is not None:
            handle.close()
            yield tmp, requests

    def _record_part(self, part: Path, requests: list, state: str, folder: Path | None = None) -> dict:
        """Name the file by its sha256 (and the how-many-th time these bytes are recorded), move it into
        place durably and record it with its keys -- before it goes anywhere."""
        sha = file_sha256(part)
        attempt = sum(1 for row in self.store.batch_files() if row["sha256"] == sha)
        key = f"{sha[:16]}-{attempt}"
        path = (folder or self.work_dir) / f"cgrs-{key}.jsonl"
        with atomic_file(path) as tmp:
            shutil.move(part, tmp)  # the work folder may be on another disk than ``folder``
        row = {"file_key": key, "sha256": sha, "captioner_id": self.captioner.id,
               "prompt_hash": self.captioner.prompt_hash, "state": state, "path": str(path),
               "n_requests": len(requests), "n_bytes": path.stat().st_size, "created_at": time.time()}
        self.store.record_batch_file(row, requests)
        return row

    # -- submitting -----------------------------------------------------------------------------
    def submit(self, images: Iterable[GalleryImage], progress: Progress | None = None) -> BatchReport:
        """Poll the recorded batches (committing finished ones), finish any submission a kill
        interrupted, then submit every image neither in the store nor in an open batch."""
        report = self.poll()
        jobs, missing, todo = self._todo(images)
        report.requested, report.cached = len(jobs), len(jobs) - len(missing)
        self.store.remember_prompt(self.captioner.prompt_hash, self.captioner.prompt)
        for tmp, requests in self._parts(todo, report, progress):
            row = self._record_part(tmp, requests, "planned")
            self._advance_submission(row, resume=False)
            report.submitted_files += 1
            report.submitted_requests += row["n_requests"]
        self._count_open(report)
        return report

    def _advance_submission(self, row: dict, resume: bool = True) -> None:
        """Take a planned or uploaded file to ``submitted``; when resuming, look first for what a
        killed run may already have done (an uploaded file of that name, a batch on that file)."""
        if row["state"] == "planned":
            file_id = self._find_uploaded(row) if resume else None
            if file_id is None:
                path = Path(row["path"] or "")
                if not path.is_file() or file_sha256(path) != row["sha256"]:
                    self.store.update_batch_file(row["file_key"], state="abandoned",
                                                 reason=f"request file {path} vanished before upload")
                    return
                with open(path, "rb") as handle:
                    uploaded = self._call(f"upload {path.name}", self.client.files.create,
                                          file=(path.name, handle, "application/jsonl"), purpose="batch")
                file_id = uploaded.id
            self.store.update_batch_file(row["file_key"], state="uploaded", file_id=file_id)
            row = row | {"state": "uploaded", "file_id": file_id}
        if row["state"] == "uploaded":
            batch = self._find_batch(row) if resume else None
            if batch is None:
                batch = self._call(f"create the batch of {row['file_id']}", self.client.batches.create,
                                   input_file_id=row["file_id"], endpoint=ENDPOINT,
                                   completion_window=self.config.completion_window,
                                   metadata={"cgrs_file": row["file_key"], "cgrs_captioner": self.captioner.id[:500]})
            self.store.update_batch_file(row["file_key"], state="submitted", batch_id=batch.id, batch_status=batch.status)
            Path(row["path"] or "").unlink(missing_ok=True)  # the server has it now

    def _find_uploaded(self, row: dict) -> str | None:
        name = Path(row["path"] or f"cgrs-{row['file_key']}.jsonl").name
        for file in self._call("list uploaded files", self.client.files.list, purpose="batch"):
            if file.filename == name and file.bytes == row["n_bytes"]:
                return file.id
        return None

    def _find_batch(self, row: dict) -> Any:
        since = row["created_at"] - 3600
        for batch in self._call("list batches", self.client.batches.list, limit=100):
            if batch.input_file_id == row["file_id"] or (batch.metadata or {}).get("cgrs_file") == row["file_key"]:
                return batch
            if batch.created_at and batch.created_at < since:
                break  # newest first: older batches cannot be ours
        return None

    def write_request_files(self, images: Iterable[GalleryImage], folder: Path,
                            progress: Progress | None = None) -> list[Path]:
        """Write the requests of every image the store lacks into ``folder`` for ``vllm run-batch``
        (nothing is uploaded); recorded as ``local`` so ``import_results`` knows their keys."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        todo = pending_jobs(self.captioner, jobs_for(images), self.store)
        self.store.remember_prompt(self.captioner.prompt_hash, self.captioner.prompt)
        return [Path(self._record_part(tmp, requests, "local", folder)["path"])
                for tmp, requests in self._parts(todo, BatchReport(), progress)]

    # -- polling --------------------------------------------------------------------------------
    def poll(self) -> BatchReport:
        """Finish interrupted submissions, retrieve every submitted batch, and commit the results of
        the finished ones (completed, expired, cancelled, failed)."""
        report = BatchReport()
        mine = dict(captioner_id=self.captioner.id, prompt_hash=self.captioner.prompt_hash)
        for row in self.store.batch_files(**mine, states=("planned", "uploaded")):
            self._advance_submission(row)
        for row in self.store.batch_files(**mine, states=("submitted",)):
            batch = self._call(f"retrieve batch {row['batch_id']}", self.client.batches.retrieve, row["batch_id"])
            self.store.update_batch_file(row["file_key"], batch_status=batch.status,
                                         output_file_id=batch.output_file_id, error_file_id=batch.error_file_id)
            if batch.status in TERMINAL:
                self._collect(row, batch, report)
        self._count_open(report)
        return report

    def wait(self, report: BatchReport | None = None, sleep: Callable[[float], None] = time.sleep,
             on_poll: Callable[[BatchReport], None] | None = None) -> BatchReport:
        """Poll every ``poll_interval_s`` until no batch of this job is open; returns the sums."""
        total = report or self.poll()
        while total.open_batches:
            sleep(self.config.poll_interval_s)
            step = self.poll()
            for name in ("finished_batches", "captioned", "failed", "prompt_tokens", "completion_tokens"):
                setattr(total, name, getattr(total, name) + getattr(step, name))
            total.failures += step.failures
            total.open_batches, total.open_requests = step.open_batches, step.open_requests
            if on_poll:
                on_poll(step)
        return total

    def cancel(self) -> list[str]:
        """Cancel this job's running batches (a later poll commits what they finished); their ids."""
        ids = []
        for row in self.store.batch_files(self.captioner.id, self.captioner.prompt_hash, states=("submitted",)):
            batch = self._call(f"cancel batch {row['batch_id']}", self.client.batches.cancel, row["batch_id"])
            self.store.update_batch_file(row["file_key"], batch_status=batch.status)
            ids.append(row["batch_id"])
        return ids

    def status(self) -> list[dict]:
        """Every recorded file of this job with its state, batch id and status (no network)."""
        return self.store.batch_files(self.captioner.id, self.captioner.prompt_hash)

    def _count_open(self, report: BatchReport) -> None:
        rows = self.store.batch_files(self.captioner.id, self.captioner.prompt_hash, states=OPEN_BATCH_STATES)
        report.open_batches, report.open_requests = len(rows), sum(r["n_requests"] for r in rows)

    def _collect(self, row: dict, batch: Any, report: BatchReport) -> None:
        """Commit every result line of a finished batch; requests without one fail with the batch's reason."""
        started = time.time()
        requests = {r["custom_id"]: r for r in self.store.batch_requests(row["file_key"])}
        results: dict[str, CaptionOutcome] = {}
        for file_id in (batch.output_file_id, batch.error_file_id):  # successes first: they win
            if file_id:
                content = self._call(f"download {file_id}", self.client.files.content, file_id).content
                for _, record in _jsonl(content, f"batch {batch.id} file {file_id}", errors="replace"):
                    try:
                        custom_id, outcome = parse_result_line(record)
                    except ValueError:
                        continue
                    if custom_id in requests:
                        results.setdefault(custom_id, outcome)
        reason = _batch_reason(batch)
        outcomes = []
        for custom_id, request in requests.items():
            outcome = results.get(custom_id) or CaptionOutcome(custom_id, error=reason)
            outcome.key = request["image_key"]
            outcome.error = outcome.error and self.captioner.redact(outcome.error)
            outcomes.append((outcome, request["image_id"]))
        commit_outcomes(self.store, self.captioner.id, self.captioner.prompt_hash, outcomes, report, kind="batch",
                        started_at=started, batch_id=batch.id, note=f"{batch.status}; file {row['file_key']}",
                        done_file=row["file_key"])
        if batch.status != "completed":
            self.store.update_batch_file(row["file_key"], reason=reason)
        report.finished_batches += 1


def _batch_reason(batch: Any) -> str:
    """Why a request of this finished batch has no result line."""
    errors = getattr(getattr(batch, "errors", None), "data", None) or []
    first = f"{errors[0].code}: {errors[0].message}" if errors else "no reason given"
    why = {"failed": f"failed: {first}" + (f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""),
           "expired": "expired (24 h window) before this request ran",
           "cancelled": "was cancelled before this request ran"}.get(batch.status, f"{batch.status} without a result for this request")
    return f"batch {batch.id} {why}; `cgrs captions batch submit` resubmits it"


# -- importing (vllm run-batch) -------------------------------------------------------------------------

@dataclass
class ImportReport:
    """What ``import_results`` committed, per captioner id."""

    lines: int = 0
    captioned: int = 0
    failed: int = 0
    already: int = 0                    # results for keys that had a caption (first write wins)
    prompt_tokens: int = 0
    completion_tokens: int = 0
    captioners: list[str] = field(default_factory=list)
    failures: list[tuple[str, str]] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "failures"} | {"failures": self.failures[:50]}


def _made_by(answered: str | None, captioner_id: str) -> bool:
    """Whether a result naming model ``answered`` can answer a request of ``captioner_id``: the same
    model, or a dated snapshot of it (``gpt-4o`` -> ``gpt-4o-2024-08-06``); a line naming none passes."""
    requested = captioner_id.split("?", 1)[0].split(":", 1)[-1]
    return answered is None or answered == requested or re.fullmatch(re.escape(requested) + r"-\d{4}(-\d{2}-\d{2})?",
                                                                      answered) is not None


def import_results(path: str | Path, store: CaptionStore, captioner_id: str | None = None,
                   prompt_hash: str | None = None, any_model: bool = False) -> ImportReport:
    """Commit a Batch API or ``vllm run-batch`` output file through the store (first write wins).

    Each line's ``custom_id`` is looked up among the requests cgrs recorded (``write_request_files``
    or a batch submit), which say the captioner id and prompt. ``captioner_id`` and ``prompt_hash``
    (both) pick among them, and file the lines of requests cgrs did not record (their custom ids
    must then be image content hashes); a recorded request is never filed under another prompt. A
    caption made by another model than its request's is refused unless ``any_model``. Every line is
    checked before anything is committed; a bad one raises ``DataError`` naming the file and line.
    Example: ``import_results("results.jsonl", store).captioned``."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"batch output file not found: {path}") from None
    except OSError as exc:
        raise DataError(f"cannot read batch output file {path}: {exc}") from None
    parsed: list[tuple[str, str, CaptionOutcome]] = []
    for where, record in _jsonl(raw, str(path)):
        try:
            custom_id, outcome = parse_result_line(record)
        except ValidationError as exc:
            raise DataError(f"{where}: {_validation_line(exc)}") from None
        parsed.append((where, custom_id, outcome))
    if not parsed:
        raise DataError(f"{path}: no result lines (expected the JSONL output of a batch)")
    known = store.requests_by_custom_id(c for _, c, _ in parsed)
    groups: dict[tuple[str, str], list[tuple[CaptionOutcome, str | None]]] = {}
    for where, custom_id, outcome in parsed:
        rows = known.get(custom_id, [])
        if captioner_id:
            mine = [r for r in rows if r["captioner_id"] == captioner_id]
            rows = [r for r in mine if r["prompt_hash"] == prompt_hash]
            if mine and not rows:
                prompts = ", ".join(sorted({r["prompt_hash"] for r in mine}))
                raise DataError(f"{where}: custom_id {custom_id[:20]!r} was written for {captioner_id} with prompt "
                                f"{prompts}, not prompt {prompt_hash}: pass --prompt with that prompt's text")
            if not rows:
                if not re.fullmatch(r"[0-9a-f]{64}", custom_id):
                    raise DataError(f"{where}: custom_id {custom_id[:20]!r} is neither a request recorded in "
                                    f"{store.path} nor an image content hash")
                rows = [{"image_key": custom_id, "image_id": None, "captioner_id": captioner_id, "prompt_hash": prompt_hash}]
        owners = {(r["captioner_id"], r["prompt_hash"]) for r in rows}
        if not owners:
            raise DataError(f"{where}: custom_id {custom_id[:20]!r} is not a request recorded in {store.path}; "
                            f"pass --captioner (with the options the requests were written with) and --prompt to import it")
        if len(owners) > 1:
            names = "; ".join(f"{c} with prompt {p}" for c, p in sorted(owners))
            raise DataError(f"{where}: custom_id {custom_id[:20]!r} was written for {len(owners)} captioners or prompts "
                            f"({names}); pass --captioner and --prompt to pick one")
        owner, row = owners.pop(), rows[0]
        if not any_model and not _made_by(outcome.extra.get("model"), owner[0]):
            raise DataError(f"{where}: the caption was made by model {outcome.extra['model']!r}, but its request was "
                            f"written for {owner[0]}: pass --captioner naming that model, or --any-model to file it anyway")
        outcome.key = row["image_key"]
        groups.setdefault(owner, []).append((outcome, row["image_id"]))
    report = ImportReport(lines=len(parsed))
    for (cap_id, p_hash), outcomes in groups.items():
        started = time.time()
        have = set(store.get_many([o.key for o, _ in outcomes], cap_id, p_hash))
        commit_outcomes(store, cap_id, p_hash, outcomes, report, kind="import", started_at=started, note=str(path)[:500])
        report.already += sum(1 for o, _ in outcomes if o.ok and o.key in have)
        report.captioners.append(cap_id)
    return report
