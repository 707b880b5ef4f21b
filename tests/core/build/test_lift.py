"""Lifting training keypoints through the cloud's z-buffered depth."""

import numpy as np
import pytest

from core.build.lift import lift_keypoints
from core.errors import InvalidInputError, MapFormatError
from core.features.lifted import LiftedFeatures, quantize
from core.geometry import Camera, Pose

CAM = Camera(400.0, 400.0, 159.5, 119.5, 320, 240)


def _plane(z: float, x0: float, x1: float, step: float = 0.004) -> np.ndarray:
    xs = np.arange(x0, x1, step)
    ys = np.arange(-1.0, 1.0, step)
    X, Y = np.meshgrid(xs, ys)
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])


def test_keypoints_land_on_their_ray_at_the_surface():
    pose = Pose(np.eye(3), np.array([0.1, -0.2, 0.3]))  # world = camera shifted
    cloud = _plane(2.0, -2.0, 2.0) - pose.t  # the plane z = 2 m in camera axes
    kp = np.array([[100.3, 50.7], [160.0, 120.0], [250.9, 200.2]])
    idx, xyz = lift_keypoints(CAM, pose, cloud, kp)
    assert idx.tolist() == [0, 1, 2]
    Xc = pose.transform(xyz)
    assert np.allclose(Xc[:, 2], 2.0, atol=1e-9)
    uv = Xc[:, :2] / Xc[:, 2:] * 400.0 + [159.5, 119.5]
    assert np.allclose(uv, kp, atol=1e-9)  # exact sub-pixel ray, no rounding


def test_holes_and_depth_edges_are_not_lifted():
    pose = Pose(np.eye(3), np.zeros(3))
    near = _plane(2.0, -2.0, 0.0)  # left half at 2 m (x < 0 -> u < 159.5)
    far = _plane(3.0, 0.0, 3.0)  # right half at 3 m
    hole = (far[:, 0] > 0.6) & (far[:, 0] < 0.9)  # a gap in the far wall
    cloud = np.vstack([near, far[~hole]])
    kp = np.array([[80.0, 120.0],   # near wall
                   [159.5, 120.0],  # on the edge between the walls
                   [250.0, 120.0],  # inside the gap: nothing seen
                   [300.0, 120.0]])  # far wall
    idx, xyz = lift_keypoints(CAM, pose, cloud, kp)
    assert idx.tolist() == [0, 3]
    assert np.allclose(xyz[:, 2], [2.0, 3.0])


def test_quantized_descriptors_keep_their_direction():
    """The guided matching's uint8 dot products scaled by the stored norms' inverses."""
    rng = np.random.default_rng(0)
    d = np.abs(rng.normal(size=(50, 128))).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lf = LiftedFeatures.from_views([(np.zeros((50, 3)), quantize(d))],
                                   [Pose(np.eye(3), np.zeros(3))])
    cos = np.sum(lf.descriptors.astype(np.float32) * d, axis=1) * lf.inverse_norms
    assert np.min(cos) > 0.999


def test_lifted_arrays_round_trip_and_validate():
    views = [(np.zeros((2, 3)), np.zeros((2, 128), np.uint8)),
             (np.ones((3, 3)), np.ones((3, 128), np.uint8))]
    poses = [Pose(np.eye(3), np.zeros(3)), Pose(np.eye(3), np.ones(3))]
    lf = LiftedFeatures.from_views(views, poses)
    assert lf.image.tolist() == [0, 0, 1, 1, 1]
    assert lf.offsets.tolist() == [0, 2, 5]
    back = LiftedFeatures.from_arrays(lf.arrays())
    assert np.array_equal(back.xyz, lf.xyz)
    assert np.array_equal(back.view_center, lf.view_center)
    bad = lf.arrays() | {"image": np.array([0, 1, 0, 1, 1], np.int32)}  # not grouped by view
    with pytest.raises(MapFormatError):
        LiftedFeatures.from_arrays(bad)
    with pytest.raises(MapFormatError, match="lacks"):
        LiftedFeatures.from_arrays({"xyz": lf.xyz})


def test_bad_lift_config_is_rejected():
    with pytest.raises(InvalidInputError, match="window_px"):
        lift_keypoints(CAM, Pose(np.eye(3), np.zeros(3)), np.zeros((1, 3)), np.zeros((1, 2)),
                       {"window_px": 4})


def test_view_pose_is_corrected_from_its_pairs():
    from core.build.lift import correct_view_pose
    from core.datasets.realistic import perturb_pose
    from core.geometry import project
    from core.metrics import pose_errors

    rng = np.random.default_rng(1)
    truth = Pose(np.eye(3), np.zeros(3))
    X = np.column_stack([rng.uniform(-1, 1, 300), rng.uniform(-0.8, 0.8, 300),
                         rng.uniform(2, 4, 300)])
    exact, _ = project(CAM.K, truth, X)
    written = perturb_pose(truth, rng, 0.3, 0.005)
    assert pose_errors(truth, correct_view_pose(CAM, written, exact, X))[0] < 1e-6
    uv = exact + rng.normal(0, 1.0, exact.shape)  # pairs carry pixels of slack
    fixed = correct_view_pose(CAM, written, uv, X)
    assert pose_errors(truth, fixed)[0] < pose_errors(truth, written)[0]
    assert pose_errors(truth, fixed)[1] < 0.35 * pose_errors(truth, written)[1]
    far = perturb_pose(truth, rng, 5.0, 0.2)  # beyond max_correction: refused
    assert correct_view_pose(CAM, far, uv, X) is far
    assert correct_view_pose(CAM, written, uv[:10], X[:10]) is written  # too few pairs
