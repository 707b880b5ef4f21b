"""Query lens distortion (issue 13 item 3): OpenCV coefficients undistort the keypoints."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from core.build.mapbuild import build_map
from core.datasets.synthetic import make_demo_scene
from core.errors import InvalidInputError
from core.geometry import Camera
from core.io.scenes import SceneImage, load_image, read_scene
from core.map.mapio import load_map
from core.metrics import pose_errors
from core.query.intrinsics import check_distortion, parse_distortion, undistort_pixels
from core.query.localize import _undistorted, localize_image, match_image
from tests.tiers import builds_map

SCENE: dict[str, Any] = {"n_train": 16, "n_query": 3, "point_spacing": 0.015}
BUILD: dict[str, Any] = {
    "features3d": {"voxel_size": 0.015, "max_keypoints": 3000},
    "matcher": {"grid_max_samples": 20000,
                "coarse": {"max_splits": [255], "positive_weight": [4.0]},
                "fine": {"n_trees": [10], "max_splits": [1023], "positive_weight": [1.0]}},
}
DIST = np.array([-0.22, 0.06, 0.0015, -0.001, 0.0])  # barrel, ~50 px in the corners
CAM = Camera(525.0, 520.0, 321.0, 238.5, 640, 480)
MIN_TWIN_INLIERS = 30


def _points(n: int = 300, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-1.4, 1.4, (n, 2)), rng.uniform(2.0, 4.0, n)]


@pytest.mark.parametrize("dist", [DIST, DIST[:4], np.array([0.1, -0.02, 0.0, 0.002, 0.01])])
def test_undistort_maps_distorted_projections_to_the_pinhole_ones(dist: np.ndarray) -> None:
    X = _points()
    rvec, tvec = np.array([0.05, -0.1, 0.02]), np.array([0.1, 0.0, 0.3])
    distorted, _ = cv2.projectPoints(X, rvec, tvec, CAM.K, dist)
    pinhole, _ = cv2.projectPoints(X, rvec, tvec, CAM.K, None)
    und = undistort_pixels(distorted.reshape(-1, 2), CAM, dist)
    assert np.max(np.abs(und - pinhole.reshape(-1, 2))) < 1e-6


def test_undistortion_is_the_same_on_a_downscaled_copy() -> None:
    # the coefficients act on normalised coordinates: undistorting in a half-size copy (with
    # K scaled as core.query.localize.scale_query does) and scaling back gives the full-size answer
    rng = np.random.default_rng(1)
    xy = np.c_[rng.uniform(0, 639, 200), rng.uniform(0, 479, 200)]
    s = 0.5
    half = Camera(CAM.fx * s, CAM.fy * s, (CAM.cx + 0.5) * s - 0.5, (CAM.cy + 0.5) * s - 0.5,
                  320, 240)
    und_half = undistort_pixels((xy + 0.5) * s - 0.5, half, DIST)
    assert np.allclose((und_half + 0.5) / s - 0.5, undistort_pixels(xy, CAM, DIST), atol=1e-6)


def test_undistorted_features_drop_points_without_a_finite_inverse() -> None:
    from core.features.features2d import Features2D

    f = Features2D(np.array([[10.0, 20.0], [300.0, 200.0]]), np.ones((2, 128), np.float32),
                   np.ones(2, np.float32), np.zeros(2, np.float32))
    assert _undistorted(f, CAM, None) is f
    out = _undistorted(f, CAM, DIST)
    assert len(out) == 2
    assert np.allclose(out.keypoints, undistort_pixels(f.keypoints, CAM, DIST))


@pytest.mark.parametrize("bad", [[0.1, 0.2, 0.3], [0.0] * 6, [0.1, float("nan"), 0, 0],
                                 [[0.1, 0.2], [0.0, 0.0]], ["a", 0, 0, 0]])
def test_bad_coefficients_are_input_errors(bad: object) -> None:
    with pytest.raises(InvalidInputError) as e:
        check_distortion(bad)
    assert e.value.details["field"] == "dist"


def test_parse_distortion() -> None:
    assert parse_distortion(None) is None
    assert parse_distortion("  ") is None
    assert parse_distortion("-0.2,0.05,0,0").tolist() == [-0.2, 0.05, 0.0, 0.0]  # type: ignore[union-attr]
    assert parse_distortion("-0.2, 0.05 0 0 1e-3").tolist() == [  # type: ignore[union-attr]
        -0.2, 0.05, 0.0, 0.0, 1e-3]
    for bad in ("1,2,3", "1,2,3,x", "1,2,3,4,5,6", "1,2,inf,4"):
        with pytest.raises(InvalidInputError):
            parse_distortion(bad)


def distort_image(img: np.ndarray, camera: Camera, dist: np.ndarray) -> np.ndarray:
    """The photo a lens with ``dist`` would take: each distorted pixel samples the pinhole
    image at its undistorted position (same K)."""
    h, w = img.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    und = undistort_pixels(np.c_[u.ravel(), v.ravel()], camera, dist).reshape(h, w, 2)
    return cv2.remap(img, und[..., 0].astype(np.float32), und[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


@pytest.fixture(scope="module")
@builds_map
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[SceneImage]]:
    root = tmp_path_factory.mktemp("dist")
    make_demo_scene(root / "scene", seed=0, config=SCENE)
    build_map(root / "scene", root / "maps" / "demo", preset="fast", overrides=BUILD,
              work_dir=root / "work")
    return root / "maps" / "demo", read_scene(root / "scene").split("query")


def test_distorted_query_localizes_as_its_undistorted_twin(demo) -> None:
    map_dir, queries = demo
    m = load_map(map_dir)
    with_dist, without, twin = [], [], []
    for im in queries:
        img = load_image(im.path)
        straight = localize_image(m, img, im.camera)
        # compared on the queries the undistorted twin localizes with a margin: one of the
        # three has ~17 inliers (min_inliers 12), and whether it makes it then turns on
        # small changes of the map (keypoint ties), not on the distortion
        if straight.num_inliers < MIN_TWIN_INLIERS:
            continue
        bent = distort_image(img, im.camera, DIST)
        twin.append(pose_errors(im.cam_from_world, straight.cam_from_world)[0])
        res = localize_image(m, bent, im.camera, distortion=DIST)
        assert res.success
        with_dist.append(pose_errors(im.cam_from_world, res.cam_from_world)[0])
        without.append(pose_errors(im.cam_from_world,
                                   localize_image(m, bent, im.camera).cam_from_world)[0])
    print(f"position error, m: twin {twin}, with dist {with_dist}, without {without}")
    assert len(twin) >= 2
    assert max(with_dist) < 0.02
    assert max(with_dist) < max(twin) + 0.01
    assert np.median(without) > 2 * np.median(with_dist)


def test_match_image_undistorts_the_match_pixels(demo) -> None:
    map_dir, queries = demo
    m = load_map(map_dir)
    im = queries[0]
    bent = distort_image(load_image(im.path), im.camera, DIST)
    plain = match_image(m, bent, im.camera)
    und = match_image(m, bent, im.camera, distortion=DIST)
    assert und.num_keypoints == plain.num_keypoints
    assert und.features is not None
    assert plain.features is not None
    expect = undistort_pixels(plain.features.keypoints, und.camera, DIST)
    assert np.allclose(und.features.keypoints, expect)
    with pytest.raises(InvalidInputError):
        match_image(m, bent, im.camera, distortion=np.array([0.1, 0.2]))
