"""Guided refinement on known geometry: lifted points with exact projections."""

import dataclasses

import numpy as np
import numpy.typing as npt
import pytest

from core.datasets.synthetic import look_pose
from core.errors import InvalidInputError
from core.features.lifted import LiftedFeatures, quantize
from core.geometry import Camera, Pose, project
from core.metrics import pose_errors
from core.pose.refine import msac_cost, nearest_views, refine_pose

CAM = Camera(500.0, 500.0, 319.5, 239.5, 640, 480)


def _rot(axis: npt.ArrayLike, deg: float) -> np.ndarray:
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * np.radians(deg))
    return R


def _scene(rng: np.random.Generator, n: int = 1500):
    """Points on two walls 2-4 m in front of a camera, 6 training views around it."""
    truth = look_pose(np.array([0.0, 0.0, 1.5]), 0.0, 0.0, 0.0)  # looking along +x
    pts = np.column_stack([rng.uniform(2.0, 4.0, n), rng.uniform(-1.5, 1.5, n),
                           rng.uniform(0.5, 2.5, n)])
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    desc = np.abs(desc) / np.linalg.norm(desc, axis=1, keepdims=True)
    views, poses = [], []
    for k in range(6):
        c = np.array([0.0, 0.0, 1.5]) + rng.normal(0, 0.15, 3)
        pose = look_pose(c, rng.normal(0, 0.1), rng.normal(0, 0.05), 0.0)
        poses.append(pose)
        sel = np.arange(k, n, 6)  # each view sees a sixth of the points
        views.append((pts[sel], quantize(desc[sel])))
    lifted = LiftedFeatures.from_views(views, poses)
    uv, z = project(CAM.K, truth, pts)
    vis = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
    return truth, pts[vis], uv[vis], desc[vis], lifted


def _perturb(pose: Pose, deg: float, metres: float) -> Pose:
    R = _rot([0.3, 1.0, -0.2], deg) @ pose.R
    c = pose.center + np.array([metres, -metres, metres * 0.5])
    return Pose(R, -R @ c)


def test_recovers_the_exact_pose_from_a_perturbed_one():
    rng = np.random.default_rng(0)
    truth, _, uv, desc, lifted = _scene(rng)
    kp = uv + rng.normal(0, 0.05, uv.shape)
    coarse = _perturb(truth, 0.4, 0.02)  # ~6-8 px off at 2-4 m
    before = pose_errors(coarse, truth)
    ref = refine_pose(coarse, kp, desc, CAM, lifted, {"enabled": True})
    assert ref.accepted
    assert ref.reason is None
    err = pose_errors(ref.cam_from_world, truth)
    assert before[0] > 0.02
    assert err[0] < 1e-3
    assert err[1] < 0.01
    assert ref.num_inliers >= 0.9 * len(uv)
    assert ref.cost_after <= ref.cost_before


def test_never_returns_a_worse_supported_pose():
    """Learned matches that fit the coarse pose exactly, guided matches that fit another pose:
    the other pose costs more on the union, so the coarse pose is kept."""
    rng = np.random.default_rng(1)
    truth, pts, uv, desc, lifted = _scene(rng)
    shifted = _perturb(truth, 0.3, 0.03)  # 5-10 px away
    kp, _ = project(CAM.K, shifted, pts[:400])  # a few query keypoints agree with `shifted`
    learned = (uv, pts, 4.0)  # ... many learned matches with `truth`
    ref = refine_pose(truth, kp, desc[:400], CAM, lifted, {"enabled": True}, learned)
    assert not ref.accepted
    assert ref.cam_from_world is truth
    assert ref.cost_after > ref.cost_before
    assert "less supported" in (ref.reason or "")
    for seed in range(4):  # and whenever a pose is accepted, it costs no more
        r = np.random.default_rng(10 + seed)
        coarse = _perturb(truth, r.uniform(0.1, 0.5), r.uniform(0.0, 0.03))
        out = refine_pose(coarse, uv + r.normal(0, 0.5, uv.shape), desc, CAM, lifted,
                          {"enabled": True}, (uv[:300], pts[:300], 8.0))
        assert out.accepted == (out.cam_from_world is not coarse)
        if out.accepted:
            c_in = msac_cost(coarse, uv[:300], pts[:300], CAM, 8.0)
            c_out = msac_cost(out.cam_from_world, uv[:300], pts[:300], CAM, 8.0)
            assert out.cost_after <= out.cost_before
            assert c_out <= c_in + out.num_matches


def test_too_few_guided_matches_keeps_the_coarse_pose():
    rng = np.random.default_rng(2)
    _truth, _, uv, desc, lifted = _scene(rng)
    far = look_pose(np.array([0.0, 0.0, 1.5]), np.pi, 0.0, 0.0)  # looking away: nothing near
    ref = refine_pose(far, uv, desc, CAM, lifted, {"enabled": True})
    assert not ref.accepted
    assert ref.cam_from_world is far
    assert ref.num_matches == 0
    assert "too few guided matches" in (ref.reason or "")


