"""The caption store: SQLite, one row per (image content hash, captioner id, prompt hash).

Crash-safe (WAL, each caption committed as it arrives), resumable (a rerun asks only for what is
missing), first write wins (a duplicated task never writes a second caption for the same key), and
failures are kept with their reason until a later attempt succeeds.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from .base import CaptionOutcome

SCHEMA = """
CREATE TABLE IF NOT EXISTS captions (
    image_key TEXT NOT NULL, captioner_id TEXT NOT NULL, prompt_hash TEXT NOT NULL,
    caption TEXT NOT NULL, image_id TEXT, prompt_tokens INTEGER, completion_tokens INTEGER,
    created_at REAL NOT NULL,
    PRIMARY KEY (image_key, captioner_id, prompt_hash)
);
CREATE TABLE IF NOT EXISTS failures (
    image_key TEXT NOT NULL, captioner_id TEXT NOT NULL, prompt_hash TEXT NOT NULL,
    reason TEXT NOT NULL, image_id TEXT, attempts INTEGER NOT NULL, updated_at REAL NOT NULL,
    PRIMARY KEY (image_key, captioner_id, prompt_hash)
);
CREATE TABLE IF NOT EXISTS prompts (prompt_hash TEXT PRIMARY KEY, prompt TEXT NOT NULL);
"""


@dataclass(frozen=True)
class StoredCaption:
    image_key: str
    captioner_id: str
    prompt_hash: str
    caption: str
    image_id: str | None
    prompt_tokens: int | None
    completion_tokens: int | None
    created_at: float


class CaptionStore:
    """Thread-safe handle on one SQLite caption database."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> CaptionStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def remember_prompt(self, prompt_hash: str, prompt: str) -> None:
        with self._lock:
            self._db.execute("INSERT OR IGNORE INTO prompts VALUES (?, ?)", (prompt_hash, prompt))

    def put(self, captioner_id: str, prompt_hash: str, outcome: CaptionOutcome, image_id: str | None = None) -> bool:
        """Commit one outcome. Returns True when a new caption was written (False: already there, or a failure)."""
        now = time.time()
        with self._lock:
            if outcome.ok:
                cursor = self._db.execute(
                    "INSERT OR IGNORE INTO captions VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (outcome.key, captioner_id, prompt_hash, outcome.text, image_id,
                     outcome.prompt_tokens, outcome.completion_tokens, now),
                )
                self._db.execute("DELETE FROM failures WHERE image_key=? AND captioner_id=? AND prompt_hash=?",
                                 (outcome.key, captioner_id, prompt_hash))
                return cursor.rowcount == 1
            self._db.execute(
                "INSERT INTO failures VALUES (?, ?, ?, ?, ?, 1, ?) ON CONFLICT DO UPDATE SET "
                "reason=excluded.reason, attempts=attempts+1, updated_at=excluded.updated_at",
                (outcome.key, captioner_id, prompt_hash, outcome.error or "unknown error", image_id, now),
            )
            return False

    def get(self, image_key: str, captioner_id: str, prompt_hash: str) -> str | None:
        with self._lock:
            row = self._db.execute(
                "SELECT caption FROM captions WHERE image_key=? AND captioner_id=? AND prompt_hash=?",
                (image_key, captioner_id, prompt_hash),
            ).fetchone()
        return row[0] if row else None

    def get_many(self, keys: Iterable[str], captioner_id: str, prompt_hash: str) -> dict[str, str]:
        """Captions for the keys that have one (chunked to stay under SQLite's variable limit)."""
        keys = list(dict.fromkeys(keys))
        found: dict[str, str] = {}
        with self._lock:
            for start in range(0, len(keys), 500):
                chunk = keys[start:start + 500]
                marks = ",".join("?" * len(chunk))
                rows = self._db.execute(
                    f"SELECT image_key, caption FROM captions WHERE captioner_id=? AND prompt_hash=? "
                    f"AND image_key IN ({marks})", (captioner_id, prompt_hash, *chunk),
                )
                found.update(rows.fetchall())
        return found

    def missing(self, keys: Iterable[str], captioner_id: str, prompt_hash: str) -> list[str]:
        keys = list(dict.fromkeys(keys))
        have = self.get_many(keys, captioner_id, prompt_hash)
        return [k for k in keys if k not in have]

    def failures(self, captioner_id: str | None = None) -> list[dict]:
        query = "SELECT image_key, captioner_id, prompt_hash, reason, image_id, attempts, updated_at FROM failures"
        args: tuple = ()
        if captioner_id:
            query += " WHERE captioner_id=?"
            args = (captioner_id,)
        with self._lock:
            rows = self._db.execute(query, args).fetchall()
        names = ["image_key", "captioner_id", "prompt_hash", "reason", "image_id", "attempts", "updated_at"]
        return [dict(zip(names, row)) for row in rows]

    def count(self, captioner_id: str | None = None, prompt_hash: str | None = None) -> int:
        return self.usage(captioner_id, prompt_hash)["captions"]

    def _captions_where(self, column: str, value: str) -> list[StoredCaption]:
        with self._lock:
            rows = self._db.execute(f"SELECT * FROM captions WHERE {column}=? ORDER BY created_at", (value,)).fetchall()
        return [StoredCaption(*row) for row in rows]

    def for_image(self, image_key: str) -> list[StoredCaption]:
        """Captions of one image content hash (any captioner, any prompt)."""
        return self._captions_where("image_key", image_key)

    def iter_all(self) -> Iterator[StoredCaption]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM captions ORDER BY created_at").fetchall()
        for row in rows:
            yield StoredCaption(*row)

    def prompt_text(self, prompt_hash: str) -> str | None:
        with self._lock:
            row = self._db.execute("SELECT prompt FROM prompts WHERE prompt_hash=?", (prompt_hash,)).fetchone()
        return row[0] if row else None

    def for_image_id(self, image_id: str) -> list[StoredCaption]:
        """Captions recorded under a gallery image id (any captioner, any prompt)."""
        return self._captions_where("image_id", image_id)

    def failures_for(self, image_key: str | None = None, image_id: str | None = None) -> list[dict]:
        """Recorded failures of one image, by content hash or by image id."""
        return [f for f in self.failures()
                if (image_key is not None and f["image_key"] == image_key) or (image_id is not None and f["image_id"] == image_id)]

    def usage(self, captioner_id: str | None = None, prompt_hash: str | None = None) -> dict[str, int]:
        """Captions and token sums in the store (all runs), optionally for one captioner and prompt."""
        query, args = "SELECT COUNT(*), COALESCE(SUM(prompt_tokens), 0), COALESCE(SUM(completion_tokens), 0) FROM captions WHERE 1=1", []
        if captioner_id:
            query += " AND captioner_id=?"
            args.append(captioner_id)
        if prompt_hash:
            query += " AND prompt_hash=?"
            args.append(prompt_hash)
        with self._lock:
            n, prompt_tokens, completion_tokens = self._db.execute(query, args).fetchone()
        return {"captions": n, "prompt_tokens": prompt_tokens, "completion_tokens": completion_tokens}

    def captioners(self) -> list[dict]:
        """One row per (captioner id, prompt hash) in the store: counts and token sums."""
        with self._lock:
            rows = self._db.execute(
                "SELECT captioner_id, prompt_hash, COUNT(*), COALESCE(SUM(prompt_tokens), 0), "
                "COALESCE(SUM(completion_tokens), 0) FROM captions GROUP BY captioner_id, prompt_hash ORDER BY captioner_id"
            ).fetchall()
            failed = dict(((c, p), n) for c, p, n in self._db.execute(
                "SELECT captioner_id, prompt_hash, COUNT(*) FROM failures GROUP BY captioner_id, prompt_hash").fetchall())
        out = [{"captioner_id": c, "prompt_hash": p, "captions": n, "prompt_tokens": pt, "completion_tokens": ct,
                "failures": failed.pop((c, p), 0)} for c, p, n, pt, ct in rows]
        out += [{"captioner_id": c, "prompt_hash": p, "captions": 0, "prompt_tokens": 0, "completion_tokens": 0,
                 "failures": n} for (c, p), n in failed.items()]
        return out

    def export_jsonl(self, path: str | Path, captioner_id: str | None = None, prompt_hash: str | None = None,
                     include_failures: bool = False) -> int:
        """Write every caption as one JSON line (with its prompt text); returns the count.
        Optionally only one captioner (an exact id, or a name such as ``openai:gpt-4o`` for all its
        settings) and prompt; failures as ``{"failure": reason, ...}`` lines."""
        n = 0
        prompts: dict[str, str | None] = {}
        with open(path, "w", encoding="utf-8") as out:
            for row in self.iter_all():
                if (captioner_id and not captioner_matches(row.captioner_id, captioner_id)) or (
                        prompt_hash and row.prompt_hash != prompt_hash):
                    continue
                if row.prompt_hash not in prompts:
                    prompts[row.prompt_hash] = self.prompt_text(row.prompt_hash)
                record = row.__dict__ | {"prompt": prompts[row.prompt_hash]}
                out.write(json.dumps(record, ensure_ascii=False) + "\n")
                n += 1
            if include_failures:
                for failure in self.failures():
                    if (captioner_id and not captioner_matches(failure["captioner_id"], captioner_id)) or (
                            prompt_hash and failure["prompt_hash"] != prompt_hash):
                        continue
                    record = {"failure": failure.pop("reason")} | failure
                    out.write(json.dumps(record, ensure_ascii=False) + "\n")
        return n


def captioner_matches(captioner_id: str, wanted: str) -> bool:
    """``wanted`` is a full captioner id, or its name part (before ``?``): ``openai:gpt-4o``
    matches ``openai:gpt-4o?max_tokens=256&...`` for any settings."""
    return captioner_id == wanted or ("?" not in wanted and captioner_id.split("?", 1)[0] == wanted)
