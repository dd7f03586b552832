import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cgrs.captioners import Captioner, CaptionOutcome, CaptionStore, prompt_hash, run_captioner
from cgrs.data import GalleryImage

HERE = Path(__file__).resolve().parent


class Flaky(Captioner):
    """Fails on the images named in ``fail``; counts what it is asked for."""

    id = "test-flaky"
    prompt = "describe"
    batch_size = 2

    def __init__(self, fail=()):
        self.fail, self.asked = set(fail), []

    def caption_batch(self, jobs):
        self.asked += [j.image_id for j in jobs]
        return [CaptionOutcome(j.key, error="model said no") if j.image_id in self.fail
                else CaptionOutcome(j.key, text=f"caption {j.image_id}", prompt_tokens=3, completion_tokens=5) for j in jobs]


def _images(tmp_path, demo_dir, n=5):
    files = sorted((demo_dir / "images").iterdir())[:n]
    return [GalleryImage(f.stem, f) for f in files]


def test_each_image_captioned_once_failures_recorded_then_retried(tmp_path, demo_dir):
    images = _images(tmp_path, demo_dir)
    store = CaptionStore(tmp_path / "c.sqlite")
    flaky = Flaky(fail={images[1].image_id})
    # the same image listed many times (as by many queries) is captioned once
    report = run_captioner(flaky, images + images + images[:2], store)
    assert flaky.asked == [i.image_id for i in images]
    assert (report.requested, report.cached, report.captioned, report.failed) == (5, 0, 4, 1)
    assert report.prompt_tokens == 12 and report.completion_tokens == 20
    failure = store.failures("test-flaky")[0]
    assert failure["image_id"] == images[1].image_id and failure["reason"] == "model said no"
    # a rerun asks only for the failed image; success clears the failure
    healed = Flaky()
    report = run_captioner(healed, images, store)
    assert healed.asked == [images[1].image_id] and report.cached == 4 and report.captioned == 1
    assert store.failures() == [] and store.count("test-flaky") == 5


def test_first_write_wins_and_keys_separate_prompt_and_captioner(tmp_path):
    store = CaptionStore(tmp_path / "c.sqlite")
    ph = prompt_hash("p")
    assert store.put("cap", ph, CaptionOutcome("k1", text="first"))
    assert not store.put("cap", ph, CaptionOutcome("k1", text="second"))
    assert store.get("k1", "cap", ph) == "first"
    assert store.get("k1", "cap", prompt_hash("other prompt")) is None
    assert store.get("k1", "other-captioner", ph) is None
    store.put("cap", prompt_hash("other prompt"), CaptionOutcome("k1", text="third"))
    assert [c.caption for c in store.captions(image_key="k1")] == ["first", "third"]
    store.remember_prompt(ph, "p")
    n = store.export_jsonl(tmp_path / "export.jsonl")
    assert n == 2 and '"prompt": "p"' in (tmp_path / "export.jsonl").read_text()


def test_lookups_over_more_keys_than_sqlite_takes_at_once(tmp_path):
    """get_many, missing and the batch lookups ask in chunks: 1,200 keys (SQLite takes 999 variables)."""
    keys = [f"k{i:04d}" for i in range(1200)]
    with CaptionStore(tmp_path / "c.sqlite") as store:
        written, _ = store.put_many("cap", "ph", [(CaptionOutcome(k, text=f"caption {k}"), k) for k in keys[::2]])
        assert written == 600 and len(store.get_many(keys + keys[:10], "cap", "ph")) == 600
        assert store.missing(keys, "cap", "ph") == keys[1::2]
        store.record_batch_file({"file_key": "f-0", "sha256": "s", "captioner_id": "cap", "prompt_hash": "ph", "state": "planned",
                                 "n_requests": len(keys), "n_bytes": 1}, [(k, k, None) for k in keys])
        assert store.covered_keys("cap", "ph") == set(keys) and store.covered_keys("cap", "ph", ["done"]) == set()
        found = store.requests_by_custom_id(keys)
        assert len(found) == 1200 and found[keys[-1]] == [{"image_key": keys[-1], "image_id": None, "captioner_id": "cap",
                                                          "prompt_hash": "ph", "file_key": "f-0", "state": "planned"}]
        assert [row["file_key"] for row in store.batch_files("cap", "ph", states=["planned"])] == ["f-0"]


