"""The caption store: SQLite, one row per (image content hash, captioner id, prompt hash).

Crash-safe (WAL, each caption committed as it arrives), resumable (a rerun asks only for what is
missing), first write wins (a duplicated task never writes a second caption for the same key), and
failures are kept with their reason until a later attempt succeeds. Batch API jobs
(``openai_batch``) record their request files, batch ids and covered keys here before anything is
sent, and every run (live, batch, import) writes a ledger row with its counts and token usage.

Text is stored as UTF-8. A caption holding a lone surrogate (a VLM answer's ``\\ud800`` escape) is
refused, never cleaned: that image is recorded as failed with the reason, the run goes on. Image ids,
failure reasons and notes are stored as ``cgrs.io.clean_text`` writes them (a lone surrogate, as in
an undecodable file name, becomes the text ``\\udXXX``); reasons and notes are also redacted
(``cgrs.io.redact``: no URL password, no API key is ever stored).

A damaged file (truncated, overwritten) raises ``CaptionStoreError`` with one line saying how to
recover: the store is a cache, so move it aside, or ``repair_store`` keeps every readable row. A full
disk says so (``no space left on device``); what was committed before stays consistent.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import shutil
import sqlite3
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from ..errors import CgrsError
from ..io import atomic_file, clean_text, lone_surrogate, redact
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
CREATE TABLE IF NOT EXISTS batch_files (
    file_key TEXT PRIMARY KEY, sha256 TEXT NOT NULL, captioner_id TEXT NOT NULL, prompt_hash TEXT NOT NULL,
    state TEXT NOT NULL, path TEXT, n_requests INTEGER NOT NULL, n_bytes INTEGER NOT NULL,
    file_id TEXT, batch_id TEXT, batch_status TEXT, output_file_id TEXT, error_file_id TEXT,
    reason TEXT, created_at REAL NOT NULL, updated_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS batch_requests (
    file_key TEXT NOT NULL, custom_id TEXT NOT NULL, image_key TEXT NOT NULL, image_id TEXT,
    PRIMARY KEY (file_key, custom_id)
);
CREATE INDEX IF NOT EXISTS batch_requests_custom_id ON batch_requests (custom_id);
CREATE TABLE IF NOT EXISTS runs (
    run_id INTEGER PRIMARY KEY AUTOINCREMENT, kind TEXT NOT NULL, captioner_id TEXT NOT NULL,
    prompt_hash TEXT NOT NULL, started_at REAL NOT NULL, finished_at REAL NOT NULL,
    requested INTEGER NOT NULL, captioned INTEGER NOT NULL, failed INTEGER NOT NULL,
    prompt_tokens INTEGER NOT NULL, completion_tokens INTEGER NOT NULL, batch_id TEXT, note TEXT
);
"""

# batch_files.state: planned (file written and recorded, not uploaded) -> uploaded (file id known)
# -> submitted (batch id known) -> done (results committed); local: written for `vllm run-batch`;
# abandoned: a planned file that vanished before upload (its keys are planned again).
OPEN_BATCH_STATES = ("planned", "uploaded", "submitted")


class CaptionStoreError(CgrsError):
    """The caption store file cannot be used (damaged, locked, read-only); the message says what to do."""


def _disk_full(path: Path, exc: sqlite3.Error) -> CaptionStoreError | None:
    """The line for a full disk (SQLite says "disk is full", or "disk I/O error" with under 1 MiB free)."""
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        free = 1 << 40
    if "disk is full" in str(exc) or ("disk I/O error" in str(exc) and free < 1 << 20):
        return CaptionStoreError(f"caption store {path}: no space left on device ({free // 1024} KiB free); free "
                                 f"some space or use another --cache-dir (what was committed is kept)")
    return None


