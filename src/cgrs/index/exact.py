"""Exact cosine search: fp32 products, or a bf16 / fp16 scan certified by an error bound and re-scored.

How a search runs (``exact_search``):

1. **Products.** Query batches are multiplied with gallery blocks in the *scan precision*
   (``resolve_precision``): fp32 through numpy, the answer itself, exact to the standard of FAISS's
   IndexFlatIP and of the official GeoText-1652 evaluation (fp32 sums: a score is within
   ``d 2^-24 |q| |g|`` of the true product, and BLAS may round two equal rows differently in the last
   bit); one or two queries in row chunks small enough for BLAS to run on the calling thread
   (``_fp32_scores``: a threaded call for so little work waits for busy cores). A gallery big enough
   to be bound by memory (``REDUCED_MIN_VALUES``) keeps a reduced copy beside its fp32 rows
   (``prepare_gallery``): bf16 where the CPU multiplies bf16 natively (AMX /
   AVX-512-BF16 through torch's oneDNN; every batch is scanned in it, one query as ``DIAG_ROWS``
   block-diagonal copies, a matrix product and not the matrix-vector one oneDNN runs far below AMX
   speed), else fp16, scanned only by one or two queries (matrix-vector products over half the bytes).
   torch is imported only for these reduced products. Memory-mapped galleries are read block by block.
2. **Selection.** Each block's columns are split into strided groups of ``GROUP``; only the group
   maxima (taken over the scores' bits as integers) are compared: the ``k`` best maxima seen so far
   are ``k`` distinct rows' scores, so their minimum bounds ``t_k``, the k-th best score, from below,
   and only groups whose maximum reaches the threshold below are kept, with their scores. Small
   searches (``DIRECT_ROWS``, ``DIRECT_SCORES``) skip the grouping and select from the whole score matrix.
3. **Certification** (reduced scans only). With an error bound ``e(a) = A + B|a|`` on a scan score
   ``a`` (below), the k-th best true score is at least ``lo = t - A - B|t|`` for any lower bound
   ``t`` of ``t_k``; a row whose scan score could still reach it (``a + A + B|a| >= lo``) is a
   candidate, every other row is certainly outside the top k. An fp32 scan has ``A = B = 0``.
4. **Re-score** (reduced scans only: their scores are 2^-8 or 2^-11 off). The candidates are re-scored
   from the fp32 rows with float64 sums, so the result is the top k of the exact products (rounded to
   float32), whatever the reduced precision; it differs from the fp32 answer only within the fp32
   error above. Order everywhere: score descending, equal scores the **higher gallery row first** (the
   GeoText-1652 / X-VLM evaluation order: argsort, then reversed).
5. **Fallback.** A query keeping more than ``max_candidates`` groups (near-ties in bulk, duplicate or
   zero rows, a zero query) is scanned again in fp32 (still re-scored: the same answer), and if even
   that cannot narrow it, alone with no cap. ``stats`` reports how many queries fell back.
6. **Filters.** A ``mask`` restricts the search to its rows: a sparse one (at most 1/``GATHER_FRACTION``
   of the rows, or a small gallery) gathers them and searches them as a gallery of their own; a
   dense one sets the other rows' scores to -inf in every block.

Error bound of a reduced scan (u = 2^-8, the unit roundoff of bf16, or 2^-11 for fp16; u32 = 2^-24;
x^ = the rounded x; dq = q^ - q, dg = g^ - g, both exact in fp32 by Sterbenz's lemma):

* input rounding: ``|q^.g^ - q.g| <= |q| |dg| + |dq| |g^|`` (Cauchy-Schwarz; norms measured);
* accumulation: oneDNN multiplies bf16 pairs exactly and sums in fp32 (torch's fp16 matrix-vector
  product likewise, reduced-precision fp16 sums switched off): ``|p - q^.g^| <= gamma_d |q^| |g^|``,
  ``gamma_d = d u32 / (1 - d u32)``;
* output rounding: ``|a - p| <= u/(1-u) |a|`` (fp16 adds 2^-24 absolute below its normal range; rows
  longer than 2^8 keep no fp16 copy, so nothing overflows);
* comparison in float32: the window widens by ``2 u32 |q| max|g|``.

Hence ``A = |q| max|dg| + |dq| max|g^| + (gamma_d + 2 u32) (1 + u) |q| max|g^|`` and ``B = u/(1-u)``,
inflated by 2^-10 relative for the float64 arithmetic of the threshold; the fp32 fallback has
``A = (gamma_d + 2 u32) |q| max|g|``, ``B = 0``.
"""

from __future__ import annotations

import ctypes
import mmap
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
from pydantic import Field

