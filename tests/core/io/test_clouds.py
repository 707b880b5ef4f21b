"""Point cloud formats (core.io.clouds): each format written by a test helper reads back the
same points and colours; intensity-only files give grey; georeferenced coordinates keep
millimetres; size limits; and maps built from the same scene as PLY, LAS and E57 agree.

Precision per format, for the coordinates written here (multiples of 2**-16 m, |x| < 256 m,
so exactly representable in float32 and in LAS with a 2**-16 m scale): PLY (float), PCD
(double), PTS / XYZ (17 significant digits), LAS / LAZ (scale 2**-16) and a one-scan E57
without rotation (pye57 writes float32) read back bit-identically. An E57 whose scans carry a
rotation is exact to float32 rounding of the scan-local coordinates (< 1e-6 m here).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.datasets.synthetic import make_demo_scene
from core.errors import SceneFormatError
from core.geometry import Pose
from core.io.clouds import PointCloud, grey_from_intensity, read_cloud
from core.io.scenes import load_image, read_scene, write_cloud

Q = 2.0**-16  # coordinate quantum: exact in float32 (|x| < 256 m) and in LAS at this scale
GEO = np.array([500000.0, 4000000.0, 100.0])  # a UTM-like offset, metres


def quantised(xyz: np.ndarray) -> np.ndarray:
    return np.round(xyz / Q) * Q


def random_cloud(n: int = 2000, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    xyz = quantised(rng.uniform(-20, 20, (n, 3)))
    return PointCloud(xyz, rng.integers(0, 256, (n, 3)).astype(np.uint8))


# --- writers (test helpers): xyz in the file's frame, rgb uint8 or None, intensity or None


def write_pcd(path: Path, xyz: np.ndarray, rgb: np.ndarray | None,
              intensity: np.ndarray | None = None) -> None:
    import open3d as o3d

    t = o3d.t.geometry.PointCloud()
    t.point.positions = o3d.core.Tensor.from_numpy(np.ascontiguousarray(xyz, np.float64))
    if rgb is not None:
        t.point.colors = o3d.core.Tensor.from_numpy(np.ascontiguousarray(rgb))
    if intensity is not None:
        t.point.intensity = o3d.core.Tensor.from_numpy(
            np.ascontiguousarray(intensity[:, None], np.float32))
    assert o3d.t.io.write_point_cloud(path, t)


def write_ascii(path: Path, xyz: np.ndarray, rgb: np.ndarray | None,
                intensity: np.ndarray | None = None) -> None:
    """PTS (with its count line) or XYZ: x y z [i] [r g b], 17 significant digits."""
    cols = [xyz] + ([intensity[:, None]] if intensity is not None else []) \
        + ([rgb.astype(np.float64)] if rgb is not None else [])
    head = f"{len(xyz)}\n" if path.suffix == ".pts" else ""
    rows = np.hstack(cols)
    path.write_text(head + "\n".join(" ".join(f"{v:.17g}" for v in r) for r in rows) + "\n")


def write_las(path: Path, xyz: np.ndarray, rgb: np.ndarray | None,
              intensity: np.ndarray | None = None, offset: np.ndarray | None = None,
              scale: float = Q) -> None:
    """LAS 1.4 point format 3 (16-bit colour, left at zero when ``rgb`` is None); LAZ by
    suffix (lazrs)."""
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.4")
    header.scales = np.full(3, scale)
    header.offsets = np.zeros(3) if offset is None else offset
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if rgb is not None:
        c = rgb.astype(np.uint16) * 257  # 8 -> 16 bit
        las.red, las.green, las.blue = c[:, 0], c[:, 1], c[:, 2]
    if intensity is not None:
        las.intensity = intensity.astype(np.uint16)
    las.write(str(path))


def write_e57(path: Path, xyz: np.ndarray, rgb: np.ndarray | None,
              intensity: np.ndarray | None = None,
              poses: list[tuple[np.ndarray, np.ndarray]] | None = None) -> None:
    """One scan per pose (rotation as quaternion w x y z, translation m; default: one scan,
    identity), the points split evenly and stored in each scan's own frame."""
    import pye57
    from pyquaternion import Quaternion

    poses = poses or [(np.array([1.0, 0, 0, 0]), np.zeros(3))]
    e57 = pye57.E57(str(path), mode="w")
    for idx, (q, t) in zip(np.array_split(np.arange(len(xyz)), len(poses)), poses,
                           strict=True):
        R = Quaternion(q).rotation_matrix
        local = (xyz[idx] - t) @ R  # R.T @ (p - t) per row
        data: dict[str, np.ndarray] = {"cartesianX": local[:, 0], "cartesianY": local[:, 1],
                                       "cartesianZ": local[:, 2]}
        if rgb is not None:
            data |= {"colorRed": rgb[idx, 0], "colorGreen": rgb[idx, 1],
                     "colorBlue": rgb[idx, 2]}
        if intensity is not None:
            data["intensity"] = intensity[idx].astype(np.float64)
        e57.write_scan_raw(data, rotation=q, translation=t)
    e57.close()


