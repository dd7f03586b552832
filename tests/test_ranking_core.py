"""The ranking core: one path from candidates to hits, whatever the entry point.

The same 20 queries go through the library (``Retriever``), the CLI (``cgrs search --json``) and the
HTTP API over the embedded default on 24 real demo images; orders and scores must be identical.
The README's Python example is extracted and run as it is written (on the demo gallery).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from cgrs import Candidates, Hit, Retriever
from cgrs.errors import DataError
from cgrs.fusion import MISSING_CAPTION_SCORE, rank_candidates
from conftest import REPO, run_cli

K = 10


def _texts(gallery: Path, n: int = 20) -> list[str]:
    records = [json.loads(line) for line in (gallery / "captions.jsonl").read_text().splitlines()]
    return [records[i % len(records)]["captions"][i // len(records)] for i in range(n)]


def _key(hit: dict | Hit) -> tuple:
    h = hit.as_dict() if isinstance(hit, Hit) else hit
    return (h["image_id"], h["coarse_rank"], h["final_rank"])


def _scores(hit: dict | Hit) -> list[float]:
    h = hit.as_dict() if isinstance(hit, Hit) else hit
    return [h["coarse_score"], -9.0 if h["caption_score"] is None else h["caption_score"], h["final_score"]]


@pytest.mark.slow
def test_library_cli_and_http_api_rank_alike(small_gallery, tmp_path):
    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from cgrs.server.app import create_app

    texts = _texts(small_gallery)
    cache = tmp_path / "cache"
    with Retriever(cache_dir=cache, top_k=K) as retriever:
        retriever.index(small_gallery)
        library = retriever.search(texts, k=K)
        app = create_app(retriever.pipeline, retriever.gallery)
        with TestClient(app) as client:
            served = [client.get("/api/search", params={"q": text, "k": K}).json()["hits"] for text in texts]

    result = run_cli(["search", *texts, "--data", small_gallery, "--cache-dir", cache, "--top-k", K,
                      "--json", "-k", K])
    assert result.code == 0, result.output
    cli = [answer["hits"] for answer in json.loads(result.stdout)]

    assert len(library) == len(served) == len(cli) == len(texts)
    for lib, api, line in zip(library, served, cli):
        assert [_key(h) for h in lib] == [_key(h) for h in api] == [_key(h) for h in line]
        np.testing.assert_allclose([_scores(h) for h in api], [_scores(h) for h in lib], atol=1e-5)
        np.testing.assert_allclose([_scores(h) for h in line], [_scores(h) for h in lib], atol=1e-5)
        assert [h.caption for h in lib] == [h["caption"] for h in api] == [h["caption"] for h in line]
    # reranking happened: some query's final order differs from its coarse order
    assert any(h.coarse_rank != h.final_rank for hits in library for h in hits)


def _calibrate(retriever, alpha: float, normalization: str) -> None:
    """Write a calibration of the retriever's triple into its cache folder, choosing ``normalization``."""
    from cgrs.fusion.calibration import CALIBRATION_FILE, calibration_key, write_calibration
    from test_calibration import _result

    pipe = retriever.pipeline
    key = calibration_key(pipe.config, pipe.captioner, pipe.encoder, pipe.text_encoder.id)
    by_norm = {"none": {"alpha": 0.9, "objective": 50.0}, normalization: {"alpha": alpha, "objective": 51.0}}
    write_calibration(_result(key, alpha, normalization, by_norm), pipe.config.cache_dir / CALIBRATION_FILE)


