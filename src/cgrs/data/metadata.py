"""Where and when each image was taken: read once per image, kept beside the embeddings by content hash.

``read_meta`` reads, from the file alone:

- EXIF GPS (IFD 0x8825): latitude and longitude from their degree / minute / second rationals and the
  N/S/E/W references (no reference: N or E), altitude in metres (negative when the altitude reference
  says below sea level);
- EXIF DateTimeOriginal, UTC-aware when OffsetTimeOriginal gives the offset; without one the time is
  naive, the camera's local clock in an unknown zone (the filters compare a naive time as UTC);
- GeoTIFF tags (ModelTiepoint 33922, ModelPixelScale 33550, GeoKeyDirectory 34735) of a geographic
  (lat/lon) model: the image centre; projected models are skipped;
- the platform ``drone`` when EXIF Make names a drone maker.

Anything absent, out of range or unreadable is None: an image without metadata is fine, a broken EXIF
block never fails an index run. Folders are not content (one file can sit in two): ``GalleryMeta``
takes them from the gallery paths at query time, with the platform the reader knew.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import warnings
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
from PIL import Image

from .dataset import GalleryImage
from .images import path_text

METADATA_FILE = "metadata-v1.jsonl"   # under the cache folder; a new version of the reading rules, a new file
PLATFORMS = ("drone", "satellite", "ground")
_DRONE_MAKERS = ("dji", "parrot", "autel", "skydio", "yuneec")
_OFFSET = re.compile(r"([+-])(\d\d):?(\d\d)")


@dataclass(frozen=True, slots=True)
class ImageMeta:
    """What one image file says about itself; None where it says nothing."""

    lat: float | None = None
    lon: float | None = None
    alt: float | None = None
    taken_at: datetime | None = None    # UTC-aware when the file gave an offset, else naive local time
    platform: str | None = None


_NONE = ImageMeta()


def _text(value: Any) -> str:
    return (value.decode("latin-1") if isinstance(value, bytes) else str(value)).strip("\x00 ")


def _degrees(value: Any, ref: Any) -> float:
    parts = value if isinstance(value, tuple) else (value,)
    degrees = sum(float(v) / 60 ** i for i, v in enumerate(parts[:3]))
    return -degrees if _text(ref).upper() in ("S", "W") else degrees


def _place(exif: Image.Exif, size: tuple[int, int]) -> tuple[float | None, float | None, float | None]:
    gps = exif.get_ifd(0x8825)
    lat = lon = alt = None
    if 2 in gps and 4 in gps:
        lat, lon = _degrees(gps[2], gps.get(1, "N")), _degrees(gps[4], gps.get(3, "E"))
        if 6 in gps:
            alt = float(gps[6]) * (-1 if gps.get(5) in (1, b"\x01") else 1)
    elif all(tag in exif for tag in (33922, 33550, 34735)):
        tie, scale, keys = exif[33922], exif[33550], exif[34735]
        geo = {keys[i]: keys[i + 3] for i in range(4, 4 + 4 * keys[3], 4) if keys[i + 1] == 0}
        if geo.get(1024) == 2:   # GTModelTypeGeoKey 2: a geographic (lat/lon) model
            lon = tie[3] + (size[0] / 2 - tie[0]) * scale[0]
            lat = tie[4] - (size[1] / 2 - tie[1]) * scale[1]
    if lat is None or not (abs(lat) <= 90 and abs(lon) <= 180):   # NaN fails too
        return None, None, None
    return float(lat), float(lon), alt if alt is not None and math.isfinite(alt) else None


def _taken_at(exif: Image.Exif) -> datetime | None:
    sub = exif.get_ifd(0x8769)
    when = datetime.strptime(_text(sub[0x9003])[:19], "%Y:%m:%d %H:%M:%S")
    offset = _text(sub.get(0x9011, ""))
    return when.replace(tzinfo=datetime.strptime(offset, "%z").tzinfo) if _OFFSET.fullmatch(offset) else when


def _attempt(read: Callable[..., Any], *args: Any) -> Any:
    try:
        return read(*args)
    except Exception:  # noqa: BLE001 - EXIF in the wild is often broken: a field that fails is absent
        return None


def read_meta(path: Path) -> ImageMeta:
    """The metadata of one image file (see the module docstring); an empty ImageMeta when it has none."""
    try:
        with warnings.catch_warnings(), Image.open(path) as image:
            warnings.simplefilter("ignore")   # PIL warns of each corrupt EXIF block: here it is just absent
            exif, size = image.getexif(), image.size
    except Exception:  # noqa: BLE001 - not an image PIL can open: no metadata (decoding reports it)
        return _NONE
    lat, lon, alt = _attempt(_place, exif, size) or (None, None, None)
    make = _attempt(lambda: _text(exif.get(0x010F, "")).lower()) or ""
    return ImageMeta(lat, lon, alt, _attempt(_taken_at, exif),
                     "drone" if make.startswith(_DRONE_MAKERS) else None)


class MetadataStore:
    """The ImageMeta of every image read so far, one JSON line per content hash in ``path``.

    Lines are appended in whole-line writes; a line cut by a crash (or damaged) is skipped on reading
    and that image is read again. A store that cannot be written (a read-only cache) serves what it
    holds and keeps what ``fill`` reads in memory only.

    Example:
        >>> store = MetadataStore(Path(cache_dir) / METADATA_FILE)  # doctest: +SKIP
        >>> store.fill(dataset.images); store.get_many([dataset.images[0].key])  # doctest: +SKIP
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._rows: dict[str, ImageMeta] = {}
        with contextlib.suppress(OSError), open(self.path, "rb") as handle:  # none yet, or unreadable: all read again
            for raw in handle:
                try:
                    row = json.loads(raw)
                    key, taken = row.pop("key"), row.pop("taken_at", None)
                    self._rows[key] = ImageMeta(**row, taken_at=taken and datetime.fromisoformat(taken)) \
                        if row or taken else _NONE   # most images say nothing: one shared record
                except (ValueError, TypeError, KeyError, AttributeError):
                    continue

    def __len__(self) -> int:
        return len(self._rows)

    def get_many(self, keys: Iterable[str]) -> dict[str, ImageMeta]:
        """The stored ImageMeta of each of ``keys`` that has been read (absent keys are left out)."""
        rows = self._rows
        return {key: rows[key] for key in keys if key in rows}

    def fill(self, images: Iterable[GalleryImage], progress: Callable[[int], None] | None = None) -> int:
        """Read the metadata of the images not stored yet, and store it; returns how many were read."""
        todo = {image.key: image.path for image in images if image.key not in self._rows}
        if not todo:
            return 0
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd: int | None = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError:
            fd = None
        try:
            if fd is not None and (size := os.fstat(fd).st_size) and os.pread(fd, 1, size - 1) != b"\n":
                os.write(fd, b"\n")   # end the line a crash cut, so the next one starts clean
            lines = []
            for number, (key, path) in enumerate(todo.items(), start=1):
                meta = self._rows[key] = read_meta(path)
                row = {k: v.isoformat() if isinstance(v, datetime) else v for k, v in asdict(meta).items() if v is not None}
                lines.append(json.dumps({"key": key, **row}) + "\n")
                if fd is not None and (len(lines) >= 256 or number == len(todo)):
                    os.write(fd, "".join(lines).encode())
                    lines.clear()
                if progress:
                    progress(1)
        finally:
            if fd is not None:
                os.close(fd)
        return len(todo)


