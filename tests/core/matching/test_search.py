"""The matcher's successive-halving search (core.matching.search) on small generated sets."""

from typing import Any

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier
from sklearn.tree import DecisionTreeClassifier

from core.build.presets import build_config
from core.errors import InvalidInputError
from core.matching import search
from core.matching.matcher import train_matcher

GRID: dict[str, Any] = {
    "grid_max_samples": 6000, "fit_max_samples": 6000,
    "coarse": {"max_splits": [7, 31, 127], "positive_weight": [1.0, 4.0, 16.0]},
    "fine": {"n_trees": [4, 8], "max_splits": [15, 63], "positive_weight": [1.0, 2.0]},
    "halving": {"eta": 3, "min_rows": 500}, "n_jobs": 2,
}


def problem(seed: int = 0, n: int = 12000, noise: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """(n, 24) float32 rows, labels from two features and an interaction (~15 % positive)."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 24)).astype(np.float32)
    y = (X[:, 0] + 0.8 * X[:, 13] * X[:, 2] + noise * rng.normal(size=n)) > 1.2
    return X, y.astype(np.int8)


def point(rec: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(rec.get(k) for k in ("n_trees", "max_splits", "positive_weight"))


@pytest.fixture(scope="module")
def both() -> dict[str, Any]:
    X, y = problem()
    return {s: train_matcher(X, y, 12, GRID | {"search": s}) for s in ("grid", "halving")}


def test_cut_tree_equals_a_tree_fitted_that_small() -> None:
    X, y = problem(1, n=4000)
    big = DecisionTreeClassifier(max_leaf_nodes=257, class_weight={0: 1, 1: 4.0},
                                 random_state=0).fit(X, y)
    search.check_prefix(big)
    for splits in (3, 40, 255):
        small = DecisionTreeClassifier(max_leaf_nodes=splits + 1, class_weight={0: 1, 1: 4.0},
                                       random_state=0).fit(X, y)
        assert np.array_equal(search.pruned_proba(big, X, splits), small.predict_proba(X)[:, 1])
    forest = RandomForestClassifier(6, max_leaf_nodes=64, random_state=3).fit(X, y)
    fewer = RandomForestClassifier(3, max_leaf_nodes=16, random_state=3).fit(X, y)
    got = np.mean([search.pruned_proba(e, X, 15) for e in forest.estimators_[:3]], axis=0)
    assert np.allclose(got, fewer.predict_proba(X)[:, 1], atol=1e-12)


def test_check_prefix_rejects_other_numbering() -> None:
    X, y = problem(2, n=2000)
    t = DecisionTreeClassifier(max_leaf_nodes=9, random_state=0).fit(X, y)

    class Renumbered:  # the same tree, children swapped: not a best-first numbering
        tree_ = type("T", (), {"children_left": t.tree_.children_right,
                               "children_right": t.tree_.children_left})

    with pytest.raises(RuntimeError, match="best first"):
        search.check_prefix(Renumbered())


def test_halving_returns_a_point_of_the_grid(both: dict[str, Any]) -> None:
    rep = both["halving"].report
    assert rep["search"] == "halving"
    c, f = rep["coarse"], rep["fine"]
    assert c["max_splits"] in GRID["coarse"]["max_splits"]
    assert c["positive_weight"] in GRID["coarse"]["positive_weight"]
    assert f["n_trees"] in GRID["fine"]["n_trees"]
    assert f["max_splits"] in GRID["fine"]["max_splits"]
    assert f["positive_weight"] in GRID["fine"]["positive_weight"]
    # first rung: all 9 / 8 points; the last rung at the grid's training rows
    rungs = [r["rung"] for r in rep["coarse_grid"]]
    assert (rungs.count(0), rungs.count(1)) == (9, 3)
    assert [r["rung"] for r in rep["fine_grid"]].count(0) == 8
    assert (rep["coarse_grid"][0]["rows"], rep["coarse_grid"][-1]["rows"]) == (1600, 4800)


def test_halving_agrees_with_the_grid_on_an_easy_problem(both: dict[str, Any]) -> None:
    grid, halving = both["grid"].report, both["halving"].report
    assert point(halving["coarse"]) == point(grid["coarse"])
    assert point(halving["fine"]) == point(grid["fine"])
    # a last-rung score is the grid's score of that point (same rows, same seed)
    for k, key in (("coarse_grid", "f2"), ("fine_grid", "f05")):
        scored = {point(r): r[key] for r in grid[k]}
        last = [r for r in halving[k] if r["rung"] == 1]
        assert last
        assert all(r[key] == pytest.approx(scored[point(r)], abs=1e-12) for r in last)
    # the same point and rows: the same final matcher
    for a, b in zip(both["grid"].arrays().values(), both["halving"].arrays().values(),
                    strict=True):
        assert np.array_equal(a, b)


def test_halving_is_deterministic(both: dict[str, Any]) -> None:
    X, y = problem()
    again = train_matcher(X, y, 12, GRID | {"search": "halving", "n_jobs": 1})
    first = both["halving"]
    assert again.report["coarse_grid"] == first.report["coarse_grid"]
    assert again.report["fine_grid"] == first.report["fine_grid"]
    for a, b in zip(again.arrays().values(), first.arrays().values(), strict=True):
        assert np.array_equal(a, b)


def test_one_point_grids_are_not_searched() -> None:
    X, y = problem(3, n=3000)
    one = GRID | {"search": "halving", "coarse": {"max_splits": [31], "positive_weight": [4.0]},
                  "fine": {"n_trees": [4], "max_splits": [15], "positive_weight": [2.0]}}
    m = train_matcher(X, y, 12, one)
    assert (m.report["coarse_grid"], m.report["fine_grid"]) == ([], [])
    assert point(m.report["fine"]) == (4, 15, 2.0)
    assert m.fine.n_trees == 4
    ref = train_matcher(X, y, 12, one | {"search": "grid"})
    assert all(np.array_equal(a, b) for a, b in zip(m.arrays().values(),
                                                    ref.arrays().values(), strict=True))


def test_rung_schedule() -> None:
    assert [search.n_rungs(k, 3) for k in (1, 2, 3, 4, 9, 10)] == [0, 1, 1, 2, 2, 3]
    assert search.rung_rows(96000, 2, 3, 10000) == [32000, 96000]
    assert search.rung_rows(9000, 3, 3, 2000) == [2000, 3000, 9000]
    assert search.rung_rows(500, 2, 3, 2000) == [500, 500]


@pytest.mark.parametrize("bad", [{"search": "random"}, {"halving": {"eta": 1}},
                                 {"halving": {"min_rows": 0}}, {"halving": {"eta": 2.5}},
                                 {"coarse": {"builder": None}}])
def test_bad_search_options_are_refused(bad: dict[str, Any]) -> None:
    with pytest.raises(InvalidInputError, match="matcher"):
        build_config("fast", {"matcher": bad})
    X, y = problem(4, n=600)
    with pytest.raises(InvalidInputError, match="matcher"):
        train_matcher(X, y, 12, GRID | bad)


def test_integral_json_numbers_are_integers() -> None:
    # JSON has one number type: 3.0 is an integer to a JSON Schema validator, and to us
    cfg = build_config("fast", {"matcher": {"halving": {"eta": 3.0, "min_rows": 130.0}}})
    assert cfg["matcher"]["halving"]["min_rows"] == 130


@pytest.mark.slow
def test_halving_on_worker_processes_is_the_same(both: dict[str, Any]) -> None:
    from core.parallel import Parallel

    X, y = problem()
    with Parallel(jobs=2) as par:
        m = train_matcher(X, y, 12, GRID | {"search": "halving"}, par=par)
    assert m.report["fine_grid"] == both["halving"].report["fine_grid"]
    for a, b in zip(m.arrays().values(), both["halving"].arrays().values(), strict=True):
        assert np.array_equal(a, b)
