"""RoboSense 2025 Track 4 submissions: ``submission.txt``, its validation, and the zip to upload.

The format (the track's official ``Method/generate_sub.py`` and README): one line per query,
space-separated, ``q<number>`` then the top-10 image ids best first, ids without the file
extension (``image_7e591aa3``), every line ending in a newline. The query ids of the queries file
(``q_00001<TAB>text``) are written without the underscore and leading zeros (``q_00001`` -> ``q1``).
The server takes a zip holding ``submission.txt`` at its root.
"""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Collection, Iterable, Mapping, Sequence

from .errors import DataError
from .io import atomic_write

TOP_K = 10
FILE_NAME = "submission.txt"
_QUERY = re.compile(r"^q(0|[1-9][0-9]*)$")
_IMAGE = re.compile(r"^image_[0-9A-Za-z]+$")
_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def submission_query_id(query_id: str) -> str:
    """The id a submission line starts with, mapped as the official script: ``q_00001`` -> ``q1``,
    ``q7`` stays, ``12`` -> ``q12``; anything else is returned unchanged (and fails validation)."""
    qid = query_id.strip()
    if qid.startswith("q_"):
        return "q" + (qid[2:].lstrip("0") or "0")
    return "q" + qid if qid.isdigit() else qid


def strip_extension(image_id: str) -> str:
    """``image_ab12.jpeg`` -> ``image_ab12``; ids without an image extension are kept."""
    path = Path(image_id)
    return path.stem if path.suffix.lower() in _SUFFIXES else image_id


def _submission_ids(query_ids: Iterable[str], where: str = "") -> list[str]:
    """The submission id of each query id; DataError when two of them map to the same one."""
    first: dict[str, str] = {}
    for query_id in query_ids:
        qid = submission_query_id(query_id)
        if qid in first:
            raise DataError(f"{where}queries {first[qid]!r} and {query_id!r} both map to submission id {qid!r}")
        first[qid] = query_id
    return list(first)


def check_submission_inputs(query_ids: Sequence[str], gallery_names: Collection[str], top_k: int = TOP_K,
                            queries_file: str | Path = "queries file", gallery: str | Path = "gallery") -> None:
    """Before any ranking: every query id maps to a distinct ``q<number>``, every gallery name is a
    distinct Track 4 image id (``image_<hex>``, no extension), and the gallery holds ``top_k`` images; else
    one DataError line naming the file or folder and the first offenders.

    Example:
        >>> check_submission_inputs(["q_00001"], [f"image_{n:04x}" for n in range(10)])
    """
    bad_queries = [q for q in query_ids if not _QUERY.match(submission_query_id(q))]
    if bad_queries:
        raise DataError(f"{queries_file}: {len(bad_queries)} query id(s) are not q_<number>, q<number> or <number> "
                        f"(e.g. {', '.join(map(repr, bad_queries[:3]))}); the submission cannot name them")
    _submission_ids(query_ids, f"{queries_file}: ")
    names = list(gallery_names)
    bad_images = [n for n in names if not _IMAGE.match(n)]
    if bad_images:
        raise DataError(f"{gallery}: {len(bad_images)} of {len(names)} image names are not Track 4 ids image_<hex> "
                        f"(e.g. {', '.join(map(repr, bad_images[:3]))}); a submission lists the track's own file names")
    if len(set(names)) != len(names):
        raise DataError(f"{gallery}: two images share a file name in different folders; the submission needs unique names")
    if len(names) < top_k:
        raise DataError(f"{gallery}: {len(names)} images, fewer than the {top_k} a submission line lists")


def submission_text(rankings: Mapping[str, Sequence[str]] | Iterable[tuple[str, Sequence[str]]],
                    top_k: int = TOP_K) -> str:
    """The ``submission.txt`` content for ranked image ids per query id (best first, in query order).

    Query ids are mapped with ``submission_query_id``, image ids lose their extension; each query
    needs ``top_k`` distinct images.
    """
    items = list(rankings.items() if isinstance(rankings, Mapping) else rankings)
    lines = []
    for qid, (query_id, ranked) in zip(_submission_ids(query_id for query_id, _ in items), items):
        ids = list(dict.fromkeys(strip_extension(str(image_id)) for image_id in ranked))[:top_k]
        if len(ids) < top_k:
            raise DataError(f"query {query_id!r}: {len(ids)} distinct ranked images, the submission needs {top_k}")
        lines.append(f"{qid} {' '.join(ids)}\n")
    if not lines:
        raise DataError("no queries to write into the submission")
    return "".join(lines)


