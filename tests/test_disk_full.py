"""A full disk (issue 18.4): one line naming the file, exit 2, nothing half-written, the stores consistent.
Runs on a small tmpfs (root only; skipped where mounting is not allowed)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from conftest import run_cli


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)],
                                           capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _fill(disk: Path, leave: int) -> None:
    free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    (disk / "filler").write_bytes(b"\0" * max(0, free - leave))


def test_index_on_a_full_disk_is_one_line(small_disk, small_gallery):
    _fill(small_disk, 40_000)
    result = run_cli(["index", "--data", small_gallery, "--cache-dir", small_disk / "cache"])
    assert result.code == 2, result.output
    assert "Traceback" not in result.stderr and "no space left on device" in result.error_lines[-1]
    assert not list((small_disk / "cache").rglob("*.tmp"))   # no temporary file left behind


@pytest.mark.slow  # evaluates twice
def test_evaluate_output_on_a_full_disk_leaves_no_empty_file(small_disk, small_gallery, tmp_path):
    target = small_disk / "r.json"
    _fill(small_disk, 0)
    result = run_cli(["evaluate", "--data", small_gallery, "--cache-dir", tmp_path / "cache", "--t2i-only",
                      "--output-json", target])
    assert result.code == 2 and "no space left on device" in result.error_lines[-1] and str(target) in result.stderr
    assert not target.exists()
    (small_disk / "filler").unlink()
    assert run_cli(["evaluate", "--data", small_gallery, "--cache-dir", tmp_path / "cache", "--t2i-only",
                    "--output-json", target]).code == 0
    assert "sentence" in json.loads(target.read_text())


def test_a_full_disk_says_no_space_left_and_keeps_what_was_committed(small_disk):
    from cgrs.captioners import CaptionOutcome, CaptionStore
    from cgrs.captioners.store import CaptionStoreError

    db = small_disk / "captions.sqlite"
    with CaptionStore(db) as store:
        store.put_many("cap", "ph", [(CaptionOutcome(f"k{i}", text=f"caption {i}"), f"img{i}") for i in range(20)])
    _fill(small_disk, 0)
    result = run_cli(["captions", "check", "--store", db])
    assert result.code == 2 and f"caption store {db}: no space left on device" in result.stderr, result.stderr
    assert "damaged" not in result.stderr
    with pytest.raises(CaptionStoreError, match="no space left on device"):
        with CaptionStore(db) as store:
            store.put_many("cap", "ph", [(CaptionOutcome(f"n{i}", text="x" * 200), f"new{i}") for i in range(500)])
    fresh = small_disk / "fresh" / "captions.sqlite"
    with pytest.raises(CaptionStoreError, match=f"caption store {fresh}: no space left on device"):
        CaptionStore(fresh)
    (small_disk / "filler").unlink()
    result = run_cli(["captions", "check", "--store", db])
    assert result.code == 0 and "is intact: 20 captions" in result.output  # what was committed before is all there