def _store_error(path: Path, exc: sqlite3.Error) -> CaptionStoreError | None:
    """One actionable line for a SQLite error on ``path``; None for programming errors (re-raised)."""
    if isinstance(exc, (sqlite3.IntegrityError, sqlite3.ProgrammingError, sqlite3.InterfaceError)):
        return None
    if full := _disk_full(path, exc):
        return full
    text = str(exc)
    if "locked" in text or "busy" in text:
        return CaptionStoreError(f"caption store {path} is locked by another process ({text}); wait for it to "
                                 f"finish, or use another --cache-dir")
    if "readonly" in text or "read-only" in text:
        return CaptionStoreError(f"caption store {path} is read-only ({text}); make it writable, or use another --cache-dir")
    if isinstance(exc, sqlite3.OperationalError) and not any(
            word in text for word in ("malformed", "not a database", "corrupt", "disk image")):
        return CaptionStoreError(f"caption store {path}: {text}")
    return CaptionStoreError(_damaged(path, text))


def _damaged(path: Path, problem: str) -> str:
    return (f"caption store {path} is damaged ({problem}); it is only a cache: move it aside (mv {path} {path}.bad) "
            f"to start afresh, or run `cgrs captions repair --store {path}` to keep what is readable")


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


def _needs_read_only(path: Path) -> bool:
    """Whether the store at ``path`` can only be read: its folder (where SQLite keeps the WAL) or the
    file itself cannot be written (a read-only disk, no permission, a place such as /proc)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        return True
    if not os.access(path.parent, os.W_OK):
        return True
    return path.exists() and not os.access(path, os.W_OK)


class CaptionStore:
    """Thread-safe handle on one SQLite caption database.

    Args:
        path: the ``captions.sqlite`` file (created if missing).
        read_only: open without writing anything (a prebuilt cache on a read-only disk, used for
            search); None: read-only exactly when the file or its folder cannot be written. A
            read-only store serves what it holds and refuses writes with one clear line; a missing
            one reads as empty.

    Example:
        >>> store = CaptionStore(".cgrs-cache/captions.sqlite")  # doctest: +SKIP
        >>> store.get_many(["<content hash>"], "openai:gpt-4o?max_tokens=256&...", "<prompt hash>")  # doctest: +SKIP
    """

    def __init__(self, path: str | Path, read_only: bool | None = None) -> None:
        self.path = Path(path)
        self.read_only = _needs_read_only(self.path) if read_only is None else read_only
        if not self.read_only:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock, self._db = threading.Lock(), None
        with self._locked():
            try:
                self._connect()
            except sqlite3.Error:
                if self._db is not None:
                    self._db.close()
                raise

    def _connect(self) -> None:
        if self.read_only and self.path.exists():
            # immutable: nothing can change a file whose folder is read-only, and SQLite then
            # needs no -wal/-shm beside it
            frozen = "" if os.access(self.path.parent, os.W_OK) else "&immutable=1"
            uri = f"file:{urllib.parse.quote(str(self.path.resolve()))}?mode=ro{frozen}"
            self._db = sqlite3.connect(uri, uri=True, check_same_thread=False, isolation_level=None, timeout=30)
            self._db.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
        elif self.read_only:  # nothing stored yet: an empty store that reads as such
            self._db = sqlite3.connect(":memory:", check_same_thread=False, isolation_level=None)
            self._db.executescript(SCHEMA)
        else:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(f"BEGIN; {SCHEMA} COMMIT;")  # every table or none (a full disk)
        self._db.row_factory = sqlite3.Row  # rows read as tuples and as {column: value}

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """The lock, with SQLite errors turned into one actionable ``CaptionStoreError`` line."""
        with self._lock:
            try:
                yield
            except sqlite3.Error as exc:  # programming errors (None) go on as they are
                raise (_store_error(self.path, exc) or exc) from None

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One atomic write (BEGIN IMMEDIATE ... COMMIT): all of it lands, or none of it (a kill included)."""
        if self.read_only:
            raise CaptionStoreError(f"caption store {self.path} is read-only (opened for reading only); captioning "
                                    f"needs a writable copy: pass another --cache-dir, or make {self.path.parent} writable")
        with self._locked():
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def close(self) -> None:
        with self._locked():
            self._db.close()

    def __enter__(self) -> CaptionStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def remember_prompt(self, prompt_hash: str, prompt: str) -> None:
        if self.read_only:  # the prompt's text is for people reading the store; never worth failing a search
            return
        with self._locked():
            self._db.execute("INSERT OR IGNORE INTO prompts VALUES (?, ?)", (prompt_hash, prompt))

    def put(self, captioner_id: str, prompt_hash: str, outcome: CaptionOutcome, image_id: str | None = None) -> bool:
        """Commit one outcome (``put_many``). Returns True when a new caption was written."""
        return self.put_many(captioner_id, prompt_hash, [(outcome, image_id)])[0] == 1

    def get(self, image_key: str, captioner_id: str, prompt_hash: str) -> str | None:
        return self.get_many([image_key], captioner_id, prompt_hash).get(image_key)

    def get_many(self, keys: Iterable[str], captioner_id: str, prompt_hash: str) -> dict[str, str]:
        """Captions for the keys that have one."""
        return dict(self._rows("SELECT image_key, caption FROM captions", captioner_id=captioner_id,
                               prompt_hash=prompt_hash, image_key=list(dict.fromkeys(keys))))

    def missing(self, keys: Iterable[str], captioner_id: str, prompt_hash: str) -> list[str]:
        keys = list(dict.fromkeys(keys))
        have = self.get_many(keys, captioner_id, prompt_hash)
        return [k for k in keys if k not in have]

    def _rows(self, select: str, order: str = "", **where: Any) -> list[sqlite3.Row]:
        """The rows of ``select`` whose columns equal each given (not None) value of ``where``, or for a
        list, one of its values (asked 500 at a time, under SQLite's variable limit)."""
        given = {column: value for column, value in where.items() if value is not None}
        for column, value in given.items():
            if isinstance(value, list) and len(value) > 500:
                return [row for start in range(0, len(value), 500)
                        for row in self._rows(select, order, **given | {column: value[start:start + 500]})]
        tests = [f"{c} IN ({','.join('?' * len(v))})" if isinstance(v, list) else f"{c}=?" for c, v in given.items()]
        args = [x for v in given.values() for x in (v if isinstance(v, list) else [v])]
        query = select + "".join(f" {'AND' if n else 'WHERE'} {test}" for n, test in enumerate(tests))
        with self._locked():
            return self._db.execute(query + (f" ORDER BY {order}" if order else ""), args).fetchall()

    def failures(self, captioner_id: str | None = None, image_key: str | None = None,
                 image_id: str | None = None) -> list[dict]:
        """Recorded failures: all, or of one captioner, image content hash or gallery image id."""
        rows = self._rows("SELECT * FROM failures", captioner_id=captioner_id, image_key=image_key,
                          image_id=image_id and clean_text(image_id))
        return [dict(row) for row in rows]

    def count(self, captioner_id: str | None = None, prompt_hash: str | None = None) -> int:
        return self._rows("SELECT COUNT(*) FROM captions", captioner_id=captioner_id, prompt_hash=prompt_hash)[0][0]

    def captions(self, image_key: str | None = None, image_id: str | None = None) -> list[StoredCaption]:
        """Stored captions, oldest first (any captioner, any prompt): all, or of one image content hash
        or gallery image id."""
        rows = self._rows("SELECT * FROM captions", "created_at", image_key=image_key, image_id=image_id and clean_text(image_id))
        return [StoredCaption(*row) for row in rows]

    def iter_all(self) -> Iterator[StoredCaption]:
        return iter(self.captions())

    def prompt_text(self, prompt_hash: str) -> str | None:
        return next((row[0] for row in self._rows("SELECT prompt FROM prompts", prompt_hash=prompt_hash)), None)

    def captioners(self) -> list[dict]:
        """One row per (captioner id, prompt hash) in the store: counts and token sums."""
        rows = self._rows(
            "SELECT captioner_id, prompt_hash, SUM(n) AS captions, SUM(pt) AS prompt_tokens, SUM(ct) AS completion_tokens, "
            "SUM(f) AS failures FROM (SELECT captioner_id, prompt_hash, 1 AS n, COALESCE(prompt_tokens, 0) AS pt, "
            "COALESCE(completion_tokens, 0) AS ct, 0 AS f FROM captions UNION ALL "
            "SELECT captioner_id, prompt_hash, 0, 0, 0, 1 FROM failures) GROUP BY captioner_id, prompt_hash",
            "captioner_id, prompt_hash")
        return [dict(row) for row in rows]

    def export_jsonl(self, path: str | Path, captioner_id: str | None = None, prompt_hash: str | None = None,
                     include_failures: bool = False) -> int:
        """Write every caption as one JSON line (with its prompt text) to ``path`` (``-``: stdout); returns the count.
        Optionally only one captioner (an exact id, or a name such as ``openai:gpt-4o`` for all its
        settings) and prompt; failures as ``{"failure": reason, ...}`` lines."""
        def wanted(row: dict) -> bool:
            return (not captioner_id or captioner_matches(row["captioner_id"], captioner_id)) and (
                not prompt_hash or row["prompt_hash"] == prompt_hash)

        rows = [row.__dict__ for row in self.captions() if wanted(row.__dict__)]
        prompts = {p: self.prompt_text(p) for p in dict.fromkeys(row["prompt_hash"] for row in rows)}
        records = [row | {"prompt": prompts[row["prompt_hash"]]} for row in rows]
        if include_failures:
            records += [{"failure": failure.pop("reason")} | failure for failure in self.failures() if wanted(failure)]
        lines = [json.dumps(record, ensure_ascii=False) + "\n" for record in records]
        if str(path) == "-":
            sys.stdout.writelines(lines)
            return len(rows)
        with atomic_file(path) as tmp, open(tmp, "w", encoding="utf-8") as out:
            out.writelines(lines)
        return len(rows)

    # -- many outcomes at once (batch results) ---------------------------------------------------
    def put_many(self, captioner_id: str, prompt_hash: str,
                 outcomes: Iterable[tuple[CaptionOutcome, str | None]]) -> tuple[int, list[tuple[CaptionOutcome, str | None]]]:
        """Commit ``(outcome, image id)`` pairs in one transaction, first write wins. A failure is not
        recorded for a key that already has a caption (e.g. captioned live meanwhile); a caption that
        is not text (a lone surrogate) is recorded as a failure. Returns the number of new captions and
        the failures recorded (with their reasons as stored)."""
        now, written, failed = time.time(), 0, []
        with self._transaction() as db:
            for outcome, image_id in outcomes:
                image_id = None if image_id is None else clean_text(image_id)
                if outcome.ok and (bad := lone_surrogate(outcome.text)):
                    outcome = CaptionOutcome(outcome.key, error=f"the caption holds {bad}, which is not text: refused",
                                             prompt_tokens=outcome.prompt_tokens, completion_tokens=outcome.completion_tokens)
                if outcome.ok:
                    cursor = db.execute("INSERT OR IGNORE INTO captions VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                                        (outcome.key, captioner_id, prompt_hash, outcome.text, image_id,
                                         outcome.prompt_tokens, outcome.completion_tokens, now))
                    db.execute("DELETE FROM failures WHERE image_key=? AND captioner_id=? AND prompt_hash=?",
                               (outcome.key, captioner_id, prompt_hash))
                    written += cursor.rowcount == 1
                    continue
                if db.execute("SELECT 1 FROM captions WHERE image_key=? AND captioner_id=? AND prompt_hash=?",
                              (outcome.key, captioner_id, prompt_hash)).fetchone():
                    continue
                outcome.error = redact(outcome.error or "unknown error")
                db.execute("INSERT INTO failures VALUES (?, ?, ?, ?, ?, 1, ?) ON CONFLICT DO UPDATE SET "
                           "reason=excluded.reason, attempts=attempts+1, updated_at=excluded.updated_at",
                           (outcome.key, captioner_id, prompt_hash, outcome.error, image_id, now))
                failed.append((outcome, image_id))
        return written, failed

    # -- batch jobs ------------------------------------------------------------------------------
    def record_batch_file(self, row: dict[str, Any], requests: Iterable[tuple[str, str, str | None]]) -> None:
        """Record a request file (``row``: a batch_files row, column -> value) and its ``(custom_id, image
        key, image id)`` requests in one transaction, before the file is sent anywhere."""
        values = dict.fromkeys(("created_at", "updated_at"), time.time()) | row
        with self._transaction() as db:
            db.execute(f"INSERT INTO batch_files ({', '.join(values)}) VALUES ({', '.join('?' * len(values))})",
                       tuple(values.values()))
            db.executemany("INSERT OR IGNORE INTO batch_requests VALUES (?, ?, ?, ?)",
                           ((row["file_key"], custom_id, key, image_id if image_id is None else clean_text(image_id))
                            for custom_id, key, image_id in requests))

    def update_batch_file(self, file_key: str, **fields: Any) -> None:
        """Set columns of one recorded request file (committed at once)."""
        fields["updated_at"] = time.time()
        if fields.get("reason"):
            fields["reason"] = redact(fields["reason"])
        with self._transaction() as db:
            db.execute(f"UPDATE batch_files SET {', '.join(f'{k}=?' for k in fields)} WHERE file_key=?",
                       (*fields.values(), file_key))

    def batch_files(self, captioner_id: str | None = None, prompt_hash: str | None = None,
                    states: Iterable[str] | None = None) -> list[dict[str, Any]]:
        """Recorded request files, oldest first, optionally of one captioner and prompt and in ``states``."""
        rows = self._rows("SELECT * FROM batch_files", "created_at, file_key", captioner_id=captioner_id or None,
                          prompt_hash=prompt_hash or None, state=None if states is None else list(states))
        return [dict(row) for row in rows]

    def batch_requests(self, file_key: str) -> list[dict[str, Any]]:
        """The ``custom_id``, ``image_key`` and ``image_id`` of each request of one recorded file."""
        return [dict(row) for row in self._rows("SELECT custom_id, image_key, image_id FROM batch_requests", file_key=file_key)]

    def requests_by_custom_id(self, custom_ids: Iterable[str]) -> dict[str, list[dict[str, Any]]]:
        """Every recorded request with one of ``custom_ids``, with its file's captioner id and prompt hash."""
        found: dict[str, list[dict[str, Any]]] = {}
        for row in self._rows("SELECT custom_id, image_key, image_id, captioner_id, prompt_hash, file_key, state FROM "
                              "batch_requests JOIN batch_files USING (file_key)", custom_id=list(dict.fromkeys(custom_ids))):
            found.setdefault(row["custom_id"], []).append({k: row[k] for k in row.keys() if k != "custom_id"})
        return found

    def covered_keys(self, captioner_id: str, prompt_hash: str, states: Iterable[str] = OPEN_BATCH_STATES) -> set[str]:
        """Image keys in recorded request files of one captioner and prompt that are still open."""
        return {row[0] for row in self._rows("SELECT image_key FROM batch_requests JOIN batch_files USING (file_key)",
                                             captioner_id=captioner_id, prompt_hash=prompt_hash, state=list(states))}

    # -- the run ledger --------------------------------------------------------------------------
    def record_run(self, kind: str, captioner_id: str, prompt_hash: str, started_at: float, *, requested: int = 0,
                   captioned: int = 0, failed: int = 0, prompt_tokens: int = 0, completion_tokens: int = 0,
                   batch_id: str | None = None, note: str | None = None, done_file: str | None = None) -> None:
        """Append one ledger row (a live run, a finished batch, an import) with its counts and token
        usage; ``done_file`` also marks that request file done, in the same transaction."""
        with self._transaction() as db:
            db.execute("INSERT INTO runs (kind, captioner_id, prompt_hash, started_at, finished_at, requested, captioned, "
                       "failed, prompt_tokens, completion_tokens, batch_id, note) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                       (kind, captioner_id, prompt_hash, started_at, time.time(), requested, captioned, failed,
                        prompt_tokens, completion_tokens, batch_id, note and redact(note)))
            if done_file:
                db.execute("UPDATE batch_files SET state='done', updated_at=? WHERE file_key=?", (time.time(), done_file))

    def runs(self, captioner_id: str | None = None) -> list[dict[str, Any]]:
        """The ledger, oldest first (optionally one captioner: a full id or a name such as ``openai:gpt-4o``)."""
        rows = [dict(row) for row in self._rows("SELECT * FROM runs", "run_id")]
        return [r for r in rows if not captioner_id or captioner_matches(r["captioner_id"], captioner_id)]


