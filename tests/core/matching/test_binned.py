"""The binned coarse tree (core.matching.binned) against scikit-learn's exact tree."""

from typing import Any

import numpy as np
import pytest
from sklearn.tree import DecisionTreeClassifier

from core.errors import InvalidInputError
from core.matching.binned import BinnedTreeClassifier, bin_codes, bin_edges
from core.matching.matcher import train_matcher
from core.matching.trees import TreeEnsemble


def integer_problem(seed: int, n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """(n, 12) float32 rows of integers 0..40 (fewer distinct values than bins, so binning
    loses nothing), labels from a noisy rule (~20 % positive)."""
    rng = np.random.default_rng(seed)
    X = rng.integers(0, 41, size=(n, 12)).astype(np.float32)
    score = X[:, 0] + 0.7 * X[:, 5] - 0.02 * X[:, 3] * X[:, 8] + rng.normal(0, 6, n)
    return X, (score > np.quantile(score, 0.8)).astype(np.int8)


@pytest.mark.parametrize(("splits", "weight"), [(7, 1.0), (31, 4.0), (31, 16.0)])
def test_on_few_distinct_values_it_is_the_exact_tree(splits: int, weight: float) -> None:
    # same best-first order, same (weighted Gini) gains: the same partition of the rows
    X, y = integer_problem(splits)
    exact = DecisionTreeClassifier(max_leaf_nodes=splits + 1, class_weight={0: 1, 1: weight},
                                   random_state=0).fit(X, y)
    binned = BinnedTreeClassifier(splits, weight, seed=0).fit(X, y)
    assert binned.tree_ is not None
    assert binned.tree_.node_count == exact.tree_.node_count
    assert np.allclose(binned.predict_proba(X), exact.predict_proba(X), atol=1e-9)
    fresh, _ = integer_problem(splits + 100)
    assert np.array_equal(binned.predict(fresh), exact.predict(fresh))


def test_deeper_trees_differ_only_where_gains_tie() -> None:
    # in small deep nodes of integer data several splits have equal gains, which the two
    # builders break differently (scikit-learn draws the feature order): a few rows only
    X, y = integer_problem(127)
    exact = DecisionTreeClassifier(max_leaf_nodes=128, class_weight={0: 1, 1: 16.0},
                                   random_state=0).fit(X, y)
    binned = BinnedTreeClassifier(127, 16.0, seed=0).fit(X, y)
    differ = np.abs(binned.predict_proba(X)[:, 1] - exact.predict_proba(X)[:, 1]) > 1e-9
    assert differ.mean() < 0.02


def test_continuous_features_fit_as_well_as_the_exact_tree() -> None:
    rng = np.random.default_rng(5)
    X = rng.normal(size=(20000, 16)).astype(np.float32)
    y = ((X[:, 0] + 0.8 * X[:, 7] * X[:, 2] + 0.3 * rng.normal(size=len(X))) > 1.0)
    y = y.astype(np.int8)
    tr, va = slice(0, 15000), slice(15000, None)
    exact = DecisionTreeClassifier(max_leaf_nodes=64, class_weight={0: 1, 1: 4.0},
                                   random_state=0).fit(X[tr], y[tr])
    binned = BinnedTreeClassifier(63, 4.0, seed=0).fit(X[tr], y[tr])
    acc_exact = np.mean(exact.predict(X[va]) == y[va])
    acc_binned = np.mean(binned.predict(X[va]) == y[va])
    assert acc_binned > acc_exact - 0.01, (acc_binned, acc_exact)


def test_stored_tree_predicts_what_the_classifier_does_and_threads_do_not_matter() -> None:
    rng = np.random.default_rng(2)
    X = rng.normal(size=(8000, 10)).astype(np.float32)
    y = (X[:, 1] - X[:, 4] > 0.8).astype(np.int8)
    one = BinnedTreeClassifier(255, 2.0, seed=3, n_threads=1).fit(X, y)
    many = BinnedTreeClassifier(255, 2.0, seed=3).fit(X, y)
    assert one.tree_ is not None
    assert many.tree_ is not None
    for field in ("children_left", "children_right", "feature", "threshold", "value"):
        assert np.array_equal(getattr(one.tree_, field), getattr(many.tree_, field))
    te = TreeEnsemble.from_sklearn([one], X.shape[1])
    te.validate()
    new = rng.normal(size=(3000, 10)).astype(np.float32)
    assert np.allclose(te.predict_proba(new), one.predict_proba(new)[:, 1], atol=1e-6)
    # the product traversal reads the same thresholds
    i2, i3 = te.product_positive(new[:40, :4], new[:50, 4:])
    full = np.concatenate([np.repeat(new[:40, :4], 50, axis=0),
                           np.tile(new[:50, 4:], (40, 1))], axis=1)
    expect = np.flatnonzero(one.predict_proba(full)[:, 1] > 0.5)
    assert np.array_equal(np.sort(i2 * 50 + i3), expect)


def test_cut_binned_tree_equals_one_fitted_that_small() -> None:
    rng = np.random.default_rng(7)
    X = rng.normal(size=(6000, 12)).astype(np.float32)
    y = ((X[:, 0] + 0.8 * X[:, 3] * X[:, 9] + 0.4 * rng.normal(size=len(X))) > 0.9)
    y = y.astype(np.int8)
    big = BinnedTreeClassifier(255, 4.0, seed=1).fit(X, y)
    order = big.split_order()
    assert len(order) == 255
    assert len(set(order.tolist())) == 255
    new = rng.normal(size=(2000, 12)).astype(np.float32)
    for splits in (3, 40, 200, 255):
        small = BinnedTreeClassifier(splits, 4.0, seed=1).fit(X, y)
        assert np.allclose(big.pruned_proba(new, splits), small.predict_proba(new)[:, 1],
                           atol=1e-12)


def test_codes_are_ordered_by_the_edges() -> None:
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(size=(5000, 2)), np.zeros((5000, 1))], axis=1)
    X = X.astype(np.float32)
    edges = bin_edges(X, rng)
    assert len(edges[0]) <= 254
    assert len(edges[2]) <= 1
    codes = bin_codes(X, edges)
    for f in range(2):
        k = 100
        assert np.array_equal(codes[:, f] <= k, X[:, f] <= edges[f][k])


