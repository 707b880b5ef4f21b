"""core/eval/visualize.py, core/map/preview.py, core/eval/plots.py and their commands
(scanloc visualize,
evaluate --plot, plot-cdf) on one small synthetic map."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from core.build.mapbuild import build_map
from core.cli.main import main
from core.datasets.synthetic import make_demo_scene
from core.errors import InvalidInputError, MapFormatError, SceneFormatError
from core.eval.visualize import RenderedView, render_localization
from core.geometry import Pose
from core.io.clouds import PointCloud
from core.io.scenes import SceneImage, load_image, read_scene
from core.map.mapio import load_map, load_preview
from core.map.preview import PREVIEW_MAX_POINTS, map_cloud
from core.query.localize import LocalizationResult, localize_image
from tests.tiers import builds_map

# tests/app/conftest.py's small scene and build with a 2 cm cloud, without the calibration
# stage: ~15 s on 2 cores (30 s on a loaded machine), both queries localized with 30+ inliers
SCENE: dict[str, Any] = {"n_train": 16, "n_query": 2, "point_spacing": 0.02}
BUILD: dict[str, Any] = {
    "features3d": {"voxel_size": 0.02, "max_keypoints": 3000}, "calibrate": {"enabled": False},
    "matcher": {"grid_max_samples": 20000,
                "coarse": {"max_splits": [255], "positive_weight": [4.0]},
                "fine": {"n_trees": [10], "max_splits": [1023], "positive_weight": [1.0]}},
}


@dataclass(frozen=True)
class Small:
    scene: Path
    map_dir: Path
    query: SceneImage
    image: np.ndarray
    result: LocalizationResult
    cloud: PointCloud
    view: RenderedView


@pytest.fixture(scope="module")
@builds_map
def small(tmp_path_factory: pytest.TempPathFactory) -> Small:
    root = tmp_path_factory.mktemp("visualize")
    make_demo_scene(root / "scene", seed=0, config=SCENE)
    build_map(root / "scene", root / "maps" / "small", preset="fast", overrides=BUILD,
              work_dir=root / "work")
    m = load_map(root / "maps" / "small")
    tries = [(q, load_image(q.path)) for q in read_scene(root / "scene").split("query")]
    # the query localized with the most inliers (both are, with 30+, as built here)
    (q, img), res = max(((t, localize_image(m, t[1], t[0].camera)) for t in tries),
                        key=lambda qr: qr[1].num_inliers if qr[1].success else -1)
    assert res.success
    cloud = map_cloud(root / "maps" / "small")
    return Small(root / "scene", root / "maps" / "small", q, img, res, cloud,
                 render_localization(cloud, img, q.camera, res))


def _depth_agreement(view: RenderedView, res: LocalizationResult, pose: Pose) -> float:
    """Fraction of the inliers whose pixel in the render holds their depth under ``pose``
    within a splat's tolerance (3 cm or 2 % of the depth)."""
    assert res.inlier_points2d is not None
    assert res.inlier_points3d is not None
    z = pose.transform(res.inlier_points3d)[:, 2]
    px = np.rint(res.inlier_points2d).astype(int)
    d = view.depth[px[:, 1], px[:, 0]]
    return float(np.mean(np.abs(d - z) <= np.maximum(0.03, 0.02 * z)))  # NaN: False


def test_render_depth_at_the_inliers_is_their_depth(small: Small) -> None:
    v, res, cam = small.view, small.result, small.query.camera
    assert res.cam_from_world is not None
    assert res.inlier_points2d is not None
    assert len(res.inlier_points2d) >= 20
    assert v.camera == cam  # a 640x480 photo is drawn at its own size
    assert v.depth.shape == (cam.height, cam.width)
    assert v.depth.dtype == np.float32
    assert np.mean(np.isfinite(v.depth)) > 0.95  # the room fills the view
    assert _depth_agreement(v, res, res.cam_from_world) >= 0.9
    # the same inliers against a render 30 cm further forward: the test can fail
    pose = res.cam_from_world
    ahead = Pose(pose.R, pose.t - np.array([0.0, 0.0, 0.3]))
    moved = render_localization(small.cloud, small.image, cam, replace(res, cam_from_world=ahead))
    assert _depth_agreement(moved, res, pose) < 0.2


