"""FAISS backends for large galleries: flat (exact), HNSW and IVF, all inner product on normalised rows.

Parameters left unset are chosen from the gallery size when the index is built (``hnsw_params``,
``ivf_params``); ``ef_search`` and ``nprobe`` can be changed after the build (``set_search``).
FAISS holds its vectors in RAM (n x d x 4 bytes, plus the HNSW graph or the IVF lists); the exact
backend is the one that searches a memory-mapped gallery in bounded memory. Vectors are added in
chunks, so building from a memory-mapped gallery never holds a second full copy.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pydantic import Field

from ..registry import Options
from .base import INDEXES, VectorIndex, check_mask, no_results

ADD_CHUNK = 65_536


def _faiss():
    import faiss

    return faiss


class _FaissIndex(VectorIndex):
    persistent = True

    def __init__(self) -> None:
        self._index = None

    def _make(self, dim: int, n: int):
        raise NotImplementedError

    def _train(self, index, vectors: np.ndarray) -> None:
        index.train(np.ascontiguousarray(vectors, dtype=np.float32))

    def _apply_search_params(self) -> None:
        """Push the search-time parameters into the FAISS object."""

    def _filtered(self, selector, k: int):
        """FAISS search parameters that restrict a search to ``selector``'s rows."""
        return _faiss().SearchParameters(sel=selector)

    def _exhaustive(self, selector):
        """Search parameters that visit every row ``selector`` allows (None: this index always does)."""
        return None

    def build(self, vectors: np.ndarray) -> None:
        if vectors.ndim != 2 or len(vectors) == 0:
            raise ValueError(f"{self.name}: need a non-empty (n, d) matrix, got shape {vectors.shape}")
        index = self._make(vectors.shape[1], len(vectors))
        if not index.is_trained:
            self._train(index, vectors)
        for start in range(0, len(vectors), ADD_CHUNK):
            index.add(np.ascontiguousarray(vectors[start:start + ADD_CHUNK], dtype=np.float32))
        self._index = index
        self._apply_search_params()

    @property
    def size(self) -> int:
        return 0 if self._index is None else int(self._index.ntotal)

    def search(self, queries: np.ndarray, k: int, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k rows; a ``mask`` becomes an ID selector (a bitmap), applied inside the search. An approximate
        index may find fewer than k rows for a query (a sparse mask, few lists probed): such queries are
        searched again visiting every row; columns still empty for some query (FAISS's -1, last) are cut."""
        if self._index is None:
            raise RuntimeError(f"{self.name} index searched before build()")
        queries = np.asarray(queries, dtype=np.float32)
        if queries.ndim == 1:
            queries = queries[None, :]
        mask = check_mask(mask, self.size)
        k = min(k, self.size if mask is None else int(np.count_nonzero(mask)))
        if k == 0:
            return no_results(len(queries))
        params = selector = None
        if mask is not None:
            bitmap = np.packbits(mask, bitorder="little")  # it and the selector live as long as this frame
            selector = _faiss().IDSelectorBitmap(len(bitmap), _faiss().swig_ptr(bitmap))
            params = self._filtered(selector, k)
        scores, indices = self._index.search(np.ascontiguousarray(queries), k, params=params)
        short = np.flatnonzero((indices < 0).any(axis=1))
        if len(short) and (wider := self._exhaustive(selector)) is not None:
            scores[short], indices[short] = self._index.search(np.ascontiguousarray(queries[short]), k, params=wider)
        found = int((indices >= 0).sum(axis=1).min()) if len(indices) else k
        return scores[:, :found].astype(np.float32), indices[:, :found].astype(np.int64)

    def save(self, path: Path) -> None:
        _faiss().write_index(self._index, str(path))

    def load(self, path: Path) -> None:
        self._index = _faiss().read_index(str(path))
        self._loaded(self._index)
        self._apply_search_params()

    def _loaded(self, index) -> None:
        """Recover the build-time parameters of an index read from disk."""


class FaissFlatOptions(Options):
    """``faiss-flat`` has no options."""


class FaissHNSWOptions(Options):
    """Options of ``faiss-hnsw`` (None: chosen from the gallery size, ``hnsw_params``)."""

    m: int | None = Field(None, ge=2)
    ef_construction: int | None = Field(None, ge=1)
    ef_search: int | None = Field(None, ge=1)


class FaissIVFOptions(Options):
    """Options of ``faiss-ivf`` (None: chosen from the gallery size, ``ivf_params``)."""

    nlist: int | None = Field(None, ge=1)
    nprobe: int | None = Field(None, ge=1)
    train_size: int | None = Field(None, ge=1)
    seed: int = 1234


@INDEXES.register("faiss-flat", "FAISS IndexFlatIP (exact)", options=FaissFlatOptions, argument=None)
class FaissFlat(_FaissIndex):
    name = "faiss-flat"
    persistent = False  # building is a copy; nothing to save

    def _make(self, dim: int, n: int):
        return _faiss().IndexFlatIP(dim)


def hnsw_params(n: int) -> dict:
    """HNSW defaults by gallery size: links per node (m), build beam (ef_construction), search beam.

    Build time grows with m x ef_construction, so larger galleries get smaller values; search beams
    grow with the gallery to keep recall. Measured in bench/results/scale.md.
    """
    if n <= 100_000:
        return {"m": 32, "ef_construction": 128, "ef_search": 128}
    if n <= 1_000_000:
        return {"m": 16, "ef_construction": 64, "ef_search": 256}
    return {"m": 16, "ef_construction": 48, "ef_search": 384}


@INDEXES.register("faiss-hnsw", "FAISS HNSW (approximate); m, ef_construction, ef_search (default from the gallery size)",
                  options=FaissHNSWOptions, argument=None)
class FaissHNSW(_FaissIndex):
    name = "faiss-hnsw"

    def __init__(self, m: int | None = None, ef_construction: int | None = None, ef_search: int | None = None) -> None:
        super().__init__()
        self.m, self.ef_construction, self.ef_search = m, ef_construction, ef_search

    def _make(self, dim: int, n: int):
        faiss = _faiss()
        defaults = hnsw_params(n)
        self.m = self.m or defaults["m"]
        self.ef_construction = self.ef_construction or defaults["ef_construction"]
        self.ef_search = self.ef_search or defaults["ef_search"]
        index = faiss.IndexHNSWFlat(dim, self.m, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = self.ef_construction
        return index

    def _apply_search_params(self) -> None:
        if self._index is not None:
            self.ef_search = self.ef_search or hnsw_params(self.size)["ef_search"]
            self._index.hnsw.efSearch = self.ef_search

    def _loaded(self, index) -> None:
        self.m = self.m or int(index.hnsw.nb_neighbors(1))
        self.ef_construction = self.ef_construction or int(index.hnsw.efConstruction)

    def set_search(self, ef_search: int) -> None:
        self.ef_search = int(ef_search)
        self._apply_search_params()

    def _filtered(self, selector, k: int):
        return _faiss().SearchParametersHNSW(sel=selector, efSearch=max(int(self._index.hnsw.efSearch), k))

    def _exhaustive(self, selector):
        return _faiss().SearchParametersHNSW(sel=selector, efSearch=self.size)

    def search(self, queries: np.ndarray, k: int, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        if self._index is not None and self._index.hnsw.efSearch < k:
            self._index.hnsw.efSearch = k  # the beam must hold k results
        try:
            return super().search(queries, k, mask)
        finally:
            self._apply_search_params()

    def describe(self) -> dict:
        return {"name": self.name, "size": self.size, "m": self.m, "ef_construction": self.ef_construction,
                "ef_search": self.ef_search}


def default_nlist(n: int) -> int:
    """About 2 * sqrt(n) lists, at least 1 and at most n / 39 (FAISS wants 39 training points a list).

    Fewer lists than the usual 4-16 x sqrt(n) keep k-means training and assignment affordable on a
    few CPU cores; ``nprobe`` is scaled with it so the scanned fraction stays the same.
    """
    return max(1, min(int(round(2 * math.sqrt(n))), n // 39 or 1))


def ivf_params(n: int) -> dict:
    """IVF defaults by gallery size: nlist (``default_nlist``), nprobe (``default_nprobe``) and the
    k-means training sample (64 points a list)."""
    nlist = default_nlist(n)
    return {"nlist": nlist, "nprobe": default_nprobe(nlist, n), "train_size": min(n, 64 * nlist)}


def default_nprobe(nlist: int, n: int | None = None) -> int:
    """Lists scanned per query: 1/16 of them, at least 8, and at least enough to scan ~4,096 vectors
    (small galleries are scanned whole: cheap, and exact)."""
    probe = max(8, int(round(nlist / 16)))
    if n:
        probe = max(probe, math.ceil(nlist * min(1.0, MIN_SCAN / n)))
    return max(1, min(nlist, probe))


MIN_SCAN = 4096


@INDEXES.register("faiss-ivf", "FAISS IVF-Flat (approximate); nlist, nprobe (default from the gallery size)",
                  options=FaissIVFOptions, argument=None)
class FaissIVF(_FaissIndex):
    name = "faiss-ivf"

    def __init__(self, nlist: int | None = None, nprobe: int | None = None, train_size: int | None = None,
                 seed: int = 1234) -> None:
        super().__init__()
        self.nlist, self.nprobe, self.train_size, self.seed = nlist, nprobe, train_size, seed

    def _make(self, dim: int, n: int):
        faiss = _faiss()
        defaults = ivf_params(n)
        self.nlist = int(self.nlist or defaults["nlist"])
        self.train_size = int(self.train_size or max(defaults["train_size"], min(n, 39 * self.nlist)))
        quantizer = faiss.IndexFlatIP(dim)
        index = faiss.IndexIVFFlat(quantizer, dim, self.nlist, faiss.METRIC_INNER_PRODUCT)
        index.cp.seed = self.seed
        self._quantizer = quantizer  # keep it alive as long as the index
        return index

    def _train(self, index, vectors: np.ndarray) -> None:
        n = len(vectors)
        if self.train_size < n:
            rows = np.sort(np.random.default_rng(self.seed).choice(n, self.train_size, replace=False))
            sample = vectors[rows]
        else:
            sample = vectors
        index.train(np.ascontiguousarray(sample, dtype=np.float32))

    def _apply_search_params(self) -> None:
        if self._index is not None:
            nlist = int(self._index.nlist)
            self.nprobe = self.nprobe or default_nprobe(nlist, self.size)
            self._index.nprobe = max(1, min(int(self.nprobe), nlist))

    def _loaded(self, index) -> None:
        self.nlist = int(index.nlist)

    def set_search(self, nprobe: int) -> None:
        self.nprobe = int(nprobe)
        self._apply_search_params()

    def _filtered(self, selector, k: int):
        return _faiss().SearchParametersIVF(sel=selector, nprobe=int(self._index.nprobe))

    def _exhaustive(self, selector):
        return _faiss().SearchParametersIVF(sel=selector, nprobe=int(self._index.nlist))

    def describe(self) -> dict:
        return {"name": self.name, "size": self.size, "nlist": self.nlist, "nprobe": self.nprobe,
                "train_size": self.train_size}
