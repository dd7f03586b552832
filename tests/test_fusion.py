import numpy as np
import pytest

from cgrs.fusion import NORMALIZERS, Candidates, fuse, rank_candidates


def _rank(rows, coarse, caption, alpha, normalization="none"):
    rows = np.asarray(rows)
    ranked = rank_candidates(Candidates(rows, np.asarray(coarse), np.asarray(coarse), np.asarray(caption)), alpha,
                             normalization)
    return ranked.rows, ranked.final


def test_paper_fusion_without_normalisation():
    coarse = np.array([[0.5, 0.4, 0.3]])
    sem = np.array([[0.1, 0.2, 0.9]])
    final = fuse(coarse, sem, 0.3)
    assert np.allclose(final, 0.3 * coarse + 0.7 * sem)
    rows, scores = _rank([[7, 8, 9]], coarse, sem, 0.3)
    assert rows.tolist() == [[9, 8, 7]] and np.all(np.diff(scores) <= 0)


def test_normalisations_within_each_candidate_list():
    s = np.array([[2.0, 4.0, 6.0], [1.0, 1.0, 1.0]])
    assert np.allclose(NORMALIZERS["minmax"](s), [[0, 0.5, 1], [0, 0, 0]])
    z = NORMALIZERS["zscore"](s)
    assert np.allclose(z[0], (s[0] - 4) / np.std(s[0])) and np.allclose(z[1], 0)
    # ITM logits fused with min-max land both terms on [0, 1]
    final = fuse(np.array([[10.0, -3.0]]), np.array([[0.2, 0.6]]), 0.5, "minmax")
    assert np.allclose(final, [[0.5 * 1 + 0.5 * 0, 0.5 * 0 + 0.5 * 1]])


def test_alpha_bounds_ties_and_unknown_normalisation():
    with pytest.raises(ValueError, match="alpha"):
        fuse(np.zeros((1, 2)), np.zeros((1, 2)), 1.5)
    rows, _ = _rank([[1, 2, 3]], np.zeros((1, 3)), np.zeros((1, 3)), 0.3)
    assert rows.tolist() == [[1, 2, 3]]  # ties keep the coarse order
    with pytest.raises(ValueError, match="l2"):
        fuse(np.zeros((1, 2)), np.zeros((1, 2)), 0.3, "l2")
    # alpha = 1 is the coarse ranking, alpha = 0 the caption ranking
    coarse, sem = np.array([[0.9, 0.1]]), np.array([[0.0, 1.0]])
    assert _rank([[0, 1]], coarse, sem, 1.0)[0].tolist() == [[0, 1]]
    assert _rank([[0, 1]], coarse, sem, 0.0)[0].tolist() == [[1, 0]]


def test_only_the_reranked_columns_are_fused_the_rest_follow_in_coarse_order():
    rows = np.array([[10, 11, 12, 13]])
    coarse = np.array([[0.9, 0.8, 0.7, 0.6]])
    caption = np.array([[0.0, 1.0, -1.0, -1.0]])
    cand = Candidates(rows, coarse, coarse, caption, reranked=2)
    ranked = rank_candidates(cand, 0.0, "none")
    assert ranked.rows.tolist() == [[11, 10, 12, 13]]
    assert np.isnan(ranked.final[0, 2:]).all() and ranked.coarse_rank.tolist() == [[2, 1, 3, 4]]
    hits = ranked.hits(0, {r: f"i{r}" for r in range(10, 14)})
    assert [h.final_score is None for h in hits] == [False, False, True, True]


@pytest.mark.parametrize("normalization", ["auto", "none", "minmax", "zscore"])
def test_a_filter_that_leaves_no_candidate_ranks_to_an_empty_list(normalization):
    import warnings

    empty = np.zeros((2, 0), np.float32)
    candidates = Candidates(np.zeros((2, 0), np.int64), empty, empty, empty, rescored=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no mean-of-empty warning either
        ranked = rank_candidates(candidates, 0.3, normalization)
    assert ranked.rows.shape == ranked.final.shape == (2, 0)
