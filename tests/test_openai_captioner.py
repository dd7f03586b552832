"""The ``openai`` captioner against a real local HTTP server that speaks chat completions.

The server (tests/fake_openai_server.py) injects 429 with Retry-After, 5xx, answers slower than the
client's timeout, dropped connections, malformed bodies and 4xx per image, and records every
request, so the tests measure what the client really did: attempts per image, requests in flight,
requests and tokens per window.
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
import time
from pathlib import Path

import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).parent))
from cgrs.captioners import CAPTIONERS, CaptionStore, run_captioner  # noqa: E402
from cgrs.captioners.openai_api import OpenAICaptioner, gpt4o_image_tokens, image_data_url  # noqa: E402
from cgrs.captioners.ratelimit import WindowLimiter  # noqa: E402
from cgrs.captioners.runner import CaptionAbort, Price, add_cost, load_price_table, plan_captioning, price_for  # noqa: E402
from cgrs.data.dataset import GalleryImage  # noqa: E402
from cgrs.errors import DataError  # noqa: E402
from fake_openai_server import FakeOpenAIServer, digest_of  # noqa: E402

pytest.importorskip("openai")


def make_gallery(folder: Path, n: int, size=(64, 48)) -> list[GalleryImage]:
    images = []
    for i in range(n):
        path = folder / f"img{i:03d}.jpg"
        Image.new("RGB", size, ((37 * i) % 256, (91 * i) % 256, (53 * i + 17) % 256)).save(path)
        images.append(GalleryImage(f"img{i:03d}", path))
    return images


def digests(images, longest_side=768, quality=90) -> list[str]:
    """What the server files each image under (the captioner's own encoding)."""
    return [digest_of(image_data_url(g.path, longest_side, quality)[0]) for g in images]


def captioner(server, **options) -> OpenAICaptioner:
    defaults = dict(base_url=server.base_url, concurrency=4, timeout=2.0, max_retries=2, backoff_base=0.05)
    return CAPTIONERS.create("openai:gpt-4o", **(defaults | options))


def test_every_image_ends_captioned_or_failed_and_none_twice(tmp_path):
    images = make_gallery(tmp_path, 14)
    d = digests(images)
    script = {d[0]: ["429"], d[1]: ["500", "503"], d[2]: ["slow"], d[3]: ["malformed"], d[4]: ["nochoices"],
              d[5]: ["drop"], d[6]: ["400"], d[7]: ["malformed"] * 3, d[8]: ["500"] * 3, d[9]: ["empty"],
              d[10]: ["429ms"]}
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8 truncated")
    gallery = images + [GalleryImage("broken", broken)]
    with FakeOpenAIServer(latency=0.02, script=script, retry_after=1, slow_s=3.0) as server, \
            CaptionStore(tmp_path / "captions.sqlite") as store:
        cap = captioner(server, timeout=0.6)
        report = run_captioner(cap, gallery, store)

        failed = {image_id: reason for image_id, reason in report.failures}
        assert set(failed) == {"img006", "img007", "img008", "img009", "broken"}
        assert "HTTP 400" in failed["img006"] and "not retried" in failed["img006"]
        assert "malformed response" in failed["img007"] and "after 3 attempts" in failed["img007"]
        assert "HTTP 500" in failed["img008"] and "after 3 attempts" in failed["img008"]
        assert "empty caption" in failed["img009"]
        assert "cannot decode image" in failed["broken"]
        assert report.captioned == 10 and report.failed == 5

        # every image is either captioned or recorded as failed with its reason, never both
        keys = {g.key for g in gallery}
        captioned = set(store.get_many(keys, cap.id, cap.prompt_hash))
        failures = {f["image_key"]: f["reason"] for f in store.failures(cap.id)}
        assert captioned | set(failures) == keys and not captioned & set(failures)

        # what the server saw: each image answered well at most once, nothing asked after its success
        per_image = server.stats.by_digest()
        assert all(n == 1 for n in server.stats.successes().values())
        for digest, records in per_image.items():
            ok = [i for i, r in enumerate(records) if r.action == "ok" and r.status == 200]
            assert not ok or ok[0] == len(records) - 1, f"{digest} requested after its success"
        attempts = {i: len(per_image[d[i]]) for i in range(11)}
        assert attempts == {0: 2, 1: 3, 2: 2, 3: 2, 4: 2, 5: 2, 6: 1, 7: 3, 8: 3, 9: 1, 10: 2}
        # Retry-After: 1 was honoured (and paused the other workers too)
        first, second = per_image[d[0]][:2]
        assert second.arrived - first.finished >= 0.95
        # a slow answer past the timeout was abandoned by the client, not awaited
        assert per_image[d[2]][0].status == 0

        # usage: per caption in the store, summed in the report, equal to what the server sent
        sent = [r for r in server.stats.records if r.action == "ok" and r.status == 200]
        assert report.prompt_tokens == sum(r.prompt_tokens for r in sent) > 0
        assert report.completion_tokens == sum(r.completion_tokens for r in sent) > 0
        row = store.captions(image_key=images[0].key)[0]
        assert row.prompt_tokens > 0 and row.completion_tokens > 0 and "centre" in row.caption

        # a rerun asks only for the failed images (the broken file never reaches the server)
        before = len(server.stats.records)
        again = run_captioner(cap, gallery, store)
        asked = {r.digest for r in server.stats.records[before:]}
        assert again.cached == 10 and asked == {d[6], d[7], d[8], d[9]}
        assert again.captioned == 4  # their scripts are used up: this time they succeed
        assert store.failures(cap.id) == [f for f in store.failures(cap.id) if f["image_id"] == "broken"]


def test_requests_in_flight_never_exceed_concurrency(tmp_path):
    images = make_gallery(tmp_path, 24)
    with FakeOpenAIServer(latency=0.15) as server, CaptionStore(tmp_path / "c.sqlite") as store:
        start = time.perf_counter()
        report = run_captioner(captioner(server, concurrency=4), images, store)
        elapsed = time.perf_counter() - start
    assert report.captioned == 24
    assert server.stats.max_in_flight == 4  # reached, never exceeded
    assert elapsed >= 6 * 0.15 * 0.95  # 24 requests, 4 at a time


class FakeClock:
    """Time that passes only when a limiter waits, and at once: the limits are checked without
    waiting for them (only the limiter's lock holder sleeps, so the waits add up)."""

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now

    async def sleep(self, seconds: float) -> None:
        self.now += max(seconds, 0.0)
        await asyncio.sleep(0)


@pytest.fixture
def admitted(monkeypatch) -> list:
    """Every reservation a limiter admits (its time, and its amount as corrected later)."""
    seen = []
    acquire = WindowLimiter.acquire

    async def spy(self, amount=1.0):
        seen.append(await acquire(self, amount))
        return seen[-1]

    monkeypatch.setattr(WindowLimiter, "acquire", spy)
    return seen


def max_in_window(reservations, window_s: float) -> float:
    return max(sum(r.amount for r in reservations if first.t <= r.t < first.t + window_s) for first in reservations)


def test_requests_per_window_stay_under_rpm(tmp_path, admitted):
    images = make_gallery(tmp_path, 15)
    with FakeOpenAIServer() as server, CaptionStore(tmp_path / "c.sqlite") as store:
        cap = captioner(server, concurrency=8, rpm=5, rate_window_s=1.0)
        cap.clock = FakeClock()
        report = run_captioner(cap, images, store)
    assert report.captioned == 15 and len(server.stats.records) == len(admitted) == 15
    assert max_in_window(admitted, 1.0) <= 5
    assert cap.clock.now >= 2.0  # 15 requests at 5 per second: three windows


def test_tokens_per_window_stay_under_tpm(tmp_path, admitted):
    images = make_gallery(tmp_path, 8)
    prompt = "Describe the centre building."
    with FakeOpenAIServer() as server, CaptionStore(tmp_path / "c.sqlite") as store:
        cap = CAPTIONERS.create("openai:gpt-4o", prompt=prompt, base_url=server.base_url, concurrency=8,
                                max_tokens=20, tpm=400, rate_window_s=1.0)
        cap.clock = FakeClock()
        # before any answer the estimate is an upper bound (prompt + image tokens + max_tokens)
        assert sum(cap.estimate_tokens((64, 48))) == len(prompt) // 4 + 10 + gpt4o_image_tokens(64, 48) + 20
        report = run_captioner(cap, images, store)
    per_request = server.stats.records[0].prompt_tokens + server.stats.records[0].completion_tokens
    assert report.captioned == 8 and per_request > 100
    # each reservation was corrected to what the server reported
    assert sorted(r.amount for r in admitted) == sorted(r.prompt_tokens + r.completion_tokens for r in server.stats.records)
    assert max_in_window(admitted, 1.0) <= 400
    assert cap.clock.now >= (8 * per_request - 400) / 400 * 0.9


def test_api_key_comes_from_the_environment_and_is_never_kept(tmp_path, monkeypatch, caplog):
    secret = "sk-test-9f8e7d6c5b4a39281706"
    monkeypatch.setenv("CGRS_TEST_KEY", secret)
    images = make_gallery(tmp_path, 3)
    caplog.set_level(logging.DEBUG)
    with FakeOpenAIServer(require_key=secret) as server:
        with CaptionStore(tmp_path / "c.sqlite") as store:
            cap = captioner(server, api_key_env="CGRS_TEST_KEY")
            assert run_captioner(cap, images, store).captioned == 3
            assert secret not in cap.id and secret not in repr(cap) and secret not in repr(cap.config)
            store.export_jsonl(tmp_path / "export.jsonl")
        for path in tmp_path.iterdir():
            if path.is_file():
                assert secret.encode() not in path.read_bytes(), path
        assert secret not in caplog.text

        # a rejected key stops the run: nothing is recorded as an image failure
        monkeypatch.setenv("CGRS_TEST_KEY", "sk-wrong")
        with CaptionStore(tmp_path / "d.sqlite") as store:
            with pytest.raises(CaptionAbort, match="CGRS_TEST_KEY") as caught:
                run_captioner(captioner(server, api_key_env="CGRS_TEST_KEY"), images, store)
            assert "sk-wrong" not in str(caught.value)
            assert store.failures() == [] and store.count() == 0

    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with CaptionStore(tmp_path / "e.sqlite") as store, pytest.raises(CaptionAbort, match="OPENAI_API_KEY"):
        run_captioner(CAPTIONERS.create("openai:gpt-4o"), images, store)  # api.openai.com needs a key


def test_unknown_model_stops_the_run(tmp_path):
    images = make_gallery(tmp_path, 4)
    with FakeOpenAIServer() as server, CaptionStore(tmp_path / "c.sqlite") as store:
        cap = captioner(server, base_url=server.base_url.replace("/v1", "/nope"))
        with pytest.raises(CaptionAbort, match="HTTP 404"):
            run_captioner(cap, images, store)
        assert store.failures() == []


def test_dry_run_counts_and_costs_before_anything_is_spent(tmp_path):
    images = make_gallery(tmp_path, 6)
    prices = tmp_path / "prices.json"
    prices.write_text('{"gpt-4o": {"input": 2.5, "output": 10.0}, "gpt-4o-mini": {"input": 0.15, "output": 0.6}}')
    table = load_price_table(prices)
    assert price_for("gpt-4o-2024-08-06", table) == Price(2.5, 10.0)
    assert price_for("gpt-4o-mini", table) == Price(0.15, 0.6) and price_for("llava", table) is None
    with FakeOpenAIServer() as server, CaptionStore(tmp_path / "c.sqlite") as store:
        cap = captioner(server)
        plan = plan_captioning(cap, images + images[:2], store, table["gpt-4o"])
        assert (plan.requested, plan.cached, plan.to_caption) == (6, 0, 6)
        assert server.stats.records == []  # nothing was sent
        assert plan.est_completion_tokens == 6 * 256 and plan.est_cost > 0
        report = add_cost(run_captioner(cap, images[:4], store), table["gpt-4o"])
        assert report.cost == pytest.approx((report.prompt_tokens * 2.5 + report.completion_tokens * 10) / 1e6)
        after = plan_captioning(cap, images, store, table["gpt-4o"])
        assert (after.cached, after.to_caption) == (4, 2)
        # once the server reported real usage, the estimate uses it (still with max_tokens as the ceiling)
        assert after.est_prompt_tokens == 2 * max(r.prompt_tokens for r in server.stats.records)
    with pytest.raises(DataError, match="'input' and 'output'"):
        load_price_table({"gpt-4o": {"in": 1}})


def test_options_and_ids(tmp_path):
    cap = CAPTIONERS.create("openai:llava:13b", base_url="http://localhost:11434/v1", max_tokens="128",
                            temperature="0.2", concurrency="16", rpm="none", seed="7")
    assert cap.config.model == "llava:13b" and cap.config.max_tokens == 128 and cap.config.rpm is None
    assert cap.concurrency == 16 and cap.is_async
    assert cap.id == "openai:llava:13b?max_tokens=128&temperature=0.2&longest_side=768&jpeg_quality=90&seed=7"
    same = CAPTIONERS.create("openai:llava:13b", base_url="http://other:8000/v1", max_tokens=128, temperature=0.2,
                             seed=7, concurrency=2, rpm=100, timeout=5, max_retries=1)
    assert same.id == cap.id  # server, concurrency, limits and retries do not change a caption
    assert CAPTIONERS.create("openai:llava:13b", max_tokens=128, temperature=0.2, seed=7, longest_side=512).id != cap.id
    assert CAPTIONERS.create("openai:gpt-4o").id == "openai:gpt-4o?max_tokens=256&temperature=0&longest_side=768&jpeg_quality=90"
    with pytest.raises(DataError, match="unknown option 'max_new_tokens'"):
        CAPTIONERS.create("openai:gpt-4o", max_new_tokens=3)
    with pytest.raises(DataError, match="expected an integer"):
        CAPTIONERS.create("openai:gpt-4o", concurrency="many")
    with pytest.raises(DataError, match="NAME of an environment variable"):
        CAPTIONERS.create("openai:gpt-4o", api_key_env="sk-abc123")
    url, size = image_data_url(make_gallery(tmp_path, 1, size=(1600, 900))[0].path, 768)
    assert url.startswith("data:image/jpeg;base64,") and size == (768, 432)
    assert gpt4o_image_tokens(1024, 1024) == 765 and gpt4o_image_tokens(512, 512) == 255
    assert gpt4o_image_tokens(4096, 8192, "low") == 85


def test_captions_show_export_and_stats_commands(tmp_path):
    import json

    from typer.testing import CliRunner

    from cgrs.cli import app

    images = make_gallery(tmp_path, 3)
    d = digests(images)
    cache = tmp_path / "cache"
    with FakeOpenAIServer(script={d[2]: ["400"]}) as server, CaptionStore(cache / "captions.sqlite") as store:
        cap = captioner(server)
        run_captioner(cap, images, store)
        caption = store.get(images[0].key, cap.id, cap.prompt_hash)
    runner = CliRunner()
    shown = runner.invoke(app, ["captions", "show", str(images[0].path), "--cache-dir", str(cache)])
    assert shown.exit_code == 0, shown.output
    assert cap.id[:30] in shown.output and caption[:30] in shown.output
    by_id = runner.invoke(app, ["captions", "show", "img000", "--cache-dir", str(cache), "--json"])
    assert json.loads(by_id.output)["captions"][0]["caption"] == caption
    failed = runner.invoke(app, ["captions", "show", "img002", "--store", str(cache / "captions.sqlite")])
    assert failed.exit_code == 0 and "HTTP 400" in failed.output
    missing = runner.invoke(app, ["captions", "show", "nope", "--cache-dir", str(cache)])
    assert missing.exit_code != 0 and "no caption or failure" in str(missing.exception)

    target = tmp_path / "export.jsonl"
    exported = runner.invoke(app, ["captions", "export", str(target), "--cache-dir", str(cache),
                                   "--captioner", "openai:gpt-4o", "--failures"])
    assert exported.exit_code == 0 and "wrote 2 captions" in exported.output
    lines = [json.loads(line) for line in target.read_text().splitlines()]
    assert [bool(x.get("caption")) for x in lines] == [True, True, False]
    assert lines[0]["prompt"] and lines[0]["captioner_id"] == cap.id and "HTTP 400" in lines[2]["failure"]
    other = runner.invoke(app, ["captions", "export", str(target), "--cache-dir", str(cache), "--captioner", "openai:gpt-4o-mini"])
    assert other.exit_code == 0 and target.read_text() == ""
    stats = runner.invoke(app, ["captions", "stats", "--cache-dir", str(cache), "--json"])
    (row,) = json.loads(stats.output)
    assert (row["captions"], row["failures"]) == (2, 1) and row["prompt_tokens"] > 0


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def run_main(args: list[str], capsys) -> tuple[int, str, str]:
    """The real CLI entry point in this process: (exit code, stdout, stderr)."""
    from unittest import mock

    from cgrs.cli import main

    with mock.patch.object(sys, "argv", ["cgrs", *args]), pytest.raises(SystemExit) as exit_:
        main()
    captured = capsys.readouterr()
    return exit_.value.code or 0, captured.out, captured.err


def error_lines(err: str) -> list[str]:
    assert "Traceback" not in err
    return [line for line in err.splitlines() if line.startswith("error:")]


def test_nothing_listening_stops_at_once_and_exits_nonzero(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    make_gallery(tmp_path / "images", 20)
    cache = tmp_path / "cache"
    url = f"http://127.0.0.1:{_free_port()}/v1"
    code, _, err = run_main(["caption", "--data", str(tmp_path / "images"), "--captioner", "openai:gpt-4o",
                             "--base-url", url, "--cache-dir", str(cache)], capsys)
    (line,) = error_lines(err)
    assert code == 2 and f"cannot connect to {url}" in line and "none answered" in line
    with CaptionStore(cache / "captions.sqlite") as store:  # no image was marked failed for a dead server
        assert store.failures() == [] and store.runs()[-1]["note"].startswith("stopped")


def test_the_same_failure_in_a_row_stops_the_run(tmp_path):
    images = make_gallery(tmp_path, 30)
    with FakeOpenAIServer(default_action="400") as server, CaptionStore(tmp_path / "c.sqlite") as store:
        with pytest.raises(CaptionAbort, match="10 images in a row failed with the same reason.*HTTP 400: Invalid image"):
            run_captioner(captioner(server, concurrency=2), images, store)
        assert 10 <= len(store.failures()) < 30 and len(server.stats.records) < 30


def test_a_run_that_leaves_failed_images_exits_1_and_says_why(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    images = make_gallery(tmp_path / "images", 3)
    d = digests(images)
    with FakeOpenAIServer(script={d[1]: ["400"]}) as server:
        args = ["caption", "--data", str(tmp_path / "images"), "--captioner", "openai:gpt-4o", "--base-url",
                server.base_url, "--cache-dir", str(tmp_path / "cache")]
        code, _, err = run_main(args, capsys)
        (line,) = error_lines(err)
        assert code == 1 and "1 of 3 images failed (1 x HTTP 400: Invalid image data (invalid_image))" in line
        code, _, err = run_main(args, capsys)  # the rerun retries it, and this time it succeeds
        assert code == 0 and error_lines(err) == []


def test_a_caption_that_is_not_text_fails_that_image_and_the_run_goes_on(tmp_path, capsys):
    """A VLM answer holding a lone surrogate (a ``\\ud800`` escape) is one failed image with the reason."""
    (tmp_path / "images").mkdir()
    images = make_gallery(tmp_path / "images", 4)
    d = digests(images)
    with FakeOpenAIServer(script={d[1]: ["surrogate"]}) as server:
        code, _, err = run_main(["caption", "--data", str(tmp_path / "images"), "--captioner", "openai:gpt-4o",
                                 "--base-url", server.base_url, "--cache-dir", str(tmp_path / "cache")], capsys)
    (line,) = error_lines(err)
    assert code == 1 and "1 of 4 images failed" in line and "lone surrogate U+D800" in line
    with CaptionStore(tmp_path / "cache" / "captions.sqlite") as store:
        cap = CAPTIONERS.create("openai:gpt-4o")
        assert store.count(cap.id, cap.prompt_hash) == 3
        (failure,) = store.failures()
        assert failure["image_id"] == "img001" and "lone surrogate" in failure["reason"]


def test_credentials_in_the_url_or_a_server_error_are_never_printed_or_stored(tmp_path, capsys, monkeypatch):
    (tmp_path / "images").mkdir()
    images = make_gallery(tmp_path / "images", 3)
    d = digests(images)
    cache = tmp_path / "cache"
    # a password in --base-url: not in the error line, not in the run ledger
    url = f"http://someone:PASSW0RD@127.0.0.1:{_free_port()}/v1"
    code, out, err = run_main(["caption", "--data", str(tmp_path / "images"), "--captioner", "openai:gpt-4o",
                               "--base-url", url, "--cache-dir", str(cache)], capsys)
    assert code == 2 and "cannot connect to http://127.0.0.1:" in err
    with CaptionStore(cache / "captions.sqlite") as store:
        assert store.runs()[-1]["note"].startswith("stopped")
    # a server that echoes the key (as a Bearer header and bare): redacted wherever it is printed or stored
    secrets = ["sk-test-0a1b2c3d4e5f6a7b8c9d", "localkey-7c1e9a2b5d"]
    for n, secret in enumerate(secrets):
        monkeypatch.setenv("CGRS_TEST_KEY", secret)
        with FakeOpenAIServer(script={d[0]: ["400auth"]}) as server:
            code, out2, err2 = run_main(["caption", "--data", str(tmp_path / "images"), "--captioner", "openai:gpt-4o",
                                         "--base-url", server.base_url, "--api-key-env", "CGRS_TEST_KEY",
                                         "--cache-dir", str(cache), "-O", f"tag=run{n}"], capsys)
        assert code == 1 and "refused" in err2 and "***" in err2
        out, err = out + out2, err + err2
    with CaptionStore(cache / "captions.sqlite") as store:
        reasons = [f["reason"] for f in store.failures()]
        assert len(reasons) == 2 and all("Authorization: ***" in r and "key *** is not" in r for r in reasons)
        store.export_jsonl(tmp_path / "all.jsonl", include_failures=True)
    stored = b"".join(p.read_bytes() for p in [*cache.rglob("*"), tmp_path / "all.jsonl"] if p.is_file())
    for text in ("PASSW0RD", *secrets):
        assert text not in out and text not in err and text.encode() not in stored, text


def _store_with(cache: Path, rows) -> None:
    """A caption store holding ``(captioner id, prompt, image id, image key, caption or None, reason)`` rows."""
    from cgrs.captioners import CaptionOutcome, prompt_hash

    with CaptionStore(cache / "captions.sqlite") as store:
        for cap_id, prompt, image_id, key, caption, reason in rows:
            store.remember_prompt(prompt_hash(prompt), prompt)
            store.put(cap_id, prompt_hash(prompt), CaptionOutcome(key, text=caption, error=reason), image_id)
            store.record_run("live", cap_id, prompt_hash(prompt), 0.0, requested=1, note=reason)


def test_captions_commands_print_model_text_literally_and_whole(tmp_path):
    """Captions, ids and reasons with square brackets print as they are (never rich markup), and the
    listings keep each id whole on one line at 80 columns and in a pipe."""
    from conftest import run_cli

    cache = tmp_path / "cache"
    long_id = "openai:gpt-4o?max_tokens=256&temperature=0&longest_side=768&jpeg_quality=90&tag=a-long-server-name"
    caption = "A beach [/INST] with waves [red]and[/red] sand"
    _store_with(cache, [(long_id, "describe", "x[/b]", "k" * 64, caption, None),
                        (long_id, "describe", "y[bold]", "j" * 64, None, "HTTP 400: [bold]bad[/] image")])
    env = {"COLUMNS": "80"}
    shown = run_cli(["captions", "show", "x[/b]", "--cache-dir", cache], env)
    assert shown.code == 0 and caption in shown.stdout and "x[/b]" in shown.stdout, shown.output
    failed = run_cli(["captions", "show", "y[bold]", "--cache-dir", cache], env)
    assert failed.code == 0 and "HTTP 400: [bold]bad[/] image" in failed.stdout, failed.output
    for command in ("stats", "runs"):
        listed = run_cli(["captions", command, "--cache-dir", cache], env)
        assert listed.code == 0 and any(long_id in line for line in listed.stdout.splitlines()), listed.output
    runs = run_cli(["captions", "runs", "--cache-dir", cache], env)
    assert "HTTP 400: [bold]bad[/] image" in runs.stdout
    exported = run_cli(["captions", "export", "-", "--cache-dir", cache, "--failures"], env)
    assert [json.loads(line).get("caption") for line in exported.stdout.splitlines()] == [caption, None]


def test_captions_show_takes_a_file_name_and_caption_transfer_shows_no_prompt(tmp_path, monkeypatch):
    from cgrs.captioners import PAPER_PROMPT
    from conftest import run_cli

    cache = tmp_path / "cache"
    _store_with(cache, [("retrieval:k10-n3-consensus@ref-0123456789ab", PAPER_PROMPT, "beach00", "k" * 64, "sand", None),
                        ("openai:gpt-4o?max_tokens=256", PAPER_PROMPT, "beach00", "k" * 64, "a beach", None)])
    monkeypatch.chdir(tmp_path)  # beach00.jpg is not a file here: a file name of the gallery
    shown = run_cli(["captions", "show", "beach00.jpg", "--cache-dir", cache])
    assert shown.code == 0 and "none (caption transfer takes no prompt)" in shown.stdout, shown.output
    assert shown.stdout.count(PAPER_PROMPT[:40]) == 1  # only under the GPT caption
    as_json = json.loads(run_cli(["captions", "show", "beach00", "--cache-dir", cache, "--json"]).stdout)
    assert [c["prompt"] for c in as_json["captions"]] == [None, PAPER_PROMPT]
