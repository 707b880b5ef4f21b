"""E57 importer (issue 13): pinhole images with poses embedded in an E57 (fake_e57.py writes
them from core.datasets.synthetic's demo scene, so every pose is known exactly), the camera axis
convention, the query selection, refusals, the command line and one map built from an
imported scene."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from core.cli import main as cli
from core.datasets.e57images import (
    E57Image,
    E57ImportReport,
    e57_pose,
    import_e57,
    pose_from_e57,
    select_query,
)
from core.datasets.synthetic import make_demo_scene
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Camera, Pose, matrix_from_quat_wxyz
from core.io.scenes import Scene, load_image, read_scene
from tests.core.datasets.fake_e57 import FakeImage, encode, write_e57

SMALL = {"n_train": 8, "n_query": 2, "point_spacing": 0.03, "image_size": [320, 240],
         "focal": 262.5}


@dataclass(frozen=True)
class Fixture:
    demo: Scene  # the synthetic scene the E57 was written from
    e57: Path
    scene: Path  # the E57 imported
    report: E57ImportReport


def fake_images(demo: Scene) -> list[FakeImage]:
    """The demo scene's images as E57 pinhole images: train as JPEG, query as PNG."""
    out = []
    for im in demo.images:
        fmt = "jpg" if im.split == "train" else "png"
        out.append(FakeImage(im.path.stem, encode(load_image(im.path), fmt), fmt, im.camera,
                             im.cam_from_world))
    return out


@pytest.fixture(scope="module")
def fx(tmp_path_factory: pytest.TempPathFactory) -> Fixture:
    root = tmp_path_factory.mktemp("e57")
    make_demo_scene(root / "demo", seed=1, config=SMALL)
    demo = read_scene(root / "demo")
    cloud = demo.load_cloud()
    images = fake_images(demo)
    nopose = FakeImage("nopose", images[0].data, "jpg", images[0].camera, None)
    path = write_e57(root / "scan.e57", cloud.xyz, cloud.rgb, [*images, nopose], spherical=2,
                     visual=1)
    stages: list[str] = []
    rep = import_e57(path, root / "scene", query="query_0000,query_0001",
                     progress=lambda s, f: stages.append(s))
    assert set(stages) == {"images", "cloud"}
    return Fixture(demo, path, root / "scene", rep)


