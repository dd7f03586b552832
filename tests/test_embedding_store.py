"""The embedding store: round trips in any order, buffered shards, crash safety, gallery matrices."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from cgrs.index import EmbeddingStore, gallery_fingerprint


def vectors(n: int, d: int = 16, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, d)).astype(np.float32)


def keys(n: int, prefix: str = "k") -> list[str]:
    return [f"{prefix}{i:06d}" for i in range(n)]


def shard_files(store: EmbeddingStore) -> list:
    return sorted(store.dir.glob("shard-*.npy"))


def test_round_trip_any_order_matches_row_by_row(tmp_path):
    v, k = vectors(1000), keys(1000)
    store = EmbeddingStore(tmp_path, "enc", shard_rows=128)
    assert store.fill(k, lambda pos: v[pos], batch=50) == 1000
    assert len(shard_files(store)) == 7  # a shard at each batch past 128 rows (150), not one per 50-image batch
    rng = np.random.default_rng(1)
    for order in (np.arange(1000), rng.permutation(1000), rng.integers(0, 1000, 3000)):
        wanted = [k[i] for i in order]
        np.testing.assert_array_equal(store.get(wanted), v[order])
    reopened = EmbeddingStore(tmp_path, "enc")
    assert len(reopened) == 1000 and reopened.dim == 16
    np.testing.assert_array_equal(reopened.get(k[::-1]), v[::-1])
    assert reopened.fill(k, lambda pos: pytest.fail("recomputed a stored vector")) == 0
    assert reopened.missing(k[:5] + ["new"]) == ["new"]
    with pytest.raises(KeyError, match="not in the embedding store"):
        reopened.get(["nope"])
    assert store.get([]).shape == (0, 16)


def test_encoders_are_kept_apart(tmp_path):
    a, b = EmbeddingStore(tmp_path, "enc-a"), EmbeddingStore(tmp_path, "enc-b")
    a.put(["x"], vectors(1))
    assert "x" in a and "x" not in b and a.dir != b.dir


def test_put_drops_stored_and_repeated_keys(tmp_path):
    store = EmbeddingStore(tmp_path, "enc")
    v = vectors(3)
    assert store.put(["a", "b", "a"], v) == 2
    assert store.put(["a", "c"], v[:2]) == 1
    np.testing.assert_array_equal(store.get(["a", "b", "c"]), np.stack([v[0], v[1], v[1]]))
    written = [k for f in store.dir.glob("*.keys") for k in f.read_text().split()]
    assert sorted(written) == ["a", "b", "c"]


def test_writer_flushes_on_size_time_and_error(tmp_path):
    store = EmbeddingStore(tmp_path, "enc")
    with store.writer(shard_rows=10, flush_s=3600) as writer:
        for i in range(3):
            writer.add(keys(4, f"s{i}-"), vectors(4, seed=i))
        assert len(shard_files(store)) == 1   # 12 rows: one shard of 12 written at the 10-row mark
    with store.writer(shard_rows=10_000, flush_s=0) as writer:
        writer.add(["t1"], vectors(1))
        assert "t1" in store                  # flush_s=0: every batch is committed at once
    with pytest.raises(RuntimeError):
        with store.writer(shard_rows=10_000, flush_s=3600) as writer:
            writer.add(["u1", "u2"], vectors(2))
            raise RuntimeError("crash in the caller")
    assert "u1" in EmbeddingStore(tmp_path, "enc")  # buffered work is kept when the caller fails


def test_two_writers_never_clobber(tmp_path):
    first, second = EmbeddingStore(tmp_path, "enc"), EmbeddingStore(tmp_path, "enc")
    first.put(["a"], vectors(1, seed=1))
    second.put(["b"], vectors(1, seed=2))   # same shard number, different file
    merged = EmbeddingStore(tmp_path, "enc")
    np.testing.assert_array_equal(merged.get(["a", "b"]), np.concatenate([vectors(1, seed=1), vectors(1, seed=2)]))


def test_partial_files_are_ignored(tmp_path):
    store = EmbeddingStore(tmp_path, "enc")
    store.put(["a"], vectors(1))
    (store.dir / "shard-000007-deadbeef.npy").write_bytes(b"partial")  # a shard whose keys never landed
    (store.dir / "shard-000008-cafebabe.keys.tmp-1234").write_text("zzz\n")
    reopened = EmbeddingStore(tmp_path, "enc")
    assert len(reopened) == 1 and reopened.missing(["a", "zzz"]) == ["zzz"]


CRASHING_FILL = """
import sys, time
import numpy as np
from cgrs.index import EmbeddingStore
store = EmbeddingStore(sys.argv[1], "enc", shard_rows=20, flush_s=3600)
keys = [f"k{i:06d}" for i in range(400)]
def compute(pos):
    time.sleep(0.02)
    return np.asarray(pos, dtype=np.float32)[:, None].repeat(8, 1)
