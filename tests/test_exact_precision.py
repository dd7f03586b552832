"""The `exact` index in every precision: fp32 is the fp32 product (within its rounding of a numpy
float64 oracle), and a bf16 / fp16 scan is certified and re-scored, so it returns the oracle's top-k
exactly (score = float32 of the float64 dot product, equal scores the higher gallery row first), on
galleries built to break a reduced scan: near-ties at the k-th place, duplicate rows, zero rows, a zero
query, a gallery smaller than a block or a group, k larger than the gallery. The fallback to fp32 is
exercised and seen to trigger, the stated error bound holds on the products the scan computes, and a
search that needs no reduced precision imports no torch.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from cgrs import cpu
from cgrs.errors import DataError
from cgrs.index import INDEXES, ExactIndex, exact_search
from cgrs.index import exact as exact_module
from cgrs.index.exact import (
    _BITS,
    FEW_QUERIES,
    GROUP,
    _bound,
    _decode,
    _Products,
    copy_precision,
    prepare_gallery,
    resolve_precision,
)

K = 10
PRECISIONS = ["bf16", "fp16", "fp32"]
NATIVE_BF16 = cpu.cpu_info().native_bf16
XEON = cpu.CpuInfo("GenuineIntel", "Xeon", frozenset({"avx512f", "avx512_bf16", "amx_bf16", "amx_tile"}))


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def oracle(queries: np.ndarray, gallery: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """float64 products rounded to float32; order: score descending, then gallery row descending."""
    if isinstance(gallery, list):
        gallery = np.concatenate(gallery)
    scores = (np.asarray(queries, np.float64) @ np.asarray(gallery, np.float64).T).astype(np.float32)
    rows = np.arange(scores.shape[1])
    order = np.stack([np.lexsort((-rows, -s))[:k] for s in scores])
    return np.take_along_axis(scores, order, axis=1), order


def same_answer(scores, rows, ref_scores, ref_rows, precision):
    """The oracle's rows; its scores exactly when re-scored (reduced scans), within fp32 rounding for fp32."""
    np.testing.assert_array_equal(rows, ref_rows)
    if precision == "fp32":
        np.testing.assert_allclose(scores, ref_scores, rtol=0, atol=2e-6)
    else:
        np.testing.assert_array_equal(scores, ref_scores)


def check(queries, gallery, k=K, precision="fp32", **options):
    """The scan (never the direct path for small problems) against the oracle."""
    stats: dict = {}
    scores, rows = exact_search(queries, gallery, k, stats=stats, direct_scores=0, precision=precision, **options)
    same_answer(scores, rows, *oracle(queries, gallery, k), precision)
    return stats


def near_ties(n: int = 6000, d: int = 64, n_queries: int = 8, seed: int = 0):
    """Per query, 40 rows whose scores are 0.5 + j * 3e-5 (within the bf16 error, far apart in fp32)
    straddling the k-th place, on a random background scoring below 0.45."""
    rng = np.random.default_rng(seed)
    queries = unit(rng.standard_normal((n_queries, d)))
    gallery = unit(rng.standard_normal((n, d)))  # background: |score| is about 1/sqrt(d) = 0.125
    slots = rng.permutation(n)[: n_queries * 40].reshape(n_queries, 40)
    for q, rows in enumerate(slots):
        target = 0.5 + 3e-5 * rng.permutation(40)
        other = rng.standard_normal((40, d))
        other -= np.outer(other @ queries[q], queries[q])
        other = other / np.linalg.norm(other, axis=1, keepdims=True)
        gallery[rows] = (target[:, None] * queries[q] + np.sqrt(1 - target[:, None] ** 2) * other).astype(np.float32)
    return queries, gallery


@pytest.mark.parametrize("precision", PRECISIONS)
def test_near_ties_at_the_kth_place(precision):
    queries, gallery = near_ties()
    stats = check(queries, gallery, precision=precision)
    assert stats["precision"] == precision
    # blocks and batches of every shape give the same answer
    check(queries, gallery, precision=precision, query_batch=3, gallery_block=100)
    check(queries, [gallery[:1], gallery[1:2500], gallery[2500:]], precision=precision, gallery_block=777)


