"""Recall@K over relevance sets, text-to-image and image-to-text, from ranked lists.

A query is a hit at K when any of its relevant items is among its first K results. Queries with
no relevant item are left out of the mean (and counted in ``skipped``).

Tie order (stated, deterministic): equal scores rank the **higher index first**. This is the order
of the official GeoText-1652 and X-VLM ``itm_eval`` (``np.argsort(score)[::-1]``) read with a stable
sort: ascending with ties by index, then reversed. (numpy's default ``argsort`` is not stable, and on
machines where it dispatches to a SIMD sort its tie order varies, so the literal official line is
not reproducible on ties; cgrs pins the stable reading.) ``rank_order`` ranks a score matrix this
way; a list cut at any depth ranks its items the same as the full list.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

DEFAULT_KS = (1, 5, 10)


def _descending_key(scores: np.ndarray) -> np.ndarray:
    """Scores negated for an ascending sort (floats keep their precision), NaN mapped to +inf (ranks last)."""
    scores = np.asarray(scores)
    key = -(scores if np.issubdtype(scores.dtype, np.floating) else scores.astype(np.float64))
    key[np.isnan(key)] = np.inf
    return key


def rank_order(scores: np.ndarray | Sequence[float], axis: int = -1, k: int | None = None) -> np.ndarray:
    """Indices along ``axis`` best first; equal scores: the higher index first (the official order).

    Args:
        scores: an array of scores, higher is better (NaN ranks last).
        axis: the axis to rank along (the items).
        k: keep only the first ``k`` of each ranking (exactly the first ``k`` of the full order,
            ties at the cut included); ``None`` keeps all.

    Returns:
        int64 indices, shaped like ``scores`` with ``axis`` of length ``min(k, n)``.

    Example:
        >>> rank_order([0.5, 0.9, 0.5, 0.1]).tolist()
        [1, 2, 0, 3]
    """
    key = np.moveaxis(_descending_key(np.asarray(scores)), axis, -1)
    n = key.shape[-1]
    kk = n if k is None else max(0, min(int(k), n))
    if kk == n or kk * 8 >= n:   # a full sort is as cheap as partitioning here
        index = np.broadcast_to(np.arange(n), key.shape)
        order = np.lexsort((-index, key), axis=-1)[..., :kk]
        return np.moveaxis(order.astype(np.int64), -1, axis)
    flat = key.reshape(-1, n)
    out = np.empty((len(flat), kk), dtype=np.int64)
    if kk:
        part = np.argpartition(flat, kk - 1, axis=1)[:, :kk]
        values = np.take_along_axis(flat, part, axis=1)
        out[:] = np.take_along_axis(part, np.lexsort((-part, values), axis=1), axis=1)
        cut = values.max(axis=1, keepdims=True)
        # where items outside the partition tie with the cut, all of them compete for the last places
        for r in np.flatnonzero((flat <= cut).sum(axis=1) > kk):
            pool = np.flatnonzero(flat[r] <= cut[r])
            out[r] = pool[np.lexsort((-pool, flat[r, pool]))][:kk]
    return np.moveaxis(out.reshape(*key.shape[:-1], kk), -1, axis)


def first_hit_ranks(ranked: np.ndarray | Sequence[Sequence[int]], relevant: Sequence[Sequence[int]]) -> np.ndarray:
    """0-based rank of the first relevant item in each ranked list; -1 when none is in the list."""
    ranks = np.full(len(relevant), -1, dtype=np.int64)
    for q, (row, rel) in enumerate(zip(ranked, relevant)):
        rel_set = {int(r) for r in rel}
        ranks[q] = next((position for position, item in enumerate(row) if int(item) in rel_set), -1) if rel_set else -1
    return ranks


@dataclass
class RecallResult:
    recalls: dict[int, float]          # K -> percent
    evaluated: int                     # queries with at least one relevant item
    skipped: int = 0
    ranks: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)

    def as_dict(self) -> dict[str, float]:
        return {f"R@{k}": round(v, 4) for k, v in self.recalls.items()}

    @property
    def mean_recall(self) -> float:
        return float(np.mean(list(self.recalls.values()))) if self.recalls else 0.0


def recall_at_k(ranked: np.ndarray | Sequence[Sequence[int]], relevant: Sequence[Sequence[int]],
                ks: Sequence[int] = DEFAULT_KS) -> RecallResult:
    """Recall@K in percent. ``ranked[i]`` lists item numbers best first; ``relevant[i]`` the hits of query i."""
    if len(ranked) != len(relevant):
        raise ValueError(f"{len(ranked)} ranked lists for {len(relevant)} relevance sets")
    ranks = first_hit_ranks(ranked, relevant)
    has_rel = np.array([len(r) > 0 for r in relevant], dtype=bool)
    n = int(has_rel.sum())
    recalls = {int(k): (100.0 * float(np.sum((ranks >= 0) & (ranks < k) & has_rel)) / n if n else 0.0) for k in ks}
    return RecallResult(recalls, n, len(relevant) - n, ranks)


def recall_from_scores(scores: np.ndarray, relevant: Sequence[Sequence[int]], ks: Sequence[int] = DEFAULT_KS,
                       chunk: int = 1024) -> RecallResult:
    """Recall@K from a full score matrix (queries x items), ranking in chunks of rows.

    Equal to ranking the whole matrix at once; only max(ks) columns per row are kept. Ties follow
    ``rank_order`` (higher item number first, as the official ``itm_eval``).
    """
    kmax = min(max(ks), scores.shape[1])
    ranked = np.empty((scores.shape[0], kmax), dtype=np.int64)
    for start in range(0, scores.shape[0], chunk):
        ranked[start:start + chunk] = rank_order(scores[start:start + chunk], axis=1, k=kmax)
    return recall_at_k(ranked, relevant, ks)


def sampling_error(recall_percent: float, n_queries: int) -> float:
    """Binomial standard error, in points, of a recall measured on ``n_queries`` independent queries."""
    p = recall_percent / 100
    return 100 * math.sqrt(p * (1 - p) / max(n_queries, 1))


def write_per_query(path: str | Path, query_ids: Sequence[str], texts: Sequence[str],
                    ranked_ids: Sequence[Sequence[str]], results: dict[str, RecallResult]) -> None:
    """One JSON line per query: its text, top results and first-hit rank under each stage/protocol."""
    with open(path, "w", encoding="utf-8") as out:
        for i, (qid, text) in enumerate(zip(query_ids, texts)):
            record = {"query_id": qid, "text": text, "top": list(ranked_ids[i])[:10],
                      "first_hit_rank": {name: int(r.ranks[i]) for name, r in results.items()}}
            out.write(json.dumps(record, ensure_ascii=False) + "\n")