Writer = Callable[..., None]
WRITERS: dict[str, Writer] = {".pcd": write_pcd, ".pts": write_ascii, ".xyz": write_ascii,
                              ".las": write_las, ".laz": write_las, ".e57": write_e57}


def convert(src: PointCloud, path: Path) -> Path:
    WRITERS[path.suffix](path, src.xyz, src.rgb)
    return path


# --- reading back


@pytest.mark.parametrize("suffix", sorted(WRITERS))
def test_each_format_reads_back_the_same_points_and_colours(tmp_path, suffix):
    src = random_cloud()
    got = read_cloud(convert(src, tmp_path / f"cloud{suffix}"))
    assert got.xyz.dtype == np.float64
    assert got.rgb.dtype == np.uint8
    np.testing.assert_array_equal(got.xyz, src.xyz)  # bit-identical (module docstring)
    np.testing.assert_array_equal(got.rgb, src.rgb)
    np.testing.assert_array_equal(got.origin, np.zeros(3))


def test_e57_merges_scans_by_their_poses(tmp_path):
    src = random_cloud(3000, seed=1)
    poses = [(np.array([1.0, 0, 0, 0]), np.array([1.0, 2.0, 0.5])),
             (np.array([np.cos(0.4), 0, 0, np.sin(0.4)]), np.array([-3.0, 0.0, 1.0])),
             (np.array([0.9, 0.1, -0.2, 0.3]) / np.linalg.norm([0.9, 0.1, -0.2, 0.3]),
              np.zeros(3))]
    write_e57(tmp_path / "cloud.e57", src.xyz, src.rgb, poses=poses)
    got = read_cloud(tmp_path / "cloud.e57")
    np.testing.assert_allclose(got.xyz, src.xyz, rtol=0, atol=1e-5)  # float32 scan-local
    np.testing.assert_array_equal(got.rgb, src.rgb)


