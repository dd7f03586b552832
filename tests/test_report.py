"""The HTML report writer on a tiny hand-made case: files, thumbnails, marks, escaping; the query
sample and per-class recall helpers."""

from __future__ import annotations

from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import cgrs
from cgrs.fusion import Hit
from cgrs.metrics import RecallResult
from cgrs.pipeline.evaluate import EvalReport, SweepResult
from cgrs.report import QueryExample, RankedImage, ReportData, plots, write_report
from cgrs.report.build import per_class_recall, pick_queries, unique_sentences
from cgrs.report.html import _finalize


class _Tags(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def _image(path: Path, color: tuple[int, int, int], size=(256, 200)) -> Path:
    Image.new("RGB", size, color).save(path)
    return path


def _recall(**values: float) -> RecallResult:
    return RecallResult({int(k[1:]): v for k, v in values.items()}, 10)


def _case(tmp_path: Path, alpha: float = 0.5) -> ReportData:
    src = tmp_path / "src"
    src.mkdir(exist_ok=True)
    paths = {name: _image(src / f"{name}.png", color)
             for name, color in [("harbor1", (10, 60, 200)), ("harbor2", (20, 80, 180)), ("beach3", (230, 210, 150)),
                                 ("forest4", (20, 120, 30)), ("river5", (40, 90, 160)), ('odd <id> & "6"', (90, 90, 90))]}
    ids = list(paths)

    def item(i: int, coarse_rank: int, final_rank: int, relevant=False, caption=None, missing=False) -> RankedImage:
        hit = Hit(image_id=ids[i], coarse_score=0.5 - 0.01 * coarse_rank, caption_score=None if caption is None else 0.4,
                  final_score=0.45 - 0.01 * final_rank, coarse_rank=coarse_rank, final_rank=final_rank, caption=caption)
        return RankedImage(hit, relevant, None if missing else paths[ids[i]])

    examples = [
        QueryExample("harbor1#0", "boats <script>alert(1)</script> in a harbor", ["harbor1"],
                     [item(2, 1, 3), item(0, 2, 1, True), item(1, 3, 2), item(3, 4, 4), item(4, 5, 5)],
                     [item(0, 2, 1, True, "many boats\nsome piers"), item(1, 3, 2, caption="<b>boats</b>"),
                      item(2, 1, 3, caption="a beach"), item(3, 4, 4, caption="trees"), item(5, 6, 5, caption=None, missing=True)],
                     "reranking moved the first relevant image up: rank 2 -> rank 1"),
        QueryExample("beach3#1", "a sandy beach", ["beach3"],
                     [item(2, 1, 1, True), item(4, 2, 2)], [item(2, 1, 1, True, "a beach"), item(4, 2, 2, caption="a river")]),
    ]
    sweep = SweepResult([0.0, 0.5, 1.0], {"strict": {"R@1": [10.0, 20.0, 15.0], "R@5": [40.0, 50.0, 45.0]}},
                        {"strict": {"R@1": 15.0, "R@5": 45.0}})
    evaluation = EvalReport(
        "tiny:val", {}, (1, 5),
        {"text_to_image": {"strict": {"coarse": _recall(R1=15.0, R5=45.0), "reranked": _recall(R1=20.0, R5=50.0)}},
         "image_to_text": {"strict": {"coarse": _recall(R1=33.0, R5=66.0), "reranked": _recall(R1=31.0, R5=77.0)}}},
        {"strict": {"R@1": 40.0, "R@5": 90.0}}, {"embed_gallery": 1.25, "caption": 0.5, "captions_new": 6},
        2, 6, {"alpha": alpha, "normalization": "none", "source": f"calibrated: {tmp_path}/calibration.json"})
    return ReportData(
        title="tiny report", evaluation=evaluation,
        models={"encoder": f"hf:{tmp_path}/models/clip@abc", "captioner": "retrieval:y", "sentence encoder": "minilm:z"},
        top_k=20, curve_ks=[1, 2, 3, 4, 5],
        curves={"strict": {"coarse": [15, 25, 35, 40, 45], "reranked": [20, 30, 40, 45, 50]}},
        per_class={"harbor": {"coarse": {"R@1": 0.0, "R@5": 100.0}, "reranked": {"R@1": 100.0, "R@5": 100.0}},
                   "beach": {"coarse": {"R@1": 100.0, "R@5": 100.0}, "reranked": {"R@1": 100.0, "R@5": 100.0}}},
        per_class_protocol="strict", sweep=sweep, examples=examples, relevance_protocol="strict",
        sampling="2 queries drawn by hand.", notes=[f"gallery read from {tmp_path}/src"])


def test_write_report_files_and_marks(tmp_path):
    data = _case(tmp_path)
    page = write_report(data, tmp_path / "report")
    assert page == tmp_path / "report" / "index.html"
    text = page.read_text(encoding="utf-8")
    parser = _Tags()
    parser.feed(text)

    images = [attrs["src"] for tag, attrs in parser.tags if tag == "img"]
    assert images, "no images in the report"
    for src in images:                               # every picture is a file of the folder: self-contained
        assert not src.startswith(("http:", "https:", "/", "data:")), src
        assert (page.parent / src).is_file(), src
    assert {"recall_curves.png", "per_class.png", "alpha_sweep.png"} <= set(images)
    thumbs = [src for src in images if src.startswith("thumbs/")]
    assert len(set(thumbs)) == 5                     # five distinct images have a file; the sixth has none
    for src in set(thumbs):
        with Image.open(page.parent / src) as thumb:
            assert thumb.format == "JPEG" and max(thumb.size) == 160
    assert "no image" in text                        # the candidate without a file gets a placeholder, not a broken <img>
    assert not any(tag in ("script", "link") for tag, _ in parser.tags)   # no script, no external stylesheet

    # relevant images are marked in both rows; moves and captions are shown
    rel = [attrs for tag, attrs in parser.tags if tag == "div" and "rel" in (attrs.get("class") or "").split()]
    assert [a["data-image-id"] for a in rel] == ["harbor1", "harbor1", "beach3", "beach3"]
    assert "#1 (was #2)" in text and "many boats" in text and "some piers" in text
    assert text.count('class="query"') == 2 and "coarse top-5" in text and "reranked top-5" in text
    assert "alpha 0.5" in text and "2 queries drawn by hand." in text


def test_report_escapes_user_and_model_text(tmp_path):
    text = write_report(_case(tmp_path), tmp_path / "report").read_text(encoding="utf-8")
    parser = _Tags()
    parser.feed(text)
    assert "<script>alert(1)</script>" not in text and "&lt;script&gt;" in text
    assert "<b>boats</b>" not in text and "&lt;b&gt;boats&lt;/b&gt;" in text       # a caption is text, never markup
    assert "odd &lt;id&gt; &amp; &#34;6&#34;" in text
    ids = {attrs["data-image-id"] for tag, attrs in parser.tags if tag == "div" and "data-image-id" in attrs}
    assert 'odd <id> & "6"' in ids                                                 # quotes escaped inside attributes


def test_report_names_no_absolute_path(tmp_path):
    text = write_report(_case(tmp_path), tmp_path / "report").read_text(encoding="utf-8")
    assert str(tmp_path) not in text and str(Path(cgrs.__file__).parent) not in text
    assert "calibrated: calibration.json" in text and "clip@abc" in text      # the file's name stays
    assert "http://example.org/a" in _finalize("see http://example.org/a")    # a URL is no path
    assert _finalize(str(Path(cgrs.__file__).parent / "assets" / "calibration.json")) == "cgrs/assets/calibration.json"


def test_report_tables_timings_and_image_to_text(tmp_path):
    text = write_report(_case(tmp_path), tmp_path / "report").read_text(encoding="utf-8")
    assert "image to text" in text and "77.00" in text and "text to image" in text
    assert "maximum achievable" in text
    assert "<h2>Timings</h2>" in text and "embed gallery" in text and "1.25" in text and ">6<" in text


def test_report_with_alpha_1_shows_one_row_and_says_why(tmp_path):
    text = write_report(_case(tmp_path, alpha=1.0), tmp_path / "report").read_text(encoding="utf-8")
    assert "alpha 1: captions do not change the order" in text
    assert text.count('class="row"') == 2                             # one row per query
    assert "reranked top-5" not in text and "(was #" not in text
    assert text.count("<td class=\"l\">coarse = reranked (alpha 1)</td>") == 2   # one row per direction, not two
    assert "<td class=\"l\">reranked</td>" not in text and "caption" in text


def test_plots_integer_k_ticks_and_legend_off_the_bars(tmp_path, monkeypatch):
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figures.append(fig) or Path(path))
    plots.recall_curves([1, 2, 3, 4, 5, 6, 7], {"strict": {"coarse": [10, 20, 30, 40, 50, 60, 70]}}, tmp_path / "c.png")
    ticks = figures[0].axes[0].get_xticks()
    assert len(ticks) > 1 and all(float(t).is_integer() for t in ticks)
    per_class = {c: {"coarse": {"R@5": 100.0}, "reranked": {"R@5": 100.0}} for c in ("a", "b", "c")}
    plots.per_class_bars(per_class, "R@5", tmp_path / "b.png", "full bars")
    fig = figures[1]
    fig.canvas.draw()
    ax = fig.axes[0]
    legend = ax.get_legend().get_window_extent()
    assert legend.y0 >= ax.get_window_extent().y1 - 1             # above the axes: no bar (100%) under it
    assert all(not legend.overlaps(bar.get_window_extent()) for bar in ax.patches)


