"""Run a captioner over images through the caption store: store hits are skipped, each image is
captioned once whatever the number of queries, and every outcome is committed as it arrives."""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import tomllib

from ..data.dataset import GalleryImage
from ..errors import CgrsError, DataError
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


def run_captioner(captioner: Captioner, images: Iterable[GalleryImage], store: CaptionStore,
                  progress: Progress | None = None) -> CaptionRunReport:
    """Caption what the store lacks; returns counts and token usage of this run."""
    jobs = jobs_for(images)
    todo = pending_jobs(captioner, jobs, store)
    report = CaptionRunReport(requested=len(jobs), cached=len(jobs) - len(todo))
    store.remember_prompt(captioner.prompt_hash, captioner.prompt)
    by_key = {j.key: j for j in todo}

    def commit(outcome: CaptionOutcome) -> None:
        job = by_key.get(outcome.key)
        image_id = job.image_id if job else None
        if store.put(captioner.id, captioner.prompt_hash, outcome, image_id):
            report.captioned += 1
        elif not outcome.ok:
            report.failed += 1
            report.failures.append((image_id or outcome.key, outcome.error or "unknown error"))
        report.prompt_tokens += outcome.prompt_tokens or 0
        report.completion_tokens += outcome.completion_tokens or 0
        if progress:
            progress(1)

    if not todo:
        return report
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
    return report


async def _run_async(captioner: Captioner, jobs: list[CaptionJob], commit: Callable[[CaptionOutcome], None]) -> None:
    queue: asyncio.Queue[CaptionJob] = asyncio.Queue()
    for job in jobs:
        queue.put_nowait(job)

    async def worker() -> None:
        while True:
            try:
                job = queue.get_nowait()
            except asyncio.QueueEmpty:
                return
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
        aclose = getattr(captioner, "aclose", None)  # e.g. an HTTP client bound to this loop
        if aclose is not None:
            await aclose()


# -- prices, costs and dry runs ---------------------------------------------------------------

@dataclass(frozen=True)
class Price:
    """US dollars per million tokens."""

    input_per_mtok: float
    output_per_mtok: float

    def cost(self, prompt_tokens: int, completion_tokens: int) -> float:
        return (prompt_tokens * self.input_per_mtok + completion_tokens * self.output_per_mtok) / 1e6


def load_price_table(source: str | Path | dict) -> dict[str, Price]:
    """A price table from a JSON or TOML file (or a dict): ``{"gpt-4o": {"input": 2.5, "output": 10}}``,
    dollars per million tokens. Prices change: the table is the user's, not built in."""
    where = "price table"
    if isinstance(source, dict):
        data = source
    else:
        path = Path(source)
        where = f"price table {path}"
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError as exc:
            raise DataError(f"price table not found: {path}") from exc
        try:
            data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        except (ValueError, tomllib.TOMLDecodeError) as exc:
            raise DataError(f"{where}: cannot parse: {exc}") from exc
    if not isinstance(data, dict):
        raise DataError(f"{where}: expected a mapping of model -> {{input, output}}")
    table: dict[str, Price] = {}
    for model, entry in data.items():
        try:
            table[model] = Price(float(entry["input"]), float(entry["output"]))
        except (TypeError, KeyError, ValueError):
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
    estimate = getattr(captioner, "estimate_tokens", None)
    if estimate is not None:
        prompt_tokens, completion_tokens = estimate()
        plan.est_prompt_tokens = prompt_tokens * len(todo)
        plan.est_completion_tokens = completion_tokens * len(todo)
        if price is not None:
            plan.est_cost = price.cost(plan.est_prompt_tokens, plan.est_completion_tokens)
    return plan


def add_cost(report: CaptionRunReport, price: Price | None) -> CaptionRunReport:
    """Fill ``report.cost`` from its token sums."""
    if price is not None:
        report.cost = price.cost(report.prompt_tokens, report.completion_tokens)
    return report
