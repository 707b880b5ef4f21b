"""bench/bench_peer.py's paired comparison against the peer: known differences, intervals that
contain them, shares of queries, unlocalized queries."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from bench_peer import format_versus, paired_versus  # after the path insert: not a package


def test_a_constant_offset_is_found_with_a_tight_interval():
    rng = np.random.default_rng(1)
    b_pos, b_rot = rng.uniform(0.02, 0.08, 40), rng.uniform(0.5, 2.0, 40)
    v = paired_versus(b_pos - 0.01, b_rot - 0.2, b_pos, b_rot)
    assert v["queries"] == 40
    assert v["median_position_diff_cm"] == pytest.approx(-1.0)
    assert v["median_rotation_diff_deg"] == pytest.approx(-0.2)
    # every resample moves the medians together: the interval is the difference itself
    assert v["median_position_diff_cm_lo"] == pytest.approx(-1.0)
    assert v["median_position_diff_cm_hi"] == pytest.approx(-1.0)
    assert v["position_share_better"] == 1.0
    assert v["rotation_share_better"] == 1.0


def test_noise_gives_an_interval_around_zero_and_half_the_queries():
    rng = np.random.default_rng(2)
    a = rng.uniform(0.02, 0.08, (2, 60))
    b = rng.uniform(0.02, 0.08, (2, 60))
    v = paired_versus(a[0], a[1], b[0], b[1])
    lo, hi = v["median_position_diff_cm_lo"], v["median_position_diff_cm_hi"]
    assert lo < v["median_position_diff_cm"] < hi
    assert lo < 0 < hi
    assert 0.3 < v["position_share_better"] < 0.7
    assert v == paired_versus(a[0], a[1], b[0], b[1])  # seeded: the same figures again


def test_unlocalized_queries_count_against_their_method():
    a_pos = np.array([0.05, 0.05, 0.05, 0.05])
    b_pos = np.array([0.01, math.inf, math.inf, math.inf])
    rot = np.ones(4)
    v = paired_versus(a_pos, rot, b_pos, rot)
    assert v["position_share_better"] == 0.75  # b lost three queries
    assert v["median_position_diff_cm"] == -math.inf  # b's median is unlocalized
    assert v["median_position_diff_cm_lo"] == -math.inf
    assert v["rotation_share_better"] == 0.5  # ties count half
    assert "nearer on 75 % / 50 %" in format_versus(v)


def test_mismatched_query_sets_raise():
    with pytest.raises(ValueError, match="same non-empty"):
        paired_versus(np.ones(3), np.ones(3), np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="same non-empty"):
        paired_versus(np.ones(0), np.ones(0), np.ones(0), np.ones(0))


def test_a_few_unlocalized_queries_leave_the_interval_finite():
    rng = np.random.default_rng(3)
    a_pos, b_pos = rng.uniform(0.02, 0.08, (2, 28))
    b_pos[:3] = math.inf  # the peer loses 3 of 28 queries: few resamples' medians are inf
    rot = np.ones(28)
    v = paired_versus(a_pos, rot, b_pos, rot)
    assert np.isfinite(v["median_position_diff_cm_lo"])
    assert np.isfinite(v["median_position_diff_cm_hi"])
    assert v["median_position_diff_cm_lo"] <= v["median_position_diff_cm"] \
        <= v["median_position_diff_cm_hi"]