def test_demo_ply_loads_bit_identically_to_the_legacy_reader(tmp_path):
    """The PLY path before core.io.clouds: open3d's legacy reader, colours * 255 + 0.5."""
    import open3d as o3d

    make_demo_scene(tmp_path / "s", seed=1, config={"n_train": 2, "n_query": 1,
                                                     "point_spacing": 0.03})
    path = tmp_path / "s" / "cloud.ply"
    pcd = o3d.io.read_point_cloud(path)
    want_xyz = np.asarray(pcd.points, dtype=np.float64)
    want_rgb = np.clip(np.asarray(pcd.colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    got = read_scene(tmp_path / "s").load_cloud()
    assert got.xyz.dtype == want_xyz.dtype
    assert got.rgb.dtype == want_rgb.dtype
    assert got.xyz.tobytes() == want_xyz.tobytes()
    assert got.rgb.tobytes() == want_rgb.tobytes()
    np.testing.assert_array_equal(got.origin, np.zeros(3))


@pytest.mark.parametrize("suffix", [".pcd", ".pts", ".xyz", ".las", ".e57"])
def test_intensity_only_files_give_grey(tmp_path, suffix):
    src = random_cloud(1000, seed=2)
    inten = np.random.default_rng(3).integers(0, 4096, len(src)).astype(np.float64)
    WRITERS[suffix](tmp_path / f"cloud{suffix}", src.xyz, None, inten)
    got = read_cloud(tmp_path / f"cloud{suffix}")
    assert (got.rgb[:, 0] == got.rgb[:, 1]).all()
    assert (got.rgb[:, 1] == got.rgb[:, 2]).all()
    np.testing.assert_array_equal(got.rgb[:, 0], grey_from_intensity(inten))
    order = np.argsort(inten, kind="stable")
    assert (np.diff(got.rgb[order, 0].astype(int)) >= 0).all()  # monotonic in intensity
    assert got.rgb.min() == 0
    assert got.rgb.max() == 255


@pytest.mark.parametrize(("suffix", "intensity"), [(".xyz", None), (".las", "constant"),
                                                   (".e57", None)])
def test_no_colour_and_no_intensity_is_an_error_naming_the_file(tmp_path, suffix, intensity):
    src = random_cloud(100)
    inten = np.full(len(src), 7.0) if intensity else None
    WRITERS[suffix](tmp_path / f"cloud{suffix}", src.xyz, None, inten)
    with pytest.raises(SceneFormatError, match=rf"no colours .*cloud\{suffix}"):
        read_cloud(tmp_path / f"cloud{suffix}")


def test_georeferenced_cloud_keeps_millimetres(tmp_path):
    rng = np.random.default_rng(4)
    local = rng.uniform(-50, 50, (5000, 3)) + rng.uniform(0, 1e-3, (5000, 3))
    rgb = rng.integers(0, 256, (5000, 3)).astype(np.uint8)
    geo = local + GEO
    want_origin = np.array([500000.0, 4000000.0, 0.0])  # z (~100 m) needs no offset
    write_las(tmp_path / "c.las", geo, rgb, offset=GEO, scale=1e-4)
    write_cloud(tmp_path / "c.ply", PointCloud(geo, rgb))  # doubles: coordinates > 1e4 m
    for path, tol in ((tmp_path / "c.las", 0.5e-4 + 1e-9), (tmp_path / "c.ply", 1e-9)):
        got = read_cloud(path)
        np.testing.assert_array_equal(got.origin, want_origin)
        np.testing.assert_allclose(got.xyz, geo - want_origin, rtol=0, atol=tol)
        # downstream float32 math keeps well under a millimetre of the local coordinates
        assert np.abs(got.xyz.astype(np.float32) - got.xyz).max() < 1e-5
        np.testing.assert_array_equal(got.rgb, rgb)
    # an E57 scan placed by its georeferenced pose: scan-local float32, the pose in double
    write_e57(tmp_path / "c.e57", geo, rgb, poses=[(np.array([1.0, 0, 0, 0]), GEO)])
    got = read_cloud(tmp_path / "c.e57")
    np.testing.assert_allclose(got.xyz + got.origin, geo, rtol=0, atol=1e-5)
    # an explicit origin wins
    got = read_cloud(tmp_path / "c.las", origin=GEO)
    np.testing.assert_allclose(got.xyz, local, rtol=0, atol=0.5e-4 + 1e-9)


def test_too_large_cloud_names_the_limit_and_voxel_size(tmp_path):
    src = random_cloud(1000)
    for suffix in (".las", ".xyz"):  # point count from the header / only after reading
        path = convert(src, tmp_path / f"cloud{suffix}")
        with pytest.raises(SceneFormatError, match=r"limit of 100: .*--voxel-size"):
            read_cloud(path, max_points=100)
    thin = read_cloud(tmp_path / "cloud.las", voxel_size=20.0, max_points=100)
    assert 0 < len(thin) <= 27  # a 40 m cube in 20 m voxels (open3d's grid: 3 per axis)
    with pytest.raises(SceneFormatError, match="a larger --voxel-size"):
        read_cloud(tmp_path / "cloud.las", voxel_size=1.0, max_points=100)


def test_voxel_thinning_averages_positions_and_colours(tmp_path):
    xyz = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [5.1, 5.1, 5.1]])
    rgb = np.array([[0, 0, 0], [255, 255, 255], [10, 20, 30]], np.uint8)
    write_pcd(tmp_path / "c.pcd", xyz, rgb)
    got = read_cloud(tmp_path / "c.pcd", voxel_size=1.0)
    order = np.argsort(got.xyz[:, 0])
    np.testing.assert_allclose(got.xyz[order], [[0.2, 0.2, 0.2], [5.1, 5.1, 5.1]])
    np.testing.assert_array_equal(got.rgb[order], [[128, 128, 128], [10, 20, 30]])


