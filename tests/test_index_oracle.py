"""Every index backend against numpy brute force.

Exact backends (``exact``, ``faiss-flat``) must return the same top-k sets and scores as numpy;
approximate ones (``faiss-hnsw``, ``faiss-ivf``) must reach recall@10 >= 0.9 with their default
parameters on a 3,000-vector clustered gallery (IVF also when it scans 8 of 64 lists), and 1.0 when
told to search exhaustively.
Cosine is checked end to end: unnormalised encoder features, normalised by the encoder, give
cosine scores and cosine order, not raw inner-product order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cgrs.data.dataset import GalleryImage
from cgrs.encoders import ENCODERS, DualEncoder, l2_normalize
from cgrs.errors import DataError
from cgrs.index import INDEXES, ExactIndex, build_cached, check_recall, exact_search, recall_at_k
from cgrs.index.faiss_index import default_nlist, hnsw_params, ivf_params
from cgrs.pipeline import Pipeline, PipelineConfig

K = 10
EXACT = ["exact", "faiss-flat"]
APPROX = ["faiss-hnsw", "faiss-ivf"]
DEMO = Path(__file__).resolve().parents[1] / "src" / "cgrs" / "assets" / "demo" / "images"


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def clustered(n: int, d: int, clusters: int, seed: int) -> np.ndarray:
    """Unit vectors around random centres: the shape real embeddings have (random ones have none)."""
    rng = np.random.default_rng(seed)
    centres = unit(rng.standard_normal((clusters, d)))
    return unit(centres[rng.integers(0, clusters, n)] + 0.6 * rng.standard_normal((n, d)) / np.sqrt(d))


def brute_force(queries: np.ndarray, gallery: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    scores = queries.astype(np.float64) @ gallery.astype(np.float64).T
    order = np.argsort(-scores, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(scores, order, axis=1), order


@pytest.fixture(scope="module")
def data():
    gallery = clustered(3000, 32, 40, seed=1)
    queries = unit(clustered(64, 32, 40, seed=2) + 0.01)
    return gallery, queries


def assert_same_topk(scores, rows, ref_scores, ref_rows):
    """Same sets and scores; positions may swap only between (near-)equal scores."""
    np.testing.assert_allclose(scores, ref_scores, atol=1e-5)
    assert np.all(np.diff(scores, axis=1) <= 1e-6), "not best first"
    for q in range(len(rows)):
        gap = np.abs(ref_scores[q, -1] - ref_scores[q, -2]) if ref_rows.shape[1] > 1 else 1
        if gap > 1e-5:  # a tie at the k-th place can pick either item
            assert set(rows[q].tolist()) == set(ref_rows[q].tolist())


@pytest.mark.parametrize("name", EXACT)
def test_exact_backends_match_brute_force(name, data):
    gallery, queries = data
    index = INDEXES.create(name)
    index.build(gallery)
    assert index.size == len(gallery)
    scores, rows = index.search(queries, K)
    assert scores.shape == rows.shape == (len(queries), K) and rows.dtype == np.int64
    assert_same_topk(scores, rows, *brute_force(queries, gallery, K))


@pytest.mark.parametrize("name", APPROX)
def test_approximate_backends_recall(name, data):
    gallery, queries = data
    index = INDEXES.create(name)
    index.build(gallery)
    scores, rows = index.search(queries, K)
    ref_scores, ref_rows = brute_force(queries, gallery, K)
    recall = recall_at_k(rows, ref_rows, K)
    assert recall >= 0.9, f"{name} recall@10 {recall:.3f} with {index.describe()}"
    # scores are true inner products of the rows returned
    np.testing.assert_allclose(scores, np.einsum("qd,qkd->qk", queries, gallery[rows]), atol=1e-5)
    if name == "faiss-ivf":  # the defaults scan a gallery this small whole; a partial scan must hold up too
        partial = INDEXES.create(name, nlist=64, nprobe=8)
        partial.build(gallery)
        assert recall_at_k(partial.search(queries, K)[1], ref_rows, K) >= 0.9
    # exhaustive search-time settings find everything
    index.set_search(**({"nprobe": 10_000} if name == "faiss-ivf" else {"ef_search": 3000}))
    assert recall_at_k(index.search(queries, K)[1], ref_rows, K) == 1.0


def test_exact_shards_blocks_and_batches_equal_one_matrix(data):
    gallery, queries = data
    reference = exact_search(queries, gallery, K)
    shards = [gallery[:1], gallery[1:1234], gallery[1234:1300], gallery[1300:]]
    for query_batch, block in [(1, 97), (5, 100), (64, 5000), (1000, 1 << 20)]:
        s, r = exact_search(queries, shards, K, query_batch=query_batch, gallery_block=block)
        np.testing.assert_allclose(s, reference[0], atol=1e-6)
        np.testing.assert_array_equal(r, reference[1])
    index = ExactIndex(query_batch=3, gallery_block=333)
    index.build(shards)
    assert index.size == len(gallery)
    np.testing.assert_array_equal(index.search(queries, K)[1], reference[1])


def test_edge_cases(data):
    gallery, queries = data
    for name in EXACT + APPROX:
        index = INDEXES.create(name)
        index.build(gallery[:5])
        scores, rows = index.search(queries[0], 50)  # one query as a vector, k beyond the gallery
        assert rows.shape == (1, 5) and sorted(rows[0].tolist()) == [0, 1, 2, 3, 4]
    s, r = exact_search(queries[:0], gallery, K)
    assert s.shape == (0, K)


def test_cosine_on_unnormalised_features():
    """Raw features of very different norms: the encoder path normalises, scores are cosines."""
    rng = np.random.default_rng(3)
    raw_gallery = rng.standard_normal((400, 16)) * rng.uniform(0.01, 100, (400, 1))
    raw_queries = rng.standard_normal((20, 16)) * rng.uniform(0.01, 100, (20, 1))
    cosine = (raw_queries @ raw_gallery.T) / np.outer(np.linalg.norm(raw_queries, axis=1), np.linalg.norm(raw_gallery, axis=1))
    truth = np.argsort(-cosine, axis=1)[:, :K]
    raw_order = np.argsort(-(raw_queries @ raw_gallery.T), axis=1)[:, :K]
    assert recall_at_k(raw_order, truth, K) < 0.5  # normalising matters on this data
    g, q = l2_normalize(raw_gallery), l2_normalize(raw_queries)
    for name in EXACT + APPROX:
        index = INDEXES.create(name)
        index.build(g)
        scores, rows = index.search(q, K)
        np.testing.assert_allclose(scores, np.take_along_axis(cosine, rows, axis=1), atol=1e-5)
        if name in EXACT:
            assert recall_at_k(rows, truth, K) == 1.0
    assert np.all(np.isfinite(l2_normalize(np.zeros((2, 4)))))


class RawFeatureEncoder(DualEncoder):
    """Unnormalised per-image features (colour statistics scaled by brightness), normalised on output."""

    id = "oracle-raw-features-v1"
    dim = 12

    def __init__(self, device: str | None = None) -> None:
        pass

    def raw(self, images) -> np.ndarray:
        feats = []
        for im in images:
            x = np.asarray(im.resize((16, 16)), dtype=np.float64) / 255
            feats.append(np.concatenate([x.mean((0, 1)), x.std((0, 1)), x[:8].mean((0, 1)), x[:, :8].mean((0, 1))]) * (1 + 50 * x.mean()))
        return np.asarray(feats)

    def encode_images(self, images):
        return l2_normalize(self.raw(images))

    def encode_texts(self, texts):
        rng = np.random.default_rng(len(texts))
        return l2_normalize(rng.standard_normal((len(texts), self.dim)))


if "oracle-raw" not in ENCODERS.names():
    ENCODERS.register("oracle-raw", "test double")(RawFeatureEncoder)


def _demo(n: int = 30) -> list[GalleryImage]:
    return [GalleryImage(p.stem, p) for p in sorted(DEMO.glob("*.jpg"))[::5][:n]]


@pytest.mark.parametrize("name", EXACT + APPROX)
def test_pipeline_coarse_scores_are_cosines(tmp_path, name):
    from cgrs.data.loader import load_images

    images = _demo()
    pipe = Pipeline(PipelineConfig(encoder="oracle-raw", index=name, cache_dir=tmp_path))
    gallery = pipe.build_index(images)
    raw = RawFeatureEncoder().raw(load_images(images))
    query_raw = raw[:4] * np.array([[3.0], [0.1], [7.0], [1.0]])  # image queries with other norms
    q = l2_normalize(query_raw)
    candidates = pipe.coarse(gallery, q, ["x"] * 4, k=5, use_rescorer=False)
    cosine = (query_raw @ raw.T) / np.outer(np.linalg.norm(query_raw, axis=1), np.linalg.norm(raw, axis=1))
    np.testing.assert_allclose(candidates.itc, np.take_along_axis(cosine, candidates.rows, axis=1), atol=1e-5)
    assert candidates.rows[:, 0].tolist() == [0, 1, 2, 3]


def test_default_parameters_follow_gallery_size():
    assert default_nlist(100) == 2 and default_nlist(51_355) == 453 and default_nlist(1_000_000) == 2000
    small, large = ivf_params(51_355), ivf_params(1_000_000)
    assert large["nlist"] > small["nlist"] and large["nprobe"] >= small["nprobe"]
    assert large["train_size"] <= 64 * large["nlist"]
    assert hnsw_params(1_000_000)["ef_construction"] <= hnsw_params(50_000)["ef_construction"]
    assert hnsw_params(5_000_000)["ef_search"] >= hnsw_params(50_000)["ef_search"]


def test_search_knobs_change_after_build(data):
    gallery, queries = data
    truth = brute_force(queries, gallery, K)[1]
    ivf = INDEXES.create("faiss-ivf", nlist=64)
    ivf.build(gallery)
    ivf.set_search(nprobe=1)
    low = recall_at_k(ivf.search(queries, K)[1], truth, K)
    ivf.set_search(nprobe=64)
    assert recall_at_k(ivf.search(queries, K)[1], truth, K) == 1.0 > low
    hnsw = INDEXES.create("faiss-hnsw", m=4, ef_construction=8)
    hnsw.build(gallery)
    hnsw.set_search(ef_search=10)
    low = recall_at_k(hnsw.search(queries, K)[1], truth, K)
    hnsw.set_search(ef_search=500)
    assert recall_at_k(hnsw.search(queries, K)[1], truth, K) >= low


@pytest.mark.parametrize("name", APPROX)
def test_saved_index_is_reused(tmp_path, data, name):
    gallery, queries = data
    options = {"m": 8, "ef_construction": 32} if name == "faiss-hnsw" else {"nlist": 32}
    first = INDEXES.create(name, **options)
    assert build_cached(first, gallery, tmp_path, "g1", name, options, min_rows=1) is False
    assert len(list(tmp_path.glob("*.index"))) == 1
    second = INDEXES.create(name, **options)
    assert build_cached(second, gallery, tmp_path, "g1", name, options, min_rows=1) is True
    np.testing.assert_array_equal(first.search(queries, K)[1], second.search(queries, K)[1])
    drop = lambda d: {k: v for k, v in d.items() if k != "train_size"}  # noqa: E731  (not kept in the file)
    assert drop(second.describe()) == drop(first.describe())
    other = INDEXES.create(name, **options)
    assert build_cached(other, gallery, tmp_path, "g2", name, options, min_rows=1) is False  # another gallery
    assert build_cached(INDEXES.create(name, **options), gallery[:100], tmp_path, "g3", name, options) is False
    assert len(list(tmp_path.glob("*.index"))) == 2  # small galleries are not saved


def test_check_recall_report(data):
    gallery, queries = data
    exact = ExactIndex()
    exact.build(gallery)
    report = check_recall(exact, gallery, queries, k=K)
    assert report.recall == 1.0 and report.n_queries == len(queries) and report.k == K
    ivf = INDEXES.create("faiss-ivf", nlist=64, nprobe=1)
    ivf.build(gallery)
    report = check_recall(ivf, gallery, None, k=K, n_queries=200)
    assert 0 < report.recall < 1 and report.n_queries == 200 and report.params["nprobe"] == 1
    assert "recall@10" in report.line()


def test_cli_index_check_recall(tmp_path):
    from typer.testing import CliRunner

    from cgrs.cli import app

    folder = tmp_path / "gallery"
    folder.mkdir()
    for image in _demo(25):
        (folder / image.path.name).write_bytes(image.path.read_bytes())
    result = CliRunner().invoke(app, ["index", "--data", str(folder), "--encoder", "oracle-raw", "--index", "faiss-ivf",
                                      "--set", "index_options.nprobe=2", "--cache-dir", str(tmp_path / "cache"), "--check-recall"])
    assert result.exit_code == 0, result.output
    assert "faiss-ivf recall@10 vs exact" in result.output and "'nprobe': 2" in result.output
    bad = CliRunner().invoke(app, ["index", "--data", str(folder), "--encoder", "oracle-raw",
                                   "--set", "index_options.ef_search=5", "--cache-dir", str(tmp_path / "cache")])
    # a DataError naming the option the exact index lacks (``cgrs.cli.main``: one line, exit 2)
    assert isinstance(bad.exception, DataError) and "ef_search" in str(bad.exception)
