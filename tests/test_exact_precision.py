"""The `exact` index in reduced precision is still exact: every scan precision returns the top-k of a
numpy float64 oracle (score = float32 of the float64 dot product, equal scores the higher gallery row
first), on galleries built to break a bf16 scan: near-ties at the k-th place, duplicate rows, zero
rows, a zero query, a gallery smaller than a block or a group, k larger than the gallery. The
fallback to fp32 is exercised and seen to trigger, and the stated error bound holds on real products.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cgrs.errors import DataError
from cgrs.index import INDEXES, ExactIndex, exact_search
from cgrs.index.exact import FEW_QUERIES, GROUP, _bound, cpu_features, fp32_gemm, prepare_gallery, resolve_precision

K = 10
PRECISIONS = ["bf16", "fp16", "fp32"]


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


def check(queries, gallery, k=K, **options):
    """The scan (never the direct path for small problems) against the oracle: same rows, same scores."""
    stats: dict = {}
    scores, rows = exact_search(queries, gallery, k, stats=stats, direct_macs=0, **options)
    ref_scores, ref_rows = oracle(queries, gallery, k)
    np.testing.assert_array_equal(rows, ref_rows)
    np.testing.assert_array_equal(scores, ref_scores)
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
    rng = np.random.default_rng(1)
    gallery = unit(rng.standard_normal((3000, 32)))
    queries = unit(rng.standard_normal((6, 32)))
    best = unit(queries + 0.05 * rng.standard_normal(queries.shape))
    # query q's best row appears 25 times at scattered positions: the k best are its 10 highest copies
    for q in range(len(queries)):
        gallery[rng.choice(3000, 25, replace=False)] = best[q]
    stats = check(queries, gallery, precision=precision)
    scores, rows = exact_search(queries, gallery, K, precision=precision, direct_macs=0)
    assert np.all(scores[:, 0] == scores[:, K - 1]) and np.all(np.diff(rows, axis=1) < 0)
    assert stats["fallback_alone"] == 0


@pytest.mark.parametrize("precision", PRECISIONS)
def test_zero_rows_and_zero_query(precision):
    rng = np.random.default_rng(2)
    base = unit(rng.standard_normal((2000, 16)))
    queries = unit(rng.standard_normal((4, 16)))
    base = unit(base - (np.abs(base @ queries[0]) + 0.1)[:, None] * queries[0])  # query 0 sees only scores < 0 ...
    zeros = 9000  # more tied groups than the default cap (256 groups of 32): the bound cannot certify them
    gallery = np.concatenate([base[:700], np.zeros((zeros, 16), np.float32), base[700:]])
    all_queries = np.concatenate([queries, np.zeros((1, 16), np.float32)])  # ... and a zero query
    stats = check(all_queries, gallery, precision=precision)
    scores, rows = exact_search(all_queries, gallery, K, precision=precision, direct_macs=0)
    assert rows[-1].tolist() == list(range(len(gallery) - 1, len(gallery) - 1 - K, -1))  # all ties: highest rows
    assert set(rows[0].tolist()) <= set(range(700, 700 + zeros)) and np.all(scores[0] == 0)  # the zero rows, tied at 0
    assert stats["fallback_fp32" if precision != "fp32" else "fallback_alone"] >= 1


@pytest.mark.parametrize("precision", PRECISIONS)
def test_small_galleries_and_k_beyond_the_gallery(precision):
    rng = np.random.default_rng(3)
    queries = unit(rng.standard_normal((5, 24)))
    for n in (1, GROUP - 3, GROUP, GROUP + 5, 300):
        gallery = unit(rng.standard_normal((n, 24)))
        check(queries, gallery, k=min(K, n), precision=precision)  # smaller than a block (and a group)
        for direct in (0, None):  # the scan, and the direct path small problems take by default
            scores, rows = exact_search(queries, gallery, 50, precision=precision, direct_macs=direct)
            assert rows.shape == (5, min(n, 50))
            np.testing.assert_array_equal(rows, oracle(queries, gallery, min(n, 50))[1])
            np.testing.assert_array_equal(scores, oracle(queries, gallery, min(n, 50))[0])


def test_fallback_triggers_and_stays_exact():
    """A cap of one group per query cannot certify anything: every query falls back to fp32, then
    scans alone, and the answer is still the oracle's."""
    queries, gallery = near_ties(n=3000, n_queries=5, seed=4)
    stats = check(queries, gallery, precision="bf16", max_candidates=1)
    assert stats["fallback_fp32"] == len(queries)
    assert stats["fallback_alone"] >= 1
    stats = check(queries, gallery, precision="bf16")  # the default cap certifies these in bf16
    assert stats["fallback_fp32"] == 0


