"""The binned random forest (core.matching.binnedforest) against scikit-learn's exact one."""

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier
from sklearn.tree import DecisionTreeClassifier

from core.errors import InvalidInputError
from core.matching import search
from core.matching.binnedforest import (
    BinnedForestClassifier,
    Binning,
    column_bins,
    split_edges,
)
from core.matching.estimators import fbeta
from core.matching.matcher import train_matcher
from core.matching.trees import TreeEnsemble


def integer_problem(seed: int, n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """(n, 12) float32 rows of integers 0..40 (fewer distinct values than bins), labels from
    a noisy rule (~20 % positive)."""
    rng = np.random.default_rng(seed)
    X = rng.integers(0, 41, size=(n, 12)).astype(np.float32)
    score = X[:, 0] + 0.7 * X[:, 5] - 0.02 * X[:, 3] * X[:, 8] + rng.normal(0, 6, n)
    return X, (score > np.quantile(score, 0.8)).astype(np.int8)


def continuous_problem(seed: int, n: int = 24000) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 16)).astype(np.float32)
    y = (X[:, 0] + 0.8 * X[:, 7] * X[:, 2] + 0.6 * rng.normal(size=n)) > 1.2
    return X, y.astype(np.int8)


@pytest.mark.parametrize(("splits", "weight"), [(7, 1.0), (31, 4.0)])
def test_one_tree_without_randomness_is_the_exact_tree(splits: int, weight: float) -> None:
    # no bootstrap, every feature at every node: the best-first, class-weighted Gini tree
    X, y = integer_problem(splits)
    exact = DecisionTreeClassifier(max_leaf_nodes=splits + 1, class_weight={0: 1, 1: weight},
                                   random_state=0).fit(X, y)
    m = BinnedForestClassifier(1, splits, weight, None, 1, seed=0, bootstrap=False).fit(X, y)
    tree = m.estimators_[0].tree_
    assert tree.node_count == exact.tree_.node_count
    assert np.allclose(m.predict_proba(X), exact.predict_proba(X), atol=1e-9)
    # thresholds in the middle of the values' gap, as scikit-learn's
    inner = tree.children_left >= 0
    assert np.allclose(np.sort(tree.threshold[inner] % 1), 0.5)


def test_forest_fits_as_well_as_scikit_learns() -> None:
    X, y = continuous_problem(3)
    tr, va = slice(0, 18000), slice(18000, None)
    kw = {"max_leaf_nodes": 256, "class_weight": {0: 1.0, 1: 2.0}, "max_features": "sqrt"}
    exact = RandomForestClassifier(20, random_state=0, **kw).fit(X[tr], y[tr])
    binned = BinnedForestClassifier(20, 255, 2.0, "sqrt", 1, seed=0).fit(X[tr], y[tr])
    f_exact = fbeta(y[va], exact.predict_proba(X[va])[:, 1] > 0.5, 0.5)[0]
    f_binned = fbeta(y[va], binned.predict_proba(X[va])[:, 1] > 0.5, 0.5)[0]
    assert f_binned > f_exact - 0.02, (f_binned, f_exact)
    # class weight 2 draws positives twice as often into the bootstrap (scikit-learn >= 1.6)
    w = binned.estimators_[0].tree_.value[0, 0]
    expected = 2.0 * y[tr].sum() / (2.0 * y[tr].sum() + (1 - y[tr]).sum())
    assert abs(w[1] / w.sum() - expected) < 0.02


def test_trees_do_not_depend_on_slices_or_threads() -> None:
    X, y = continuous_problem(4, 6000)
    whole = BinnedForestClassifier(6, 63, 2.0, "sqrt", 1, seed=3, n_threads=2).fit(X, y)
    b = Binning.of(X, 3)
    parts = [BinnedForestClassifier(k, 63, 2.0, "sqrt", 1, seed=3, first=j).fit(X, y, b)
             for j, k in ((0, 2), (2, 5), (5, 6))]
    trees = [t for p in parts for t in p.estimators_]
    assert len(trees) == 6
    for a, t in zip(whole.estimators_, trees, strict=True):
        assert np.array_equal(a.tree_.children_left, t.tree_.children_left)
        assert np.array_equal(a.tree_.threshold, t.tree_.threshold)
        assert np.array_equal(a.tree_.value, t.tree_.value)
    other = BinnedForestClassifier(1, 63, 2.0, "sqrt", 1, seed=4).fit(X, y)
    assert not np.array_equal(other.estimators_[0].tree_.threshold,
                              whole.estimators_[0].tree_.threshold)


def test_a_cut_tree_is_the_tree_grown_that_small() -> None:
    # what the halving search's tree reuse relies on (core.matching.search)
    X, y = continuous_problem(5, 8000)
    big = BinnedForestClassifier(3, 255, 2.0, "sqrt", 1, seed=1).fit(X, y)
    small = BinnedForestClassifier(3, 40, 2.0, "sqrt", 1, seed=1).fit(X, y)
    for b, s in zip(big.estimators_, small.estimators_, strict=True):
        search.check_prefix(b)
        assert s.tree_.node_count == 81
        assert np.array_equal(search.pruned_proba(b, X, 40), search.pruned_proba(s, X, 40))


