"""Image files: content hashes (the key of every cache) and decoding to 8-bit RGB with clear errors.

Every PIL mode comes out as the 8-bit RGB the encoders take. 8-bit modes (1, L, LA, P, PA, RGB,
RGBA, CMYK, YCbCr, ...) convert as PIL converts them (alpha dropped). Deeper modes are scaled, not
clipped (PIL's own ``convert`` clips a 16-bit image to white):

- ``I;16`` (16-bit grey, any byte order): ``round(v * 255 / 65535)``;
- ``I`` (32-bit integer grey): values must lie in 0..65535 and scale as 16-bit (16-bit PNG and TIFF
  files decode to ``I`` in some readers); other values are refused;
- ``F`` (32-bit float grey): values in [0, 1] scale by 255, values in [0, 255] are taken as they are
  (PIL's convention); NaN, infinity or other ranges are refused.

Images over PIL's decompression-bomb limit (about 179 megapixels) are refused naming the file;
``CGRS_MAX_IMAGE_PIXELS`` raises the limit (``0``: no limit) for galleries of huge images.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from ..errors import ImageLoadError
from ..io import file_sha256

MAX_PIXELS_ENV = "CGRS_MAX_IMAGE_PIXELS"


def path_text(path: str | Path) -> str:
    """``path`` as valid UTF-8 text: bytes of a name that are not UTF-8 as ``\\xNN`` escapes (for ids and messages)."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def content_hash(path: Path) -> str:
    """SHA-256 of the file bytes: the same image under another name is the same key."""
    try:
        return file_sha256(path)
    except FileNotFoundError as exc:
        raise ImageLoadError(f"image file not found: {path_text(path)}") from exc
    except OSError as exc:
        raise ImageLoadError(f"cannot read image file {path_text(path)}: {exc}") from exc


def max_image_pixels() -> int | None:
    """The decompression-bomb limit in pixels: ``CGRS_MAX_IMAGE_PIXELS`` if set (0: none), else PIL's.

    PIL refuses images over twice this many pixels (and warns above it).
    """
    raw = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if not raw:
        return Image.MAX_IMAGE_PIXELS
    value = int(digits) if (digits := raw.replace("_", "")).isdecimal() else -1
    if value < 0:
        raise ImageLoadError(f"{MAX_PIXELS_ENV}={raw!r}: expected a whole number of pixels (0: no limit)")
    return value or None


def to_rgb8(image: Image.Image, name: str | Path = "image") -> Image.Image:
    """``image`` as 8-bit RGB: 16-bit and float grey scaled to 0..255 (see the module docstring).

    Args:
        image: a decoded PIL image of any mode.
        name: the file it came from, for the error message.
    Returns:
        An RGB image of the same size.
    Raises:
        ImageLoadError: an ``I`` or ``F`` image whose values fit no 8-bit scale.

    Example:
        >>> to_rgb8(Image.new("I;16", (2, 2), 65535)).getpixel((0, 0))
        (255, 255, 255)
    """
    mode = image.mode
    if mode == "I" or mode.startswith("I;16"):
        values = np.asarray(image, dtype=np.int64)   # I;16 always holds 0..65535
        if values.size and (values.min() < 0 or values.max() > 65535):
            raise ImageLoadError(f"cannot decode image {path_text(name)}: 32-bit integer values {values.min()}..{values.max()} "
                                 "are outside 0..65535; save it as 8- or 16-bit")
        grey = np.rint(values * (255.0 / 65535.0))
    elif mode == "F":
        values = np.asarray(image, dtype=np.float64)
        if values.size and not np.isfinite(values).all():
            raise ImageLoadError(f"cannot decode image {path_text(name)}: float image with NaN or infinite values")
        low, high = (float(values.min()), float(values.max())) if values.size else (0.0, 0.0)
        if low >= 0.0 and high <= 1.0:
            grey = np.rint(values * 255.0)
        elif low >= 0.0 and high <= 255.0:
            grey = np.rint(values)
        else:
            raise ImageLoadError(f"cannot decode image {path_text(name)}: float values {low:g}..{high:g} fit neither 0..1 nor "
                                 "0..255; save it as 8- or 16-bit")
    else:
        return image.convert("RGB")
    return Image.fromarray(grey.astype(np.uint8), "L").convert("RGB")


def load_image(path: Path) -> Image.Image:
    """Decode an image as 8-bit RGB, or raise ImageLoadError naming the file (and what to do).

    Example:
        >>> load_image(Path("gallery/forest00.png")).mode  # doctest: +SKIP
        'RGB'
    """
    if os.environ.get(MAX_PIXELS_ENV, "").strip():
        # PIL checks a module-wide limit when it opens a file; every thread sets the same value
        Image.MAX_IMAGE_PIXELS = max_image_pixels()
    try:
        with Image.open(path) as image:
            image.load()
            return to_rgb8(image, path)
    except ImageLoadError:
        raise
    except FileNotFoundError as exc:
        raise ImageLoadError(f"image file not found: {path_text(path)}") from exc
    except Image.DecompressionBombError as exc:
        size = re.search(r"\((\d+) pixels\)", str(exc))
        allow = f"{MAX_PIXELS_ENV}={size.group(1)}" if size else f"{MAX_PIXELS_ENV} to its pixel count"
        raise ImageLoadError(f"image {path_text(path)}: {str(exc).rstrip('.')}; if the file is trusted, set {allow} "
                             "(0: no limit)") from exc
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, MemoryError) as exc:
        raise ImageLoadError(f"cannot decode image {path_text(path)}: {exc}") from exc