def test_batch_exception_is_recorded_per_image(tmp_path, demo_dir):
    class Broken(Flaky):
        id = "broken"

        def caption_batch(self, jobs):
            raise RuntimeError("CUDA out of memory")

    store = CaptionStore(tmp_path / "c.sqlite")
    report = run_captioner(Broken(), _images(tmp_path, demo_dir, 3), store)
    assert report.failed == 3 and all("CUDA out of memory" in f["reason"] for f in store.failures("broken"))


def test_sigkill_mid_run_loses_and_redoes_nothing(tmp_path, demo_dir):
    image_dir = tmp_path / "images"
    image_dir.mkdir()
    for f in sorted((demo_dir / "images").iterdir())[:12]:
        (image_dir / f.name).write_bytes(f.read_bytes())
    db, log = tmp_path / "c.sqlite", tmp_path / "asked.log"
    cmd = [sys.executable, str(HERE / "slow_captioner.py"), str(db), str(log), str(image_dir), "0.15"]
    proc = subprocess.Popen(cmd, env=os.environ | {"PYTHONPATH": str(HERE)})
    deadline = time.time() + 60
    committed = 0
    while time.time() < deadline:
        if db.exists():
            try:
                committed = sqlite3.connect(db).execute("SELECT COUNT(*) FROM captions").fetchone()[0]
            except sqlite3.OperationalError:
                committed = 0
        if committed >= 4:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    store = CaptionStore(db)
    before = {c.image_key for c in store.iter_all()}
    assert 4 <= len(before) < 12, "the kill must land mid-run"
    first_run = log.read_text().split()
    log.unlink()
    subprocess.run(cmd[:-1] + ["0"], check=True, env=os.environ | {"PYTHONPATH": str(HERE)})
    second_run = log.read_text().split()
    # nothing committed was lost, and nothing committed was asked for again
    assert before <= {c.image_key for c in store.iter_all()}
    assert not (set(second_run) & before)
    assert store.count("test-slow-echo") == 12
    # at most the one image in flight at the kill was asked for twice
    assert len(set(first_run) & set(second_run)) <= 1


def _filled_store(path, n=3000):
    with CaptionStore(path) as store:
        store.put_many("cap", "ph", [(CaptionOutcome(f"k{i:05d}", text=f"caption text {'x' * 80} {i}"), f"img{i}")
                                     for i in range(n)])
    return path.read_bytes()


def _run_main(args, capsys):
    from unittest import mock

    from cgrs.cli import main

    with mock.patch.object(sys, "argv", ["cgrs", *args]), pytest.raises(SystemExit) as exit_:
        main()
    captured = capsys.readouterr()
    return exit_.value.code or 0, captured.out, captured.err


