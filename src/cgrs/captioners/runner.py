"""Run a captioner over images through the caption store: store hits are skipped, each image is
captioned once whatever the number of queries, and every outcome is committed as it arrives."""

from __future__ import annotations

import asyncio
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

from ..data.dataset import GalleryImage
from ..errors import CgrsError, DataError
from ..io import load_json, load_toml
from .base import Captioner, CaptionJob, CaptionOutcome
from .store import CaptionStore

Progress = Callable[[int], None]


class CaptionAbort(CgrsError):
    """Raised by a captioner when no further image can succeed (a rejected API key, an unknown
    model, no quota): the run stops instead of recording the same failure for every image.
    What was committed stays; a rerun resumes."""


@dataclass
class CaptionRunReport:
    requested: int = 0          # distinct images asked for
    cached: int = 0             # already in the store
    captioned: int = 0          # new captions written
    failed: int = 0             # failures recorded this run
    prompt_tokens: int = 0
    completion_tokens: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)  # (image id, reason)
    cost: float | None = None   # of this run's tokens, when a price is known (see ``Price``)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "failures"} | {"failures": self.failures[:50]}


def jobs_for(images: Iterable[GalleryImage]) -> list[CaptionJob]:
    """One job per distinct image content (duplicates by content are captioned once)."""
    jobs: dict[str, CaptionJob] = {}
    for image in images:
        jobs.setdefault(image.key, CaptionJob(image.key, image.image_id, image.path))
    return list(jobs.values())


def pending_jobs(captioner: Captioner, jobs: Sequence[CaptionJob], store: CaptionStore) -> list[CaptionJob]:
    missing = set(store.missing([j.key for j in jobs], captioner.id, captioner.prompt_hash))
    return [j for j in jobs if j.key in missing]


def commit_outcomes(store: CaptionStore, captioner_id: str, prompt_hash: str,
                    outcomes: list[tuple[CaptionOutcome, str | None]], report, **ledger) -> list:
    """Commit ``(outcome, image id)`` pairs (``CaptionStore.put_many``) and add the new captions, the
    failures (their reasons as stored), and the tokens to ``report``; with ``ledger`` (``kind``,
    ``started_at``, ...) also write their run-ledger row. Returns the failures recorded."""
    written, failed = store.put_many(captioner_id, prompt_hash, outcomes)
    tokens = {name: sum(getattr(o, name) or 0 for o, _ in outcomes) for name in ("prompt_tokens", "completion_tokens")}
    if ledger:
        store.record_run(captioner_id=captioner_id, prompt_hash=prompt_hash, requested=len(outcomes), captioned=written,
                         failed=len(failed), **tokens, **ledger)
    report.captioned += written
    report.failed += len(failed)
    report.failures += [(image_id or o.key, o.error or "") for o, image_id in failed]
    report.prompt_tokens += tokens["prompt_tokens"]
    report.completion_tokens += tokens["completion_tokens"]
    return failed


_ATTEMPTS = re.compile(r"\s*\((gave up after \d+ attempts|not retried)\)\s*$")


def failure_kind(reason: str) -> str:
    """A failure reason without its attempt count, so equal causes compare equal."""
    return _ATTEMPTS.sub("", reason or "unknown error").strip()


def failure_summary(report, top: int = 3, retry: str = "rerun the same command to retry them") -> str | None:
    """One line saying how many images a run (``CaptionRunReport`` or a batch report) left failed,
    why (the commonest reasons) and how to retry them (``retry``), or None if none failed."""
    if not report.failed:
        return None
    counts = Counter(failure_kind(reason) for _, reason in report.failures)
    reasons = "; ".join(f"{n} x {reason[:160]}" for reason, n in counts.most_common(top))
    more = f"; {len(counts) - top} other reasons" if len(counts) > top else ""
    attempted = getattr(report, "requested", 0) - getattr(report, "cached", 0)
    of = f" of {attempted}" if attempted >= report.failed else ""
    return f"{report.failed}{of} images failed ({reasons}{more}); {retry} (`cgrs captions export FILE --failures` lists them)"


