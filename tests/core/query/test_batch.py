"""core.query.batch: query lists, hloc pose files, and scoring them
(core.eval.evaluate.score_poses)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import InvalidInputError
from core.geometry import Pose
from core.query.batch import pose_line, read_poses, read_query_list


def test_query_list_lines_comments_and_paths(tmp_path: Path) -> None:
    (tmp_path / "q.txt").write_text("# photos\n\nimgs/a.jpg 500 501 319.5 239.5\n"
                                    "/abs/b.png 600 600 320 240  # trailing comment\n")
    a, b = read_query_list(tmp_path / "q.txt")
    assert (a.name, a.path, a.fx, a.fy, a.cx, a.cy) == (
        "imgs/a.jpg", tmp_path / "imgs/a.jpg", 500.0, 501.0, 319.5, 239.5)
    assert b.path == Path("/abs/b.png")


def test_hlocs_queries_with_intrinsics_lines(tmp_path: Path) -> None:
    """Issue 30 item 6: localize-batch refused hloc's queries_with_intrinsics.txt. COLMAP's
    half-pixel principal point becomes OpenCV's; radial terms the photo's distortion."""
    (tmp_path / "q.txt").write_text(
        "query/a.jpg SIMPLE_RADIAL 640 480 525 320 240 -0.05\n"
        "query/b.jpg PINHOLE 640 480 520 521 320.5 240.5\n"
        "query/c.jpg OPENCV 640 480 500 501 320 240 -0.1 0.01 0.001 -0.002\n"
        "query/d.jpg SIMPLE_PINHOLE 1920 1440 1500 960 720\n")
    a, b, c, d = read_query_list(tmp_path / "q.txt", image_dir=tmp_path / "imgs")
    assert (a.fx, a.fy, a.cx, a.cy, a.width, a.height) == (525, 525, 319.5, 239.5, 640, 480)
    assert a.dist == (-0.05, 0.0, 0.0, 0.0)
    assert a.path == tmp_path / "imgs" / "query/a.jpg"
    assert (b.fx, b.fy, b.cx, b.cy, b.dist) == (520, 521, 320, 240, None)
    assert c.dist == (-0.1, 0.01, 0.001, -0.002)
    assert (d.width, d.height, d.cx) == (1920, 1440, 959.5)
    for line, says in (("x.jpg OPENCV_FISHEYE 640 480 500 500 320 240 0 0 0 0", "OPENCV_FISHEYE"),
                       ("x.jpg PINHOLE 640 480 500 500 320", "takes 'width height' and 4"),
                       ("x.jpg WIDE 640 480 500", "not a COLMAP camera model"),
                       ("x.jpg PINHOLE 640.5 480 500 500 320 240", "positive integers")):
        (tmp_path / "bad.txt").write_text(line + "\n")
        with pytest.raises(InvalidInputError, match="line 1") as e:
            read_query_list(tmp_path / "bad.txt")
        assert says in e.value.message


@pytest.mark.parametrize(("line", "says"), [
    ("a.jpg 500 500 320", "expected 'image fx fy cx cy'"),
    ("a.jpg 500 x 320 240", "'x' is not a number"),
    ("a.jpg 500 nan 320 240", "not finite"),
    ("a.jpg 0 500 320 240", "positive"),
])
def test_bad_query_lists_name_the_line(tmp_path: Path, line: str, says: str) -> None:
    (tmp_path / "q.txt").write_text("ok.jpg 500 500 320 240\n" + line + "\n")
    with pytest.raises(InvalidInputError, match="line 2") as e:
        read_query_list(tmp_path / "q.txt")
    assert says in e.value.message
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(InvalidInputError, match="names no photo"):
        read_query_list(tmp_path / "empty.txt")


def test_pose_file_round_trip_in_hlocs_convention(tmp_path: Path) -> None:
    R = Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix()
    pose = Pose(R, np.array([0.5, -2.0, 3.25]))
    line = pose_line("images/q 1.png".replace(" ", "_"), pose)
    name, *vals = line.split()
    w, x, y, z = (float(v) for v in vals[:4])
    # hloc: qw qx qy qz of cam_from_world, then its translation
    np.testing.assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), R, atol=1e-9)
    np.testing.assert_allclose([float(v) for v in vals[4:]], pose.t, atol=1e-9)
    (tmp_path / "poses.txt").write_text(line + "\n# a comment\n")
    back = read_poses(tmp_path / "poses.txt")[name]
    np.testing.assert_allclose(back.R, R, atol=1e-9)
    np.testing.assert_allclose(back.t, pose.t, atol=1e-9)
    with pytest.raises(InvalidInputError, match="whitespace"):
        pose_line("a b.png", pose)
    (tmp_path / "bad.txt").write_text("a.png 1 0 0\n")
    with pytest.raises(InvalidInputError, match="line 1"):
        read_poses(tmp_path / "bad.txt")
    (tmp_path / "zero.txt").write_text("a.png 0 0 0 0 1 2 3\n")
    with pytest.raises(InvalidInputError, match="quaternion is zero"):
        read_poses(tmp_path / "zero.txt")