def test_stored_ensemble_predicts_what_the_forest_does() -> None:
    X, y = continuous_problem(6, 5000)
    m = BinnedForestClassifier(5, 127, 1.0, "sqrt", 1, seed=0).fit(X, y)
    te = TreeEnsemble.from_sklearn(m.estimators_, X.shape[1])
    A, B = X[:300, :10], X[:300, 10:]
    i = np.arange(300)
    got = te.predict_pairs(A, B, i, i)
    assert np.allclose(got, m.predict_proba(X[:300])[:, 1], atol=1e-6)


def test_split_edges_merge_near_equal_values() -> None:
    # L2-normalised SIFT: thousands of values 1/512 a few 1e-8 apart are one value
    rng = np.random.default_rng(0)
    v = np.concatenate([np.zeros(500), 1 / 512 + rng.uniform(0, 5e-8, 2000),
                        rng.uniform(0.1, 0.2, 300)]).astype(np.float32)
    e = split_edges(v)
    assert e[0] == pytest.approx(1 / 1024, rel=1e-3)  # between 0 and the cluster
    assert not np.any((e > 1 / 512 - 1e-6) & (e < 1 / 512 + 1e-6))  # none inside it
    assert len(split_edges(np.arange(1000, dtype=np.float32))) == 255
    assert len(split_edges(np.ones(10, np.float32))) == 0


def test_matcher_with_binned_forest() -> None:
    X, y = continuous_problem(7, 12000)
    for cfg in ({"search": "halving"}, {"search": "grid"}):
        m = train_matcher(X, y, 10, cfg | {
            "halving": {"eta": 3, "min_rows": 1000},
            "coarse": {"max_splits": [15, 63], "positive_weight": [1.0, 4.0],
                       "builder": "binned"},
            "fine": {"n_trees": [4, 8], "max_splits": [31, 127], "positive_weight": [1.0, 2.0],
                     "builder": "binned"}, "seed": 0})
        assert m.report["fine"]["max_splits"] in (31, 127)
        assert m.fine.roots.shape == (m.report["fine"]["n_trees"],)
        i = np.arange(2000)
        p = m.fine.predict_pairs(X[:2000, :10], X[:2000, 10:], i, i)
        assert fbeta(y[:2000], p > 0.5, 0.5)[0] > 0.5


def test_more_codes_for_the_scan_descriptor_columns() -> None:
    X, y = continuous_problem(8, 8000)
    nb = column_bins(16, 10, (256, 1024))
    assert nb.tolist() == [256] * 10 + [1024] * 6
    b = Binning.of(X, 0, n_bins=nb)
    assert b.codes.dtype == np.uint16
    assert b.codes.flags.f_contiguous
    assert [len(e) for e in b.edges] == [255] * 10 + [1023] * 6
    for j in (0, 12):  # code <= k iff x <= edges[k]
        assert np.array_equal(b.codes[:, j], np.searchsorted(b.edges[j], X[:, j]))
    m = BinnedForestClassifier(4, 255, 2.0, "sqrt", 1, seed=0, bins=(256, 1024),
                               dim2d=10).fit(X, y)
    assert fbeta(y, m.predict_proba(X)[:, 1] > 0.5, 0.5)[0] > 0.6
    # the scan columns' thresholds come from their 1,023 edges, most of them not among 255
    coarse = Binning.of(X, 0).edges
    fine_only = []
    for t in m.estimators_:
        inner = t.tree_.children_left >= 0
        for f, v in zip(t.tree_.feature[inner], t.tree_.threshold[inner], strict=True):
            if f >= 10:
                fine_only.append(not np.any(np.isclose(coarse[f], v, rtol=0, atol=1e-7)))
    assert len(fine_only) > 20
    assert np.mean(fine_only) > 0.5
    # (256, 256) is the default forest, bit for bit
    a = BinnedForestClassifier(2, 63, 2.0, "sqrt", 1, seed=1).fit(X, y)
    c = BinnedForestClassifier(2, 63, 2.0, "sqrt", 1, seed=1, bins=(256, 256), dim2d=10
                               ).fit(X, y)
    for t, u in zip(a.estimators_, c.estimators_, strict=True):
        assert np.array_equal(t.tree_.threshold, u.tree_.threshold)
    with pytest.raises(InvalidInputError, match="codes per feature"):
        column_bins(16, 10, (256, 70_000))


@pytest.mark.parametrize("bins", [[256], [1, 256], [256, 65_537], [256.5, 256], "many",
                                  [True, 256]])
def test_bad_bins_are_refused(bins: object) -> None:
    X, y = integer_problem(2, 500)
    with pytest.raises(InvalidInputError, match=r"fine\.bins"):
        train_matcher(X, y, 6, {"fine": {"builder": "binned", "bins": bins}})


def test_bad_builder_and_max_features_are_refused() -> None:
    X, y = integer_problem(1, 500)
    with pytest.raises(InvalidInputError, match=r"fine\.builder"):
        train_matcher(X, y, 6, {"fine": {"builder": "fast"}})
    with pytest.raises(InvalidInputError, match="max_features"):
        BinnedForestClassifier(1, 7, 1.0, "cube", 1, seed=0).fit(X, y)