@dataclass(frozen=True)
class GalleryMeta:
    """The metadata of a gallery as arrays, one row per image (the rows a filter masks).

    ``taken_at``: seconds since 1970 UTC (a naive time taken as UTC), NaN when unknown; ``lat`` / ``lon`` /
    ``alt`` NaN when unknown; ``folder``: an index into ``folders`` (each the posix path of an image's
    folder below the dataset root, "" for the root itself), -1 outside the root; ``platform``: an index
    into ``PLATFORMS``, -1 when unknown.
    """

    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    taken_at: np.ndarray
    folders: tuple[str, ...]
    folder: np.ndarray
    platform: np.ndarray

    @classmethod
    def build(cls, images: Sequence[GalleryImage], metas: Mapping[str, ImageMeta], root: Path | None) -> GalleryMeta:
        """From the gallery, its stored metadata (``MetadataStore.get_many``) and the dataset root."""
        rows = [metas.get(image.key, _NONE) for image in images]
        utc = timezone.utc
        taken = [t and (t if t.tzinfo else t.replace(tzinfo=utc)).timestamp() for t in (m.taken_at for m in rows)]
        codes = {name: i for i, name in enumerate(PLATFORMS)}
        platform = [codes.get(image.platform or meta.platform, -1) for image, meta in zip(images, rows)]
        names: dict[str, int] = {}
        parents = [str(image.path).rpartition(os.sep)[0] for image in images]
        code = {parent: _folder_code(parent, root, names) for parent in dict.fromkeys(parents)}  # each folder once
        folder = [code[parent] for parent in parents]
        return cls(*(np.array([getattr(m, f) for m in rows], dtype=float) for f in ("lat", "lon", "alt")),
                   np.array(taken, dtype=float), tuple(names), np.array(folder, dtype=np.int32),
                   np.array(platform, dtype=np.int8))


def _folder_code(parent: str, root: Path | None, names: dict[str, int]) -> int:
    inside = root is not None and Path(parent).is_relative_to(root)
    relative = Path(parent).relative_to(root).as_posix() if inside else ".."
    if ".." in relative.split("/"):
        return -1
    return names.setdefault(path_text("" if relative == "." else relative), len(names))