def write_submission(path: str | Path, rankings: Mapping[str, Sequence[str]] | Iterable[tuple[str, Sequence[str]]],
                     top_k: int = TOP_K, gallery_ids: Collection[str] | None = None,
                     expected_queries: Sequence[str] | None = None) -> Path:
    """Write ``submission.txt`` from ranked image ids per query id (best first, in query order).

    The text is validated (``validate_submission_text``) before anything is written, then written to a
    temporary file and renamed: an invalid submission never reaches ``path``.

    Example:
        >>> write_submission("out/submission.txt", {"q_00001": ids})  # doctest: +SKIP
    """
    file = Path(path)
    text = submission_text(rankings, top_k)
    validate_submission_text(text, file, expected_queries, gallery_ids, top_k)
    atomic_write(file, text)
    return file


@dataclass
class SubmissionCheck:
    path: Path
    queries: list[str]

    def __len__(self) -> int:
        return len(self.queries)


def validate_submission(path: str | Path, expected_queries: Sequence[str] | None = None,
                        gallery_ids: Collection[str] | None = None, top_k: int = TOP_K,
                        max_problems: int = 10) -> SubmissionCheck:
    """Check a ``submission.txt``; raise DataError listing the problems, each naming line and field.

    Always checked: ``top_k + 1`` space-separated fields per line, field 1 ``q<number>`` without
    leading zeros, no repeated query, image ids of the form ``image_<hex>`` without an extension and
    not repeated within a line, a final newline. With ``gallery_ids``: every image id is one of them. With ``expected_queries`` (ids of the queries file, either form): each
    appears exactly once.
    """
    file = Path(path)
    try:
        text = file.read_bytes().decode("utf-8")
    except FileNotFoundError as exc:
        raise DataError(f"submission file not found: {file}") from exc
    except IsADirectoryError as exc:
        raise DataError(f"{file}: is a folder; give the submission file, e.g. {file / FILE_NAME}") from exc
    except OSError as exc:
        raise DataError(f"cannot read the submission {file}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise DataError(f"{file}: not UTF-8 text ({exc})") from exc
    return validate_submission_text(text, file, expected_queries, gallery_ids, top_k, max_problems)


def validate_submission_text(text: str, file: str | Path = FILE_NAME, expected_queries: Sequence[str] | None = None,
                             gallery_ids: Collection[str] | None = None, top_k: int = TOP_K,
                             max_problems: int = 10) -> SubmissionCheck:
    """``validate_submission`` on the text of a submission (``file`` names it in messages)."""
    file = Path(file)
    problems: list[str] = []
    if not text:
        raise DataError(f"{file}: empty file")
    if not text.endswith("\n"):
        problems.append(f"line {text.count(chr(10)) + 1}: the file must end with a newline")
    gallery = {strip_extension(g) for g in gallery_ids} if gallery_ids is not None else None
    queries: list[str] = []
    first_line: dict[str, int] = {}
    for number, line in enumerate(text.removesuffix("\n").split("\n"), start=1):
        where = f"line {number}"
        if "\t" in line or "\r" in line:
            problems.append(f"{where}: fields must be separated by single spaces (found a tab or carriage return)")
            line = line.replace("\r", "")
        fields = line.split()
        if not fields:
            problems.append(f"{where}: empty line")
            continue
        if len(fields) != top_k + 1:
            problems.append(f"{where}: {len(fields)} fields; expected {top_k + 1} (query id + {top_k} image ids)")
        qid = fields[0]
        if not _QUERY.match(qid):
            hint = submission_query_id(qid)
            fix = f"; write {hint!r}" if _QUERY.match(hint) else ""
            problems.append(f"{where}, field 1 (query id): {qid!r} is not q<number>{fix}")
        elif qid in first_line:
            problems.append(f"{where}, field 1 (query id): {qid!r} repeats line {first_line[qid]}")
        else:
            first_line[qid] = number
        queries.append(qid)
        seen_images: dict[str, int] = {}
        for position, image_id in enumerate(fields[1:], start=2):
            label = f"{where}, field {position} (image {position - 1})"
            if strip_extension(image_id) != image_id:
                problems.append(f"{label}: {image_id!r} has a file extension; write {strip_extension(image_id)!r}")
            elif not _IMAGE.match(image_id):
                problems.append(f"{label}: {image_id!r} is not an image id of the form image_<hex>")
            elif gallery is not None and image_id not in gallery:
                problems.append(f"{label}: {image_id!r} is not an image of the gallery")
            if image_id in seen_images:
                problems.append(f"{label}: {image_id!r} repeats field {seen_images[image_id]}")
            else:
                seen_images[image_id] = position
    if expected_queries is not None:
        wanted = [submission_query_id(q) for q in expected_queries]
        missing = [q for q in wanted if q not in first_line]
        extra = sorted(set(first_line) - set(wanted))
        if missing:
            problems.append(f"{len(missing)} queries of the queries file have no line (e.g. {', '.join(missing[:5])})")
        if extra:
            problems.append(f"{len(extra)} lines are for queries not in the queries file (e.g. {', '.join(extra[:5])})")
    if problems:
        shown = "\n  ".join(problems[:max_problems])
        more = f"\n  ... and {len(problems) - max_problems} more" if len(problems) > max_problems else ""
        raise DataError(f"{file} is not a valid Track 4 submission ({len(problems)} problem"
                        f"{'s' if len(problems) != 1 else ''}):\n  {shown}{more}")
    return SubmissionCheck(file, queries)


def zip_submission(path: str | Path, zip_path: str | Path | None = None, expected_queries: Sequence[str] | None = None,
                   gallery_ids: Collection[str] | None = None, top_k: int = TOP_K) -> Path:
    """Validate ``path`` and write the zip the server takes: ``submission.txt`` at its root (written to a
    temporary file and renamed)."""
    file = Path(path)
    validate_submission(file, expected_queries, gallery_ids, top_k)
    target = Path(zip_path) if zip_path else file.with_suffix(".zip")

    def write(handle) -> None:
        with zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            archive.write(file, arcname=FILE_NAME)

    atomic_write(target, write)
    return target


def make_submission(rankings: Mapping[str, Sequence[str]] | Iterable[tuple[str, Sequence[str]]], output_dir: str | Path,
                    expected_queries: Sequence[str] | None = None, gallery_ids: Collection[str] | None = None,
                    top_k: int = TOP_K) -> tuple[Path, Path]:
    """``output_dir/submission.txt`` and ``output_dir/submission.zip``, validated (against the queries and
    the gallery, if given) before either is written."""
    out = Path(output_dir)
    txt = write_submission(out / FILE_NAME, rankings, top_k, gallery_ids, expected_queries)
    return txt, zip_submission(txt, out / "submission.zip", expected_queries, gallery_ids, top_k)


def rank_queries(pipe, dataset, stage: str = "final", depth: int = TOP_K, bars=None) -> list[list[str]]:
    """The gallery's file names ranked best first for each query of a Track 4 folder (``read_image_folder``;
    ``check_submission_inputs`` first), at least ``depth`` per query."""
    if stage not in ("final", "coarse"):
        raise DataError(f"--stage must be final or coarse, got {stage!r}")
    names = [Path(image.image_id).name for image in dataset.images]
    progress = bars("embed gallery", pipe.pending_embeddings(dataset.images)) if bars else None
    gallery = pipe.build_index(dataset.images, progress)
    texts = [q.text for q in dataset.queries]
    k = max(pipe.config.top_k, depth)
    rows = (pipe.rank(gallery, texts, k) if stage == "final" else pipe.candidates(gallery, texts, k, captions=False)).rows
    return [[names[r] for r in row.tolist()] for row in rows]