def test_picture_is_photo_render_overlay_and_decodes(small: Small) -> None:
    v, cam = small.view, small.query.camera
    png = cv2.imdecode(np.frombuffer(v.png, np.uint8), cv2.IMREAD_COLOR)
    assert png is not None
    assert np.array_equal(png, v.image)
    h, w = cam.height, cam.width
    assert v.image.shape[1] == 3 * w
    assert h < v.image.shape[0] < h + 60
    below_label = slice(h // 4, h)
    assert np.array_equal(v.image[below_label, :w], small.image[below_label])  # photo as is
    render = v.image[:h, w:2 * w]
    filled = np.isfinite(v.depth)
    # rendered pixels carry the cloud's colours: near the photo's, far from the empty colour
    diff = np.abs(render[below_label].astype(int) - small.image[below_label].astype(int))
    assert np.median(diff[filled[below_label]]) < 40
    overlay = v.image[below_label, 2 * w:]
    assert not np.array_equal(overlay, small.image[below_label])  # dimmed, with markers


def test_geo_origin_cloud_renders_the_same(small: Small) -> None:
    """A georeferenced map: the cloud in the map frame (scan - origin), the result in the
    scan frame; the picture is the same."""
    o = np.array([0.5, -0.25, 0.125])  # exact in float32, so the shifted cloud is exact
    shifted = PointCloud(small.cloud.xyz - o.astype(np.float32), small.cloud.rgb, o)
    v = render_localization(shifted, small.image, small.query.camera, small.result)
    both = np.isfinite(v.depth) & np.isfinite(small.view.depth)
    assert np.mean(both) > 0.95
    assert np.mean(np.abs(v.depth[both] - small.view.depth[both]) < 1e-3) > 0.99


def test_failed_result_is_the_captioned_photo(small: Small) -> None:
    cam = small.query.camera
    short = LocalizationResult(False, None, 120, 0, 2, 0, 0.0, "too few 2D-3D matches (2)")
    v = render_localization(small.cloud, small.image, cam, short)
    h, w = cam.height, cam.width
    assert v.image.shape[1] == w
    assert v.image.shape[0] > h
    assert np.array_equal(v.image[h // 4:h], small.image[h // 4:h])
    assert np.all(np.isnan(v.depth))
    assert v.depth.shape == (h, w)
    caption = v.image[h:]
    assert caption.max() > 200  # text is drawn
    long = replace(short, reason="no pose consistent with enough matches " * 6)
    assert render_localization(small.cloud, small.image, cam, long).image.shape[0] \
        > v.image.shape[0]  # a long reason wraps onto more lines


def test_large_photo_is_drawn_downscaled(small: Small) -> None:
    v = render_localization(small.cloud, small.image, small.query.camera, small.result,
                            max_side=320)
    assert v.camera.width == 320
    assert v.depth.shape == (240, 320)
    assert v.image.shape[1] == 3 * 320
    with pytest.raises(InvalidInputError, match="max_side"):
        render_localization(small.cloud, small.image, small.query.camera, small.result,
                            max_side=0)
    with pytest.raises(InvalidInputError, match="differs from the image"):
        render_localization(small.cloud, small.image[:100], small.query.camera, small.result)


def _strip_preview(src: Path, dst: Path, scene_path: str | None = None) -> Path:
    """A copy of map ``src`` as built before previews (no preview.npz), its scene moved."""
    shutil.copytree(src, dst)
    (dst / "preview.npz").unlink()
    meta = json.loads((dst / "map.json").read_text())
    del meta["files"]["preview.npz"]
    if scene_path is not None:
        meta["scene"]["path"] = scene_path
    (dst / "map.json").write_text(json.dumps(meta))
    return dst


def test_build_writes_a_preview_and_old_maps_fall_back(small: Small, tmp_path: Path) -> None:
    p = load_preview(small.map_dir)
    assert p is not None
    assert p.xyz.dtype == np.float32
    assert p.rgb.dtype == np.uint8
    n_scene = json.loads((small.map_dir / "map.json").read_text())["scene"]["n_points"]
    assert 0 < len(p) <= min(n_scene, PREVIEW_MAX_POINTS)
    old = _strip_preview(small.map_dir, tmp_path / "old")
    load_map(old)  # still a valid map
    assert load_preview(old) is None
    assert len(map_cloud(old)) == len(p)  # the scene's cloud, thinned the same way
    gone = _strip_preview(small.map_dir, tmp_path / "gone", str(tmp_path / "nowhere"))
    with pytest.raises(SceneFormatError, match="--cloud PATH"):
        map_cloud(gone)
    cloud_file = next(small.scene.glob("cloud.*"))
    assert len(map_cloud(gone, cloud_file)) == len(p)
    bad = tmp_path / "bad"
    shutil.copytree(small.map_dir, bad)
    (bad / "preview.npz").write_bytes(b"not an npz")
    with pytest.raises(MapFormatError, match="checksum"):
        map_cloud(bad)


def _query_args(q: SceneImage) -> list[str]:
    c = q.camera
    return [str(q.path), "--fx", str(c.fx), "--fy", str(c.fy), "--cx", str(c.cx),
            "--cy", str(c.cy)]


def test_cli_visualize_writes_the_png_and_prints_the_pose(
        small: Small, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "view.png"
    code = main(["visualize", str(small.map_dir), *_query_args(small.query), "--out", str(out),
                 "--max-side", "320"])
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["success"]
    assert doc["num_inliers"] > 0
    img = cv2.imread(str(out))
    assert img is not None
    assert img.shape[1] == 3 * 320


@pytest.mark.parametrize(("extra", "match"), [
    (["--out", "/nonexistent/dir/view.png"], "cannot write /nonexistent"),
    (["--out", "v.png", "--fx", "500"], "fx and fy together"),
    (["--out", "v.png", "--cloud", "/nonexistent/cloud.ply"], "point cloud not found"),
])
def test_cli_visualize_bad_input_is_one_error_line(
        small: Small, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
        match: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    args = [str(small.query.path)] if "--fx" in extra else _query_args(small.query)
    assert main(["visualize", str(small.map_dir), *args, *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("scanloc: error:")
    assert match in err[0]


def _run(pos: list[float | None], rot: list[float | None]) -> dict[str, Any]:
    return {"summary": {}, "queries": [{"position_error_m": p, "rotation_error_deg": r}
                                       for p, r in zip(pos, rot, strict=True)]}


def test_plot_cdf_of_two_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_run([0.01, 0.02, 0.04, None], [0.3, 0.5, 1.0, None])))
    b.write_text(json.dumps(_run([0.02, 0.03, 0.2, 0.5], [0.5, 1.0, 4.0, 10.0])))
    out = tmp_path / "cdf.png"
    assert main(["plot-cdf", str(a), str(b), "--labels", "A", "B", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None
    assert img.shape[:2] == (460, 1000)
    assert main(["plot-cdf", str(a), str(b), "--labels", "A", "--out", str(out)]) == 2
    (tmp_path / "c.json").write_text('{"summary": {}}')
    assert main(["plot-cdf", str(tmp_path / "c.json"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2
    assert "2 runs" in err[0]
    assert "no queries" in err[1]


def test_evaluate_plot(small: Small, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "cdf.png"
    assert main(["evaluate", str(small.map_dir), str(small.scene), "--plot", str(out)]) == 0
    assert cv2.imread(str(out)) is not None


def test_plotting_without_matplotlib_is_one_error_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    (tmp_path / "a.json").write_text(json.dumps(_run([0.01], [0.1])))
    assert main(["plot-cdf", str(tmp_path / "a.json"), "--out", str(tmp_path / "c.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("scanloc: error:")
    assert "pip install" in err[0]
