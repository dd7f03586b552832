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