def test_bad_files_give_clear_errors(tmp_path):
    src = random_cloud(500)
    write_cloud(tmp_path / "t.ply", src)
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[: len(data) - 100])
    with pytest.raises(SceneFormatError, match="truncated"):
        read_cloud(tmp_path / "t.ply")
    las = convert(src, tmp_path / "t.las")
    las.write_bytes(las.read_bytes()[:-100])
    with pytest.raises(SceneFormatError, match="LAS"):
        read_cloud(las)
    e57 = convert(src, tmp_path / "t.e57")
    e57.write_bytes(e57.read_bytes()[:200])
    with pytest.raises(SceneFormatError, match="E57"):
        read_cloud(e57)
    xyz = src.xyz.copy()
    xyz[3] = np.nan
    write_ascii(tmp_path / "n.xyz", xyz, src.rgb)
    with pytest.raises(SceneFormatError, match="1 of 500 points with non-finite"):
        read_cloud(tmp_path / "n.xyz")
    (tmp_path / "e.pts").write_text("0\n")
    with pytest.raises(SceneFormatError, match="empty"):
        read_cloud(tmp_path / "e.pts")
    with pytest.raises(SceneFormatError, match=r"unsupported point cloud format '\.obj'"):
        read_cloud(tmp_path / "c.obj")


# --- scenes


SCENE: dict[str, Any] = {"n_train": 16, "n_query": 3, "point_spacing": 0.02}


@pytest.fixture(scope="module")
def demo_scene(tmp_path_factory) -> Path:
    """The demo scene with its cloud quantised to Q (so every format stores it exactly)."""
    root = tmp_path_factory.mktemp("clouds") / "ply"
    make_demo_scene(root, seed=0, config=SCENE)
    c = read_scene(root).load_cloud()
    write_cloud(root / "cloud.ply", PointCloud(quantised(c.xyz), c.rgb))
    return root


def scene_copy(src: Path, dst: Path, suffix: str) -> Path:
    """The scene with its cloud converted to ``suffix`` (images symlinked)."""
    dst.mkdir(parents=True)
    (dst / "images").symlink_to(src / "images")
    shutil.copy(src / "cameras.json", dst / "cameras.json")
    if suffix == ".ply":
        shutil.copy(src / "cloud.ply", dst / "cloud.ply")
    else:
        convert(read_scene(src).load_cloud(), dst / f"cloud{suffix}")
    return dst


def test_scene_finds_its_cloud_and_refuses_two(demo_scene, tmp_path):
    las = scene_copy(demo_scene, tmp_path / "las", ".las")
    sc = read_scene(las)
    assert sc.cloud_path == las / "cloud.las"
    np.testing.assert_array_equal(sc.load_cloud().xyz, read_scene(demo_scene).load_cloud().xyz)
    shutil.copy(demo_scene / "cloud.ply", las / "cloud.ply")
    with pytest.raises(SceneFormatError, match=r"2 point clouds \(cloud.las, cloud.ply\)"):
        read_scene(las)
    (las / "cloud.ply").unlink()
    (las / "cloud.las").unlink()
    with pytest.raises(SceneFormatError, match=r"point cloud not found.*cloud\.e57"):
        read_scene(las).load_cloud()


def geo_scene(src: Path, dst: Path) -> dict[str, Any]:
    """``src`` with its cloud (as LAS) and camera poses shifted by GEO (images symlinked);
    returns the shifted cameras.json document."""
    import json

    dst.mkdir()
    (dst / "images").symlink_to(src / "images")
    doc = json.loads((src / "cameras.json").read_text())
    for rec in doc["images"]:
        R, t = np.array(rec["R"]), np.array(rec["t"])
        rec["t"] = (t - R @ GEO).tolist()  # camera centre + GEO
    (dst / "cameras.json").write_text(json.dumps(doc))
    cloud = read_scene(src).load_cloud()
    write_las(dst / "cloud.las", cloud.xyz + GEO, cloud.rgb, offset=GEO)
    return doc


