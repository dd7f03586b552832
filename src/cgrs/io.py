"""Reading user files with errors that name the file: missing, undecodable, or unparsable."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable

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


def write_error(exc: OSError, path: str | Path) -> DataError:
    """A failed write as one line naming the file (a full disk says so, as numpy's short writes do not)."""
    full = exc.errno == errno.ENOSPC
    if exc.errno is None:
        with contextlib.suppress(OSError):
            full = shutil.disk_usage(Path(path).parent).free < 1 << 20
    reason = "no space left on device" if full else exc.strerror or str(exc)
    return DataError(f"{reason} writing {path}" if str(path) else reason)


def atomic_write(path: str | Path, data: str | bytes | Callable[[BinaryIO], object]) -> Path:
    """Write ``path`` all or nothing: ``data`` (text, bytes, or a function writing to the open binary file)
    goes to a temporary file in the same folder, fsync, rename, fsync of the folder; the folder is created
    if missing. A failed write leaves the old file as it was and raises one ``DataError`` line."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(handle, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
        folder = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    except OSError as exc:
        raise write_error(exc, path) from None
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
    return path
