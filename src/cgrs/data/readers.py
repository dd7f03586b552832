"""Dataset readers, picked by name through one registry: captions JSONL, GeoText-1652 json, image folder."""

from __future__ import annotations

import inspect
import json
import logging
import re
import string
from collections import Counter, defaultdict
from itertools import accumulate
from pathlib import Path, PurePosixPath
from typing import Any, Iterator, Sequence

from ..errors import DataError
from ..io import load_json, lone_surrogate, read_text
from ..registry import Registry
from .dataset import Dataset, GalleryImage, Query
from .images import path_text

log = logging.getLogger(__name__)
READERS: Registry[Dataset] = Registry("dataset reader")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".gif")

_PUNCT = str.maketrans({c: " " for c in string.punctuation})


def normalize_sentence(text: str) -> str:
    """Lower-case, punctuation to spaces, whitespace folded: the key that makes two captions equal."""
    return " ".join(text.lower().translate(_PUNCT).split())


def _require(record: dict[str, Any], name: str, kind: type | tuple[type, ...], where: str) -> Any:
    if name not in record:
        raise DataError(f"{where}: missing field {name!r}")
    value = record[name]
    if not isinstance(value, kind):
        expected = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise DataError(f"{where}: field {name!r} must be {expected}, got {type(value).__name__}")
    for text in value if isinstance(value, list) else [value]:
        # json.loads accepts "\ud800": a lone surrogate no later stage (tokenizer, store, server) can encode
        if isinstance(text, str) and (reason := lone_surrogate(text)):
            raise DataError(f"{where}: field {name!r} holds {reason}, which is not text; fix the record")
    return value


def iter_jsonl(path: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    """(line number, record) for each non-blank line; a bad line raises naming file and line."""
    try:
        handle = open(path, "rb")
    except FileNotFoundError as exc:
        raise DataError(f"file not found: {path}") from exc
    except IsADirectoryError as exc:
        raise DataError(f"{path}: is a folder, expected a JSONL file") from exc
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc.strerror or exc}") from exc
    with handle:
        for number, raw in enumerate(handle, start=1):
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise DataError(f"{path}:{number}: not UTF-8 (byte 0x{raw[exc.start]:02x} at column {exc.start + 1}); "
                                "save the file as UTF-8") from exc
            if number == 1:
                line = line.removeprefix("\ufeff")  # a byte-order mark is not part of the first record
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                raise DataError(f"{path}:{number}: invalid JSON ({exc.msg} at column {exc.colno})") from exc
            if not isinstance(record, dict):
                raise DataError(f"{path}:{number}: expected a JSON object, got {type(record).__name__}")
            yield number, record


def _image_file(path: Path, where: str, check: bool) -> Path:
    """``path``, after checking (with ``check``) that the record's field ``image`` names a file."""
    if check and not path.is_file():
        raise DataError(f"{where}: field 'image': image file not found: {path}")
    return path


# A reader's options are its keyword parameters (``open_dataset`` passes only those it takes).
@READERS.register("captions-jsonl", "captions JSONL (UCM-Captions style): one image per line with its captions",
                  argument=None, detect=lambda path: path.suffix == ".jsonl" or (path / "captions.jsonl").is_file())
def read_captions_jsonl(path: str | Path, split: str | None = None, check_files: bool = True) -> Dataset:
    """Read a captions JSONL file (or the folder holding ``captions.jsonl``).

    Every caption of every image in ``split`` is a query. Protocols: ``sentence`` (relevant = every
    gallery image whose captions contain the normalised query sentence) and ``strict`` (only the
    query's own image).
    """
    file = Path(path) / "captions.jsonl" if Path(path).is_dir() else Path(path)
    root = file.parent
    images: list[GalleryImage] = []
    captions: list[list[str]] = []
    seen: dict[str, int] = {}
    for number, record in iter_jsonl(file):
        where = f"{file}:{number}"
        rel = _require(record, "image", str, where)
        caps = _require(record, "captions", list, where)
        if not caps or not all(isinstance(c, str) and c.strip() for c in caps):
            raise DataError(f"{where}: field 'captions' must be a non-empty list of non-empty strings")
        if split is not None and _require(record, "split", str, where) != split:
            continue
        image_id = Path(rel).stem
        if image_id in seen:
            raise DataError(f"{where}: field 'image': duplicate image id {image_id!r} (first on line {seen[image_id]})")
        seen[image_id] = number
        images.append(GalleryImage(image_id, _image_file(root / rel, where, check_files)))
        captions.append([c.strip() for c in caps])
    if not images:
        raise DataError(f"{file}: no images" + (f" in split {split!r}" if split else ""))

    queries = [Query(f"{image.image_id}#{j}", caption, image.image_id)
               for image, caps in zip(images, captions) for j, caption in enumerate(caps)]
    by_sentence: dict[str, set[str]] = defaultdict(set)
    for query in queries:
        by_sentence[normalize_sentence(query.text)].add(query.source_image)
    relevance = {"sentence": [frozenset(by_sentence[normalize_sentence(q.text)]) for q in queries],
                 "strict": [frozenset([q.source_image]) for q in queries]}
    return Dataset(f"{root.name}:{split}" if split else root.name, images, queries, relevance, "strict", root)


