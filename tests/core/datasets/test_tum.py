"""TUM RGB-D importer (issue 13): association, pose convention, interpolation, selection,
undistortion, the fused cloud and the command line, on the fake sequence of fake_tum.py."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.cli import main as cli
from core.datasets.synthetic import make_world, render
from core.datasets.tum import (
    CAMERAS,
    Trajectory,
    TumImportReport,
    Undistorter,
    associate,
    associate_frames,
    camera_for,
    import_tum,
    pose_from_tum,
    select,
)
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import project
from core.io.scenes import read_scene
from tests.core.datasets.fake_tum import FR3, ROOM, FakeTum, write_fake_tum

pytestmark = pytest.mark.slow  # renders a fake TUM sequence: ~3 s


@pytest.fixture(scope="module")
def fake(tmp_path_factory: pytest.TempPathFactory) -> FakeTum:
    return write_fake_tum(tmp_path_factory.mktemp("tum"), seed=2)


@pytest.fixture(scope="module")
def imported(fake: FakeTum, tmp_path_factory: pytest.TempPathFactory
             ) -> tuple[Path, TumImportReport]:
    dst = tmp_path_factory.mktemp("tum_scene") / "scene"
    stages: list[str] = []
    rep = import_tum(fake.root, dst, "0:10", "10:12", voxel_size=0.02,
                     progress=lambda s, f: stages.append(s))
    assert set(stages) == {"fusion", "writing"}
    return dst, rep


def test_associate_is_one_to_one_closest_first() -> None:
    """TUM's associate.py: the closest pair wins, each stamp is used once, 0.02 s at most."""
    a = np.array([0.0, 0.010, 1.0, 2.0])
    b = np.array([0.006, 1.019, 1.03, 2.5])
    assert associate(a, b) == [(1, 0), (2, 1)]  # 0.0 loses 0.006 to 0.010; 2.0 has none
    # 0.010 is closest to 0.012, which leaves 0.006 to 0.0 (not both to their nearest)
    assert associate(np.array([0.0, 0.010]), np.array([0.006, 0.012])) == [(0, 0), (1, 1)]


def test_associate_max_dt_is_strict() -> None:
    assert associate(np.array([0.0, 1.0]), np.array([0.02, 1.0199])) == [(1, 1)]


