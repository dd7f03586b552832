"""Filters inside the index: a mask restricts the rows every index kind scores before its top-k.

Each backend against a brute-force oracle over the allowed rows (score descending, equal scores the
higher row first): random masks, 10 of 80 rows, all False, all True, a single row, k beyond the allowed
count, exact ties; a case where the allowed rows all lie outside the unfiltered top-20 shows that
post-filtering would be wrong; the exact index's two ways (gathered rows, masked scores) in every
precision; a bad mask is a DataError naming it.
"""

from __future__ import annotations

import numpy as np
import pytest

from cgrs.errors import DataError
from cgrs.index import INDEXES, exact_search
from cgrs.index.exact import DIRECT_ROWS, prepare_gallery

KINDS = ["exact", "faiss-flat", "faiss-hnsw", "faiss-ivf"]


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def oracle(queries, gallery, k, mask):
    """float64 products rounded to float32 over the allowed rows; (n_queries, min(k, allowed))."""
    allowed = np.flatnonzero(mask)
    scores = (np.asarray(queries, np.float64) @ np.asarray(gallery, np.float64)[allowed].T).astype(np.float32)
    k = min(k, len(allowed))
    order = np.stack([np.lexsort((-allowed, -s))[:k] for s in scores]) if k else np.zeros((len(queries), 0), int)
    return np.take_along_axis(scores, order, axis=1), allowed[order]


def built(kind: str, gallery: np.ndarray):
    index = INDEXES.create(kind)
    index.build(gallery)
    if kind == "faiss-hnsw":
        index.set_search(ef_search=2 * len(gallery))  # exhaustive: the oracle's answer is expected
    return index


def check(index, queries, gallery, k, mask, exact_order: bool):
    scores, rows = index.search(queries, k, mask=mask)
    ref_scores, ref_rows = oracle(queries, gallery, k, mask)
    assert scores.shape == rows.shape == ref_rows.shape and rows.dtype == np.int64
    assert mask[rows].all()
    np.testing.assert_allclose(scores, ref_scores, atol=1e-6)
    if exact_order:
        np.testing.assert_array_equal(rows, ref_rows)
    else:  # FAISS orders (near-)equal scores its own way: the same sets where the k-th place is clear
        for q in range(len(rows)):
            if ref_scores.shape[1] < 2 or ref_scores[q, -2] - ref_scores[q, -1] > 1e-5:
                assert set(rows[q].tolist()) == set(ref_rows[q].tolist())