from ..cpu import cpu_info
from ..errors import DataError
from ..registry import Options
from .base import INDEXES, VectorIndex, check_mask, no_results

Precision = Literal["auto", "bf16", "fp16", "fp32"]
PRECISIONS = ("auto", "bf16", "fp16", "fp32")

# A (query batch x gallery block) score tile of a few MB stays in the cache while its group maxima are taken.
DEFAULT_QUERY_BATCH = 512
DEFAULT_GALLERY_BLOCK = 8192
# Columns per group of the selection: a block's maxima are 1/GROUP of its scores.
GROUP = 32
# Up to this many queries a CPU without native bf16 scans the fp16 copy (memory-bound: half the bytes of fp32).
FEW_QUERIES = 2
# The fp16 copy is kept only for galleries whose rows are at most this long (fp16 overflows at 65504).
FP16_MAX_NORM = 2.0 ** 8
# A single native-bf16 query is scanned as DIAG_ROWS block-diagonal copies (a matrix product).
DIAG_ROWS = 8
# Groups a query may keep before the bound is declared unable to certify it (then: fp32, then alone).
DEFAULT_MAX_CANDIDATES = 256
# Under ``auto`` a gallery of fewer values keeps no reduced copy: it is read from the cache, fp32 is as fast.
REDUCED_MIN_VALUES = 1 << 23
# A search of at most this many (query, row) pairs over at most DIRECT_ROWS rows selects from its whole score matrix.
DIRECT_SCORES = 1 << 21
DIRECT_ROWS = 2048
SORT_SCORES = 512  # up to this many, a full sort costs less than the partition's extra steps
# A mask allowing at most 1/GATHER_FRACTION of the rows gathers them; a denser one masks the scores.
GATHER_FRACTION = 8
# Bytes of gathered fp32 rows re-scored per chunk: they stay in the cache while they are summed.
RESCORE_BYTES = 2 << 20
# fp32 gallery blocks are at most this many bytes (the resident bound of a memory-mapped search).
MAX_BLOCK_BYTES = 64 << 20

_U = {"bf16": 2.0 ** -8, "fp16": 2.0 ** -11, "fp32": 0.0}  # unit roundoff of the scan's input and output rounding
_TINY = {"bf16": 2.0 ** -100, "fp16": 2.0 ** -24, "fp32": 2.0 ** -100}  # absolute error of a subnormal output
_U32 = 2.0 ** -24
_SAFETY = 1 + 2.0 ** -10
_BITS = {"fp32": np.int32, "fp16": np.int16, "bf16": np.int16}  # the scores' bits as integers
_NEG_INF = {"fp32": np.float32(-np.inf).view(np.int32), "fp16": np.float16(-np.inf).view(np.int16),
            "bf16": np.int16(-128)}


def copy_precision(precision: str, values: int) -> str:
    """The precision of the reduced copy a gallery of ``values`` numbers keeps (``fp32``: none). ``auto``:
    none below ``REDUCED_MIN_VALUES``, else bf16 where the CPU has native bf16, else fp16."""
    if precision != "auto":
        return resolve_precision(precision)
    if values < REDUCED_MIN_VALUES:
        return "fp32"
    return "bf16" if cpu_info().native_bf16 else "fp16"


def resolve_precision(precision: str, n_queries: int | None = None, copy: str = "fp32") -> str:
    """The scan precision of a search of ``n_queries`` over a gallery whose reduced copy is in ``copy``:
    ``auto`` -> the bf16 copy on a CPU with native bf16, the copy for at most ``FEW_QUERIES`` queries,
    else fp32 (emulated bf16 / fp16 products run 5-10x slower than fp32); others as given.

    Example: ``resolve_precision("auto", 1, "fp16") == "fp16"``."""
    if precision not in PRECISIONS:
        raise DataError(f"exact index: precision {precision!r} is not one of {', '.join(PRECISIONS)}")
    if precision != "auto":
        return precision
    if copy == "bf16" and cpu_info().native_bf16:
        return "bf16"
    return copy if n_queries is not None and n_queries <= FEW_QUERIES else "fp32"


def _to_copy(x: np.ndarray, precision: str) -> np.ndarray:
    """float32 values stored in ``precision``: float16, or bf16 as its bits (int16; rounded to nearest even,
    as torch converts)."""
    if precision == "fp16":
        return x.astype(np.float16)
    bits = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32)
    return ((bits + ((bits >> 16) & 1) + 0x7FFF) >> 16).astype(np.uint16).view(np.int16)


def _decode(bits: np.ndarray, precision: str) -> np.ndarray:
    """float32 values of scores held as their bits (``_BITS``)."""
    if precision == "fp32":
        return bits.view(np.float32)
    if precision == "fp16":
        return bits.view(np.float16).astype(np.float32)
    return (bits.astype(np.int32) << 16).view(np.float32)


