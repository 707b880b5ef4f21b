"""The fast preset's shortlist: recall of the true 3D keypoint, k honoured, storage round trip."""

import numpy as np
import pytest

from core.errors import InvalidInputError
from core.matching.candidates import CandidateIndex


def data(seed=0, n3=500, per=4):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n3, 128)).astype(np.float32)
    kp = np.repeat(np.arange(n3), per)
    desc = centres[kp] + 0.05 * rng.normal(size=(len(kp), 128)).astype(np.float32)
    return rng, centres, kp, desc


@pytest.mark.parametrize("index", ["hnsw", "flat"])
def test_shortlist_contains_true_keypoint(index):
    rng, centres, kp, desc = data()
    ci = CandidateIndex.build(desc, kp, {"index": index, "max_per_keypoint": 3})
    assert np.bincount(ci.kp3d).max() <= 3
    truth = rng.integers(0, len(centres), 200)
    q = centres[truth] + 0.05 * rng.normal(size=(200, 128)).astype(np.float32)
    i2, i3 = ci.search(q, k=3)
    hit = np.zeros(200, bool)
    hit[i2[i3 == truth[i2]]] = True
    assert hit.mean() > 0.95
    # unique pairs, at most k per query keypoint
    assert len(set(zip(i2.tolist(), i3.tolist(), strict=True))) == len(i2)
    assert np.bincount(i2).max() <= 3
    j2, _ = ci.search(q, k=1)
    assert np.bincount(j2).max() == 1


def test_max_per_keypoint_caps_or_keeps_all():
    _, _, kp, desc = data(2, n3=40, per=5)
    assert np.array_equal(CandidateIndex.build(desc, kp, {"max_per_keypoint": 0}).kp3d, kp)
    capped = CandidateIndex.build(desc, kp, {"max_per_keypoint": 2})
    assert np.array_equal(np.bincount(capped.kp3d), np.full(40, 2))
    # the kept entries are the training descriptors of their own keypoints
    rows = [np.flatnonzero((desc == d).all(1))[0] for d in capped.desc]
    assert np.array_equal(kp[rows], capped.kp3d)
    with pytest.raises(InvalidInputError, match="max_per_keypoint"):
        CandidateIndex.build(desc, kp, {"max_per_keypoint": -1})


@pytest.mark.parametrize("index", ["hnsw", "flat"])
def test_roundtrip_and_bad_config(index):
    _, _, kp, desc = data(1, n3=50)
    ci = CandidateIndex.build(desc, kp, {"index": index})
    arrays = ci.arrays()
    assert "cand_desc" not in arrays  # the index holds the vectors
    back = CandidateIndex.from_arrays(arrays, {})
    assert np.array_equal(back.desc, ci.desc)
    # maps written before the vectors were stored once still load
    old = CandidateIndex.from_arrays(arrays | {"cand_desc": ci.desc}, {})
    assert np.array_equal(old.desc, ci.desc)
    q = desc[:10]
    assert np.array_equal(np.c_[ci.search(q)], np.c_[back.search(q)])
    with pytest.raises(InvalidInputError):
        CandidateIndex.build(desc, kp, {"index": "annoy"})
