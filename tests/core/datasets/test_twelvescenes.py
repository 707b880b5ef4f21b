"""12-Scenes importer (issue 13): info.txt, split.txt, invalid poses, the registered colour and
depth cameras, the fused cloud, selection, bad input and the command line, on the fake scene
folder of fake_12scenes.py."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.cli import main as cli
from core.datasets.sevenscenes import detect_layout
from core.datasets.synthetic import make_world, render
from core.datasets.twelvescenes import (
    Sequence,
    TwelveScenesReport,
    import_12scenes,
    read_info,
    read_pose,
    read_split,
    scene_root,
)
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import project
from core.io.scenes import read_scene
from tests.core.datasets.fake_12scenes import COLOR, DEPTH, ROOM12, Fake12, write_fake_12scenes

pytestmark = pytest.mark.slow  # renders a fake 12-Scenes dataset: ~4 s

SEED = 3
ALL = slice(0, None, 1)


@pytest.fixture(scope="module")
def fake(tmp_path_factory: pytest.TempPathFactory) -> Fake12:
    return write_fake_12scenes(tmp_path_factory.mktemp("twelve"), seed=SEED)


@pytest.fixture(scope="module")
def imported(fake: Fake12, tmp_path_factory: pytest.TempPathFactory
             ) -> tuple[Path, TwelveScenesReport]:
    dst = tmp_path_factory.mktemp("twelve_scene") / "scene"
    stages: list[str] = []
    rep = import_12scenes(fake.root, dst, ALL, ALL, voxel_size=0.02,
                          progress=lambda s, f: stages.append(s))
    assert set(stages) == {"fusion", "writing"}
    return dst, rep


def test_info_and_split_files(fake: Fake12) -> None:
    info = read_info(fake.root / "info.txt")
    assert info.color == COLOR
    assert info.depth == DEPTH
    assert info.depth_per_metre == 1000.0
    assert read_split(fake.root / "split.txt") == [Sequence("sequence0", 0, 3),
                                                   Sequence("sequence1", 4, 13)]


def test_split_lines_without_ranges_follow_each_other(tmp_path: Path) -> None:
    (tmp_path / "split.txt").write_text("sequence0 [frames=357]\nsequence1 [frames = 3]\n")
    assert read_split(tmp_path / "split.txt") == [Sequence("sequence0", 0, 356),
                                                  Sequence("sequence1", 357, 359)]


def test_layout_is_detected(fake: Fake12, tmp_path: Path) -> None:
    assert scene_root(fake.root) == fake.root
    assert scene_root(fake.root / "data") == fake.root
    assert scene_root(fake.root.parent) is None
    for src in (fake.root, fake.root / "data"):  # import-7scenes points to import-12scenes
        with pytest.raises(SceneFormatError, match=r"is a 12-Scenes scene .*import-12scenes"):
            detect_layout(src)


def test_pose_files(tmp_path: Path) -> None:
    """world_from_cam in, cam_from_world out; INF / NaN poses are invalid (None); anything
    else unreadable is an error."""
    path = tmp_path / "frame-000000.pose.txt"
    T = np.array([[0.0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
    path.write_text("\n".join(" ".join(f"{x:g}" for x in row) for row in T))
    pose = read_pose(path)
    assert pose is not None
    np.testing.assert_allclose(pose.center, [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(pose.R, T[:3, :3].T, atol=1e-12)
    for text in ("-1.#INF " * 16, "inf " * 16, "1 0 0 nan " * 4, "1.#IND " * 16,
                 "1e999 " + "0 " * 15, "INF"):
        path.write_text(text)
        assert read_pose(path) is None, text
    for text, says in (("1 0 0 0 " * 3, "16 numbers"), ("a b c d " * 4, "matrix of numbers"),
                       ("2 0 0 0 0 2 0 0 0 0 2 0 0 0 0 1", "not a rigid transform"),
                       ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1", "not a rigid transform")):
        path.write_text(text)
        with pytest.raises(SceneFormatError, match=says):
            read_pose(path)
    with pytest.raises(SceneFormatError, match="cannot read"):
        read_pose(tmp_path / "nope.pose.txt")


def test_import_splits_poses_and_invalid_frames(
        fake: Fake12, imported: tuple[Path, TwelveScenesReport]) -> None:
    dst, rep = imported
    assert (rep.n_train, rep.n_query, rep.n_frames, rep.n_test_frames) == (9, 3, 14, 4)
    assert (rep.n_invalid_train, rep.n_invalid_query) == (1, 1)  # frames 7 and 2
    assert rep.color_intrinsics == (COLOR.fx, COLOR.fy, COLOR.cx, COLOR.cy)
    assert rep.color_size == (648, 484)
    assert rep.depth_intrinsics == (DEPTH.fx, DEPTH.fy, DEPTH.cx, DEPTH.cy)
    assert (rep.test_sequence, rep.train_sequences) == ("sequence0", ("sequence1",))
    scene = read_scene(dst)
    query = [0, 1, 3]
    train = [4, 5, 6, 8, 9, 10, 11, 12, 13]
    assert [im.file for im in scene.split("query")] == [
        f"images/frame-{n:06d}.color.jpg" for n in query]
    assert [im.file for im in scene.split("train")] == [
        f"images/frame-{n:06d}.color.jpg" for n in train]
    for im, n in zip(scene.split("train") + scene.split("query"), train + query, strict=True):
        truth = fake.poses[n]
        assert im.camera == COLOR
        assert im.path.read_bytes() == (fake.root / "data" / im.path.name).read_bytes()
        np.testing.assert_allclose(im.cam_from_world.R, truth.R, atol=1e-6)  # also frame 5,
        np.testing.assert_allclose(im.cam_from_world.center, truth.center, atol=1e-6)  # scaled
        np.testing.assert_allclose(im.cam_from_world.R @ im.cam_from_world.R.T, np.eye(3),
                                   atol=1e-12)
    doc = json.loads((dst / "cameras.json").read_text())
    assert [r["frame"] for r in doc["images"]] == train + query
    assert {r["sequence"] for r in doc["images"][:9]} == {"sequence1"}
    assert {r["sequence"] for r in doc["images"][9:]} == {"sequence0"}


def test_the_cloud_lies_on_the_rendered_surfaces_with_their_colours(
        imported: tuple[Path, TwelveScenesReport]) -> None:
    """Projected into a training view's colour camera, the visible cloud points are at the
    rendered depth and have the rendered colour: depth back-projected with the depth
    intrinsics and m_depthShift, coloured through the colour intrinsics (to well under 2 px:
    the colours match the image better at the projected pixel than 2 px beside it; a
    registration 1.5 px off scores 0.97, 3 px off 0.92)."""
    dst, rep = imported
    scene = read_scene(dst)
    cloud = scene.load_cloud()
    assert len(cloud) == rep.n_points > 10000
    world = make_world(SEED, ROOM12)
    w, h = COLOR.width, COLOR.height
    for im in scene.split("train")[::3]:
        rgb, z_true, _ = render(world, COLOR, im.cam_from_world)
        uv, z = project(im.camera.K, im.cam_from_world, cloud.xyz)
        ui = np.round(np.where((z > 0.1)[:, None], uv, -1.0)).astype(int)
        m = (z > 0.1) & (ui[:, 0] >= 2) & (ui[:, 0] < w - 2) & (ui[:, 1] >= 2) \
            & (ui[:, 1] < h - 2)
        zt = z_true[ui[m, 1], ui[m, 0]]
        vis = np.abs(z[m] - zt) < 0.03
        assert vis.sum() > 5000
        assert np.median(np.abs(z[m][vis] - zt[vis])) < 0.004
        grey = cloud.rgb[m][vis].astype(float) @ [0.299, 0.587, 0.114]
        u, v = ui[m, 0][vis], ui[m, 1][vis]
        corr = [np.corrcoef(grey, rgb[v + dv, u + du].astype(float) @ [0.299, 0.587, 0.114])[0, 1]
                for du, dv in ((0, 0), (2, 0), (-2, 0), (0, 2), (0, -2))]
        assert corr[0] > 0.98, corr
        assert corr[0] > max(corr[1:]), corr


def test_selection_within_the_splits(fake: Fake12, tmp_path: Path) -> None:
    rep = import_12scenes(fake.root, tmp_path / "a", slice(4, 10, 2), slice(0, 4), voxel_size=0.05)
    assert (rep.n_train, rep.n_query, rep.n_invalid_train, rep.n_invalid_query) == (3, 3, 0, 1)
    doc = json.loads((tmp_path / "a" / "cameras.json").read_text())
    assert [r["frame"] for r in doc["images"]] == [4, 6, 8, 0, 1, 3]
    rep = import_12scenes(fake.root / "data", tmp_path / "b", voxel_size=0.05)  # every 10th
    doc = json.loads((tmp_path / "b" / "cameras.json").read_text())
    assert [r["frame"] for r in doc["images"]] == [10, 0]
    with pytest.raises(InvalidInputError, match=r"selects none of the 10 train frames \(4-13\)"):
        import_12scenes(fake.root, tmp_path / "c", slice(0, 4), ALL)
    with pytest.raises(InvalidInputError, match=r"selects none of the 4 query frames \(0-3\)"):
        import_12scenes(fake.root, tmp_path / "c", ALL, slice(5, 9))
    with pytest.raises(SceneFormatError, match=r"all 1 selected query frames .* invalid"):
        import_12scenes(fake.root, tmp_path / "c", ALL, slice(2, 3))
    with pytest.raises(InvalidInputError, match="must differ"):
        import_12scenes(fake.root, fake.root, ALL, ALL)
    assert not (tmp_path / "c").exists()


def _line(file: str, key: str, value: str) -> Callable[[Path], None]:
    """Replace the line of ``key`` in ``file`` (drop it when ``value`` is empty)."""
    def edit(root: Path) -> None:
        lines = (root / file).read_text().splitlines()
        out = [ln if not ln.startswith(key) else f"{key} = {value}" for ln in lines
               if value != "" or not ln.startswith(key)]
        (root / file).write_text("\n".join(out) + "\n")
    return edit


def _write(file: str, text: str) -> Callable[[Path], None]:
    def edit(root: Path) -> None:
        (root / file).write_text(text)
    return edit


def _remove(file: str) -> Callable[[Path], None]:
    return lambda root: (root / file).unlink()


def _small_image(root: Path) -> None:
    cv2.imwrite(str(root / "data/frame-000001.color.jpg"), np.zeros((480, 640, 3), np.uint8))


def _no_frames(root: Path) -> None:
    for p in (root / "data").glob("*.color.jpg"):
        p.unlink()


@pytest.mark.parametrize(("edit", "says"), [
    (_remove("info.txt"), r"cannot read .*info\.txt"),
    (_remove("split.txt"), r"cannot read .*split\.txt"),
    (_line("info.txt", "m_depthShift", ""), r"info\.txt lacks m_depthShift"),
    (_line("info.txt", "m_colorWidth", "wide"), "m_colorWidth = 'wide' is not a list"),
    (_line("info.txt", "m_calibrationColorIntrinsic", "579 0 324 0 0 577 242 0 0 0 1 0"),
     "must hold 16 numbers"),
    (_line("info.txt", "m_calibrationDepthIntrinsic", "286 1 160 0 0 286 120 0 0 0 1 0 0 0 0 1"),
     "not a pinhole intrinsic matrix"),
    (_line("info.txt", "m_calibrationDepthExtrinsic", "1 0 0 0.03 0 1 0 0 0 0 1 0 0 0 0 1"),
     "m_calibrationDepthExtrinsic is not the identity"),
    (_write("info.txt", "m_colorWidth 648\n"), "line 1: expected 'key = value'"),
    (_write("split.txt", "sequence0 frames 4\n"), "line 1: expected 'sequenceK"),
    (_write("split.txt", "sequence0 [frames=5]  [start=0 ; end=3]\n"), "frames=5 does not"),
    (_write("split.txt", "sequence1 [frames=14]  [start=0 ; end=13]\n"), "names no sequence0"),
    (_write("split.txt", "sequence0 [frames=4] [start=0 ; end=3]\n"
                         "sequence1 [frames=11] [start=3 ; end=13]\n"), "overlap"),
    (_write("data/frame-000004.pose.txt", "1 0 0 0\n0 1 0 x\n"), "not a 4x4 matrix of numbers"),
    (_remove("data/frame-000006.depth.png"), r"1 selected train frames lack their pose\.txt or "
                                             r"depth\.png .* frame 6"),
    (_small_image, "frame-000001.color.jpg: unreadable or not a 648x484 colour image"),
    (_write("data/frame-000008.depth.png", "not a png"), "not a 320x240 uint16 depth PNG"),
    (_no_frames, "no frame-XXXXXX.color.jpg frames in"),
])
def test_bad_input(fake: Fake12, tmp_path: Path, edit: Callable[[Path], None],
                   says: str) -> None:
    src = tmp_path / "src"
    shutil.copytree(fake.root, src)
    edit(src)
    with pytest.raises(SceneFormatError, match=says):
        import_12scenes(src, tmp_path / "scene", ALL, ALL)
    assert not (tmp_path / "scene").exists()


def test_not_a_scene_folder(tmp_path: Path) -> None:
    with pytest.raises(SceneFormatError, match="scene folder not found"):
        import_12scenes(tmp_path / "nope", tmp_path / "scene")
    (tmp_path / "info.txt").write_text("x = 1\n")
    (tmp_path / "split.txt").write_text("sequence0 [frames=1]\n")
    with pytest.raises(SceneFormatError, match="has no data/ folder of frames"):
        import_12scenes(tmp_path, tmp_path / "scene")


def test_cli_import_12scenes(fake: Fake12, tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["import-12scenes", str(fake.root), str(tmp_path / "s"), "--train", "4::3",
                   "--query", "0:", "--voxel-size", "0.05"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["n_train"], out["n_query"], out["n_invalid_train"]) == (3, 3, 1)  # 4 7 10 13
    for argv, says in (
            (["import-12scenes", str(tmp_path / "nope"), str(tmp_path / "t")],
             "12-Scenes scene folder not found"),
            (["import-12scenes", str(fake.root), str(tmp_path / "t"), "--train", "x"],
             "fields must be integers"),
            (["import-7scenes", str(fake.root), str(tmp_path / "t"), "--no-color-baseline"],
             "are 7-Scenes options")):
        assert cli.main(argv) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if not ln.startswith("[")]
        assert len(err) == 1, err
        assert err[0].startswith("scanloc: error: "), err
        assert says in err[0], err


def test_cli_import_7scenes_detects_a_12scenes_folder(fake: Fake12, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 13: `scanloc import-7scenes SRC SCENE` detects the layout, 12-Scenes included,
    and imports it as import-12scenes does."""
    args = [str(fake.root), "--train", "4::3", "--query", "0:", "--voxel-size", "0.05"]
    assert cli.main(["import-12scenes", args[0], str(tmp_path / "a"), *args[1:]]) == 0
    a = json.loads(capsys.readouterr().out)
    assert cli.main(["import-7scenes", args[0], str(tmp_path / "b"), *args[1:]]) == 0
    b = json.loads(capsys.readouterr().out)
    assert {k: v for k, v in a.items() if k != "seconds"} == {
        k: v for k, v in b.items() if k != "seconds"}
    assert (tmp_path / "a" / "cameras.json").read_text() == (
        tmp_path / "b" / "cameras.json").read_text()