def _torch(a: np.ndarray):
    """A torch tensor over a numpy array without a copy (int16 arrays hold bf16 bits)."""
    import torch

    t = torch.from_numpy(a)
    return t.view(torch.bfloat16) if a.dtype == np.int16 else t


_PAGE = mmap.PAGESIZE
try:
    _madvise = ctypes.CDLL(None, use_errno=True).madvise
    _madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
except (OSError, AttributeError):  # not Linux/glibc: pages are simply left to the kernel
    _madvise = None
_MADV_DONTNEED = getattr(mmap, "MADV_DONTNEED", 4)


def release_pages(block: np.ndarray) -> None:
    """Drop the resident pages of a read-only memory-mapped block (they re-fault from the page cache)."""
    if _madvise is None or not isinstance(block, np.memmap) or block.flags.writeable:
        return
    start = block.ctypes.data
    first = -(-start // _PAGE) * _PAGE          # whole pages inside the block only
    last = (start + block.nbytes) // _PAGE * _PAGE
    if last > first:
        _madvise(first, last - first, _MADV_DONTNEED)


@dataclass
class PreparedGallery:
    """A gallery ready to scan: the fp32 shards (memory-mapped ones stay so), their row offsets, the
    reduced copy (``scan``, ``_to_copy`` of the rows in ``precision``; None: none kept) and the norms the
    error bound needs (``max_norm`` = max |g|, ``max_scan_norm`` = max |r(g)|, ``max_delta`` = max
    |r(g) - g|, r the rounding to ``precision``; ``fp32``: no rounding)."""

    shards: list[np.ndarray]
    offsets: np.ndarray
    total: int
    dim: int
    precision: str
    scan: np.ndarray | None
    max_norm: float
    max_scan_norm: float
    max_delta: float

    @property
    def copy(self) -> str:
        """The precision of the kept reduced copy (``fp32``: none)."""
        return "fp32" if self.scan is None else self.precision

    def rows(self, index: np.ndarray, release: bool | None = None) -> np.ndarray:
        """fp32 rows by global index, as one (len(index), dim) array. Reading scattered rows of a memory
        map faults in whole neighbourhoods of pages, so with ``release`` (default on) a memory-mapped
        shard's pages are handed back after."""
        which = np.searchsorted(self.offsets, index, side="right") - 1
        out = np.empty((len(index), self.dim), dtype=np.float32)
        for s in np.unique(which):
            sel = which == s
            out[sel] = self.shards[s][index[sel] - self.offsets[s]]
            if release is None or release:
                release_pages(self.shards[s])
        return out

    def subset(self, index: np.ndarray) -> PreparedGallery:
        """The gallery of rows ``index`` (gathered; the reduced copy too where it would still be kept)."""
        keep = self.scan is not None and len(index) * self.dim >= REDUCED_MIN_VALUES
        return PreparedGallery([self.rows(index)], np.zeros(1, np.int64), len(index), self.dim, self.precision,
                               self.scan[index] if keep else None, self.max_norm, self.max_scan_norm, self.max_delta)


def prepare_gallery(gallery: np.ndarray | Sequence[np.ndarray] | PreparedGallery, precision: str = "auto",
                    keep_scan: bool = True, release: bool | None = None,
                    block_values: int = 1 << 20) -> PreparedGallery:
    """Measure the gallery's norms for the error bound and (``keep_scan``) keep a reduced copy of it.

    ``precision``: the copy's (``copy_precision``; ``fp32``: none; under ``auto``, fp32 too where a row
    is too long for fp16). ``gallery``: one (n, d) matrix or a list of shards (memory maps stay mapped:
    read in blocks of ``block_values`` values, their pages released after each unless ``release`` is
    False). A row with a NaN or infinite value is a ``DataError`` naming it.
    Example: ``prepare_gallery(vectors, "fp16").scan.dtype == np.float16``.
    """
    if isinstance(gallery, PreparedGallery):
        return gallery
    shards = [gallery] if isinstance(gallery, np.ndarray) else list(gallery)
    dims = {s.shape[1] for s in shards if s.ndim == 2 and len(s)}
    if len(dims) > 1:
        raise DataError(f"gallery shards have different dimensions {sorted(dims)}: embed them with one encoder")
    dim = dims.pop() if dims else (shards[0].shape[1] if shards and shards[0].ndim == 2 else 0)
    lengths = [len(s) for s in shards]
    total, offsets = int(sum(lengths)), np.cumsum([0] + lengths[:-1]).astype(np.int64)
    requested, precision = precision, copy_precision(precision, total * dim)
    reduced = precision != "fp32"
    scan = np.empty((total, dim), dtype=np.float16 if precision == "fp16" else np.int16) \
        if reduced and keep_scan else None
    max_norm = max_scan = max_delta = 0.0
    block = max(1, block_values // max(1, dim))
    for shard, offset in zip(shards, offsets):
        for start in range(0, len(shard), block):
            rows = shard[start:start + block]
            g = np.asarray(rows, dtype=np.float32)
            norms = np.linalg.norm(g, axis=1)
            if not np.isfinite(norms).all():
                bad = int(offset + start + np.flatnonzero(~np.isfinite(norms))[0])
                raise DataError(f"gallery row {bad} has a NaN or infinite value: re-embed that image")
            max_norm = max(max_norm, float(norms.max(initial=0)))
            if precision == "fp16" and max_norm > FP16_MAX_NORM:
                if requested == "fp16":
                    raise DataError(f"exact index: precision 'fp16' needs gallery rows no longer than "
                                    f"{FP16_MAX_NORM:g}, got {max_norm:.4g}: normalise them or use fp32")
                return prepare_gallery(shards, "fp32", keep_scan, release, block_values)
            if reduced:
                stored = _to_copy(g, precision)
                gr = _decode(stored.view(_BITS[precision]), precision)
                max_scan = max(max_scan, float(np.linalg.norm(gr, axis=1).max(initial=0)))
                max_delta = max(max_delta, float(np.linalg.norm(gr - g, axis=1).max(initial=0)))
                if scan is not None:
                    scan[offset + start:offset + start + len(g)] = stored
            if release is None or release:
                release_pages(rows)
    return PreparedGallery(shards, offsets, total, dim, precision, scan, max_norm,
                           max_scan if reduced else max_norm, max_delta)


def _bound(queries: np.ndarray, gal: PreparedGallery, precision: str) -> tuple[np.ndarray, float]:
    """Per query A (float64) and the relative B of a certified scan's bound ``|a - q.g| <= A + B|a|``."""
    d = max(1, gal.dim)
    gamma = d * _U32 / (1 - d * _U32)
    q64 = queries.astype(np.float64)
    qn = np.linalg.norm(q64, axis=1)
    u = _U[precision]
    if precision != "fp32":
        dq = np.linalg.norm(_decode(_to_copy(queries, precision).view(_BITS[precision]), precision) - q64, axis=1)
        a = qn * gal.max_delta + dq * gal.max_scan_norm + (gamma + 2 * _U32) * (1 + u) * qn * gal.max_scan_norm
    else:
        a = (gamma + 2 * _U32) * qn * gal.max_norm
    return a * _SAFETY + _TINY[precision], u / (1 - u) * _SAFETY


def _threshold(t: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """Lowest scan score that could still belong to the top k when ``t`` bounds the k-th best scan score
    from below: ``lo = t - A - B|t|`` bounds the k-th true score, and a row qualifies when
    ``x + A + B|x| >= lo``. float32, rounded down; ``A = B = 0`` gives ``t`` itself."""
    t = t.astype(np.float64)
    with np.errstate(invalid="ignore"):  # -inf t: replaced below
        x = t - a - b * np.abs(t) - a
        thr = np.where(x >= 0, x / (1 + b), x / (1 - b))
    thr = np.where(np.isfinite(t), thr, t)  # fewer than k groups seen yet: keep everything
    thr32 = thr.astype(np.float32)
    return np.where(thr32.astype(np.float64) > thr, np.nextafter(thr32, np.float32(-np.inf)), thr32)


def _segments(gal: PreparedGallery, block: int, use_copy: bool) -> list[tuple[int, int, int]]:
    """(shard, start row, width) of each scanned block (shard -1: the reduced copy); widths are multiples
    of GROUP except a block's remainder, scanned as its own narrow block."""
    parts = [(-1, gal.total)] if use_copy else list(enumerate(len(s) for s in gal.shards))
    out = []
    for shard, length in parts:
        for start in range(0, length, block):
            width = min(block, length - start)
            main = width // GROUP * GROUP
            out += [(shard, start, main)] if main else []
            if width > main:
                out.append((shard, start + main, width - main))
    return out


def _fp32_scores(queries: np.ndarray, rows: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``queries @ rows.T`` in fp32 through numpy's BLAS; up to ``FEW_QUERIES`` queries as matrix-vector
    products, one call each (faster than a matrix product for one row, bench/results/search-epyc.md)."""
    out = np.empty((len(queries), len(rows)), dtype=np.float32) if out is None else out
    if len(queries) > FEW_QUERIES:
        return np.matmul(queries, rows.T, out=out)
    for i, query in enumerate(queries):
        np.dot(rows, query, out=out[i])
    return out


class _Products:
    """Scan scores of one query batch against gallery blocks, written into a numpy buffer: fp32 through
    numpy (``_fp32_scores``); bf16 / fp16 through torch (the copy's or the block's rounded rows), summed in fp32."""

    def __init__(self, queries: np.ndarray, gal: PreparedGallery, precision: str, use_copy: bool) -> None:
        self.gal, self.precision, self.queries = gal, precision, queries
        if precision == "fp32":
            return
        import torch

        self.torch = torch
        self.q = _torch(_to_copy(queries, precision))
        self.copy = _torch(gal.scan) if use_copy else None
        self.diag = None
        self.native = precision == "bf16" and cpu_info().native_bf16
        if len(queries) == 1 and self.native:
            dim = queries.shape[1]
            self.diag = torch.zeros(DIAG_ROWS, DIAG_ROWS * dim, dtype=torch.bfloat16)
            for i in range(DIAG_ROWS):
                self.diag[i, i * dim:(i + 1) * dim] = self.q[0]

    def __call__(self, shard: int, start: int, width: int, out: np.ndarray) -> np.ndarray | None:
        """Fill ``out`` (batch, width); returns the fp32 rows read (to release their pages), if any."""
        rows = None if shard < 0 else self.gal.shards[shard][start:start + width]
        if self.precision == "fp32":
            _fp32_scores(self.queries, np.asarray(rows, dtype=np.float32), out)
            return rows
        torch = self.torch
        tile = self.copy[start:start + width] if rows is None else \
            _torch(_to_copy(np.asarray(rows, dtype=np.float32), self.precision))
        scores = _torch(out)
        old = torch._C._get_cpu_allow_fp16_reduced_precision_reduction()
        torch._C._set_cpu_allow_fp16_reduced_precision_reduction(False)  # the bound assumes fp32 sums
        try:
            with torch.inference_mode():
                if self.diag is not None and width % DIAG_ROWS == 0:
                    # one bf16 query as DIAG_ROWS block-diagonal copies against the block viewed as rows
                    # of DIAG_ROWS gallery rows: a matrix product (exact zeros add no rounding)
                    part = torch.empty(DIAG_ROWS, width // DIAG_ROWS, dtype=torch.bfloat16)
                    torch.matmul(self.diag, tile.reshape(width // DIAG_ROWS, -1).T, out=part)
                    scores.view(width // DIAG_ROWS, DIAG_ROWS).copy_(part.T)
                elif len(self.q) <= FEW_QUERIES and not self.native:
                    for i in range(len(self.q)):  # matrix-vector products: the block is read at memory speed
                        torch.mv(tile, self.q[i], out=scores[i])
                else:
                    torch.matmul(self.q, tile.T, out=scores)
        finally:
            torch._C._set_cpu_allow_fp16_reduced_precision_reduction(old)
        return rows


def _scan(queries: np.ndarray, gal: PreparedGallery, k: int, precision: str, certify: bool,
          max_groups: int | None, query_batch: int, gallery_block: int, release: bool | None,
          allowed: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One pass over the gallery for ``queries``: (scores, rows, failed), ``failed`` marking the queries
    the bound could not narrow to ``max_groups`` kept groups (their rows are garbage). ``allowed``: a
    dense mask, the other rows scored -inf."""
    n_q = len(queries)
    out_s, out_i = np.zeros((n_q, k), np.float32), np.zeros((n_q, k), np.int64)
    failed = np.zeros(n_q, dtype=bool)
    bound_a, bound_b = _bound(queries, gal, precision) if certify else (np.zeros(n_q), 0.0)
    use_copy = gal.scan is not None and gal.precision == precision
    segments = _segments(gal, gallery_block, use_copy)
    store = np.float32 if precision == "fp32" else np.float16 if precision == "fp16" else np.int16
    buffer = np.empty(min(n_q, query_batch) * max((w for *_, w in segments), default=1), dtype=store)
    for qs in range(0, n_q, query_batch):
        batch = queries[qs:qs + query_batch]
        rq, a_b = len(batch), bound_a[qs:qs + query_batch]
        product = _Products(batch, gal, precision, use_copy)
        best = np.full((rq, k), -np.inf, dtype=np.float32)  # the k best group maxima: k distinct rows' scores
        bad = np.zeros(rq, dtype=bool)
        counts = np.zeros(rq, dtype=np.int64)
        pool: list[tuple] = []
        for shard, start, width in segments:
            base = start if shard < 0 else int(gal.offsets[shard]) + start
            scores = buffer[:rq * width].reshape(rq, width)
            rows = product(shard, start, width, scores)
            bits = scores.view(_BITS[precision])
            if allowed is not None:
                bits[:, np.flatnonzero(~allowed[base:base + width])] = _NEG_INF[precision]
            lane = GROUP if width % GROUP == 0 else 1
            groups = width // lane
            grid = bits.reshape(rq, lane, groups)
            # as integers, non-negative floats keep their order and beat every negative one: the max is
            # the group's maximum, or for an all-negative group its minimum (a score of the group either way)
            lower = _decode(grid.max(axis=1), precision)
            merged = np.concatenate([best, lower], axis=1)
            best = np.partition(merged, merged.shape[1] - k, axis=1)[:, -k:]
            thr = _threshold(best.min(axis=1), a_b, bound_b)
            # upper bounds of the maxima: an all-negative group's is below 0, so below any positive threshold
            upper = lower if thr.min() > 0 else np.maximum(lower, 0)
            qi, gj = np.divmod(np.flatnonzero(upper >= thr[:, None]), groups)
            if max_groups is not None and len(qi):
                counts += np.bincount(qi, minlength=rq)
                bad |= counts > max_groups
                qi, gj = qi[~bad[qi]], gj[~bad[qi]]
            if len(qi):  # kept: the group's scores (bits), its first row and column stride, its max or min
                pool.append((qi, grid[qi, :, gj], base + gj, groups, lower[qi, gj]))
            if rows is not None and (release is None or release):
                release_pages(rows)
        s, i, done = _finish(batch, gal, k, precision, certify, _threshold(best.min(axis=1), a_b, bound_b),
                             pool, bad, allowed, release)
        out_s[qs:qs + rq], out_i[qs:qs + rq] = s, i
        failed[qs:qs + rq] = ~done  # failed, or (defensive) short of k candidates: redone
    return out_s, out_i, failed


def _finish(queries: np.ndarray, gal: PreparedGallery, k: int, precision: str, certify: bool, thr: np.ndarray,
            pool: list[tuple], bad: np.ndarray, allowed: np.ndarray | None,
            release: bool | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The best k of one query batch from its kept groups (rows reaching the final threshold ``thr``,
    re-scored when ``certify``), and which queries got their k."""
    rq = len(queries)
    out_s, out_i = np.zeros((rq, k), np.float32), np.zeros((rq, k), np.int64)
    parts = []
    for qi, vals, first, groups, low in pool:
        live = (np.maximum(low, 0) >= thr[qi]) & ~bad[qi]
        qi, vals, first = qi[live], _decode(vals[live], precision), first[live]
        p, lane = np.nonzero(vals >= thr[qi][:, None])
        parts.append((qi[p], first[p] + lane * groups, vals[p, lane]))  # the strided group layout
    if not parts:
        return out_s, out_i, np.zeros(rq, dtype=bool)
    cq, rows, scores = (np.concatenate(x) for x in zip(*parts))
    if allowed is not None:
        keep = allowed[rows]
        cq, rows, scores = cq[keep], rows[keep], scores[keep]
    if certify:
        scores = _rescore(queries, gal, cq, rows, release)
    done, pick = _select(cq, rows, scores, rq, k)
    out_s[done], out_i[done] = scores[pick], rows[pick]
    answered = np.zeros(rq, dtype=bool)
    answered[done] = True
    return out_s, out_i, answered & ~bad


def _rescore(queries: np.ndarray, gal: PreparedGallery, cq: np.ndarray, rows: np.ndarray,
             release: bool | None = None) -> np.ndarray:
    """float32 of the float64 dot product of each (query, row) pair, computed alike for every pair
    (equal rows give equal scores)."""
    scores = np.empty(len(rows), dtype=np.float32)
    order = np.argsort(rows, kind="stable")  # gallery order: neighbouring rows share pages and cache lines
    rows, cq = rows[order], cq[order]
    step = max(1, RESCORE_BYTES // (4 * max(1, gal.dim)))
    for s in range(0, len(rows), step):
        v = gal.rows(rows[s:s + step], release)
        scores[order[s:s + step]] = np.einsum("ij,ij->i", v, queries[cq[s:s + step]], dtype=np.float64,
                                              casting="safe")
    return scores


def _select(cq: np.ndarray, rows: np.ndarray, scores: np.ndarray, n_q: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The queries with at least k candidates and the positions of their best k (score descending,
    equal scores the higher row first)."""
    order = np.lexsort((-rows, -scores, cq))
    per = np.bincount(cq, minlength=n_q)
    first = np.cumsum(per) - per
    done = np.nonzero(per >= k)[0]
    return done, order[first[done][:, None] + np.arange(k)[None, :]]


def _direct(queries: np.ndarray, gal: PreparedGallery, k: int) -> tuple[np.ndarray, np.ndarray]:
    """A search small enough to select from its whole fp32 score matrix."""
    gallery = np.concatenate(gal.shards) if len(gal.shards) > 1 else gal.shards[0]
    scores = _fp32_scores(queries, np.asarray(gallery, dtype=np.float32))
    n = scores.shape[1]
    if scores.size <= SORT_SCORES:  # one stable sort of the reversed columns: ties keep the higher row first
        rows = n - 1 - np.argsort(-scores[:, ::-1], axis=1, kind="stable")[:, :k]
        return scores[np.arange(len(rows))[:, None], rows], rows
    kth = np.partition(scores, n - k, axis=1)[:, n - k:n - k + 1]
    cq, rows = np.nonzero(scores >= kth)
    vals = scores[cq, rows]
    if len(rows) == k * len(queries):  # no tie at the k-th place: each query's k rows, ascending; stably
        # sorted reversed, equal scores keep the higher row first
        pick = k - 1 - np.argsort(-vals.reshape(-1, k)[:, ::-1], axis=1, kind="stable") + \
            np.arange(0, len(rows), k)[:, None]
    else:
        _, pick = _select(cq, rows, vals, len(queries), k)
    return vals[pick], rows[pick]


def exact_search(queries: np.ndarray, gallery: np.ndarray | Sequence[np.ndarray] | PreparedGallery, k: int,
                 query_batch: int | None = None, gallery_block: int | None = None,
                 release: bool | None = None, precision: Precision = "auto",
                 max_candidates: int | None = None, stats: dict | None = None,
                 direct_scores: int | None = None, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Top-k inner products of ``queries`` against ``gallery`` (a matrix, a list of shards, or
    ``prepare_gallery``'s result).

    Args: ``k`` (clipped to the rows searched); ``query_batch`` / ``gallery_block``: tile sizes;
    ``release`` (default on): hand back the pages of memory-mapped blocks after use; ``precision``:
    ``auto`` | ``bf16`` | ``fp16`` | ``fp32`` (``resolve_precision``); ``max_candidates``: groups of
    ``GROUP`` rows a query may keep before it falls back; ``stats``: a dict receiving the precision used,
    how many queries fell back (``fallback_fp32``, ``fallback_alone``) and how a mask applied (``mask``);
    ``direct_scores``: searches of at most this many (query, row) pairs select from the whole score
    matrix (default ``DIRECT_SCORES``; 0: never); ``mask``: None or one boolean per gallery row, True
    where the row may be returned.
    Returns (scores, rows), each (n_queries, min(k, allowed rows)), best first, equal scores the higher
    row first; rows count across the shards in order. Example::

        scores, rows = exact_search(text_vectors, image_vectors, 10)
    """
    queries = np.asarray(queries, dtype=np.float32)
    if queries.ndim == 1:
        queries = queries[None, :]
    gal = gallery if isinstance(gallery, PreparedGallery) else prepare_gallery(
        gallery, "fp32" if precision == "auto" else precision, keep_scan=False, release=release)
    if gal.total and gal.dim != queries.shape[1]:
        raise ValueError(f"queries have {queries.shape[1]} dimensions but the gallery has {gal.dim}: "
                         "were they embedded by the same encoder?")
    allowed = check_mask(mask, gal.total)
    k = min(k, gal.total if allowed is None else int(np.count_nonzero(allowed)))
    if k == 0 or len(queries) == 0:
        return no_results(len(queries), k)
    if not np.isfinite(queries).all():
        raise DataError("a query vector has a NaN or infinite value: check the encoder's input")
    if allowed is not None and (allowed.all() or gal.total <= DIRECT_ROWS
                                or np.count_nonzero(allowed) * GATHER_FRACTION <= gal.total):
        options = dict(query_batch=query_batch, gallery_block=gallery_block, release=release, precision=precision,
                       max_candidates=max_candidates, stats=stats, direct_scores=direct_scores)
        if allowed.all():
            return exact_search(queries, gal, k, **options)
        index = np.flatnonzero(allowed)
        scores, rows = exact_search(queries, gal.subset(index), k, **options)
        if stats is not None:
            stats["mask"] = "gathered"
        return scores, index[rows]
    scan = resolve_precision(precision, len(queries), gal.copy)
    certify = scan != "fp32"
    if scan not in ("fp32", gal.precision):  # norms of another rounding: measured, no copy kept
        gal = prepare_gallery(gal.shards, scan, keep_scan=False, release=release)
    if scan == "fp16" and max(1, gal.max_scan_norm) * float(np.linalg.norm(queries, axis=1).max()) > 2.0 ** 15:
        scan = "fp32"  # fp16 would overflow
    info = {"precision": scan, "fallback_fp32": 0, "fallback_alone": 0, "mask": None if allowed is None else "scores"}
    if stats is not None:
        stats.update(info)
    if not certify and allowed is None and gal.total <= DIRECT_ROWS and \
            len(queries) * gal.total <= (DIRECT_SCORES if direct_scores is None else direct_scores):
        return _direct(queries, gal, k)
    query_batch = query_batch or DEFAULT_QUERY_BATCH
    block = max(1, gallery_block or DEFAULT_GALLERY_BLOCK)
    # fewer queries than a batch scan proportionally longer blocks (the same score-tile size, fewer calls);
    # fp32 blocks of memory-mapped rows stay within MAX_BLOCK_BYTES, the in-memory copy is not limited
    wide = query_batch * block // min(len(queries), query_batch)
    use_copy = gal.scan is not None and gal.precision == scan
    block = max(block, wide if use_copy else min(wide, MAX_BLOCK_BYTES // (4 * max(1, gal.dim))))
    max_groups = DEFAULT_MAX_CANDIDATES if max_candidates is None else max_candidates
    scores, rows, failed = _scan(queries, gal, k, scan, certify, max_groups, query_batch, block, release, allowed)
    if scan != "fp32" and failed.any():
        info["fallback_fp32"] = int(failed.sum())
        redo = np.flatnonzero(failed)
        scores[redo], rows[redo], failed[redo] = _scan(queries[redo], gal, k, "fp32", True, max_groups,
                                                       query_batch, block, release, allowed)
    if failed.any():  # still uncertified (bulk ties): alone, no cap, so memory stays one query's pool
        info["fallback_alone"] = int(failed.sum())
        for q in np.flatnonzero(failed):
            s, r, _ = _scan(queries[q:q + 1], gal, k, "fp32", certify, None, 1, block, release, allowed)
            scores[q], rows[q] = s[0], r[0]
    if stats is not None:
        stats.update(info)
    return scores, rows


class ExactOptions(Options):
    """Options of ``exact`` (None: the tuned defaults)."""

    query_batch: int | None = Field(None, ge=1)
    gallery_block: int | None = Field(None, ge=1)
    release_pages: bool | None = None
    precision: Precision = "auto"


@INDEXES.register("exact", "exact cosine search (fp32, or a certified bf16/fp16 scan re-scored exactly); "
                  "precision, query_batch, gallery_block", options=ExactOptions, argument=None)
class ExactIndex(VectorIndex):
    """Exact search over one matrix or a list of (memory-mapped) shards.

    ``precision``: ``auto`` (``copy_precision`` / ``resolve_precision``) | ``bf16`` | ``fp16`` | ``fp32``;
    the results agree to fp32 rounding, only the speed differs. ``query_batch`` / ``gallery_block``:
    tile sizes; ``release_pages``: hand back a memory-mapped block's pages after it is scanned (default
    on). ``build`` keeps the reduced copy (2 bytes per value) beside the fp32 rows, which are not copied.
    Example: ``index = ExactIndex(precision="fp32"); index.build(vectors); index.search(q, 10)``.
    """

    name = "exact"

    def __init__(self, query_batch: int | None = None, gallery_block: int | None = None,
                 release_pages: bool | None = None, precision: Precision = "auto") -> None:
        self.query_batch = query_batch
        self.gallery_block = gallery_block
        self.release_pages = release_pages
        resolve_precision(precision)  # a wrong name fails here, before any vector is read
        self.precision = precision
        self._gallery: PreparedGallery | None = None
        self.last_stats: dict = {}

    def build(self, vectors: np.ndarray | Sequence[np.ndarray]) -> None:
        self._gallery = prepare_gallery(vectors, self.precision, release=self.release_pages)

    @property
    def size(self) -> int:
        return 0 if self._gallery is None else self._gallery.total

    def search(self, queries: np.ndarray, k: int, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        gallery = self._gallery if self._gallery is not None else prepare_gallery([], self.precision)
        self.last_stats = {}
        return exact_search(queries, gallery, k, self.query_batch, self.gallery_block, self.release_pages,
                            self.precision, stats=self.last_stats, mask=mask)

    def describe(self) -> dict:
        copy = self._gallery.copy if self._gallery is not None else resolve_precision(self.precision) \
            if self.precision != "auto" else "fp32"

        def scan(n: int) -> str:
            return resolve_precision(self.precision, n, copy)

        return {"name": self.name, "size": self.size, "query_batch": self.query_batch or DEFAULT_QUERY_BATCH,
                "gallery_block": self.gallery_block or DEFAULT_GALLERY_BLOCK, "precision": self.precision,
                "copy": copy, "scan": {"1 query": scan(1), "batch": scan(DEFAULT_QUERY_BATCH)}}
