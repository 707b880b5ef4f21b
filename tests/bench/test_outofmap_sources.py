"""bench/outofmap_sources.py: every source yields deterministic, distinct BGR uint8 images
whose Camera matches their size."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import outofmap_sources as oms  # after the path insert: bench/ is not a package

pytestmark = pytest.mark.slow  # renders rooms: ~6 s

N = 6  # > VIEWS_PER_ROOM: two synthetic rooms; > len(PATTERNS): every procedural pattern


def _take(name: str, seed: int = 0) -> list[oms.Sample]:
    src = oms.SOURCES[name]
    if not src.available():
        pytest.skip(f"source {name} has no data here ({oms.SEVEN_SCENES_DIR})")
    return list(src.generate(N, seed))


@pytest.mark.parametrize("name", sorted(oms.SOURCES))
def test_source_images_are_uint8_sized_and_distinct(name):
    samples = _take(name)
    assert len(samples) == N
    assert len({s[0] for s in samples}) == N  # unique names
    for sample_name, img, cam in samples:
        assert sample_name.startswith(f"{name}/")
        assert img.dtype == np.uint8
        assert img.ndim == 3
        assert img.shape[2] == 3
        assert (cam.width, cam.height) == (img.shape[1], img.shape[0])
        assert 0.5 * cam.width < cam.fx < 2 * cam.width  # plausible: 28-90 deg across
        assert cam.fx == cam.fy
        assert 0 < cam.cx < cam.width
        assert 0 < cam.cy < cam.height
        assert img.std() > 1.0  # not blank
    for i in range(N):
        for j in range(i):
            a, b = samples[i][1], samples[j][1]
            if a.shape == b.shape:
                diff = np.abs(a.astype(np.int16) - b.astype(np.int16)).mean()
                assert diff > 5.0, (samples[i][0], samples[j][0])


@pytest.mark.parametrize("name", sorted(oms.SOURCES))
def test_source_is_deterministic_by_seed(name):
    first, again = _take(name), _take(name)
    for (n1, a, c1), (n2, b, c2) in zip(first, again, strict=True):
        assert n1 == n2
        assert c1 == c2
        assert np.array_equal(a, b)
    other = _take(name, seed=1)
    assert any(not (a.shape == b.shape and np.array_equal(a, b))
               for (_, a, _), (_, b, _) in zip(first, other, strict=True))


def test_synthetic_rooms_never_use_map_seeds():
    names = [s[0] for s in oms.synthetic_rooms(N, seed=0)]
    seeds = {int(n.split("/")[1].removeprefix("room")) for n in names}
    assert seeds == {1000, 1001}
    assert all(s >= 1000 for s in seeds)


def test_procedural_covers_every_pattern():
    kinds = {s[0].split("/")[1] for s in oms.procedural(len(oms.PATTERNS))}
    assert kinds == set(oms.PATTERNS)


def test_seven_scenes_missing_directory_raises(tmp_path):
    with pytest.raises(FileNotFoundError, match="no 7-Scenes"):
        next(oms.seven_scenes(1, root=tmp_path))
    assert oms.seven_scenes_frames(tmp_path) == []