def test_georeferenced_scene_reads_in_a_local_frame(demo_scene, tmp_path):
    """Cloud and poses shifted by GEO: read_scene subtracts the same origin from both, so
    every point lands at the same camera coordinates as in the original (to float64)."""
    import json

    dst = tmp_path / "geo"
    doc = geo_scene(demo_scene, dst)
    orig = read_scene(demo_scene)
    cloud = orig.load_cloud()
    geo = read_scene(dst)
    np.testing.assert_array_equal(geo.origin, [500000.0, 4000000.0, 0.0])
    gcloud = geo.load_cloud()
    np.testing.assert_array_equal(gcloud.origin, geo.origin)
    np.testing.assert_allclose(gcloud.xyz, cloud.xyz + np.array([0, 0, 100.0]), rtol=0,
                               atol=1e-9)
    for a, b in zip(orig.images, geo.images, strict=True):
        cam_a = cloud.xyz[::97] @ a.cam_from_world.R.T + a.cam_from_world.t
        cam_b = gcloud.xyz[::97] @ b.cam_from_world.R.T + b.cam_from_world.t
        np.testing.assert_allclose(cam_b, cam_a, rtol=0, atol=1e-6)
    # cameras.json's origin, when given, is the one used: here it undoes the shift entirely
    doc["origin"] = GEO.tolist()
    (dst / "cameras.json").write_text(json.dumps(doc))
    pinned = read_scene(dst)
    np.testing.assert_array_equal(pinned.origin, GEO)
    np.testing.assert_allclose(pinned.load_cloud().xyz, cloud.xyz, rtol=0, atol=1e-9)
    for a, b in zip(orig.images, pinned.images, strict=True):
        np.testing.assert_allclose(b.cam_from_world.t, a.cam_from_world.t, rtol=0, atol=1e-8)
    doc["origin"] = [1.0, 2.0]
    (dst / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(SceneFormatError, match="origin"):
        read_scene(dst)


# --- end to end: the same scene as PLY, PCD, LAS and E57 builds the same map


BUILD: dict[str, Any] = {
    "features3d": {"voxel_size": 0.02, "max_keypoints": 2000}, "calibrate": {"enabled": False},
    "matcher": {"grid_max_samples": 10000,
                "coarse": {"max_splits": [255], "positive_weight": [4.0]},
                "fine": {"n_trees": [10], "max_splits": [1023], "positive_weight": [1.0]}},
}


@pytest.mark.slow
def test_maps_from_ply_pcd_las_e57_agree(demo_scene, tmp_path):
    from core.build.mapbuild import build_map
    from core.map.mapio import load_map
    from core.query.localize import localize_image

    results: dict[str, tuple[np.ndarray, list[Pose | None]]] = {}
    queries = read_scene(demo_scene).split("query")
    for suffix in (".ply", ".pcd", ".las", ".e57"):
        scene = scene_copy(demo_scene, tmp_path / suffix[1:], suffix)
        out = tmp_path / "maps" / suffix[1:]
        # one work dir: the cloud-dependent stages are keyed by the cloud file and recompute,
        # the matcher is keyed by a digest of its training data and is reused when that data
        # is bit-identical (as the production build would)
        build_map(scene, out, preset="fast", overrides=BUILD, work_dir=tmp_path / "work")
        m = load_map(out)
        poses = [localize_image(m, load_image(q.path), q.camera).cam_from_world
                 for q in queries]
        results[suffix] = (m.xyz, poses)
    ref_xyz, ref_poses = results[".ply"]
    assert sum(p is not None for p in ref_poses) >= 2, ref_poses  # the demo queries localize
    for suffix in (".pcd", ".las", ".e57"):
        xyz, poses = results[suffix]
        np.testing.assert_array_equal(xyz, ref_xyz)  # the clouds load bit-identically
        for p, r in zip(poses, ref_poses, strict=True):
            assert (p is None) == (r is None)
            if p is not None and r is not None:
                assert np.linalg.norm(p.center - r.center) < 1e-3
                assert np.abs(p.R - r.R).max() < 1e-6


@pytest.mark.slow
def test_georeferenced_map_answers_in_the_scans_frame(demo_scene, tmp_path):
    """A map built from a scene shifted by GEO localizes its queries in the shifted (scan)
    frame: camera centres near 500 km / 4000 km, priors given in that frame, evaluate scoring
    as for the unshifted scene."""
    from core.build.mapbuild import build_map
    from core.eval.evaluate import evaluate
    from core.map.mapio import load_map
    from core.pose.prior import PosePrior
    from core.query.localize import localize_image

    dst = tmp_path / "geo"
    geo_scene(demo_scene, dst)
    build_map(dst, tmp_path / "maps" / "geo", preset="fast", overrides=BUILD)
    m = load_map(tmp_path / "maps" / "geo")
    np.testing.assert_array_equal(m.origin, [500000.0, 4000000.0, 0.0])
    q = read_scene(demo_scene).split("query")[0]
    truth = q.cam_from_world.center + GEO  # in the scan's frame
    res = localize_image(m, load_image(q.path), q.camera)
    assert res.success, res.reason
    assert res.cam_from_world is not None
    assert np.linalg.norm(res.cam_from_world.center - truth) < 0.03
    assert res.inlier_points3d is not None
    assert np.all(np.abs(res.inlier_points3d[:, 0] - GEO[0]) < 50)  # scan-frame points
    near = PosePrior.from_mapping({"position": np.add(truth, [0.3, 0.0, 0.0]).tolist(),
                                   "radius_m": 1.0})
    far = PosePrior.from_mapping({"position": np.add(truth, [3.0, 0.0, 0.0]).tolist(),
                                  "radius_m": 1.0})
    assert localize_image(m, load_image(q.path), q.camera, prior=near).success
    assert not localize_image(m, load_image(q.path), q.camera, prior=far).success
    summary = evaluate(m, dst)["summary"]
    assert summary["median_position_m"] < 0.03


def _ascii_pcd(rows: list[str], data: str = "ascii") -> bytes:
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
            "COUNT 1 1 1 1\n"
            f"WIDTH {len(rows)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(rows)}\n"
            f"DATA {data}\n")
    return (head + "\n".join(rows) + "\n").encode()