def run_captioner(captioner: Captioner, images: Iterable[GalleryImage], store: CaptionStore,
                  progress: Progress | None = None, max_same_failures: int | None = 10) -> CaptionRunReport:
    """Caption what the store lacks; returns counts and token usage of this run, and writes a row
    to the store's run ledger. ``max_same_failures`` images failing in a row for the same reason
    stop the run with that reason (``CaptionAbort``: a broken setup, not bad images); what was
    committed stays. Example: ``run_captioner(CAPTIONERS.create("retrieval"), images, store).captioned``."""
    jobs = jobs_for(images)
    todo = pending_jobs(captioner, jobs, store)
    report = CaptionRunReport(requested=len(jobs), cached=len(jobs) - len(todo))
    store.remember_prompt(captioner.prompt_hash, captioner.prompt)
    by_key = {j.key: j for j in todo}
    streak: list = [None, 0]  # (reason, images in a row that failed with it)

    def commit(outcome: CaptionOutcome) -> None:
        job = by_key.get(outcome.key)
        failed = commit_outcomes(store, captioner.id, captioner.prompt_hash, [(outcome, job and job.image_id)], report)
        outcome = failed[0][0] if failed else outcome  # the reason as stored (redacted; a caption that is not text)
        if progress:
            progress(1)
        kind = None if outcome.ok else failure_kind(outcome.error or "")
        streak[:] = [kind, streak[1] + 1 if kind is not None and kind == streak[0] else int(kind is not None)]
        if max_same_failures and streak[1] >= max_same_failures:
            raise CaptionAbort(f"{streak[1]} images in a row failed with the same reason, so the run stopped: "
                               f"{kind[:300]} ({report.captioned} captions made this run are kept; fix the cause and rerun)")

    if not todo:
        return report
    if store.read_only:  # say so before any work, not after the first caption
        raise CgrsError(f"{len(todo)} images need captions by {captioner.id} but the caption store {store.path} is "
                        f"read-only: pass a writable --cache-dir to caption them")
    started = time.time()
    try:
        if captioner.is_async:
            asyncio.run(_run_async(captioner, todo, commit))
        else:
            for start in range(0, len(todo), max(1, captioner.batch_size)):
                batch = todo[start:start + captioner.batch_size]
                try:
                    outcomes = captioner.caption_batch(batch)
                except CaptionAbort:
                    raise
                except Exception as exc:  # a failed batch is recorded per image, the run goes on
                    outcomes = [CaptionOutcome(j.key, error=f"{type(exc).__name__}: {exc}") for j in batch]
                for outcome in outcomes:
                    commit(outcome)
    except CaptionAbort as exc:
        _ledger(store, captioner, report, started, note=f"stopped: {exc}"[:500])
        raise
    _ledger(store, captioner, report, started)
    return report


def _ledger(store: CaptionStore, captioner: Captioner, report: CaptionRunReport, started: float,
            note: str | None = None) -> None:
    store.record_run("live", captioner.id, captioner.prompt_hash, started, requested=report.requested - report.cached,
                     captioned=report.captioned, failed=report.failed, prompt_tokens=report.prompt_tokens,
                     completion_tokens=report.completion_tokens, note=note)


async def _run_async(captioner: Captioner, jobs: list[CaptionJob], commit: Callable[[CaptionOutcome], None]) -> None:
    pending = iter(jobs)  # shared by the workers: each takes the next job when it is free

    async def worker() -> None:
        for job in pending:
            try:
                outcome = await captioner.acaption(job)
            except CaptionAbort:
                raise
            except Exception as exc:
                outcome = CaptionOutcome(job.key, error=f"{type(exc).__name__}: {exc}")
            commit(outcome)

    tasks = [asyncio.ensure_future(worker()) for _ in range(max(1, min(captioner.concurrency, len(jobs))))]
    try:
        await asyncio.gather(*tasks)
    finally:  # on an abort, stop the other workers before their client goes away (nothing half-done is committed)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await captioner.aclose()  # e.g. an HTTP client bound to this loop


# -- prices, costs and dry runs ---------------------------------------------------------------

BATCH_DISCOUNT = 0.5  # the OpenAI Batch API bills half the live rate unless the table says otherwise


