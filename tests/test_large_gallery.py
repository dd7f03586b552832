"""Large galleries: memory-mapped shards searched block by block equal one in-memory matrix, in
bounded resident memory; the pipeline hands a large gallery over memory-mapped and reuses saved
approximate indexes. (The 1,000,000 x 256 numbers are in bench/results/scale.md.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cgrs.data.dataset import GalleryImage
from cgrs.index import EmbeddingStore, ExactIndex, exact_search
from cgrs.index import cache as index_cache
from cgrs.index import store as store_module
from cgrs.pipeline import Pipeline, PipelineConfig

K = 10


def unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture(scope="module")
def big(tmp_path_factory):
    """60,000 x 64 vectors in a store (4,096-row shards), their keys, and queries."""
    rng = np.random.default_rng(5)
    vectors = unit(rng.standard_normal((60_000, 64)))
    keys = [f"img{i:06d}" for i in range(len(vectors))]
    store = EmbeddingStore(tmp_path_factory.mktemp("store"), "enc", shard_rows=4096)
    store.fill(keys, lambda pos: vectors[pos], batch=4096)
    queries = unit(vectors[rng.choice(len(vectors), 40, replace=False)] + 0.05 * rng.standard_normal((40, 64)))
    return store, vectors, keys, queries


def test_store_shards_and_gallery_matrix_equal_one_matrix(big):
    store, vectors, keys, queries = big
    reference = exact_search(queries, np.array(vectors), K)
    shards = store.shards()
    assert len(shards) > 10 and all(isinstance(s, np.memmap) for s in shards)
    np.testing.assert_array_equal(exact_search(queries, shards, K)[1], reference[1])  # stored in gallery order
    order = np.random.default_rng(6).permutation(len(keys))
    matrix = store.matrix([keys[i] for i in order], mmap_min_bytes=0)
    assert isinstance(matrix, np.memmap)
    index = ExactIndex(gallery_block=5000)
    index.build(matrix)
    scores, rows = index.search(queries, K)
    np.testing.assert_array_equal(order[rows], reference[1])
    np.testing.assert_allclose(scores, reference[0], atol=1e-6)


def _rss_kb(field: str = "RssFile") -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    pytest.skip(f"no {field} in /proc/self/status")


def _rss_file_kb() -> int:
    return _rss_kb("RssFile")


def test_memory_mapped_search_keeps_resident_memory_bounded(big, tmp_path):
    store, vectors, keys, queries = big
    path = tmp_path / "gallery.npy"
    np.save(path, vectors)
    size_kb = vectors.nbytes // 1024
    results = {}
    for release in (True, False):
        matrix = np.load(path, mmap_mode="r")
        before = _rss_file_kb()
        results[release] = exact_search(queries, matrix, K, gallery_block=4096, release=release)
        results[release, "grew"] = _rss_file_kb() - before
        del matrix
    np.testing.assert_array_equal(results[True][1], results[False][1])
    assert results[True, "grew"] < 0.25 * size_kb, results
    # scratch memory: one score matrix, not one per block (uneven query batches: 512 + 188)
    many = np.repeat(queries, 18, axis=0)[:700]
    before = _rss_kb("RssAnon")
    exact_search(many, np.load(path, mmap_mode="r"), K, gallery_block=2048)
    score_matrix_kb = 512 * 2048 * 4 // 1024
    assert _rss_kb("RssAnon") - before < 3 * score_matrix_kb
    assert results[False, "grew"] > 0.5 * size_kb, results  # the contrast: without release it all stays mapped


def test_pipeline_hands_over_large_gallery_memory_mapped(tmp_path, monkeypatch):
    """A gallery above the store's threshold comes back memory-mapped and searches exactly as in memory."""
    from test_index_oracle import RawFeatureEncoder, _demo  # noqa: F401  (registers the "oracle-raw" encoder)

    images = _demo(40)
    in_memory = Pipeline(PipelineConfig(encoder="oracle-raw", cache_dir=tmp_path / "a"))
    g1 = in_memory.build_index(images)
    assert not isinstance(g1.vectors, np.memmap)
    monkeypatch.setattr(store_module, "MMAP_MIN_BYTES", 0)
    mapped = Pipeline(PipelineConfig(encoder="oracle-raw", cache_dir=tmp_path / "b"))
    g2 = mapped.build_index(images)
    assert isinstance(g2.vectors, np.memmap)
    q = np.asarray(g1.vectors[:5]) * 2.0
    q = unit(q)
    np.testing.assert_array_equal(g1.index.search(q, K)[1], g2.index.search(q, K)[1])


def test_pipeline_saves_and_reuses_approximate_index(tmp_path, monkeypatch):
    from test_index_oracle import _demo

    monkeypatch.setattr(index_cache, "PERSIST_MIN_ROWS", 10)
    images: list[GalleryImage] = _demo(40)
    config = PipelineConfig(encoder="oracle-raw", index="faiss-hnsw", index_options={"m": 8}, cache_dir=tmp_path)
    first = Pipeline(config).build_index(images)
    saved = list(tmp_path.rglob("indexes/*.index"))
    assert len(saved) == 1
    calls = []
    monkeypatch.setattr(type(first.index), "build", lambda self, v: calls.append(1))
    second = Pipeline(config).build_index(images)
    assert calls == [] and second.index.size == len(images)
    np.testing.assert_array_equal(first.index.search(first.vectors[:3], 5)[1], second.index.search(first.vectors[:3], 5)[1])