def test_pose_convention_camera_looks_along_minus_z_with_y_up() -> None:
    """An E57 camera at (1, 2, 3) with the identity rotation looks down world -z, its y axis
    (up in the image) along world +y: the point 2 m below is straight ahead (OpenCV
    (0, 0, 2)), a point further along world +y is above the image centre (OpenCV -y) and
    one along world +x is to the right."""
    pose = pose_from_e57(np.array([1.0, 0, 0, 0]), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(pose.center, [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(pose.transform(np.array([[1.0, 2.0, 1.0]])), [[0, 0, 2]],
                               atol=1e-12)
    np.testing.assert_allclose(pose.transform(np.array([[1.0, 2.5, 1.0]])), [[0, -0.5, 2]],
                               atol=1e-12)
    np.testing.assert_allclose(pose.transform(np.array([[1.5, 2.0, 1.0]])), [[0.5, 0, 2]],
                               atol=1e-12)
    # turned 90 deg about world x (q = (cos 45, sin 45, 0, 0)): E57 -z becomes world +y
    s = np.sqrt(0.5)
    pose = pose_from_e57(np.array([s, s, 0, 0]), np.zeros(3))
    np.testing.assert_allclose(pose.R[2], [0, 1, 0], atol=1e-12)  # optical axis: world +y
    np.testing.assert_allclose(pose.R[1], [0, 0, -1], atol=1e-12)  # image down: world -z


def test_e57_pose_inverts_pose_from_e57() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        t = rng.normal(size=3) * 100
        pose = pose_from_e57(q, t)
        q2, t2 = e57_pose(pose)
        np.testing.assert_allclose(matrix_from_quat_wxyz(q2), matrix_from_quat_wxyz(q),
                                   atol=1e-12)
        np.testing.assert_allclose(t2, t, atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(pose.R), 1.0, atol=1e-12)


def test_import_round_trips_poses_intrinsics_and_images(fx: Fixture) -> None:
    rep, scene = fx.report, read_scene(fx.scene)
    assert (rep.n_train, rep.n_query, rep.n_pinhole, rep.n_images2d) == (8, 2, 10, 14)
    assert rep.skipped == {"no_pose": 1, "spherical": 2, "visual_reference": 1}
    assert (rep.n_scans, rep.cloud, rep.linked) == (1, "cloud.e57", False)
    assert len(scene.images) == len(fx.demo.images)
    for got, want in zip(scene.images, fx.demo.images, strict=True):
        assert got.split == want.split
        assert got.camera == want.camera
        np.testing.assert_allclose(got.cam_from_world.R, want.cam_from_world.R, atol=1e-12)
        np.testing.assert_allclose(got.cam_from_world.t, want.cam_from_world.t, atol=1e-12)
        fmt = "jpg" if want.split == "train" else "png"
        assert got.path.suffix == f".{fmt}"
        orig = load_image(want.path)
        assert got.path.read_bytes() == encode(orig, fmt)  # the blob, written unchanged
        err = np.abs(load_image(got.path).astype(int) - orig).mean()
        assert err < (10.0 if fmt == "jpg" else 1e-9), (got.file, err)  # q95 JPEG
    doc = json.loads((fx.scene / "cameras.json").read_text())
    assert [r["name"] for r in doc["images"]] == [im.path.stem for im in fx.demo.images]
    assert [r["e57_index"] for r in doc["images"]] == list(range(10))


def test_imported_cloud_is_the_scan_in_the_file_frame(fx: Fixture) -> None:
    """The scan is stored in its own frame with a pose (fake_e57.SCAN_R, SCAN_T): the scene's
    cloud.e57 reads back in the file frame, where the image poses are."""
    got, want = read_scene(fx.scene).load_cloud(), fx.demo.load_cloud()
    assert fx.report.n_points == len(want) == len(got)
    np.testing.assert_allclose(got.xyz, want.xyz, atol=1e-5)  # float32 scan coordinates
    np.testing.assert_array_equal(got.rgb, want.rgb)


def test_link_makes_cloud_a_symlink_and_reimport_is_allowed(fx: Fixture, tmp_path: Path
                                                           ) -> None:
    dst = tmp_path / "s"
    rep = import_e57(fx.e57, dst, query="8:", link=True)
    assert rep.linked
    assert (dst / "cloud.e57").is_symlink()
    assert (dst / "cloud.e57").resolve() == fx.e57.resolve()
    rep = import_e57(fx.e57, dst, query="::4")  # again, now copying: replaces the link
    assert not (dst / "cloud.e57").is_symlink()
    assert (rep.n_train, rep.n_query) == (7, 3)
    assert [im.split for im in read_scene(dst).images][:5] == ["query", *["train"] * 3, "query"]


def _images(n: int) -> list[E57Image]:
    cam = Camera(100.0, 100.0, 10.0, 10.0, 20, 20)
    pose = Pose(np.eye(3), np.zeros(3))
    return [E57Image(i + 3, f"img{i}", cam, pose, "jpg", 1) for i in range(n)]


def test_select_query() -> None:
    ims = _images(10)
    assert select_query(None, ims) == set()
    assert select_query(" ", ims) == set()
    assert select_query("::4", ims) == {0, 4, 8}
    assert select_query("2:5", ims) == {2, 3, 4}
    assert select_query("7", ims) == {7}
    assert select_query("8:100", ims) == {8, 9}  # stop clipped
    assert select_query("img1, img9", ims) == {1, 9}
    with pytest.raises(InvalidInputError, match="selects none of the 10"):
        select_query("12:", ims)
    with pytest.raises(InvalidInputError, match="no pinhole image named 'img10'"):
        select_query("img1,img10", ims)
    with pytest.raises(InvalidInputError, match="step must be positive"):
        select_query("::0", ims)


def test_refuses_a_query_of_every_image_and_a_second_cloud(fx: Fixture, tmp_path: Path
                                                          ) -> None:
    with pytest.raises(InvalidInputError, match="selects all 10 pinhole images"):
        import_e57(fx.e57, tmp_path / "a", query="0:")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "cloud.ply").write_text("ply\n")
    with pytest.raises(InvalidInputError, match=r"already holds cloud\.ply"):
        import_e57(fx.e57, tmp_path / "b")


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    rc = cli.main(argv)
    err = [ln for ln in capsys.readouterr().err.splitlines() if not ln.startswith("[")]
    return rc, err


def test_cli_imports(fx: Fixture, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["import-e57", str(fx.e57), str(tmp_path / "s"), "--query", "query_0001"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["n_train"], out["n_query"], out["skipped"]["spherical"]) == (9, 1, 2)
    assert [im.file for im in read_scene(tmp_path / "s").split("query")] == \
        ["images/e57_0009.png"]


def test_cli_e57_without_images_is_one_error_line(fx: Fixture, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    cloud = fx.demo.load_cloud()
    path = write_e57(tmp_path / "bare.e57", cloud.xyz, cloud.rgb, [])
    rc, err = _run(["import-e57", str(path), str(tmp_path / "s")], capsys)
    assert rc == 2
    assert len(err) == 1, err
    assert err[0].startswith("scanloc: error: "), err
    assert "has no images" in err[0], err
    assert "pinhole photos with their poses" in err[0]
    assert not (tmp_path / "s").exists()  # nothing written


def test_spherical_only_is_refused_naming_what_is_there(fx: Fixture, tmp_path: Path) -> None:
    cloud = fx.demo.load_cloud()
    path = write_e57(tmp_path / "pano.e57", cloud.xyz, cloud.rgb, [], spherical=3, visual=1)
    with pytest.raises(SceneFormatError, match=r"4 images, none pinhole with a pose "
                                               r"\(3 spherical, 1 visual reference\)"):
        import_e57(path, tmp_path / "s")


def test_truncated_or_missing_e57_is_one_error_line(fx: Fixture, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]
                                                    ) -> None:
    data = fx.e57.read_bytes()
    bad = tmp_path / "cut.e57"
    bad.write_bytes(data[: len(data) * 2 // 3])
    rc, err = _run(["import-e57", str(bad), str(tmp_path / "s")], capsys)
    assert rc == 2
    assert len(err) == 1, err
    assert f"cannot read E57 file {bad}" in err[0], err
    flipped = bytearray(data)  # same length, an image blob's bytes changed: its checksum
    at = flipped.find(b"\xff\xd8\xff") + 500
    flipped[at:at + 100] = bytes(b ^ 0x5A for b in flipped[at:at + 100])
    bad.write_bytes(bytes(flipped))
    rc, err = _run(["import-e57", str(bad), str(tmp_path / "s")], capsys)
    assert rc == 2
    assert len(err) == 1, err
    assert "checksum mismatch" in err[0], err
    rc, err = _run(["import-e57", str(tmp_path / "nope.e57"), str(tmp_path / "s")], capsys)
    assert rc == 2
    assert len(err) == 1, err
    assert "E57 file not found" in err[0], err


def test_bad_blob_and_bad_intrinsics_are_refused(fx: Fixture, tmp_path: Path) -> None:
    cloud = fx.demo.load_cloud()
    im = fake_images(fx.demo)[0]
    junk = FakeImage("junk", b"\xff\xd8 not a jpeg", "jpg", im.camera, im.pose)
    path = write_e57(tmp_path / "junk.e57", cloud.xyz, cloud.rgb, [im, junk])
    with pytest.raises(SceneFormatError, match=r"/images2D/1 \(junk\): the JPG blob does not"):
        import_e57(path, tmp_path / "s")
    c = im.camera
    small = FakeImage("small", im.data, "jpg", Camera(c.fx, c.fy, c.cx, c.cy, 64, 48), im.pose)
    path = write_e57(tmp_path / "small.e57", cloud.xyz, cloud.rgb, [small])
    with pytest.raises(SceneFormatError, match="the image is 320 x 240 px, its "
                                               "pinholeRepresentation says 64 x 48"):
        import_e57(path, tmp_path / "t")


def test_scan_without_colour_or_intensity_is_refused(fx: Fixture, tmp_path: Path) -> None:
    cloud = fx.demo.load_cloud()
    path = write_e57(tmp_path / "xyz.e57", cloud.xyz, None, fake_images(fx.demo)[:2])
    with pytest.raises(SceneFormatError, match=r"neither colour .* nor intensity"):
        import_e57(path, tmp_path / "s")
    grey = cloud.rgb.mean(axis=1)  # intensity alone is enough
    path = write_e57(tmp_path / "int.e57", cloud.xyz, None, fake_images(fx.demo)[:2],
                     intensity=grey)
    assert import_e57(path, tmp_path / "t").n_points == len(cloud)


def test_anisotropic_pixels_give_fx_and_fy(fx: Fixture, tmp_path: Path) -> None:
    cloud = fx.demo.load_cloud()
    im = fake_images(fx.demo)[0]
    cam = Camera(300.0, 250.0, 150.2, 121.7, 320, 240)
    path = write_e57(tmp_path / "a.e57", cloud.xyz, cloud.rgb,
                     [FakeImage("a", im.data, "jpg", cam, im.pose)])
    import_e57(path, tmp_path / "s")
    got = read_scene(tmp_path / "s").images[0].camera
    np.testing.assert_allclose([got.fx, got.fy, got.cx, got.cy], [300, 250, 150.2, 121.7],
                               rtol=1e-12)


@pytest.mark.slow
def test_map_from_imported_scene_localizes_its_queries(tmp_path: Path) -> None:
    """End to end: a demo room written as an E57 (JPEG train photos), imported, a map built
    from its train split localizes the held-out queries within 2 cm. A wrong axis
    convention would give the map wrong 3D points for every keypoint: nothing localizes.
    The third query is marginal in this 16-image room with a 10-tree forest (12-19
    inliers): measured over matcher seeds 0-6, the exact forest misses it on 2 and the
    binned one (the fast preset's) on 4, so two of the three must localize."""
    from core.build.mapbuild import build_map
    from core.eval.evaluate import evaluate
    from core.map.mapio import load_map
    from tests.app.conftest import BUILD_OVERRIDES, SCENE_CONFIG

    make_demo_scene(tmp_path / "demo", seed=0, config=SCENE_CONFIG)
    demo = read_scene(tmp_path / "demo")
    cloud = demo.load_cloud()
    path = write_e57(tmp_path / "room.e57", cloud.xyz, cloud.rgb, fake_images(demo))
    n_train = len(demo.split("train"))
    rep = import_e57(path, tmp_path / "scene", query=f"{n_train}:")
    assert (rep.n_train, rep.n_query) == (n_train, len(demo.split("query")))
    shutil.rmtree(tmp_path / "demo")
    overrides = BUILD_OVERRIDES | {"calibrate": {"enabled": False}}  # 30 s less, same poses
    build_map(tmp_path / "scene", tmp_path / "map", preset="fast", overrides=overrides,
              work_dir=tmp_path / "work")
    res = evaluate(load_map(tmp_path / "map"), tmp_path / "scene")
    errs = [q["position_error_m"] for q in res["queries"]]
    assert len(errs) == 3
    found = [e for e in errs if np.isfinite(e)]
    assert len(found) >= 2, errs
    assert max(found) < 0.02, errs

