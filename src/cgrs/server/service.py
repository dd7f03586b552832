"""The search service behind the HTTP API: one pipeline and one gallery index, loaded once, queried
by many threads.

Two LRU caches, each thread-safe:

- *candidates* per ``(query, k)``: stage 1 (and the optional rescorer) plus the caption scores of
  the top-k, i.e. everything that costs model time. A new alpha for a query already seen only
  re-fuses these numbers (microseconds); stage 1 never runs again.
- *answers* per ``(query, k, alpha)``: the finished JSON-ready response.

A cached answer needs no model (the app serves it on the event loop). Model calls are serialised by
a compute lock (a torch model and a captioner are not promised to be thread-safe, and on a CPU box
parallel forward passes only fight over the same cores). New queries that arrive while the lock is
held wait in a queue and are computed together as one batch by the next holder; a request for a
(query, k) already queued or being computed waits for that result instead of computing it again.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Callable, Generic, Hashable, TypeVar

import cachetools

from ..fusion import resolve_normalization
from ..pipeline import GalleryIndex, Pipeline
from ..pipeline.ranking import Candidates, rank_candidates

ProgressFactory = Callable[[str, int], Callable[[int], None]]

V = TypeVar("V")


class LRUCache(Generic[V]):
    """A small thread-safe LRU map with hit/miss counters (``cachetools.LRUCache`` under a lock)."""

    def __init__(self, size: int) -> None:
        self.size = max(0, int(size))
        self._data: cachetools.LRUCache[Hashable, V] = cachetools.LRUCache(maxsize=max(1, self.size))
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: Hashable) -> V | None:
        with self._lock:
            if key in self._data:
                self.hits += 1
                return self._data[key]   # marks it most recently used
            self.misses += 1
            return None

    def peek(self, key: Hashable) -> V | None:
        """Like ``get`` but without touching the counters (used for double-checks under the compute lock)."""
        with self._lock:
            return self._data.get(key)

    def put(self, key: Hashable, value: V) -> None:
        if self.size == 0:
            return
        with self._lock:
            self._data[key] = value      # evicts the least recently used entry beyond ``size``

    def __len__(self) -> int:
        return len(self._data)

    def stats(self) -> dict[str, int]:
        return {"entries": len(self._data), "size": self.size, "hits": self.hits, "misses": self.misses}


@dataclass(frozen=True)
class ServiceLimits:
    """Bounds on request parameters (the API answers 422 outside them)."""

    max_k: int = 100
    max_query_chars: int = 1000
    answer_cache: int = 4096
    candidate_cache: int = 1024
    max_batch: int = 32            # new queries computed together in one model batch


@dataclass
class CandidateSet:
    """Everything about one (query, k) that took model time: its candidates (one row, caption scores set),
    their stored captions in coarse order, and how many queries shared the model batch."""

    candidates: Candidates
    captions: list[str | None]
    batch: int = 1


class SearchService:
    """Answers ``search(q, k, alpha)`` from a pipeline and a built gallery index."""

    def __init__(self, pipeline: Pipeline, gallery: GalleryIndex, limits: ServiceLimits | None = None) -> None:
        self.pipeline = pipeline
        self.gallery = gallery
        self.limits = limits or ServiceLimits()
        self.candidates: LRUCache[CandidateSet] = LRUCache(self.limits.candidate_cache)
        self.answers: LRUCache[dict[str, Any]] = LRUCache(self.limits.answer_cache)
        self._compute = threading.Lock()
        self._queue_lock = threading.Lock()
        self._queue: list[tuple[str, int]] = []
        self._inflight: dict[tuple[str, int], Future] = {}
        self.computed = 0  # how many (query, k) ran the models: for tests and /api/health
        self.started = time.time()

    # -- set-up ---------------------------------------------------------------------------------
    @property
    def config(self):
        return self.pipeline.config

    @cached_property
    def fusion(self):
        """The pipeline's fusion settings (explicit alpha, calibrated, or the paper's), fixed at start-up."""
        return self.pipeline.fusion_settings()

    @property
    def normalization(self) -> str:
        """The concrete normalisation of this service's candidate lists ("auto" resolved: a server's lists
        are rescored exactly when a rescorer is configured)."""
        return resolve_normalization(self.fusion.normalization, bool(self.config.rescorer))

    @property
    def default_k(self) -> int:
        return min(self.config.top_k, self.max_k)

    @property
    def max_k(self) -> int:
        return max(1, min(self.limits.max_k, len(self.gallery)))

    def warm_up(self, caption_gallery: bool = False, progress: ProgressFactory | None = None) -> None:
        """Load every model now (not on the first request); optionally caption the whole gallery;
        embed every caption already in the store, so a query only encodes its own text."""
        pipe, images = self.pipeline, self.gallery.images
        bars = progress or (lambda _label, _total: (lambda _n: None))
        with self._compute:
            pipe.encode_queries(["warm-up"])
            pipe.text_encoder.encode(["warm-up"])
            _ = pipe.rescorer, pipe.captioner, pipe.caption_store  # load them now
            if caption_gallery:
                cap = pipe.captioner
                missing = pipe.caption_store.missing([i.key for i in images], cap.id, cap.prompt_hash)
                pipe.caption(images, bars("caption", len(missing)))
            step = bars("caption vectors", len(images))
            for start in range(0, len(images), 1024):
                pipe.caption_vectors(images[start:start + 1024])
                step(len(images[start:start + 1024]))

    def describe(self) -> dict[str, Any]:
        pipe, cfg = self.pipeline, self.config
        return {
            "images": len(self.gallery),
            "encoder": pipe.encoder.id,
            "rescorer": getattr(pipe.rescorer, "id", None) if cfg.rescorer else None,
            "captioner": pipe.captioner.id,
            "text_encoder": pipe.text_encoder.id,
            "top_k": self.default_k,
            "max_k": self.max_k,
            "alpha": self.fusion.alpha,
            "alpha_source": self.fusion.source,
            "normalization": self.normalization,
            "max_query_chars": self.limits.max_query_chars,
        }

    # -- the two cached steps ---------------------------------------------------------------------
    def _candidates(self, query: str, k: int) -> tuple[CandidateSet, bool]:
        """(candidates, whether they came from the cache or another request's computation).

        A new (query, k) joins a queue; whichever request holds the compute lock runs everything
        queued as one batch (batched text encoders are several times faster per query than one
        query at a time), so concurrent new queries share forward passes and identical ones are
        computed once."""
        key = (query, k)
        found = self.candidates.get(key)
        if found is not None:
            return found, True
        with self._queue_lock:  # results are cached and their futures dropped under this lock
            found = self.candidates.peek(key)
            if found is not None:
                return found, True
            future = self._inflight.get(key)
            joined = future is not None
            if future is None:
                future = self._inflight[key] = Future()
                self._queue.append(key)
        while not future.done():
            with self._compute:
                # A batch that took our key completed it before releasing the lock; otherwise it is still
                # queued (behind ``max_batch`` others, perhaps: then the loop runs the next batch too).
                if not future.done():
                    with self._queue_lock:
                        batch, self._queue = self._queue[:self.limits.max_batch], self._queue[self.limits.max_batch:]
                    self._run_batch(batch)
        return future.result(), joined

    def _run_batch(self, keys: list[tuple[str, int]]) -> None:
        """Compute the queued keys (grouped by k) and resolve their futures, errors included."""
        by_k: dict[int, list[str]] = {}
        for query, k in keys:
            by_k.setdefault(k, []).append(query)
        for k, queries in by_k.items():
            try:
                results = self._compute_candidates(queries, k)
                error = None
            except BaseException as exc:  # noqa: BLE001  handed to every waiting request
                results, error = None, exc
            with self._queue_lock:
                for i, query in enumerate(queries):
                    future = self._inflight.pop((query, k))
                    if error is None:
                        self.candidates.put((query, k), results[i])
                        self.computed += 1
                        future.set_result(results[i])
                    else:
                        future.set_exception(error)

    def _compute_candidates(self, queries: list[str], k: int) -> list[CandidateSet]:
        pipe, gallery = self.pipeline, self.gallery
        cand = pipe.candidates(gallery, queries, k)
        return [CandidateSet(cand.select(slice(q, q + 1)),
                             pipe.captions_for([gallery.images[r] for r in cand.rows[q].tolist()]), len(queries))
                for q in range(len(queries))]

    def key(self, query: str, k: int | None, alpha: float | None) -> tuple[str, int, float]:
        """The cache key: the query stripped of surrounding white space, defaults filled in."""
        return (query.strip(), self.default_k if k is None else int(k),
                float(self.fusion.alpha if alpha is None else alpha))

    def lookup(self, query: str, k: int | None = None, alpha: float | None = None) -> dict[str, Any] | None:
        """The cached answer, or None; never runs a model (cheap enough for the event loop)."""
        return self.answers.get(self.key(query, k, alpha))

    def search(self, query: str, k: int | None = None, alpha: float | None = None) -> tuple[dict[str, Any], bool]:
        """The ranked answer and whether it was a cache hit. Parameters are assumed validated
        (the API does it)."""
        key = self.key(query, k, alpha)
        query, k, alpha = key
        answer = self.answers.peek(key)
        if answer is not None:
            return answer, True
        started = time.perf_counter()
        cand, from_cache = self._candidates(query, k)
        t = time.perf_counter()
        answer = self._fuse(query, k, alpha, cand)
        answer["timings_ms"] = dict(cand.candidates.timings_ms) if not from_cache else {}
        answer["timings_ms"]["fusion"] = (time.perf_counter() - t) * 1e3
        answer["timings_ms"]["total"] = (time.perf_counter() - started) * 1e3
        answer["stage1_cached"] = from_cache
        answer["batch"] = 0 if from_cache else cand.batch
        self.answers.put(key, answer)
        return answer, False

    def _fuse(self, query: str, k: int, alpha: float, cand: CandidateSet) -> dict[str, Any]:
        ranked = rank_candidates(cand.candidates, alpha, self.normalization)
        by_row = dict(zip(cand.candidates.rows[0].tolist(), cand.captions))
        hits = ranked.hits(0, self.gallery.ids, [by_row[r] for r in ranked.rows[0].tolist()])
        return {"query": query, "k": k, "alpha": alpha, "fusion": ranked.fusion_summary(),
                "hits": [hit.as_dict() for hit in hits]}

    def stats(self) -> dict[str, Any]:
        return {"answers": self.answers.stats(), "candidates": self.candidates.stats(), "computed": self.computed,
                "uptime_s": round(time.time() - self.started, 1)}
