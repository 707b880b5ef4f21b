"""Stored maps: round trip, checksums, atomic replacement, id validation."""

import json
from pathlib import Path

import numpy as np
import pytest

from core.errors import InvalidInputError, MapFormatError, MapNotFoundError
from core.map import mapio
from core.map.mapio import check_map_id, load_map, save_map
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
    assert m.map_id == "m1"
    assert m.version == v
    assert m.n_keypoints == 50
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


def _reader_view(path):
    """What a concurrent reader gets at ``path``: a complete map's tag, or None (no map)."""
    try:
        return load_map(path).meta["tag"]
    except MapNotFoundError:
        return None


def test_replace_exchanges_atomically_and_leaves_no_staging(tmp_path, matcher, monkeypatch):
    """Where renameat2 can exchange directories (Linux), a reader sees the complete old map up
    to the exchange and the complete new one right after it: never no map, never a partial
    one."""
    dst = tmp_path / "m1"
    _save(dst, matcher, "first")
    real_exchange = mapio._exchange
    seen, calls = [], []

    def exchange_with_reader(a, b):
        assert load_map(a).meta["tag"] == "second"  # staged completely before the swap
        seen.append(_reader_view(dst))
        done = real_exchange(a, b)
        calls.append(done)
        seen.append(_reader_view(dst))
        return done

    monkeypatch.setattr(mapio, "_exchange", exchange_with_reader)
    _save(dst, matcher, "second")
    monkeypatch.undo()
    if calls != [True]:
        pytest.skip("this system cannot exchange directories atomically")
    assert seen == ["first", "second"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m1"]


def test_replace_is_atomic_and_leaves_no_staging(tmp_path, matcher, monkeypatch):
    """Without the exchange (two renames): a reader running at every rename of the swap sees
    the complete old map or the complete new one (or, between the two renames, no map),
    never a partial map."""
    dst = tmp_path / "m1"
    _save(dst, matcher, "first")
    monkeypatch.setattr(mapio, "_exchange", lambda a, b: False)
    real_replace = mapio.os.replace
    seen = []

    def replace_with_reader(src, target):
        src, target = Path(src), Path(target)
        if src.name.startswith(".m1.staging-"):
            # the staged map is fully written (every file, checksums) before it is renamed
            assert load_map(src).meta["tag"] == "second"
        seen.append(_reader_view(dst))  # load_map raises on any half-written file
        real_replace(src, target)
        seen.append(_reader_view(dst))

    monkeypatch.setattr(mapio.os, "replace", replace_with_reader)
    _save(dst, matcher, "second")
    monkeypatch.undo()
    assert seen, "the new map must be put in place by a rename, not written in place"
    states = [t for i, t in enumerate(seen) if i == 0 or t != seen[i - 1]]
    # complete old map until the swap, then the complete new one; never back, never partial
    assert states in (["first", "second"], ["first", None, "second"]), seen
    assert load_map(dst).meta["tag"] == "second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m1"]


def test_failed_swap_keeps_the_old_map_and_leaves_no_staging(tmp_path, matcher, monkeypatch):
    dst = tmp_path / "m1"
    _save(dst, matcher, "first")
    monkeypatch.setattr(mapio, "_exchange", lambda a, b: False)
    real_replace = mapio.os.replace

    def fail_on_staging(src, target):
        if Path(src).name.startswith(".m1.staging-"):
            raise OSError("disk full")
        real_replace(src, target)

    monkeypatch.setattr(mapio.os, "replace", fail_on_staging)
    with pytest.raises(OSError, match="disk full"):
        _save(dst, matcher, "second")
    monkeypatch.undo()
    assert load_map(dst).meta["tag"] == "first"  # rolled back, complete
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m1"]


def test_failed_write_keeps_the_old_map_and_leaves_no_staging(tmp_path, matcher, monkeypatch):
    dst = tmp_path / "m1"
    _save(dst, matcher, "first")

    def fail(*_a, **_k):
        raise OSError("disk full")

    monkeypatch.setattr(mapio, "_fsync_dir", fail)  # after the files, before the swap
    with pytest.raises(OSError, match="disk full"):
        _save(dst, matcher, "second")
    monkeypatch.undo()
    assert load_map(dst).meta["tag"] == "first"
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
