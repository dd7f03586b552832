"""Exact cosine search: a fast scan in bf16, fp16 or fp32, certified by an error bound, re-scored exactly.

How a search runs (``exact_search``):

1. **Scan.** Query batches are multiplied with gallery blocks in the *scan precision*
   (``resolve_precision``): bf16 through torch's oneDNN matmul (AMX / AVX-512-BF16 tiles) where the CPU
   has native bf16; elsewhere fp32 for a batch (compute-bound; through numpy's OpenBLAS on non-Intel
   CPUs, where torch's MKL runs at half speed: ``fp32_gemm``) and, for one or two queries
   (memory-bound), matrix-vector products over an fp16 copy (half the bytes; ``_few_exact``).
   The gallery is kept once in bf16 (or fp16) beside the fp32 rows (``prepare_gallery``); a memory-mapped
   gallery stays memory-mapped and is read block by block, never gathered into one array. A single
   bf16 query is scanned as a block-diagonal matrix product (``DIAG_ROWS`` copies of it against the
   block viewed as rows of ``DIAG_ROWS`` gallery rows), not a matrix-vector one, which oneDNN runs
   far below AMX speed. fp32 products run at full fp32 precision whatever torch's matmul setting.
2. **Hierarchical selection.** A full top-k over the score matrix costs as much as the bf16 product
   itself, so each block's columns are split into strided groups of ``GROUP`` and only the group
   maxima are reduced (one cache-resident pass, over the scores' bits as integers). 8k super-groups
   (group index mod 8k) keep running maxima whose k-th largest is a lower bound of ``t_k``, the k-th
   best scan score, without a top-k over the scores; only groups whose maximum reaches the threshold
   (below) are kept, with their scan scores. The first block is wider, so the bound is tight early.
   At the end the k-th largest kept group maximum, nearly ``t_k``, prunes the kept rows.
3. **Certification.** With an error bound ``e(a) = A + B|a|`` on a scan score ``a`` (derivation
   below), the k-th best true score is at least ``lo = t_k - A - B|t_k|`` where ``t_k`` is the k-th
   best scan score (any lower bound of ``t_k`` may stand in for it, giving a lower ``lo``). Any row
   whose scan score could still reach ``lo`` (``a + A + B|a| >= lo``) is a candidate; every other
   row is certainly outside the top-k.
4. **Re-score.** Candidates are re-scored from the fp32 rows with float64 sums; the score of a pair is
   ``float32(q . g)`` (the dot product correctly rounded up to a 1e-14 sum error), and the top-k is
   ordered by that score, equal scores the **higher gallery row first** (the GeoText-1652 / X-VLM
   evaluation order: argsort, then reversed). Every precision gives this same answer.
5. **Fallback.** A query whose candidates exceed ``max_candidates`` groups (the bound cannot certify
   its k-th place: near-ties in bulk, duplicate or zero rows, a zero query) is scanned again in fp32,
   whose bound (about d u32 instead of u) is far tighter; if even that cannot narrow it, it is
   scanned alone with no cap. ``stats`` reports how many queries fell back.

Error bound (u = 2^-8, the unit roundoff of bf16 (8 significant bits, round to nearest even), or
2^-11 for fp16; u32 = 2^-24; x^ = bf16(x); dq = q^ - q, dg = g^ - g, both exact in fp32 by Sterbenz's
lemma; fp16's subnormals are exact in fp32 too, so the measured norms below cover them):

* input rounding: ``q^.g^ - q.g = q.dg + dq.g^``, so by Cauchy-Schwarz
  ``|q^.g^ - q.g| <= |q| |dg| + |dq| |g^|`` (the norms are measured, not assumed: |dg| ~ 0.4 u |g|);
* accumulation: oneDNN multiplies bf16 pairs exactly in fp32 and sums in fp32 (torch's fp16
  matrix-vector product likewise, with reduced-precision fp16 sums switched off), so the computed sum
  ``p`` has ``|p - q^.g^| <= gamma_d |q^| |g^|`` with ``gamma_d = d u32 / (1 - d u32)`` (any order);
* output rounding: the product is stored in bf16, ``a = bf16(p)``, so ``|a - p| <= u/(1-u) |a|``
  (fp16 adds 2^-24 absolute for outputs below its normal range; rows longer than 2^8 keep no fp16
  copy, so nothing overflows);
* final rounding: scores are compared as float32, and ``fl32(x) >= fl32(y)`` only implies
  ``x >= y - 2 u32 |y|``: the window widens by ``2 u32 |q| max|g|``.

Hence ``A = |q| max|dg| + |dq| max|g^| + (gamma_d + 2 u32) (1 + u) |q| max|g^|`` and ``B = u/(1-u)``,
inflated by 2^-10 relative for the float64 arithmetic of the threshold itself (denormal flushing by
AMX moves a product by < 2^-126, far inside that). The fp32 scan has ``dq = dg = 0`` and ``B = 0``.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import math
import mmap
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import torch
from pydantic import Field

from ..errors import DataError
from ..registry import Options
from .base import INDEXES, VectorIndex

Precision = Literal["auto", "bf16", "fp16", "fp32"]
PRECISIONS = ("auto", "bf16", "fp16", "fp32")

# A (query batch x gallery block) score tile of a few MB stays in the L2/L3 cache while its group
# maxima are taken; bigger blocks only spill to memory.
DEFAULT_QUERY_BATCH = 512
DEFAULT_GALLERY_BLOCK = 8192
# Columns per group of the hierarchical selection: a block's maxima are 1/GROUP of its scores.
GROUP = 32
# The first block of a bf16 scan is this many blocks wide: the bound it sets early decides how many
# groups the later blocks keep (about k (1 + ln(n / first block)) per query).
FIRST_BLOCK_SCALE = 4
# Up to this many queries, a CPU without native bf16 scans the fp16 copy (matrix-vector products, bound by
# memory bandwidth: half the bytes of fp32); more queries are a compute-bound fp32 matrix product.
FEW_QUERIES = 2
# The fp16 copy is kept only for galleries whose rows are at most this long (fp16 overflows at 65504).
FP16_MAX_NORM = 2.0 ** 8
# A single bf16 query is scanned as DIAG_ROWS block-diagonal copies (a matrix product, not a matrix-vector one).
DIAG_ROWS = 8
# Super-groups per k of the running lower bound on t_k (the k-th best of their maxima); more = a
# tighter bound (fewer kept groups), each refresh a top-k over this many values per query.
SUPER_GROUPS_PER_K = 8
# Groups a query may keep before the bound is declared unable to certify it (then: fp32 scan).
DEFAULT_MAX_CANDIDATES = 256
# Up to this many multiply-adds every pair is simply scored exactly (float64 sums), with no scan.
SMALL_MACS = 1 << 20
# A gallery of at most this many rows is scored whole in fp32 (one matrix product), and only the
# candidates the fp32 error bound cannot rule out are re-scored: the scan's grouping costs more there.
DENSE_ROWS = 8192
# Bytes of gathered fp32 rows re-scored per chunk: they stay in the cache while they are summed (2 MB:
# 10.8 ms for 30,000 pairs at d = 256, vs 15.7 ms in chunks of 64 MB; EPYC Zen 3).
RESCORE_BYTES = 2 << 20
# Below this many multiply-adds a search runs on one thread: waking a thread pool costs more than the
# work (and far more when other jobs preempt the pool's threads, as on a shared machine).
SINGLE_THREAD_MACS = 1 << 24
# Fewer queries than a batch get proportionally longer blocks (same score-tile size, fewer calls),
# up to this many bytes of fp32 gallery per block (the resident bound of a memory-mapped search).
MAX_BLOCK_BYTES = 64 << 20

_U = {"bf16": 2.0 ** -8, "fp16": 2.0 ** -11, "fp32": 0.0}  # unit roundoff of the scan's input and output rounding
# absolute error of storing one output below the normal range (bf16: fp32's range, far below any score)
_TINY = {"bf16": 2.0 ** -100, "fp16": 2.0 ** -24, "fp32": 2.0 ** -100}
_U32 = 2.0 ** -24
_SAFETY = 1 + 2.0 ** -10
_SCAN_DTYPE = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}


def topk_rows(scores: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Best-first top-k of each row."""
    k = min(k, scores.shape[1])
    return torch.topk(scores, k, dim=1, largest=True, sorted=True)


