"""Scene directory reading: validation, path escapes, symlinked image folders."""

import json
import os

import cv2
import numpy as np
import pytest

from core.errors import ImageDecodeError, SceneFormatError
from core.geometry import Camera, Pose
from core.io.scenes import PointCloud, decode_image, image_record, read_scene, write_scene


def make(root, file="images/a.png"):
    (root / "images").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "images" / "a.png"), np.zeros((4, 4, 3), np.uint8))
    cloud = PointCloud(np.zeros((3, 3)), np.zeros((3, 3), np.uint8))
    cam = Camera(10, 10, 2, 2, 4, 4)
    write_scene(root, cloud, [image_record(file, "train", cam, Pose(np.eye(3), np.zeros(3)))])


def test_roundtrip(tmp_path):
    make(tmp_path / "s")
    sc = read_scene(tmp_path / "s")
    assert len(sc.split("train")) == 1
    assert len(sc.load_cloud()) == 3
    assert oct((tmp_path / "s" / "cameras.json").stat().st_mode & 0o777) == "0o644"


def test_path_escape_rejected(tmp_path):
    make(tmp_path / "s", file="../a.png")
    (tmp_path / "a.png").write_bytes(b"x")
    with pytest.raises(SceneFormatError, match="escapes"):
        read_scene(tmp_path / "s")


def test_symlinked_images_accepted(tmp_path):
    make(tmp_path / "s")
    (tmp_path / "view").mkdir()
    os.symlink(tmp_path / "s" / "images", tmp_path / "view" / "images")
    (tmp_path / "view" / "cameras.json").write_text((tmp_path / "s" / "cameras.json").read_text())
    assert len(read_scene(tmp_path / "view").images) == 1


def test_bad_cameras_json(tmp_path):
    make(tmp_path / "s")
    doc = json.loads((tmp_path / "s" / "cameras.json").read_text())
    del doc["images"][0]["K"]
    (tmp_path / "s" / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(SceneFormatError, match="K"):
        read_scene(tmp_path / "s")


def test_decode_errors():
    with pytest.raises(ImageDecodeError):
        decode_image(b"")
    with pytest.raises(ImageDecodeError):
        decode_image(b"not an image at all")


def _edit(root, fn):
    doc = json.loads((root / "cameras.json").read_text())
    fn(doc)
    (root / "cameras.json").write_text(json.dumps(doc))


@pytest.mark.parametrize(("edit", "match"), [
    (lambda d: d["images"][0].update(R=(2 * np.eye(3)).tolist()), "not a rotation"),
    (lambda d: d["images"][0].update(R=np.diag([1.0, 1.0, -1.0]).tolist()), "not a rotation"),
    (lambda d: d["images"][0].update(
        R=np.random.default_rng(0).normal(size=(3, 3)).tolist()), "not a rotation"),
    (lambda d: d["images"][0].update(width=12000, height=12000), "pixels, more than"),
    (lambda d: d["images"][0].update(width=0), "width must be an integer"),
    (lambda d: d["images"][0].update(height=2.5), "height must be an integer"),
    (lambda d: d["images"][0].update(width=10 ** 400), "width must be an integer"),
    (lambda d: d.update(origin=[1e308, 0, 0]), "origin must lie within"),
    (lambda d: d.update(origin=[10 ** 400, 0, 0]), "origin must be"),
])
def test_impossible_cameras_are_refused(tmp_path, edit, match):
    """Issue 33 items 3, 5: poses that are no rotation built maps; a width of 1e400, an origin
    of 1e308 answered 500s."""
    make(tmp_path / "s")
    _edit(tmp_path / "s", edit)
    with pytest.raises(SceneFormatError, match=match):
        read_scene(tmp_path / "s")


def test_width_of_1e400_is_refused(tmp_path):
    make(tmp_path / "s")
    text = (tmp_path / "s" / "cameras.json").read_text().replace('"width": 4', '"width": 1e400')
    (tmp_path / "s" / "cameras.json").write_text(text)
    with pytest.raises(SceneFormatError, match="width must be an integer"):
        read_scene(tmp_path / "s")


@pytest.mark.parametrize(("content", "match"), [
    (b'{"images": [' + b"\xff\xfe" + b"]}", "not UTF-8"),
    (b'{"images": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "nested too deeply"),
])
def test_unreadable_cameras_json_is_a_scene_error(tmp_path, content, match):
    make(tmp_path / "s")
    (tmp_path / "s" / "cameras.json").write_bytes(content)
    with pytest.raises(SceneFormatError, match=match):
        read_scene(tmp_path / "s")


def test_declared_size_must_match_the_file(tmp_path):
    """Issue 33 item 3: 3200 x 2400 declared for a 320 x 240 image ran for 674 s."""
    from core.io.scenes import check_image_files

    make(tmp_path / "s")
    check_image_files(read_scene(tmp_path / "s").images)  # 4 x 4 as declared
    _edit(tmp_path / "s", lambda d: d["images"][0].update(width=40, height=40))
    with pytest.raises(SceneFormatError, match=r"is 4 x 4 pixels \(PNG header\) but cameras"):
        check_image_files(read_scene(tmp_path / "s").images)
    (tmp_path / "s" / "images" / "a.png").write_bytes(b"GIF89a" + b"\0" * 50)
    with pytest.raises(SceneFormatError, match="not a JPEG or PNG"):
        check_image_files(read_scene(tmp_path / "s").images)
