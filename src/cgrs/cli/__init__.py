"""The ``cgrs`` command line: a thin typer layer over the library."""

from __future__ import annotations

import errno
import sys

from ..errors import CgrsError
from ..io import write_error
from ..registry import import_backends
from .app import app, captions_app

import_backends(__name__, ("core", "train", "captions", "geotext", "serve", "calibrate"))  # each module adds its commands


def main() -> None:
    """Entry point: user errors (and a full, read-only or forbidden disk) print one clear line and exit 2,
    never a traceback."""
    try:
        app()
    except CgrsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM):
            raise
        print(f"error: {write_error(exc, exc.filename or '')}", file=sys.stderr)
        sys.exit(2)


__all__ = ["app", "captions_app", "main"]
