"""The Descriptor-Matcher on generated data with known ground truth."""

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier

from core.errors import InvalidInputError
from core.matching.matcher import train_matcher, two_way_best
from core.matching.trees import TreeEnsemble

pytestmark = pytest.mark.slow  # trains a matcher for its fixture: ~6 s

SMALL = {"grid_max_samples": 6000, "coarse": {"max_splits": [63, 255], "positive_weight": [1, 4]},
         "fine": {"n_trees": [20], "max_splits": [1023], "positive_weight": [1.0]}}


def generated(seed: int = 0, n3: int = 200, n_pos: int = 3000):
    """3D keypoints with random descriptors; 2D descriptors a noisy function of them."""
    rng = np.random.default_rng(seed)
    c3 = rng.random((n3, 32)).astype(np.float32)
    W = rng.normal(size=(32, 128)).astype(np.float32)

    def d2(j):
        return np.abs(c3[j] @ W + 0.3 * rng.normal(size=(len(j), 128))).astype(np.float32)

    j = rng.integers(0, n3, n_pos)
    A = d2(j)
    jn = rng.integers(0, n3, 4 * n_pos)
    ok = jn != j[np.arange(4 * n_pos) % n_pos]
    X = np.vstack([np.hstack([A, c3[j]]),
                   np.hstack([A[np.arange(4 * n_pos) % n_pos][ok], c3[jn[ok]]])])
    y = np.r_[np.ones(n_pos), np.zeros(ok.sum())]
    return X, y, c3, d2, rng


@pytest.fixture(scope="module")
def trained():
    X, y, c3, d2, rng = generated()
    return train_matcher(X, y, 128, SMALL), c3, d2, rng


def test_matcher_separates_true_from_false_pairs(trained):
    m, c3, d2, rng = trained
    jq = rng.integers(0, len(c3), 60)
    Aq = d2(jq)
    sc = m.match_all(Aq, c3)
    i2, i3, p, n_coarse = sc.i2, sc.i3, sc.p, sc.num_scored
    assert n_coarse < 0.2 * 60 * len(c3), "coarse stage must prune most of the product"
    k = two_way_best(i2, i3, p)
    assert len(k) >= 30
    assert np.mean(i3[k] == jq[i2[k]]) > 0.9


def test_product_traversal_equals_brute_force(trained):
    m, c3, d2, rng = trained
    Aq = d2(rng.integers(0, len(c3), 40))
    i2, i3 = m.coarse.product_positive(Aq, c3)
    XX = np.hstack([np.repeat(Aq, len(c3), 0), np.tile(c3, (40, 1))])
    brute = np.flatnonzero(m.coarse.predict_proba(XX) > 0.5)
    got = np.sort(i2 * len(c3) + i3)
    assert np.array_equal(got, brute)


def test_array_forest_equals_sklearn():
    X, y, *_ = generated(1, n_pos=800)
    rf = RandomForestClassifier(n_estimators=7, max_leaf_nodes=200, random_state=0).fit(X, y)
    te = TreeEnsemble.from_sklearn(rf.estimators_, X.shape[1])
    assert np.allclose(te.predict_proba(X[:2000]), rf.predict_proba(X[:2000])[:, 1], atol=1e-5)
    back = TreeEnsemble.from_arrays(te.arrays("f"), "f")
    assert np.array_equal(back.predict_proba(X[:100]), te.predict_proba(X[:100]))


def test_forest_early_exit_is_exact_above_the_cut():
    X, y, *_ = generated(2, n_pos=800)
    rf = RandomForestClassifier(n_estimators=25, max_leaf_nodes=300, random_state=0).fit(X, y)
    te = TreeEnsemble.from_sklearn(rf.estimators_, X.shape[1])
    A, B = X[:, :128], X[:, 128:]
    rng = np.random.default_rng(0)
    ia, ib = rng.integers(0, len(X), 5000), rng.integers(0, len(X), 5000)
    ia[:1000] = ib[:1000]  # true rows: many above the cut
    exact = te.predict_pairs(A, B, ia, ib)
    for cut in (0.3, 0.5, 0.8):
        got = te.predict_pairs(A, B, ia, ib, cut=cut)
        above = exact > cut + 1e-6
        assert 50 < above.sum() < len(exact)
        assert np.allclose(got[above], exact[above], atol=1e-6)
        assert np.all(got[~above] <= cut + 1e-6)
        assert np.all(got[~above] >= exact[~above] - 1e-6)


def test_two_way_best_is_mutual():
    i2 = np.array([0, 0, 1, 1, 2])
    i3 = np.array([5, 6, 5, 7, 7])
    p = np.array([0.9, 0.8, 0.95, 0.6, 0.7])
    keep = two_way_best(i2, i3, p)
    # (1,5) is best for 2D 1 and 3D 5; (0,5) loses 3D 5; (2,7) is best for both
    assert sorted(zip(i2[keep].tolist(), i3[keep].tolist(), strict=True)) == [(1, 5), (2, 7)]


def test_train_rejects_one_class():
    with pytest.raises(InvalidInputError):
        train_matcher(np.zeros((10, 160), np.float32), np.ones(10), 128, SMALL)


def test_paper_mode_match_all_equals_brute_force(trained):
    m, c3, d2, rng = trained
    Aq = d2(rng.integers(0, len(c3), 30))
    sc = m.match_all(Aq, c3)
    i2, i3, p = sc.i2, sc.i3, sc.p
    XX = np.hstack([np.repeat(Aq, len(c3), 0), np.tile(c3, (30, 1))])
    coarse = m.coarse.predict_proba(XX) > 0.5
    fine = m.fine.predict_proba(XX)
    brute = np.flatnonzero(coarse & (fine > 0.5))
    assert np.array_equal(np.sort(i2 * len(c3) + i3), brute)
    order = np.argsort(i2 * len(c3) + i3)
    assert np.allclose(p[order], fine[brute])
