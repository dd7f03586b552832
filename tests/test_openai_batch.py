"""The OpenAI Batch API job (``cgrs captions batch ...``) against the local fake server's /v1/files and
/v1/batches: a full run, per-line errors, an expired, a failed and a cancelled batch, first write
wins, SIGKILL of a real ``cgrs`` process after upload and after create (the rerun submits nothing
twice), and the import of a ``vllm run-batch`` output file. No network."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path
from unittest import mock

import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).parent))
from cgrs.captioners import CAPTIONERS, CaptionStore, prompt_hash, run_captioner  # noqa: E402
from cgrs.captioners.openai_api import image_data_url  # noqa: E402
from cgrs.captioners.openai_batch import BatchConfig, BatchJob, import_results, parse_result_line  # noqa: E402
from cgrs.captioners.runner import Price  # noqa: E402
from cgrs.data.dataset import GalleryImage  # noqa: E402
from cgrs.errors import DataError  # noqa: E402
from fake_openai_server import FakeOpenAIServer, digest_of  # noqa: E402

pytest.importorskip("openai")


def make_gallery(folder: Path, n: int) -> list[GalleryImage]:
    folder.mkdir(parents=True, exist_ok=True)
    images = []
    for i in range(n):
        path = folder / f"img{i:03d}.jpg"
        Image.new("RGB", (48, 36), ((41 * i) % 256, (97 * i) % 256, (13 * i + 60) % 256)).save(path)
        images.append(GalleryImage(f"img{i:03d}", path))
    return images


def digests(images) -> list[str]:
    return [digest_of(image_data_url(g.path)[0]) for g in images]


def job_for(server, store, **config) -> BatchJob:
    captioner = CAPTIONERS.create("openai:gpt-4o", base_url=server.base_url)
    return BatchJob(captioner, store, BatchConfig(**({"poll_interval_s": 0.01} | config)))


def run_main(args: list[str], capsys) -> tuple[int, str, str]:
    """Run the real CLI entry point in this process: (exit code, stdout, stderr)."""
    from cgrs.cli import main

    with mock.patch.object(sys, "argv", ["cgrs", *args]), pytest.raises(SystemExit) as exit_:
        main()
    captured = capsys.readouterr()
    return exit_.value.code or 0, captured.out, captured.err


def test_full_run_sends_the_live_body_splits_files_and_records_usage(tmp_path):
    images = make_gallery(tmp_path / "images", 7)
    d = digests(images)
    with FakeOpenAIServer() as server, CaptionStore(tmp_path / "c.sqlite") as store:
        job = job_for(server, store, max_requests_per_file=3)
        plan = job.plan(images, Price(2.5, 10.0))
        assert (plan.to_submit, plan.files) == (7, 3) and server.stats.calls == []  # a dry run sends nothing
        assert plan.est_cost_batch == pytest.approx(plan.est_cost_live / 2)

        report = job.submit(images)
        assert (report.submitted_files, report.submitted_requests, report.open_batches) == (3, 7, 3)
        assert [u["purpose"] for u in server.stats.uploads] == ["batch"] * 3
        for batch in server.stats.batches_created:
            assert batch["endpoint"] == "/v1/chat/completions" and batch["completion_window"] == "24h"
            assert batch["metadata"]["cgrs_file"] and batch["request_counts"]["total"] <= 3
        assert sorted(server.stats.batch_lines) == sorted(d)  # every image once
        # everything is recorded before results exist; local request files are gone once submitted
        rows = store.batch_files()
        assert [r["state"] for r in rows] == ["submitted"] * 3 and all(r["batch_id"] and r["file_id"] for r in rows)
        assert not list((tmp_path / "batches").glob("*.jsonl"))

        again = job.submit(images)  # a rerun while they run submits nothing
        assert again.submitted_files == 0 and len(server.stats.uploads) == 3

        done = job.wait()
        assert (done.finished_batches, done.captioned, done.failed, done.open_batches) == (3, 7, 0, 0)
        cap = job.captioner
        assert store.count(cap.id, cap.prompt_hash) == 7
        # usage: the ledger holds what the output lines reported, per batch
        ledger = [r for r in store.runs() if r["kind"] == "batch"]
        assert len(ledger) == 3 and {r["batch_id"] for r in ledger} == {b["id"] for b in server.stats.batches_created}
        sent = [r for r in server.stats.records if r.status == 200]
        assert sum(r["prompt_tokens"] for r in ledger) == done.prompt_tokens == sum(r.prompt_tokens for r in sent) > 0
        assert sum(r["completion_tokens"] for r in ledger) == sum(r.completion_tokens for r in sent) > 0

        # the batch body is exactly what a live call sends for the same image
        with CaptionStore(tmp_path / "live.sqlite") as live_store:
            run_captioner(CAPTIONERS.create("openai:gpt-4o", base_url=server.base_url), images[:1], live_store)
        bodies = [r.body for r in server.stats.records if r.digest == d[0]]
        assert len(bodies) == 2 and bodies[0] == bodies[1]


def test_files_respect_the_request_and_byte_limits(tmp_path):
    images = make_gallery(tmp_path / "images", 7)
    with CaptionStore(tmp_path / "c.sqlite") as store:
        captioner = CAPTIONERS.create("openai:gpt-4o", base_url="http://127.0.0.1:1/v1")
        one = BatchJob(captioner, store).write_request_files(images[:1], tmp_path / "one")
        line = one[0].stat().st_size
        limit = int(line * 2.5)
        paths = BatchJob(captioner, store, BatchConfig(max_bytes_per_file=limit)).write_request_files(images, tmp_path / "out")
        sizes = [len(p.read_bytes().splitlines()) for p in paths]
        assert sum(sizes) == 7 and max(sizes) == 2 and all(p.stat().st_size <= limit for p in paths)
        paths = BatchJob(captioner, store, BatchConfig(max_requests_per_file=3)).write_request_files(images, tmp_path / "n")
        assert [len(p.read_bytes().splitlines()) for p in paths] == [3, 3, 1]
        lines = [json.loads(raw) for p in paths for raw in p.read_text().splitlines()]
        assert {x["custom_id"] for x in lines} == {g.key for g in images}
        assert all(x["method"] == "POST" and x["url"] == "/v1/chat/completions" for x in lines)
        assert lines[0]["body"] == captioner._request(image_data_url(images[0].path)[0])
        assert all(r["state"] == "local" for r in store.batch_files())


def test_expired_batch_keeps_its_finished_half_and_resubmits_the_rest(tmp_path):
    images = make_gallery(tmp_path / "images", 6)
    d = digests(images)
    with FakeOpenAIServer(batch_script=["expire"]) as server, CaptionStore(tmp_path / "c.sqlite") as store:
        job = job_for(server, store)
        job.submit(images)
        report = job.wait()
        cap = job.captioner
        assert (report.captioned, report.failed) == (3, 3)
        reasons = {f["image_id"]: f["reason"] for f in store.failures(cap.id)}
        assert len(reasons) == 3 and all(r.startswith("batch_expired") for r in reasons.values())
        assert store.batch_files()[0]["batch_status"] == "expired"

        again = job.submit(images)  # the rerun resubmits exactly the three that never ran
        assert again.submitted_requests == 3
        assert sorted(server.stats.batch_lines[6:]) == sorted(d[i] for i, g in enumerate(images) if g.image_id in reasons)
        job.wait()
        assert store.count(cap.id, cap.prompt_hash) == 6 and store.failures(cap.id) == []
        assert Counter(server.stats.successes().values()) == Counter({1: 6})  # each image captioned once


def test_line_errors_failed_and_cancelled_batches_and_first_write_wins(tmp_path):
    images = make_gallery(tmp_path / "images", 6)
    d = digests(images)
    script = {d[1]: ["400"], d[2]: ["line_error"]}
    with FakeOpenAIServer(script=script, batch_script=["complete", "fail"]) as server, \
            CaptionStore(tmp_path / "c.sqlite") as store:
        job = job_for(server, store)
        cap = job.captioner
        job.submit(images[:4])
        # img003 gets captioned live while its batch runs: the batch result must not overwrite it
        run_captioner(CAPTIONERS.create("openai:gpt-4o", base_url=server.base_url), images[3:4], store)
        live_caption = store.get(images[3].key, cap.id, cap.prompt_hash)
        report = job.wait()
        assert (report.captioned, report.failed) == (1, 2)
        reasons = {f["image_id"]: f["reason"] for f in store.failures(cap.id)}
        assert "HTTP 400: Invalid image data" in reasons["img001"] and reasons["img002"].startswith("server_error")
        assert store.get(images[3].key, cap.id, cap.prompt_hash) == live_caption

        # the resubmission fails validation: every request fails with the batch's reason
        job.submit(images[:4])
        report = job.wait()
        assert report.failed == 2
        assert all("failed: token_limit_exceeded" in f["reason"] for f in store.failures(cap.id))

        # a cancelled batch: what it finished is kept, the rest fails as cancelled
        job.submit(images)
        assert len(job.cancel()) == 1
        report = job.wait()
        assert store.batch_files()[-1]["batch_status"] == "cancelled"
        assert report.captioned + report.failed == 4  # img001, img002, img004, img005
        assert any("batch_cancelled" in f["reason"] for f in store.failures(cap.id))
        assert store.count(cap.id, cap.prompt_hash) + len(store.failures(cap.id)) == 6


@pytest.mark.parametrize("hold", ["upload", "create"])
def test_sigkill_after_upload_or_create_then_rerun_submits_nothing_twice(tmp_path, hold):
    images = make_gallery(tmp_path / "images", 5)
    d = digests(images)
    cache = tmp_path / "cache"
    with FakeOpenAIServer(hold=hold, hold_s=120) as server:
        cmd = [sys.executable, "-m", "cgrs", "captions", "batch", "submit", "--data", str(tmp_path / "images"),
               "--captioner", "openai:gpt-4o", "--base-url", server.base_url, "--cache-dir", str(cache)]
        env = os.environ | {"OMP_NUM_THREADS": "1"}
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        try:
            assert server.held.wait(90), "the batch job never reached the server"
            child.send_signal(signal.SIGKILL)
            child.wait(10)
        finally:
            if child.poll() is None:
                child.kill()
        assert child.returncode == -signal.SIGKILL
        with CaptionStore(cache / "captions.sqlite") as store:  # the kill landed between the two steps
            (row,) = store.batch_files()
            assert row["state"] == ("planned" if hold == "upload" else "uploaded") and row["n_requests"] == 5
        assert (len(server.stats.uploads), len(server.stats.batches_created)) == (1, int(hold == "create"))

        rerun = subprocess.run(cmd + ["--wait", "--poll-interval", "0.05"], capture_output=True, text=True, env=env)
        assert rerun.returncode == 0, rerun.stderr
        # the rerun found the uploaded file (and the batch) instead of making new ones
        assert (len(server.stats.uploads), len(server.stats.batches_created)) == (1, 1)
        assert sorted(server.stats.batch_lines) == sorted(d)
        with CaptionStore(cache / "captions.sqlite") as store:
            captioner = CAPTIONERS.create("openai:gpt-4o")
            assert store.count(captioner.id, captioner.prompt_hash) == 5
            assert [r["state"] for r in store.batch_files()] == ["done"]


def vllm_output(request_file: Path, fail: set[str]) -> str:
    """What `vllm run-batch` writes for a request file: one line per request, any order."""
    lines = []
    for n, raw in enumerate(reversed(request_file.read_text().splitlines())):
        request = json.loads(raw)
        if request["custom_id"] in fail:
            response = {"status_code": 400, "request_id": f"vllm-batch-{n}",
                        "body": {"object": "error", "message": "image too small", "type": "BadRequestError", "code": 400}}
        else:
            body = {"id": f"chatcmpl-{n}", "object": "chat.completion", "model": request["body"]["model"],
                    "choices": [{"index": 0, "message": {"role": "assistant", "content": f" caption number {n} "},
                                 "finish_reason": "stop"}],
                    "usage": {"prompt_tokens": 300 + n, "completion_tokens": 40, "total_tokens": 340 + n}}
            response = {"status_code": 200, "request_id": f"vllm-batch-{n}", "body": body}
        lines.append(json.dumps({"id": f"vllm-{n}", "custom_id": request["custom_id"], "response": response, "error": None}))
    return "\n".join(lines) + "\n"


def test_import_of_a_vllm_run_batch_output_file(tmp_path, capsys):
    images = make_gallery(tmp_path / "images", 4)
    cache = tmp_path / "cache"
    spec = ["--captioner", "openai:Qwen/Qwen2.5-VL-7B-Instruct", "--max-tokens", "128"]
    code, out, _ = run_main(["captions", "batch", "write", str(tmp_path / "requests"), "--data", str(tmp_path / "images"),
                             "--cache-dir", str(cache), *spec], capsys)
    assert code == 0 and "vllm run-batch" in out
    (request_file,) = sorted((tmp_path / "requests").glob("*.jsonl"))
    output = tmp_path / "results.jsonl"
    output.write_text(vllm_output(request_file, fail={images[2].key}))

    code, out, err = run_main(["captions", "import", str(output), "--cache-dir", str(cache)], capsys)
    assert code == 1 and "3 new captions" in out
    assert [line for line in err.splitlines() if line.startswith("error:")] == [
        line for line in err.splitlines() if line.strip()]
    assert "1 images failed (1 x HTTP 400: image too small)" in err
    assert "cgrs captions batch write" in err and "rerun the same command" not in err  # how to resubmit them
    captioner = CAPTIONERS.create("openai:Qwen/Qwen2.5-VL-7B-Instruct", max_tokens=128)
    with CaptionStore(cache / "captions.sqlite") as store:
        assert store.get(images[0].key, captioner.id, captioner.prompt_hash).startswith("caption number")
        assert store.count(captioner.id, captioner.prompt_hash) == 3
        (run,) = [r for r in store.runs() if r["kind"] == "import"]
        assert run["captioned"] == 3 and run["failed"] == 1 and run["prompt_tokens"] > 900
        # importing again changes nothing (first write wins)
        again = import_results(output, store)
        assert (again.captioned, again.already) == (0, 3)

    # a file cgrs did not record: one line naming the file and line; with --captioner it imports
    foreign = tmp_path / "foreign.jsonl"
    record = json.loads(output.read_text().splitlines()[0]) | {"custom_id": "f" * 64}
    foreign.write_text(json.dumps(record) + "\n")
    code, _, err = run_main(["captions", "import", str(foreign), "--cache-dir", str(cache)], capsys)
    assert code == 2 and err.count("\n") == 1 and f"{foreign} line 1" in err and "Traceback" not in err
    code, out, _ = run_main(["captions", "import", str(foreign), "--cache-dir", str(cache), "--captioner",
                             "openai:Qwen/Qwen2.5-VL-7B-Instruct", "-O", "max_tokens=128"], capsys)
    assert code == 0 and "1 new captions" in out
    broken = tmp_path / "broken.jsonl"
    broken.write_bytes(output.read_bytes()[:50] + b"\n")
    with CaptionStore(cache / "captions.sqlite") as store, pytest.raises(DataError, match="line 1: not JSON"):
        import_results(broken, store)


def test_result_line_parser():
    ok = {"custom_id": "k", "response": {"status_code": 200, "body": {
        "choices": [{"message": {"content": " a roof "}, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 5, "completion_tokens": 2}}}, "error": None}
    assert parse_result_line(ok)[1].text == "a roof" and parse_result_line(ok)[1].prompt_tokens == 5
    expired = {"custom_id": "k", "response": None, "error": {"code": "batch_expired", "message": "too late"}}
    assert parse_result_line(expired)[1].error == "batch_expired: too late"
    refused = {"custom_id": "k", "response": {"status_code": 429, "body": {"error": {"message": "slow down",
                                                                                    "code": "rate_limit_exceeded"}}}}
    assert parse_result_line(refused)[1].error == "HTTP 429: slow down (rate_limit_exceeded)"
    empty = {"custom_id": "k", "response": {"status_code": 200, "body": {"choices": [{"message": {"content": ""}}]}}}
    assert "empty caption" in parse_result_line(empty)[1].error
    with pytest.raises(ValueError):
        parse_result_line({"response": {}})


def test_cli_dry_run_prints_requests_files_and_both_prices(tmp_path, capsys):
    make_gallery(tmp_path / "images", 5)
    prices = tmp_path / "prices.json"
    prices.write_text('{"gpt-4o": {"input": 2.5, "output": 10.0}}')
    with FakeOpenAIServer() as server:
        code, out, _ = run_main(["captions", "batch", "submit", "--data", str(tmp_path / "images"), "--captioner",
                                 "openai:gpt-4o", "--base-url", server.base_url, "--cache-dir", str(tmp_path / "cache"),
                                 "--dry-run", "--price-table", str(prices), "--max-requests", "2"], capsys)
        assert server.stats.calls == [] and server.stats.records == []
    assert code == 0 and "5 requests to submit in 3 file(s)" in out and "at batch rates" in out
    plan = json.loads(out[out.index("{"):])
    assert plan["est_cost_batch"] == pytest.approx(plan["est_cost_live"] / 2) and plan["est_cost_live"] > 0
    assert plan["example_request"]["body"]["max_tokens"] == 256


def _recorded_requests(tmp_path, store, images, spec="openai:gpt-4o-mini", prompt=None) -> list[dict]:
    """Request lines cgrs wrote (and recorded) for ``images``, as `vllm run-batch` would read them."""
    captioner = CAPTIONERS.create(spec, base_url="http://127.0.0.1:1/v1", **({"prompt": prompt} if prompt else {}))
    folder = tmp_path / f"requests-{captioner.prompt_hash}"
    return [json.loads(line) for p in BatchJob(captioner, store).write_request_files(images, folder)
            for line in p.read_text().splitlines()]


def _result(request: dict, body: dict | None = None, **fields) -> dict:
    """A 200 result line answering ``request`` (``body`` replaces parts of the usual body)."""
    usual = {"model": request["body"]["model"], "choices": [{"message": {"content": "a caption"}, "finish_reason": "stop"}],
             "usage": {"prompt_tokens": 300, "completion_tokens": 20}}
    return {"custom_id": request["custom_id"], "response": {"status_code": 200, "body": usual | (body or {})}} | fields


MALFORMED = {
    "response-text": {"response": "oops"},
    "response-list": {"response": [1, 2]},
    "choices-object": {"body": {"choices": {"a": 1}}},
    "usage-list": {"body": {"usage": [1]}},
    "tokens-text": {"body": {"usage": {"prompt_tokens": "abc", "completion_tokens": 3}}},
    "caption-surrogate": {"body": {"choices": [{"message": {"content": "a roof \ud800 here"}}]}},
}


@pytest.mark.parametrize("case", MALFORMED, ids=list(MALFORMED))
def test_import_refuses_a_malformed_line_whole_and_commits_nothing(tmp_path, capsys, case):
    images = make_gallery(tmp_path / "images", 3)
    cache = tmp_path / "cache"
    with CaptionStore(cache / "captions.sqlite") as store:
        requests = _recorded_requests(tmp_path, store, images)
    bad = MALFORMED[case]
    lines = [_result(requests[0]), _result(requests[1], bad.get("body"), **{k: v for k, v in bad.items() if k != "body"})]
    output = tmp_path / "results.jsonl"
    output.write_text("".join(json.dumps(line) + "\n" for line in lines))
    code, _, err = run_main(["captions", "import", str(output), "--cache-dir", str(cache)], capsys)
    (line,) = [x for x in err.splitlines() if x.strip()]
    assert code == 2 and line.startswith(f"error: {output} line 2: ") and "Traceback" not in err, err
    with CaptionStore(cache / "captions.sqlite") as store:  # not even line 1: the file is refused whole
        assert store.count() == 0 and store.failures() == [] and [r for r in store.runs() if r["kind"] == "import"] == []


def test_import_refuses_a_caption_of_another_model_and_names_the_prompts(tmp_path, capsys):
    images = make_gallery(tmp_path / "images", 2)
    cache = tmp_path / "cache"
    output = tmp_path / "results.jsonl"
    with CaptionStore(cache / "captions.sqlite") as store:
        requests = _recorded_requests(tmp_path, store, images)
    mini = CAPTIONERS.create("openai:gpt-4o-mini")

    # a line made by another model is not filed under the requests it answers
    output.write_text(json.dumps(_result(requests[0], {"model": "llava-1.5-7b"})) + "\n")
    code, _, err = run_main(["captions", "import", str(output), "--cache-dir", str(cache)], capsys)
    assert code == 2 and f"{output} line 1" in err and "llava-1.5-7b" in err and "--any-model" in err
    # a dated snapshot of the requested model is the same model; --any-model files any
    output.write_text(json.dumps(_result(requests[0], {"model": "gpt-4o-mini-2024-07-18"})) + "\n"
                      + json.dumps(_result(requests[1], {"model": "llava-1.5-7b"})) + "\n")
    code, out, _ = run_main(["captions", "import", str(output), "--cache-dir", str(cache), "--any-model"], capsys)
    assert code == 0 and "2 new captions" in out
    with CaptionStore(cache / "captions.sqlite") as store:
        assert store.count(mini.id, mini.prompt_hash) == 2

    # the same images requested under two prompts: the error names both prompt hashes and --prompt
    images = make_gallery(tmp_path / "more", 3)[2:]
    with CaptionStore(cache / "captions.sqlite") as store:
        a = _recorded_requests(tmp_path, store, images, prompt="prompt A")
        _recorded_requests(tmp_path, store, images, prompt="prompt B")
    hashes = [prompt_hash("prompt A"), prompt_hash("prompt B")]
    output.write_text(json.dumps(_result(a[0])) + "\n")
    code, _, err = run_main(["captions", "import", str(output), "--cache-dir", str(cache)], capsys)
    assert code == 2 and all(h in err for h in hashes) and "--prompt" in err
    # --captioner without --prompt does not file them under the default prompt: it names the recorded ones
    spec = ["--captioner", "openai:gpt-4o-mini"]
    code, _, err = run_main(["captions", "import", str(output), "--cache-dir", str(cache), *spec], capsys)
    assert code == 2 and all(h in err for h in hashes) and "--prompt" in err
    code, out, _ = run_main(["captions", "import", str(output), "--cache-dir", str(cache), *spec, "--prompt", "prompt A"], capsys)
    assert code == 0 and "1 new captions" in out
    with CaptionStore(cache / "captions.sqlite") as store:
        assert store.count(mini.id, prompt_hash("prompt A")) == 1
        assert store.count(mini.id, mini.prompt_hash) == 2  # nothing more under the default prompt
