"""Fusion, the ranking core: candidate lists in, fused and re-sorted rankings out, on arrays.

``s_final = a * norm(s_coarse) + (1 - a) * norm(s_caption)`` over each query's top-K candidates, where
``s_caption`` is the cosine between the query and the candidate's caption (a sentence encoder), in
[-1, 1]. The coarse score's scale depends on stage 1: a dual-encoder cosine shares the caption
cosine's scale (``none`` keeps both as they are, the paper's setting); an ITM logit does not. The
normalisation is applied per query within its candidate list, to both terms:

- ``none``: as is;
- ``minmax``: (s - min) / (max - min) -> [0, 1] (a constant list maps to 0);
- ``zscore``: (s - mean) / std (a constant list maps to 0);
- ``auto``: ``minmax`` for rescored candidates (a logit), else ``none``.

Every entry point ranks through ``rank_candidates``: ``Pipeline.rank`` (library and CLI), the HTTP
service, evaluation and the alpha sweep, calibration, ``cgrs submit``. ``Candidates`` is what model time
produces; ranking it for another alpha takes microseconds. ``Hit`` is the one definition of a search hit.

Tie order, stated once: the coarse order is the index's (equal scores: the higher gallery row first, as
the official GeoText-1652 / X-VLM evaluation ranks them); after fusion, equal final scores keep their
coarse order (a stable sort).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import numpy as np
from pydantic import BaseModel, Field

MISSING_CAPTION_SCORE = -1.0  # the caption score of a candidate without a caption (the lowest cosine)
PAPER_ALPHA = 0.3


def _minmax(s: np.ndarray) -> np.ndarray:
    lo, hi = s.min(axis=-1, keepdims=True), s.max(axis=-1, keepdims=True)
    span = hi - lo
    return np.where(span > 0, (s - lo) / np.where(span > 0, span, 1), 0)


def _zscore(s: np.ndarray) -> np.ndarray:
    mean, std = s.mean(axis=-1, keepdims=True), s.std(axis=-1, keepdims=True)
    return np.where(std > 0, (s - mean) / np.where(std > 0, std, 1), 0)


NORMALIZERS = {"none": lambda s: s, "minmax": _minmax, "zscore": _zscore}
NORMALIZATIONS = tuple(NORMALIZERS)


def resolve_normalization(normalization: str, rescored: bool) -> str:
    """``auto`` made concrete: ``minmax`` when the coarse score is a rescorer's (not a cosine), else ``none``.

    Example:
        >>> resolve_normalization("auto", rescored=True), resolve_normalization("zscore", rescored=False)
        ('minmax', 'zscore')
    """
    if normalization == "auto":
        return "minmax" if rescored else "none"
    if normalization not in NORMALIZERS:
        raise ValueError(f"unknown normalisation {normalization!r}; known: auto, {', '.join(NORMALIZERS)}")
    return normalization


def fuse(coarse: np.ndarray, caption: np.ndarray, alpha: float, normalization: str = "none") -> np.ndarray:
    """``alpha * norm(coarse) + (1 - alpha) * norm(caption)`` as float32, the inputs' shape (``auto``: as
    for cosines).

    Example:
        >>> fuse(np.array([[0.5, 0.4]]), np.array([[0.1, 0.9]]), 0.3).round(2).tolist()
        [[0.22, 0.75]]
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    norm = NORMALIZERS[resolve_normalization(normalization, rescored=False)]
    coarse, caption = np.asarray(coarse, np.float32), np.asarray(caption, np.float32)
    if coarse.shape[-1] == 0:  # no candidate (a filter nothing passes): nothing to rescale
        return coarse.copy()
    return (alpha * norm(coarse) + (1.0 - alpha) * norm(caption)).astype(np.float32)


@dataclass(frozen=True)
class FusionSettings:
    """The fusion a search uses and where its alpha came from (printed by every command)."""

    alpha: float
    normalization: str       # none | minmax | zscore | auto (resolved per candidate list)
    source: str              # "set explicitly" | "calibrated for <captioner>" | "the paper's default: <why>"
    file: str | None = None  # the calibration file, when calibrated

    def describe(self) -> str:
        """``alpha 1 (calibrated for caption transfer: captions do not change the order), coarse normalisation 'none'``."""
        inert = ": captions do not change the order" if self.alpha == 1 else ""
        return f"alpha {self.alpha:g} ({self.source}{inert}), coarse normalisation {self.normalization!r}"


