"""End to end on a small synthetic scene: build a map, localize the held-out queries."""

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.build.mapbuild import build_map
from core.datasets.synthetic import make_demo_scene
from core.errors import InvalidInputError
from core.eval.evaluate import evaluate
from core.geometry import Camera, project
from core.io.scenes import load_image, read_scene
from core.map.mapio import load_map
from core.metrics import pose_errors
from core.pose.estimate import estimate_pose
from core.query.config import map_config
from core.query.localize import localize_image, match_image
from tests.tiers import builds_map

SMALL_SCENE = {"n_train": 24, "n_query": 4, "point_spacing": 0.012}
SMALL_MATCHER: dict[str, Any] = {"features3d": {"max_keypoints": 4000}, "matcher": {
    "grid_max_samples": 20000,
    "coarse": {"max_splits": [255], "positive_weight": [4.0]},
    "fine": {"n_trees": [12], "max_splits": [2047], "positive_weight": [1.0, 2.0]},
}}


@pytest.fixture(scope="module")
@builds_map
def small_map(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("e2e")
    make_demo_scene(root / "scene", seed=3, config=SMALL_SCENE)
    build_map(root / "scene", root / "maps" / "small", preset="fast", overrides=SMALL_MATCHER)
    return root / "scene", root / "maps" / "small"


def test_fast_preset_localizes_all_queries(small_map):
    scene, map_dir = small_map
    res = evaluate(load_map(map_dir), scene)
    s = res["summary"]
    assert s["localized_fraction"] == 1.0
    assert s["median_position_m"] < 0.02
    assert s["median_rotation_deg"] < 0.5
    assert all(q["num_inliers"] >= 12 and 0.0 < q["confidence"] <= 1.0 for q in res["queries"])


def test_fast_preset_indexes_every_training_descriptor(small_map):
    m = load_map(small_map[1])
    assert m.candidates is not None
    assert len(m.candidates.kp3d) == m.meta["stats"]["n_positives"]


def test_evaluate_every_nth_query(small_map):
    scene, map_dir = small_map
    m = load_map(map_dir)
    files = [im.file for im in read_scene(scene).split("query")]
    res = evaluate(m, scene, every=2)
    assert [q["file"] for q in res["queries"]] == files[::2]
    with pytest.raises(InvalidInputError, match="every"):
        evaluate(m, scene, every=0)


def test_paper_mode_exhaustive_matching_localizes(small_map):
    scene, map_dir = small_map
    # the same map queried the paper's way: every (2D, 3D) pair through both stages
    m = load_map(map_dir)
    im = read_scene(scene).split("query")[0]
    res = localize_image(m, load_image(im.path), im.camera, {"candidates": {"enabled": False}})
    assert res.success
    assert res.num_scored_pairs > 0
    dp, dr = pose_errors(im.cam_from_world, res.cam_from_world)
    assert dp < 0.05
    assert dr < 1.0


@pytest.mark.parametrize("max_side", [0, 480])
def test_inlier_pixels_are_in_the_input_image(small_map, max_side):
    # with downscaled SIFT (max_image_side) the pose and inlier pixels still refer to the
    # caller's image and intrinsics
    scene, map_dir = small_map
    im = read_scene(scene).split("query")[0]
    res = localize_image(load_map(map_dir), load_image(im.path), im.camera,
                         {"localize": {"max_image_side": max_side}})
    assert res.success
    assert res.inlier_points2d is not None
    assert res.inlier_points3d is not None
    uv, _ = project(im.camera.K, im.cam_from_world, res.inlier_points3d)
    assert np.median(np.linalg.norm(uv - res.inlier_points2d, axis=1)) < 4.0
    assert res.inlier_points2d[:, 0].max() > 0.6 * im.camera.width


def test_match_image_then_pose_is_localize_image(small_map):
    # the matching steps alone (what evaluations over pose seeds reuse) plus the pose stage
    # give exactly localize_image's pose without the guided refinement; another seed gives
    # another sample of the same pose
    scene, map_dir = small_map
    m = load_map(map_dir)
    im = read_scene(scene).split("query")[1]
    img = load_image(im.path)
    ov = {"localize": {"max_image_side": 480}, "refine": {"enabled": False}}
    res = localize_image(m, img, im.camera, ov)
    mt = match_image(m, img, im.camera, ov)
    assert mt.camera.width == 480
    assert mt.input_camera == im.camera
    assert len(mt.points2d) == res.num_matches
    assert mt.num_keypoints == res.num_keypoints
    assert np.all(mt.probability > 0.5)
    assert len(np.unique(mt.index3d)) == len(mt.index3d)
    assert np.allclose(mt.points3d, m.xyz[mt.index3d])
    cfg = map_config(m.meta["config"])["pose"]
    est = estimate_pose(mt.points2d, mt.points3d, mt.camera, cfg, prior=mt.probability)
    assert est is not None
    assert res.cam_from_world is not None
    assert np.array_equal(est.cam_from_world.R, res.cam_from_world.R)
    assert np.array_equal(est.cam_from_world.t, res.cam_from_world.t)
    other = estimate_pose(mt.points2d, mt.points3d, mt.camera, {**cfg, "seed": 7},
                          prior=mt.probability)
    assert other is not None
    assert pose_errors(est.cam_from_world, other.cam_from_world)[0] < 0.01


def test_textureless_image_fails_cleanly(small_map):
    _, map_dir = small_map
    m = load_map(map_dir)
    grey = np.full((480, 640, 3), 128, np.uint8)
    res = localize_image(m, grey, Camera(525, 525, 319.5, 239.5, 640, 480))
    assert not res.success
    assert res.cam_from_world is None
    assert res.reason


def test_camera_size_mismatch_is_an_input_error(small_map):
    _, map_dir = small_map
    with pytest.raises(InvalidInputError):
        localize_image(load_map(map_dir), np.zeros((100, 100, 3), np.uint8),
                       Camera(525, 525, 319.5, 239.5, 640, 480))


def test_build_resumes_from_stage_outputs(small_map, tmp_path):
    scene, map_dir = small_map
    work = map_dir.parent / ".small.work"
    assert (work / "features3d.npz").is_file()
    assert any((work / "pairs").iterdir())
    mtimes = {f: (work / f).stat().st_mtime_ns for f in ("features3d.npz", "matcher.npz")}
    rep = build_map(scene, tmp_path / "again", preset="fast", overrides=SMALL_MATCHER,
                    work_dir=work)
    for f, t in mtimes.items():  # reused, not recomputed
        assert (work / f).stat().st_mtime_ns == t, f
    assert rep.n_keypoints3d == load_map(map_dir).n_keypoints
    assert rep.stage_seconds["matcher"] < 5.0  # loaded, not trained
    a, b = load_map(map_dir).matcher, load_map(tmp_path / "again").matcher
    assert np.array_equal(a.fine.threshold, b.fine.threshold)
    # another matcher option retrains (and does not overwrite the first map's trees)
    other = SMALL_MATCHER | {"matcher": SMALL_MATCHER["matcher"] | {"seed": 1}}
    build_map(scene, tmp_path / "seed1", preset="fast", overrides=other, work_dir=work)
    assert (work / "matcher.npz").stat().st_mtime_ns != mtimes["matcher.npz"]


def test_guided_refinement_sharpens_the_fast_pose(small_map):
    """The fast preset stores lifted training SIFT and refines; off, the same map gives the
    pose stage's pose, and a map without the database (built before it) still localizes."""
    import dataclasses

    scene, map_dir = small_map
    m = load_map(map_dir)
    assert m.lifted is not None
    assert len(m.lifted) == m.meta["stats"]["n_lifted"] > 1000
    on = evaluate(m, scene)
    off = evaluate(m, scene, overrides={"refine": {"enabled": False}})
    assert sum(q["refined"] for q in on["queries"]) >= 3
    assert not any(q["refined"] for q in off["queries"])
    assert on["summary"]["median_position_m"] < 0.5 * off["summary"]["median_position_m"]
    assert on["summary"]["median_rotation_deg"] < off["summary"]["median_rotation_deg"]
    legacy = dataclasses.replace(m, lifted=None)
    im = read_scene(scene).split("query")[0]
    res = localize_image(legacy, load_image(im.path), im.camera)
    assert res.success
    assert res.refinement is None
    assert "refine" not in res.timings_ms


@pytest.mark.parametrize(("w", "h"), [(1024, 1), (1, 1024), (2050, 2)])
def test_scale_query_refuses_a_side_downscaled_to_zero(w, h):
    """Issue 12: an image >= 1024 x as long as wide (over 512 px) gave a 0-px side and
    cv2.resize raised; it is now an input error that names the aspect ratio."""
    from core.query.localize import scale_query

    img = np.zeros((h, w, 3), np.uint8)
    with pytest.raises(InvalidInputError, match="aspect ratio") as e:
        scale_query(img, Camera(500.0, 500.0, 0.0, 0.0, w, h), 512)
    assert e.value.details["width"] == w
    assert e.value.details["height"] == h
    # the same shape below max_side, or with no downscaling, is left alone
    out, cam = scale_query(img, Camera(500.0, 500.0, 0.0, 0.0, w, h), 0)
    assert out is img
    assert (cam.width, cam.height) == (w, h)
    img2 = np.zeros((2, 512, 3), np.uint8)
    out, cam = scale_query(img2, Camera(500.0, 500.0, 0.0, 0.0, 512, 2), 256)
    assert out.shape[:2] == (1, 256)
    assert (cam.width, cam.height) == (256, 1)


def test_fast_map_is_calibrated_and_gates_success(small_map):
    scene, map_dir = small_map
    m = load_map(map_dir)
    assert m.calibration is not None, m.meta.get("calibration_error")
    samples = m.meta["calibration"]["stats"]["samples"]
    assert samples["foreign"]["good"] == samples["shuffle"]["good"] == 0
    assert samples["holdout"]["good"] >= 3
    im = read_scene(scene).split("query")[0]
    img = load_image(im.path)
    res = localize_image(m, img, im.camera)
    assert res.success
    assert res.confidence_model == "calibrated"
    assert res.success_threshold == m.calibration.success_threshold >= 0.5
    assert res.success_threshold <= res.confidence <= 1.0
    assert res.position_sigma_m is not None
    assert 0.0 < res.position_sigma_m < 0.2
    gated = localize_image(m, img, im.camera, {"localize": {"min_confidence": 1.0}})
    assert not gated.success
    assert gated.cam_from_world is not None  # refused, but given (issue 35)
    assert pose_errors(im.cam_from_world, gated.cam_from_world)[0] == pytest.approx(
        pose_errors(im.cam_from_world, res.cam_from_world)[0])
    assert gated.to_dict()["success"] is False
    assert gated.to_dict()["camera_center"] is not None
    assert gated.confidence == pytest.approx(res.confidence)
    assert "below the success threshold" in (gated.reason or "")
    with pytest.raises(InvalidInputError, match="min_confidence"):
        localize_image(m, img, im.camera, {"localize": {"min_confidence": 1.5}})


def test_map_without_calibration_answers_with_the_heuristic(small_map, tmp_path):
    import json
    import shutil

    from core.pose.estimate import pose_confidence

    scene, map_dir = small_map
    old = tmp_path / "old"
    shutil.copytree(map_dir, old)
    doc = json.loads((old / "map.json").read_text())
    del doc["calibration"]
    (old / "map.json").write_text(json.dumps(doc))
    m = load_map(old)
    assert m.calibration is None
    im = read_scene(scene).split("query")[0]
    img = load_image(im.path)
    res = localize_image(m, img, im.camera)
    assert res.confidence_model == "heuristic"
    assert res.success_threshold == 0.5
    mt = match_image(m, img, im.camera)
    est = estimate_pose(mt.points2d, mt.points3d, mt.camera, m.config["pose"],
                        prior=mt.probability)
    assert res.confidence == pytest.approx(pose_confidence(est, len(mt.points2d)))


def test_pose_prior_keeps_the_pose_near_and_refuses_it_far(small_map):
    from core.pose.prior import PosePrior

    scene, map_dir = small_map
    m = load_map(map_dir)
    im = read_scene(scene).split("query")[1]
    img = load_image(im.path)
    c = im.cam_from_world.center
    free = localize_image(m, img, im.camera)
    near = localize_image(m, img, im.camera, prior=PosePrior.from_mapping(
        {"position": np.add(c, [0.4, 0.3, 0.0]).tolist(), "radius_m": 1.0}))
    assert free.success
    assert near.success
    assert pose_errors(im.cam_from_world, near.cam_from_world)[0] < 0.02
    far = localize_image(m, img, im.camera, prior=PosePrior.from_mapping(
        {"position": np.add(c, [3.0, 0.0, 0.0]).tolist(), "radius_m": 1.0}))
    assert not far.success  # no pose within the prior, or only a weak (wrong) one, refused
    assert far.cam_from_world is None or far.confidence < (far.success_threshold or 1.0)
    # an orientation prior narrows the 3D keypoints the matcher scores
    oriented = localize_image(m, img, im.camera, prior=PosePrior.from_mapping(
        {"position": c.tolist(), "radius_m": 0.5,
         "rotation_wxyz": im.cam_from_world.quat_wxyz.tolist(), "rotation_tolerance_deg": 10}))
    assert oriented.success
    assert oriented.num_scored_pairs < free.num_scored_pairs
    assert pose_errors(im.cam_from_world, oriented.cam_from_world)[0] < 0.02


def test_a_prior_routes_a_query_to_the_sub_maps_it_reaches(small_map):
    """A site as two sub-maps (here the map and a copy placed 100 m away): with a prior the
    far one is skipped before SIFT, and the query goes to the near one."""
    from dataclasses import replace

    from core.pose.prior import PosePrior
    from core.query.localize import prior_reaches
    from core.query.multimap import localize_in_maps

    scene, map_dir = small_map
    m = load_map(map_dir)
    far_map = replace(m, map_id="far", xyz=m.xyz + np.array([100.0, 0.0, 0.0]))
    im = read_scene(scene).split("query")[1]
    img = load_image(im.path)
    prior = PosePrior.from_mapping({"position": im.cam_from_world.center.tolist(),
                                    "radius_m": 1.0})
    assert prior_reaches(m, prior, map_config(m.meta["config"]))
    assert not prior_reaches(far_map, prior, map_config(m.meta["config"]))
    skipped = localize_image(far_map, img, im.camera, prior=prior)
    assert not skipped.success
    assert skipped.num_keypoints == 0
    assert "outside this map" in (skipped.reason or "")
    assert set(skipped.timings_ms) == {"prior", "total"}  # nothing else ran
    # prior_max_distance_m is 10 m: a 1 m ball 11.5 m above every keypoint is out of reach
    top = m.xyz.max(axis=0) + np.array([0.0, 0.0, 10.5 + 1.0 + 1e-3])
    beyond = PosePrior.from_mapping({"position": top.tolist(), "radius_m": 1.0})
    assert not prior_reaches(m, beyond, map_config(m.meta["config"]))
    assert prior_reaches(m, beyond, {"localize": {"prior_max_distance_m": 20.0}})
    both = localize_in_maps([far_map, m], img, im.camera, prior=prior)
    assert both.map_id == m.map_id
    assert both.result.success
    assert [a.reason is None for a in both.attempts()] == [False, True]
    assert pose_errors(im.cam_from_world, both.result.cam_from_world)[0] < 0.02


def test_evaluate_with_a_prior_ball(small_map):
    scene, map_dir = small_map
    m = load_map(map_dir)
    near = evaluate(m, scene, prior_ball=(1.0, 0.5, 30.0))["summary"]
    far = evaluate(m, scene, prior_ball=(1.0, 3.0))["summary"]
    assert near["localized_fraction"] == 1.0
    assert near["median_position_m"] < 0.02
    assert far["localized_fraction"] == 0.0


def test_localize_batch_pose_file_scores_like_evaluate(small_map, tmp_path):
    from core.cli.main import main
    from core.eval.evaluate import score_poses

    scene, map_dir = small_map
    out = tmp_path / "poses.txt"
    assert main(["localize-batch", str(map_dir), str(scene), "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    files = [im.file for im in read_scene(scene).split("query")]
    assert sorted(line.split()[0] for line in lines) == sorted(files)
    from core.query.batch import read_poses

    scored = score_poses(read_poses(out), scene)["summary"]
    direct = evaluate(load_map(map_dir), scene)["summary"]
    assert scored["localized_fraction"] == direct["localized_fraction"] == 1.0
    assert scored["median_position_m"] == pytest.approx(direct["median_position_m"], abs=1e-9)
    assert main(["evaluate", str(out), str(scene)]) == 0


def test_localize_batch_takes_hlocs_list_and_a_prior(small_map, tmp_path, capsys):
    """Issue 30 item 6: an hloc queries_with_intrinsics.txt (COLMAP's half-pixel principal
    point) with --image-dir, and --prior for the whole batch."""
    from core.cli.main import main

    scene, map_dir = small_map
    ims = read_scene(scene).split("query")
    lst = tmp_path / "queries_with_intrinsics.txt"
    lst.write_text("".join(
        f"{im.file} PINHOLE {im.camera.width} {im.camera.height} {im.camera.fx} "
        f"{im.camera.fy} {im.camera.cx + 0.5} {im.camera.cy + 0.5}\n" for im in ims))
    out = tmp_path / "poses.txt"
    assert main(["localize-batch", str(map_dir), str(lst), "--image-dir", str(scene),
                 "--out", str(out)]) == 0
    assert len(out.read_text().splitlines()) == len(ims)
    far = {"position": (ims[0].cam_from_world.center + np.array([50.0, 0, 0])).tolist(),
           "radius_m": 1}
    assert main(["localize-batch", str(map_dir), str(lst), "--image-dir", str(scene),
                 "--out", str(tmp_path / "far.txt"), "--prior", json.dumps(far)]) == 0
    assert (tmp_path / "far.txt").read_text() == ""
    assert main(["localize-batch", str(map_dir), str(lst), "--out", str(tmp_path / "x.txt"),
                 "--prior", "{bad"]) == 2
    assert "--prior" in capsys.readouterr().err
