"""The HTML report for real: ``cgrs evaluate --report DIR`` with the embedded default on the demo
gallery (UCM-Captions val), then the page in headless Chromium (it renders, every image loads, no
console errors). The stores are the session's ``demo_cache``, so the 210 images are embedded once.

A screenshot goes to the test's tmp folder, and to docs/report.png with CGRS_UPDATE_SCREENSHOT=1.
"""

from __future__ import annotations

import os
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest
from typer.testing import CliRunner

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow  # embeds 210 images with the 4-view lite encoder (once per pytest cache), renders


@pytest.fixture(scope="module")
def cache_dir(demo_cache) -> Path:
    return demo_cache


@pytest.fixture(scope="module")
def report_dir(demo_dir, cache_dir, tmp_path_factory) -> Path:
    from cgrs.cli import app

    out = tmp_path_factory.mktemp("report") / "report"
    cache = cache_dir
    args = ["evaluate", "--data", str(demo_dir), "--split", "val", "--t2i-only", "--cache-dir", str(cache),
            "--device", "cpu", "--report", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (out / "index.html").is_file()
    return out


class _Images(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.src: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.src.append(dict(attrs)["src"])


def test_evaluate_report_content(report_dir, demo_dir, cache_dir):
    from cgrs.data import read_captions_jsonl
    from cgrs.report.build import unique_sentences

    text = (report_dir / "index.html").read_text(encoding="utf-8")
    parser = _Images()
    parser.feed(text)
    assert all((report_dir / src).is_file() for src in parser.src)
    for name in ("recall_curves.png", "per_class.png", "alpha_sweep.png"):
        assert name in parser.src
    dataset = read_captions_jsonl(demo_dir, split="val")
    ids = {image.image_id for image in dataset.images}
    assert text.count('class="query"') == 12
    shown = [src for src in parser.src if src.startswith("thumbs/")]
    assert shown and all(any(src.startswith(f"thumbs/{i}-") for i in ids) for src in shown)
    assert "Alpha from:" in text and ("calibrated for" in text or "the paper's default" in text)
    if "alpha 1: captions do not change the order" in text:      # the calibrated default: one row per query
        assert text.count('class="row"') == 12 and "top-5 (coarse = reranked)" in text and "reranked top-5" not in text
    else:
        assert "reranked top-5" in text and "coarse top-5" in text
    assert "relevant" in text and "Recall per class (strict protocol)" in text
    assert "<h2>Timings</h2>" in text and "embed gallery" in text
    for folder in (REPO, demo_dir, cache_dir, report_dir, Path.home()):   # no install, data or home folder named
        assert str(folder) not in text, folder
    # the sampled queries' sentences are the caption of one image only (no duplicate-caption ambiguity)
    unique = dict(zip((q.query_id for q in dataset.queries), unique_sentences(dataset)))
    sampled = re.findall(r'data-query-id="([^"]+)"', text)
    assert len(sampled) == 12 and all(unique[q] for q in sampled)
    assert "whose sentence is the caption of one image only" in text


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason=f"Chromium not found at {CHROMIUM}: install it with "
                    "`apt-get update && apt-get install -y chromium` (or `make chromium`)")
def test_report_renders_in_chromium(report_dir, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
        failed: list[str] = []
        page.on("requestfailed", lambda request: failed.append(request.url))
        page.goto((report_dir / "index.html").as_uri())
        page.wait_for_load_state("load")
        page.wait_for_function("Array.from(document.images).every(i => i.complete)", timeout=60_000)
        widths = page.eval_on_selector_all("img", "imgs => imgs.map(i => [i.getAttribute('src'), i.naturalWidth])")
        assert len(widths) > 20
        assert [src for src, width in widths if not width > 0] == []
        assert page.locator(".query").count() == 12
        assert page.locator(".cand.rel").count() >= 1     # relevant images are marked
        assert page.inner_text("h1").startswith("cgrs report: demo:val")
        shot = tmp_path / "report.png"
        page.screenshot(path=str(shot), full_page=False)
        assert shot.stat().st_size > 20_000
        if os.environ.get("CGRS_UPDATE_SCREENSHOT") == "1":   # refresh the docs picture on purpose only
            from PIL import Image

            page.set_viewport_size({"width": 1280, "height": 1800})
            page.screenshot(path=str(shot), full_page=False)
            Image.open(shot).convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE) \
                .save(REPO / "docs" / "report.png", optimize=True)
        browser.close()
    assert not errors, errors
    assert not failed, failed


def test_demo_states_its_alpha_and_writes_the_report(cache_dir, tmp_path):
    from cgrs.cli import app
    from cgrs.fusion.calibration import PAPER_ALPHA

    result = CliRunner().invoke(app, ["demo", "--cache-dir", str(cache_dir), "--device", "cpu", "--output", str(tmp_path)])
    assert result.exit_code == 0, result.output
    said = " ".join(result.output.split())
    assert "fusion: alpha" in said and ("calibrated for" in said or f"alpha {PAPER_ALPHA} (the paper's default" in said)
    report_md = (tmp_path / "REPORT.md").read_text()
    assert "alpha from:" in report_md and "[index.html](index.html)" in report_md
    page = (tmp_path / "index.html").read_text()
    assert "Alpha from:" in page and page.count('class="query"') == 12
