"""The ranking core: candidate lists in, fused and re-sorted rankings out, on arrays.

Every entry point ranks through here: ``Pipeline.rank`` / ``Pipeline.search`` (library and CLI),
the HTTP service, evaluation and the alpha sweep, ``cgrs submit``. ``Candidates`` is what model
time produces (stage-1 rows and scores, and the caption score of each candidate); ``rank_candidates``
turns it into a ``Ranked`` for one alpha in microseconds, so a sweep or a server that re-fuses for
another alpha never runs a model again. ``Hit`` is the one definition of a search hit: the CLI's
``--json``, the HTTP answer and ``SearchResult.hits`` are views of a ``Ranked``.

Tie order, stated once: the coarse order is the index's (equal scores: the higher gallery row
first, as the official GeoText-1652 / X-VLM evaluation ranks them); after fusion, equal final scores
keep their coarse order (a stable sort).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import numpy as np
from pydantic import BaseModel, Field

from ..fusion import fused_order, resolve_normalization

MISSING_CAPTION_SCORE = -1.0  # the caption score of a candidate without a caption (the lowest cosine)


class Hit(BaseModel):
    """One ranked gallery image with every score that placed it.

    Example:
        >>> hit = Hit(image_id="a.jpg", coarse_score=0.4, caption_score=None, final_score=0.1,
        ...           coarse_rank=2, final_rank=1)
        >>> hit.as_dict()["final_rank"]
        1
    """

    image_id: str
    coarse_score: float = Field(description="stage-1 (dual encoder) cosine")
    caption_score: Optional[float] = Field(description="cos(query, caption); null when the image has no caption")
    final_score: float = Field(description="alpha * norm(coarse_input) + (1 - alpha) * norm(caption_score)")
    coarse_rank: int = Field(description="1-based rank in the stage-1 (or rescored) order")
    final_rank: int = Field(description="1-based rank after caption reranking")
    caption: Optional[str] = None
    rescore: Optional[float] = Field(None, description="the rescorer's score (the coarse input of fusion) when one is configured")

    def as_dict(self) -> dict:
        """The hit as a JSON-ready dict (the shape of ``cgrs search --json`` and the HTTP API)."""
        return self.model_dump()


@dataclass
class Candidates:
    """Stage-1 output for a batch of queries, best first: what fusion re-ranks.

    Attributes:
        rows: (q, K) gallery rows in coarse order.
        coarse: (q, K) the score fusion uses as coarse (the ITC cosine, or the rescorer's score).
        itc: (q, K) the ITC cosine of the same rows.
        caption: (q, K) cos(query, caption), ``MISSING_CAPTION_SCORE`` where an image has no caption;
            None until caption scores are computed (``Pipeline.candidates`` fills it).
        rescored: whether ``coarse`` came from a rescorer (then ``auto`` normalisation means min-max).
    """

    rows: np.ndarray
    coarse: np.ndarray
    itc: np.ndarray
    caption: np.ndarray | None = None
    rescored: bool = False
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def select(self, queries: Sequence[int] | slice) -> Candidates:
        """The candidates of some queries (still 2-D)."""
        pick = (lambda a: None if a is None else a[queries])
        return replace(self, rows=self.rows[queries], coarse=self.coarse[queries], itc=self.itc[queries],
                       caption=pick(self.caption), timings_ms=dict(self.timings_ms))

    def top(self, k: int) -> Candidates:
        """The first ``k`` candidates of every query."""
        cut = (lambda a: None if a is None else a[:, :k])
        return replace(self, rows=self.rows[:, :k], coarse=self.coarse[:, :k], itc=self.itc[:, :k],
                       caption=cut(self.caption), timings_ms=dict(self.timings_ms))


@dataclass
class Ranked:
    """Fused rankings of a batch of queries: every array (q, K), in final order.

    ``coarse_rank`` is 1-based (the candidate's place before fusion); the final rank is the column + 1.
    """

    rows: np.ndarray
    itc: np.ndarray
    coarse: np.ndarray
    caption: np.ndarray
    final: np.ndarray
    coarse_rank: np.ndarray
    alpha: float
    normalization: str
    rescored: bool
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def hits(self, q: int, ids: Sequence[str], captions: Sequence[str | None] | None = None) -> list[Hit]:
        """Query ``q``'s ranking as hits; ``ids[row]`` names a gallery row, ``captions`` follow the final order."""
        out = []
        for j, row in enumerate(self.rows[q].tolist()):
            sem = float(self.caption[q, j])
            out.append(Hit(image_id=ids[row], coarse_score=float(self.itc[q, j]),
                           caption_score=sem if sem > MISSING_CAPTION_SCORE else None,
                           final_score=float(self.final[q, j]), coarse_rank=int(self.coarse_rank[q, j]),
                           final_rank=j + 1, caption=captions[j] if captions is not None else None,
                           rescore=float(self.coarse[q, j]) if self.rescored else None))
        return out

    def fusion_summary(self) -> dict:
        """How the final score was made (the ``fusion`` block of the HTTP answer)."""
        return {
            "normalization": self.normalization,
            "coarse_input": "rescore" if self.rescored else "coarse_score",
            "missing_caption_score": MISSING_CAPTION_SCORE,
            "formula": "final = alpha * norm(coarse_input) + (1 - alpha) * norm(caption_score or "
                       "missing_caption_score), norm applied per query over the k candidates",
        }


def rank_candidates(candidates: Candidates, alpha: float, normalization: str = "auto") -> Ranked:
    """Fuse coarse and caption scores and re-sort each query's candidates (the only place that does).

    Args:
        candidates: stage-1 candidates with caption scores (``candidates.caption`` set).
        alpha: weight of the coarse score in [0, 1] (1 keeps the coarse order).
        normalization: ``auto`` | ``none`` | ``minmax`` | ``zscore``; ``auto`` is ``minmax`` for rescored
            candidates and ``none`` otherwise (``cgrs.fusion``).

    Returns:
        The ``Ranked`` result, arrays in final order.

    Example:
        >>> import numpy as np
        >>> c = Candidates(np.array([[5, 7]]), np.array([[0.5, 0.4]]), np.array([[0.5, 0.4]]), np.array([[0.1, 0.9]]))
        >>> rank_candidates(c, alpha=0.3).rows.tolist()
        [[7, 5]]
    """
    if candidates.caption is None:
        raise ValueError("rank_candidates needs caption scores (Pipeline.candidates computes them)")
    norm = resolve_normalization(normalization, candidates.rescored)
    order, final = fused_order(candidates.coarse, candidates.caption, alpha, norm)
    take = (lambda a: np.take_along_axis(np.asarray(a), order, axis=1))
    coarse_rank = np.broadcast_to(np.arange(1, candidates.rows.shape[1] + 1), candidates.rows.shape)
    return Ranked(take(candidates.rows), take(candidates.itc), take(candidates.coarse), take(candidates.caption),
                  final, take(coarse_rank), float(alpha), norm, candidates.rescored, dict(candidates.timings_ms))


def extend(ranked_rows: np.ndarray, deep_rows: np.ndarray) -> np.ndarray:
    """The re-ranked top-K followed by the rest of a deeper coarse list (for R@K beyond the top-K)."""
    if deep_rows.shape[1] <= ranked_rows.shape[1]:
        return ranked_rows
    return np.concatenate([ranked_rows, deep_rows[:, ranked_rows.shape[1]:]], axis=1)
