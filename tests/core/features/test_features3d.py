"""3D keypoints and RIFT on small synthetic clouds (5 mm voxels, a few 10k points)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from core.errors import InvalidInputError
from core.features import features3d as f3
from core.features import scalespace

VOXEL = 0.005
CFG: dict[str, Any] = {"voxel_size": VOXEL, "normal_radius": 0.015, "sift3d": {"min_scale": 0.01},
       "rift": {"radius": 0.06, "gradient_radius": 0.012}, "max_keypoints": 0}


def blob_plane(seed: int = 0, size: float = 0.8, uniform_from: float = 0.5,
               spacing: float = VOXEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane z = 0 with Gaussian colour blobs for x < uniform_from, flat grey beyond.

    Returns xyz (N, 3), rgb (N, 3) uint8 and blobs (B, 3): centre x, y and sigma (m).
    """
    rng = np.random.default_rng(seed)
    n = round(size / spacing)
    g = (np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
         + 0.5 + rng.uniform(-0.3, 0.3, (n * n, 2))) * spacing
    cx, cy = np.meshgrid(np.arange(0.07, uniform_from - 0.06, 0.1), np.arange(0.07, size - 0.05,
                                                                               0.1))
    blobs = np.column_stack([cx.ravel() + rng.uniform(-0.01, 0.01, cx.size),
                             cy.ravel() + rng.uniform(-0.01, 0.01, cx.size),
                             rng.uniform(0.012, 0.02, cx.size)])
    inten = np.full(len(g), 0.5)
    for (bx, by, s), a in zip(blobs, rng.choice([-0.35, 0.35], len(blobs)), strict=True):
        inten += a * np.exp(-((g[:, 0] - bx) ** 2 + (g[:, 1] - by) ** 2) / (2 * s * s))
    xyz = np.column_stack([g, rng.normal(0.0, 2e-4, len(g))])
    tint = np.array([1.0, 0.9, 0.8])  # a colour, not grey: intensity comes from RGB
    rgb = np.clip(inten[:, None] * tint * 255 + 0.5, 0, 255).astype(np.uint8)
    return xyz, rgb, blobs


def random_motion(seed: int) -> tuple[np.ndarray, np.ndarray]:
    R = Rotation.random(random_state=seed).as_matrix()
    return R, np.array([0.3, -1.2, 2.0])


def test_sift3d_fires_on_blobs_not_on_uniform_patch() -> None:
    xyz, rgb, blobs = blob_plane()
    kp, scale, resp = f3.detect_keypoints(xyz, rgb, CFG)
    assert kp.shape[1] == 3
    assert scale.dtype == np.float32
    assert resp.dtype == np.float32
    assert np.all(np.diff(resp) <= 0)  # strongest first
    # no keypoint on the flat half (blobs end ~ 3 sigma before x = 0.44)
    assert np.all(kp[:, 0] < 0.5)
    d, j = cKDTree(blobs[:, :2]).query(kp[:, :2])
    hit = d < 0.01
    assert hit.mean() > 0.5  # most keypoints sit on blob centres
    found = np.unique(j[hit])
    assert len(found) >= 0.8 * len(blobs)  # and most blobs are found
    # at about the right scale (blob sigma, DoG scales are 2^(1/3) apart)
    ratio = scale[hit] / blobs[j[hit], 2]
    assert 0.6 < np.median(ratio) < 1.6


def test_sift3d_rejects_blobs_cut_by_the_cloud_border() -> None:
    xyz, rgb, blobs = blob_plane(seed=1, size=0.5, uniform_from=0.5)
    keep = xyz[:, 1] > 0.07  # the first row of blobs is cut in half by the border
    xyz, rgb = xyz[keep], rgb[keep]
    inner = np.flatnonzero(blobs[:, 1] > 0.12)
    at_border = []
    for offset in (100.0, 0.5):  # border test off, strict
        kp, _, _ = f3.detect_keypoints(xyz, rgb, {**CFG, "sift3d": {"max_border_offset": offset}})
        at_border.append(int(np.sum(kp[:, 1] < 0.085)))
        d, j = cKDTree(blobs[:, :2]).query(kp[:, :2])
        assert set(inner) <= set(j[d < 0.01])  # whole blobs are kept either way
    assert at_border[0] >= 3
    assert at_border[1] == 0