def test_no_matplotlib_in_the_pipeline_package():
    pipeline = Path(cgrs.__file__).parent / "pipeline"
    assert [p.name for p in pipeline.rglob("*.py") if "matplotlib" in p.read_text()] == []


def test_write_report_without_optional_parts(tmp_path):
    data = _case(tmp_path)
    data.sweep, data.per_class, data.curves, data.examples = None, {}, {}, []
    page = write_report(data, tmp_path / "bare")
    text = page.read_text(encoding="utf-8")
    assert "<img" not in text
    assert not (page.parent / "alpha_sweep.png").exists()
    assert "Recall@K" in text


def test_pick_queries_mixes_up_down_and_random():
    coarse = np.array([3, 0, 0, 5, -1, 2, 1, 0, 4, 0])
    final = np.array([0, 2, 0, 1, 0, 2, 3, -1, 4, 0])   # up: 0, 3, 4; down: 1, 6, 7; same: 2, 5, 8, 9
    picks = pick_queries(coarse, final, 6, seed=1)
    assert picks == pick_queries(coarse, final, 6, seed=1)
    qs = [q for q, _ in picks]
    assert len(qs) == 6 and qs == sorted(qs)
    assert len(set(qs) & {0, 3, 4}) >= 2 and len(set(qs) & {1, 6, 7}) >= 2  # a third each, the rest at random
    notes = dict(picks)
    for q in qs:
        if q == 4:
            assert notes[q] == "reranking moved the first relevant image up: not in the list -> rank 1"
        elif q == 7:
            assert notes[q] == "reranking moved the first relevant image down: rank 1 -> not in the list"
    assert len(pick_queries(coarse, final, 50)) == 10


