"""Score fusion over the top-K candidates: ``s_final = a * norm(s_coarse) + (1 - a) * s_sem``.

``s_sem`` is the cosine between the query and each candidate's caption (sentence encoder), in
[-1, 1]. The coarse score's scale depends on stage 1: a dual-encoder cosine is on the same scale
(``none`` keeps it as it is, the paper's setting), an ITM logit is not. The normalisation is
applied per query, within its candidate list, and named in every report:

- ``none``: as is;
- ``minmax``: (s - min) / (max - min) -> [0, 1] (a constant list maps to 0);
- ``zscore``: (s - mean) / std (a constant list maps to 0).

With ``minmax``/``zscore`` the caption cosine is normalised the same way, so both terms share a scale.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..registry import Registry

Normalizer = Callable[[np.ndarray], np.ndarray]
NORMALIZERS: Registry[Normalizer] = Registry("score normalisation")


@NORMALIZERS.register("none", "scores as they are (cosines on the same scale as the caption cosine)")
def _none() -> Normalizer:
    return lambda s: np.asarray(s, dtype=np.float32)


@NORMALIZERS.register("minmax", "per-query min-max to [0, 1] within the candidate list")
def _minmax() -> Normalizer:
    def apply(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float32)
        lo, hi = s.min(axis=-1, keepdims=True), s.max(axis=-1, keepdims=True)
        span = hi - lo
        return np.where(span > 0, (s - lo) / np.where(span > 0, span, 1), 0).astype(np.float32)
    return apply


@NORMALIZERS.register("zscore", "per-query z-score within the candidate list")
def _zscore() -> Normalizer:
    def apply(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float32)
        mean, std = s.mean(axis=-1, keepdims=True), s.std(axis=-1, keepdims=True)
        return np.where(std > 0, (s - mean) / np.where(std > 0, std, 1), 0).astype(np.float32)
    return apply


def resolve_normalization(normalization: str, rescored: bool) -> str:
    """``auto`` made concrete: ``minmax`` when the coarse score is a rescorer's (not a cosine), else ``none``.

    Example:
        >>> resolve_normalization("auto", rescored=True), resolve_normalization("zscore", rescored=False)
        ('minmax', 'zscore')

    Names other than ``auto`` pass through; ``NORMALIZERS`` rejects an unknown one when fusing.
    """
    if normalization == "auto":
        return "minmax" if rescored else "none"
    return normalization


def fuse(coarse: np.ndarray, semantic: np.ndarray, alpha: float, normalization: str = "none") -> np.ndarray:
    """Fused scores, same shape as the inputs (queries x candidates, or one candidate list).

    Args:
        coarse: coarse scores (ITC cosines or rescorer scores).
        semantic: caption cosines of the same candidates.
        alpha: weight of the coarse score, in [0, 1].
        normalization: ``none`` | ``minmax`` | ``zscore`` (``auto`` is resolved as for cosines: ``none``).

    Returns:
        ``alpha * norm(coarse) + (1 - alpha) * norm(semantic)`` as float32.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    normalization = resolve_normalization(normalization, rescored=False)
    norm = NORMALIZERS.create(normalization)
    sem = np.asarray(semantic, dtype=np.float32)
    if normalization != "none":
        sem = norm(sem)
    return (alpha * norm(coarse) + (1.0 - alpha) * sem).astype(np.float32)


def fused_order(coarse: np.ndarray, semantic: np.ndarray, alpha: float,
                normalization: str = "none") -> tuple[np.ndarray, np.ndarray]:
    """(order, fused scores in that order) of each candidate list, best first; equal fused scores keep
    the coarse order (stable sort). The one place a fused ranking is sorted."""
    final = fuse(np.atleast_2d(coarse), np.atleast_2d(semantic), alpha, normalization)
    order = np.argsort(-final, axis=-1, kind="stable")
    return order, np.take_along_axis(final, order, axis=-1)


def rerank(candidates: np.ndarray, coarse: np.ndarray, semantic: np.ndarray, alpha: float,
           normalization: str = "none") -> tuple[np.ndarray, np.ndarray]:
    """Re-sort each query's candidate list by the fused score (stable: ties keep the coarse order).

    Returns (reordered candidates, their fused scores).

    Example:
        >>> import numpy as np
        >>> rerank(np.array([[7, 8]]), np.array([[0.9, 0.1]]), np.array([[0.0, 1.0]]), alpha=0.3)[0].tolist()
        [[8, 7]]
    """
    order, final = fused_order(coarse, semantic, alpha, normalization)
    return np.take_along_axis(np.atleast_2d(candidates), order, axis=-1), final