def test_truncated_or_garbage_store_says_how_to_recover_and_repair_keeps_what_is_readable(tmp_path, capsys):
    from cgrs.captioners.store import CaptionStoreError, check_store

    good = _filled_store(tmp_path / "good.sqlite")
    damaged = {"truncated": good[:len(good) // 2], "garbage": os.urandom(6000)}
    (tmp_path / "images").mkdir()
    from PIL import Image

    Image.new("RGB", (8, 8)).save(tmp_path / "images" / "a.jpg")
    for name, data in damaged.items():
        cache = tmp_path / name
        cache.mkdir()
        db = cache / "captions.sqlite"
        db.write_bytes(data)
        with pytest.raises(CaptionStoreError, match="is damaged"):
            CaptionStore(db)
        # every command that opens it: exit 2, one line naming the file and the way out, no traceback
        for args in (["captions", "stats", "--cache-dir", str(cache)], ["captions", "check", "--store", str(db)],
                     ["caption", "--data", str(tmp_path / "images"), "--captioner", "openai:gpt-4o",
                      "--base-url", "http://127.0.0.1:1/v1", "--cache-dir", str(cache)]):
            code, _, err = _run_main(args, capsys)
            assert code == 2 and "Traceback" not in err, err
            (line,) = [x for x in err.splitlines() if x.strip()]
            assert line.startswith(f"error: caption store {db} is damaged") and "cgrs captions repair" in line
        code, out, _ = _run_main(["captions", "repair", "--store", str(db)], capsys)
        assert code == 0 and "repaired caption store" in out
        assert check_store(db).ok and list(cache.glob("captions.sqlite.damaged-*"))
        with CaptionStore(db) as store:
            rows = list(store.iter_all())
            if name == "truncated":  # a good part of the rows survive, each intact
                assert 500 < len(rows) < 3000
                assert all(r.caption == f"caption text {'x' * 80} {int(r.image_key[1:])}" for r in rows)
            else:
                assert rows == []
            store.put("cap", "ph", CaptionOutcome("new", text="works again"))
        code, out, _ = _run_main(["captions", "check", "--store", str(db)], capsys)
        assert code == 0 and "is intact" in out


def test_read_only_store_serves_captions_and_refuses_writes_before_any_work(tmp_path, demo_dir):
    from cgrs.captioners.store import CaptionStoreError
    from cgrs.errors import CgrsError

    images = _images(tmp_path, demo_dir, 3)
    path = tmp_path / "prebuilt" / "captions.sqlite"
    with CaptionStore(path) as store:
        run_captioner(Flaky(), images[:2], store)
    before = path.read_bytes()
    with CaptionStore(path, read_only=True) as store:
        assert store.read_only and store.get(images[0].key, "test-flaky", prompt_hash("describe")) == "caption " + images[0].image_id
        assert run_captioner(Flaky(), images[:2], store).cached == 2  # a search that finds everything works
        flaky = Flaky()
        with pytest.raises(CgrsError, match="1 images need captions .* is read-only"):
            run_captioner(flaky, images, store)
        assert flaky.asked == []
        with pytest.raises(CaptionStoreError, match="read-only"):
            store.put("test-flaky", prompt_hash("describe"), CaptionOutcome("k", text="t"))
    assert path.read_bytes() == before
    with CaptionStore(tmp_path / "nothing" / "captions.sqlite", read_only=True) as empty:
        assert empty.count() == 0 and empty.missing(["k"], "c", "p") == ["k"]
    assert not (tmp_path / "nothing").exists()
    if os.geteuid() != 0:  # permissions do not bind root
        path.parent.chmod(0o555)
        try:
            with CaptionStore(path) as store:
                assert store.read_only and store.count() == 2
        finally:
            path.parent.chmod(0o755)


def test_repair_leaves_an_intact_store_as_it_is(tmp_path, capsys):
    db = tmp_path / "captions.sqlite"
    before = _filled_store(db, n=50)
    code, out, _ = _run_main(["captions", "repair", "--store", str(db)], capsys)
    assert code == 0 and "intact" in out and "nothing changed" in out
    assert db.read_bytes() == before and not list(tmp_path.glob("*.damaged-*"))


def test_a_file_name_that_is_not_utf8_is_captioned_shown_and_exported(tmp_path, demo_dir, capsys):
    """``caf\\xe9.jpg`` (Latin-1 bytes): the id the data layer gives it is stored, shown and exported."""
    from cgrs.data import open_dataset

    folder = tmp_path / "images"
    folder.mkdir()
    source = sorted((demo_dir / "images").iterdir())[:2]
    (folder / os.fsdecode(b"caf\xe9.jpg")).write_bytes(source[0].read_bytes())
    (folder / "plain.jpg").write_bytes(source[1].read_bytes())
    images = open_dataset(folder).images
    db = tmp_path / "captions.sqlite"

    class Plain(Flaky):
        def caption_batch(self, jobs):
            return [CaptionOutcome(j.key, text=f"a caption of {j.path.stat().st_size} bytes") for j in jobs]

    with CaptionStore(db) as store:
        report = run_captioner(Plain(), images, store)
        assert (report.captioned, report.failed) == (2, 0)
        odd = next(i for i in images if i.image_id.startswith("caf"))
        assert len(store.captions(image_id=odd.image_id)) == 1
    code, out, _ = _run_main(["captions", "show", odd.image_id, "--store", str(db)], capsys)
    assert code == 0 and f"a caption of {odd.path.stat().st_size} bytes" in out
    code, out, _ = _run_main(["captions", "export", "-", "--store", str(db)], capsys)
    assert code == 0 and len(out.splitlines()) == 2


def test_a_full_disk_is_named_not_called_damaged(tmp_path, capsys, monkeypatch):
    """The same without a tmpfs: SQLite's "disk I/O error" on a disk with nothing free."""
    import shutil

    from cgrs.captioners import store as store_module
    from cgrs.captioners.store import CaptionStoreError

    db = tmp_path / "captions.sqlite"
    _filled_store(db, n=5)
    monkeypatch.setattr(store_module.shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(1 << 20, 1 << 20, 0))

    def connect(*args, **kwargs):
        raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setattr(sqlite3, "connect", connect)
    with pytest.raises(CaptionStoreError, match=f"caption store {tmp_path / 'new.sqlite'}: no space left on device"):
        CaptionStore(tmp_path / "new.sqlite")
    code, _, err = _run_main(["captions", "check", "--store", str(db)], capsys)
    assert code == 2 and "no space left on device" in err and "damaged" not in err
