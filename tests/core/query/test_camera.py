"""Queries from other cameras (issue 29): intrinsics approximate / unknown estimated with the
pose, exact ones never changed, a focal length the matches contradict refused, and the query
resampled to the map's pixel size."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from core.build.mapbuild import build_map
from core.datasets.synthetic import make_demo_scene
from core.errors import InvalidInputError
from core.geometry import Camera
from core.io.scenes import load_image, read_scene
from core.map.mapio import load_map
from core.metrics import pose_errors
from core.query.batch import localize_batch, read_query_list
from core.query.config import map_config
from core.query.intrinsics import resolve_query_camera, undistort_pixels
from core.query.localize import localize_image, query_scale
from tests.tiers import builds_map

SMALL_SCENE = {"n_train": 24, "n_query": 4, "point_spacing": 0.012}
SMALL: dict[str, Any] = {"features3d": {"max_keypoints": 4000}, "matcher": {
    "grid_max_samples": 20000,
    "coarse": {"max_splits": [255], "positive_weight": [4.0]},
    "fine": {"n_trees": [12], "max_splits": [2047], "positive_weight": [1.0]}},
    "calibrate": {"enabled": False}}


@pytest.fixture(scope="module")
@builds_map
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("camera")
    make_demo_scene(root / "scene", seed=5, config=SMALL_SCENE)
    build_map(root / "scene", root / "maps" / "cam", preset="fast", overrides=SMALL)
    return root / "scene", root / "maps" / "cam"


def _scaled(c: Camera, r: float) -> Camera:
    return Camera(c.fx * r, c.fy * r, c.cx, c.cy, c.width, c.height)


def test_the_map_records_its_training_camera(small: tuple[Path, Path]) -> None:
    scene, map_dir = small
    m = load_map(map_dir)
    train = read_scene(scene).split("train")
    assert m.meta["scene"]["train_focal_px"] == pytest.approx(train[0].camera.fx)
    assert m.meta["scene"]["train_image_side_px"] == max(train[0].camera.width,
                                                         train[0].camera.height)


def test_approximate_focal_is_estimated_and_exact_is_kept(small: tuple[Path, Path]) -> None:
    scene, map_dir = small
    m = load_map(map_dir)
    im = read_scene(scene).split("query")[0]
    img = load_image(im.path)
    wrong = _scaled(im.camera, 1.06)  # 6 % long, as an EXIF focal can be
    exact = localize_image(m, img, wrong)
    approx = localize_image(m, img, wrong, intrinsics="approximate")
    assert exact.camera_estimate is None  # an exact request never changes its intrinsics
    assert approx.camera_estimate is not None
    est = approx.camera_estimate.camera
    assert abs(est.fx / im.camera.fx - 1) < 0.01
    assert (est.width, est.height) == (640, 480)
    # the principal point is estimated with a prior around the sent one (the image centre)
    assert abs(est.cx - wrong.cx) < 4.0
    assert abs(est.cy - wrong.cy) < 4.0
    assert approx.camera_estimate.focal_sigma_px > 0
    assert approx.success
    dp_a, _ = pose_errors(im.cam_from_world, approx.cam_from_world)
    assert dp_a < 0.02
    # the exact request's pose is solved with the 6 % error the matches contradict
    assert not exact.success
    assert exact.warnings
    assert "focal length" in exact.warnings[0]
    assert exact.reason == exact.warnings[0]
    # the offset the matches fit is evidence of the pose: 1 / 1.06 - 1 = -5.7 %
    assert exact.quality is not None
    assert exact.quality.focal_offset == pytest.approx(1 / 1.06 - 1, abs=0.015)
    assert 0 < exact.quality.focal_sigma < 0.01
    assert exact.quality.guided_inliers > exact.quality.num_inliers
    doc = approx.to_dict()
    assert doc["estimated_intrinsics"]["source"] == "estimated"
    assert exact.to_dict()["estimated_intrinsics"] is None


def test_the_focal_check_is_judged_against_the_maps_own_offset() -> None:
    from core.query.camera import focal_warning

    # a map whose own images fit 5 % short (colour and depth not quite registered)
    assert focal_warning(-0.052, 0.005, 0.04) is not None
    assert focal_warning(-0.052, 0.005, 0.04, bias=-0.05) is None
    got = focal_warning(+0.02, 0.005, 0.04, bias=-0.05)  # 7 % from the map's own
    assert got is not None
    assert "-5.0 % is this map's own" in got
    assert focal_warning(-0.2, 0.06, 0.04) is None  # within 4 sigma: not determined
    assert focal_warning(-0.2, 0.01, 0.0) is None  # the check is off
    assert focal_warning(math.nan, 0.01, 0.04) is None  # not measured


def test_the_k1_check_is_judged_against_the_maps_own_k1() -> None:
    from core.query.camera import k1_warning

    assert k1_warning(-0.25, 0.02, 0.15) is not None
    assert k1_warning(-0.25, 0.02, 0.15, bias=-0.12) is None  # the map's own lens
    assert k1_warning(-0.12, 0.02, 0.15) is None  # within the tolerance
    assert k1_warning(-0.25, 0.07, 0.15) is None  # within 4 sigma
    assert k1_warning(-0.25, 0.02, 0.0) is None  # off
    assert k1_warning(math.nan, 0.02, 0.15) is None


def test_as_captured_exact_queries_pass_the_focal_check(small: tuple[Path, Path]) -> None:
    scene, map_dir = small
    m = load_map(map_dir)
    for im in read_scene(scene).split("query"):
        res = localize_image(m, load_image(im.path), im.camera)
        assert res.success, res.reason
        assert res.warnings == ()


def test_unknown_focal_and_unmodelled_k1(small: tuple[Path, Path]) -> None:
    scene, map_dir = small
    m = load_map(map_dir)
    im = read_scene(scene).split("query")[1]
    img = load_image(im.path)
    guess, mode = resolve_query_camera(640, 480)
    assert mode == "unknown"
    assert guess.source == "guess"
    res = localize_image(m, img, guess.camera, intrinsics="unknown")
    assert res.success, res.reason
    assert res.camera_estimate is not None
    assert abs(res.camera_estimate.camera.fx / im.camera.fx - 1) < 0.02
    assert pose_errors(im.cam_from_world, res.cam_from_world)[0] < 0.03
    # the photo through a barrel lens nobody told us about
    k1 = -0.15
    h, w = img.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    src = undistort_pixels(np.stack([xs.ravel(), ys.ravel()], 1), im.camera,
                           np.array([k1, 0.0, 0.0, 0.0]))
    bent = cv2.remap(img, src[:, 0].reshape(h, w).astype(np.float32),
                     src[:, 1].reshape(h, w).astype(np.float32), cv2.INTER_LINEAR)
    res = localize_image(m, bent, im.camera, intrinsics="approximate")
    assert res.success, res.reason
    assert res.camera_estimate is not None
    assert abs(res.camera_estimate.k1 - k1) < 0.05
    assert pose_errors(im.cam_from_world, res.cam_from_world)[0] < 0.03


def test_query_scale_follows_the_map_camera(small: tuple[Path, Path]) -> None:
    m = load_map(small[1])
    f = m.meta["scene"]["train_focal_px"]
    cfg = dict(map_config(m.meta["config"])["localize"], match_scale="map", max_image_side=512)
    base = 512 / 640
    own = Camera(f, f, 319.5, 239.5, 640, 480)
    assert query_scale(m, own, cfg) == pytest.approx(base)
    # a 2x zoom: matched at half the scale; a half-size photo: enlarged to the map's scale
    assert query_scale(m, _scaled(own, 2.0), cfg) == pytest.approx(base / 2)
    small_cam = Camera(f / 2, f / 2, 159.5, 119.5, 320, 240)
    assert query_scale(m, small_cam, cfg) == pytest.approx(2 * base)
    # floors and caps: the longer side at least min_image_side, at most 2x enlarged
    assert query_scale(m, _scaled(own, 8.0), cfg) == pytest.approx(256 / 640)
    tiny = Camera(f / 8, f / 8, 39.5, 29.5, 80, 60)
    assert query_scale(m, tiny, cfg) == pytest.approx(2.0)
    assert query_scale(m, _scaled(own, 2.0), dict(cfg, match_scale="image")) == base


def test_bad_mode_is_refused(small: tuple[Path, Path]) -> None:
    scene, map_dir = small
    m = load_map(map_dir)
    im = read_scene(scene).split("query")[0]
    with pytest.raises(InvalidInputError, match="intrinsics must be one of"):
        localize_image(m, load_image(im.path), im.camera, intrinsics="fuzzy")  # type: ignore[arg-type]


def test_batch_lines_without_intrinsics(small: tuple[Path, Path], tmp_path: Path) -> None:
    scene, map_dir = small
    im = read_scene(scene).split("query")[0]
    lst = tmp_path / "q.txt"
    lst.write_text(f"{im.path}\n")
    with pytest.raises(InvalidInputError, match="intrinsics unknown"):
        read_query_list(lst)
    queries = read_query_list(lst, bare=True)
    assert queries[0].fx == 0.0
    [(_, res, err)] = list(localize_batch(load_map(map_dir), queries))
    assert err is None
    assert res is not None
    assert res.success, res.reason
    assert res.camera_estimate is not None
