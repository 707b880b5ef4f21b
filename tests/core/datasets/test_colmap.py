"""COLMAP importer (issue 13 item 2): model reading (text, binary), pose and pixel conventions,
undistortion of every supported camera model against the synthetic room's exact renderings,
selection, the copied cloud, errors that leave nothing behind, and the command line."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.cli import main as cli
from core.datasets.colmap import ColmapImportReport, Undistortion, import_colmap, select
from core.datasets.colmap_model import ColmapCamera, read_model
from core.errors import InvalidInputError, ScanlocError, SceneFormatError
from core.geometry import Camera, Pose
from core.io.scenes import load_image, read_scene
from tests.core.cli.test_main import one_error_line
from tests.core.datasets.fake_colmap import (
    CAMERAS,
    DISTORTED,
    FakeColmap,
    opencv_K,
    write_fake_colmap,
    write_model,
)

pytestmark = pytest.mark.slow  # renders a fake COLMAP model: ~4 s


@pytest.fixture(scope="module")
def fake(tmp_path_factory: pytest.TempPathFactory) -> FakeColmap:
    return write_fake_colmap(tmp_path_factory.mktemp("colmap"))


@pytest.fixture(scope="module")
def imported(fake: FakeColmap, tmp_path_factory: pytest.TempPathFactory
             ) -> dict[str, tuple[Path, ColmapImportReport]]:
    """The fake model imported from its text and its binary files (query: right/query_*)."""
    out = {}
    for fmt in ("txt", "bin"):
        dst = tmp_path_factory.mktemp(f"colmap_{fmt}") / "scene"
        rep = import_colmap(fake.images.parent / f"sparse_{fmt}", fake.images, fake.cloud, dst,
                            "right/query_*")
        out[fmt] = (dst, rep)
    return out


def _nothing_left(parent: Path, name: str = "scene") -> None:
    assert not (parent / name).exists()
    assert not list(parent.glob(f".{name}.*"))  # no temporary folder either


def test_text_and_binary_models_read_the_same(fake: FakeColmap) -> None:
    txt, binary = (read_model(fake.images.parent / f"sparse_{f}") for f in ("txt", "bin"))
    assert (txt.format, binary.format) == ("text", "binary")
    assert txt.cameras == binary.cameras == CAMERAS
    assert [im.name for im in txt.images] == [im.name for im in binary.images] == fake.names
    for a, b, truth in zip(txt.images, binary.images, fake.poses, strict=True):
        assert a.camera_id == b.camera_id
        np.testing.assert_allclose(a.pose.R, truth.R, atol=1e-12)
        np.testing.assert_allclose(b.pose.t, truth.t, atol=1e-12)


def test_colmap_pose_is_cam_from_world(tmp_path: Path) -> None:
    """q = (cos 45, sin 45, 0, 0): 90 deg about x; the world point (0, 0, 1) is at
    R (0, 0, 1) + t = (0, -1, 0) + t in the camera."""
    s = np.sqrt(0.5)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 320 240 300 300 160 120\n")
    (tmp_path / "images.txt").write_text(f"7 {s} {s} 0 0 1 2 3 1 a b.png\n\n")
    im = read_model(tmp_path).images[0]
    assert (im.image_id, im.camera_id, im.name) == (7, 1, "a b.png")  # names may hold blanks
    np.testing.assert_allclose(im.pose.R @ [0, 0, 1.0] + im.pose.t, [1, 1, 3], atol=1e-12)


def test_intrinsics_move_to_the_opencv_pixel_convention() -> None:
    """COLMAP's principal point is 0.5 px right/down of OpenCV's; the distortion vectors are
    OpenCV's."""
    assert CAMERAS[1].pinhole() == Camera(262.5, 262.5, 159.5, 119.5, 320, 240)
    assert CAMERAS[2].pinhole() == CAMERAS[1].pinhole()
    np.testing.assert_array_equal(CAMERAS[3].K, [[255, 0, 160.5], [0, 255, 118.5], [0, 0, 1]])
    expect = {3: ("opencv", [-0.12, 0, 0, 0]), 4: ("opencv", [-0.15, 0.03, 0, 0]),
              5: ("opencv", [-0.22, 0.06, 0.0015, -0.001]),
              6: ("opencv", list(CAMERAS[6].params[4:])),
              7: ("fisheye", [0.06, -0.02, 0.004, 0.0])}
    for cid, (kind, coeffs) in expect.items():
        got_kind, got = CAMERAS[cid].distortion
        assert got_kind == kind
        np.testing.assert_allclose(got, coeffs)
    assert len(CAMERAS[6].distortion[1]) == 8  # FULL_OPENCV: OpenCV's rational model
    flat = ColmapCamera(9, "OPENCV", 320, 240, (300.0, 300.0, 160.0, 120.0, 0, 0, 0, 0))
    assert flat.distortion[0] == "none"
    assert Undistortion.of(flat).maps is None  # zero coefficients: copied as it is