def test_pcd_open3d_would_misread_is_refused(tmp_path: Path) -> None:
    """Issue 33 item 5: open3d read `DATA zstd` as uninitialised memory and an ASCII row with
    letters as a point at the origin."""
    good = tmp_path / "good.pcd"
    good.write_bytes(_ascii_pcd(["1 2 3 10", "4.5 -6e-1 7 20", "+1E2 0 0 30"]))
    assert np.allclose(read_cloud(good).xyz, np.array([[1, 2, 3], [4.5, -0.6, 7], [100, 0, 0.0]]))
    for name, content, match in (
            ("z.pcd", _ascii_pcd(["1 2 3 4"], data="zstd"), "DATA 'zstd' cannot be read"),
            ("l.pcd", _ascii_pcd(["1 2 3 4", "a b c d"]), "row 2 is not numbers"),
            ("n.pcd", b"# .PCD v0.7\nVERSION 0.7\nPOINTS 1\n", "no DATA line")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(SceneFormatError, match=match):
            read_cloud(tmp_path / name)


def test_las_with_an_impossible_vlr_count_is_refused_at_once(tmp_path: Path) -> None:
    """Issue 33 item 2: the VLR count at offset 100 set to 0xFFFFFFFF made laspy loop inside
    the server (RSS 4.7 GB after 139 s)."""
    import time

    xyz = np.random.default_rng(0).uniform(0, 1, (50, 3))
    write_las(tmp_path / "c.las", xyz, None, np.arange(50, dtype=np.uint16))
    assert len(read_cloud(tmp_path / "c.las")) == 50
    data = bytearray((tmp_path / "c.las").read_bytes())
    data[100:104] = b"\xff\xff\xff\xff"
    (tmp_path / "bad.las").write_bytes(bytes(data))
    t0 = time.monotonic()
    with pytest.raises(SceneFormatError, match="LAS header is inconsistent"):
        read_cloud(tmp_path / "bad.las")
    assert time.monotonic() - t0 < 5
