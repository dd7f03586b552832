"""Stage-1 search: one interface for exact and approximate (FAISS) indexes over normalised vectors."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..registry import Registry


class VectorIndex(ABC):
    """Inner-product search over L2-normalised rows, i.e. cosine similarity.

    ``search`` returns (scores, indices), each (n_queries, K), best first, K = k clipped to the rows it
    may return: all of them, or those a ``mask`` allows (applied before the top-k, not after). Indexes
    that are costly to build may also ``save`` and ``load`` themselves (``persistent``), so a second run
    over the same gallery reuses them.
    """

    name: str
    persistent: bool = False

    @abstractmethod
    def build(self, vectors: np.ndarray) -> None:
        """Index the gallery (n, d); vectors must already be normalised."""

    @abstractmethod
    def search(self, queries: np.ndarray, k: int, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k gallery rows for each query row; ``mask``: None or ``size`` booleans, True where a row may
        be returned (an all-False mask returns (n_queries, 0) arrays)."""

    @property
    @abstractmethod
    def size(self) -> int:
        """Number of indexed vectors."""

    def describe(self) -> dict:
        """Name, size and the parameters in effect (for reports and cache keys)."""
        return {"name": getattr(self, "name", type(self).__name__), "size": self.size}

    def save(self, path: Path) -> None:
        raise NotImplementedError(f"{type(self).__name__} cannot be saved")

    def load(self, path: Path) -> None:
        raise NotImplementedError(f"{type(self).__name__} cannot be loaded")


def check_mask(mask: np.ndarray | None, size: int) -> np.ndarray | None:
    """``mask`` as ``size`` booleans (None stays None); anything else is a ``DataError`` naming it."""
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.dtype != np.bool_ or mask.shape != (size,):
        raise DataError(f"search mask: expected {size} booleans (one per gallery row), got {mask.dtype} {mask.shape}")
    return mask


def no_results(n_queries: int, k: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Empty (n_queries, k) score and row arrays, for a search with nothing to return."""
    return np.empty((n_queries, k), dtype=np.float32), np.empty((n_queries, k), dtype=np.int64)


INDEXES: Registry[VectorIndex] = Registry("index")
