"""Training-set generation on known geometry: back ray tracing, DBF, alpha pairing."""

import numpy as np

from core.geometry import Camera, Pose
from core.matching.trainingset import (
    TrainingSet,
    pair_one_to_one,
    pairs_for_image,
    sample_negatives,
    zbuffer,
)

CAM = Camera(500.0, 500.0, 159.5, 119.5, 320, 240)
IDENTITY = Pose(np.eye(3), np.zeros(3))


def wall(z: float, spacing: float = 0.004, half: float = 1.5) -> np.ndarray:
    g = np.arange(-half, half, spacing)
    xx, yy = np.meshgrid(g, g)
    return np.c_[xx.ravel(), yy.ravel(), np.full(xx.size, z)]


def test_zbuffer_keeps_nearest_surface():
    cloud = np.vstack([wall(2.0), wall(3.0)])
    depth = zbuffer(CAM.K, IDENTITY, cloud, CAM.width, CAM.height)
    assert np.allclose(depth[np.isfinite(depth)], 2.0)
    assert np.isfinite(depth).mean() > 0.99


def test_dbf_removes_keypoints_behind_a_wall():
    # front wall at 2 m covering the left half of the view, back wall at 4 m everywhere
    front = wall(2.0)
    front = front[front[:, 0] < 0.0]
    cloud = np.vstack([front, wall(4.0, 0.008, 3.0)])
    rng = np.random.default_rng(0)
    # keypoints on the back wall, half of them hidden behind the front wall
    kp = np.c_[rng.uniform(-1.2, 1.2, 200), rng.uniform(-0.9, 0.9, 200), np.full(200, 4.0)]
    uv = kp[:, :2] / 4.0 * 500 + [159.5, 119.5]
    occluded = kp[:, 0] / 4.0 * 2.0 < -0.02  # ray crosses the front wall (x<0 at z=2)
    visible_side = kp[:, 0] / 4.0 * 2.0 > 0.02
    kp2d = uv + rng.normal(0, 0.5, uv.shape)  # a SIFT keypoint near every projection
    pr = pairs_for_image(CAM, IDENTITY, cloud, kp, kp2d, {"tau_px": 5, "phi_m": 0.05})
    paired = np.zeros(200, bool)
    paired[pr.kp3d] = True
    assert not paired[occluded].any(), "occluded keypoints must be filtered by DBF"
    assert paired[visible_side].mean() > 0.9
    # without DBF (huge phi) the occluded ones would pair
    pr2 = pairs_for_image(CAM, IDENTITY, cloud, kp, kp2d, {"tau_px": 5, "phi_m": 100.0})
    assert np.isin(np.flatnonzero(occluded), pr2.kp3d).mean() > 0.9


def test_dbf_drops_keypoints_over_holes():
    cloud = wall(2.0)
    cloud = cloud[cloud[:, 0] > 0.0]  # hole: nothing on the left
    kp = np.array([[-0.5, 0.0, 2.0], [0.5, 0.0, 2.0]])
    uv = kp[:, :2] / 2.0 * 500 + [159.5, 119.5]
    pr = pairs_for_image(CAM, IDENTITY, cloud, kp, uv, {})
    assert pr.kp3d.tolist() == [1]


def test_alpha_pairing_is_one_to_one_and_nearest_wins():
    proj = np.array([[10.0, 10.0], [12.0, 10.0], [50.0, 50.0], [80.0, 80.0]])
    kp2d = np.array([[11.2, 10.0], [10.5, 10.0], [53.0, 50.0], [90.0, 80.0]])
    ip, ik, d = pair_one_to_one(proj, kp2d, alpha=5.0)
    pairs = set(zip(ip.tolist(), ik.tolist(), strict=True))
    # projection 0 takes keypoint 1 (0.5 px beats 1.2 px); projection 1 is then left with
    # keypoint 0 (0.8 px, and keypoint 0's nearest projection is 1: mutual); 2 pairs with 2
    # (3 px); projection 3 has nothing within alpha (10 px)
    assert pairs == {(0, 1), (1, 0), (2, 2)}
    assert len(set(ip.tolist())) == len(ip)
    assert len(set(ik.tolist())) == len(ik)
    assert np.all(d < 5.0)


def test_negatives_respect_beta_and_gamma():
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 3, (300, 3))
    desc3d = rng.random((300, 32)).astype(np.float32)
    desc3d /= np.linalg.norm(desc3d, axis=1, keepdims=True)
    pos_kp = rng.integers(0, 300, 500)
    pos_desc = rng.random((500, 128)).astype(np.float32)
    cfg = {"beta_m": 0.5, "gamma": 0.3, "negatives_per_positive": 3,
           "hard_negatives_per_positive": 1}
    npos, nkp = sample_negatives(pos_kp, pos_desc, xyz, desc3d, cfg)
    assert len(npos) > 1000
    assert np.all(np.linalg.norm(xyz[pos_kp[npos]] - xyz[nkp], axis=1) >= 0.5)
    assert np.all(np.linalg.norm(desc3d[pos_kp[npos]] - desc3d[nkp], axis=1) >= 0.3)
    ts = TrainingSet(pos_desc, pos_kp, np.zeros(500, np.int64), npos, nkp)
    X, y = ts.pairs(desc3d)
    assert X.shape == (500 + len(npos), 160)
    assert y.sum() == 500
