"""Search by place, time and example (issue 22), through the library and the CLI, on real demo images
carrying EXIF GPS and capture times written by the test: filters restrict the rows the index scans
(not a cut of the top-20), search by example finds the image itself then its rotated copy, and
near-duplicates collapse."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cgrs import Retriever
from cgrs.errors import DataError
from conftest import DEMO, run_cli
from test_metadata import _dms

QUERY = "many boats are in a harbor"


def _with_exif(source: Path, target: Path, lat=None, lon=None, taken=None) -> None:
    exif = Image.Exif()
    if lat is not None:
        exif.get_ifd(0x8825).update({1: "N" if lat >= 0 else "S", 2: _dms(lat), 3: "E" if lon >= 0 else "W", 4: _dms(lon)})
    if taken is not None:
        exif.get_ifd(0x8769)[0x9003] = taken
    target.parent.mkdir(parents=True, exist_ok=True)
    Image.open(source).convert("RGB").save(target, exif=exif, quality=95)


@pytest.fixture(scope="module")
def tagged(tmp_path_factory) -> Path:
    """80 demo images: 10 forests near Munich (taken in May 2024, in folder site-a), 4 beaches across the
    antimeridian (Fiji), 6 harbours far away (Sydney), 60 others without any metadata."""
    root = tmp_path_factory.mktemp("tagged")
    images = sorted((DEMO / "images").glob("*.jpg"))
    pick = (lambda cls, n: [p for p in images if p.stem.rstrip("0123456789") == cls][:n])
    for i, p in enumerate(pick("forest", 10)):
        _with_exif(p, root / "site-a" / p.name, 48.10 + i * 0.001, 11.50, f"2024:05:{10 + i:02d} 12:00:00")
    for i, p in enumerate(pick("beach", 4)):
        _with_exif(p, root / "fiji" / p.name, -17.0, 179.7 if i % 2 else -179.7)
    for p in pick("harbor", 6):
        _with_exif(p, root / "sydney" / p.name, -33.85, 151.2, "2023:01:01 08:00:00")
    used = {q.name for q in root.rglob("*.jpg")}
    for p in [p for p in images if p.name not in used][:60]:
        _with_exif(p, root / "rest" / p.name)
    return root


@pytest.fixture(scope="module")
def retriever(tagged, tmp_path_factory):
    with Retriever(cache_dir=tmp_path_factory.mktemp("cache")) as r:
        r.index(tagged, progress=False)
        yield r


def _ids(hits) -> list[str]:
    return [h.image_id for h in hits]


def test_a_filter_restricts_the_rows_before_the_top_k(retriever):
    forests = {i for i in retriever.gallery.ids if i.startswith("site-a/")}
    assert len(forests) == 10
    unfiltered = retriever.search(QUERY, k=20)
    assert not forests <= set(_ids(unfiltered))   # post-filtering the top-20 would lose some of the ten
    near = retriever.search(QUERY, k=10, where={"near": (48.1, 11.5), "within_km": 2})
    assert set(_ids(near)) == forests and [h.final_rank for h in near] == list(range(1, 11))
    assert near.without_meta == 60   # the images without GPS cannot match a place filter
    assert all(h.lat == pytest.approx(48.1, abs=0.02) and h.taken_at.startswith("2024-05") for h in near)
    # the same ten by time and by folder; a filter nothing passes gives no hits
    assert set(_ids(retriever.search(QUERY, k=10, where={"after": "2024-05-01", "before": "2024-05-31"}))) == forests
    assert set(_ids(retriever.search(QUERY, k=50, where={"folder": "site-a"}))) == forests
    assert len(retriever.search(QUERY, where={"near": (0.0, 0.0), "within_km": 1})) == 0
    for bad, culprit in (({"nerar": (1, 2)}, "nerar"), ({"within_km": 2}, "within_km"), ({"after": "May"}, "after")):
        with pytest.raises(DataError, match=culprit) as info:
            retriever.search(QUERY, where=bad)
        assert "Value error" not in str(info.value)


def test_a_box_across_the_antimeridian(retriever):
    fiji = retriever.search(QUERY, k=10, where={"bbox": (179.0, -18.0, -179.0, -16.0)})
    assert sorted(_ids(fiji)) == sorted(i for i in retriever.gallery.ids if i.startswith("fiji/"))
    assert all(abs(h.lon) > 179 for h in fiji)


def test_min_score_cuts_the_fused_results(retriever):
    hits = retriever.search(QUERY, k=20)
    cut = hits[5].final_score
    kept = retriever.search(QUERY, k=20, where={"min_score": cut})
    assert _ids(kept) == [h.image_id for h in hits if h.final_score >= cut]


def test_search_by_example_finds_the_image_then_its_rotated_copy(retriever, tmp_path):
    target = next(im for im in retriever.gallery.images if im.image_id.startswith("sydney/"))
    hits = retriever.search(image=target.image_id, k=3)
    assert hits[0].image_id == target.image_id and hits.fusion.alpha == 1.0 and hits[0].final_score is not None
    rotated = tmp_path / "rotated.jpg"
    Image.open(target.path).rotate(90).save(rotated, quality=95)
    with Retriever(cache_dir=retriever.config.cache_dir) as r:   # the rotated copy joins the gallery
        r.index([*[im.path for im in retriever.gallery.images], rotated], progress=False)
        hits = r.search(image=str(target.path), k=2)              # a file, found by its content
        assert [Path(h.path).name for h in hits] == [Path(target.path).name, "rotated.jpg"]
    # text and an example together: captions still fuse with the text, at the text's alpha
    both = retriever.search(QUERY, image=target.image_id, k=5)
    assert both.fusion == retriever.search(QUERY, k=5).fusion


def test_dedupe_hides_near_duplicates(retriever):
    plain = retriever.search(QUERY, k=10)
    deduped = retriever.search(QUERY, k=10, dedupe=0.9)
    assert deduped.hidden > 0 and len(deduped) == 10
    vectors = retriever.gallery.vectors
    rows = [retriever.gallery.row_of[h.image_id] for h in deduped]
    cosines = vectors[rows] @ vectors[rows].T
    assert (cosines[~np.eye(len(rows), dtype=bool)] < 0.9).all()
    assert _ids(deduped)[0] == _ids(plain)[0]


def test_cli_filters_example_and_json(tagged, tmp_path):
    cache = tmp_path / "cache"
    result = run_cli(["search", QUERY, "--data", tagged, "--cache-dir", cache, "--near", "48.1,11.5", "--within", "2",
                      "-k", "10", "--json"])
    assert result.code == 0, result.output
    answer = json.loads(result.stdout)
    assert len(answer["hits"]) == 10 and all(h["image_id"].startswith("site-a/") for h in answer["hits"])
    assert all(Path(h["path"]).is_file() and h["lat"] is not None for h in answer["hits"])
    assert answer["without_metadata"] == 60 and answer["alpha_source"]
    bad = run_cli(["search", QUERY, "--data", tagged, "--cache-dir", cache, "--near", "48.1"])
    assert bad.code == 2 and "--near" in bad.stderr and "Traceback" not in bad.stderr
    by_example = run_cli(["search", "--image", str(next((tagged / "sydney").iterdir())), "--data", tagged,
                          "--cache-dir", cache, "-k", "1", "--json"])
    assert by_example.code == 0 and json.loads(by_example.stdout)["hits"][0]["image_id"].startswith("sydney/")
