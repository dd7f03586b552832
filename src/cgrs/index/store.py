"""Embedding store: vectors keyed by (encoder id, image content hash), so a second run embeds nothing.

Layout: ``<root>/<encoder slug>/shard-<n>-<token>.npy`` with ``shard-<n>-<token>.keys`` beside it
(older stores: ``shard-<n>.npy``). A shard is written to a temporary name and renamed, keys file
last: a crash leaves either a whole shard or none, never a partial one; the random token means two
writers never clobber each other's shard. Shards are memory-mapped on read.

Writes are buffered into shards of up to ``shard_rows`` vectors, flushed at least every ``flush_s``
seconds, so a crash loses at most that much work and a million-image store has hundreds of shards,
not tens of thousands.

For search, ``matrix(keys)`` returns the gallery's vectors in gallery order: an in-memory array for
small galleries, and above ``mmap_min_bytes`` a gallery-ordered ``.npy`` file under
``galleries/`` that is assembled once (in bounded memory) and memory-mapped, so searching a
gallery of millions never gathers it into RAM.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import secrets
import time
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

from ..errors import DataError
from ..io import atomic_write

DEFAULT_SHARD_ROWS = 4096
DEFAULT_FLUSH_S = 10.0
MMAP_MIN_BYTES = 256 << 20     # galleries above 256 MiB of vectors (262,144 x 256) are memory-mapped
ASSEMBLE_ROWS = 65_536         # rows gathered at a time when assembling a gallery matrix
KEEP_GALLERIES = 4             # assembled gallery matrices kept (least recently used are deleted)

_SHARD_NAME = re.compile(r"^shard-(\d+)(?:-[0-9a-f]+)?$")


def encoder_slug(encoder_id: str) -> str:
    readable = re.sub(r"[^A-Za-z0-9_.-]+", "_", encoder_id)[-48:].strip("_.")
    return f"{readable}-{hashlib.sha256(encoder_id.encode()).hexdigest()[:12]}"


def gallery_fingerprint(keys: Sequence[str]) -> str:
    """A hash of the ordered key list: names a gallery-ordered matrix or a saved index."""
    digest = hashlib.sha256()
    for start in range(0, len(keys), 65_536):
        digest.update("\n".join(keys[start:start + 65_536]).encode())
        digest.update(b"\n")
    digest.update(str(len(keys)).encode())
    return digest.hexdigest()[:24]


class EmbeddingStore:
    """The vectors of one encoder under ``root``.

    Args:
        root: the embeddings folder of a cache (``PipelineConfig.embedding_dir``).
        encoder_id: the encoder's id; its vectors live in their own sub-folder.
        read_only: open without writing anything (a prebuilt cache on a read-only disk); None: read-only
            exactly when the folder cannot be written. A read-only store serves what it holds and refuses,
            before any work, to compute vectors it lacks.

    Example:
        >>> store = EmbeddingStore(".cgrs-cache/embeddings", "lite-0123")  # doctest: +SKIP
        >>> store.missing(["<content hash>"])  # doctest: +SKIP
    """

    def __init__(self, root: str | Path, encoder_id: str, shard_rows: int = DEFAULT_SHARD_ROWS,
                 flush_s: float = DEFAULT_FLUSH_S, mmap_min_bytes: int | None = None,
                 read_only: bool | None = None) -> None:
        self.encoder_id = encoder_id
        self.dir = Path(root) / encoder_slug(encoder_id)
        if read_only is None:
            read_only = not _writable_folder(self.dir)
        self.read_only = read_only
        self.shard_rows = shard_rows
        self.flush_s = flush_s
        self.mmap_min_bytes = mmap_min_bytes
        meta = self.dir / "encoder.json"
        if not read_only and not meta.exists():
            meta.write_text(json.dumps({"encoder_id": encoder_id}) + "\n")
        # key -> shard number << 32 | row (one int per key, not a tuple: stores of millions)
        self._where: dict[str, int] = {}
        self._files: dict[int, Path] = {}
        self._rows: dict[int, int] = {}
        self._shards: dict[int, np.ndarray] = {}
        self._next = 0
        self._rescan()

    # -- reading ------------------------------------------------------------------------------------
    def _refuse_writes(self, count: int) -> None:
        if self.read_only and count:
            raise DataError(f"embedding store {self.dir} is read-only and lacks {count} vector(s) of this gallery; "
                            "embed them into a writable cache first (cgrs index --cache-dir ...)")

    def _rescan(self) -> None:
        found = []
        for keys_file in self.dir.glob("shard-*.keys") if self.dir.is_dir() else ():
            match = _SHARD_NAME.match(keys_file.stem)
            if match and keys_file.with_suffix(".npy").exists():
                found.append((int(match.group(1)), keys_file.name, keys_file))
        found.sort()
        for slot, (number, _name, keys_file) in enumerate(found):
            self._files[slot] = keys_file.with_suffix(".npy")
            shard_keys = keys_file.read_text().split()
            self._rows[slot] = len(shard_keys)
            for row, key in enumerate(shard_keys):
                self._where.setdefault(key, slot << 32 | row)
            self._next = max(self._next, number + 1)

    def __len__(self) -> int:
        return len(self._where)

    def __contains__(self, key: str) -> bool:
        return key in self._where

    @property
    def dim(self) -> int | None:
        return int(self._shard(min(self._files)).shape[1]) if self._files else None

    def missing(self, keys: Iterable[str]) -> list[str]:
        return [k for k in dict.fromkeys(keys) if k not in self._where]

    def _shard(self, slot: int) -> np.ndarray:
        if slot not in self._shards:
            try:
                shard = np.load(self._files[slot], mmap_mode="r")
            except (OSError, ValueError) as exc:
                raise DataError(f"embedding store shard {self._files[slot]} is unreadable ({exc}); delete it and "
                                "its .keys file, and the next run recomputes its vectors") from exc
            if shard.ndim != 2 or len(shard) != self._rows.get(slot, len(shard)):
                raise DataError(f"embedding store shard {self._files[slot]} has shape {shard.shape} but its .keys "
                                f"file lists {self._rows.get(slot)} keys; delete both and rerun")
            self._shards[slot] = shard
        return self._shards[slot]

    def shards(self) -> list[np.ndarray]:
        """Every shard, memory-mapped, in store order (not gallery order)."""
        return [self._shard(slot) for slot in sorted(self._files)]

    def _locations(self, keys: Sequence[str]) -> np.ndarray:
        where = self._where
        try:
            return np.fromiter((where[k] for k in keys), dtype=np.int64, count=len(keys))
        except KeyError:
            missing = [k for k in keys if k not in where]
            raise KeyError(f"{len(missing)} keys not in the embedding store {self.dir}, e.g. {missing[0]}") from None

    def _gather(self, locations: np.ndarray, out: np.ndarray) -> None:
        """out[i] = vector at locations[i]: one vectorised copy per shard (a slice when rows are a run)."""
        slots = locations >> 32
        rows = locations & 0xFFFFFFFF
        order = np.argsort(slots, kind="stable")
        bounds = np.flatnonzero(np.diff(slots[order])) + 1
        for group in np.split(order, bounds):
            if not len(group):
                continue
            shard = self._shard(int(slots[group[0]]))
            r = rows[group]
            contiguous = r[-1] - r[0] + 1 == len(r) and (len(r) == 1 or bool(np.all(np.diff(r) == 1)))
            source = shard[int(r[0]):int(r[-1]) + 1] if contiguous else shard[r]
            if group[-1] - group[0] + 1 == len(group):  # group is increasing: a run of output rows
                out[int(group[0]):int(group[-1]) + 1] = source
            else:
                out[group] = source

    def get(self, keys: Sequence[str]) -> np.ndarray:
        """Vectors for ``keys`` in order, in memory; every key must be stored."""
        if not len(keys):
            return np.zeros((0, self.dim or 0), dtype=np.float32)
        locations = self._locations(keys)
        out = np.empty((len(keys), self._shard(int(locations[0] >> 32)).shape[1]), dtype=np.float32)
        self._gather(locations, out)
        return out

    def matrix(self, keys: Sequence[str], mmap_min_bytes: int | None = None) -> np.ndarray:
        """The vectors of ``keys`` in order: in memory when small, else a memory-mapped gallery matrix.

        The memory-mapped file is assembled once per distinct key list (``gallery_fingerprint``), in
        chunks of ``ASSEMBLE_ROWS`` rows, and reused by later runs.
        """
        limit = next(v for v in (mmap_min_bytes, self.mmap_min_bytes, MMAP_MIN_BYTES) if v is not None)
        dim = self.dim or 0
        if not len(keys) or len(keys) * dim * 4 < limit:
            return self.get(keys)
        return self.assemble(keys)

    def assemble(self, keys: Sequence[str]) -> np.ndarray:
        """Write (once) and memory-map ``galleries/<fingerprint>.npy``, the gallery-ordered matrix."""
        folder = self.dir / "galleries"
        if not self.read_only:
            folder.mkdir(exist_ok=True)
        path = folder / f"{gallery_fingerprint(keys)}.npy"
        dim = self.dim or 0
        if path.exists():
            matrix = np.load(path, mmap_mode="r")
            if matrix.shape == (len(keys), dim):
                with contextlib.suppress(OSError):
                    os.utime(path)
                return matrix
        if self.read_only:  # nowhere to assemble it: gathered in memory
            return self.get(keys)
        locations = self._locations(keys)

        def write(handle) -> None:
            np.lib.format.write_array_header_1_0(handle, {"descr": np.lib.format.dtype_to_descr(np.dtype("<f4")),
                                                          "fortran_order": False, "shape": (len(keys), dim)})
            buffer = np.empty((min(ASSEMBLE_ROWS, len(keys)), dim), dtype=np.float32)
            for start in range(0, len(keys), ASSEMBLE_ROWS):
                chunk = locations[start:start + ASSEMBLE_ROWS]
                part = buffer[:len(chunk)]
                self._gather(chunk, part)
                handle.write(part.tobytes())

        atomic_write(path, write)
        self._prune_galleries(folder)
        return np.load(path, mmap_mode="r")

    @staticmethod
    def _prune_galleries(folder: Path) -> None:
        files = sorted(folder.glob("*.npy"), key=lambda p: p.stat().st_mtime, reverse=True)
        for old in files[KEEP_GALLERIES:]:
            with contextlib.suppress(OSError):
                old.unlink()

    # -- writing ------------------------------------------------------------------------------------
    def put(self, keys: Sequence[str], vectors: np.ndarray) -> int:
        """Write one shard of new vectors (keys already stored, or repeated, are dropped); returns rows written."""
        seen: set[str] = set()
        fresh = [i for i, k in enumerate(keys) if k not in self._where and not (k in seen or seen.add(k))]
        if not fresh:
            return 0
        self._refuse_writes(len(fresh))
        keys = [keys[i] for i in fresh]
        vectors = np.ascontiguousarray(np.asarray(vectors, dtype=np.float32)[fresh])
        if vectors.ndim != 2 or len(vectors) != len(keys):
            raise ValueError(f"put: {len(keys)} keys but vectors of shape {vectors.shape}")
        number = self._next
        self._next += 1
        base = self.dir / f"shard-{number:06d}-{secrets.token_hex(4)}"
        atomic_write(base.with_suffix(".npy"), lambda handle: np.save(handle, vectors))
        atomic_write(base.with_suffix(".keys"), lambda handle: handle.write(("\n".join(keys) + "\n").encode()))
        slot = max(self._files, default=-1) + 1
        self._files[slot] = base.with_suffix(".npy")
        self._rows[slot] = len(keys)
        for row, key in enumerate(keys):
            self._where[key] = slot << 32 | row
        return len(keys)

    @contextlib.contextmanager
    def writer(self, shard_rows: int | None = None, flush_s: float | None = None) -> Iterator[ShardWriter]:
        """A buffered writer: ``add`` batches, a shard is written every ``shard_rows`` rows or ``flush_s``
        seconds, and whatever is buffered is written on exit (also when the block raises)."""
        writer = ShardWriter(self, shard_rows or self.shard_rows, self.flush_s if flush_s is None else flush_s)
        try:
            yield writer
        except BaseException:
            with contextlib.suppress(Exception):  # keep what was computed; the block's error is the one to report
                writer.flush()
            raise
        writer.flush()

    def fill(self, keys: Sequence[str], compute: Callable[[list[int]], np.ndarray], batch: int = 256,
             progress: Callable[[int], None] | None = None) -> int:
        """Compute and store the vectors of the keys not yet stored, ``batch`` at a time.

        ``compute`` gets positions into ``keys``. Returns how many vectors were computed.
        """
        todo = self.pending_positions(keys)
        self._refuse_writes(len(todo))
        with self.writer() as writer:
            for start in range(0, len(todo), batch):
                positions = todo[start:start + batch]
                writer.add([keys[i] for i in positions], compute(positions))
                if progress:
                    progress(len(positions))
        return len(todo)

    def pending_positions(self, keys: Sequence[str]) -> list[int]:
        """Positions of the first occurrence of each key not yet stored."""
        seen: set[str] = set()
        return [i for i, k in enumerate(keys) if k not in self._where and not (k in seen or seen.add(k))]

    def compact(self, min_rows: int = 65_536) -> int:
        """Merge shards smaller than ``min_rows`` into shards of up to ``min_rows``; returns shards removed.

        New shards are written before old ones are deleted, so a crash leaves duplicates (harmless:
        the same vectors), never a loss.
        """
        small = [slot for slot in sorted(self._files) if len(self._shard(slot)) < min_rows]
        if len(small) < 2:
            return 0
        moving = [(key, loc) for key, loc in self._where.items() if loc >> 32 in set(small)]
        moving.sort(key=lambda item: item[1])
        old_files = [self._files[slot] for slot in small]
        for start in range(0, len(moving), min_rows):
            part = moving[start:start + min_rows]
            locations = np.fromiter((loc for _, loc in part), dtype=np.int64, count=len(part))
            vectors = np.empty((len(part), self.dim or 0), dtype=np.float32)
            self._gather(locations, vectors)
            for key, _ in part:
                del self._where[key]
            self.put([key for key, _ in part], vectors)
        for slot, path in zip(small, old_files):
            self._shards.pop(slot, None)
            self._files.pop(slot, None)
            self._rows.pop(slot, None)
            for file in (path, path.with_suffix(".keys")):
                with contextlib.suppress(OSError):
                    file.unlink()
        return len(small)


def _writable_folder(folder: Path) -> bool:
    """Create ``folder`` if missing; whether files can be written in it (False on a read-only disk,
    a folder without write permission, or a place such as /proc)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(folder, os.W_OK)


class ShardWriter:
    """Buffers (keys, vectors) batches into shards of the store (see ``EmbeddingStore.writer``)."""

    def __init__(self, store: EmbeddingStore, shard_rows: int, flush_s: float) -> None:
        self.store = store
        self.shard_rows = shard_rows
        self.flush_s = flush_s
        self._keys: list[str] = []
        self._vectors: list[np.ndarray] = []
        self._rows = 0
        self._last = time.monotonic()
        self.written = 0

    def add(self, keys: Sequence[str], vectors: np.ndarray) -> None:
        vectors = np.asarray(vectors, dtype=np.float32)
        if len(keys) != len(vectors):
            raise ValueError(f"{len(keys)} keys but {len(vectors)} vectors")
        if not len(keys):
            return
        self._keys.extend(keys)
        self._vectors.append(vectors)
        self._rows += len(keys)
        if self._rows >= self.shard_rows or time.monotonic() - self._last >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        if self._keys:
            self.written += self.store.put(self._keys, np.concatenate(self._vectors))
        self._keys, self._vectors, self._rows = [], [], 0
        self._last = time.monotonic()
