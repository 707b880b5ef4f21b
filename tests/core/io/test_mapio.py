"""Stored maps: round trip, checksums, atomic replacement, id validation."""

import json

import numpy as np
import pytest

from core.errors import InvalidInputError, MapFormatError, MapNotFoundError
from core.io.mapio import check_map_id, load_map, save_map
from tests.core.matching.test_matcher import SMALL, generated


@pytest.fixture(scope="module")
def matcher():
    from core.matching.matcher import train_matcher

    X, y, c3, *_ = generated(2, n3=50, n_pos=500)
    return train_matcher(X, y, 128, SMALL), c3


def _save(path, matcher, tag="a"):
    m, c3 = matcher
    xyz = np.random.default_rng(0).random((len(c3), 3))
    meta = {"preset": "paper", "config": {"candidates": {}}, "tag": tag}
    return save_map(path, meta, xyz, c3, m, None)


def test_roundtrip(tmp_path, matcher):
    v = _save(tmp_path / "m1", matcher)
    m = load_map(tmp_path / "m1")
    assert m.map_id == "m1" and m.version == v and m.n_keypoints == 50
    X = np.random.default_rng(1).random((20, 160)).astype(np.float32)
    assert np.array_equal(m.matcher.fine.predict_proba(X), matcher[0].fine.predict_proba(X))


def test_corrupt_file_fails_checksum(tmp_path, matcher):
    _save(tmp_path / "m1", matcher)
    f = tmp_path / "m1" / "matcher.npz"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(MapFormatError, match="checksum"):
        load_map(tmp_path / "m1")


def test_wrong_version_and_missing(tmp_path, matcher):
    _save(tmp_path / "m1", matcher)
    doc = json.loads((tmp_path / "m1" / "map.json").read_text())
    doc["format_version"] = 999
    (tmp_path / "m1" / "map.json").write_text(json.dumps(doc))
    with pytest.raises(MapFormatError, match="version"):
        load_map(tmp_path / "m1")
    with pytest.raises(MapNotFoundError):
        load_map(tmp_path / "nope")


def test_version_1_maps_still_load(tmp_path, matcher):
    """Maps written before lifted.npz (format 1) load, without the guided refinement."""
    _save(tmp_path / "m1", matcher)
    doc = json.loads((tmp_path / "m1" / "map.json").read_text())
    assert doc["format_version"] == 2
    doc["format_version"] = 1
    (tmp_path / "m1" / "map.json").write_text(json.dumps(doc))
    m = load_map(tmp_path / "m1")
    assert m.lifted is None


def test_replace_is_atomic_and_leaves_no_staging(tmp_path, matcher):
    _save(tmp_path / "m1", matcher, "first")
    _save(tmp_path / "m1", matcher, "second")
    assert load_map(tmp_path / "m1").meta["tag"] == "second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m1"]


@pytest.mark.parametrize("bad", ["", "../x", "a/b", "A", ".hidden", "x" * 65, "a b"])
def test_map_id_validation(bad):
    with pytest.raises(InvalidInputError):
        check_map_id(bad)
    assert check_map_id("kitchen-2_v3") == "kitchen-2_v3"


@pytest.mark.parametrize("bad", ["demo\n", "nl\n", "a\nb", "demo\r", "\ndemo"])
def test_map_id_with_a_newline_is_refused(bad):
    """Issue 12: re.match with `$` accepted a trailing newline ("demo\\n")."""
    with pytest.raises(InvalidInputError):
        check_map_id(bad)
