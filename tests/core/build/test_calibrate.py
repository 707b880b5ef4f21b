"""core.build.calibrate: the calibration images (held-out runs, crops, degraded and occluded copies,
shuffles) and the config checks; the fitted model itself is tested in test_confidence."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from core.build.calibrate import (
    check_config,
    degrade,
    gap_indices,
    holdout_indices,
    occlude,
    samples,
)
from core.build.defaults import CALIBRATE as DEFAULT_CONFIG
from core.errors import InvalidInputError
from core.geometry import Camera, Pose
from core.io.scenes import SceneImage

CAM = Camera(300.0, 300.0, 79.5, 59.5, 160, 120)


def _image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8), (160, 120),
                     interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(img)


@pytest.fixture
def train(tmp_path: Path) -> list[SceneImage]:
    out = []
    for i in range(12):
        path = tmp_path / f"im{i}.png"
        cv2.imwrite(str(path), _image(i))
        out.append(SceneImage(f"im{i}.png", path, "train", CAM,
                              Pose(np.eye(3), np.array([i, 0.0, 0.0]))))
    return out


def test_holdout_runs_are_consecutive_and_evenly_spread():
    cfg = DEFAULT_CONFIG | {"min_holdout": 4, "max_holdout": 30}
    hold = holdout_indices(550, cfg)
    assert len(hold) == 30
    runs = np.split(hold, np.flatnonzero(np.diff(hold) > 1) + 1)
    assert [len(r) for r in runs] == [10, 10, 10]
    assert all(np.all(np.diff(r) == 1) for r in runs)
    assert len(holdout_indices(7, cfg)) == 0  # too few to hold out 4


def _line(n: int, turn_deg: float = 0.0) -> list[Pose]:
    """Cameras 0.1 m apart along x, all looking along +z, image 5 turned ``turn_deg`` about y."""
    out = []
    for i in range(n):
        a = np.radians(turn_deg if i == 5 else 0.0)
        R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
        out.append(Pose(R, -R @ np.array([0.1 * i, 0.0, 0.0])))
    return out


def test_gap_leaves_out_the_views_near_the_held_out_ones():
    poses = _line(20)
    hold = np.array([9, 10])
    cfg = DEFAULT_CONFIG | {"holdout_gap_m": 0.25, "max_gap_fraction": 0.5}
    # 0.1 and 0.2 m from a held-out centre (same axis): in the gap; 0.3 m: not
    assert gap_indices(poses, hold, cfg).tolist() == [7, 8, 11, 12]
    assert len(gap_indices(poses, hold, cfg | {"holdout_gap_m": 0.0})) == 0
    # the cap keeps the nearest: 20 * 0.1 = 2 images
    assert gap_indices(poses, hold, cfg | {"max_gap_fraction": 0.1}).tolist() == [8, 11]


def test_gap_counts_the_angle_between_optical_axes():
    poses = _line(20, turn_deg=45.0)  # image 5: 0.1 m from held-out 4 but turned 0.79 rad
    cfg = DEFAULT_CONFIG | {"holdout_gap_m": 0.25, "max_gap_fraction": 0.5}
    assert gap_indices(poses, np.array([4]), cfg).tolist() == [2, 3, 6]  # not 5
    assert gap_indices(poses, np.array([4]), cfg | {"holdout_gap_m": 1.0,
                                                   "max_gap_fraction": 0.9}).tolist() == [
        0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12, 13]


def test_degraded_copy_is_blurred_and_darker_but_the_same_view():
    img = _image(0)
    out = degrade(img, np.random.default_rng(0), DEFAULT_CONFIG)
    assert out.shape == img.shape
    assert out.dtype == np.uint8
    assert out.mean() < 0.85 * img.mean()  # exposure gain <= 0.8
    lap = [cv2.Laplacian(cv2.cvtColor(a, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var()
           for a in (img, out)]
    assert lap[1] < 0.5 * lap[0]


def test_occluder_covers_the_asked_share_of_the_image():
    img = _image(1)
    rng = np.random.default_rng(2)
    for _ in range(20):
        out = occlude(img, rng, (0.4, 0.7))
        changed = np.any(out != img, axis=2)
        filled = np.all(out == out[changed][0], axis=2) if changed.any() else changed
        share = filled.mean()
        assert 0.3 < share < 0.75
        assert np.array_equal(out[~filled], img[~filled])


def test_new_kinds_leave_the_crops_and_shuffles_as_before(train: list[SceneImage]):
    hold = holdout_indices(len(train), DEFAULT_CONFIG | {"min_holdout": 4})
    base = DEFAULT_CONFIG | {"min_holdout": 4, "foreign_images": 0, "degraded_per_image": 0,
                             "occluded_per_image": 0}
    more = base | {"degraded_per_image": 2, "occluded_per_image": 1}
    a = [s for s, _ in samples(train, hold, base)]
    b = [s for s, _ in samples(train, hold, more)]
    kinds = [k for k, *_ in b]
    assert kinds.count("degraded") == 2 * len(hold)
    assert kinds.count("occluded") == len(hold)
    old = [s for s in b if s[0] not in ("degraded", "occluded")]
    assert [s[0] for s in old] == [s[0] for s in a]
    for (_, ia, ca, pa), (_, ib, cb, pb) in zip(a, old, strict=True):
        assert np.array_equal(ia, ib)
        assert ca == cb
        assert (pa is None) == (pb is None)
    # the degraded and occluded copies are of the held-out view, at its pose and camera
    for kind, img, cam, pose in b:
        if kind in ("degraded", "occluded"):
            assert cam == CAM
            assert pose is not None
            assert img.shape == (120, 160, 3)


def test_other_cameras_are_the_held_out_view_through_another_camera(train: list[SceneImage]):
    cfg = DEFAULT_CONFIG | {"min_holdout": 4, "foreign_images": 3, "zoomed_per_image": 2,
                            "misreported_per_image": 2}
    hold = holdout_indices(len(train), cfg)
    got = list(samples(train, hold, cfg))
    by_kind: dict[str, list] = {}
    for (kind, img, cam, pose), group in got:
        by_kind.setdefault(kind, []).append((img, cam, pose, group))
    assert len(by_kind["zoomed"]) == 2 * len(hold) == len(by_kind["misreported"])
    lo, hi = cfg["zoom_magnification"]
    for img, cam, pose, _ in by_kind["zoomed"]:
        assert img.shape == (120, 160, 3)
        assert pose is not None
        assert lo - 1e-9 <= cam.fx / CAM.fx <= hi + 1e-9  # magnified, same size
        assert (cam.width, cam.height) == (CAM.width, CAM.height)
    for _, cam, _, _ in by_kind["misreported"]:
        err = abs(cam.fx / CAM.fx - 1.0)
        assert cfg["focal_error"][0] - 1e-9 <= err <= cfg["focal_error"][1] + 1e-9
        assert (cam.cx, cam.cy) == (CAM.cx, CAM.cy)
    # groups: one per run of consecutive held-out images; the foreign images dealt to them
    runs = 1 + int(np.sum(np.diff(hold) != 1))
    groups = {g for (kind, *_), g in got if kind != "foreign"}
    assert groups == set(range(runs))
    assert [g for (kind, *_), g in got if kind == "foreign"] == [j % runs for j in range(3)]


@pytest.mark.parametrize("bad", [
    {"degrade_blur_px": [3.0, 1.0]}, {"degrade_exposure": [0.0, 0.5]},
    {"occlude_fraction": [0.5, 1.0]}, {"occlude_fraction": "half"},
    {"degrade_blur_px": [True, 2.0]}, {"crop_fraction": [0.01, 0.5]},
    {"occluded_per_image": -1}, {"degraded_per_image": 1.5}, {"crops_per_image": True},
    {"holdout_gap_m": -0.1}, {"holdout_gap_m": float("inf")}, {"holdout_gap_m": True},
    {"max_gap_fraction": 1.0}, {"max_gap_fraction": "0.3"},
])
def test_unusable_options_are_refused(bad: dict[str, object]):
    with pytest.raises(InvalidInputError):
        check_config(DEFAULT_CONFIG | bad)
    check_config(DEFAULT_CONFIG)


def test_focal_bias_is_the_own_cameras_good_poses_median() -> None:
    from core.build.calibrate import MIN_BIAS_SAMPLES, own_offset
    from core.pose.confidence import MAX_FOCAL_BIAS, PoseQuality

    def focal_bias(kinds, results, errors):
        return own_offset(kinds, results, errors, "focal_offset", MAX_FOCAL_BIAS)

    def q(off: float) -> PoseQuality:
        return PoseQuality(50, 100, 2.0, 8.0, 0.3, 0.7, 0.01, 0.1, 3.0, focal_offset=off)

    offs = [-0.05, -0.048, -0.052, -0.049, -0.051, -0.047]
    kinds = ["holdout", "degraded", "occluded"] * 2
    results = [(True, q(o), None, 0) for o in offs]
    good = [(0.02, 1.0)] * len(offs)
    assert focal_bias(kinds, results, good) == pytest.approx(-0.0495)
    # crops, zoomed and misreported views and wrong poses do not count
    more_kinds = [*kinds, "crop", "misreported", "holdout"]
    more = results + [(True, q(0.3), None, 0)] * 3
    assert focal_bias(more_kinds, more, [*good, (0.02, 1.0), (0.02, 1.0), (0.5, 9.0)]) == \
        pytest.approx(-0.0495)
    # too few, or beyond the bound
    few = MIN_BIAS_SAMPLES - 1
    assert focal_bias(kinds[:few], results[:few], good[:few]) == 0.0
    far = [(True, q(-0.3), None, 0)] * len(offs)
    assert focal_bias(kinds, far, good) == -MAX_FOCAL_BIAS
    # the same for the radial k1 the map's own images fit
    k1s = [PoseQuality(50, 100, 2.0, 8.0, 0.3, 0.7, 0.01, 0.1, 3.0, k1=k) for k in
           (-0.04, -0.05, -0.03, -0.04, -0.045)]
    assert own_offset(kinds[:5], [(True, k, None, 0) for k in k1s], good[:5], "k1", 0.3) == \
        pytest.approx(-0.04)


def test_own_camera_warnings_count_what_the_map_would_warn_of() -> None:
    from core.build.calibrate import own_camera_warnings
    from core.pose.confidence import OwnCamera, PoseQuality

    lcfg = {"focal_tolerance": 0.04, "k1_tolerance": 0.15}
    q = PoseQuality(50, 100, 2.0, 8.0, 0.3, 0.7, 0.01, 0.1, 3.0, focal_offset=-0.05,
                    focal_sigma=0.005, k1=-0.2, k1_sigma=0.01)
    assert own_camera_warnings(q, lcfg, OwnCamera()) == 2  # focal and k1
    # a map whose own images fit all of it: nothing to warn of
    assert own_camera_warnings(q, lcfg, OwnCamera(-0.05, -0.2)) == 0
    assert own_camera_warnings(q, lcfg, OwnCamera(-0.05, 0.0)) == 1  # the k1 only