def test_bound_holds_on_real_products():
    """The stated bound |bf16 scan score - q.g| <= A + B|a| on unit and unnormalised vectors."""
    rng = np.random.default_rng(5)
    cases = [(p, scale, d) for p in ("bf16", "fp16") for scale, d in ((1.0, 256), (37.0, 256), (1.0, 1024))]
    for precision, scale, d in cases:  # 1024: oneDNN blocks the sum, still in fp32
        gallery = (unit(rng.standard_normal((4000, d))) * rng.uniform(0.5, 1.5, (4000, 1)) * scale).astype(np.float32)
        queries = unit(rng.standard_normal((64, d)))
        gal = prepare_gallery(gallery, precision)
        q32 = torch.from_numpy(queries)
        qscan = q32.to(gal.scan.dtype)
        a_bound, b_bound = _bound(q32.double(), qscan, gal, precision)
        products = [(qscan @ gal.scan.T).double()]
        if precision == "fp16":  # the few-query path's matrix-vector products too
            products.append(torch.stack([torch.mv(gal.scan, qscan[i]) for i in range(8)]).double())
        exact = torch.from_numpy(queries.astype(np.float64) @ gallery.astype(np.float64).T)
        for approx in products:
            error = (approx - exact[:len(approx)]).abs()
            limit = a_bound[:len(approx), None] + b_bound * approx.abs()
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
        assert index.describe()["copy"] == (precision if precision != "auto" else
                                            ("bf16" if cpu_features()["native_bf16"] else "fp16"))
        assert isinstance(index._gallery.shards[0], np.memmap)  # the fp32 rows stay memory-mapped
        if index.precision == "bf16":
            assert index._gallery.scan.dtype == torch.bfloat16 and index._gallery.nbytes_scan == gallery.nbytes // 2
        results[precision] = index.search(queries, K)
    for precision in ("bf16", "fp16", "fp32"):
        np.testing.assert_array_equal(results[precision][1], oracle(queries, gallery, K)[1])
        np.testing.assert_array_equal(results[precision][0], results["auto"][0])
    one = ExactIndex(precision="bf16")
    one.build(gallery)
    for q in range(len(queries)):  # one query at a time: the block-diagonal bf16 product, and the index
        stats: dict = {}
        single = exact_search(queries[q], one._gallery, K, stats=stats, direct_macs=0)
        assert stats["precision"] == "bf16"  # a kept bf16 copy scans few queries whatever the CPU
        np.testing.assert_array_equal(single[1][0], results["fp32"][1][q])
        np.testing.assert_array_equal(one.search(queries[q], K)[1][0], results["fp32"][1][q])


def test_precision_names_and_cpu_detection():
    features = cpu_features()
    assert set(features) == {"vendor", "capability", "flags", "native_bf16", "fp32_gemm"}
    assert resolve_precision("auto") == ("bf16" if features["native_bf16"] else "fp32")
    assert resolve_precision("auto", 1) == ("bf16" if features["native_bf16"] else "fp16")
    assert resolve_precision("auto", 1000) == resolve_precision("auto")
    assert resolve_precision("fp32") == "fp32"
    assert fp32_gemm("GenuineIntel") == "torch" and fp32_gemm("AuthenticAMD") == "numpy"
    with pytest.raises(DataError, match="precision"):
        ExactIndex(precision="int4")  # type: ignore[arg-type]
    with pytest.raises(DataError, match="NaN"):
        exact_search(np.full((1, 4), np.nan, np.float32), np.eye(4, dtype=np.float32), 2)


@pytest.mark.parametrize("gemm", ["torch", "numpy"])
def test_fp32_products_through_either_library(gemm, monkeypatch):
    """The scan's fp32 products through torch (MKL) or numpy (OpenBLAS): the same exact answer."""
    import cgrs.index.exact as exact

    monkeypatch.setattr(exact, "fp32_gemm", lambda vendor=None: gemm)
    queries, gallery = near_ties(n=4000, n_queries=6, seed=8)
    check(queries, gallery, precision="fp32")
    check(queries, gallery, precision="fp32", gallery_block=333, query_batch=4)
    scores, rows = exact_search(queries, gallery, K)  # the dense path of a small gallery
    np.testing.assert_array_equal(rows, oracle(queries, gallery, K)[1])


def test_few_queries_scan_the_fp16_copy():
    """One or two queries against a gallery's fp16 copy take the matrix-vector path: exact on near-ties,
    duplicate rows, and zero rows (which it cannot certify: it falls back to fp32, still exact); a
    gallery too long for fp16 keeps no copy under auto and is refused when fp16 is forced."""
    queries, gallery = near_ties(n=6000, n_queries=4, seed=9)
    rng = np.random.default_rng(9)
    gallery[rng.choice(6000, 30, replace=False)] = gallery[int(oracle(queries[:1], gallery, 1)[1][0, 0])]
    gal = prepare_gallery(gallery, "fp16")
    assert gal.scan.dtype == torch.float16
    for n in range(1, FEW_QUERIES + 1):
        for precision in ("auto", "fp16"):
            stats: dict = {}
            scores, rows = exact_search(queries[:n], gal, K, precision=precision, stats=stats, direct_macs=0)
            ref_scores, ref_rows = oracle(queries[:n], gallery, K)
            np.testing.assert_array_equal(rows, ref_rows)
            np.testing.assert_array_equal(scores, ref_scores)
            assert stats["precision"] == ("bf16" if precision == "auto" and cpu_features()["native_bf16"] else "fp16")
            assert stats["fallback_fp32"] == 0
    zeros = np.concatenate([gallery[:100], np.zeros((9000, gallery.shape[1]), np.float32)])
    stats = {}
    scores, rows = exact_search(np.zeros((1, gallery.shape[1]), np.float32), prepare_gallery(zeros, "fp16"), K,
                                precision="fp16", stats=stats, direct_macs=0)
    assert rows[0].tolist() == list(range(len(zeros) - 1, len(zeros) - 1 - K, -1)) and stats["fallback_fp32"] == 1
    big = queries[:1] * 40000  # beyond fp16's range: that query is scanned in fp32, still exact
    stats = {}
    scores, rows = exact_search(big, gal, K, precision="fp16", stats=stats, direct_macs=0)
    np.testing.assert_array_equal(rows, oracle(big, gallery, K)[1])
    assert stats["precision"] == "fp32"
    long = gallery * 1000
    assert prepare_gallery(long, "auto").precision == ("bf16" if cpu_features()["native_bf16"] else "fp32")
    with pytest.raises(DataError, match="fp16"):
        prepare_gallery(long, "fp16")