@pytest.mark.parametrize("precision", PRECISIONS)
def test_duplicate_rows_tie_to_the_higher_row(precision):
    """A reduced scan re-scores alike, so copies of a row tie and the higher rows come first; fp32 products
    may round copies differently in the last bit (BLAS blocking), as FAISS's do: k copies, within that."""
    rng = np.random.default_rng(1)
    gallery = unit(rng.standard_normal((3000, 32)))
    queries = unit(rng.standard_normal((6, 32)))
    best = unit(queries + 0.05 * rng.standard_normal(queries.shape))
    copies = [np.sort(rng.choice(3000, 25, replace=False)) for _ in queries]
    for q, rows in enumerate(copies):  # query q's best row appears 25 times at scattered positions
        gallery[rows] = best[q]
    stats: dict = {}
    scores, rows = exact_search(queries, gallery, K, precision=precision, direct_scores=0, stats=stats)
    assert stats["fallback_alone"] == 0
    for q in range(len(queries)):
        assert set(rows[q].tolist()) <= set(copies[q].tolist())
    if precision == "fp32":
        assert np.all(scores[:, 0] - scores[:, K - 1] <= 2e-6)
    else:
        check(queries, gallery, precision=precision)
        assert np.all(scores[:, 0] == scores[:, K - 1]) and np.all(np.diff(rows, axis=1) < 0)


@pytest.mark.parametrize("precision", PRECISIONS)
def test_zero_rows_and_zero_query(precision):
    """Zero rows and a zero query score exactly 0 in any precision: ties, the highest rows first."""
    rng = np.random.default_rng(2)
    base = unit(rng.standard_normal((2000, 16)))
    queries = unit(rng.standard_normal((4, 16)))
    base = unit(base - (np.abs(base @ queries[0]) + 0.1)[:, None] * queries[0])  # query 0 sees only scores < 0 ...
    zeros = 9000  # more tied groups than the default cap (256 groups of 32): the bound cannot certify them
    gallery = np.concatenate([base[:700], np.zeros((zeros, 16), np.float32), base[700:]])
    all_queries = np.concatenate([queries, np.zeros((1, 16), np.float32)])  # ... and a zero query
    stats = check(all_queries, gallery, precision=precision)
    scores, rows = exact_search(all_queries, gallery, K, precision=precision, direct_scores=0)
    assert rows[-1].tolist() == list(range(len(gallery) - 1, len(gallery) - 1 - K, -1))  # all ties: highest rows
    assert rows[0].tolist() == list(range(700 + zeros - 1, 700 + zeros - 1 - K, -1)) and np.all(scores[0] == 0)
    assert stats["fallback_fp32" if precision != "fp32" else "fallback_alone"] >= 1


@pytest.mark.parametrize("precision", PRECISIONS)
def test_small_galleries_and_k_beyond_the_gallery(precision):
    rng = np.random.default_rng(3)
    queries = unit(rng.standard_normal((5, 24)))
    for n in (1, GROUP - 3, GROUP, GROUP + 5, 300):
        gallery = unit(rng.standard_normal((n, 24)))
        check(queries, gallery, k=min(K, n), precision=precision)  # smaller than a block (and a group)
        for direct in (0, None):  # the scan, and the direct path small problems take by default
            scores, rows = exact_search(queries, gallery, 50, precision=precision, direct_scores=direct)
            assert rows.shape == (5, min(n, 50))
            same_answer(scores, rows, *oracle(queries, gallery, min(n, 50)), precision)


def test_fallback_triggers_and_stays_exact():
    """A cap of one group per query cannot certify anything: every query falls back to fp32, then
    scans alone, and the answer is still the oracle's."""
    queries, gallery = near_ties(n=3000, n_queries=5, seed=4)
    stats = check(queries, gallery, precision="bf16", max_candidates=1)
    assert stats["fallback_fp32"] == len(queries)
    assert stats["fallback_alone"] >= 1
    stats = check(queries, gallery, precision="bf16")  # the default cap certifies these in bf16
    assert stats["fallback_fp32"] == 0


def test_bound_holds_on_the_scan_products():
    """The stated bound |scan score - q.g| <= A + B|a| on the products the scan computes (matrix products
    and the few-query matrix-vector ones), on unit and unnormalised vectors."""
    rng = np.random.default_rng(5)
    cases = [(p, scale, d) for p in ("bf16", "fp16") for scale, d in ((1.0, 256), (37.0, 256), (1.0, 1024))]
    for precision, scale, d in cases:  # 1024: oneDNN blocks the sum, still in fp32
        gallery = (unit(rng.standard_normal((4000, d))) * rng.uniform(0.5, 1.5, (4000, 1)) * scale).astype(np.float32)
        queries = unit(rng.standard_normal((64, d)))
        gal = prepare_gallery(gallery, precision)
        exact = queries.astype(np.float64) @ gallery.astype(np.float64).T
        for n in (64, FEW_QUERIES):
            out = np.empty((n, len(gallery)), dtype=gal.scan.dtype)
            _Products(queries[:n], gal, precision, use_copy=True)(-1, 0, len(gallery), out)
            approx = _decode(out.view(_BITS[precision]), precision).astype(np.float64)
            a_bound, b_bound = _bound(queries[:n], gal, precision)
            error = np.abs(approx - exact[:n])
            limit = a_bound[:, None] + b_bound * np.abs(approx)
            assert bool((error <= limit).all()), precision
            assert float((error / limit).max()) > 0.05  # and it is not vacuous


