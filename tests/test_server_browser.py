"""End to end in a real browser: the server on the demo gallery, the page in headless Chromium.

Types a query, waits for the grid, checks the first result and its caption against the API, moves
the alpha slider and checks the new order is the API's order for that alpha, toggles the coarse
order, and saves a screenshot (the test's tmp folder; docs/screenshot.png with CGRS_UPDATE_SCREENSHOT=1).

The server is the real ``cgrs serve`` in a subprocess: with the embedded defaults once they ship
(``cgrs/assets/lite``), with a tiny random CLIP and a class-name captioner until then.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cgrs.captioners import CAPTIONERS, Captioner, CaptionOutcome

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
REPO = Path(__file__).resolve().parents[1]
QUERY = "many boats moored in a harbor next to the piers"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,  # a server process and a browser: about 30-60 s on 2 shared cores
    pytest.mark.skipif(not CHROMIUM.exists(), reason=f"Chromium not found at {CHROMIUM}: install it with "
                       "`apt-get update && apt-get install -y chromium` (or `make chromium`)"),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_healthy(base: str, proc: subprocess.Popen | None = None, timeout: float = 600) -> None:
    import httpx

    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"cgrs serve exited with {proc.returncode}:\n{proc.stderr.read()[-3000:]}")
        try:
            if httpx.get(base + "/api/health", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise AssertionError(f"the server at {base} was not healthy after {timeout:.0f}s")


def _defaults_shipped() -> bool:
    return (REPO / "src" / "cgrs" / "assets" / "lite").is_dir()


class ClassNameCaptioner(Captioner):
    """Stand-in captioner (until the embedded defaults ship): the UCM class of the image id."""

    id, prompt, batch_size = "browser-test-classname", "describe the scene", 256

    def caption_batch(self, jobs):
        return [CaptionOutcome(j.key, text=f"an aerial photograph of {re.sub(r'[0-9]+$', '', j.image_id)}")
                for j in jobs]


if "browser-test" not in CAPTIONERS.names():  # importing this module in the server process registers it
    CAPTIONERS.register("browser-test", "test captioner: the image's class name")(ClassNameCaptioner)

# The real ``cgrs serve`` command line, in a fresh interpreter that first imports this module.
BOOTSTRAP = ("import sys; sys.path.insert(0, {tests!r}); import test_server_browser; "
             "from cgrs.cli import main; sys.argv = ['cgrs'] + sys.argv[1:]; main()")


@pytest.fixture(scope="module")
def server(tmp_path_factory, request):
    """The base URL of ``cgrs serve`` on the demo gallery: the embedded defaults once they ship,
    a tiny random CLIP and the class-name captioner until then."""
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    if _defaults_shipped():
        cache, flags = request.getfixturevalue("demo_cache"), []   # the 210 images embedded once per session
    else:
        cache, flags = None, ["--encoder", f"hf:{request.getfixturevalue('tiny_clip')}", "--captioner", "browser-test"]
    cache = cache or tmp_path_factory.mktemp("browser_cache")
    flags = ["serve", "--port", str(port), "--log-level", "warning", "--cache-dir", str(cache), *flags]
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    proc = subprocess.Popen([sys.executable, "-c", BOOTSTRAP.format(tests=str(Path(__file__).parent)), *flags],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        _wait_healthy(base, proc)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


def _update_doc_picture(shot: Path, name: str) -> None:
    """Copy a screenshot into docs/ with CGRS_UPDATE_SCREENSHOT=1 only (the pictures change on purpose)."""
    if os.environ.get("CGRS_UPDATE_SCREENSHOT") == "1":
        from PIL import Image

        # a 256-colour palette keeps the page legible at a third of the size
        Image.open(shot).convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE) \
            .save(REPO / "docs" / name, optimize=True)


def _dom_order(page) -> list[str]:
    return page.eval_on_selector_all(".card", "cards => cards.map(c => c.dataset.imageId)")


def test_search_page_end_to_end(server, browser, tmp_path):
    import httpx

    api = httpx.Client(base_url=server, timeout=60)
    health = api.get("/api/health").json()
    k, alpha0 = health["top_k"], health["alpha"]

    page = browser.new_page(viewport={"width": 1360, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(server + "/")
    page.wait_for_selector("body[data-ready='1']")
    assert float(page.input_value("#alpha")) == pytest.approx(alpha0)
    assert page.inner_text("#alpha-note") == health["alpha_note"]  # the alpha and its source, in words
    assert "/" not in health["alpha_source"]

    # type a query, wait for the grid
    page.fill("#q", QUERY)
    page.press("#q", "Enter")
    page.wait_for_function(f"document.querySelectorAll('.card').length === {k}", timeout=60_000)
    expected = api.get("/api/search", params={"q": QUERY, "k": k, "alpha": alpha0}).json()
    first = page.locator(".card").first
    assert first.get_attribute("data-image-id") == expected["hits"][0]["image_id"]
    lines = lambda text: [line.strip() for line in text.splitlines() if line.strip()]  # noqa: E731
    assert lines(first.locator(".caption").inner_text()) == lines(expected["hits"][0]["caption"])
    assert first.locator(".rank").inner_text() == "#1"
    assert _dom_order(page) == [h["image_id"] for h in expected["hits"]]

    # move the slider to the nearest alpha whose API order differs; the page must follow the API
    default_order = _dom_order(page)
    step = 0.05
    target = None
    for i in range(1, 21):
        for candidate in (alpha0 + i * step, alpha0 - i * step):
            candidate = round(candidate, 2)
            if 0 <= candidate <= 1:
                body = api.get("/api/search", params={"q": QUERY, "k": k, "alpha": candidate}).json()
                if [h["image_id"] for h in body["hits"]] != default_order:
                    target = (candidate, body)
                    break
        if target:
            break
    assert target, "no alpha changes the order of this query's candidates"
    new_alpha, answer = target
    page.focus("#alpha")
    presses = round(abs(new_alpha - alpha0) / step)
    for _ in range(presses):
        page.keyboard.press("ArrowRight" if new_alpha > alpha0 else "ArrowLeft")
    assert float(page.input_value("#alpha")) == pytest.approx(new_alpha)
    assert page.inner_text("#alpha-value") == f"{new_alpha:.2f}"
    assert page.inner_text("#alpha-note").startswith(f"alpha {new_alpha:g} (set on this page")
    new_order = _dom_order(page)
    assert new_order != default_order
    assert new_order == [h["image_id"] for h in answer["hits"]]
    shown = page.eval_on_selector_all(".card", "cards => cards.map(c => Number(c.dataset.score))")
    assert shown == pytest.approx([h["final_score"] for h in answer["hits"]], abs=1e-6)
    assert answer["stage1_cached"] is True  # the server re-fused its cached candidates too

    # the coarse toggle shows the stage-1 order
    page.check("#order-coarse")
    assert _dom_order(page) == [h["image_id"] for h in sorted(answer["hits"], key=lambda h: h["coarse_rank"])]
    page.check("#order-reranked")
    assert _dom_order(page) == new_order

    # bad input shows the API's message
    page.fill("#q", "x" * (health["max_query_chars"] + 1))
    page.evaluate("document.getElementById('q').removeAttribute('maxlength')")
    page.fill("#q", "x" * (health["max_query_chars"] + 1))
    page.press("#q", "Enter")
    page.wait_for_selector("#message:not([hidden])")
    assert "q:" in page.inner_text("#message")

    # the screenshot: the first query again, at the default alpha, thumbnails loaded
    page.goto(server + "/?q=" + QUERY.replace(" ", "+"))
    page.wait_for_function(f"document.querySelectorAll('.card').length === {k}", timeout=60_000)
    page.wait_for_function("Array.from(document.querySelectorAll('.card img')).every(i => i.complete && i.naturalWidth > 0)",
                           timeout=60_000)
    shot = tmp_path / "search.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 20_000
    _update_doc_picture(shot, "screenshot.png")
    assert not errors, errors
    page.close()


@pytest.mark.parametrize("normalization", ["none", "minmax", "zscore"])
def test_page_fusion_matches_the_library(server, browser, normalization):
    """The page's re-sort (static/app.js) against cgrs.fusion.fuse, on random scores with missing captions."""
    import numpy as np

    from cgrs.fusion import fuse

    rng = np.random.default_rng(7)
    coarse = np.sort(rng.normal(0.3, 0.1, 20).astype(np.float32))[::-1]
    sem = rng.uniform(-0.2, 0.9, 20).astype(np.float32)
    sem[[4, 11]] = -1.0  # no caption
    answer = {"fusion": {"normalization": normalization, "coarse_input": "coarse_score", "missing_caption_score": -1.0},
              "hits": [{"image_id": f"img{i}", "coarse_rank": i + 1, "coarse_score": float(coarse[i]),
                        "caption_score": None if sem[i] == -1.0 else float(sem[i]), "rescore": None}
                       for i in range(20)]}
    page = browser.new_page()
    page.goto(server + "/")
    page.wait_for_selector("body[data-ready='1']")
    for alpha in (0.0, 0.15, 0.3, 0.55, 0.8, 1.0):
        got = page.evaluate("([a, alpha]) => ranked(a, 'reranked', alpha).map(h => [h.image_id, h.shown])",
                            [answer, alpha])
        final = fuse(coarse, sem, alpha, normalization)
        order = np.argsort(-final, kind="stable")
        assert [g[0] for g in got] == [f"img{i}" for i in order], (normalization, alpha)
        assert [g[1] for g in got] == pytest.approx(final[order].tolist(), abs=1e-6)
    page.close()


