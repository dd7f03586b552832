"""Search filters by place, time, folder and platform: the gallery rows an index may return.

Distances are great-circle (haversine) on a sphere of the mean Earth radius, 6371.0088 km. A date
(``2024-05-01``) means its whole day; times compare in UTC, a naive time (in the filter or in an
image's EXIF) taken as UTC. An image without the metadata a place, time or platform filter asks
for never matches it, and ``Where.mask`` says how many such rows there were.
"""

from __future__ import annotations

from datetime import date, datetime, time, timedelta, timezone
from pathlib import PurePosixPath
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from ..errors import DataError
from .metadata import PLATFORMS, GalleryMeta

EARTH_RADIUS_KM = 6371.0088
Lat = Annotated[float, Field(ge=-90, le=90)]
Lon = Annotated[float, Field(ge=-180, le=180)]


def haversine_km(lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    """Great-circle distance in km from (lat0, lon0) to each (lat, lon), degrees; NaN where lat is NaN."""
    phi, phi0 = np.radians(lat), np.radians(lat0)
    a = np.sin((phi - phi0) / 2) ** 2 + np.cos(phi) * np.cos(phi0) * np.sin(np.radians(lon - lon0) / 2) ** 2
    return 2 * EARTH_RADIUS_KM * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def _instant(value: date, end: bool = False) -> float:
    """Seconds since 1970 UTC of a datetime (naive: UTC), or of a date's first (``end``: last) microsecond."""
    if not isinstance(value, datetime):
        start = datetime.combine(value, time(), timezone.utc)
        value = start + timedelta(days=1, microseconds=-1) if end else start
    return (value if value.tzinfo else value.replace(tzinfo=timezone.utc)).timestamp()


class Where(BaseModel):
    """Which gallery rows a search may return; every field that is set must hold.

    ``near`` (lat, lon) with ``within_km``; ``bbox`` (min_lon, min_lat, max_lon, max_lat), crossing the
    antimeridian when min_lon > max_lon; ``after`` / ``before`` inclusive; ``folder``: that folder
    below the gallery root and its sub-folders; ``platform``: drone, satellite or ground. ``min_score``
    is no row filter: it cuts the fused results.

    Example:
        >>> mask, without_meta = Where(near=(48.1, 11.5), within_km=2).mask(meta)  # doctest: +SKIP
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    near: tuple[Lat, Lon] | None = None
    within_km: float | None = Field(None, gt=0, validate_default=True)
    bbox: tuple[Lon, Lat, Lon, Lat] | None = None
    after: date | datetime | None = None
    before: date | datetime | None = None
    folder: str | None = None
    platform: Literal["drone", "satellite", "ground"] | None = None
    min_score: float | None = None

    @field_validator("within_km")
    @classmethod
    def _within(cls, within: float | None, info: ValidationInfo) -> float | None:
        if (within is None) != (info.data.get("near") is None) and "near" in info.data:
            raise ValueError("near and within_km go together: give both")
        return within

    @field_validator("bbox", "before")
    @classmethod
    def _not_empty(cls, value: Any, info: ValidationInfo) -> Any:
        """A box or a time span that no image can lie in is a mistake, not an empty result."""
        after = info.data.get("after")
        if info.field_name == "bbox" and value and value[1] > value[3]:
            raise ValueError("MIN_LAT is above MAX_LAT")
        if info.field_name == "before" and value is not None and after is not None and _instant(value, True) < _instant(after):
            raise ValueError("before is earlier than after: no time can match")
        return value

    @field_validator("folder")
    @classmethod
    def _folder(cls, folder: str | None) -> str | None:
        if folder is None:
            return None
        parts = [p for p in PurePosixPath(folder.strip().replace("\\", "/")).parts if p not in ("/", ".")]
        if ".." in parts:
            raise ValueError("a folder below the gallery root, without '..'")
        return "/".join(parts)

    def mask(self, meta: GalleryMeta) -> tuple[np.ndarray | None, int]:
        """The rows that pass every row filter (None when none is set) and how many rows lack the metadata
        a place, time or platform filter asked for (they never pass)."""
        if all(v is None for v in (self.near, self.bbox, self.after, self.before, self.folder, self.platform)):
            return None, 0
        keep = np.ones(len(meta.lat), dtype=bool)
        lacking = np.zeros(len(meta.lat), dtype=bool)
        if self.near is not None or self.bbox is not None:
            lacking |= np.isnan(meta.lat)
        if self.near is not None:   # only rows within reach in latitude alone can be within reach at all
            rows = np.flatnonzero(np.abs(meta.lat - self.near[0]) <= np.degrees(self.within_km / EARTH_RADIUS_KM))
            near = np.zeros_like(keep)
            near[rows] = haversine_km(meta.lat[rows], meta.lon[rows], *self.near) <= self.within_km
            keep &= near
        if self.bbox is not None:
            min_lon, min_lat, max_lon, max_lat = self.bbox
            east, west = meta.lon >= min_lon, meta.lon <= max_lon
            keep &= ((east & west) if min_lon <= max_lon else (east | west)) & (meta.lat >= min_lat) & (meta.lat <= max_lat)
        if self.after is not None or self.before is not None:
            lacking |= np.isnan(meta.taken_at)
        if self.after is not None:
            keep &= meta.taken_at >= _instant(self.after)
        if self.before is not None:
            keep &= meta.taken_at <= _instant(self.before, end=True)
        if self.folder is not None:
            inside = [self.folder == "" or f == self.folder or f.startswith(self.folder + "/") for f in meta.folders]
            keep &= np.array(inside + [False])[meta.folder]   # -1 (outside the root) picks the False
        if self.platform is not None:
            lacking |= meta.platform < 0
            keep &= meta.platform == PLATFORMS.index(self.platform)
        return keep, int(lacking.sum())


_ALIASES = {"within": "within_km"}
_COUNTS = {"near": (2, "LAT,LON"), "bbox": (4, "MIN_LON,MIN_LAT,MAX_LON,MAX_LAT")}


def parse_where(**strings: str | None) -> Where:
    """A Where from CLI or HTTP strings: ``near="48.1,11.5"``, ``within="2"`` (or ``within_km``), ``bbox``,
    ``after`` / ``before`` (ISO dates or datetimes), ``folder``, ``platform``, ``min_score``.

    A key may be spelt as its flag (``**{"--near": ..., "--min-score": ...}``); blank or None values are
    unset. A bad value raises DataError naming the key as given.
    """
    values, given = {}, {}
    for key, text in strings.items():
        if text is None or not str(text).strip():
            continue
        field = key.lstrip("-").replace("-", "_")
        field = _ALIASES.get(field, field)
        if field not in Where.model_fields:
            raise DataError(f"unknown filter {key!r}; allowed: near, within, bbox, after, before, folder, platform, "
                            "min_score")
        given[field], value = key, str(text).strip()
        values[field] = value.lower() if field == "platform" else value.split(",") if field in _COUNTS else value
        if field in _COUNTS and len(values[field]) != _COUNTS[field][0]:
            raise DataError(f"{key} {text!r}: expected {_COUNTS[field][1]}")
    try:
        return Where(**values)
    except ValidationError as exc:
        error = exc.errors()[0]
        field = str(error["loc"][0]) if error["loc"] else ""
        key = given.get(field) or given.get("near", field)   # within_km missing: the near it goes with
        shown = f" {strings[key]!r}" if key in strings else ""
        raise DataError(f"{key}{shown}: {error['msg'].removeprefix('Value error, ')}") from None
