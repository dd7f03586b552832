"""The report's data: plain dataclasses that any ranking code can fill (``report_from_prepared`` does
from ``prepare()``'s output); ``write_report`` turns them into HTML."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..fusion import Hit

if TYPE_CHECKING:
    from ..pipeline.evaluate import EvalReport


@dataclass
class RankedImage:
    """One candidate as the report shows it: the search hit, whether it is relevant, and the image file."""

    hit: Hit
    relevant: bool = False
    path: Path | None = None       # the image to thumbnail (None: a placeholder)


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

    ``evaluation``: the ``EvalReport`` of the fusion in use (recall of every direction, protocol and stage,
    the ceiling, the fusion and its source, the timings); ``curves``: protocol -> stage -> text-to-image
    recall at each K of ``curve_ks``; ``per_class``: class -> stage -> ``{"R@K": percent}`` under
    ``per_class_protocol``; ``sweep``: a ``cgrs.pipeline.evaluate.SweepResult`` (or None).
    """

    title: str
    evaluation: EvalReport
    models: dict[str, str]                                   # role -> id (encoder, captioner, sentence encoder)
    top_k: int
    curve_ks: list[int] = field(default_factory=list)
    curves: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    per_class: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    per_class_protocol: str = ""
    sweep: Any | None = None
    examples: list[QueryExample] = field(default_factory=list)
    relevance_protocol: str = ""                             # what "relevant" means in the examples
    sampling: str = ""                                       # how the sample queries were picked
    notes: list[str] = field(default_factory=list)