def captioner_matches(captioner_id: str, wanted: str) -> bool:
    """``wanted`` is a full captioner id, or its name part (before ``?``): ``openai:gpt-4o``
    matches ``openai:gpt-4o?max_tokens=256&...`` for any settings."""
    return captioner_id == wanted or ("?" not in wanted and captioner_id.split("?", 1)[0] == wanted)


# -- check and repair ------------------------------------------------------------------------------

TABLES = ("captions", "failures", "prompts", "batch_files", "batch_requests", "runs")


@dataclass
class StoreCheck:
    """What ``check_store`` found: readable rows per table, and the problem if there is one."""

    path: Path
    problem: str | None = None
    rows: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.problem is None

    def line(self) -> str:
        counts = ", ".join(f"{n} {table}" for table, n in self.rows.items() if table in ("captions", "failures"))
        return f"caption store {self.path} is intact: {counts or 'empty'}" if self.ok else _damaged(self.path, self.problem)


def _open_readonly(path: Path) -> sqlite3.Connection:
    return sqlite3.connect(f"file:{path}?mode=ro", uri=True, isolation_level=None)


def check_store(path: str | Path) -> StoreCheck:
    """Run SQLite's integrity check on a caption store and read every row of every table (opens it
    read-only, changes nothing). Example: ``check_store(".cgrs-cache/captions.sqlite").ok``."""
    path = Path(path)
    if not path.is_file():
        raise CaptionStoreError(f"caption store not found: {path} (pass --store or --cache-dir)")
    report = StoreCheck(path)
    try:
        db = _open_readonly(path)
    except sqlite3.Error as exc:
        report.problem = str(exc)
        return _unless_disk_full(report, exc)
    try:
        verdict = [row[0] for row in db.execute("PRAGMA integrity_check(5)").fetchall()]
        if verdict != ["ok"]:
            report.problem = "; ".join(verdict).replace("\n", "; ")[:300]
        present = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        for table in TABLES:
            if table in present:
                report.rows[table] = sum(1 for _ in db.execute(f"SELECT * FROM {table}"))
        if present and "captions" not in present and report.ok:  # no table at all: an empty store
            report.problem = "no captions table: not a cgrs caption store"
    except sqlite3.Error as exc:
        report.problem = report.problem or str(exc)
        _unless_disk_full(report, exc)
    finally:
        db.close()
    return report