@dataclass(frozen=True)
class Price:
    """US dollars per million tokens, live; batch rates default to ``BATCH_DISCOUNT`` of them."""

    input_per_mtok: float
    output_per_mtok: float
    batch_input_per_mtok: float | None = None
    batch_output_per_mtok: float | None = None

    def cost(self, prompt_tokens: int, completion_tokens: int) -> float:
        return (prompt_tokens * self.input_per_mtok + completion_tokens * self.output_per_mtok) / 1e6

    def batch_cost(self, prompt_tokens: int, completion_tokens: int) -> float:
        """The price of the same tokens through the Batch API."""
        batch_in = self.batch_input_per_mtok if self.batch_input_per_mtok is not None else self.input_per_mtok * BATCH_DISCOUNT
        batch_out = self.batch_output_per_mtok if self.batch_output_per_mtok is not None else self.output_per_mtok * BATCH_DISCOUNT
        return (prompt_tokens * batch_in + completion_tokens * batch_out) / 1e6


def load_price_table(source: str | Path | dict) -> dict[str, Price]:
    """A price table from a JSON or TOML file (or a dict): ``{"gpt-4o": {"input": 2.5, "output": 10}}``,
    dollars per million tokens; optional ``batch_input`` / ``batch_output`` (default: half).
    Prices change: the table is the user's, not built in."""
    where = "price table" if isinstance(source, dict) else f"price table {source}"
    if isinstance(source, dict):
        data = source
    else:
        data = (load_toml if Path(source).suffix == ".toml" else load_json)(source, "price table")
    if not isinstance(data, dict):
        raise DataError(f"{where}: expected a mapping of model -> {{input, output}}")
    table: dict[str, Price] = {}
    for model, entry in data.items():
        try:
            batch = [float(entry[k]) if entry.get(k) is not None else None for k in ("batch_input", "batch_output")]
            table[model] = Price(float(entry["input"]), float(entry["output"]), *batch)
        except (TypeError, KeyError, ValueError, AttributeError):
            raise DataError(f"{where}: model {model!r} needs numeric 'input' and 'output' (dollars per 1M tokens)") from None
    return table


def price_for(model: str, table: dict[str, Price]) -> Price | None:
    """The entry for ``model``, else the longest key that prefixes it (``gpt-4o-2024-08-06`` -> ``gpt-4o``)."""
    if model in table:
        return table[model]
    matches = [key for key in table if model.startswith(key)]
    return table[max(matches, key=len)] if matches else None


def captioner_model(captioner: Captioner) -> str:
    """The model name a price table is looked up by."""
    config = getattr(captioner, "config", None)
    return getattr(config, "model", None) or captioner.id.split("?")[0].split(":", 1)[-1]


@dataclass
class CaptionPlan:
    """What a run would do, before anything is spent (``cgrs caption --dry-run``)."""

    captioner_id: str
    prompt_hash: str
    requested: int            # distinct images
    cached: int               # already captioned with this captioner and prompt
    to_caption: int           # requests a run would make at least once
    failed_before: int        # of those, images with a recorded failure
    est_prompt_tokens: int | None = None      # upper-bound estimates for the images to caption
    est_completion_tokens: int | None = None
    est_cost: float | None = None

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def plan_captioning(captioner: Captioner, images: Iterable[GalleryImage], store: CaptionStore,
                    price: Price | None = None) -> CaptionPlan:
    """Count the images a run would caption (store hits removed) and, for API captioners, the
    tokens and cost at most (``max_tokens`` per caption). Hashes the images; loads no model."""
    jobs = jobs_for(images)
    todo = pending_jobs(captioner, jobs, store)
    todo_keys = {j.key for j in todo}
    failed = {f["image_key"] for f in store.failures(captioner.id)
              if f["prompt_hash"] == captioner.prompt_hash and f["image_key"] in todo_keys}
    plan = CaptionPlan(captioner.id, captioner.prompt_hash, len(jobs), len(jobs) - len(todo), len(todo), len(failed))
    estimate = captioner.estimate_tokens()
    if estimate is not None:
        plan.est_prompt_tokens, plan.est_completion_tokens = (tokens * len(todo) for tokens in estimate)
        if price is not None:
            plan.est_cost = price.cost(plan.est_prompt_tokens, plan.est_completion_tokens)
    return plan


def add_cost(report: CaptionRunReport, price: Price | None) -> CaptionRunReport:
    """Fill ``report.cost`` from its token sums."""
    if price is not None:
        report.cost = price.cost(report.prompt_tokens, report.completion_tokens)
    return report
