"""7-Scenes importer: slice parsing, validation, and a small real import (skipped without data)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from core.datasets.sevenscenes import (
    ImportReport,
    VoxelAccumulator,
    import_7scenes,
    parse_slice,
)
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import project
from core.io.scenes import read_scene

DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "7scenes-redkitchen"


def need_data() -> Path:
    if not (DATA / "frame-000000.color.jpg").is_file():
        pytest.skip(f"7-Scenes redkitchen data not found at {DATA}")
    return DATA


@pytest.mark.parametrize(("text", "expected"), [
    ("0:550:1", slice(0, 550, 1)),
    ("560:700:5", slice(560, 700, 5)),
    ("0:20", slice(0, 20, None)),
    (" 10: ", slice(10, None, None)),
    (":30:3", slice(None, 30, 3)),
    ("7", slice(7, 8, None)),
])
def test_parse_slice(text: str, expected: slice) -> None:
    assert parse_slice(text) == expected


@pytest.mark.parametrize("text", ["", "  ", "a:b", "1:2:3:4", "0:10:0", "0:10:-1", "-5:10",
                                  "10:5", "1.5:3", "x"])
def test_parse_slice_rejects(text: str) -> None:
    with pytest.raises(InvalidInputError):
        parse_slice(text)


def test_missing_or_empty_source(tmp_path: Path) -> None:
    with pytest.raises(SceneFormatError, match="not found"):
        import_7scenes(tmp_path / "nope", tmp_path / "out", slice(0, 2), slice(5, 6))
    (tmp_path / "empty").mkdir()
    with pytest.raises(SceneFormatError, match="no frame"):
        import_7scenes(tmp_path / "empty", tmp_path / "out", slice(0, 2), slice(5, 6))


def test_selection_errors() -> None:
    src = need_data()
    with pytest.raises(SceneFormatError, match="missing"):
        import_7scenes(src, Path("/nonexistent"), slice(0, 10), slice(5000, 5010))
    with pytest.raises(InvalidInputError, match="both train and query"):
        import_7scenes(src, Path("/nonexistent"), slice(0, 10), slice(5, 6))
    with pytest.raises(InvalidInputError, match="voxel_size"):
        import_7scenes(src, Path("/nonexistent"), slice(0, 2), slice(5, 6), voxel_size=0.0)


def test_no_baseline_keeps_depth_pose(tmp_path: Path) -> None:
    src = need_data()
    rep = import_7scenes(src, tmp_path, slice(0, 20, 10), slice(30, 31), voxel_size=0.05,
                         measure_registration=False, color_baseline=False, fuse_every=2)
    assert rep.color_offset == (0.0, 0.0, 0.0)
    assert not rep.registration_measured
    im = read_scene(tmp_path).split("query")[0]
    T = np.loadtxt(src / "frame-000030.pose.txt")
    np.testing.assert_allclose(im.cam_from_world.center, T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(im.cam_from_world.R, T[:3, :3].T, atol=1e-3)


def test_voxel_accumulator_means_and_views() -> None:
    acc = VoxelAccumulator(0.1)
    acc.add(np.array([[0.01, 0.01, 0.01], [0.03, 0.05, 0.07], [1.05, 0.0, 0.0]]),
            np.array([[10, 20, 30], [30, 40, 50], [0, 0, 0]], float))
    acc.add(np.array([[0.02, 0.03, 0.04]]), np.array([[20, 30, 40]], float))
    cloud = acc.cloud(min_views=2)
    assert len(cloud) == 1
    np.testing.assert_allclose(cloud.xyz[0], [0.02, 0.03, 0.04])
    np.testing.assert_array_equal(cloud.rgb[0], [20, 30, 40])
    assert len(acc.cloud(min_views=1)) == 2


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ImportReport]:
    src = need_data()
    dst = tmp_path_factory.mktemp("redkitchen")
    stages: list[tuple[str, float]] = []
    rep = import_7scenes(src, dst, parse_slice("0:20:5"), parse_slice("560:566:5"),
                         voxel_size=0.02, progress=lambda s, f: stages.append((s, f)))
    assert {s for s, _ in stages} == {"registration", "fusion", "writing"}
    assert stages[-1] == ("writing", 1.0)
    return dst, rep


def test_small_import_reads_back(small_scene: tuple[Path, ImportReport]) -> None:
    dst, rep = small_scene
    assert (rep.n_train, rep.n_query) == (4, 2)
    assert rep.registration_measured
    fx, _fy, cx, cy = rep.color_intrinsics
    assert 505 < fx < 545
    assert abs(cx - 320) < 15
    assert abs(cy - 240) < 15
    scene = read_scene(dst)
    assert [im.file for im in scene.split("query")] == [
        "images/frame-000560.color.jpg", "images/frame-000565.color.jpg"]
    assert len(scene.split("train")) == 4
    for im in scene.images:
        R = im.cam_from_world.R
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert abs(np.linalg.det(R) - 1) < 1e-9
        assert (im.camera.fx, im.camera.cx, im.camera.width) == (fx, cx, 640)
    cloud = scene.load_cloud()
    assert len(cloud) == rep.n_points > 5000
    # the depth camera centre of frame 0 (pose.txt) is kept despite orthonormalisation
    T = np.loadtxt(DATA / "frame-000000.pose.txt")
    im0 = scene.split("train")[0]
    depth_pose = rep.registration.depth_pose(im0.cam_from_world)
    np.testing.assert_allclose(depth_pose.center, T[:3, 3], atol=1e-9)
    assert abs(rep.color_rotation_deg[2]) > 0.0  # the rigid model (roll) was fitted


def _visible_colour_corr(scene_dir: Path, shift_px: float) -> float:
    """Correlation of cloud grey vs image grey at z-buffer-visible projected points."""
    scene = read_scene(scene_dir)
    cloud = scene.load_cloud()
    im = scene.split("train")[1]
    bgr = cv2.imread(str(im.path))
    assert bgr is not None
    img = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(float)
    uv, z = project(im.camera.K, im.cam_from_world, cloud.xyz)
    uv[:, 0] += shift_px
    ui = np.round(uv).astype(int)
    m = (z > 0.1) & (ui[:, 0] >= 0) & (ui[:, 0] < 640) & (ui[:, 1] >= 0) & (ui[:, 1] < 480)
    pix, z, rgb = ui[m, 1] * 640 + ui[m, 0], z[m], cloud.rgb[m].astype(float)
    zbuf = np.full(640 * 480, np.inf)
    np.minimum.at(zbuf, pix, z)
    vis = z < zbuf[pix] + 0.04
    assert vis.sum() > 5000
    grey = rgb[vis] @ [0.299, 0.587, 0.114]
    return float(np.corrcoef(grey, img.ravel()[pix[vis]])[0, 1])


def test_cloud_reprojects_into_train_image(small_scene: tuple[Path, ImportReport]) -> None:
    dst, _ = small_scene
    good = _visible_colour_corr(dst, 0.0)
    shifted = _visible_colour_corr(dst, 12.0)
    assert good > 0.9, good
    assert good > shifted + 0.05, (good, shifted)


def test_frame_names_must_match_whole(tmp_path: Path) -> None:
    """Issue 12: the frame name pattern ended in `$`, so "frame-000000.color.jpg\\n" counted."""
    from core.datasets.sevenscenes import list_frames

    src = tmp_path / "seq"
    src.mkdir()
    (src / "frame-000000.color.jpg\n").write_bytes(b"")
    (src / "frame-000003.color.jpg").write_bytes(b"")
    assert list_frames(src) == [3]


def test_official_layout_imports_to_the_same_scene(small_scene: tuple[Path, ImportReport],
                                                   tmp_path: Path) -> None:
    """Issue 13: the redkitchen frames rearranged as 7-Scenes is distributed (seq-01 training,
    seq-02 test, .color.png, split files) import to the scene of the flat import."""
    from tests.core.datasets.fake_7scenes import write_official_layout

    flat_dir, flat_rep = small_scene
    write_official_layout(need_data(), tmp_path / "src", {"seq-01": [0, 5, 10, 15]},
                          {"seq-02": [560, 565]})
    rep = import_7scenes(tmp_path / "src", tmp_path / "scene", parse_slice("0::1"),
                         parse_slice("0::1"), voxel_size=0.02)
    assert (rep.layout, rep.train_sequences, rep.query_sequences) == (
        "sequences", ("seq-01",), ("seq-02",))
    assert (rep.n_train, rep.n_query, rep.n_points) == (
        flat_rep.n_train, flat_rep.n_query, flat_rep.n_points)
    assert rep.color_intrinsics == flat_rep.color_intrinsics
    a, b = read_scene(flat_dir), read_scene(tmp_path / "scene")
    for x, y in zip(a.images, b.images, strict=True):
        assert x.split == y.split
        assert y.file.startswith(f"images/seq-0{1 if y.split == 'train' else 2}/frame-")
        np.testing.assert_array_equal(y.cam_from_world.R, x.cam_from_world.R)
        np.testing.assert_array_equal(y.cam_from_world.t, x.cam_from_world.t)
    ca, cb = a.load_cloud(), b.load_cloud()
    np.testing.assert_allclose(cb.xyz[np.lexsort(cb.xyz.T)], ca.xyz[np.lexsort(ca.xyz.T)],
                               atol=1e-9)