def test_index_precision_option_and_memory_mapped_gallery(tmp_path):
    queries, gallery = near_ties(n=5000, n_queries=6, seed=6)
    path = tmp_path / "g.npy"
    np.save(path, gallery)
    mapped = np.load(path, mmap_mode="r")
    results = {}
    for precision in ("auto", "bf16", "fp16", "fp32"):
        index = INDEXES.create("exact", precision=precision)
        index.build(mapped)
        assert index.size == len(gallery) and index.describe()["precision"] == precision
        assert index.describe()["copy"] == (precision if precision != "auto" else "fp32")  # small: no copy
        assert isinstance(index._gallery.shards[0], np.memmap)  # the fp32 rows stay memory-mapped
        if precision in ("bf16", "fp16"):
            assert index._gallery.scan.nbytes == gallery.nbytes // 2
        results[precision] = index.search(queries, K)
        same_answer(*results[precision], *oracle(queries, gallery, K), index.describe()["scan"]["batch"])
    one = ExactIndex(precision="bf16")
    one.build(gallery)
    for q in range(len(queries)):  # one query at a time: the block-diagonal bf16 product, and the index
        stats: dict = {}
        single = exact_search(queries[q], one._gallery, K, stats=stats, direct_scores=0)
        assert stats["precision"] == "bf16"  # a kept bf16 copy scans few queries whatever the CPU
        np.testing.assert_array_equal(single[1][0], results["bf16"][1][q])
        np.testing.assert_array_equal(one.search(queries[q], K)[1][0], results["bf16"][1][q])


def test_precision_rules(monkeypatch):
    """auto: no copy below REDUCED_MIN_VALUES; above, bf16 scanning everything on a CPU with native bf16,
    else an fp16 copy scanned by at most FEW_QUERIES queries."""
    big = exact_module.REDUCED_MIN_VALUES
    assert copy_precision("auto", big - 1) == "fp32" and copy_precision("fp16", 10) == "fp16"
    assert copy_precision("auto", big) == ("bf16" if NATIVE_BF16 else "fp16")
    for n in (1, FEW_QUERIES):
        assert resolve_precision("auto", n, "fp16") == "fp16" and resolve_precision("auto", n, "fp32") == "fp32"
    assert resolve_precision("auto", FEW_QUERIES + 1, "fp16") == "fp32"
    assert resolve_precision("fp16", 1000, "fp32") == "fp16"
    monkeypatch.setattr(exact_module, "cpu_info", lambda: XEON)
    assert copy_precision("auto", big) == "bf16"
    assert resolve_precision("auto", 1000, "bf16") == "bf16" and resolve_precision("auto", 1, "bf16") == "bf16"
    monkeypatch.setattr(exact_module, "cpu_info", lambda: cpu.CpuInfo("AuthenticAMD", "EPYC", frozenset({"avx2"})))
    assert copy_precision("auto", big) == "fp16" and resolve_precision("auto", 1000, "bf16") == "fp32"


def test_bad_input_names_the_culprit():
    with pytest.raises(DataError, match="int4"):
        ExactIndex(precision="int4")  # type: ignore[arg-type]
    with pytest.raises(DataError, match="query"):
        exact_search(np.full((1, 4), np.nan, np.float32), np.eye(4, dtype=np.float32), 2)
    gallery = np.eye(6, dtype=np.float32)
    gallery[4, 1] = np.inf
    with pytest.raises(DataError, match="row 4"):
        ExactIndex().build(gallery)


