"""Files and text at the edges: reading user files with errors that name the file, writing files all
or nothing, content hashes, and text made safe to print or store (keys redacted, surrogates escaped)."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import secrets
import shutil
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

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


def default_cache_dir() -> Path:
    """Where the stores live when nothing says otherwise: ``CGRS_CACHE_DIR``, else the user's cache
    folder (``platformdirs.user_cache_dir("cgrs")``, e.g. ``~/.cache/cgrs`` on Linux).

    Example:
        >>> default_cache_dir()  # doctest: +SKIP
        PosixPath('/home/me/.cache/cgrs')
    """
    import platformdirs

    value = os.environ.get("CGRS_CACHE_DIR", "").strip()
    return Path(value).expanduser() if value else Path(platformdirs.user_cache_dir("cgrs"))


def file_sha256(path: str | Path) -> str:
    """sha256 (hex) of a file's bytes, read in blocks: image content keys, weight fingerprints, batch files."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Write ``path`` all or nothing: the block writes the yielded temporary file (same folder; any
    writer: ``write_text``, ``torch.save``, ``index.save``, a rename); then it is fsynced, renamed onto
    ``path`` and the folder fsynced, so a crash leaves the old file or the new one, never a part. The
    folder is created if missing; on any error the temporary file is removed and the error raised.

    ``with atomic_file("out.npy") as tmp: numpy.save(tmp, array)``
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # some file systems cannot fsync a folder
        folder = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)


def atomic_write(path: str | Path, data: str | bytes | Callable[[BinaryIO], object]) -> Path:
    """Write ``data`` (text as UTF-8, bytes, or a function writing to the open binary file) to ``path`` all
    or nothing (``atomic_file``); returns ``path``. A failed write (a full disk) is one ``DataError`` line
    naming the file, and the old file stays as it was."""
    try:
        with atomic_file(path) as tmp, open(tmp, "wb") as handle:
            if callable(data):
                data(handle)
            else:
                handle.write(data.encode("utf-8") if isinstance(data, str) else data)
    except OSError as exc:
        raise write_error(exc, path) from None
    return Path(path)


def write_error(exc: OSError, path: str | Path) -> DataError:
    """A failed write as one line naming the file (a full disk says so, as numpy's short writes do not)."""
    full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
    if exc.errno is None:
        with contextlib.suppress(OSError):
            full = shutil.disk_usage(Path(path).parent).free < 1 << 20
    reason = "no space left on device" if full else exc.strerror or str(exc)
    return DataError(f"{reason} writing {path}" if str(path) else reason)


_USERINFO = re.compile(r"(?<=://)[^/@\s]+@")
_KEYS = re.compile(r"\bsk-[A-Za-z0-9_\-]{6,}|\b(?i:bearer)\s+[^\s\"',;]+")


def clean_text(text: str) -> str:
    """``text`` with each lone surrogate (an undecodable file name, a ``\\ud800`` JSON escape) written
    as the six characters ``\\udXXX``; any other text unchanged. Such text can be encoded, printed and
    stored; it is not reversible for text that already holds that sequence."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def lone_surrogate(text: str) -> str | None:
    """Why ``text`` is not text a UTF-8 file can hold (``"a lone surrogate U+D800 at character 3"``), or None."""
    try:
        text.encode("utf-8")
        return None
    except UnicodeEncodeError as exc:
        return f"a lone surrogate U+{ord(text[exc.start]):04X} at character {exc.start}"


def check_text(text: str, what: str = "text") -> str:
    """``text`` if it is valid Unicode text, else a ``DataError`` naming ``what`` and the lone surrogate
    (JSON escapes and undecodable shell arguments make them; no model or file can take them)."""
    reason = lone_surrogate(text)
    if reason:
        raise DataError(f"{what} {clean_text(text[:60])!r} holds {reason}, not text; fix its encoding")
    return text


def redact(text: str, *keys: str | None) -> str:
    """``text`` safe to print or store: the ``user:password@`` of every URL removed, API keys
    (``sk-...``, ``Bearer ...`` and each of ``keys``) replaced by ``***``, lone surrogates escaped
    (``clean_text``). ``redact("http://u:pw@h/v1 said Bearer sk-abcdef12")`` -> ``"http://h/v1 said ***"``."""
    for key in keys:
        if key and len(key) >= 4:
            text = text.replace(key, "***")
    return clean_text(_KEYS.sub("***", _USERINFO.sub("", text)))