def test_matcher_with_the_binned_coarse_tree() -> None:
    rng = np.random.default_rng(4)
    X = rng.normal(size=(9000, 24)).astype(np.float32)
    y = ((X[:, 0] + 0.8 * X[:, 13] * X[:, 2] + 0.1 * rng.normal(size=len(X))) > 1.2)
    y = y.astype(np.int8)
    cfg: dict[str, Any] = {
        "grid_max_samples": 6000, "fit_max_samples": 9000, "search": "halving",
        "halving": {"eta": 3, "min_rows": 500}, "n_jobs": 2,
        "coarse": {"max_splits": [7, 31], "positive_weight": [1.0, 4.0], "builder": "binned"},
        "fine": {"n_trees": [4], "max_splits": [63], "positive_weight": [1.0]}}
    m = train_matcher(X, y, 12, cfg)
    assert m.report["coarse"]["max_splits"] in (7, 31)
    assert {r["rung"] for r in m.report["coarse_grid"]} == {0, 1}
    p = m.coarse.predict_proba(X)
    assert np.mean((p > 0.5)[y == 1]) > 0.3  # a recall-oriented filter that passes positives
    grid = train_matcher(X, y, 12, cfg | {"search": "grid"})
    assert grid.report["coarse"]["max_splits"] in (7, 31)
    with pytest.raises(InvalidInputError, match="builder"):
        train_matcher(X, y, 12, cfg | {"coarse": cfg["coarse"] | {"builder": "lightgbm"}})