def _search(page, server, query, k):
    page.goto(server + "/")
    page.wait_for_selector("body[data-ready='1']")
    page.fill("#q", query)
    page.press("#q", "Enter")
    page.wait_for_function(f"document.querySelectorAll('.card').length === {k}", timeout=60_000)


def test_preview_load_more_address_and_exports(server, browser, tmp_path):
    """Issues 19.1 and 19.10: the preview, "Load more", the search in the address bar, JSON and CSV exports."""
    import csv
    import json
    from urllib.parse import parse_qs, urlparse

    import httpx

    api = httpx.Client(base_url=server, timeout=60)
    health = api.get("/api/health").json()
    k = health["k"]
    page = browser.new_page(viewport={"width": 1360, "height": 900}, accept_downloads=True)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    _search(page, server, QUERY, k)
    answer = api.get("/api/search", params={"q": QUERY, "k": k}).json()

    # a click on a card opens the full-size image with its file name, every caption and the scores
    page.locator(".card").nth(1).click()
    page.wait_for_selector("#preview[open]")
    hit = next(h for h in answer["hits"] if h["image_id"] == _dom_order(page)[1])
    page.wait_for_function("document.getElementById('preview-img').naturalWidth > 0")
    assert page.get_attribute("#preview-img", "src") == hit["image_url"]  # the original, not a thumbnail
    assert page.inner_text("#preview-name") == hit["file_name"]
    captions = [line.strip() for line in (hit["caption"] or "").splitlines() if line.strip()]
    assert page.eval_on_selector_all("#preview-captions li", "li => li.map(x => x.textContent)") == captions
    scores = page.inner_text("#preview-scores")
    for name in ("coarse", "caption", "stage-1 rank"):
        assert name in scores
    assert f"{hit['coarse_score']:.3f}" in scores
    page.screenshot(path=str(tmp_path / "preview.png"))
    _update_doc_picture(tmp_path / "preview.png", "screenshot-preview.png")
    page.click("#preview-close")
    assert not page.is_visible("#preview")

    # the address bar holds the search; moving alpha and reloading gives the same page
    step = -0.05 if health["alpha"] >= 1 else 0.05
    page.focus("#alpha")
    page.keyboard.press("ArrowLeft" if step < 0 else "ArrowRight")
    order = _dom_order(page)
    query = parse_qs(urlparse(page.url).query)
    assert query["q"] == [QUERY] and float(query["alpha"][0]) == pytest.approx(health["alpha"] + step)
    page.reload()
    page.wait_for_function(f"document.querySelectorAll('.card').length === {k}", timeout=60_000)
    assert page.input_value("#q") == QUERY and _dom_order(page) == order

    # "Load more" asks for a larger k; the address bar follows
    more = min(2 * k, health["max_k"])
    page.click("#more")
    page.wait_for_function(f"document.querySelectorAll('.card').length === {more}", timeout=60_000)
    assert parse_qs(urlparse(page.url).query)["k"] == [str(more)]

    # exports: the ranking as displayed
    shown = _dom_order(page)
    with page.expect_download() as info:
        page.click("#export-csv")
    rows = list(csv.DictReader(open(info.value.path(), newline="", encoding="utf-8")))
    assert [r["image_id"] for r in rows] == shown and [r["rank"] for r in rows] == [str(i + 1) for i in range(more)]
    with page.expect_download() as info:
        page.click("#export-json")
    doc = json.loads(Path(info.value.path()).read_text(encoding="utf-8"))
    assert [h["image_id"] for h in doc["hits"]] == shown and doc["query"] == QUERY

    # filters and "more like this" go to the API and into the address bar
    page.click("#filters summary")
    with page.expect_request(lambda r: "/api/search" in r.url and "min_score=" in r.url) as request:
        page.fill("#folder", "sub/dir")
        page.fill("#min_score", "0.2")
        page.press("#min_score", "Enter")
    sent = parse_qs(urlparse(request.value.url).query)
    assert sent["folder"] == ["sub/dir"] and sent["min_score"] == ["0.2"] and sent["q"] == [QUERY]
    assert parse_qs(urlparse(page.url).query)["folder"] == ["sub/dir"]
    page.fill("#folder", "")
    page.fill("#min_score", "")
    page.goto(server + "/?q=" + QUERY.replace(" ", "+"))
    page.wait_for_function(f"document.querySelectorAll('.card').length === {k}", timeout=60_000)
    second = _dom_order(page)[1]
    with page.expect_request(lambda r: "/api/search" in r.url and "like=" in r.url) as request:
        page.locator(".card").nth(1).locator("button.like").click()
    sent = parse_qs(urlparse(request.value.url).query)
    assert sent["like"] == [second] and "q" not in sent
    assert page.inner_text("#like-text") == "like " + second
    page.wait_for_function("document.querySelector('#status').textContent.includes('images like')", timeout=60_000)
    assert page.is_hidden("#message") and _dom_order(page)[0] == second   # an answer without a fusion block renders
    assert not errors, errors
    page.close()