def test_per_class_recall():
    ranks = {"coarse": np.array([0, 3, -1, 0]), "reranked": np.array([1, 0, 0, 0])}
    out = per_class_recall(ranks, ["a", "a", "b", "b"], (1, 5))
    assert out["a"]["coarse"] == {"R@1": 50.0, "R@5": 100.0}
    assert out["b"]["coarse"] == {"R@1": 50.0, "R@5": 50.0}
    assert out["a"]["reranked"] == {"R@1": 50.0, "R@5": 100.0}
    assert out["b"]["reranked"] == pytest.approx({"R@1": 100.0, "R@5": 100.0})


def test_pick_queries_prefers_unseen_groups():
    coarse = np.zeros(8, dtype=np.int64)
    final = np.zeros(8, dtype=np.int64)
    groups = ["a", "a", "a", "a", "b", "b", "c", "c"]
    qs = [q for q, _ in pick_queries(coarse, final, 3, seed=0, groups=groups)]
    assert sorted({groups[q] for q in qs}) == ["a", "b", "c"]


def test_unique_sentences_marks_captions_of_one_image():
    from cgrs.data import Dataset, GalleryImage, Query

    images = [GalleryImage(i, Path(f"{i}.jpg")) for i in ("a", "b", "c")]
    queries = [Query("a#0", "A plane.", "a"), Query("b#0", "a  plane", "b"), Query("c#0", "a plane", "c"),
               Query("a#1", "two planes near a hangar", "a"), Query("c#1", "a river", "c"), Query("c#2", "A river!", "c")]
    assert unique_sentences(Dataset("d", images, queries)).tolist() == [False, False, False, True, True, True]