def masks(n: int, rng) -> dict[str, np.ndarray]:
    ten = np.zeros(n, bool)
    ten[rng.choice(n, 10, replace=False)] = True
    one = np.zeros(n, bool)
    one[n // 3] = True
    return {"random": rng.random(n) < 0.3, "ten": ten, "none": np.zeros(n, bool), "all": np.ones(n, bool), "one": one}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("n", [80, 600])
def test_every_index_kind_against_the_oracle(kind, n):
    rng = np.random.default_rng(n)
    gallery, queries = unit(rng.standard_normal((n, 24))), unit(rng.standard_normal((7, 24)))
    index = built(kind, gallery)
    for name, mask in masks(n, rng).items():
        for k in (1, 10, 50):  # 50: beyond the allowed count of most masks
            check(index, queries, gallery, k, mask, exact_order=kind == "exact")
        if name == "ten":  # exactly the 10 allowed rows, ranked, whatever the query
            assert sorted(index.search(queries, 10, mask=mask)[1][0].tolist()) == np.flatnonzero(mask).tolist()
        if name == "none":
            scores, rows = index.search(queries, 10, mask=mask)
            assert scores.shape == rows.shape == (7, 0)


def test_an_approximate_index_returns_only_rows_it_found():
    """IVF probing 2 of 16 lists under a 20-row mask finds fewer than k allowed rows: the short queries are
    searched again over every list, so the answer is the oracle's, never a -1 row."""
    rng = np.random.default_rng(3)
    gallery, queries = unit(rng.standard_normal((2000, 24))), unit(rng.standard_normal((5, 24)))
    index = INDEXES.create("faiss-ivf", nlist=16, nprobe=2)
    index.build(gallery)
    mask = np.zeros(len(gallery), bool)
    mask[rng.choice(len(gallery), 20, replace=False)] = True
    assert index.describe()["nprobe"] == 2
    check(index, queries, gallery, 10, mask, exact_order=False)


def test_filter_before_the_top_k_not_after():
    """The 10 allowed rows all score below the unfiltered top 20: post-filtering that top 20 finds none of
    them, the filtered search returns all 10, best first."""
    rng = np.random.default_rng(1)
    query = unit(rng.standard_normal((1, 16)))
    gallery = unit(rng.standard_normal((80, 16)))
    gallery = unit(gallery + 3 * np.sign(gallery @ query.T) * query)  # every row far from 0 ...
    allowed = np.argsort(gallery @ query[0])[:10]  # ... and the allowed ones the 10 worst
    mask = np.zeros(80, bool)
    mask[allowed] = True
    for kind in KINDS:
        index = built(kind, gallery)
        top20 = index.search(query, 20)[1][0]
        assert not mask[top20].any()  # post-filtering the top 20 would return nothing
        scores, rows = index.search(query, 10, mask=mask)
        assert sorted(rows[0].tolist()) == sorted(allowed.tolist()) and np.all(np.diff(scores[0]) <= 0)


@pytest.mark.parametrize("kind", KINDS)
def test_exact_ties_among_allowed_rows(kind):
    """One-hot rows score exactly 1 or 0 in any summation order: equal scores, the higher row first (exact)."""
    gallery = np.zeros((80, 8), np.float32)
    gallery[np.arange(80), np.arange(80) % 8] = 1  # rows 0, 8, 16, ... are e_0
    query = np.eye(8, dtype=np.float32)[:1]
    mask = np.zeros(80, bool)
    mask[[0, 8, 24, 40, 41, 72]] = True
    scores, rows = built(kind, gallery).search(query, 3, mask=mask)
    assert scores[0].tolist() == [1, 1, 1]
    if kind == "exact":
        assert rows[0].tolist() == [72, 40, 24]
    else:
        assert set(rows[0].tolist()) <= {0, 8, 24, 40, 72}


@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_exact_gathers_sparse_masks_and_masks_the_scores_of_dense_ones(precision, tmp_path):
    rng = np.random.default_rng(2)
    n = max(6000, 2 * DIRECT_ROWS)
    gallery, queries = unit(rng.standard_normal((n, 32))), unit(rng.standard_normal((5, 32)))
    np.save(tmp_path / "g.npy", gallery)
    mapped = np.load(tmp_path / "g.npy", mmap_mode="r")
    prepared = prepare_gallery([mapped[:3000], mapped[3000:]], precision)  # shards, memory-mapped
    for fraction, way in ((0.5, "scores"), (0.01, "gathered")):
        mask = rng.random(n) < fraction
        mask[[0, n - 1]] = False
        for k, query_batch in ((10, None), (10, 2), (200, None)):
            stats: dict = {}
            scores, rows = exact_search(queries, prepared, k, precision=precision, mask=mask, stats=stats,
                                        query_batch=query_batch, gallery_block=1000)
            assert stats["mask"] == way
            ref_scores, ref_rows = oracle(queries, gallery, k, mask)
            np.testing.assert_array_equal(rows, ref_rows)
            if precision == "fp32":
                np.testing.assert_allclose(scores, ref_scores, atol=1e-6)
            else:  # certified and re-scored: the oracle's scores exactly
                np.testing.assert_array_equal(scores, ref_scores)
    one = np.zeros(n, bool)
    one[n - 2] = True
    assert exact_search(queries, prepared, 10, precision=precision, mask=one)[1].tolist() == [[n - 2]] * 5


@pytest.mark.parametrize("kind", KINDS)
def test_a_bad_mask_names_itself(kind):
    gallery = unit(np.random.default_rng(3).standard_normal((80, 8)))
    index = built(kind, gallery)
    for bad in (np.ones(79, bool), np.ones(80, int)):
        with pytest.raises(DataError, match="mask"):
            index.search(gallery[:2], 5, mask=bad)