def test_uniform_cloud_has_no_sift_keypoints() -> None:
    xyz, rgb, _ = blob_plane(size=0.3, uniform_from=0.0)
    kp, scale, resp = f3.detect_keypoints(xyz, rgb, CFG)
    assert kp.shape == (0, 3)
    assert scale.shape == (0,)
    assert resp.shape == (0,)
    out = f3.extract_3d(xyz, rgb, CFG)
    assert len(out) == 0
    assert out.descriptors.shape == (0, 32)


@pytest.mark.slow
def test_sift3d_is_repeatable_under_rigid_motion() -> None:
    xyz, rgb, _ = blob_plane(seed=1)
    kp0, _, _ = f3.detect_keypoints(xyz, rgb, CFG)
    R, t = random_motion(3)
    kp1, _, _ = f3.detect_keypoints(xyz @ R.T + t, rgb, CFG)
    assert len(kp0) > 20
    fwd, _ = cKDTree(kp1).query(kp0 @ R.T + t)
    back, _ = cKDTree(kp0 @ R.T + t).query(kp1)
    assert np.mean(fwd < 2 * VOXEL) > 0.7  # (0.79-0.93 over seeds and motions)
    assert np.mean(back < 2 * VOXEL) > 0.6  # the resampled cloud adds a few weak ones


