"""Saved indexes: an approximate index over a large gallery is built once and reused.

A saved index is named by the gallery (``gallery_fingerprint`` of its ordered keys) and the index
spec and options, so a changed gallery or parameter builds a new one. Written to a temporary name
and renamed: a crash never leaves a half-written index behind.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..io import atomic_file
from .base import VectorIndex

PERSIST_MIN_ROWS = 20_000   # smaller galleries build in well under a second: not worth a file
KEEP_INDEXES = 8


def index_path(folder: Path, gallery: str, spec: str, options: dict) -> Path:
    tag = hashlib.sha256(json.dumps({"spec": spec, "options": options}, sort_keys=True, default=str).encode()).hexdigest()[:12]
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in spec)[:40]
    return folder / f"{gallery}-{safe}-{tag}.index"


def build_cached(index: VectorIndex, vectors: np.ndarray, folder: Path | None, gallery: str, spec: str,
                 options: dict, min_rows: int | None = None) -> bool:
    """Load ``index`` from ``folder`` if saved for this gallery and spec, else build (and save if large).

    Returns True when it was loaded.
    """
    if folder is None or not index.persistent or len(vectors) < (PERSIST_MIN_ROWS if min_rows is None else min_rows):
        index.build(vectors)
        return False
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only cache: build in memory, save nothing
        index.build(vectors)
        return False
    path = index_path(folder, gallery, spec, options)
    if path.exists():
        try:
            index.load(path)
            if index.size == len(vectors):
                os.utime(path)
                return True
        except Exception:  # an unreadable file is rebuilt, never fatal
            pass
    index.build(vectors)
    with contextlib.suppress(OSError, RuntimeError), atomic_file(path) as tmp:   # saved if it can be, else rebuilt next time
        index.save(tmp)
    for old in sorted(folder.glob("*.index"), key=lambda p: p.stat().st_mtime, reverse=True)[KEEP_INDEXES:]:
        with contextlib.suppress(OSError):
            old.unlink()
    return False
