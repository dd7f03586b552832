"""Reading user files with errors that name the file: missing, undecodable, or unparsable."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import tomllib

from .errors import DataError


def read_text(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``; ``DataError`` naming the file (as ``what``) when it is missing or unreadable.

    ``read_text("q.txt", "queries file")`` -> its text, or ``DataError: queries file not found: q.txt``.
    """
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise DataError(f"{what} not found: {path}") from exc
    except (UnicodeDecodeError, OSError) as exc:
        raise DataError(f"cannot read {what} {path}: {exc}") from exc


def load_toml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """The parsed TOML file; ``DataError`` naming the file on a read or syntax error (``load_toml("cgrs.toml")``)."""
    text = read_text(path, what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"{path}: invalid TOML: {exc}") from exc


def load_json(path: str | Path, what: str = "file") -> Any:
    """The parsed JSON file; ``DataError`` naming the file, line and column on a syntax error."""
    text = read_text(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: invalid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from exc


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` all or nothing: a temporary file in the same folder, fsync, rename, fsync
    of the folder; the folder is created if missing. Returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):
        folder = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    return path