@functools.lru_cache(maxsize=1)
def cpu_features() -> dict:
    """What the CPU offers for the scan: its vendor, torch's capability level, the relevant
    /proc/cpuinfo flags, whether bf16 is native (AMX or AVX-512-BF16, used through oneDNN) and which
    library multiplies fp32 (``fp32_gemm``).

    Example: ``cpu_features()["native_bf16"]`` is True on a Sapphire Rapids Xeon."""
    flags: set[str] = set()
    vendor = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("vendor_id") and not vendor:
                vendor = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    wanted = ("avx2", "f16c", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "amx_int8", "avx512_fp16")
    present = sorted(f for f in wanted if f in flags)
    native = bool({"amx_bf16", "avx512_bf16"} & flags) and torch.backends.mkldnn.is_available()
    return {"vendor": vendor, "capability": torch.backends.cpu.get_cpu_capability(), "flags": present,
            "native_bf16": native, "fp32_gemm": fp32_gemm(vendor)}


def fp32_gemm(vendor: str | None = None) -> str:
    """Which library multiplies fp32 matrices for the scan: ``torch`` (MKL) on Intel CPUs, ``numpy``
    (its OpenBLAS) elsewhere, because MKL runs generic AVX2 code on AMD CPUs at half OpenBLAS's speed
    (EPYC Zen 3, 1,000 x 256 x 51,355: 344 ms vs 162 ms, bench/results/attempts-speed.md)."""
    if vendor is None:
        vendor = cpu_features()["vendor"]
    return "torch" if vendor in ("GenuineIntel", "") else "numpy"


def copy_precision() -> str:
    """The precision of the reduced copy an ``auto`` gallery keeps: ``bf16`` where the CPU has native bf16
    (it scans every batch), else ``fp16`` (exactly converted by F16C; it scans only few-query batches)."""
    return "bf16" if cpu_features()["native_bf16"] else "fp16"


def resolve_precision(precision: str, n_queries: int | None = None) -> str:
    """The scan precision: ``auto`` -> ``bf16`` where the CPU has native bf16; elsewhere ``fp16`` for a
    batch of at most ``FEW_QUERIES`` queries (``n_queries``; memory-bound, half the bytes of fp32) and
    ``fp32`` for more (compute-bound: emulated bf16/fp16 products run 5-10x slower than fp32 there).
    ``bf16`` / ``fp16`` / ``fp32`` as given.

    Example: ``resolve_precision("fp32") == "fp32"``."""
    if precision not in PRECISIONS:
        raise DataError(f"exact index: precision {precision!r} is not one of {', '.join(PRECISIONS)}; "
                        "pick one (auto uses bf16 where the CPU has native bf16)")
    if precision == "auto":
        if cpu_features()["native_bf16"]:
            return "bf16"
        return "fp16" if n_queries is not None and n_queries <= FEW_QUERIES else "fp32"
    return precision


def _as_tensor(block: np.ndarray) -> torch.Tensor:
    """A float32 tensor over ``block`` without a copy when it already is contiguous float32 (memory maps too)."""
    block = np.ascontiguousarray(block, dtype=np.float32)
    with warnings.catch_warnings():  # read-only memory maps: we never write to them
        warnings.simplefilter("ignore", UserWarning)
        return torch.from_numpy(block)


_PAGE = mmap.PAGESIZE
try:
    _libc = ctypes.CDLL(None, use_errno=True)
    _madvise = _libc.madvise
    _madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