def _unless_disk_full(report: StoreCheck, exc: sqlite3.Error) -> StoreCheck:
    """``report``, unless the error is a full disk (the store may be intact): that is raised."""
    if full := _disk_full(report.path, exc):
        raise full from None
    return report


def _salvage(db: sqlite3.Connection, table: str) -> tuple[list[str], list[tuple]]:
    """(columns, readable rows) of one table: rowid ranges are read and split in halves around
    damaged pages, so every row on an intact page is kept."""
    try:
        columns = [row[1] for row in db.execute(f"PRAGMA table_info({table})").fetchall()]
    except sqlite3.Error:
        return [], []
    if not columns:
        return [], []
    rows: list[tuple] = []
    try:
        lo, hi = db.execute(f"SELECT min(rowid), max(rowid) FROM {table}").fetchone()
    except sqlite3.Error:
        lo = hi = None
    if lo is None:  # no usable rowid bounds: a plain scan keeps what comes before the first bad page
        with contextlib.suppress(sqlite3.Error):
            for row in db.execute(f"SELECT * FROM {table}"):
                rows.append(row)
        return columns, rows
    stack = [(lo, hi)]
    while stack:
        a, b = stack.pop()
        try:
            rows.extend(db.execute(f"SELECT * FROM {table} WHERE rowid BETWEEN ? AND ?", (a, b)).fetchall())
        except sqlite3.Error:
            if a < b:
                mid = (a + b) // 2
                stack += [(mid + 1, b), (a, mid)]
    return columns, rows


