"""The strict-protocol maximum that duplicate captions leave: hand-computed cases and a brute-force oracle."""

from itertools import permutations
from pathlib import Path

import numpy as np
import pytest

from cgrs.data import Dataset, GalleryImage, Query
from cgrs.data.readers import normalize_sentence
from cgrs.metrics import recall_at_k
from cgrs.metrics.ceiling import ceiling_shares, strict_ceiling


def _build(captions: dict[str, list[str]]) -> Dataset:
    images = [GalleryImage(i, Path(f"/nonexistent/{i}.jpg")) for i in captions]
    queries = [Query(f"{i}#{j}", text, i) for i in captions for j, text in enumerate(captions[i])]
    strict = [frozenset([q.source_image]) for q in queries]
    return Dataset("hand", images, queries, {"strict": strict}, "strict")


def _dataset() -> Dataset:
    return _build({
        "a": ["a red roof", "Many trees."],
        "b": ["A red roof .", "a pond"],
        "c": ["many trees", "a pond", "a red roof"],
        "d": ["a lone house"],
    })


def test_the_issue_example_is_a_maximum_not_an_expectation():
    # A: [s, s, s, a1, a2], B: [s, b1..b4]. Ranking A first for s finds 3 of the 4 s-queries: (3 + 6) / 10.
    data = _build({"A": ["s", "s", "s", "a1", "a2"], "B": ["s", "b1", "b2", "b3", "b4"]})
    assert strict_ceiling(data, ks=(1, 2)) == {1: pytest.approx(90.0), 2: pytest.approx(100.0)}
    shares = ceiling_shares(data, 1)
    assert list(shares[[0, 1, 2, 5]]) == [1.0, 1.0, 1.0, 0.0]   # A's s-queries found, B's not


def test_text_to_image_maximum_by_hand():
    # every duplicated sentence has one copy per image: the K largest counts are min(K, m) ones.
    ceiling = strict_ceiling(_dataset(), ks=(1, 2, 3))
    assert ceiling[1] == pytest.approx(100 * (1 + 1 + 1 + 1) / 8)   # 50.0
    assert ceiling[2] == pytest.approx(100 * (2 + 2 + 2 + 1) / 8)   # 87.5
    assert ceiling[3] == pytest.approx(100.0)


def test_image_to_text_maximum_by_hand():
    # query numbers: a#0 red(0) a#1 trees(1) b#0 red(2) b#1 pond(3) c#0 trees(4) c#1 pond(5) c#2 red(6) d#0(7).
    # Ties rank the higher query number first: red = [6 c, 2 b, 0 a], trees = [4 c, 1 a], pond = [5 c, 3 b].
    # c and d are first in a group (found at K=1); a and b at best second (found at K=2).
    ceiling = strict_ceiling(_dataset(), ks=(1, 2), direction="i2t")
    assert ceiling == {1: pytest.approx(50.0), 2: pytest.approx(100.0)}


def test_ceiling_needs_source_images():
    data = _dataset()
    data.queries[0] = Query("x", "a red roof", None)
    with pytest.raises(ValueError, match="source image"):
        strict_ceiling(data)
    with pytest.raises(ValueError, match="direction"):
        strict_ceiling(_dataset(), direction="sideways")


def _random_dataset(rng: np.random.Generator) -> Dataset:
    sentences = ["s0", "s1", "s2", "s3"]
    captions = {f"i{i}": [str(rng.choice(sentences)) for _ in range(int(rng.integers(1, 5)))] for i in range(4)}
    return _build(captions)


def _brute_t2i(data: Dataset, ks) -> dict[int, float]:
    """Best over every system: a system gives each distinct sentence one ranking of the gallery."""
    relevant = data.relevant_indices("strict")
    by_sentence: dict[str, list[int]] = {}
    for q, query in enumerate(data.queries):
        by_sentence.setdefault(normalize_sentence(query.text), []).append(q)
    out = {}
    for k in ks:
        hits = 0
        for qs in by_sentence.values():
            hits += max(sum(relevant[q][0] in order[:k] for q in qs)
                        for order in permutations(range(len(data.images))))
        out[k] = 100 * hits / len(data.queries)
    return out


def _brute_i2t(data: Dataset, ks) -> dict[int, float]:
    """Best over every system: equal texts score equally, so a system orders the distinct sentences;
    inside a sentence the copies follow the metric's tie order (higher query number first)."""
    groups: dict[str, list[int]] = {}
    for q, query in enumerate(data.queries):
        groups.setdefault(normalize_sentence(query.text), []).append(q)
    blocks = [sorted(qs, reverse=True) for qs in groups.values()]
    relevant = data.image_to_text_relevance("strict")
    out = {}
    for k in ks:
        found = 0
        for image in range(len(data.images)):
            best = max(recall_at_k([[q for b in order for q in b]], [relevant[image]], (k,)).recalls[k]
                       for order in permutations(blocks))
            found += best / 100
        out[k] = 100 * found / len(data.images)
    return out


def test_maximum_equals_a_brute_force_search_over_systems():
    rng = np.random.default_rng(3)
    for _ in range(12):
        data = _random_dataset(rng)
        ks = (1, 2, 3)
        assert strict_ceiling(data, ks) == pytest.approx(_brute_t2i(data, ks))
        assert strict_ceiling(data, ks, direction="i2t") == pytest.approx(_brute_i2t(data, ks))
        for k in ks:   # the per-query shares add up to the maximum
            assert 100 * np.nanmean(ceiling_shares(data, k)) == pytest.approx(strict_ceiling(data, (k,))[k])


def test_ucm_val_maximum(ucm_dir):
    from cgrs.data import read_captions_jsonl

    data = read_captions_jsonl(ucm_dir, split="val")
    ceiling = strict_ceiling(data)
    assert round(ceiling[1], 2) == 40.0 and round(ceiling[5], 2) == 89.81 and ceiling[10] == 100.0