except (OSError, AttributeError):  # not Linux/glibc: pages are simply left to the kernel
    _madvise = None
_MADV_DONTNEED = getattr(mmap, "MADV_DONTNEED", 4)


def release_pages(block: np.ndarray) -> None:
    """Drop the resident pages of a read-only memory-mapped block (they re-fault from the page cache)."""
    if _madvise is None or not isinstance(block, np.memmap) or block.flags.writeable:
        return
    start = block.ctypes.data
    end = start + block.nbytes
    first = -(-start // _PAGE) * _PAGE          # whole pages inside the block only
    last = end // _PAGE * _PAGE
    if last > first:
        _madvise(first, last - first, _MADV_DONTNEED)


@contextlib.contextmanager
def _threads(n: int | None):
    """Run the block with ``n`` torch threads (process-wide while it runs), then restore the count."""
    old = torch.get_num_threads()
    if not n or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


@contextlib.contextmanager
def _fp32_matmul():
    """fp32 products in full fp32 and fp16 products summed in fp32 (the bound assumes both), even where a
    caller allowed tf32/bf16 or reduced-precision fp16 sums."""
    old = torch.get_float32_matmul_precision()
    old16 = torch._C._get_cpu_allow_fp16_reduced_precision_reduction()
    torch.set_float32_matmul_precision("highest")
    torch._C._set_cpu_allow_fp16_reduced_precision_reduction(False)
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(old)
        torch._C._set_cpu_allow_fp16_reduced_precision_reduction(old16)


@dataclass
class PreparedGallery:
    """A gallery ready to scan: the fp32 shards (memory-mapped ones stay so), their row offsets, the
    reduced copy in ``precision`` (``scan``: bf16 or fp16; None = fp32 scans, or reduced blocks converted
    on the fly) and the norms the error bound needs (``max_norm`` = max |g|, ``max_scan_norm`` = max
    |r(g)|, ``max_delta`` = max |r(g) - g|, r the rounding to the copy's precision)."""

    shards: list[np.ndarray]
    offsets: np.ndarray
    total: int
    dim: int
    precision: str
    scan: torch.Tensor | None
    max_norm: float
    max_scan_norm: float
    max_delta: float

    @property
    def nbytes_scan(self) -> int:
        return 0 if self.scan is None else self.scan.numel() * self.scan.element_size()

    def rows(self, index: np.ndarray, release: bool | None = None) -> np.ndarray:
        """fp32 gallery rows by global index (across the shards), as one (len(index), dim) array.
        Reading scattered rows of a memory map faults in whole neighbourhoods of pages (the kernel's
        fault-around), so with ``release`` (default on) a memory-mapped shard's pages are handed back after."""
        if len(self.shards) == 1:
            out = np.take(self.shards[0], index, axis=0)
            if release is None or release:
                release_pages(self.shards[0])
            return np.asarray(out, dtype=np.float32)
        which = np.searchsorted(self.offsets, index, side="right") - 1
        out = np.empty((len(index), self.dim), dtype=np.float32)
        for s in np.unique(which):
            sel = which == s
            part = index[sel] - self.offsets[s]
            if len(part):
                out[sel] = self.shards[s][part]
                if release is None or release:
                    release_pages(self.shards[s])
        return out


def prepare_gallery(gallery: np.ndarray | Sequence[np.ndarray] | PreparedGallery, precision: str = "auto",
                    keep_scan: bool = True, release: bool | None = None,
                    block_values: int = 1 << 18) -> PreparedGallery:
    """Measure the gallery's norms for the error bound and (``keep_scan``) keep a reduced copy of it.

    ``precision``: the copy's, ``bf16`` | ``fp16`` | ``fp32`` (no copy) | ``auto`` (``copy_precision``:
    bf16 where the CPU has native bf16, else fp16; fp32 when a row is too long for fp16).
    ``gallery``: one (n, d) matrix or a list of shards (memory maps stay memory-mapped: they are read
    in blocks of ``block_values`` values, their pages released after each unless ``release`` is False).
    Returns a ``PreparedGallery``; one already prepared is returned as is.
    Example: ``prepare_gallery(vectors, "bf16").scan.dtype == torch.bfloat16``.
    """
    if isinstance(gallery, PreparedGallery):
        return gallery
    requested = precision
    precision = copy_precision() if precision == "auto" else resolve_precision(precision)
    shards = [gallery] if isinstance(gallery, np.ndarray) else list(gallery)
    dims = {s.shape[1] for s in shards if s.ndim == 2 and len(s)}
    if len(dims) > 1:
        raise DataError(f"gallery shards have different dimensions {sorted(dims)}: embed them with one encoder")
    dim = dims.pop() if dims else (shards[0].shape[1] if shards and shards[0].ndim == 2 else 0)
    lengths = [len(s) for s in shards]
    total = int(sum(lengths))
    offsets = np.cumsum([0] + lengths[:-1]).astype(np.int64)
    reduced = precision in ("bf16", "fp16")
    scan = torch.empty((total, dim), dtype=_SCAN_DTYPE[precision]) if reduced and keep_scan else None
    max_norm = max_scan = max_delta = 0.0
    block = max(1, block_values // max(1, dim))
    with torch.inference_mode():
        for shard, offset in zip(shards, offsets):
            for start in range(0, len(shard), block):
                rows = shard[start:start + block]
                g = _as_tensor(rows)
                # fp32 norms (relative error < d u32 = 1.5e-5 at d = 256, far inside the bound's 2^-10
                # safety factor); bf16(g) - g is exact in fp32 (Sterbenz: the two are within a factor 2)
                norms = torch.linalg.vector_norm(g, dim=1)
                if not torch.isfinite(norms).all():
                    bad = int(offset + start + torch.nonzero(~torch.isfinite(norms))[0, 0])
                    raise DataError(f"gallery row {bad} has a NaN or infinite value: re-embed that image")
                max_norm = max(max_norm, float(norms.max()))
                if precision == "fp16" and max_norm > FP16_MAX_NORM:
                    if requested == "fp16":
                        raise DataError(f"exact index: precision 'fp16' needs gallery rows no longer than "
                                        f"{FP16_MAX_NORM:g}, got {max_norm:.4g}: normalise them or use fp32")
                    return prepare_gallery(shards, "fp32", keep_scan, release, block_values)
                if reduced:
                    gb = g.to(_SCAN_DTYPE[precision])
                    gf = gb.float()
                    max_scan = max(max_scan, float(torch.linalg.vector_norm(gf, dim=1).max()))
                    max_delta = max(max_delta, float(torch.linalg.vector_norm(gf - g, dim=1).max()))
                    if scan is not None:
                        scan[offset + start:offset + start + len(gb)] = gb
                    del gb, gf
                del g
                if release is None or release:
                    release_pages(rows)
    if not reduced:
        max_scan = max_norm
    return PreparedGallery(shards, offsets, total, dim, precision, scan, max_norm, max_scan, max_delta)


def _bound(q64: torch.Tensor, qscan: torch.Tensor, gal: PreparedGallery, precision: str) -> tuple[torch.Tensor, float]:
    """Per-query A (float64) and the relative B of the scan error bound ``|a - q.g| <= A + B|a|``."""
    d = max(1, gal.dim)
    gamma = d * _U32 / (1 - d * _U32)
    qn = torch.linalg.vector_norm(q64, dim=1)
    u = _U[precision]
    if precision != "fp32":
        dq = torch.linalg.vector_norm(qscan.double() - q64, dim=1)
        a = qn * gal.max_delta + dq * gal.max_scan_norm + (gamma + 2 * _U32) * (1 + u) * qn * gal.max_scan_norm
    else:
        a = (gamma + 2 * _U32) * qn * gal.max_norm
    return a * _SAFETY + _TINY[precision], u / (1 - u) * _SAFETY


def _threshold(t: torch.Tensor, a: torch.Tensor, b: float) -> torch.Tensor:
    """Lowest scan score that could still belong to the top-k when the k-th best scan score is ``t``:
    ``lo = t - A - B|t|`` bounds the k-th true score from below, and a row qualifies when
    ``x + A + B|x| >= lo``. Returned as float32, rounded down. (In numpy: a handful of values, where each
    torch call's dispatch would cost more than the arithmetic.)"""
    t = t.numpy().astype(np.float64)
    a = a.numpy()
    with np.errstate(invalid="ignore"):  # -inf t: replaced below
        lo = t - a - b * np.abs(t)
        x = lo - a
        thr = np.where(x >= 0, x / (1 + b), x / (1 - b))
    thr = np.where(np.isfinite(t), thr, t)  # fewer than k groups seen yet: keep everything
    thr32 = thr.astype(np.float32)
    return torch.from_numpy(np.where(thr32.astype(np.float64) > thr, np.nextafter(thr32, np.float32(-np.inf)), thr32))


def _product(queries: torch.Tensor, tile: torch.Tensor, out: torch.Tensor) -> None:
    """``out = queries @ tile.T``; fp32 through numpy's BLAS where ``fp32_gemm`` says it is the faster."""
    if out.dtype == torch.float32 and fp32_gemm() == "numpy":
        np.matmul(queries.numpy(), tile.numpy().T, out=out.numpy())
    else:
        torch.matmul(queries, tile.T, out=out)


_INT_VIEW = {torch.bfloat16: torch.int16, torch.float16: torch.int16, torch.float32: torch.int32}


def _group_maxima(scores: torch.Tensor, grid: torch.Tensor, lane: int) -> torch.Tensor:
    """Per group, as float32, its maximum, or for an all-negative group its minimum: a score of the
    group either way, and with ``_upper`` an upper bound of its maximum. The max is taken over the
    scores' bits as integers, three times faster than a float max: integer order is float order for
    non-negative floats, and any non-negative score beats every negative one."""
    if lane == 1:
        return scores.float()
    return grid.view(_INT_VIEW[scores.dtype]).amax(1).view(scores.dtype).float()


def _upper(lower: torch.Tensor) -> torch.Tensor:
    """An upper bound of a group's maximum from ``_group_maxima``: an all-negative group's is below 0."""
    return torch.where(lower < 0, torch.zeros(()), lower)


def _segments(gal: PreparedGallery, block: int, use_scan: bool, first: int | None = None) -> list[tuple[int, int, int]]:
    """(shard, start row in shard, width) of each scanned block; widths are multiples of GROUP except a
    shard's (or the reduced copy's) last remainder, scanned as its own narrow block. The very first block
    may be wider (``first`` rows): the running bound it sets decides how much the next blocks keep."""
    parts = [(-1, gal.total)] if use_scan else [(i, len(s)) for i, s in enumerate(gal.shards)]
    out = []
    for shard, length in parts:
        start = 0
        while start < length:
            width = min(first if first and not out else block, length - start)
            start += width
            main = width // GROUP * GROUP
            if main:
                out.append((shard, start - width, main))
            if width > main:
                out.append((shard, start - width + main, width - main))
    return out


def _scan(queries: np.ndarray, gal: PreparedGallery, k: int, precision: str, max_groups: int | None,
          query_batch: int, gallery_block: int, release: bool | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One pass of the method over ``queries``; returns (scores, rows, failed) where ``failed`` marks
    queries the bound could not certify within ``max_groups`` kept groups (their rows are garbage)."""
    n_q, dim = queries.shape
    out_s = np.empty((n_q, k), dtype=np.float32)
    out_i = np.empty((n_q, k), dtype=np.int64)
    failed_all = np.zeros(n_q, dtype=bool)
    dtype = _SCAN_DTYPE[precision]
    q32 = _as_tensor(queries)
    q64 = q32.double()
    qscan = q32.to(dtype)
    bound_a, bound_b = _bound(q64, qscan, gal, precision)
    use_scan = gal.scan is not None and gal.scan.dtype == dtype
    first = gallery_block * FIRST_BLOCK_SCALE if use_scan else None
    segments = _segments(gal, gallery_block, use_scan, first)
    rows_max = min(n_q, query_batch)
    widest = max((w for *_, w in segments), default=1)
    buffer = torch.empty(rows_max * widest, dtype=dtype)
    n_super = SUPER_GROUPS_PER_K * k
    for qs in range(0, n_q, query_batch):
        qb = qscan[qs:qs + query_batch]
        a_b = bound_a[qs:qs + query_batch]
        rq = len(qb)
        diag = diag_out = None
        if rq == 1 and dtype == torch.bfloat16:
            diag = torch.zeros(DIAG_ROWS, DIAG_ROWS * dim, dtype=dtype)
            for i in range(DIAG_ROWS):
                diag[i, i * dim:(i + 1) * dim] = qb[0]
            diag_out = torch.empty(widest, dtype=dtype)
        supers = torch.full((rq, n_super), -math.inf)
        failed = torch.zeros(rq, dtype=torch.bool)
        counts = torch.zeros(rq, dtype=torch.int64)
        pool: list[tuple] = []
        for step, (shard, start, width) in enumerate(segments):
            if shard < 0:
                tile = gal.scan[start:start + width]
                rows, base = None, start
            else:
                rows = gal.shards[shard][start:start + width]
                tile = _as_tensor(rows)
                if dtype != torch.float32:
                    tile = tile.to(dtype)
                base = int(gal.offsets[shard]) + start
            scores = buffer[:rq * width].view(rq, width)
            if diag is not None and width % DIAG_ROWS == 0:
                # one bf16 query: a matrix-vector product, which oneDNN runs far below AMX speed. As a
                # product of DIAG_ROWS copies of the query (block-diagonal) with the block viewed as
                # (width / DIAG_ROWS) rows of DIAG_ROWS gallery rows each, it is a matrix product
                # (exact zeros add no rounding), reading the gallery once.
                part = diag_out[:width].view(DIAG_ROWS, width // DIAG_ROWS)
                torch.matmul(diag, tile.reshape(width // DIAG_ROWS, DIAG_ROWS * dim).T, out=part)
                scores.view(width // DIAG_ROWS, DIAG_ROWS).copy_(part.T)
            elif dtype == torch.float16 and rq <= FEW_QUERIES:
                for i in range(rq):  # matrix-vector products: the fp16 block is read at memory speed
                    torch.mv(tile, qb[i], out=scores[i])
            else:
                _product(qb, tile, scores)
            lane = GROUP if width % GROUP == 0 else 1
            groups = width // lane
            grid = scores.view(rq, lane, groups)
            lower = _group_maxima(scores, grid, lane)
            # 8k super-groups (group index mod 8k, across all blocks): the k-th largest of their maxima
            # is the score of k distinct rows, so a lower bound on t_k, the k-th best scan score; it
            # tightens as blocks go by, and costs a top-k over 8k values, not over the scores. It is
            # refreshed on blocks 0, 1, 3, 7, 15 and every 16th (a stale bound is still a bound).
            full = groups // n_super * n_super
            if full:
                torch.maximum(supers, lower[:, :full].view(rq, groups // n_super, n_super).amax(1), out=supers)
            if groups > full:
                torch.maximum(supers[:, :groups - full], lower[:, full:], out=supers[:, :groups - full])
            if (step & (step + 1)) == 0 or step % 16 == 15:
                thr = _threshold(torch.topk(supers, k, dim=1, sorted=False).values.min(1).values, a_b, bound_b)
                positive = bool((thr > 0).all())
            # with every threshold above 0, a group's upper bound reaches it exactly when its max does
            keep = (lower if positive else _upper(lower)) >= thr[:, None]
            qi, gj = keep.nonzero(as_tuple=True)
            if max_groups is not None and len(qi):
                counts += torch.bincount(qi, minlength=rq)
                over = counts > max_groups
                if over.any():
                    failed |= over
                    ok = ~failed[qi]
                    qi, gj = qi[ok], gj[ok]
            if len(qi):  # kept: the group's scan scores, its first row and column stride, its max or min
                pool.append((qi, grid[qi, :, gj], base + gj, groups, lower[qi, gj]))
            del tile, scores
            if rows is not None and (release is None or release):
                release_pages(rows)
        s, i, done = _finish(queries[qs:qs + rq], gal, k, a_b, bound_b, failed, pool, release)
        out_s[qs:qs + rq] = s
        out_i[qs:qs + rq] = i
        failed_all[qs:qs + rq] = ~done  # failed, or (defensive) short of k candidates: redone in fp32
    return out_s, out_i, failed_all


def _kth_largest(owner: torch.Tensor, values: torch.Tensor, n: int, k: int) -> torch.Tensor:
    """Per owner (0..n-1), the k-th largest of its ``values`` (-inf where it has fewer than k)."""
    if not len(owner):
        return torch.full((n,), -math.inf)
    order = torch.argsort(owner, stable=True)
    owner, values = owner[order], values[order]
    per = torch.bincount(owner, minlength=n)
    slot = torch.arange(len(owner)) - (torch.cumsum(per, 0) - per)[owner]
    padded = torch.full((n, max(int(per.max()), k)), -math.inf)
    padded[owner, slot] = values
    return torch.topk(padded, k, dim=1, sorted=False).values.min(1).values


def _finish(queries: np.ndarray, gal: PreparedGallery, k: int, a_b: torch.Tensor, b: float,
            failed: torch.Tensor, pool: list[tuple],
            release: bool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Certified candidates of one query batch from its kept groups, re-scored exactly, best k; and
    which queries got their k (the others are to be redone).

    The k-th largest kept group maximum is a lower bound of t_k (k groups, k distinct rows) and, the
    top rows lying in distinct groups as a rule, nearly t_k itself: its threshold prunes the groups,
    then the rows of the surviving groups."""
    rq = len(queries)
    out_s = np.zeros((rq, k), dtype=np.float32)
    out_i = np.zeros((rq, k), dtype=np.int64)
    answered = np.zeros(rq, dtype=bool)
    if not pool:
        return out_s, out_i, answered
    pq, lower = torch.cat([e[0] for e in pool]), torch.cat([e[4] for e in pool])
    ok = ~failed[pq]
    thr = _threshold(_kth_largest(pq[ok], lower[ok], rq, k), a_b, b)
    cand_q, cand_r = [], []
    for qi, vals, first, groups, low in pool:
        live = (_upper(low) >= thr[qi]) & ~failed[qi]
        qi, vals, first = qi[live], vals[live].float(), first[live]
        p, lane = (vals >= thr[qi][:, None]).nonzero(as_tuple=True)
        cand_q.append(qi[p])
        cand_r.append(first[p] + lane * groups)  # the strided group layout of the scanned block
    cq, cand = torch.cat(cand_q).numpy(), torch.cat(cand_r).numpy()
    scores = _rescore(queries, gal, cq, cand, release)
    done, pick = _select(cq, cand, scores, rq, k)
    out_s[done] = scores[pick]
    out_i[done] = cand[pick]
    answered[done] = True
    return out_s, out_i, answered & ~failed.numpy()


def _rescore(queries: np.ndarray, gal: PreparedGallery, cq: np.ndarray, rows: np.ndarray,
             release: bool | None = None) -> np.ndarray:
    """float32 of the float64 dot product of each (query, row) pair, computed the same way for every
    pair (equal rows give equal scores)."""
    scores = np.empty(len(rows), dtype=np.float32)
    order = np.argsort(rows, kind="stable")  # gallery order: neighbouring rows share pages and cache lines
    rows, cq = rows[order], cq[order]
    step = max(1, RESCORE_BYTES // (4 * max(1, gal.dim)))
    for s in range(0, len(rows), step):
        v = gal.rows(rows[s:s + step], release)
        part = np.einsum("ij,ij->i", v, queries[cq[s:s + step]], dtype=np.float64, casting="safe")
        scores[order[s:s + step]] = part
    return scores


def _select(cq: np.ndarray, rows: np.ndarray, scores: np.ndarray, n_q: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The queries with candidates and the positions of their best k (score descending, equal scores the
    higher row first); a certified query always has at least k candidates."""
    order = np.lexsort((-rows, -scores, cq))
    per = np.bincount(cq, minlength=n_q)
    first = np.cumsum(per) - per
    done = np.nonzero(per >= k)[0]
    return done, order[first[done][:, None] + np.arange(k)[None, :]]


def _small_exact(queries: np.ndarray, gal: PreparedGallery, k: int) -> tuple[np.ndarray, np.ndarray]:
    """A problem too small for the scan's fixed costs: every pair scored as the re-score does
    (float64 sums of the fp32 products, rounded to float32), ordered the same way."""
    gallery = np.concatenate([np.asarray(s, dtype=np.float32) for s in gal.shards]) if len(gal.shards) > 1 \
        else np.asarray(gal.shards[0], dtype=np.float32)
    scores = np.einsum("qd,nd->qn", queries, gallery, dtype=np.float64, casting="safe").astype(np.float32)
    # stable sort of the columns reversed: equal scores keep the higher row first
    order = np.argsort(-scores[:, ::-1], axis=1, kind="stable")[:, :k]
    rows = scores.shape[1] - 1 - order
    return np.take_along_axis(scores, rows, axis=1), rows


def _dense_exact(queries: np.ndarray, gal: PreparedGallery, k: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A gallery small enough to score whole: fp32 products of every pair, then each query's rows within
    twice the fp32 error bound of its k-th score re-scored exactly (``_rescore``) and ordered as everywhere
    (score descending, equal scores the higher row first). None when some query keeps too many
    candidates (bulk near-ties): then the caller scans."""
    gallery = np.concatenate([np.asarray(s, dtype=np.float32) for s in gal.shards]) if len(gal.shards) > 1 \
        else np.asarray(gal.shards[0], dtype=np.float32)
    q = torch.from_numpy(np.ascontiguousarray(queries))
    d = max(1, gal.dim)
    gamma = d * _U32 / (1 - d * _U32)
    with torch.inference_mode(), _fp32_matmul():
        scores = torch.empty((len(q), len(gallery)))
        _product(q, _as_tensor(gallery), scores)
        kth = torch.topk(scores, k, dim=1, sorted=False).values.min(dim=1).values
        # |fl(q.g) - q.g| <= gamma_d |q| |g| for each pair (fp32 sums), so a row whose fp32 score is below
        # the k-th fp32 score by more than twice that cannot be in the exact top k
        slack = 2 * (gamma + 2 * _U32) * torch.linalg.vector_norm(q.double(), dim=1) * gal.max_norm * _SAFETY + 2.0 ** -100
        keep = scores >= (kth.double() - slack).float()[:, None]
        if int(keep.sum(dim=1).max()) > max(4 * k, 64):
            return None
        cq, rows = (t.numpy() for t in keep.nonzero(as_tuple=True))
    exact = _rescore(queries, gal, cq, rows, release=False)
    _, pick = _select(cq, rows, exact, len(queries), k)  # every query keeps its k fp32 best at least
    return exact[pick], rows[pick]


def _few_exact(queries: np.ndarray, gal: PreparedGallery, k: int, precision: str,
               max_groups: int | None) -> tuple[np.ndarray, np.ndarray] | None:
    """At most ``FEW_QUERIES`` queries against the fp16 copy (or a bf16 one, on a CPU without native bf16):
    one matrix-vector product per query over the whole copy (memory-bound: half the bytes of fp32), a
    lower bound of the k-th best scan score from the group maxima (no running bound: the whole row is
    there), the certified candidates re-scored exactly and ordered as everywhere. None when a query
    keeps more candidates than ``max_groups`` groups would hold (bulk near-ties): then the caller scans
    in fp32."""
    dtype = _SCAN_DTYPE[precision]
    q32 = _as_tensor(queries)
    qscan = q32.to(dtype)
    bound_a, bound_b = _bound(q32.double(), qscan, gal, precision)
    scores = torch.empty((len(queries), gal.total), dtype=dtype)
    for i in range(len(queries)):
        torch.mv(gal.scan, qscan[i], out=scores[i])
    main = gal.total // GROUP * GROUP
    if main // GROUP >= k:  # the k-th largest group maximum (k distinct rows' scores) bounds t_k from below:
        # a top-k over 1/GROUP of the scores
        maxima = _group_maxima(scores, scores[:, :main].view(len(queries), GROUP, main // GROUP), GROUP)
        t_k = torch.topk(maxima, k, dim=1, sorted=False).values.min(1).values
    else:
        t_k = torch.topk(scores, k, dim=1, sorted=False).values.float().min(1).values
    thr = _threshold(t_k, bound_a, bound_b)
    cq, rows = (scores >= thr[:, None]).nonzero(as_tuple=True)  # compared as float32
    cq, rows = cq.numpy(), rows.numpy()
    if max_groups is not None and np.bincount(cq, minlength=len(queries)).max() > max_groups * GROUP:
        return None
    exact = _rescore(queries, gal, cq, rows)
    done, pick = _select(cq, rows, exact, len(queries), k)
    if len(done) < len(queries):
        return None
    return exact[pick], rows[pick]


def exact_search(queries: np.ndarray, gallery: np.ndarray | Sequence[np.ndarray] | PreparedGallery, k: int,
                 query_batch: int | None = None, gallery_block: int | None = None,
                 release: bool | None = None, precision: Precision = "auto",
                 max_candidates: int | None = None, stats: dict | None = None,
                 direct_macs: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Top-k inner products of ``queries`` against ``gallery`` (a matrix, a list of shards, or
    ``prepare_gallery``'s result), the same as fp32 brute force whatever the scan precision.

    Args: ``k`` (clipped to the gallery size); ``query_batch`` / ``gallery_block``: tile sizes;
    ``release`` (default: on) returns the pages of memory-mapped blocks after use; ``precision``:
    ``auto`` | ``bf16`` | ``fp16`` | ``fp32`` scan (``resolve_precision``); ``max_candidates``: groups
    of ``GROUP`` rows a query may keep in a reduced-precision scan before it falls back to fp32;
    ``stats``: a dict that receives how many queries fell back (``fallback_fp32``, ``fallback_alone``) and the precision used; ``direct_macs``: problems
    of at most this many multiply-adds (default ``SMALL_MACS``) skip the scan and score every pair
    exactly (0: always scan).
    Returns (scores, indices), each (n_queries, k), best first, equal scores the higher row first;
    indices count rows across the shards in order. Example::

        scores, rows = exact_search(text_vectors, image_vectors, 10)
    """
    query_batch = query_batch or DEFAULT_QUERY_BATCH
    gallery_block = max(1, gallery_block or DEFAULT_GALLERY_BLOCK)
    max_groups = DEFAULT_MAX_CANDIDATES if max_candidates is None else max_candidates
    queries = np.asarray(queries, dtype=np.float32)
    if queries.ndim == 1:
        queries = queries[None, :]
    prepared = isinstance(gallery, PreparedGallery)
    shards = gallery.shards if prepared else ([gallery] if isinstance(gallery, np.ndarray) else list(gallery))
    total = sum(len(s) for s in shards)
    dims = {s.shape[1] for s in shards if s.ndim == 2 and len(s)}
    if dims and dims != {queries.shape[1]}:
        raise ValueError(f"queries have {queries.shape[1]} dimensions but the gallery has {sorted(dims)}: "
                         "were they embedded by the same encoder?")
    k = min(k, total)
    if k == 0 or len(queries) == 0:
        return np.empty((len(queries), k), dtype=np.float32), np.empty((len(queries), k), dtype=np.int64)
    if not np.isfinite(queries).all():
        raise DataError("a query vector has a NaN or infinite value: check the encoder's input")
    if precision == "auto":
        precision = _auto_scan(len(queries), gallery.precision if prepared and gallery.scan is not None else None)
    else:
        precision = resolve_precision(precision)
    gal = gallery if prepared and (gallery.precision == precision or precision == "fp32") else \
        prepare_gallery(shards, precision, keep_scan=False, release=release)
    longest = float(np.linalg.norm(queries, axis=1).max())
    if precision == "fp16" and max(longest, gal.max_scan_norm * longest) > 2.0 ** 15:
        precision, gal = "fp32", gallery if prepared else prepare_gallery(shards, "fp32", keep_scan=False,
                                                                          release=release)  # fp16 would overflow
    # A small batch (one query) scans longer blocks: the same score-tile size in far fewer calls.
    dim = queries.shape[1]
    wide = query_batch * gallery_block // max(1, min(len(queries), query_batch))
    gallery_block = max(gallery_block, min(wide, MAX_BLOCK_BYTES // (4 * max(1, dim))))
    # numpy's BLAS threads and torch's OpenMP threads each spin after their work, stealing the other's
    # cores: beside a numpy product torch runs on one thread (measured: 181 ms vs 342 ms a 51k scan)
    small = len(queries) * total * max(1, dim) < SINGLE_THREAD_MACS or \
        (precision == "fp32" and fp32_gemm() == "numpy")
    info = {"precision": precision, "fallback_fp32": 0, "fallback_alone": 0}
    if len(queries) * total * max(1, dim) <= (SMALL_MACS if direct_macs is None else direct_macs):
        if stats is not None:
            stats.update(info, precision="float64 (small)")
        return _small_exact(queries, gal, k)
    if total <= DENSE_ROWS and (direct_macs is None or direct_macs > 0):
        with _threads(1 if small else None):
            found = _dense_exact(queries, gal, k)
        if found is not None:
            if stats is not None:
                stats.update(info, precision="fp32 (dense, exact re-score)")
            return found
    if precision in ("fp16", "bf16") and len(queries) <= FEW_QUERIES and gal.scan is not None \
            and gal.scan.dtype == _SCAN_DTYPE[precision] and not (precision == "bf16" and cpu_features()["native_bf16"]):
        # a memory-bound product: two threads read faster than one even at 13M multiply-adds
        with torch.inference_mode(), _threads(1 if total * max(1, dim) < SMALL_MACS else None), _fp32_matmul():
            found = _few_exact(queries, gal, k, precision, max_groups)
        if found is not None:
            if stats is not None:
                stats.update(info)
            return found
        info["fallback_fp32"] = len(queries)
        precision = "fp32"
    with torch.inference_mode(), _threads(1 if small else None), _fp32_matmul():
        scores, rows, failed = _scan(queries, gal, k, precision, max_groups, query_batch, gallery_block, release)
        if precision != "fp32" and failed.any():
            info["fallback_fp32"] = int(failed.sum())
            redo = np.nonzero(failed)[0]
            s, r, f = _scan(queries[redo], gal, k, "fp32", max_groups, query_batch, gallery_block, release)
            scores[redo], rows[redo] = s, r
            failed[:] = False
            failed[redo] = f
        if failed.any():  # still uncertified (bulk ties): alone, no cap, so memory stays one query's pool
            info["fallback_alone"] = int(failed.sum())
            for q in np.nonzero(failed)[0]:
                s, r, _ = _scan(queries[q:q + 1], gal, k, "fp32", None, 1, gallery_block, release)
                scores[q], rows[q] = s[0], r[0]
    if stats is not None:
        stats.update(info)
    return scores, rows


def working_memory_bytes(n_queries: int, k: int, n_blocks: int, query_batch: int | None = None,
                         gallery_block: int | None = None) -> int:
    """Bytes of scratch memory ``exact_search`` needs beyond its inputs and outputs, an upper bound:
    one score tile (fp32 at most; the first bf16 block is ``FIRST_BLOCK_SCALE`` blocks wide) plus the
    kept groups (at most ``DEFAULT_MAX_CANDIDATES`` groups of ``GROUP`` scores and their indices per
    query); used by the docs and the benchmark (``k`` and ``n_blocks`` are kept for callers). A
    memory-mapped gallery adds at most one block of resident pages (``MAX_BLOCK_BYTES``); the bf16 or
    fp16 copy of an ``ExactIndex`` (not at precision ``fp32``) adds 2 bytes per gallery value."""
    qb = min(n_queries, query_batch or DEFAULT_QUERY_BATCH)
    block = gallery_block or DEFAULT_GALLERY_BLOCK
    return 4 * qb * block * FIRST_BLOCK_SCALE + qb * DEFAULT_MAX_CANDIDATES * (4 * GROUP + 32)


def _auto_scan(n_queries: int, copy: str | None) -> str:
    """The scan ``auto`` runs for ``n_queries`` over a gallery whose kept copy is in ``copy`` (None: no
    copy): ``resolve_precision``'s choice, where a few-query fp16 scan takes the copy (fp16, or bf16:
    memory-bound, either halves the bytes) or, without one, fp32 (converting fp32 blocks on the fly
    would read them anyway)."""
    scan = resolve_precision("auto", n_queries)
    return (copy or "fp32") if scan == "fp16" else scan


class ExactOptions(Options):
    """Options of ``exact`` (None: the tuned defaults)."""

    query_batch: int | None = Field(None, ge=1)
    gallery_block: int | None = Field(None, ge=1)
    release_pages: bool | None = None
    precision: Precision = "auto"


@INDEXES.register("exact", "exact cosine search (bf16/fp16/fp32 scan, certified, re-scored exactly); "
                  "precision, query_batch, gallery_block", options=ExactOptions, argument=None)
class ExactIndex(VectorIndex):
    """Exact search over one matrix or a list of (memory-mapped) shards.

    ``precision``: ``auto`` (bf16 where the CPU has native bf16; else fp32 batches and fp16 for one or
    two queries, ``resolve_precision``) | ``bf16`` | ``fp16`` | ``fp32``; the results are the same, only
    the speed differs. ``query_batch`` / ``gallery_block``: tile sizes; ``release_pages``: hand back a
    memory-mapped block's pages after it is scanned (default on). ``build`` keeps a bf16 or fp16 copy
    of the gallery (2 bytes per value; none for ``fp32``) beside the fp32 rows, which are not copied.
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

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        gallery = self._gallery if self._gallery is not None else prepare_gallery([], self.precision)
        self.last_stats = {}
        return exact_search(queries, gallery, k, self.query_batch, self.gallery_block, self.release_pages,
                            self.precision, stats=self.last_stats)

    def describe(self) -> dict:
        copy = self._gallery.precision if self._gallery is not None else \
            (copy_precision() if self.precision == "auto" else self.precision)
        kept = None if copy == "fp32" else copy

        def scan(n: int) -> str:
            return _auto_scan(n, kept) if self.precision == "auto" else self.precision

        return {"name": self.name, "size": self.size, "query_batch": self.query_batch or DEFAULT_QUERY_BATCH,
                "gallery_block": self.gallery_block or DEFAULT_GALLERY_BLOCK, "precision": self.precision,
                "copy": copy, "scan": {"1 query": scan(1), "batch": scan(DEFAULT_QUERY_BATCH)}}