def test_poses_splits_and_report(fake: FakeColmap,
                                 imported: dict[str, tuple[Path, ColmapImportReport]]) -> None:
    dst, rep = imported["txt"]
    assert (rep.n_train, rep.n_query, rep.n_model_images, rep.n_skipped) == (9, 1, 10, 0)
    assert rep.model_format == "text"
    assert rep.undistorted_cameras == DISTORTED
    assert rep.n_undistorted == 6
    assert rep.camera_models == {"PINHOLE": 3, "SIMPLE_PINHOLE": 1, "SIMPLE_RADIAL": 1,
                                 "RADIAL": 1, "OPENCV": 2, "OPENCV_FISHEYE": 1,
                                 "FULL_OPENCV": 1}
    assert (rep.cloud, rep.n_cloud_points, rep.cameras_near_cloud) == ("cloud.ply", 71523, 1.0)
    assert rep.warnings == ()
    scene = read_scene(dst)
    assert [im.file for im in scene.split("query")] == ["images/right/query_08.png"]
    truth = dict(zip(fake.names, fake.poses, strict=True))
    for im in scene.images:
        pose = truth[im.file.removeprefix("images/")]
        np.testing.assert_allclose(im.cam_from_world.R, pose.R, atol=1e-9)
        np.testing.assert_allclose(im.cam_from_world.t, pose.t, atol=1e-9)
    assert (dst / "cloud.ply").read_bytes() == fake.cloud.read_bytes()  # copied as is
    assert not list(dst.parent.glob(".scene.*"))


def test_text_and_binary_give_the_same_scene(
        imported: dict[str, tuple[Path, ColmapImportReport]]) -> None:
    (a, _), (b, rep) = imported["txt"], imported["bin"]
    assert rep.model_format == "binary"
    da, db = (json.loads((d / "cameras.json").read_text()) for d in (a, b))
    assert da["images"] == db["images"]
    for rec in da["images"]:
        assert (a / rec["file"]).read_bytes() == (b / rec["file"]).read_bytes()


