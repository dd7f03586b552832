"""The search service behind the HTTP API: one pipeline and one gallery index, loaded once, queried
by many threads.

Two LRU caches, each thread-safe:

- *candidates* per ``(query, k, options)``: stage 1 (and the optional rescorer) plus the caption scores of
  the top-k, i.e. everything that costs model time. A new alpha for a query already seen only
  re-fuses these numbers (microseconds); stage 1 never runs again.
- *answers* per ``(query, k, options, fusion)``: the finished JSON-ready response.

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
from typing import Any, Callable, Generic, Hashable, TypeVar, Union
from urllib.parse import quote

import cachetools

from ..pipeline import Candidates, FusionSettings, GalleryIndex, Hit, Pipeline, rank_candidates

ProgressFactory = Callable[[str, int], Callable[[int], None]]
PRIVATE_HIT_FIELDS = {"path"}  # a hit's fields a client never sees (the server's file path)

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


# Everything about one (query, k, options) that took model time: its candidates (one row, caption scores
# set) and how many queries shared the model batch.
CandidateSet = tuple[Union[Candidates, tuple[Candidates, list, int]], int]   # with filters: search_candidates's triple
Options = tuple[tuple[str, Any], ...]  # keyword arguments of Pipeline.candidates beyond (texts, k), hashable


def alpha_note(fusion: FusionSettings, source: str | None = None) -> str:
    """The alpha in plain words with where it came from (``source``, default the fusion's), e.g.
    "alpha 1 (calibrated for caption transfer: captions do not change the order)"."""
    a = fusion.alpha
    effect = ("captions do not change the order" if a == 1 else "only the captions decide the order" if a == 0
              else f"the image match weighs {a:g}, the caption match {1 - a:g}")
    return f"alpha {a:g} ({source or fusion.source}: {effect})"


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
        self._queue: list[tuple[str, int, Options]] = []
        self._inflight: dict[tuple[str, int, Options], Future] = {}
        self.computed = 0  # how many (query, k) ran the models: for tests and /api/health
        self.started = time.time()

    # -- set-up ---------------------------------------------------------------------------------
    @cached_property
    def fusion(self) -> FusionSettings:
        """The default fusion (explicit alpha, calibrated, or the paper's), fixed at start-up."""
        return self.pipeline.fusion_settings()

    @property
    def default_k(self) -> int:
        return min(self.pipeline.config.top_k, self.max_k)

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
        pipe, cfg = self.pipeline, self.pipeline.config
        return {
            "images": len(self.gallery),
            "encoder": pipe.encoder.id,
            "rescorer": getattr(pipe.rescorer, "id", None) if cfg.rescorer else None,
            "captioner": pipe.captioner.id,
            "text_encoder": pipe.text_encoder.id,
            "k": self.default_k,
            "top_k": cfg.top_k,
            "max_k": self.max_k,
            "alpha": self.fusion.alpha,
            "alpha_source": self.fusion.source,
            "alpha_note": alpha_note(self.fusion),
            "normalization": self.fusion.normalization,
            "max_query_chars": self.limits.max_query_chars,
        }

    # -- the two cached steps ---------------------------------------------------------------------
    def _candidates(self, key: tuple[str, int, Options]) -> tuple[CandidateSet, bool]:
        """(candidates, whether they came from the cache or another request's computation).

        A new (query, k, options) joins a queue; whichever request holds the compute lock runs everything
        queued as one batch (batched text encoders are several times faster per query than one query at
        a time), so concurrent new queries share forward passes and identical ones are computed once."""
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

    def _run_batch(self, keys: list[tuple[str, int, Options]]) -> None:
        """Compute the queued keys (grouped by k and options) and resolve their futures, errors included."""
        groups: dict[tuple[int, Options], list[str]] = {}
        for query, k, options in keys:
            groups.setdefault((k, options), []).append(query)
        for (k, options), queries in groups.items():
            try:
                if options:  # filters or an example: the library's candidates, one query at a time
                    results = [(self.pipeline.search_candidates(self.gallery, q or None, k, **dict(options)), 1)
                               for q in queries]
                else:
                    cand = self.pipeline.candidates(self.gallery, queries, k)
                    results = [(cand.select(slice(q, q + 1)), len(queries)) for q in range(len(queries))]
                error = None
            except BaseException as exc:  # noqa: BLE001  handed to every waiting request
                results, error = None, exc
            with self._queue_lock:
                for i, query in enumerate(queries):
                    future = self._inflight.pop((query, k, options))
                    if error is None:
                        self.candidates.put((query, k, options), results[i])
                        self.computed += 1
                        future.set_result(results[i])
                    else:
                        future.set_exception(error)

    def key(self, query: str, k: int | None, alpha: float | None, options: dict[str, Any] | None = None) -> tuple:
        """The cache key: the query stripped of surrounding white space, k, the options of
        ``Pipeline.candidates`` (hashable values) and the request's fusion settings (the library's for that
        alpha, from one call: no rule of its own here)."""
        return (query.strip(), self.default_k if k is None else int(k), tuple(sorted((options or {}).items())),
                self.fusion if alpha is None else self.pipeline.fusion_settings(alpha))

    def lookup(self, query: str, k: int | None = None, alpha: float | None = None, **options: Any) -> dict[str, Any] | None:
        """The cached answer, or None; never runs a model (cheap enough for the event loop)."""
        return self.answers.get(self.key(query, k, alpha, options))

    def search(self, query: str, k: int | None = None, alpha: float | None = None,
               **options: Any) -> tuple[dict[str, Any], bool]:
        """The ranked answer and whether it was a cache hit. Parameters are assumed validated (the API
        does it). Candidates are cached and re-fused for any alpha; with ``options`` (``where``, ``image``,
        ``dedupe`` of ``Pipeline.search``) through the library's ``search_results`` (``min_score`` and
        ``dedupe`` act on fused scores), so the answer has no ``fusion`` block for the page to re-sort by."""
        key = self.key(query, k, alpha, options)
        query, k, opts, fusion = key
        answer = self.answers.peek(key)
        if answer is not None:
            return answer, True
        started = time.perf_counter()
        (cand, batch), from_cache = self._candidates((query, k, opts))
        t = time.perf_counter()
        if opts:
            kw = {name: value for name, value in opts if name in ("where", "dedupe")}
            result, summary = self.pipeline.search_results(self.gallery, cand, k, alpha, **kw)[0], None
            fusion = result.fusion or fusion
            cand = cand[0]
        else:
            ranked = rank_candidates(cand, fusion.alpha, fusion.normalization)
            result, summary = self.pipeline.results(self.gallery, ranked, [query])[0], ranked.fusion_summary()
        source = "set in the request" if alpha is not None and "example" not in fusion.source else None
        answer = {"query": query, "k": k, "alpha": fusion.alpha, "alpha_note": alpha_note(fusion, source),
                  "fusion": summary, "hits": [self.api_hit(hit) for hit in result.hits], "hidden": getattr(result, "hidden", 0),
                  "timings_ms": dict(getattr(cand, "timings_ms", {})) if not from_cache else {},
                  "stage1_cached": from_cache, "batch": 0 if from_cache else batch}
        answer["timings_ms"]["fusion"] = (time.perf_counter() - t) * 1e3
        answer["timings_ms"]["total"] = (time.perf_counter() - started) * 1e3
        self.answers.put(key, answer)
        return answer, False

    def api_hit(self, hit: Hit) -> dict[str, Any]:
        """A hit as the API shows it: no server file path; the image's URL and its file name instead."""
        image = self.gallery.images[self.gallery.row_of[hit.image_id]]
        return {**hit.model_dump(exclude=PRIVATE_HIT_FIELDS), "image_url": image_url(hit.image_id),
                "file_name": image.path.name}

    def stats(self) -> dict[str, Any]:
        return {"answers": self.answers.stats(), "candidates": self.candidates.stats(), "computed": self.computed,
                "uptime_s": round(time.time() - self.started, 1)}


def image_url(image_id: str) -> str:
    """The API's URL of a gallery image, relative (any id, lone surrogates of undecodable names included)."""
    return "/api/images/" + quote(image_id.encode("utf-8", "surrogateescape"), safe="")