def test_pose_from_tum_is_world_from_cam() -> None:
    """A camera at (1, 2, 3) turned 90 deg about x (q = (sin 45, 0, 0, cos 45)): its optical
    axis (camera z) points along world -y, so the world point (1, 0, 3), 2 m along it, is at
    x_cam = (0, 0, 2); world +z is camera +y (down in the image)."""
    s = np.sqrt(0.5)
    pose = pose_from_tum(np.array([1.0, 2.0, 3.0]), np.array([s, 0.0, 0.0, s]))
    np.testing.assert_allclose(pose.center, [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(pose.R @ [1.0, 0.0, 3.0] + pose.t, [0, 0, 2], atol=1e-12)
    np.testing.assert_allclose(pose.R @ [1.0, 2.0, 4.0] + pose.t, [0, 1, 0], atol=1e-12)
    flipped = pose_from_tum(np.array([1.0, 2.0, 3.0]), np.array([-s, 0.0, 0.0, -s]))
    np.testing.assert_allclose(flipped.R, pose.R, atol=1e-12)


def test_trajectory_interpolates_or_takes_the_nearest() -> None:
    rot = Rotation.from_rotvec([[0, 0, 0.0], [0, 0, 0.01], [0, 0, 0.03]])
    traj = Trajectory(np.array([0.0, 0.01, 0.5]), np.array([[0, 0, 0], [0.01, 0, 0],
                                                            [1.0, 0, 0]]), rot)
    p, q, r, s = traj.poses_at(np.array([0.004, -0.015, 0.3, 0.49]))
    assert p is not None
    assert q is not None
    assert s is not None
    np.testing.assert_allclose(p.center, [0.004, 0, 0], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_matrix(p.R.T).as_rotvec(), [0, 0, 0.004],
                               atol=1e-12)
    np.testing.assert_allclose(q.center, [0, 0, 0], atol=1e-12)  # before the first: nearest
    assert r is None  # 0.29 s from any sample
    np.testing.assert_allclose(s.center, [1, 0, 0], atol=1e-12)  # bracket too wide: nearest


def test_association_of_the_fake_sequence(fake: FakeTum) -> None:
    frames, counts = associate_frames(fake.root)
    assert counts == {"n_rgb": 14, "n_without_depth": 1, "n_without_pose": 1}
    assert [f.t for f in frames] == pytest.approx(fake.t_rgb, abs=1e-9)
    assert [f.t_depth for f in frames] == pytest.approx(fake.t_depth, abs=1e-9)
    assert frames[3].depth == f"depth/{fake.t_depth[3]:.6f}.png"  # the closer of two
    assert fake.no_depth not in [f.t for f in frames]
    assert fake.no_pose not in [f.t for f in frames]
    for f, truth in zip(frames, fake.poses, strict=True):  # interpolated: exact
        np.testing.assert_allclose(f.pose.center, truth.center, atol=1e-6)
        np.testing.assert_allclose(f.pose.R, truth.R, atol=1e-6)
    nearest = Trajectory(np.array([0.0]), fake.poses[0].center[None], Rotation.identity(1))
    assert nearest.poses_at(np.array([0.5]))[0] is None


def test_selection_by_index_and_by_time(fake: FakeTum) -> None:
    frames, _ = associate_frames(fake.root)
    idx = [f.index for f in select("0:10:3", frames, "train")]
    assert idx == [0, 3, 6, 9]
    assert [f.index for f in select("10:", frames, "query")] == [10, 11]
    assert [f.index for f in select("10:99", frames, "query")] == [10, 11]  # stop clipped
    assert [f.index for f in select("0s:4.9s:2", frames, "train")] == [0, 2, 4, 6, 8]
    assert [f.index for f in select("4.9s:", frames, "query")] == [10, 11]
    assert [f.index for f in select("1.2s:2.6s", frames, "query")] == [3, 4, 5]
    for bad in ("1s:2s:x", "2s:1s", "5s", "-1s:2s", "as:2s", "0:2:0"):
        with pytest.raises(InvalidInputError):
            select(bad, frames, "train")
    with pytest.raises(InvalidInputError, match="selects no frames of the 12"):
        select("20:30", frames, "train")


def test_import_poses_splits_and_names(fake: FakeTum,
                                       imported: tuple[Path, TumImportReport]) -> None:
    dst, rep = imported
    assert (rep.n_train, rep.n_query, rep.n_rgb, rep.n_associated) == (10, 2, 14, 12)
    assert (rep.n_without_depth, rep.n_without_pose) == (1, 1)
    assert rep.camera == "fr3"
    assert not rep.undistorted
    assert rep.color_intrinsics == (535.4, 539.2, 320.1, 247.6)
    assert 0 < rep.max_depth_dt_s <= 0.012
    scene = read_scene(dst)
    assert [im.file for im in scene.split("query")] == [
        f"images/rgb/{t:.6f}.png" for t in fake.t_rgb[10:]]
    assert len(scene.split("train")) == 10
    for im, truth in zip(scene.images, fake.poses, strict=True):
        assert im.path.is_file()
        assert (im.camera.fx, im.camera.cy, im.camera.width) == (535.4, 247.6, 640)
        np.testing.assert_allclose(im.cam_from_world.R, truth.R, atol=1e-6)
        np.testing.assert_allclose(im.cam_from_world.t, truth.t, atol=1e-6)
    doc = json.loads((dst / "cameras.json").read_text())
    assert [r["index"] for r in doc["images"]] == list(range(12))
    assert doc["images"][3]["depth_timestamp"] == pytest.approx(fake.t_depth[3], abs=1e-9)


def test_the_cloud_lies_on_the_rendered_surfaces_with_their_colours(
        imported: tuple[Path, TumImportReport]) -> None:
    """Projected into a training view, the visible cloud points are at the rendered depth
    and have the rendered colour (registered depth, same pixel)."""
    dst, rep = imported
    scene = read_scene(dst)
    cloud = scene.load_cloud()
    assert len(cloud) == rep.n_points > 10000
    world = make_world(2, ROOM)
    for im in scene.split("train")[::4]:
        rgb, z_true, _ = render(world, FR3, im.cam_from_world)
        uv, z = project(im.camera.K, im.cam_from_world, cloud.xyz)
        ui = np.round(np.where((z > 0.1)[:, None], uv, -1.0)).astype(int)
        m = (z > 0.1) & (ui[:, 0] >= 0) & (ui[:, 0] < 640) & (ui[:, 1] >= 0) & (ui[:, 1] < 480)
        zt = z_true[ui[m, 1], ui[m, 0]]
        vis = np.abs(z[m] - zt) < 0.03
        assert vis.sum() > 5000
        assert np.median(np.abs(z[m][vis] - zt[vis])) < 0.004
        grey = cloud.rgb[m][vis].astype(float) @ [0.299, 0.587, 0.114]
        img = rgb[ui[m, 1], ui[m, 0]][vis].astype(float) @ [0.299, 0.587, 0.114]
        assert np.corrcoef(grey, img)[0, 1] > 0.9


def test_undistorter_moves_pixels_as_opencv_undistorts_points() -> None:
    """fr1: a dot at a raw (distorted) pixel lands where cv2.undistortPoints puts it in the
    written pinhole camera; a depth dot keeps its exact value (nearest neighbour)."""
    cam = CAMERAS["fr1"]
    und = Undistorter(cam)
    assert und.active
    assert und.camera.fx > cam.fx
    raw_uv = np.array([[60.0, 50.0], [600.0, 420.0], [320.0, 240.0]])
    ideal = cv2.undistortPoints(raw_uv[:, None], cam.K, np.array(cam.dist),
                                P=und.camera.K)[:, 0]
    for (u, v), (ue, ve) in zip(raw_uv.astype(int), ideal, strict=True):
        img = np.zeros((480, 640, 3), np.uint8)
        cv2.circle(img, (int(u), int(v)), 3, (255, 255, 255), -1)
        out = und(img)[:, :, 0].astype(float)
        ys, xs = np.nonzero(out > 100)
        assert abs(xs.mean() - ue) < 1.0, (u, v, ue, ve)
        assert abs(ys.mean() - ve) < 1.0, (u, v, ue, ve)
        depth = np.zeros((480, 640), np.uint16)
        depth[int(v) - 3:int(v) + 4, int(u) - 3:int(u) + 4] = 12345
        d = und(depth, nearest=True)
        assert set(np.unique(d)) == {0, 12345}
    assert not Undistorter(CAMERAS["fr3"]).active


def test_fr1_import_writes_undistorted_images(fake: FakeTum, tmp_path: Path) -> None:
    rep = import_tum(fake.root, tmp_path / "s", "0:2", "10", camera="fr1", voxel_size=0.05,
                     min_views=1)
    assert rep.undistorted
    assert rep.camera == "fr1"
    K = Undistorter(CAMERAS["fr1"]).camera
    assert rep.color_intrinsics == (K.fx, K.fy, K.cx, K.cy)
    im = read_scene(tmp_path / "s").split("query")[0]
    assert im.camera == K
    written = cv2.imread(str(im.path))
    raw = cv2.imread(str(fake.root / f"rgb/{fake.t_rgb[10]:.6f}.png"))
    assert written is not None
    assert raw is not None
    assert written.shape == raw.shape
    assert np.abs(written.astype(int) - raw).mean() > 5  # resampled, not copied


def test_camera_from_the_folder_name(fake: FakeTum, tmp_path: Path) -> None:
    assert camera_for(fake.root).name == "fr3"
    assert camera_for(tmp_path / "rgbd_dataset_freiburg1_xyz").name == "fr1"
    assert camera_for(tmp_path / "anything", "fr2") == CAMERAS["fr2"]
    with pytest.raises(InvalidInputError, match="--camera"):
        camera_for(tmp_path / "my_sequence")
    with pytest.raises(InvalidInputError, match="unknown TUM camera"):
        camera_for(fake.root, "kinect2")


def _copy(fake: FakeTum, tmp_path: Path) -> Path:
    src = tmp_path / fake.root.name
    shutil.copytree(fake.root, src)
    return src


@pytest.mark.parametrize(("file", "text", "error", "says"), [
    ("groundtruth.txt", None, SceneFormatError, "groundtruth.txt not found"),
    ("rgb.txt", "# nothing\n", SceneFormatError, "lists nothing"),
    ("depth.txt", "1305031102.1 depth/a.png\nnot-a-time depth/b.png\n", SceneFormatError,
     "line 2: 'not-a-time' is not a finite number"),
    ("groundtruth.txt", "1305031102.1 1 2 3 0 0 0\n", SceneFormatError,
     "line 1: expected 8 fields"),
    ("groundtruth.txt", "1305031102.1 1 2 3 0 0 0 0\n", SceneFormatError, "zero quaternion"),
    ("rgb.txt", "1305031102.1 ../../etc/passwd\n", SceneFormatError, "not inside the folder"),
])
def test_bad_sequence_files(fake: FakeTum, tmp_path: Path, file: str, text: str | None,
                            error: type[Exception], says: str) -> None:
    src = _copy(fake, tmp_path)
    if text is None:
        (src / file).unlink()
    else:
        (src / file).write_text(text)
    with pytest.raises(error, match=says):
        import_tum(src, tmp_path / "scene", "0:10", "10:12")
    assert not (tmp_path / "scene").exists()


def test_overlap_and_missing_images(fake: FakeTum, tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=r"both train and query, e\.g\. index 9"):
        import_tum(fake.root, tmp_path / "scene", "0:10", "9:12")
    src = _copy(fake, tmp_path)
    (src / f"depth/{fake.t_depth[4]:.6f}.png").unlink()
    with pytest.raises(SceneFormatError, match="1 selected image files are missing"):
        import_tum(src, tmp_path / "scene", "0:10", "10:12")


def test_cli_import_tum(fake: FakeTum, tmp_path: Path,
                        capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["import-tum", str(fake.root), str(tmp_path / "s"), "--train", "0s:4.9s:3",
                   "--query", "4.9s:", "--voxel-size", "0.05"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["n_train"], out["n_query"], out["camera"]) == (4, 2, "fr3")
    rc = cli.main(["import-tum", str(tmp_path / "nope"), str(tmp_path / "t"), "--camera",
                   "fr1", "--train", "0:2", "--query", "3"])
    assert rc == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if not ln.startswith("[")]
    assert len(err) == 1, err
    assert err[0].startswith("scanloc: error: "), err
    assert "TUM sequence folder not found" in err[0]