def building_id(image_id: str) -> str:
    """GeoText-1652 building id: the first 4 characters of ``image_id`` ("0839/image-43.jpeg" -> "0839")."""
    return image_id[:4]


_PLATFORM_FOLDERS = {"drone": "drone", "satellite": "satellite", "street": "ground", "ground": "ground",
                     "google": "ground"}


def geotext_platform(rel: str) -> str | None:
    """drone / satellite / ground from a GeoText-1652 (University-1652) image path, else None.

    A folder named ``drone``, ``satellite``, ``street`` / ``ground`` / ``google`` (ground cameras) names it;
    else the file naming: ``image-NN.jpeg`` is a drone frame, a file named after its building folder
    (``0839/0839.jpg``) the satellite tile.
    """
    path = PurePosixPath(rel)
    for part in path.parts[:-1]:
        if part.lower() in _PLATFORM_FOLDERS:
            return _PLATFORM_FOLDERS[part.lower()]
    if re.fullmatch(r"image-\d+\.jpeg", path.name):
        return "drone"
    return "satellite" if len(path.parts) > 1 and path.stem == path.parts[-2] else None


def building_labels(image_ids: Sequence[str], off_by_one: bool = False) -> list[str]:
    """The building label of each gallery image, in file order.

    Normally ``image_id[:4]``. With ``off_by_one``, the labels of the official evaluation
    (GeoText-1652 ``re_eval_dataset``: the running building counter is stored for an image before
    it is advanced, so the first image of every building but the first joins the previous
    building; labels follow consecutive runs of the file, not the id). Opt-in, for comparing
    with the published leaderboard.
    """
    buildings = [building_id(i) for i in image_ids]
    if not off_by_one:
        return buildings
    changes = list(accumulate((a != b for a, b in zip(buildings, buildings[1:])), initial=0))  # [i]: up to image i
    return [f"run-{changes[max(i - 1, 0)]}" for i in range(len(buildings))]   # image i: the count before its own


@READERS.register("geotext", "GeoText-1652 test json (test_951_version.json): building-level relevance",
                  argument=None, detect=lambda path: path.suffix == ".json")
def read_geotext_json(path: str | Path, image_root: str | Path | None = None, off_by_one: bool = False,
                      check_files: bool = True) -> Dataset:
    """Read a GeoText-1652 test file: one record per image, ``caption`` a list of query texts.

    A query is relevant to every gallery image of its building (first 4 characters of ``image_id``).
    Each image's platform comes from its path (``geotext_platform``).
    """
    file = Path(path)
    root = Path(image_root) if image_root else file.parent
    records = load_json(file)
    if not isinstance(records, list):
        raise DataError(f"{file}: expected a JSON list of records, got {type(records).__name__}")
    if not records:
        raise DataError(f"{file}: no records (expected a list of {{\"image_id\", \"image\", \"caption\"}} objects)")
    images: list[GalleryImage] = []
    queries: list[Query] = []
    first: dict[str, int] = {}
    for number, record in enumerate(records):
        where = f"{file}: record {number}"
        if not isinstance(record, dict):
            raise DataError(f"{where}: expected an object, got {type(record).__name__}")
        image_id = _require(record, "image_id", str, where)
        if image_id in first:
            raise DataError(f"{where}: field 'image_id': duplicate {image_id!r} (first in record {first[image_id]}); "
                            "each image must appear once")
        first[image_id] = number
        rel = _require(record, "image", str, where)
        texts = _require(record, "caption", (list, str), where)
        texts = [texts] if isinstance(texts, str) else texts
        if not all(isinstance(t, str) for t in texts):
            raise DataError(f"{where}: field 'caption' must be a list of strings")
        images.append(GalleryImage(image_id, _image_file(root / rel, where, check_files), geotext_platform(rel)))
        queries.extend(Query(f"{image_id}#{j}", text, image_id) for j, text in enumerate(texts))
    labels = dict(zip((i.image_id for i in images), building_labels([i.image_id for i in images], off_by_one)))
    by_building: dict[str, set[str]] = defaultdict(set)
    for image in images:
        by_building[labels[image.image_id]].add(image.image_id)
    relevance = [frozenset(by_building[labels[q.source_image]]) for q in queries]
    return Dataset(file.stem, images, queries, {"building": relevance}, "building", root)


