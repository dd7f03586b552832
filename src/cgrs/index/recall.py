"""How good is an approximate index: recall@k against exact search on the same gallery.

recall@k = |approximate top-k  intersect  exact top-k| / k, averaged over the queries. Queries are
the dataset's own text queries when there are any (what users will search with), else gallery rows
drawn at random (each row's own match counts, as it would for any image query).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .base import VectorIndex
from .exact import exact_search


@dataclass
class RecallReport:
    index: str
    k: int
    n_queries: int
    recall: float                 # mean recall@k against exact search
    exact_ms_per_query: float     # batched exact search, per query
    index_ms_per_query: float     # batched search of the checked index, per query
    params: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        return (f"{self.index} recall@{self.k} vs exact: {self.recall:.4f} over {self.n_queries} queries "
                f"({self.index_ms_per_query:.3f} ms/query vs exact {self.exact_ms_per_query:.3f}); params {self.params}")


def recall_at_k(found: np.ndarray, truth: np.ndarray, k: int) -> float:
    """Mean |found[q, :k] & truth[q, :k]| / k (rows are result lists; -1 entries never match).

    faiss' ``knn_intersection_measure`` on the first k columns. ``recall_at_k(I, I_exact, 10)`` -> 0.97.
    """
    from faiss.contrib.evaluation import knn_intersection_measure

    if len(truth) == 0:
        return 1.0
    k = min(k, np.shape(truth)[1])
    if not k:
        return 1.0
    found, truth = np.asarray(found)[:, :k], np.asarray(truth)[:, :k]
    return float(knn_intersection_measure(np.where(found < 0, -2, found), truth))   # -1 padding matches nothing


def sample_queries(vectors: np.ndarray, n: int = 1000, seed: int = 0) -> np.ndarray:
    """``n`` gallery rows picked at random (without replacement, in row order)."""
    n = min(n, len(vectors))
    rows = np.sort(np.random.default_rng(seed).choice(len(vectors), n, replace=False))
    return np.ascontiguousarray(vectors[rows], dtype=np.float32)


def check_recall(index: VectorIndex, vectors: np.ndarray, queries: np.ndarray | None = None, k: int = 10,
                 n_queries: int = 1000, seed: int = 0) -> RecallReport:
    """recall@k of a built ``index`` against exact search over ``vectors`` (the same gallery rows)."""
    if queries is None or len(queries) == 0:
        queries = sample_queries(vectors, n_queries, seed)
    else:
        queries = np.ascontiguousarray(queries[:n_queries], dtype=np.float32)
    k = min(k, len(vectors))
    t0 = time.perf_counter()
    _, truth = exact_search(queries, vectors, k)
    t1 = time.perf_counter()
    _, found = index.search(queries, k)
    t2 = time.perf_counter()
    per = 1e3 / max(1, len(queries))
    return RecallReport(getattr(index, "name", type(index).__name__), k, len(queries), recall_at_k(found, truth, k),
                        (t1 - t0) * per, (t2 - t1) * per, index.describe())