def _padded_copy(path: Path) -> Path:
    """A copy of the damaged file (and its WAL) to read from; a truncated file is padded with zero
    pages up to the size its header declares, so the surviving pages are reachable again."""
    copy = path.with_name(path.name + ".salvage")
    for source, target in ((path, copy), (Path(f"{path}-wal"), Path(f"{copy}-wal"))):
        if source.exists():
            shutil.copyfile(source, target)
    header = path.read_bytes()[:100]
    if len(header) == 100 and header.startswith(b"SQLite format 3\x00"):
        page_size = int.from_bytes(header[16:18], "big")
        page_size = 65536 if page_size == 1 else page_size
        pages = int.from_bytes(header[28:32], "big")
        missing = pages * page_size - copy.stat().st_size
        if 0 < missing < 1 << 34:
            with open(copy, "ab") as handle:
                handle.truncate(copy.stat().st_size + missing)
    return copy


@dataclass
class RepairReport:
    """What ``repair_store`` kept (rows per table) and where the damaged file went (None: it was intact)."""

    path: Path
    moved_to: Path | None
    kept: dict[str, int] = field(default_factory=dict)

    def line(self) -> str:
        if self.moved_to is None:
            return f"caption store {self.path} is intact: nothing to repair, nothing changed"
        kept = ", ".join(f"{n} {table}" for table, n in self.kept.items() if n) or "nothing was readable"
        return f"repaired caption store {self.path}: kept {kept}; the damaged file is at {self.moved_to}"


