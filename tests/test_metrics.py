import numpy as np
import pytest

from cgrs.metrics import first_hit_ranks, rank_order, recall_at_k, recall_from_scores


def test_hand_computed_example():
    ranked = [[3, 1, 2, 0], [0, 1, 2, 3], [2, 3, 0, 1], [1, 0, 3, 2]]
    relevant = [[1], [2, 3], [1], []]
    r = recall_at_k(ranked, relevant, ks=(1, 2, 3))
    # first hits: q0 at rank 1 (0-based), q1 at 2, q2 at 3, q3 has no relevant item (skipped)
    assert list(r.ranks) == [1, 2, 3, -1]
    assert r.evaluated == 3 and r.skipped == 1
    assert r.recalls == {1: 0.0, 2: pytest.approx(100 / 3), 3: pytest.approx(200 / 3)}
    assert r.as_dict() == {"R@1": 0.0, "R@2": 33.3333, "R@3": 66.6667}
    assert r.mean_recall == pytest.approx(100 / 3)


def test_oracle_against_brute_force():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(300, 120)).astype(np.float32)
    relevant = [sorted(rng.choice(120, size=rng.integers(1, 4), replace=False).tolist()) for _ in range(300)]
    ks = (1, 5, 10, 50)
    result = recall_from_scores(scores, relevant, ks, chunk=37)
    order = np.argsort(-scores, axis=1)
    for k in ks:
        brute = np.mean([len(set(order[q, :k]) & set(relevant[q])) > 0 for q in range(300)]) * 100
        assert result.recalls[k] == pytest.approx(brute)
    full = recall_from_scores(scores, relevant, ks, chunk=10_000)
    assert full.recalls == result.recalls and np.array_equal(full.ranks, result.ranks)


def test_first_hit_rank_beyond_list_is_minus_one():
    assert list(first_hit_ranks([[0, 1]], [[5]])) == [-1]
    with pytest.raises(ValueError):
        recall_at_k([[0]], [[0], [1]])


# --- tie order: the official itm_eval of GeoText-1652 (Method/re_bbox.py) and X-VLM (Retrieval.py) ---
# Both rank with ``inds = np.argsort(score)[::-1]``. numpy's default sort is not stable (its tie order
# even varies with the CPU's SIMD sort), so the oracle pins the stable reading: equal scores, higher
# index first. It is otherwise the official code, line for line.

def _official_geotext_t2i(scores_t2i, txt2img, img2building):
    ranks = np.zeros(scores_t2i.shape[0])
    for index, score in enumerate(scores_t2i):
        inds = np.argsort(score, kind="stable")[::-1].copy()
        for i in range(len(inds)):
            inds[i] = img2building[inds[i]]
        ranks[index] = np.where(inds == img2building[txt2img[index]])[0][0]
    return {k: 100.0 * len(np.where(ranks < k)[0]) / len(ranks) for k in (1, 5, 10)}


def _official_geotext_i2t(scores_i2t, txt2img, img2building):
    ranks = np.zeros(scores_i2t.shape[0])
    for index, score in enumerate(scores_i2t):
        inds = np.argsort(score, kind="stable")[::-1].copy()
        for i in range(len(inds)):
            inds[i] = img2building[txt2img[inds[i]]]
        ranks[index] = np.where(inds == img2building[index])[0][0]
    return {k: 100.0 * len(np.where(ranks < k)[0]) / len(ranks) for k in (1, 5, 10)}


def _official_xvlm(scores_i2t, scores_t2i, txt2img, img2txt):
    ranks = np.zeros(scores_i2t.shape[0])
    for index, score in enumerate(scores_i2t):
        inds = np.argsort(score, kind="stable")[::-1]
        ranks[index] = min(np.where(inds == i)[0][0] for i in img2txt[index])
    i2t = {k: 100.0 * len(np.where(ranks < k)[0]) / len(ranks) for k in (1, 5, 10)}
    ranks = np.zeros(scores_t2i.shape[0])
    for index, score in enumerate(scores_t2i):
        inds = np.argsort(score, kind="stable")[::-1]
        ranks[index] = np.where(inds == txt2img[index])[0][0]
    return i2t, {k: 100.0 * len(np.where(ranks < k)[0]) / len(ranks) for k in (1, 5, 10)}


def _tied_problem(seed: int, images: int = 60, per_image: int = 3, levels: int = 4):
    rng = np.random.default_rng(seed)
    txt2img = np.repeat(np.arange(images), per_image)
    img2txt = [list(range(i * per_image, (i + 1) * per_image)) for i in range(images)]
    img2building = rng.integers(0, images // 3, size=images)
    # few distinct values, most of them equal: ties everywhere, also across the K cut
    scores_t2i = rng.integers(0, levels, size=(len(txt2img), images)).astype(np.float16)
    scores_i2t = rng.integers(0, levels, size=(images, len(txt2img))).astype(np.float16)
    return scores_i2t, scores_t2i, txt2img, img2txt, img2building


def test_tied_scores_rank_as_the_official_geotext_code():
    for seed in range(5):
        scores_i2t, scores_t2i, txt2img, _, img2building = _tied_problem(seed)
        t2i_rel = [np.flatnonzero(img2building == img2building[txt2img[q]]).tolist() for q in range(len(txt2img))]
        i2t_rel = [np.flatnonzero(img2building[txt2img] == img2building[i]).tolist() for i in range(len(img2building))]
        want = _official_geotext_t2i(scores_t2i, txt2img, img2building)
        assert recall_from_scores(scores_t2i, t2i_rel, chunk=17).recalls == pytest.approx(want)
        assert recall_at_k(rank_order(scores_t2i), t2i_rel).recalls == pytest.approx(want)
        want = _official_geotext_i2t(scores_i2t, txt2img, img2building)
        assert recall_from_scores(scores_i2t, i2t_rel, chunk=7).recalls == pytest.approx(want)


def test_tied_scores_rank_as_the_official_xvlm_code():
    for seed in range(5):
        scores_i2t, scores_t2i, txt2img, img2txt, _ = _tied_problem(seed, levels=3)
        want_i2t, want_t2i = _official_xvlm(scores_i2t, scores_t2i, txt2img, img2txt)
        assert recall_from_scores(scores_t2i, [[int(i)] for i in txt2img]).recalls == pytest.approx(want_t2i)
        assert recall_from_scores(scores_i2t, img2txt).recalls == pytest.approx(want_i2t)


def test_the_tie_order_is_stated_and_does_not_depend_on_depth_or_candidate_order():
    assert rank_order([0.5, 0.9, 0.5, 0.1]).tolist() == [1, 2, 0, 3]          # the higher index first
    assert rank_order([np.nan, 1.0, 0.0]).tolist() == [1, 2, 0]               # NaN ranks last
    rng = np.random.default_rng(1)
    scores = rng.integers(0, 3, size=(50, 400)).astype(np.float32)
    full = rank_order(scores)
    assert np.array_equal(full, np.argsort(scores, axis=1, kind="stable")[:, ::-1])
    for k in (1, 10, 37, 399):   # a cut list is the prefix of the full order, ties at the cut included
        assert np.array_equal(rank_order(scores, k=k), full[:, :k])
    assert np.array_equal(rank_order(scores.T, axis=0, k=10), full[:, :10].T)