@pytest.mark.slow
def test_a_calibrated_zscore_and_an_explicit_alpha_rank_alike_everywhere(small_gallery, tmp_path):
    """Issue 20.1's drift: a calibration that picks z-score is used with its own alpha, and an explicit
    alpha comes with the configured normalisation, in the library, the CLI and the HTTP API alike."""
    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from cgrs.server.app import create_app

    texts, cache = _texts(small_gallery, 6), tmp_path / "cache"
    with Retriever(cache_dir=cache, top_k=K) as retriever:
        retriever.index(small_gallery, progress=False)
        _calibrate(retriever, 0.6, "zscore")
        for alpha, expected in ((None, (0.6, "zscore")), (0.5, (0.5, "none"))):
            library = retriever.search(texts, k=K, alpha=alpha)
            assert (library[0].fusion.alpha, library[0].fusion.normalization) == expected
            ranked = retriever.rank(texts, k=K, alpha=alpha)
            assert (ranked.alpha, ranked.normalization) == expected
            with TestClient(create_app(retriever.pipeline, retriever.gallery)) as client:
                params = {"k": K} if alpha is None else {"k": K, "alpha": alpha}
                served = [client.get("/api/search", params={"q": text, **params}).json()["hits"] for text in texts]
            flags = [] if alpha is None else ["--alpha", str(alpha)]
            result = run_cli(["search", *texts, "--data", small_gallery, "--cache-dir", cache, "--top-k", K, "--json",
                              "-k", K, *flags])
            assert result.code == 0, result.output
            cli = [answer["hits"] for answer in json.loads(result.stdout)]
            for lib, api, line in zip(library, served, cli):
                assert [_key(h) for h in lib] == [_key(h) for h in api] == [_key(h) for h in line]
                np.testing.assert_allclose([_scores(h) for h in api], [_scores(h) for h in lib], atol=1e-5)
                np.testing.assert_allclose([_scores(h) for h in line], [_scores(h) for h in lib], atol=1e-5)


@pytest.mark.slow
def test_readme_python_example_runs(demo_dir, demo_cache, tmp_path, monkeypatch, capsys):
    readme = (REPO / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert blocks, "README has no python block"
    code = blocks[0]
    assert len([line for line in code.splitlines() if line.strip()]) <= 5
    assert '"my_images/"' in code  # the placeholder a user replaces with their folder
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CGRS_CACHE_DIR", str(demo_cache))     # the default cache: the demo embedded once per session
    exec(compile(code.replace('"my_images/"', repr(str(demo_dir))), "README.md", "exec"), {})
    printed = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert len(printed) == 5 and [line.split()[0] for line in printed] == ["1", "2", "3", "4", "5"]
    ids = {json.loads(line)["image"] for line in (demo_dir / "captions.jsonl").read_text().splitlines()}
    paths = [Path(line.split()[1]) for line in printed]           # each hit names its file
    assert all(p.is_absolute() and p.is_file() and f"images/{p.name}" in ids for p in paths)


def test_one_string_is_one_query_and_k_must_be_positive(small_gallery, tmp_path):
    with Retriever(cache_dir=tmp_path, captioner="retrieval") as retriever:
        with pytest.raises(DataError, match="Retriever.index"):
            retriever.search("boats")
        retriever.index(small_gallery)
        hits = retriever.search("boats", k=3)
        assert len(hits) == 3 and all(isinstance(h, Hit) for h in hits)
        assert [h.final_rank for h in hits] == [1, 2, 3]
        many = retriever.search(["boats", "a river"], k=2)
        assert len(many) == 2 and all(len(h) == 2 for h in many)
        for bad in (0, -1, "five", 2.5):
            with pytest.raises(DataError, match="k must be a positive integer"):
                retriever.search("boats", k=bad)
        for bad in ("", "   ", []):
            with pytest.raises(DataError):
                retriever.search(bad)


def test_rank_candidates_is_the_fusion():
    rows = np.array([[4, 9, 2], [1, 2, 3]])
    coarse = np.array([[0.9, 0.5, 0.1], [0.3, 0.3, 0.3]], np.float32)
    caption = np.array([[0.0, 1.0, MISSING_CAPTION_SCORE], [0.2, 0.2, 0.2]], np.float32)
    ranked = rank_candidates(Candidates(rows, coarse, coarse, caption), alpha=0.3)
    assert ranked.rows.tolist() == [[9, 4, 2], [1, 2, 3]]  # equal fused scores keep the coarse order
    assert ranked.coarse_rank.tolist() == [[2, 1, 3], [1, 2, 3]]
    np.testing.assert_allclose(ranked.final[0], [0.3 * 0.5 + 0.7, 0.27, 0.03 - 0.7], rtol=1e-6)
    assert ranked.normalization == "none"
    hits = ranked.hits(0, [f"img{i}" for i in range(10)])
    assert hits[2].caption_score is None and hits[0].image_id == "img9" and hits[0].final_rank == 1
    rescored = rank_candidates(Candidates(rows, coarse * 10, coarse, caption, rescored=True), alpha=0.3)
    assert rescored.normalization == "minmax"  # "auto" with a rescorer
    assert rank_candidates(Candidates(rows, coarse, coarse, caption), alpha=1.0).rows.tolist() == rows.tolist()
