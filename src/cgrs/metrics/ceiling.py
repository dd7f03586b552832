"""The maximum that duplicate captions leave reachable under the ``strict`` protocol.

Under ``strict`` only the query's own image counts, but a query text cannot tell apart the images
whose captions hold the same (normalised) sentence: every query with that sentence gets the same
ranking. The best system therefore ranks, for each distinct sentence, the images with the most
copies of it first, and the maximum achievable Recall@K is

    sum over sentences of (the K largest per-image copy counts) / number of queries.

Example: image A with captions [s, s, s, a1, a2] and B with [s, b1, b2, b3, b4]: ranking A first
for ``s`` finds 3 of its 4 queries at K = 1, so R@1 <= (3 + 6) / 10 = 90 (an expectation under a
random order of A and B would say 80, which a system can beat: it is not a bound).

Image-to-text, an image is found at K when one of its own caption copies is among the first K
texts. Identical texts score the same, and equal scores rank the higher query number first (the
stated tie order of ``cgrs.metrics``), so the best a system can do for an image is to put first the
group of copies of one of its own sentences, and within that group the copies come in descending
query number: the image is found at K when, for some own sentence, fewer than K copies of other
images come after its last own copy in query order.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from typing import Sequence

import numpy as np

from ..data.dataset import Dataset
from ..data.readers import normalize_sentence
from . import DEFAULT_KS


def _caption_groups(dataset: Dataset) -> dict[str, list[int]]:
    """Normalised caption -> the query numbers carrying it (queries need ``source_image``)."""
    groups: dict[str, list[int]] = defaultdict(list)
    for q, query in enumerate(dataset.queries):
        if query.source_image is None:
            raise ValueError(f"dataset {dataset.name!r}: query {query.query_id!r} has no source image; "
                             "the strict ceiling needs the image each caption was written for")
        groups[normalize_sentence(query.text)].append(q)
    return groups


def ceiling_shares(dataset: Dataset, k: int) -> np.ndarray:
    """Each query's share of the maximum strict text-to-image hits at K (NaN: own image not in the gallery).

    For a sentence, images with more copies than the K-th largest count are found for sure (1.0);
    the images tied at the K-th count share the places left evenly (the mean over the best systems).
    The shares of a sentence's queries sum to its K largest copy counts, so the mean over queries is
    ``strict_ceiling(dataset, (k,))[k] / 100``; per-class means of the shares are therefore exact too.

    Example:
        >>> ceiling_shares(dataset, 1).mean() * 100   # the maximum achievable R@1
    """
    gallery = set(dataset.image_index)
    share = np.full(len(dataset.queries), np.nan)
    for qs in _caption_groups(dataset).values():
        sources = [dataset.queries[q].source_image for q in qs]
        counts = Counter(s for s in sources if s in gallery)
        if not counts:
            continue
        ordered = sorted(counts.values(), reverse=True)
        if k >= len(ordered):
            image_share = {image: 1.0 for image in counts}
        else:
            cut = ordered[k - 1]
            above = sum(1 for c in ordered if c > cut)
            tied = sum(1 for c in ordered if c == cut)
            image_share = {image: 1.0 if c > cut else (k - above) / tied if c == cut else 0.0
                           for image, c in counts.items()}
        for q, source in zip(qs, sources):
            if source in gallery:
                share[q] = image_share[source]
    return share


def _t2i_maximum(dataset: Dataset, ks: Sequence[int]) -> dict[int, float]:
    """The mean of ``ceiling_shares`` over the queries whose own image is in the gallery (0 when none is)."""
    shares = {int(k): ceiling_shares(dataset, int(k)) for k in ks}
    return {k: 100.0 * float(np.nansum(s)) / max(1, int((~np.isnan(s)).sum())) for k, s in shares.items()}


def _i2t_maximum(dataset: Dataset, ks: Sequence[int]) -> dict[int, float]:
    groups = _caption_groups(dataset)
    # best[image]: fewest other-image copies ranked before the image's first own copy, over its sentences
    best: dict[str, int] = {}
    for qs in groups.values():
        seen: set[str] = set()
        for position, q in enumerate(sorted(qs, reverse=True)):   # the tie order: higher query number first
            source = dataset.queries[q].source_image
            if source not in seen:                                   # the image's first own copy here
                seen.add(source)
                best[source] = min(best.get(source, position), position)
    images = [image.image_id for image in dataset.images if image.image_id in best]
    if not images:
        return {int(k): 0.0 for k in ks}
    return {int(k): 100.0 * sum(best[i] < k for i in images) / len(images) for k in ks}


def strict_ceiling(dataset: Dataset, ks: Sequence[int] = DEFAULT_KS, direction: str = "t2i") -> dict[int, float]:
    """Maximum achievable Recall@K (percent) under ``strict`` given duplicate captions: K -> percent.

    Args:
        dataset: a dataset whose queries carry ``source_image`` (a captions JSONL does).
        ks: the K of Recall@K.
        direction: ``t2i`` (text-to-image, the default) or ``i2t``.

    Returns:
        ``{K: percent}``, the best any system can score (see the module docstring).

    Example:
        >>> strict_ceiling(read_captions_jsonl(folder, split="val"))   # UCM val: {1: 40.0, 5: 89.81, 10: 100.0}
    """
    if direction == "t2i":
        return _t2i_maximum(dataset, ks)
    if direction == "i2t":
        return _i2t_maximum(dataset, ks)
    raise ValueError(f"direction must be 't2i' or 'i2t', got {direction!r}")
