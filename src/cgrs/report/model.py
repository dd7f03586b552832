"""The report's data: plain dataclasses that any ranking code can fill (``report_from_prepared`` does
from ``prepare()``'s output); ``write_report`` turns them into HTML."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class RankedImage:
    """One candidate as the report shows it: where it was before and after captions, and why."""

    image_id: str
    path: Path | None              # the original image (thumbnailed into the report); None: no thumbnail
    coarse_score: float            # the coarse input of fusion (ITC cosine, or the rescorer's score)
    caption_score: float | None    # cos(query, caption); None when the image has no caption
    final_score: float
    caption: str | None            # the caption that moved it (all lines)
    coarse_rank: int               # 1-based, before captions
    final_rank: int                # 1-based, after captions
    relevant: bool = False


@dataclass
class QueryExample:
    """One sampled query: its text, its relevant images, the coarse top-N and the reranked top-N."""

    query_id: str
    text: str
    relevant: list[str]
    coarse: list[RankedImage]
    reranked: list[RankedImage]
    note: str = ""                 # e.g. "reranking moved the first relevant image from rank 4 to 1"


@dataclass
class ReportData:
    """Everything ``write_report`` draws.

    ``recall``: protocol -> stage -> ``{"R@K": percent}`` (the tables); ``curves``: protocol -> stage ->
    recall at each K of ``curve_ks`` (the recall@K plot); ``per_class``: class -> stage -> ``{"R@K": percent}``
    under ``per_class_protocol``; ``sweep``: a ``cgrs.pipeline.evaluate.SweepResult`` (or None).
    """

    title: str
    dataset: str
    images: int
    queries: int
    models: dict[str, str]                                   # role -> id (encoder, captioner, sentence encoder)
    alpha: float
    normalization: str
    fusion_source: str
    top_k: int
    ks: tuple[int, ...] = (1, 5, 10)
    recall: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    ceiling: dict[str, dict[str, float]] = field(default_factory=dict)
    curve_ks: list[int] = field(default_factory=list)
    curves: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    per_class: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    per_class_protocol: str = ""
    sweep: Any | None = None
    examples: list[QueryExample] = field(default_factory=list)
    relevance_protocol: str = ""                             # what "relevant" means in the examples
    notes: list[str] = field(default_factory=list)