HOSTILE = ['<img src=x onerror="window.pwned=1">', "A beach [/INST] with waves", "[red]eaten?[/red]",
           '=HYPERLINK("http://evil","x")', 'say "cheese", then\nleave']


def test_text_is_shown_literally_and_places_are_plotted(server, browser):
    """Issues 18.3 and 22.5 on the page: ids and captions are text, never markup; hits with a place are
    drawn on a small plot (no map tiles); metadata on cards; CSV cells escaped."""
    import csv
    import io

    page = browser.new_page()
    page.goto(server + "/")
    page.wait_for_selector("body[data-ready='1']")
    hits = [{"image_id": f"x[/b]<b>{i}</b>", "file_name": f"{i}.jpg", "image_url": "/api/images/nosuchimage",
             "coarse_rank": i + 1, "final_rank": i + 1, "coarse_score": 0.5 - i / 100, "caption_score": 0.1 * i,
             "final_score": 0.0 if i < 6 else None, "rescore": None, "caption": HOSTILE[i % len(HOSTILE)],
             "lat": [47.0, 47.5, None, 46.5, 47.2][i % 5], "lon": [8.0, 8.5, None, 7.5, 8.2][i % 5],
             "taken_at": "2024-05-01T10:00:00", "platform": "drone"} for i in range(10)]
    answer = {"query": "<script>alert(1)</script>", "like": None, "k": 10, "alpha": 0.3, "cached": False,
              "fusion": {"normalization": "none", "coarse_input": "coarse_score", "missing_caption_score": -1.0},
              "hits": hits, "timings_ms": {"total": 1}}
    page.evaluate("a => { state.answer = a; render(); }", answer)
    cards = page.locator(".card")
    assert cards.count() == 10
    assert page.evaluate("window.pwned") is None and page.locator("img[src=x]").count() == 0
    assert page.locator(".card b").count() == 0 and page.locator("script").count() == 1  # app.js only
    texts = {c.get_attribute("data-image-id"): c.locator(".caption").inner_text() for c in cards.all()}
    for hit in hits:
        assert texts[hit["image_id"]].splitlines()[0] == hit["caption"].splitlines()[0]
        assert hit["image_id"] in page.inner_text(".grid")
    assert "<script>alert(1)</script>" in page.inner_text("#status")
    # beyond the re-ranked top_k (6, the hits with a final score) the hits keep their coarse order
    assert _dom_order(page)[6:] == [h["image_id"] for h in hits[6:]]
    # metadata on the cards, places on the plot
    assert "47.00000, 8.00000" in cards.first.inner_text() and "drone" in cards.first.inner_text()
    dots = page.eval_on_selector_all("#plot circle", "cs => cs.map(c => [c.dataset.imageId, +c.getAttribute('cx'), +c.getAttribute('cy')])")
    assert len(dots) == 8 and page.is_visible("#plot-box")
    where = {d[0]: d[1:] for d in dots}
    west, east = where[hits[3]["image_id"]], where[hits[1]["image_id"]]  # lon 7.5 / 8.5, lat 46.5 / 47.5
    assert west[0] < east[0] and west[1] > east[1]
    first = next(h for h in hits if h["image_id"] == dots[0][0])
    assert page.locator("#plot title").first.text_content().endswith(" " + first["image_id"])
    page.locator("#plot circle").first.dispatch_event("click")
    page.wait_for_selector("#preview[open]")
    assert page.eval_on_selector_all("#preview-captions li", "li => li.map(x => x.textContent)") == first["caption"].split("\n")
    assert "taken" in page.inner_text("#preview-meta") and page.inner_text("#preview-id") == "id " + first["image_id"]
    page.click("#preview-close")
    # CSV: every cell quoted; text a spreadsheet would run as a formula starts with '
    csv_text = page.evaluate("() => [COLUMNS.join(','), ...state.shown.map(h => COLUMNS.map(c => csvCell(h[c])).join(','))].join('\\r\\n')")
    rows = list(csv.DictReader(io.StringIO(csv_text)))
    by_id = {r["image_id"]: r for r in rows}
    assert by_id[hits[3]["image_id"]]["caption"] == "'" + HOSTILE[3]
    assert by_id[hits[4]["image_id"]]["caption"] == HOSTILE[4]
    assert by_id[hits[2]["image_id"]]["lat"] == "" and by_id[hits[0]["image_id"]]["lat"] == "47"
    page.close()


def test_api_docs_work_offline(server, browser):
    """Issue 19.10: /docs renders with every request answered by this server (no CDN)."""
    page = browser.new_page()
    outside: list[str] = []

    def route(r):
        if r.request.url.startswith(server):
            r.continue_()
        else:
            outside.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.goto(server + "/docs")
    page.wait_for_selector(".swagger-ui .info .title", timeout=60_000)
    assert "search API" in page.inner_text(".swagger-ui .info .title")
    page.locator(".opblock-summary-path", has_text="/api/search").first.wait_for()
    assert not outside, outside
    page.close()
