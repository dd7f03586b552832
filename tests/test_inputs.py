"""Every wrong input to the ``cgrs`` command line stops with exit code 2 and one ``error: ...`` line that
names the flag, file or record, before any work, and leaves nothing half-written (issue 11).

The commands run through the real entry point (``cgrs.cli.main``, in this process: ``run_cli``);
the read-only cache runs a real ``cgrs`` process on a read-only mount."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import assert_one_line_error, run_cli

DEMO_IMAGES = Path(__file__).resolve().parents[1] / "src" / "cgrs" / "assets" / "demo" / "images"
FEW = ("forest80", "forest81", "beach80", "harbor80", "river80", "golfcourse80")


def _folder(root: Path, names=FEW) -> Path:
    """A tiny image folder of real demo images."""
    root.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copy(DEMO_IMAGES / f"{name}.jpg", root / f"{name}.jpg")
    return root


def _tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*")) if path.exists() else []


# -- flags out of range: refused before anything is read, loaded or written ----------------------
@pytest.mark.parametrize("args, fragments", [
    (["search", ""], ["query '' is empty"]),
    (["search", "   "], ["query '   ' is empty"]),
    (["search", "fine", "   "], ["query '   ' is empty"]),
    (["search", "trees", "-k", "-5"], ["-k -5: must be at least 1"]),
    (["search", "trees", "-k", "0"], ["-k 0: must be at least 1"]),
    (["sweep-alpha", "--steps", "0"], ["--steps 0: must be between 2 and 1001"]),
    (["sweep-alpha", "--steps", "-3"], ["--steps -3: must be between 2 and 1001"]),
    (["sweep-alpha", "--steps", "100000000"], ["--steps 100000000: must be between 2 and 1001"]),
    (["serve", "--max-k", "0"], ["--max-k 0: must be at least 1"]),
    (["serve", "--port", "-1"], ["--port -1: must be between 1 and 65535"]),
    (["serve", "--port", "70000"], ["--port 70000: must be between 1 and 65535"]),
    (["serve", "--max-query-chars", "-1"], ["--max-query-chars -1: must be at least 1"]),
    (["index", "--index", "faiss-ivf", "--set", "index_options.nprobe=-1"], ["index 'faiss-ivf'", "nprobe", ">= 1"]),
    (["index", "--index", "faiss-hnsw", "--set", "index_options.ef_search=0"], ["index 'faiss-hnsw'", "ef_search", ">= 1"]),
    (["index", "--set", "top_k"], ["--set", "top_k"]),
    (["search", "trees", "--device", "tpu"], ["device", "'tpu' is not a device", "cpu, cuda"]),
    (["demo", "--query", " "], ["--query ' ' is empty"]),
])
def test_out_of_range_flags_are_one_line_before_any_work(tmp_path, args, fragments):
    cache = tmp_path / "cache"
    result = run_cli([*args, "--cache-dir", str(cache)] if args[0] != "sweep-alpha" else
                     [*args, "--cache-dir", str(cache), "-o", str(tmp_path / "sweep")])
    assert_one_line_error(result, *fragments)
    assert not cache.exists() and not (tmp_path / "sweep").exists()  # nothing created, nothing loaded


def test_cuda_on_a_cpu_only_torch_is_one_line():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this torch sees a GPU")
    result = run_cli(["search", "trees", "--device", "cuda"])
    assert_one_line_error(result, "'cuda'", "use cpu")


# -- bad data files: named with the record or line ---------------------------------------------
def test_non_utf8_captions_jsonl_names_file_and_line(tmp_path):
    folder = _folder(tmp_path / "data" / "images", FEW[:2]).parent
    good = json.dumps({"image": "images/forest80.jpg", "captions": ["trees"]}).encode()
    (folder / "captions.jsonl").write_bytes(good + b"\n" + b'{"image": "images/forest81.jpg", "captions": ["caf\xe9"]}\n')
    result = run_cli(["evaluate", "--data", str(folder), "--cache-dir", str(tmp_path / "cache")])
    assert_one_line_error(result, f"{folder / 'captions.jsonl'}:2: not UTF-8", "save the file as UTF-8")


@pytest.mark.parametrize("records, fragments", [
    ([], ["test.json: no records"]),
    ([{"image_id": "0001/a", "image": "forest80.jpg", "caption": ["trees"]},
      {"image_id": "0001/a", "image": "forest81.jpg", "caption": ["more trees"]}],
     ["test.json: record 1: field 'image_id': duplicate '0001/a' (first in record 0)"]),
])
def test_geotext_json_without_images_or_with_a_repeated_id(tmp_path, records, fragments):
    folder = _folder(tmp_path / "geo", FEW[:2])
    (folder / "test.json").write_text(json.dumps(records))
    result = run_cli(["evaluate", "--data", str(folder / "test.json"), "--cache-dir", str(tmp_path / "cache")])
    assert_one_line_error(result, *fragments)


def test_a_decompression_bomb_names_the_file_and_how_to_allow_it(tmp_path):
    from test_images import _png_header

    folder = tmp_path / "huge"
    folder.mkdir()
    _png_header(folder / "huge.png", 14_000, 14_000)
    cache = tmp_path / "cache"
    result = run_cli(["index", "--data", str(folder), "--cache-dir", str(cache)])
    assert_one_line_error(result, "huge.png", "CGRS_MAX_IMAGE_PIXELS=196000000")
    assert not list(cache.rglob("shard-*"))  # no shard written


# -- output paths: checked before the run, not after it -----------------------------------------
@pytest.fixture
def a_file(tmp_path) -> Path:
    path = tmp_path / "taken"
    path.write_text("not a folder\n")
    return path


@pytest.mark.parametrize("make_args, fragments", [
    (lambda t, f: ["evaluate", "--output-json", str(t)], ["--output-json", "is a folder"]),
    (lambda t, f: ["evaluate", "--output-json", str(f / "r.json")], ["--output-json", "is a file, not a folder"]),
    (lambda t, f: ["evaluate", "--output-json", "/proc/cgrs-nope/r.json"], ["--output-json", "cannot write in"]),
    (lambda t, f: ["evaluate", "--report-json", str(t)], ["--report-json", "is a folder"]),
    (lambda t, f: ["evaluate", "--per-query", str(t)], ["--per-query", "is a folder"]),
    (lambda t, f: ["demo", "-o", str(f)], ["--output", "is a file"]),
    (lambda t, f: ["sweep-alpha", "-o", str(f)], ["--output", "is a file"]),
    (lambda t, f: ["captions", "export", str(t)], ["FILE", "is a folder"]),
    (lambda t, f: ["validate-submission", str(t)], ["is a folder; give the submission file"]),
])
def test_output_paths_are_checked_first(tmp_path, a_file, make_args, fragments):
    before = a_file.read_text()
    result = run_cli(make_args(tmp_path, a_file) + (["--cache-dir", str(tmp_path / "cache")]
                                                    if make_args(tmp_path, a_file)[0] != "validate-submission" else []))
    assert_one_line_error(result, *fragments)
    assert a_file.read_text() == before and not (tmp_path / "cache").exists()


def test_submit_output_that_is_a_file(tmp_path, a_file):
    gallery = _folder(tmp_path / "g", [f"forest8{n}" for n in range(10)])
    queries = tmp_path / "q.txt"
    queries.write_text("q_00001\ttrees\n")
    result = run_cli(["submit", "--data", str(gallery), "--queries", str(queries), "-o", str(a_file)])
    assert_one_line_error(result, "--output", "is a file")


# -- cache folders ------------------------------------------------------------------------------
@pytest.mark.parametrize("where, fragments", [
    ("file", ["--cache-dir", "is a file, not a folder"]),
    ("/proc/cgrs-cache", ["--cache-dir /proc/cgrs-cache", "cannot write in"]),
    ("/proc", ["--cache-dir /proc", "cannot write in"]),   # exists, takes no files: index must write
])
def test_unusable_cache_dirs(tmp_path, a_file, where, fragments):
    cache = a_file if where == "file" else Path(where)
    result = run_cli(["index", "--data", str(_folder(tmp_path / "g", FEW[:1])), "--cache-dir", str(cache)])
    assert_one_line_error(result, *fragments)


def test_cache_dir_defaults_and_first_write_is_announced(tmp_path, monkeypatch):
    from platformdirs import user_cache_dir

    from cgrs.pipeline import PipelineConfig

    monkeypatch.delenv("CGRS_CACHE_DIR")
    assert PipelineConfig().cache_dir == Path(user_cache_dir("cgrs"))
    monkeypatch.setenv("CGRS_CACHE_DIR", str(tmp_path / "env-cache"))
    assert PipelineConfig().cache_dir == tmp_path / "env-cache"
    assert PipelineConfig(cache_dir=tmp_path / "flag").cache_dir == tmp_path / "flag"

    from cgrs.cli.common import build_config

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        build_config(None, cache="read")
        build_config(None, cache="read")
    assert (tmp_path / "env-cache").is_dir()
    assert err.getvalue().count(f"created the cache folder {tmp_path / 'env-cache'}") == 1  # said once


# -- submissions: validated before ranking; nothing invalid left behind -----------------------------
def test_submit_refuses_names_that_are_not_track_ids_before_ranking(tmp_path):
    gallery = _folder(tmp_path / "g", [f"forest8{n}" for n in range(10)])
    queries = tmp_path / "q.txt"
    queries.write_text("q_00001\ttrees\n")
    out = tmp_path / "sub"
    result = run_cli(["submit", "--data", str(gallery), "--queries", str(queries), "-o", str(out),
                      "--cache-dir", str(tmp_path / "cache")])
    assert_one_line_error(result, str(gallery), "10 of 10 image names are not Track 4 ids image_<hex>", "'forest80'")
    assert not list(out.glob("submission*")) and not list((tmp_path / "cache").rglob("shard-*"))


def test_submit_refuses_a_bad_query_id_and_leaves_no_file(tmp_path):
    gallery = tmp_path / "g"
    gallery.mkdir()
    for n, name in enumerate(FEW + FEW[:4]):
        shutil.copy(DEMO_IMAGES / f"{name}.jpg", gallery / f"image_{n:08x}.jpg")
    queries = tmp_path / "q.txt"
    queries.write_text("q_00001\ttrees\nquery-two\tboats\n")
    out = tmp_path / "sub"
    result = run_cli(["submit", "--data", str(gallery), "--queries", str(queries), "-o", str(out)])
    assert_one_line_error(result, str(queries), "'query-two'")
    assert not list(out.glob("submission*"))


def test_the_writer_validates_before_writing(tmp_path):
    from cgrs.errors import DataError
    from cgrs.submit import make_submission

    ids = [f"image_{n:08x}" for n in range(10)]
    with pytest.raises(DataError, match="1 queries of the queries file have no line"):
        make_submission({"q_00001": ids}, tmp_path / "out", expected_queries=["q_00001", "q_00002"], gallery_ids=ids)
    with pytest.raises(DataError, match="'forest80' is not an image id of the form image_<hex>"):
        make_submission({"q_00001": ["forest80", *ids[1:]]}, tmp_path / "out", gallery_ids=["forest80", *ids[1:]])
    assert _tree(tmp_path / "out") == []  # no submission.txt, no temporary file


# -- a prebuilt cache on a read-only disk serves searches ---------------------------------------------
def _read_only_runner(cache: Path) -> list[str] | None:
    """A command prefix that runs its command with ``cache`` mounted read-only (root: a private mount
    namespace), or None where that cannot be done here (then ``chmod`` does it for a non-root user)."""
    if os.geteuid() != 0:
        return []
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True) if shutil.which("unshare") else None
    if probe is None or probe.returncode != 0:
        return None
    script = f'mount --bind "{cache}" "{cache}" && mount -o remount,ro,bind "{cache}" && exec "$@"'
    return ["unshare", "-m", "sh", "-c", script, "sh"]


def test_a_command_that_stores_refuses_a_read_only_cache(tmp_path):
    cache = tmp_path / "cache"
    (cache / "embeddings").mkdir(parents=True)
    prefix = _read_only_runner(cache)
    if prefix is None:
        pytest.skip("no way to mount the cache read-only here")
    if not prefix:
        for path in [cache, *cache.rglob("*")]:
            path.chmod(0o555)
    gallery = _folder(tmp_path / "g", FEW[:1])
    index = subprocess.run(prefix + [sys.executable, "-m", "cgrs", "index", "--data", str(gallery), "--cache-dir", str(cache)],
                           capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=600)
    assert index.returncode == 2 and "Traceback" not in index.stderr, index.stderr
    assert index.stderr.strip().splitlines()[-1].startswith(f"error: --cache-dir {cache}: cannot write in {cache}")
    if not prefix:
        for path in [cache, *cache.rglob("*")]:
            path.chmod(0o755)
    assert _tree(cache) == ["embeddings"]


@pytest.mark.slow
def test_a_read_only_prebuilt_cache_serves_search(tmp_path):
    gallery = _folder(tmp_path / "g", FEW)
    cache = tmp_path / "cache"
    query = "many green trees in a dense forest"
    first = run_cli(["search", query, "--data", str(gallery), "--cache-dir", str(cache), "--json"])
    assert first.code == 0, first.output
    files = {p: p.read_bytes() for p in cache.rglob("*") if p.is_file()}

    prefix = _read_only_runner(cache)
    if prefix is None:
        pytest.skip("no way to mount the cache read-only here")
    if not prefix:
        for path in [cache, *cache.rglob("*")]:
            path.chmod(path.stat().st_mode & ~0o222)
    cgrs = [sys.executable, "-m", "cgrs"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    again = subprocess.run(prefix + cgrs + ["search", query, "--data", str(gallery), "--cache-dir", str(cache), "--json"],
                           capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0, again.stderr
    assert "read-only: using what it holds" in again.stderr
    answer, before = json.loads(again.stdout), json.loads(first.stdout)
    assert [h["image_id"] for h in answer["hits"]] == [h["image_id"] for h in before["hits"]]

    # a gallery the read-only cache does not hold: one line, before any image is embedded
    _folder(gallery, ["airplane80"])
    more = subprocess.run(prefix + cgrs + ["search", query, "--data", str(gallery), "--cache-dir", str(cache)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert more.returncode == 2 and "Traceback" not in more.stderr, more.stderr
    assert "is read-only and lacks 1 vector(s)" in more.stderr.strip().splitlines()[-1]

    if not prefix:
        for path in [cache, *cache.rglob("*")]:
            path.chmod(path.stat().st_mode | 0o200)
    assert {p: p.read_bytes() for p in cache.rglob("*") if p.is_file()} == files  # not a byte changed


def test_an_embedding_store_opened_read_only_serves_and_writes_nothing(tmp_path):
    import numpy as np

    from cgrs.errors import DataError
    from cgrs.index import EmbeddingStore

    vectors = np.eye(4, dtype=np.float32)
    EmbeddingStore(tmp_path, "enc").put(["a", "b", "c", "d"], vectors)
    files = _tree(tmp_path)
    store = EmbeddingStore(tmp_path, "enc", read_only=True, mmap_min_bytes=1)
    assert store.read_only and len(store) == 4
    np.testing.assert_array_equal(store.matrix(["d", "a"]), vectors[[3, 0]])  # no gallery file assembled

    def compute(_positions):
        raise AssertionError("a read-only store must refuse before computing")

    with pytest.raises(DataError, match=r"is read-only and lacks 1 vector\(s\)"):
        store.fill(["a", "e"], compute)
    with pytest.raises(DataError, match="is read-only"):
        store.put(["e"], vectors[:1])
    assert store.fill(["a", "b"], compute) == 0  # nothing missing: nothing to refuse
    assert _tree(tmp_path) == files
    # a folder that cannot be created (here under /proc) opens as an empty read-only store
    nowhere = EmbeddingStore(Path("/proc/cgrs-no-such-place"), "enc")
    assert nowhere.read_only and len(nowhere) == 0 and nowhere.missing(["a"]) == ["a"]


def test_a_cache_that_takes_no_files_is_used_read_only_where_nothing_must_be_written():
    from cgrs.cli.common import check_cache_dir
    from cgrs.errors import DataError

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert check_cache_dir(Path("/proc"), "--cache-dir", writable=False) is False
    assert "cgrs: the cache /proc is read-only: using what it holds, storing nothing" in err.getvalue()
    with pytest.raises(DataError, match="--cache-dir /proc: cannot write in /proc"):
        check_cache_dir(Path("/proc"), "--cache-dir", writable=True)


def test_a_query_that_is_not_text_is_one_line_before_any_work(tmp_path):
    """An undecodable shell argument (``$'river \\xff bridge'`` arrives as a lone surrogate) is refused, naming it."""
    result = run_cli(["search", "river \udcff bridge", "--cache-dir", str(tmp_path / "cache")])
    assert_one_line_error(result, "surrogate")
    assert not (tmp_path / "cache").exists()


def test_a_missing_server_extra_is_one_line(tmp_path):
    import subprocess
    import sys

    script = ("import sys; sys.modules['uvicorn'] = None; sys.argv = ['cgrs', 'serve', '--cache-dir', sys.argv[1]]\n"
              "from cgrs.cli import main\nmain()")
    proc = subprocess.run([sys.executable, "-c", script, str(tmp_path / "c")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "pip install 'cgrs[server]'" in proc.stderr and "Traceback" not in proc.stderr