def test_nearest_views_prefers_close_aligned_cameras():
    a = look_pose(np.zeros(3), 0.0, 0.0, 0.0)
    b = look_pose(np.array([0.5, 0.0, 0.0]), 0.0, 0.0, 0.0)
    c = look_pose(np.array([0.05, 0.0, 0.0]), np.pi, 0.0, 0.0)  # close but looking back
    lifted = LiftedFeatures.from_views([(np.zeros((0, 3)), np.zeros((0, 128), np.uint8))] * 3,
                                       [b, c, a])
    got = nearest_views(lifted, a, {"views": 2, "max_view_angle_deg": 50.0,
                                    "angle_weight_m": 1.0})
    assert got.tolist() == [2, 0]


@pytest.mark.parametrize("bad", [{"radius_px": 0}, {"ratio": 1.5}, {"views": 0},
                                 {"threshold_px": float("nan")}, {"enabled": "yes"},
                                 {"learned_weight": -1.0}, {"learned_weight": True}])
def test_bad_config_is_rejected(bad):
    rng = np.random.default_rng(3)
    truth, _, uv, desc, lifted = _scene(rng, n=60)
    with pytest.raises(InvalidInputError, match="refine"):
        refine_pose(truth, uv, desc, CAM, lifted, {"enabled": True} | bad)


def test_view_offsets_average_out_training_view_errors():
    """Each training view's lifted points shifted as by its own pose error (2-3 cm, several
    px): RANSAC at 3 px follows one view; one offset per view (zero-sum) takes the views'
    consensus and lands far closer to the truth."""
    from core.pose.refine import solve_view_offsets

    rng = np.random.default_rng(5)
    truth, _pts, uv, desc, lifted = _scene(rng, n=3000)
    shift = rng.normal(0, 1, (6, 3))
    shift *= 0.025 / np.linalg.norm(shift, axis=1, keepdims=True)
    shift -= shift.mean(axis=0)  # the views' errors average to zero
    moved = dataclasses.replace(lifted, xyz=lifted.xyz + shift[lifted.image])
    coarse = _perturb(truth, 0.2, 0.01)
    plain = refine_pose(coarse, uv, desc, CAM, moved, {"enabled": True})
    debiased = refine_pose(coarse, uv, desc, CAM, moved,
                           {"enabled": True, "view_offsets": True})
    e_plain = pose_errors(truth, plain.cam_from_world)[0]
    e_deb = pose_errors(truth, debiased.cam_from_world)[0]
    assert debiased.accepted
    assert e_deb < 0.6 * e_plain
    assert e_deb < 0.005
    # offsets alone: exact points, zero offsets recovered
    view = lifted.image[:300]
    pose, off, vids = solve_view_offsets(
        project(CAM.K, truth, lifted.xyz[:300])[0], lifted.xyz[:300], view, CAM, coarse, 1.5)
    assert np.abs(off).max() < 1e-6
    assert pose_errors(truth, pose)[0] < 1e-6
    assert vids.tolist() == sorted(set(view.tolist()))


def test_learned_matches_anchor_a_shift_shared_by_every_view():
    """Every training view's lifted points shifted alike (as by a colour-depth registration
    error common to the scan's images): the view offsets cannot tell that from the pose and
    follow it; the learned matches (from the cloud itself, pixels of noise) in the final
    solve pull the pose back towards the truth."""
    rng = np.random.default_rng(6)
    truth, pts, uv, desc, lifted = _scene(rng, n=3000)
    moved = dataclasses.replace(lifted, xyz=lifted.xyz + np.array([0.0, 0.02, -0.01]))
    coarse = _perturb(truth, 0.2, 0.01)
    learned = (uv + rng.normal(0, 1.0, uv.shape), pts, 15.0)  # the fast preset's threshold
    cfg = {"enabled": True, "view_offsets": True}
    views_only = refine_pose(coarse, uv, desc, CAM, moved, cfg, learned)
    joint = refine_pose(coarse, uv, desc, CAM, moved, cfg | {"learned_weight": 2.0}, learned)
    e_views = pose_errors(truth, views_only.cam_from_world)[0]
    e_joint = pose_errors(truth, joint.cam_from_world)[0]
    assert joint.accepted
    assert e_views > 0.01  # follows the shared shift
    assert e_joint < 0.5 * e_views
    # without view offsets the joint solve runs too (one gauge-pinned view)
    plain_joint = refine_pose(coarse, uv, desc, CAM, moved, {"enabled": True,
                                                              "learned_weight": 2.0}, learned)
    assert pose_errors(truth, plain_joint.cam_from_world)[0] < e_views


def test_degenerate_matches_never_raise():
    """Every lifted point at one place, keypoints anywhere: no exception, the coarse pose or a
    finite one comes back."""
    rng = np.random.default_rng(7)
    truth, _, uv, desc, lifted = _scene(rng, n=600)
    flat = dataclasses.replace(lifted, xyz=np.tile(lifted.xyz[:1], (len(lifted), 1)))
    for cfg in ({"enabled": True}, {"enabled": True, "view_offsets": True}):
        out = refine_pose(truth, uv, desc, CAM, flat, cfg)
        pose = out.cam_from_world
        assert np.all(np.isfinite(pose.R))
        assert np.all(np.isfinite(pose.t))
