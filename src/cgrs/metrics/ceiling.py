"""The ceiling that duplicate captions put on the ``strict`` protocol.

Under ``strict`` only the query's own image counts, but when m gallery images carry the same
(normalised) caption, the query text cannot tell them apart: the best any system can do is rank
those m images first in some order, which finds the own image within the top K with probability
min(1, K / m). The ceiling is that probability averaged over the queries (percent), text-to-image.

Image-to-text, an image is found at K when one of its own caption copies is among the first K
texts; identical texts score the same, so the best a system can do is to put first the group of
copies of the own caption that is rarest: with m copies of which o are the image's own, the chance
that one of the first K of them (random order) is its own is 1 - C(m - o, K) / C(m, K).
"""

from __future__ import annotations

from collections import defaultdict
from math import comb
from typing import Sequence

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


def strict_ceiling(dataset: Dataset, ks: Sequence[int] = DEFAULT_KS, direction: str = "t2i") -> dict[int, float]:
    """Best reachable Recall@K (percent) under ``strict`` given duplicate captions: K -> percent.

    ``direction`` is ``t2i`` (text-to-image, the default) or ``i2t``.
    """
    groups = _caption_groups(dataset)
    gallery = set(dataset.image_index)
    if direction == "t2i":
        images_of = {text: {dataset.queries[q].source_image for q in qs} & gallery for text, qs in groups.items()}
        sizes = [len(images_of[normalize_sentence(query.text)]) for query in dataset.queries
                 if query.source_image in gallery]
        if not sizes:
            return {int(k): 0.0 for k in ks}
        return {int(k): 100.0 * sum(min(1.0, k / m) for m in sizes) / len(sizes) for k in ks}
    if direction == "i2t":
        own: dict[str, list[str]] = defaultdict(list)
        for query in dataset.queries:
            own[query.source_image].append(normalize_sentence(query.text))
        copies = {text: len(qs) for text, qs in groups.items()}
        images = [image.image_id for image in dataset.images if own.get(image.image_id)]
        if not images:
            return {int(k): 0.0 for k in ks}
        out = {}
        for k in ks:
            total = 0.0
            for image_id in images:
                texts = own[image_id]
                best = 0.0
                for text in set(texts):
                    m, o = copies[text], texts.count(text)
                    best = max(best, 1.0 if k >= m - o + 1 else 1.0 - comb(m - o, k) / comb(m, k))
                total += best
            out[int(k)] = 100.0 * total / len(images)
        return out
    raise ValueError(f"direction must be 't2i' or 'i2t', got {direction!r}")