def repair_store(path: str | Path) -> RepairReport:
    """Copy every readable row of a damaged caption store into a fresh one at the same path; the
    damaged file (and its -wal/-shm) is moved aside to ``<name>.damaged-<time>``. Lost captions are
    simply made again by the next run. An intact store (``check_store``) is left untouched. Example: ``repair_store(".cgrs-cache/captions.sqlite").kept``."""
    path = Path(path)
    if check_store(path).ok:  # nothing to repair: the file is left as it is
        return RepairReport(path, None)
    fresh = path.with_name(path.name + ".repairing")
    for leftover in _with_sides(fresh):
        leftover.unlink(missing_ok=True)
    salvaged: dict[str, tuple[list[str], list[tuple]]] = {}
    copy = _padded_copy(path)
    try:
        source = _open_readonly(copy)
        try:
            for table in TABLES:
                salvaged[table] = _salvage(source, table)
        finally:
            source.close()
    except sqlite3.Error:
        pass  # not even the header is readable: start a fresh store
    finally:
        for side in _with_sides(copy):
            side.unlink(missing_ok=True)
    kept: dict[str, int] = {}
    with CaptionStore(fresh) as store, store._transaction() as db:
        for table in TABLES:
            columns, rows = salvaged.get(table, ([], []))
            target = [row[1] for row in db.execute(f"PRAGMA table_info({table})").fetchall()]
            shared = [c for c in columns if c in target]
            if not shared or not rows:
                kept[table] = 0
                continue
            index = [columns.index(c) for c in shared]
            cursor = db.executemany(f"INSERT OR IGNORE INTO {table} ({', '.join(shared)}) VALUES "
                                    f"({', '.join('?' * len(shared))})", ([row[i] for i in index] for row in rows))
            kept[table] = max(cursor.rowcount, 0)
            cursor.close()  # an open cursor would defer the close (and its WAL checkpoint)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    moved = path.with_name(f"{path.name}.damaged-{stamp}")
    _move(path, moved)
    _move(fresh, path)  # its -wal/-shm are normally checkpointed away on close; if not, they travel with it
    return RepairReport(path, moved, kept)


def _with_sides(path: Path) -> list[Path]:
    """A SQLite file and its -wal and -shm companions."""
    return [path, Path(f"{path}-wal"), Path(f"{path}-shm")]


def _move(source: Path, target: Path) -> None:
    """Move a SQLite file with whichever of its -wal/-shm exist."""
    for side, moved in zip(_with_sides(source), _with_sides(target)):
        if side.exists():
            os.replace(side, moved)
