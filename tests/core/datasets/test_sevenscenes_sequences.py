"""7-Scenes as distributed (seq-XX folders + TrainSplit.txt / TestSplit.txt), on the fake
RGB-D room rearranged by write_official_layout: splits, poses, the same cloud as the flat
import, defaults, errors, and the command line (issue 13)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from core.cli import main as cli
from core.datasets.sevenscenes import ImportReport, detect_layout, import_7scenes
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Pose
from core.io.scenes import read_scene
from tests.core.datasets.fake_7scenes import write_fake_7scenes, write_official_layout

pytestmark = pytest.mark.slow  # fuses RGB-D sequences: ~9 s

TRAIN = {"seq-01": [0, 1, 2, 3, 4], "seq-02": [5, 6, 7, 8, 9]}
TEST = {"seq-03": [10, 11]}


@pytest.fixture(scope="module")
def official(tmp_path_factory: pytest.TempPathFactory
             ) -> tuple[Path, list[Pose], dict[tuple[str, int], int]]:
    """The fake room as a flat folder (root/flat) and as the official layout (root/official,
    with an unlisted seq-04 that must be ignored); the true depth poses of the flat frames."""
    root = tmp_path_factory.mktemp("fake7seq")
    truth = write_fake_7scenes(root / "flat", seed=1)
    where = write_official_layout(root / "flat", root / "official", TRAIN, TEST)
    write_official_layout(root / "flat", root / "stray", {"seq-04": [11]}, {})
    shutil.move(root / "stray" / "seq-04", root / "official" / "seq-04")
    return root, truth, where


@pytest.fixture(scope="module")
def imported(official: tuple[Path, list[Pose], dict[tuple[str, int], int]]
             ) -> tuple[ImportReport, ImportReport]:
    root = official[0]
    flat = import_7scenes(root / "flat", root / "scene_flat", slice(0, 10), slice(10, 12),
                          voxel_size=0.02)
    seqs = import_7scenes(root / "official", root / "scene_seq", slice(0, None, 1),
                          slice(0, None, 1), voxel_size=0.02)
    return flat, seqs


def test_layouts_are_detected(official: tuple[Path, list[Pose], dict[tuple[str, int], int]],
                              tmp_path: Path) -> None:
    root = official[0]
    assert detect_layout(root / "flat") == "flat"
    assert detect_layout(root / "official") == "sequences"
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(SceneFormatError, match=r"no frame-XXXXXX.*seq-XX"):
        detect_layout(tmp_path / "other")


def test_splits_come_from_the_split_files(
        official: tuple[Path, list[Pose], dict[tuple[str, int], int]],
        imported: tuple[ImportReport, ImportReport]) -> None:
    root, _, _ = official
    _, rep = imported
    assert rep.layout == "sequences"
    assert rep.train_sequences == ("seq-01", "seq-02")
    assert rep.query_sequences == ("seq-03",)
    assert (rep.n_train, rep.n_query) == (10, 2)
    scene = read_scene(root / "scene_seq")
    names = [im.file for im in scene.images]
    assert len(set(names)) == len(names) == 12
    assert [im.file for im in scene.split("query")] == [
        "images/seq-03/frame-000000.color.png", "images/seq-03/frame-000001.color.png"]
    assert [im.file for im in scene.split("train")][4:6] == [
        "images/seq-01/frame-000004.color.png", "images/seq-02/frame-000000.color.png"]
    assert not any("seq-04" in n for n in names)
    assert all(im.path.is_file() for im in scene.images)
    doc = json.loads((root / "scene_seq" / "cameras.json").read_text())
    assert [(r["sequence"], r["frame"]) for r in doc["images"][-2:]] == [
        ("seq-03", 0), ("seq-03", 1)]


def test_poses_and_cloud_match_the_flat_import(
        official: tuple[Path, list[Pose], dict[tuple[str, int], int]],
        imported: tuple[ImportReport, ImportReport]) -> None:
    """The same frames in the two layouts give the same registration, poses and cloud; the
    depth camera centres are the true ones."""
    root, truth, where = official
    flat_rep, rep = imported
    assert rep.color_intrinsics == flat_rep.color_intrinsics
    assert rep.color_offset == flat_rep.color_offset
    assert rep.color_rotation_deg == flat_rep.color_rotation_deg
    flat = {im.file: im for im in read_scene(root / "scene_flat").images}
    doc = json.loads((root / "scene_seq" / "cameras.json").read_text())
    scene = read_scene(root / "scene_seq")
    for rec, im in zip(doc["images"], scene.images, strict=True):
        n = where[(rec["sequence"], rec["frame"])]
        twin = flat[f"images/frame-{n:06d}.color.jpg"]
        assert twin.split == im.split
        np.testing.assert_allclose(im.cam_from_world.R, twin.cam_from_world.R, atol=1e-15)
        np.testing.assert_allclose(im.cam_from_world.t, twin.cam_from_world.t, atol=1e-15)
        np.testing.assert_allclose(rep.registration.depth_pose(im.cam_from_world).center,
                                   truth[n].center, atol=1e-9)
    a = read_scene(root / "scene_flat").load_cloud()
    b = scene.load_cloud()
    assert len(a) == len(b) == rep.n_points > 10000
    order_a, order_b = np.lexsort(a.xyz.T), np.lexsort(b.xyz.T)
    np.testing.assert_allclose(b.xyz[order_b], a.xyz[order_a], atol=1e-9)
    np.testing.assert_array_equal(b.rgb[order_b], a.rgb[order_a])


def test_default_slices_take_every_tenth_frame_of_each_sequence(
        official: tuple[Path, list[Pose], dict[tuple[str, int], int]], tmp_path: Path) -> None:
    root = official[0]
    rep = import_7scenes(root / "official", tmp_path / "s", voxel_size=0.05,
                         measure_registration=False, min_views=1)
    assert (rep.n_train, rep.n_query) == (2, 1)  # frame 0 of seq-01, seq-02; of seq-03
    files = [im.file for im in read_scene(tmp_path / "s").images]
    assert files == ["images/seq-01/frame-000000.color.png",
                     "images/seq-02/frame-000000.color.png",
                     "images/seq-03/frame-000000.color.png"]


def _copy(official: tuple[Path, list[Pose], dict[tuple[str, int], int]], dst: Path) -> Path:
    shutil.copytree(official[0] / "official", dst)
    return dst


def test_flat_layout_still_needs_its_slices(
        official: tuple[Path, list[Pose], dict[tuple[str, int], int]], tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=r"flat layout.*--train and --query"):
        import_7scenes(official[0] / "flat", tmp_path / "s", None, slice(10, 12))


@pytest.mark.parametrize(("edit", "error", "says"), [
    (lambda d: (d / "TestSplit.txt").write_text("sequence1\nsequence3\n"), InvalidInputError,
     "seq-01 listed in both"),
    (lambda d: (d / "TestSplit.txt").unlink(), SceneFormatError, "TestSplit.txt"),
    (lambda d: (d / "TrainSplit.txt").write_text("sequence1\nkitchen\n"), SceneFormatError,
     "line 2: expected a sequence"),
    (lambda d: (d / "TrainSplit.txt").write_text("sequence1\nsequence7\n"), SceneFormatError,
     "seq-07 is not a folder"),
    (lambda d: (d / "TrainSplit.txt").write_text("# none\n\n"), SceneFormatError,
     "names no sequences"),
    (lambda d: (d / "seq-02" / "frame-000003.depth.png").unlink(), SceneFormatError,
     r"1 train \(seq-02\) frames are missing"),
])
def test_sequence_layout_errors(official: tuple[Path, list[Pose], dict[tuple[str, int], int]],
                                tmp_path: Path, edit: Callable[[Path], object],
                                error: type[Exception], says: str) -> None:
    src = _copy(official, tmp_path / "src")
    edit(src)
    with pytest.raises(error, match=says):
        import_7scenes(src, tmp_path / "s", slice(0, None, 1), slice(0, None, 1),
                       measure_registration=False)
    assert not (tmp_path / "s").exists()


def test_a_slice_selecting_nothing_in_a_sequence(
        official: tuple[Path, list[Pose], dict[tuple[str, int], int]], tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=r"train \(seq-01\) slice 7:9:None selects no"):
        import_7scenes(official[0] / "official", tmp_path / "s", slice(7, 9), None)


def one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if not ln.startswith("[")]
    assert len(lines) == 1, err
    assert lines[0].startswith("scanloc: error: "), err
    return lines[0]


def test_cli_imports_the_official_layout_with_icp_references(
        official: tuple[Path, list[Pose], dict[tuple[str, int], int]], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """Default --train/--query (0::10, here frame 0 of each sequence) and the ICP references,
    which read each query's depth from its sequence folder."""
    rc = cli.main(["import-7scenes", str(official[0] / "official"), str(tmp_path / "s"),
                   "--query", "0:2:1", "--voxel-size", "0.03"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["layout"] == "sequences"
    assert (out["n_train"], out["n_query"]) == (2, 2)
    assert out["train_sequences"] == ["seq-01", "seq-02"]
    assert out["icp_reference"]["frames"] + out["icp_reference"]["skipped"] == 2


def test_cli_flat_layout_without_slices_is_one_error_line(
        official: tuple[Path, list[Pose], dict[tuple[str, int], int]], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["import-7scenes", str(official[0] / "flat"), str(tmp_path / "s"),
                   "--train", "0:10"])
    assert rc == 2
    assert "--train and --query" in one_error_line(capsys)