@pytest.mark.parametrize("where", ["native", "emulated"])
def test_bf16_where_native_scans_batches_and_one_query(where, monkeypatch):
    """Where bf16 is native, auto keeps a bf16 copy and scans batches and single queries (the block-diagonal
    product) in it, certified: the oracle's answer. ``emulated``: the same code on this CPU, told it is a
    Xeon with AMX (torch emulates the bf16 products)."""
    if where == "native" and not NATIVE_BF16:
        pytest.skip("the CPU has no native bf16 (AMX / AVX-512-BF16)")
    if where == "emulated":
        monkeypatch.setattr(exact_module, "cpu_info", lambda: XEON)
    monkeypatch.setattr(exact_module, "REDUCED_MIN_VALUES", 1000)
    queries, gallery = near_ties(n=6000, n_queries=8, seed=10)
    index = ExactIndex()
    index.build(gallery)
    assert index.describe()["copy"] == "bf16" and index.describe()["scan"] == {"1 query": "bf16", "batch": "bf16"}
    same_answer(*index.search(queries, K), *oracle(queries, gallery, K), "bf16")
    assert index.last_stats["precision"] == "bf16"
    for q in range(len(queries)):
        same_answer(*index.search(queries[q], K), *oracle(queries[q:q + 1], gallery, K), "bf16")
    products = _Products(queries[:1], index._gallery, "bf16", use_copy=True)
    assert products.diag is not None  # one query: the block-diagonal matrix product
    out = np.empty((1, 4096), np.int16)
    products(-1, 0, 4096, out)
    approx = _decode(out, "bf16").astype(np.float64)
    a_bound, b_bound = _bound(queries[:1], index._gallery, "bf16")
    assert np.all(np.abs(approx - queries[:1].astype(np.float64) @ gallery[:4096].T.astype(np.float64))
                  <= a_bound[:, None] + b_bound * np.abs(approx))


def test_few_queries_scan_the_fp16_copy(monkeypatch):
    """One or two queries against a gallery's fp16 copy take the matrix-vector path: exact on near-ties,
    duplicate rows, and zero rows (which it cannot certify: it falls back to fp32, still exact); a
    gallery too long for fp16 keeps no copy under auto and is refused when fp16 is forced."""
    queries, gallery = near_ties(n=6000, n_queries=4, seed=9)
    rng = np.random.default_rng(9)
    gallery[rng.choice(6000, 30, replace=False)] = gallery[int(oracle(queries[:1], gallery, 1)[1][0, 0])]
    gal = prepare_gallery(gallery, "fp16")
    assert gal.scan.dtype == np.float16
    for n in range(1, FEW_QUERIES + 1):
        for precision in ("auto", "fp16"):
            stats: dict = {}
            scores, rows = exact_search(queries[:n], gal, K, precision=precision, stats=stats, direct_scores=0)
            same_answer(scores, rows, *oracle(queries[:n], gallery, K), "fp16")
            assert stats["precision"] == "fp16" and stats["fallback_fp32"] == 0
    zeros = np.concatenate([gallery[:100], np.zeros((9000, gallery.shape[1]), np.float32)])
    stats = {}
    scores, rows = exact_search(np.zeros((1, gallery.shape[1]), np.float32), prepare_gallery(zeros, "fp16"), K,
                                precision="fp16", stats=stats, direct_scores=0)
    assert rows[0].tolist() == list(range(len(zeros) - 1, len(zeros) - 1 - K, -1)) and stats["fallback_fp32"] == 1
    big = queries[:1] * 40000  # beyond fp16's range: that query is scanned in fp32, still exact
    stats = {}
    scores, rows = exact_search(big, gal, K, precision="fp16", stats=stats, direct_scores=0)
    same_answer(scores, rows, *oracle(big, gallery, K), "fp16")
    assert stats["precision"] == "fp32"
    monkeypatch.setattr(exact_module, "REDUCED_MIN_VALUES", 1000)
    long = gallery * 1000
    assert prepare_gallery(long, "auto").copy == ("bf16" if NATIVE_BF16 else "fp32")
    with pytest.raises(DataError, match="fp16"):
        prepare_gallery(long, "fp16")


def test_no_torch_without_reduced_precision():
    """`import cgrs.index` and searches that need no reduced precision (galleries of 2,000 and 30,000 x 256,
    batched and one query, filtered too) import no torch."""
    code = (
        "import sys, numpy as np\n"
        "import cgrs.index\n"
        "from cgrs.index import ExactIndex\n"
        "rng = np.random.default_rng(0)\n"
        "for n in (2000, 30000):\n"
        "    g = rng.standard_normal((n, 256)).astype(np.float32)\n"
        "    index = ExactIndex(); index.build(g)\n"
        "    index.search(g[:100], 10); index.search(g[0], 10); index.search(g[:3], 10, mask=np.arange(n) % 3 == 0)\n"
        "    assert 'torch' not in sys.modules, 'torch imported'\n"
        "    print(index.last_stats['precision'])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["fp32", "fp32"]