class Hit(BaseModel):
    """One ranked gallery image with every score that placed it.

    Example:
        >>> hit = Hit(image_id="a.jpg", coarse_score=0.4, caption_score=None, final_score=0.1,
        ...           coarse_rank=2, final_rank=1)
        >>> hit.final_rank
        1
    """

    image_id: str
    path: Optional[str] = Field(None, description="absolute path of the indexed file (the library and CLI; never sent by the server)")
    coarse_score: float = Field(description="stage-1 (dual encoder) cosine")
    caption_score: Optional[float] = Field(description="cos(query, caption); null when the image has no caption")
    final_score: Optional[float] = Field(description="alpha * norm(coarse_input) + (1 - alpha) * norm(caption_score); "
                                                 "null beyond the re-ranked top_k (those follow in coarse order)")
    coarse_rank: int = Field(description="1-based rank in the stage-1 (or rescored) order")
    final_rank: int = Field(description="1-based rank after caption reranking")
    caption: Optional[str] = None
    rescore: Optional[float] = Field(None, description="the rescorer's score (the coarse input of fusion) when one is configured")
    lat: Optional[float] = None
    lon: Optional[float] = None
    taken_at: Optional[str] = Field(None, description="capture time, ISO 8601")
    platform: Optional[str] = None

    def as_dict(self) -> dict:
        """The hit as a JSON-ready dict (the shape of ``cgrs search --json``)."""
        return self.model_dump()


def _take(a: np.ndarray | None, index) -> np.ndarray | None:
    return None if a is None else a[index]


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
        reranked: how many leading columns fusion re-sorts (None: all); the rest keep their coarse order
            after them (hits beyond the re-ranked top-K).
    """

    rows: np.ndarray
    coarse: np.ndarray
    itc: np.ndarray
    caption: np.ndarray | None = None
    rescored: bool = False
    timings_ms: dict[str, float] = field(default_factory=dict)
    reranked: int | None = None

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def select(self, queries: Sequence[int] | slice) -> Candidates:
        """The candidates of some queries (still 2-D)."""
        return replace(self, rows=self.rows[queries], coarse=self.coarse[queries], itc=self.itc[queries],
                       caption=_take(self.caption, queries), timings_ms=dict(self.timings_ms))

    def top(self, k: int) -> Candidates:
        """The first ``k`` candidates of every query."""
        cut = (slice(None), slice(0, k))
        return replace(self, rows=self.rows[cut], coarse=self.coarse[cut], itc=self.itc[cut],
                       caption=_take(self.caption, cut), timings_ms=dict(self.timings_ms),
                       reranked=None if self.reranked is None else min(self.reranked, k))


@dataclass
class Ranked:
    """Fused rankings of a batch of queries: every array (q, K), in final order.

    ``coarse_rank`` is 1-based (the candidate's place before fusion); the final rank is the column + 1.
    ``final`` is NaN for the columns beyond the re-ranked top-K (they follow in coarse order).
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
    fusion: FusionSettings | None = None

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def hits(self, q: int, ids: Sequence[str], captions: Sequence[str | None] | None = None) -> list[Hit]:
        """Query ``q``'s ranking as hits; ``ids[row]`` names a gallery row, ``captions`` follow the final order."""
        out = []
        for j, row in enumerate(self.rows[q].tolist()):
            sem, final = float(self.caption[q, j]), float(self.final[q, j])
            out.append(Hit(image_id=ids[row], coarse_score=float(self.itc[q, j]),
                           caption_score=sem if sem > MISSING_CAPTION_SCORE else None,
                           final_score=None if np.isnan(final) else final, coarse_rank=int(self.coarse_rank[q, j]),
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
        normalization: ``auto`` | ``none`` | ``minmax`` | ``zscore``.

    Returns:
        The ``Ranked`` result, arrays in final order.

    Example:
        >>> c = Candidates(np.array([[5, 7]]), np.array([[0.5, 0.4]]), np.array([[0.5, 0.4]]), np.array([[0.1, 0.9]]))
        >>> rank_candidates(c, alpha=0.3).rows.tolist()
        [[7, 5]]
    """
    if candidates.caption is None:
        raise ValueError("rank_candidates needs caption scores (Pipeline.candidates computes them)")
    norm = resolve_normalization(normalization, candidates.rescored)
    width = candidates.rows.shape[1]
    r = width if candidates.reranked is None else min(candidates.reranked, width)
    final = np.full(candidates.rows.shape, np.nan, np.float32)
    final[:, :r] = fuse(candidates.coarse[:, :r], candidates.caption[:, :r], alpha, norm)
    tail = np.broadcast_to(np.arange(r, width), (len(candidates), width - r))
    order = np.concatenate([np.argsort(-final[:, :r], axis=-1, kind="stable"), tail], axis=1)
    take = (lambda a: np.take_along_axis(np.asarray(a), order, axis=1))
    coarse_rank = np.broadcast_to(np.arange(1, candidates.rows.shape[1] + 1), candidates.rows.shape)
    return Ranked(take(candidates.rows), take(candidates.itc), take(candidates.coarse), take(candidates.caption),
                  take(final), take(coarse_rank), float(alpha), norm, candidates.rescored, dict(candidates.timings_ms))