def read_queries_file(path: Path) -> list[Query]:
    """RoboSense Track 4 queries: ``q_00001<TAB>text`` per line."""
    queries: list[Query] = []
    seen: set[str] = set()
    for number, line in enumerate(read_text(path, "queries file").splitlines(), start=1):
        if not line.strip():
            continue
        query_id, tab, text = line.partition("\t")
        if not tab or not query_id.strip() or not text.strip():
            raise DataError(f"{path}:{number}: expected '<query id><TAB><text>', got {line[:60]!r}")
        if query_id in seen:
            raise DataError(f"{path}:{number}: duplicate query id {query_id!r}")
        seen.add(query_id)
        queries.append(Query(query_id.strip(), text.strip()))
    if not queries:
        raise DataError(f"{path}: no queries")
    return queries


@READERS.register("folder", "an image folder plus a queries file (q_00001<TAB>text); no relevance",
                  argument=None, detect=lambda path: path.is_dir())
def read_image_folder(path: str | Path, queries: str | Path | None = None) -> Dataset:
    """Every image file under ``path`` and the queries file, if any.

    An image's id is its path below ``path`` without the extension, as UTF-8 text: a byte of a file name
    that is not UTF-8 becomes a ``\\xNN`` escape (``caf\\xe9`` for the bytes ``caf\\xe9.jpg``;
    ``os.fsencode(name).decode("utf-8", "backslashreplace")``, reversible for names without a backslash),
    while ``GalleryImage.path`` keeps the real file. Entries named like images that are not files (folders,
    broken links) are skipped with one warning line.
    """
    root = Path(path)
    if not root.is_dir():
        raise DataError(f"image folder not found: {root}")
    files, skipped = [], Counter()
    for p in sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES):
        if p.is_file():
            files.append(p)
        else:
            skipped["folder(s)" if p.is_dir() else "broken link(s) or special file(s)"] += 1
    if skipped:
        log.warning("skipped %d entries of %s named like images: %s", sum(skipped.values()), path_text(root),
                    ", ".join(f"{n} {why}" for why, n in skipped.items()))
    if not files:
        raise DataError(f"{root}: no image files ({', '.join(IMAGE_SUFFIXES)})")
    images = [GalleryImage(path_text(p.relative_to(root).with_suffix("").as_posix()), p) for p in files]
    query_list = read_queries_file(Path(queries)) if queries else []
    return Dataset(root.name, images, query_list, {}, None, root)


def open_dataset(path: str | Path, split: str | None = None, queries: str | Path | None = None,
                 image_root: str | Path | None = None, off_by_one: bool = False) -> Dataset:
    """Pick the reader from what ``path`` is (each reader's ``detect``, through ``READERS``): captions JSONL
    (file or folder), GeoText json, or image folder; the arguments a reader does not take are not passed.

    Example:
        >>> from cgrs.assets import DEMO_GALLERY
        >>> len(open_dataset(DEMO_GALLERY, "val").images)  # doctest: +SKIP
        210
    """
    p = Path(path)
    name = READERS.detect(p)
    if name is None:
        if not p.exists():
            raise DataError(f"dataset not found: {p}")
        raise DataError(f"{p}: unknown dataset format (expected a captions .jsonl, a GeoText .json or an image folder)")
    given = {"split": split, "queries": queries, "image_root": image_root, "off_by_one": off_by_one or None}
    accepted = inspect.signature(READERS.backend(name).factory).parameters
    return READERS.create(name, path=p, **{k: v for k, v in given.items() if v is not None and k in accepted})