def _blurred_grey(img: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return cv2.GaussianBlur(grey, (0, 0), 1.5)


def _corner_shift(a: np.ndarray, b: np.ndarray) -> float:
    """The largest translation (px, phase correlation) between a and b over the 4 corners."""
    win = cv2.createHanningWindow((96, 96), cv2.CV_32F)
    h, w = a.shape
    out = []
    for y in (8, h - 104):
        for x in (8, w - 104):
            (dx, dy), _ = cv2.phaseCorrelate(a[y:y + 96, x:x + 96], b[y:y + 96, x:x + 96], win)
            out.append(float(np.hypot(dx, dy)))
    return max(out)


def test_undistorted_images_are_the_pinhole_views(
        fake: FakeColmap, imported: dict[str, tuple[Path, ColmapImportReport]]) -> None:
    """Every distorted view, undistorted at import, matches the exact pinhole rendering at the
    written intrinsics: the blurred images agree to ~1 grey level (double resampling) and
    the corners to < 0.2 px (a 1 % focal error moves them ~1.5 px and changes ~4 levels;
    the half-pixel convention ignored moves them 0.5 px). The pinhole views are the same
    bytes."""
    dst, _ = imported["txt"]
    doc = json.loads((dst / "cameras.json").read_text())
    scene = read_scene(dst)
    truth = dict(zip(fake.names, fake.poses, strict=True))
    for rec, im in zip(doc["images"], scene.images, strict=True):
        cid = rec["colmap_camera_id"]
        got = load_image(im.path)
        assert got.shape == (240, 320, 3)
        if cid not in DISTORTED:
            assert im.path.read_bytes() == (fake.images / rec["colmap_name"]).read_bytes()
            assert np.array_equal(im.camera.K, opencv_K(CAMERAS[cid]))
            continue
        assert Undistortion.of(CAMERAS[cid]).border_fraction == 0.0  # no black border
        pose = truth[rec["colmap_name"]]
        ref = _blurred_grey(fake.world_render(im.camera, pose))
        g = _blurred_grey(got)
        assert np.abs(g - ref).mean() < 1.5, rec
        assert _corner_shift(g, ref) < 0.2, rec
        c = im.camera
        wrong = _blurred_grey(fake.world_render(dataclasses.replace(c, fx=c.fx * 1.01,
                                                                    fy=c.fy * 1.01), pose))
        assert _corner_shift(g, wrong) > 1.0  # the test can fail
    jpeg = (dst / "images/left/query_09.jpg").read_bytes()  # FULL_OPENCV, a JPEG source
    assert jpeg[:2] == b"\xff\xd8"


def test_selection_syntax(tmp_path: Path) -> None:
    names = sorted(["a/1.png", "a/2.png", "b/1.png", "b/2.jpg", "c.png"])
    assert select("0:5:2", names, "query") == ["a/1.png", "b/1.png", "c.png"]
    assert select("3", names, "query") == ["b/2.jpg"]
    assert select("b/*", names, "query") == ["b/1.png", "b/2.jpg"]
    assert select("*1.png", names, "query") == ["a/1.png", "b/1.png"]  # * matches '/'
    lst = tmp_path / "q.txt"
    lst.write_text("# queries\nc.png\n\na/2.png\n")
    assert select(f"@{lst}", names, "query") == ["a/2.png", "c.png"]
    lst.write_text("c.png\nnope.png\n")
    with pytest.raises(InvalidInputError, match=r"1 names in .* are not images of the COLMAP "
                                                r"model, e\.g\. 'nope\.png'"):
        select(f"@{lst}", names, "query")
    with pytest.raises(InvalidInputError, match="cannot read the list"):
        select(f"@{tmp_path / 'missing.txt'}", names, "query")
    with pytest.raises(InvalidInputError, match="'z/\\*' selects none of the model's 5"):
        select("z/*", names, "query")
    for bad in ("7:9", "3:1", "0:4:0"):
        with pytest.raises(InvalidInputError):
            select(bad, names, "train")


def test_train_selection_and_overlap(fake: FakeColmap, tmp_path: Path) -> None:
    model = fake.images.parent / "sparse_bin"
    rep = import_colmap(model, fake.images, fake.cloud, tmp_path / "s", "*query*",
                        train="right/train*")
    assert (rep.n_train, rep.n_query, rep.n_skipped) == (4, 2, 4)
    assert [im.file for im in read_scene(tmp_path / "s").split("train")] == [
        f"images/right/train_0{k}.png" for k in (0, 2, 4, 6)]
    with pytest.raises(InvalidInputError, match=r"1 images are both train and query, e\.g\. "
                                                r"'left/query_09\.jpg'"):
        import_colmap(model, fake.images, fake.cloud, tmp_path / "scene", "*query*",
                      train="left/*")
    with pytest.raises(InvalidInputError, match="none is left to train on"):
        import_colmap(model, fake.images, fake.cloud, tmp_path / "scene", "*")
    _nothing_left(tmp_path)


def _copy_model(fake: FakeColmap, tmp_path: Path, fmt: str) -> Path:
    dst = tmp_path / f"model_{fmt}"
    shutil.copytree(fake.images.parent / f"sparse_{fmt}", dst)
    return dst


@pytest.mark.parametrize(("fmt", "file", "edit", "says"), [
    ("txt", "cameras.txt", lambda t: t.replace("PINHOLE 320", "PINHOLE 3x0", 1),
     r"cameras.txt line 3: invalid literal"),
    ("txt", "cameras.txt", lambda t: t.replace("FULL_OPENCV", "FANCY"),
     "unknown COLMAP camera model 'FANCY'"),
    ("txt", "cameras.txt", lambda t: t.replace("PINHOLE 320 240 262.5 262.5", "PINHOLE 320 240 "
                                                "262.5", 1), "PINHOLE has 4 parameters, got 3"),
    ("txt", "images.txt", lambda t: "\n".join(ln for ln in t.splitlines() if ln.strip()),
     "line 7: expected the 2D points"),
    ("txt", "images.txt", lambda t: t.replace(" 1 right/train_00.png", " right/train_00.png"),
     r"images.txt line 4: expected IMAGE_ID"),
    ("txt", "images.txt", lambda t: t.replace(" 1 right/train_00.png", " 99 right/train_00.png"),
     "uses camera 99, which the model's cameras file does not list"),
    ("txt", "images.txt", lambda t: t.replace("right/train_00.png", "../x.png"),
     "not a relative path inside the image folder"),
    ("txt", "images.txt", lambda t: t.replace("left/train_01.png", "right/train_00.png"),
     "lists image 2 'right/train_00.png' twice"),
    ("txt", "images.txt", lambda t: "# nothing\n", "has no registered images"),
    ("bin", "images.bin", lambda b: b[:len(b) // 2], r"images.bin is truncated"),
    ("bin", "cameras.bin", lambda b: b[:-4], r"cameras.bin is truncated"),
    ("bin", "images.bin", lambda b: b + b"\0\0", "2 bytes after its last record"),
    ("bin", "images.bin", lambda b: (10 ** 9).to_bytes(8, "little") + b[8:],
     "declares 1000000000 images"),
    ("bin", "cameras.bin", lambda b: b[:12] + (42).to_bytes(4, "little") + b[16:],
     "unknown COLMAP camera model id 42"),
])
def test_bad_model_files(fake: FakeColmap, tmp_path: Path, fmt: str, file: str,
                         edit: object, says: str) -> None:
    model = _copy_model(fake, tmp_path, fmt)
    path = model / file
    if fmt == "txt":
        path.write_text(edit(path.read_text()))  # type: ignore[operator]
    else:
        path.write_bytes(edit(path.read_bytes()))  # type: ignore[operator]
    with pytest.raises(SceneFormatError, match=says):
        import_colmap(model, fake.images, fake.cloud, tmp_path / "scene", "*query*")
    _nothing_left(tmp_path)


def test_missing_model_files_name_what_is_needed(fake: FakeColmap, tmp_path: Path) -> None:
    with pytest.raises(SceneFormatError, match="COLMAP model folder not found"):
        read_model(tmp_path / "nope")
    shutil.copytree(fake.images.parent / "sparse_txt", tmp_path / "proj/sparse/0")
    (tmp_path / "proj/sparse/0/images.txt").unlink()
    shutil.copytree(fake.images.parent / "sparse_bin", tmp_path / "proj/sparse/1")
    with pytest.raises(SceneFormatError, match=r"needs cameras.txt \+ images.txt or "
                       r"cameras.bin \+ images.bin \(found: neither\) \(models found in: "
                       r".*sparse/0, .*sparse/1\)"):
        read_model(tmp_path / "proj")
    with pytest.raises(SceneFormatError, match=r"\(found: cameras.txt\)"):
        read_model(tmp_path / "proj/sparse/0")


def test_unsupported_camera_model_is_named(fake: FakeColmap, tmp_path: Path) -> None:
    model = _copy_model(fake, tmp_path, "txt")
    cams = dict(CAMERAS) | {5: ColmapCamera(5, "FOV", 320, 240, (262.5, 262.5, 160, 120, 0.9))}
    rows = [(im.image_id, im.camera_id, im.name, im.pose) for im in read_model(model).images]
    write_model(model, cams, rows, binary=False)
    with pytest.raises(InvalidInputError, match=r"camera 5 uses the camera model FOV, which "
                                                r"scanloc does not import .*image_undistorter"):
        import_colmap(model, fake.images, fake.cloud, tmp_path / "scene", "*query*")
    _nothing_left(tmp_path)
    # a camera no selected image uses does not matter
    rep = import_colmap(model, fake.images, fake.cloud, tmp_path / "s", "left/query*",
                        train="right/train_0[02]*")
    assert rep.n_train + rep.n_query == 3


def test_bad_images_and_cloud(fake: FakeColmap, tmp_path: Path) -> None:
    images = tmp_path / "images"
    shutil.copytree(fake.images, images)
    model = fake.images.parent / "sparse_bin"
    (images / "left/train_03.png").unlink()
    with pytest.raises(SceneFormatError, match=r"1 of the 10 selected images are missing from "
                                               r".*left/train_03\.png"):
        import_colmap(model, images, fake.cloud, tmp_path / "scene", "*query*")
    img = load_image(fake.images / "left/train_03.png")
    cv2.imwrite(str(images / "left/train_03.png"), cv2.resize(img, (160, 120)))
    with pytest.raises(SceneFormatError, match="is 160x120 px but its COLMAP camera 2 is "
                                               "320x240"):
        import_colmap(model, images, fake.cloud, tmp_path / "scene", "*query*")
    (images / "left/train_03.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(SceneFormatError, match="cannot decode image"):
        import_colmap(model, images, fake.cloud, tmp_path / "scene", "*query*")
    _nothing_left(tmp_path)  # the failures came while writing: the partial scene is gone
    with pytest.raises(SceneFormatError, match="image folder not found"):
        import_colmap(model, tmp_path / "nope", fake.cloud, tmp_path / "scene", "*query*")
    with pytest.raises(InvalidInputError, match=r"unsupported point cloud format '\.obj'"):
        import_colmap(model, fake.images, tmp_path / "scan.obj", tmp_path / "scene", "*query*")
    with pytest.raises(SceneFormatError, match="point cloud not found"):
        import_colmap(model, fake.images, tmp_path / "scan.las", tmp_path / "scene", "*query*")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n"
                                       b"property float x\nend_header\n1\n")
    with pytest.raises(SceneFormatError):
        import_colmap(model, fake.images, tmp_path / "bad.ply", tmp_path / "scene", "*query*")
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene/keep.txt").write_text("mine")
    with pytest.raises(InvalidInputError, match="exists and is not an empty folder"):
        import_colmap(model, fake.images, fake.cloud, tmp_path / "scene", "*query*")
    assert [p.name for p in (tmp_path / "scene").iterdir()] == ["keep.txt"]


def _with_orientation(jpeg: bytes, orientation: int) -> bytes:
    """The JPEG with an EXIF APP1 segment holding only the Orientation tag."""
    tiff = (b"II*\0" + struct.pack("<IH", 8, 1) + struct.pack("<HHII", 0x0112, 3, 1, orientation)
            + struct.pack("<I", 0))
    app1 = b"Exif\0\0" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


def test_exif_orientation_is_dropped_not_applied(fake: FakeColmap, tmp_path: Path) -> None:
    """COLMAP measured the stored pixels; scanloc's readers apply EXIF orientation: a JPEG
    marked 'rotate 90' is re-encoded without the tag, so the scene shows the stored pixels."""
    images = tmp_path / "images"
    shutil.copytree(fake.images, images)
    view = load_image(images / "right/train_00.png")
    ok, buf = cv2.imencode(".jpg", view, [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    (images / "right/train_00.jpg").write_bytes(_with_orientation(buf.tobytes(), 6))
    assert load_image(images / "right/train_00.jpg").shape == (320, 240, 3)  # rotated on read
    rows = [(im.image_id, im.camera_id, im.name.replace("00.png", "00.jpg"), im.pose)
            for im in read_model(fake.images.parent / "sparse_txt").images]
    write_model(tmp_path / "model", CAMERAS, rows, binary=False)
    import_colmap(tmp_path / "model", images, fake.cloud, tmp_path / "scene", "*query*")
    got = load_image(tmp_path / "scene/images/right/train_00.jpg")
    assert got.shape == (240, 320, 3)
    assert np.abs(_blurred_grey(got) - _blurred_grey(view)).mean() < 2  # JPEG twice


def test_any_readable_cloud_is_copied_as_is(fake: FakeColmap, tmp_path: Path) -> None:
    cloud = read_scene(fake.demo).load_cloud()
    xyz = tmp_path / "scan.XYZ"
    np.savetxt(xyz, np.c_[cloud.xyz, cloud.rgb], fmt="%.5f %.5f %.5f %d %d %d")
    (tmp_path / "scene").mkdir()  # an empty folder is fine
    rep = import_colmap(fake.images.parent / "sparse_txt", fake.images, xyz,
                        tmp_path / "scene", "*query*")
    assert (rep.cloud, rep.n_cloud_points, rep.cameras_near_cloud) == ("cloud.xyz", None, 1.0)
    scene = read_scene(tmp_path / "scene")
    assert scene.cloud_path.name == "cloud.xyz"
    assert scene.cloud_path.read_bytes() == xyz.read_bytes()
    assert len(scene.load_cloud()) == len(cloud)
    import_colmap(fake.images.parent / "sparse_txt", fake.images, xyz, tmp_path / "l",
                  "*query*", link=True)
    assert (tmp_path / "l/cloud.xyz").resolve() == xyz.resolve()


def test_a_model_not_registered_to_the_scan_is_flagged(fake: FakeColmap, tmp_path: Path) -> None:
    """The poses of a model left in COLMAP's frame: 40 m away and a tenth of the scale."""
    model = tmp_path / "model"
    rows = [(im.image_id, im.camera_id, im.name, Pose(im.pose.R, 0.1 * im.pose.t + 40.0))
            for im in read_model(fake.images.parent / "sparse_txt").images]
    write_model(model, CAMERAS, rows, binary=False)
    rep = import_colmap(model, fake.images, fake.cloud, tmp_path / "scene", "*query*")
    assert rep.cameras_near_cloud == 0.0
    assert "registered to the scan" in rep.warnings[0]


def test_cli_import_colmap(fake: FakeColmap, tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    model = str(fake.images.parent / "sparse_bin")
    rc = cli.main(["import-colmap", model, str(fake.images), str(fake.cloud),
                   str(tmp_path / "s"), "--query", "*query*", "--train", "*train_0[0-3]*"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["n_train"], out["n_query"], out["n_skipped"]) == (4, 2, 4)
    assert out["undistorted_cameras"] == [5, 6]  # the queries' OPENCV and FULL_OPENCV
    assert len(read_scene(tmp_path / "s").images) == 6
    rc = cli.main(["import-colmap", str(tmp_path / "nope"), str(fake.images), str(fake.cloud),
                   str(tmp_path / "t"), "--query", "8:"])
    assert rc == 2
    assert "COLMAP model folder not found" in one_error_line(capsys)
    rc = cli.main(["import-colmap", model, str(fake.images), str(fake.cloud),
                   str(tmp_path / "t"), "--query", "nothing*"])
    assert rc == 2
    assert "selects none of the model's 10 images" in one_error_line(capsys)
    _nothing_left(tmp_path, "t")


def test_every_error_is_a_scanloc_error(fake: FakeColmap, tmp_path: Path) -> None:
    """Random byte damage to images.bin / cameras.bin: always a ScanlocError, never a crash."""
    rng = np.random.default_rng(0)
    for k in range(40):
        model = _copy_model(fake, tmp_path / str(k), "bin")
        path = model / ("images.bin" if k % 2 else "cameras.bin")
        data = bytearray(path.read_bytes())
        for i in rng.integers(0, len(data), 3):
            data[i] = int(rng.integers(256))
        path.write_bytes(bytes(data[:int(rng.integers(len(data) // 2, len(data) + 1))]))
        with contextlib.suppress(ScanlocError):
            read_model(model)