store.fill(keys, compute, batch=10)
"""


def test_killed_fill_keeps_whole_shards_and_resumes(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(CRASHING_FILL), str(tmp_path)])
    slug_dirs = lambda: list(tmp_path.glob("enc-*"))  # noqa: E731
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if slug_dirs() and len(list(slug_dirs()[0].glob("shard-*.keys"))) >= 3:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    store = EmbeddingStore(tmp_path, "enc")
    assert 60 <= len(store) < 400, "killed too early or too late"
    committed = sorted(store._where)
    np.testing.assert_array_equal(store.get(committed)[:, 0], [int(k[1:]) for k in committed])  # whole, correct rows
    all_keys = [f"k{i:06d}" for i in range(400)]
    computed: list[int] = []

    def compute(pos):
        computed.extend(pos)
        return np.asarray(pos, dtype=np.float32)[:, None].repeat(8, 1)

    assert store.fill(all_keys, compute, batch=10) == 400 - len(committed)
    assert not {all_keys[i] for i in computed} & set(committed)
    np.testing.assert_array_equal(EmbeddingStore(tmp_path, "enc").get(all_keys)[:, 0], np.arange(400))


def test_matrix_small_in_memory_large_memory_mapped(tmp_path):
    v, k = vectors(3000, 8), keys(3000)
    store = EmbeddingStore(tmp_path, "enc", shard_rows=256)
    store.fill(k, lambda pos: v[pos], batch=100)
    order = np.random.default_rng(2).permutation(3000)
    wanted = [k[i] for i in order]
    small = store.matrix(wanted)
    assert not isinstance(small, np.memmap)
    np.testing.assert_array_equal(small, v[order])
    big = store.matrix(wanted, mmap_min_bytes=0)
    assert isinstance(big, np.memmap) and not big.flags.writeable
    np.testing.assert_array_equal(big, v[order])
    path = store.dir / "galleries" / f"{gallery_fingerprint(wanted)}.npy"
    assert path.exists()
    mtime = path.stat().st_mtime_ns
    again = EmbeddingStore(tmp_path, "enc").matrix(wanted, mmap_min_bytes=0)
    np.testing.assert_array_equal(again, v[order])
    assert path.stat().st_mtime_ns >= mtime and len(list(path.parent.glob("*.npy"))) == 1  # reused
    other = store.matrix(k, mmap_min_bytes=0)  # another order is another gallery
    assert len(list(path.parent.glob("*.npy"))) == 2
    np.testing.assert_array_equal(other, v)
    assert gallery_fingerprint(k) != gallery_fingerprint(k[:-1]) != gallery_fingerprint(wanted)


def test_compact_merges_small_shards(tmp_path):
    v, k = vectors(500), keys(500)
    store = EmbeddingStore(tmp_path, "enc", shard_rows=16)
    store.fill(k, lambda pos: v[pos], batch=16)
    assert len(shard_files(store)) == 32
    assert store.compact(min_rows=200) == 32
    assert len(shard_files(store)) == 3
    np.testing.assert_array_equal(store.get(k), v)
    reopened = EmbeddingStore(tmp_path, "enc")
    assert len(reopened) == 500
    np.testing.assert_array_equal(reopened.get(k[::-1]), v[::-1])


def test_whole_gallery_from_big_shards(tmp_path):
    """The common case: a whole gallery, stored in order, read back (one slice copy per shard)."""
    n = 50_000
    v = vectors(n, 8)
    store = EmbeddingStore(tmp_path, "enc", shard_rows=20_000)
    store.fill(keys(n), lambda pos: v[pos], batch=10_000)
    np.testing.assert_array_equal(store.get(keys(n)), v)
    np.testing.assert_array_equal(store.get(keys(n)[1000:2000] + keys(n)[:10]), np.concatenate([v[1000:2000], v[:10]]))


def test_mismatched_shard_is_a_clear_error(tmp_path):
    from cgrs.errors import DataError

    store = EmbeddingStore(tmp_path, "enc")
    store.put(["a", "b"], vectors(2))
    keys_file = next(store.dir.glob("shard-*.keys"))
    keys_file.write_text("a\nb\nc\n")  # damaged by hand: three keys for two rows
    with pytest.raises(DataError, match="lists 3 keys"):
        EmbeddingStore(tmp_path, "enc").get(["a"])
