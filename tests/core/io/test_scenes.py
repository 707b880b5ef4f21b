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