def noise_plane(seed: int = 0, size: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Plane z = 0 (jittered 5 mm grid) with a random, non-repeating colour texture."""
    rng = np.random.default_rng(seed)
    n = round(size / VOXEL)
    g = (np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
         + 0.5 + rng.uniform(-0.3, 0.3, (n * n, 2))) * VOXEL
    inten = np.full(len(g), 0.5)
    for bx, by, s, a in zip(*rng.uniform([0, 0, 0.008, -0.2], [size, size, 0.03, 0.2], (400, 4)).T,
                            strict=True):
        inten += a * np.exp(-((g[:, 0] - bx) ** 2 + (g[:, 1] - by) ** 2) / (2 * s * s))
    rgb = np.clip(np.column_stack([inten, inten ** 2, np.sqrt(np.clip(inten, 0, 1))]) * 255,
                  0, 255).astype(np.uint8)
    return np.column_stack([g, np.zeros(len(g))]), rgb


@pytest.mark.slow
def test_scale_space_tiling_is_exact(monkeypatch: pytest.MonkeyPatch) -> None:
    xyz, rgb, _ = blob_plane(seed=5, size=0.4)
    R, _ = random_motion(5)
    xyz = xyz @ R.T
    kp_one = f3.detect_keypoints(xyz, rgb, CFG)
    monkeypatch.setattr(scalespace, "MAX_CELLS", 40 ** 3)  # many small blocks instead of one
    kp_many = f3.detect_keypoints(xyz, rgb, CFG)
    for a, b in zip(kp_one, kp_many, strict=True):
        np.testing.assert_array_equal(a, b)


def _rift(xyz: np.ndarray, rgb: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """RIFT at kp as extract_3d computes it: voxelised cloud, PCA normals."""
    vx, inten = scalespace.voxelize(xyz, rgb, VOXEL)
    normals, _ = f3.normals_curvature(vx, CFG["normal_radius"])
    return f3.describe_rift(vx, inten, normals, kp, CFG)


@pytest.mark.parametrize("kind", ["in-plane", "3d"])
def test_rift_is_rotation_invariant(kind: str) -> None:
    xyz, rgb = noise_plane()
    kp = np.column_stack([np.random.default_rng(1).uniform(0.1, 0.4, (60, 2)), np.zeros(60)])
    if kind == "in-plane":
        R, t = Rotation.from_euler("z", 73, degrees=True).as_matrix(), np.array([0.5, 0.2, 0.0])
    else:
        R, t = random_motion(7)
    d0, d1 = _rift(xyz, rgb, kp), _rift(xyz @ R.T + t, rgb, kp @ R.T + t)
    assert d0.shape == (len(kp), 32)
    assert d0.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d0, axis=1), 1.0, atol=1e-5)
    same = np.sum(d0 * d1, axis=1)  # the cloud was resampled: not bit-exact
    other = (d0 @ d1.T)[~np.eye(len(kp), dtype=bool)]
    assert same.mean() > 0.95
    assert same.min() > 0.85
    assert other.mean() < same.mean() - 0.15


def test_rift_is_exactly_invariant_without_resampling() -> None:
    xyz, rgb = noise_plane(seed=3, size=0.3)
    vx, inten = scalespace.voxelize(xyz, rgb, VOXEL)
    normals, _ = f3.normals_curvature(vx, CFG["normal_radius"])
    kp = vx[::997]
    R, t = random_motion(11)
    d0 = f3.describe_rift(vx, inten, normals, kp, CFG)
    d1 = f3.describe_rift(vx @ R.T + t, inten, -normals @ R.T, kp @ R.T + t, CFG)
    np.testing.assert_allclose(d0, d1, atol=1e-4)  # flipped normals: the sign is irrelevant


@pytest.mark.slow
def test_rift_survives_resampling_of_a_rotated_cloud() -> None:
    xyz, rgb, _ = blob_plane(seed=4, size=0.5, uniform_from=0.5)
    k0 = f3.extract_3d(xyz, rgb, CFG)
    R, t = Rotation.from_euler("zx", [40, 25], degrees=True).as_matrix(), np.array([1.0, 0, 0])
    k1 = f3.extract_3d(xyz @ R.T + t, rgb, CFG)
    d, j = cKDTree(k1.xyz).query(k0.xyz @ R.T + t)
    ok = d < 2 * VOXEL
    assert ok.sum() > 10
    cos = np.sum(k0.descriptors[ok] * k1.descriptors[j[ok]], axis=1)
    assert np.median(cos) > 0.9


def box_cloud(size: float = 0.4, spacing: float = VOXEL) -> tuple[np.ndarray, np.ndarray]:
    """Surface of an axis-aligned cube [0, size]^3 (all six faces), grey."""
    u = np.arange(0.0, size + 1e-9, spacing)
    a, b = (m.ravel() for m in np.meshgrid(u, u, indexing="ij"))
    faces = []
    for axis in range(3):
        for side in (0.0, size):
            f = np.empty((a.size, 3))
            f[:, axis], f[:, (axis + 1) % 3], f[:, (axis + 2) % 3] = side, a, b
            faces.append(f)
    xyz = np.unique(np.round(np.concatenate(faces) / spacing * 2).astype(np.int64), axis=0)
    pts = xyz * spacing / 2 + np.random.default_rng(0).normal(0, 2e-4, xyz.shape)
    return pts, np.full(xyz.shape, 128, np.uint8)


def test_harris3d_fires_on_box_corners_only() -> None:
    xyz, rgb = box_cloud()
    cfg = {**CFG, "detector": "harris3d", "harris3d": {"radius": 0.03, "nms_radius": 0.05}}
    kp, scale, resp = f3.detect_keypoints(xyz, rgb, cfg)
    corners = np.array([[x, y, z] for x in (0, 0.4) for y in (0, 0.4) for z in (0, 0.4)])
    d, j = cKDTree(corners).query(kp)
    assert np.all(d < 0.03)  # nothing on faces or along edges
    assert len(np.unique(j)) == 8  # every corner found
    assert np.all(scale == np.float32(0.03))
    assert np.all(resp >= 1e-3)


def test_curvature_channel_sees_geometry_that_intensity_misses() -> None:
    xyz, rgb, _ = blob_plane(size=0.4, uniform_from=0.0)  # flat grey
    r2 = (xyz[:, 0] - 0.2) ** 2 + (xyz[:, 1] - 0.2) ** 2
    xyz[:, 2] += 0.04 * np.exp(-r2 / (2 * 0.025 ** 2))  # a bump
    assert len(f3.detect_keypoints(xyz, rgb, CFG)[0]) == 0
    cfg = {**CFG, "sift3d": {"min_scale": 0.005, "channel": "curvature",
                             "min_contrast_curvature": 0.001}}
    kp, _, _ = f3.detect_keypoints(xyz, rgb, cfg)
    r = np.hypot(kp[:, 0] - 0.2, kp[:, 1] - 0.2)
    assert len(kp) > 0
    assert r.min() < 0.015
    assert r.max() < 0.08


def test_extract_3d_output_and_progress() -> None:
    xyz, rgb, _ = blob_plane(size=0.5)
    stages: list[tuple[str, float]] = []
    out = f3.extract_3d(xyz, rgb, {**CFG, "max_keypoints": 10},
                        progress=lambda s, f: stages.append((s, f)))
    assert len(out) == 10
    assert out.xyz.dtype == np.float64
    assert out.descriptors.shape == (10, 32)
    assert out.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(out.descriptors, axis=1), 1.0, atol=1e-5)
    assert np.all(np.diff(out.response) <= 0)
    assert stages[0][1] == 0.0
    assert stages[-1] == ("done", 1.0)
    assert [f for _, f in stages] == sorted(f for _, f in stages)
    # keypoints are points of the voxelised cloud
    assert np.all(cKDTree(xyz).query(out.xyz)[0] < VOXEL)


def test_descriptor_length_follows_config() -> None:
    xyz, rgb, _ = blob_plane(size=0.4)
    out = f3.extract_3d(xyz, rgb, {**CFG, "rift": {"n_rings": 3, "n_bins": 5}})
    assert out.descriptors.shape == (len(out), 15)


@pytest.mark.parametrize(("xyz", "rgb"), [
    (np.zeros((10, 2)), np.zeros((10, 3), np.uint8)),
    (np.zeros((0, 3)), np.zeros((0, 3), np.uint8)),
    (np.zeros(30), np.zeros((10, 3), np.uint8)),
    (np.full((10, 3), np.nan), np.zeros((10, 3), np.uint8)),
    (np.full((10, 3), np.inf), np.zeros((10, 3), np.uint8)),
    (np.zeros((10, 3)), np.zeros((10, 3))),  # rgb not uint8
    (np.zeros((10, 3)), np.zeros((9, 3), np.uint8)),
    (np.array([["a", "b", "c"]]), np.zeros((1, 3), np.uint8)),
])
def test_bad_cloud_raises(xyz: np.ndarray, rgb: np.ndarray) -> None:
    with pytest.raises(InvalidInputError):
        f3.extract_3d(xyz, rgb)
    with pytest.raises(InvalidInputError):
        f3.detect_keypoints(xyz, rgb)


def test_bad_describe_inputs_raise() -> None:
    xyz = np.random.default_rng(0).uniform(size=(50, 3))
    inten, normals = np.zeros(50), np.tile([0.0, 0.0, 1.0], (50, 1))
    with pytest.raises(InvalidInputError):
        f3.describe_rift(xyz, inten[:40], normals, xyz[:3])
    with pytest.raises(InvalidInputError):
        f3.describe_rift(xyz, inten, normals, np.full((2, 3), np.nan))
    with pytest.raises(InvalidInputError):
        f3.describe_rift(xyz, inten, normals[:, :2], xyz[:3])
    assert f3.describe_rift(xyz, inten, normals, np.zeros((0, 3))).shape == (0, 32)


@pytest.mark.parametrize("config", [
    {"detector": "sift"}, {"voxel_size": 0}, {"voxel_size": -0.01}, {"voxel_size": "1cm"},
    {"sift3d": {"channel": "rgb"}}, {"sift3d": {"n_octaves": 0}},
    {"sift3d": {"n_scales_per_octave": 2.5}}, {"sift3d": {"min_contrast": -1}},
    {"rift": {"radius": float("nan")}}, {"rift": {"n_bins": 0}}, {"max_keypoints": -1},
    {"harris3d": {"threshold": float("inf")}}, {"unknown": 1}, {"rift": {"typo": 1}},
])
def test_bad_config_raises(config: dict) -> None:
    xyz, rgb, _ = blob_plane(size=0.1)
    with pytest.raises(InvalidInputError):
        f3.detect_keypoints(xyz, rgb, config)
