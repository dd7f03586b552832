"""Errors a user can act on: each names the file, record, field or backend at fault."""


class CgrsError(Exception):
    """Base class for errors meant to be shown to the user as they are."""


class UnknownBackendError(CgrsError, KeyError):
    """A backend name that no registry entry matches."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class DataError(CgrsError, ValueError):
    """A bad record in an input file: the message names file, line and field."""


class ImageLoadError(CgrsError, OSError):
    """An image file that is missing or cannot be decoded."""


class ModelLoadError(CgrsError, OSError):
    """A model folder or checkpoint that cannot be loaded."""


def check_text(text: str, what: str = "text") -> str:
    """``text`` if it is valid Unicode text, else a ``DataError`` naming ``what`` and the first lone surrogate
    (``"\\ud800"``: JSON escapes and undecodable shell arguments make them; no model or file can take them)."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise DataError(f"{what} {text[:60]!r}: character {exc.start + 1} is a lone surrogate "
                        f"({text[exc.start]!r}), not text; fix the encoding") from None
    return text
