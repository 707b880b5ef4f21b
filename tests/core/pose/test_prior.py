"""Tests for core.pose.prior (pose prior) and its use in core.pose.estimate / core.pose.mlesac."""

from __future__ import annotations

import json
import math

import numpy as np
import numpy.typing as npt
import pytest

from core.config import merge_config
from core.errors import InvalidInputError
from core.geometry import Pose, quat_wxyz_from_matrix
from core.pose.estimate import DEFAULT_CONFIG, METHODS, estimate_pose
from core.pose.mlesac import mlesac
from core.pose.prior import KEYS, PosePrior
from tests.core.pose.test_pose import CAM, _rot, _rot_err_deg, _scene

DEG = math.pi / 180.0
# camera looking along world +y, level: camera x = world x, y (down) = world -z, z = world y
R_LEVEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
DOWN_WORLD, DOWN_CAM = [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]


def _pose_at(R: np.ndarray, center: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    return R, -R @ np.asarray(center, np.float64)


def _admits(prior: PosePrior, *poses: tuple[np.ndarray, np.ndarray]) -> list[bool]:
    R = np.stack([p[0] for p in poses])
    t = np.stack([p[1] for p in poses])
    out = prior.admits(R, t)
    assert out.dtype == bool
    assert out.shape == (len(poses),)
    return out.tolist()


# ---------------------------------------------------------------- parsing and validation


def test_from_mapping_normalises_and_round_trips_through_json() -> None:
    d = {"position": [1, 2.5, -3], "radius_m": 2, "rotation_wxyz": [2.0, 0.0, 0.0, 0.0],
         "rotation_tolerance_deg": 15, "gravity_cam": [0.0, 9.81, 0.0],
         "gravity_world": [0, 0, -2], "gravity_tolerance_deg": 180}
    p = PosePrior.from_mapping(d)
    np.testing.assert_array_equal(p.position, [1.0, 2.5, -3.0])  # not normalised
    np.testing.assert_array_equal(p.rotation_wxyz, [1.0, 0.0, 0.0, 0.0])
    assert p.gravity_cam is not None
    assert p.gravity_world is not None
    np.testing.assert_allclose(p.gravity_cam, [0.0, 1.0, 0.0])
    np.testing.assert_allclose(p.gravity_world, [0.0, 0.0, -1.0])
    assert p.radius_m == 2.0
    assert isinstance(p.radius_m, float)
    assert (p.rotation_tolerance_deg, p.gravity_tolerance_deg) == (15.0, 180.0)
    assert p.rotation_matrix is not None
    np.testing.assert_allclose(p.rotation_matrix, np.eye(3))
    out = p.to_dict()
    assert tuple(out) == KEYS
    back = PosePrior.from_mapping(json.loads(json.dumps(out)))
    assert back.to_dict() == out
    assert p.position is not None
    with pytest.raises(ValueError, match="read-only"):
        p.position[0] = 5.0


def test_partial_priors_and_defaults() -> None:
    rot = PosePrior.from_mapping({"rotation_wxyz": [0.0, 0.0, 0.0, 3.0], "position": None})
    assert rot.position is None
    assert rot.radius_m is None
    assert rot.rotation_matrix is not None
    np.testing.assert_allclose(rot.rotation_matrix, np.diag([-1.0, -1.0, 1.0]), atol=1e-15)
    assert (rot.rotation_tolerance_deg, rot.gravity_tolerance_deg) == (20.0, 10.0)
    grav = PosePrior.from_mapping({"gravity_cam": [0, 1, 0], "gravity_world": [0, 0, -1],
                                   "gravity_tolerance_deg": None})
    assert grav.gravity_tolerance_deg == 10.0
    assert grav.rotation_matrix is None
    assert grav.to_dict()["position"] is None
    pos = PosePrior(position=np.array([1.0, 2.0, 3.0]), radius_m=0.5)
    assert pos.to_dict() == {"position": [1.0, 2.0, 3.0], "radius_m": 0.5, "rotation_wxyz": None,
                             "rotation_tolerance_deg": 20.0, "gravity_cam": None,
                             "gravity_world": None, "gravity_tolerance_deg": 10.0}


_POS = {"position": [0.0, 0.0, 0.0], "radius_m": 1.0}
_GRAV = {"gravity_cam": [0.0, 1.0, 0.0], "gravity_world": [0.0, 0.0, -1.0]}


@pytest.mark.parametrize(
    ("d", "field"),
    [
        ({**_POS, "bogus": 1}, "prior.bogus"),
        ({**_POS, "position": [0.0, 0.0]}, "prior.position"),
        ({**_POS, "position": [0.0, 0.0, 0.0, 0.0]}, "prior.position"),
        ({**_POS, "position": [0.0, 0.0, math.nan]}, "prior.position"),
        ({**_POS, "position": [0.0, math.inf, 0.0]}, "prior.position"),
        ({**_POS, "position": [0.0, 0.0, "1"]}, "prior.position"),
        ({**_POS, "position": [0.0, 0.0, True]}, "prior.position"),
        ({**_POS, "position": "0 0 0"}, "prior.position"),
        ({**_POS, "position": 3.0}, "prior.position"),
        ({"position": [0.0, 0.0, 0.0]}, "prior.radius_m"),
        ({"radius_m": 1.0}, "prior.position"),
        ({**_POS, "radius_m": 0.0}, "prior.radius_m"),
        ({**_POS, "radius_m": -1.0}, "prior.radius_m"),
        ({**_POS, "radius_m": math.inf}, "prior.radius_m"),
        ({**_POS, "radius_m": math.nan}, "prior.radius_m"),
        ({**_POS, "radius_m": "1"}, "prior.radius_m"),
        ({**_POS, "radius_m": True}, "prior.radius_m"),
        ({"rotation_wxyz": [0.0, 0.0, 0.0, 0.0]}, "prior.rotation_wxyz"),
        ({"rotation_wxyz": [1.0, 0.0, 0.0]}, "prior.rotation_wxyz"),
        ({"rotation_wxyz": [1.0, 0.0, 0.0, math.inf]}, "prior.rotation_wxyz"),
        ({**_POS, "rotation_tolerance_deg": 0}, "prior.rotation_tolerance_deg"),
        ({**_POS, "rotation_tolerance_deg": 180.5}, "prior.rotation_tolerance_deg"),
        ({**_POS, "rotation_tolerance_deg": -5}, "prior.rotation_tolerance_deg"),
        ({**_POS, "rotation_tolerance_deg": math.nan}, "prior.rotation_tolerance_deg"),
        ({**_POS, "rotation_tolerance_deg": [20]}, "prior.rotation_tolerance_deg"),
        ({"gravity_cam": [0.0, 1.0, 0.0]}, "prior.gravity_world"),
        ({"gravity_world": [0.0, 0.0, -1.0]}, "prior.gravity_cam"),
        ({**_GRAV, "gravity_cam": [0.0, 0.0, 0.0]}, "prior.gravity_cam"),
        ({**_GRAV, "gravity_world": [0.0, math.nan, 1.0]}, "prior.gravity_world"),
        ({**_GRAV, "gravity_tolerance_deg": 200}, "prior.gravity_tolerance_deg"),
        ({**_GRAV, "gravity_tolerance_deg": math.inf}, "prior.gravity_tolerance_deg"),
        ({}, "prior"),
        ({"rotation_tolerance_deg": 10.0, "gravity_tolerance_deg": 5.0}, "prior"),
        ([1.0, 2.0, 3.0], "prior"),
    ],
)
def test_bad_prior_raises_naming_the_field(d: object, field: str) -> None:
    with pytest.raises(InvalidInputError) as info:
        PosePrior.from_mapping(d)  # type: ignore[arg-type]
    assert info.value.details["field"] == field
    assert info.value.message.startswith(field)


def test_constructor_validates_too() -> None:
    with pytest.raises(InvalidInputError) as info:
        PosePrior(position=np.array([0.0, 0.0, 0.0]), radius_m=-2.0)
    assert info.value.details["field"] == "prior.radius_m"
    with pytest.raises(InvalidInputError) as info:
        PosePrior(rotation_wxyz=np.array(["1", "0", "0", "0"]))
    assert info.value.details["field"] == "prior.rotation_wxyz"


# ---------------------------------------------------------------- admits


def test_admits_position_ball() -> None:
    p = np.array([1.0, 2.0, 3.0])
    prior = PosePrior(position=p, radius_m=1.0)
    R = _rot([0.2, 1.0, -0.4], 1.1)  # the centre is -R^T t, not -t
    inside, edge, outside = (p + np.array(v) for v in ([0.5, 0.5, 0.5], [0.0, 0.0, 0.999],
                                                       [0.0, 1.001, 0.0]))
    nan = (np.full((3, 3), np.nan), np.zeros(3))
    assert _admits(prior, _pose_at(R, inside), _pose_at(R, edge), _pose_at(R, outside),
                   _pose_at(np.eye(3), outside), nan) == [True, True, False, False, False]
    assert _admits(prior, (R, -inside)) == [False]  # t = -c only when R = I
    assert prior.admits_pose(Pose(*_pose_at(R, inside))) is True
    assert prior.admits_pose(Pose(*_pose_at(R, outside))) is False
    assert prior.admits(np.zeros((0, 3, 3)), np.zeros((0, 3))).shape == (0,)
    with pytest.raises(InvalidInputError):
        prior.admits(np.zeros((2, 3, 3)), np.zeros((3, 3)))


def test_admits_rotation_tolerance() -> None:
    R0 = _rot([1.0, 2.0, 3.0], 0.7)
    q = quat_wxyz_from_matrix(R0)
    c = np.array([5.0, -1.0, 2.0])
    poses = [_pose_at(_rot([0.5, -1.0, 0.3], a * DEG) @ R0, c) for a in (0.0, 15.0, 19.9, 20.1)]
    poses.append(_pose_at(R0 @ _rot([0.0, 0.0, 1.0], 25.0 * DEG), c))  # right-multiplied
    for quat in (q, -q):  # q and -q are the same rotation
        prior = PosePrior(rotation_wxyz=quat)
        assert prior.rotation_matrix is not None
        np.testing.assert_allclose(prior.rotation_matrix, R0, atol=1e-12)
        assert _admits(prior, *poses) == [True, True, True, False, False]
    assert _admits(PosePrior(rotation_wxyz=q, rotation_tolerance_deg=30.0), *poses) == [
        True, True, True, True, True]
    upside_down = _pose_at(_rot([1.0, 0.0, 0.0], math.pi) @ R0, c)
    assert _admits(PosePrior(rotation_wxyz=q, rotation_tolerance_deg=180.0), upside_down) == [True]
    assert _admits(PosePrior(rotation_wxyz=q, rotation_tolerance_deg=179.0), upside_down) == [
        False]


def test_admits_gravity_bounds_tilt_not_yaw() -> None:
    prior = PosePrior(gravity_cam=np.array(DOWN_CAM), gravity_world=np.array(DOWN_WORLD),
                      gravity_tolerance_deg=10.0)
    c = np.zeros(3)
    yawed = [_pose_at(R_LEVEL @ _rot([0.0, 0.0, 1.0], a * DEG), c) for a in (0.0, 90.0, 200.0)]
    pitched = [_pose_at(_rot([1.0, 0.0, 0.0], a * DEG) @ R_LEVEL, c) for a in (5.0, -9.5, 15.0)]
    rolled = _pose_at(_rot([0.0, 0.0, 1.0], 12.0 * DEG) @ R_LEVEL, c)  # about the optical axis
    upside_down = _pose_at(_rot([0.0, 0.0, 1.0], math.pi) @ R_LEVEL, c)
    assert _admits(prior, *yawed, *pitched, rolled, upside_down) == [
        True, True, True, True, True, False, False, False]


def test_admits_requires_every_bound() -> None:
    q = quat_wxyz_from_matrix(R_LEVEL)
    prior = PosePrior(position=np.zeros(3), radius_m=1.0, rotation_wxyz=q, rotation_tolerance_deg=5,
                      gravity_cam=np.array(DOWN_CAM), gravity_world=np.array(DOWN_WORLD))
    tilted = _rot([1.0, 0.0, 0.0], 8.0 * DEG) @ R_LEVEL  # gravity ok (8 < 10), rotation not
    assert _admits(prior, _pose_at(R_LEVEL, [0.5, 0.0, 0.0]), _pose_at(R_LEVEL, [2.0, 0.0, 0.0]),
                   _pose_at(tilted, [0.5, 0.0, 0.0])) == [True, False, False]


# ---------------------------------------------------------------- point_mask


def _at(distance: float, angle_deg: float) -> list[float]:
    """A point at ``distance`` from the origin, ``angle_deg`` from +z (in the x-z plane)."""
    a = angle_deg * DEG
    return [distance * math.sin(a), 0.0, distance * math.cos(a)]


def test_point_mask_known_geometry() -> None:
    xyz = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 10.5], _at(10.0, 55.0), _at(10.0, 57.0),
                    [0.0, 0.0, -3.0], [0.0, 0.0, -0.5], [0.0, 2.0, 0.0], [0.0, 1.05, 0.0],
                    [0.0, 0.0, 0.0]])
    # bound at 10 m: 30 + 20 + asin(0.1) = 55.7 deg; at 2 m: 50 + 30 = 80; at 1.05 m: 122
    full = PosePrior(position=np.zeros(3), radius_m=1.0, rotation_wxyz=np.array([1.0, 0, 0, 0]))
    assert full.point_mask(xyz, 9.0, 30.0).tolist() == [
        True, False, True, False, False, True, False, True, True]
    ball = PosePrior(position=np.zeros(3), radius_m=1.0)
    assert ball.point_mask(xyz, 9.0, 30.0).tolist() == [
        True, False, True, True, True, True, True, True, True]
    assert ball.point_mask(xyz, 2.0, 30.0).tolist() == [
        False, False, False, False, True, True, True, True, True]
    wide = PosePrior(position=np.zeros(3), radius_m=1.0, rotation_wxyz=np.array([1.0, 0, 0, 0]),
                     rotation_tolerance_deg=100.0)
    assert wide.point_mask(xyz, math.inf, 90.0).all()
    for no_position in (PosePrior(rotation_wxyz=np.array([1.0, 0, 0, 0])),
                        PosePrior(gravity_cam=np.array(DOWN_CAM),
                                  gravity_world=np.array(DOWN_WORLD))):
        mask = no_position.point_mask(xyz, 1.0, 10.0)
        assert mask.dtype == bool
        assert mask.all()
    assert full.point_mask(np.zeros((0, 3)), 1.0, 10.0).shape == (0,)


def test_point_mask_keeps_every_point_an_admitted_camera_sees() -> None:
    rng = np.random.default_rng(3)
    R0 = _rot([0.3, 1.0, -0.2], 0.9)
    prior = PosePrior(position=np.array([1.0, -2.0, 0.5]), radius_m=1.5,
                      rotation_wxyz=quat_wxyz_from_matrix(R0), rotation_tolerance_deg=15.0)
    assert prior.position is not None
    xyz = prior.position + rng.uniform(-12.0, 12.0, (20000, 3))
    max_distance, half_fov = 6.0, 35.0
    mask = prior.point_mask(xyz, max_distance, half_fov)
    assert 0.02 < mask.mean() < 0.5  # it does drop points
    seen_any = np.zeros(len(xyz), bool)
    for _ in range(300):
        u = rng.normal(size=3)
        c = prior.position + u / np.linalg.norm(u) * prior.radius_m * rng.uniform() ** (1 / 3)
        axis = rng.normal(size=3)
        R = _rot(axis, rng.uniform(0.0, 15.0) * DEG) @ R0
        assert prior.admits_pose(Pose(*_pose_at(R, c)))
        v = xyz - c
        d = np.linalg.norm(v, axis=1)
        seen = (d <= max_distance) & (v @ R[2] >= d * math.cos(half_fov * DEG))
        assert not np.any(seen & ~mask)
        seen_any |= seen
    assert seen_any.sum() > 100


@pytest.mark.parametrize(("max_distance", "half_fov", "field"),
                         [(0.0, 30.0, "max_distance_m"), (-1.0, 30.0, "max_distance_m"),
                          (math.nan, 30.0, "max_distance_m"), (5.0, 0.0, "half_fov_deg"),
                          (5.0, 180.5, "half_fov_deg"), (5.0, math.nan, "half_fov_deg")])
def test_point_mask_bad_arguments(max_distance: float, half_fov: float, field: str) -> None:
    prior = PosePrior(position=np.zeros(3), radius_m=1.0)
    with pytest.raises(InvalidInputError) as info:
        prior.point_mask(np.zeros((4, 3)), max_distance, half_fov)
    assert info.value.details["field"] == field
    with pytest.raises(InvalidInputError):
        prior.point_mask(np.zeros((4, 2)), 1.0, 30.0)


# ---------------------------------------------------------------- estimate_pose with a prior


def _near(pose: Pose, offset: list[float], radius: float = 1.0, rotation: bool = True
          ) -> PosePrior:
    return PosePrior(position=pose.center + np.asarray(offset), radius_m=radius,
                     rotation_wxyz=pose.quat_wxyz if rotation else None)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_prior_around_the_truth_gives_the_same_pose(method: str) -> None:
    uv, X, gt, truth = _scene()
    free = estimate_pose(uv, X, CAM, {"method": method})
    assert free is not None
    assert np.linalg.norm(free.cam_from_world.center - gt.center) < 0.02
    for prior in (_near(gt, [0.3, -0.2, 0.4]), _near(gt, [0.5, 0.0, 0.0], rotation=False)):
        est = estimate_pose(uv, X, CAM, {"method": method}, pose_prior=prior)
        assert est is not None
        np.testing.assert_allclose(est.cam_from_world.R, free.cam_from_world.R, atol=1e-6)
        np.testing.assert_allclose(est.cam_from_world.t, free.cam_from_world.t, atol=1e-6)
        np.testing.assert_array_equal(est.inliers, free.inliers)
        assert est.inliers[truth].mean() > 0.9


@pytest.mark.parametrize("method", sorted(METHODS))
def test_prior_that_contradicts_the_image_gives_no_pose(method: str) -> None:
    uv, X, gt, _ = _scene()
    cfg = {"method": method, "max_iterations": 2000}
    assert estimate_pose(uv, X, CAM, cfg, pose_prior=_near(gt, [3.0, 0.0, 0.0])) is None
    assert estimate_pose(uv, X, CAM, cfg, pose_prior=_near(gt, [0.0, -2.1, 2.1])) is None
    turned = PosePrior(rotation_wxyz=quat_wxyz_from_matrix(_rot([0.0, 1.0, 0.0], 0.6) @ gt.R))
    assert estimate_pose(uv, X, CAM, cfg, pose_prior=turned) is None
    tilted = PosePrior(gravity_world=np.array(DOWN_WORLD),
                       gravity_cam=_rot([1.0, 0.0, 0.0], 0.3) @ gt.R @ DOWN_WORLD)
    assert estimate_pose(uv, X, CAM, cfg, pose_prior=tilted) is None
    level = PosePrior(gravity_world=np.array(DOWN_WORLD), gravity_cam=gt.R @ DOWN_WORLD)
    assert estimate_pose(uv, X, CAM, cfg, pose_prior=level) is not None


def _repeated_structure() -> tuple[np.ndarray, np.ndarray, Pose, Pose, np.ndarray]:
    """60 true matches, 120 matches to a copy of the structure 4 m along x (consistent with
    the true pose moved by 4 m) and 200 outliers. Returns uv, X, true pose, copy's pose, and
    the mask of the true matches."""
    shift = np.array([4.0, 0.0, 0.0])
    uv_a, X_a, gt, _ = _scene(n_in=60, n_out=0, seed=11)
    uv_b, X_b, _, _ = _scene(n_in=120, n_out=0, seed=12)
    uv_o, X_o, _, _ = _scene(n_in=0, n_out=200, seed=13)
    wrong = Pose(gt.R, gt.t - gt.R @ shift)  # x_cam = R (X' - shift) + t
    uv = np.vstack([uv_a, uv_b, uv_o])
    X = np.vstack([X_a, X_b + shift, X_o])
    return uv, X, gt, wrong, np.arange(len(uv)) < 60


def test_prior_picks_the_true_pose_among_repeated_structure() -> None:
    uv, X, gt, wrong, truth = _repeated_structure()
    free = estimate_pose(uv, X, CAM)
    assert free is not None
    assert np.linalg.norm(free.cam_from_world.center - wrong.center) < 0.05  # the copy wins
    assert free.num_inliers > 100
    est = estimate_pose(uv, X, CAM, pose_prior=_near(gt, [0.4, 0.3, -0.2], rotation=False))
    assert est is not None
    assert np.linalg.norm(est.cam_from_world.center - gt.center) < 0.02
    assert _rot_err_deg(est.cam_from_world.R, gt.R) < 0.5
    assert est.inliers[truth].mean() > 0.9
    assert not est.inliers[~truth].any()
    # the backends that cannot filter hypotheses find the copy, outside the prior: no pose
    for method in ("poselib", "magsac"):
        other = estimate_pose(uv, X, CAM, {"method": method})
        assert other is not None
        assert np.linalg.norm(other.cam_from_world.center - wrong.center) < 0.05
        assert estimate_pose(uv, X, CAM, {"method": method},
                             pose_prior=_near(gt, [0.4, 0.3, -0.2])) is None
        # the backend itself drops its result (before any refinement)
        cfg = merge_config(DEFAULT_CONFIG, {"method": method}, "pose")
        assert METHODS[method](uv, X, CAM, cfg, None, None) is not None
        assert METHODS[method](uv, X, CAM, cfg, None, _near(gt, [0.4, 0.3, -0.2]).admits) is None
        kept = METHODS[method](uv, X, CAM, cfg, None, _near(wrong, [0.1, 0.0, 0.0]).admits)
        assert kept is not None
        assert np.linalg.norm(kept[0].center - wrong.center) < 0.1


def test_mlesac_admit_filters_hypotheses_before_scoring() -> None:
    uv, X, gt, wrong, _ = _repeated_structure()
    cfg = merge_config(DEFAULT_CONFIG, {"max_iterations": 3000}, "pose")
    seen: list[int] = []

    def nothing(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        seen.append(len(R))
        return np.zeros(len(R), bool)

    assert mlesac(uv, X, CAM, cfg, admit=nothing) is None
    assert sum(seen) > 3000  # every hypothesis was offered (up to 4 per sample)
    near_copy = _near(wrong, [0.1, 0.0, 0.0])
    found = mlesac(uv, X, CAM, cfg, admit=near_copy.admits)
    assert found is not None
    assert np.linalg.norm(found[0].center - wrong.center) < 0.1
    found = mlesac(uv, X, CAM, cfg, admit=_near(gt, [0.1, 0.0, 0.0]).admits)
    assert found is not None
    assert np.linalg.norm(found[0].center - gt.center) < 0.1


def test_estimate_pose_rejects_a_non_prior() -> None:
    uv, X, _, _ = _scene(n_in=20, n_out=0)
    with pytest.raises(InvalidInputError) as info:
        estimate_pose(uv, X, CAM, pose_prior={"position": [0, 0, 0], "radius_m": 1})  # type: ignore[arg-type]
    assert info.value.details["field"] == "pose_prior"


@pytest.mark.parametrize("refine", ["lm", "none"])
def test_final_pose_is_checked_against_the_prior(monkeypatch: pytest.MonkeyPatch,
                                                 refine: str) -> None:
    uv, X, gt, _ = _scene(n_in=100, n_out=50)

    def ignores_admit(uv: np.ndarray, X: np.ndarray, camera: object, cfg: object,
                      prior: object, admit: object) -> tuple[Pose, int]:
        return gt, 1  # a backend that returns its pose whatever the prior

    monkeypatch.setitem(METHODS, "magsac", ignores_admit)
    cfg = {"method": "magsac", "refine": refine}
    assert estimate_pose(uv, X, CAM, cfg) is not None
    assert estimate_pose(uv, X, CAM, cfg, pose_prior=_near(gt, [0.5, 0.0, 0.0])) is not None
    assert estimate_pose(uv, X, CAM, cfg, pose_prior=_near(gt, [1.5, 0.0, 0.0])) is None


@pytest.mark.parametrize(("doc", "field"), [
    ({"position": [0, 0, 0], "radius_m": 10 ** 400}, "prior.radius_m"),
    ({"position": [10 ** 400, 0, 0], "radius_m": 1}, "prior.position"),
    ({"position": [1e300, 0, 0], "radius_m": 1}, "prior.position"),
    ({"position": [0, 0, 0], "radius_m": 1e300}, "prior.radius_m"),
    ({"rotation_wxyz": [1, 0, 0, 0], "rotation_tolerance_deg": 10 ** 400},
     "prior.rotation_tolerance_deg")])
def test_huge_numbers_are_refused_not_overflowed(doc: dict, field: str) -> None:
    """Issue 33 item 4: a JSON integer of 400 digits raised OverflowError (a 500)."""
    with pytest.raises(InvalidInputError) as e:
        PosePrior.from_mapping(doc)
    assert e.value.details["field"] == field
    assert len(e.value.message) < 200


def test_a_prior_in_the_answers_world_from_cam_form() -> None:
    """Issue 30 item 4: the prior took rotation_wxyz cam_from_world only while every answer
    gives world_from_cam position + quaternion_xyzw; both forms now give the same prior."""
    rng = np.random.default_rng(3)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.linalg.det(R)
    pose = Pose(R, np.array([0.3, -1.2, 2.0]))
    w, x, y, z = quat_wxyz_from_matrix(R.T)  # world_from_cam, as the answer writes it
    answer = {"position": pose.center.tolist(), "quaternion_xyzw": [x, y, z, w]}
    p = PosePrior.from_mapping({"world_from_cam": answer, "radius_m": 0.5,
                                "rotation_tolerance_deg": 5})
    assert p.position is not None
    assert p.rotation_matrix is not None
    np.testing.assert_allclose(p.position, pose.center)
    np.testing.assert_allclose(p.rotation_matrix, R, atol=1e-12)
    assert p.admits_pose(pose)
    turned = Pose(R @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), pose.t)
    assert not p.admits_pose(turned)
    only_rotation = PosePrior.from_mapping({"world_from_cam": {"quaternion_xyzw": [x, y, z, w]}})
    assert only_rotation.position is None
    for bad, field in (({"world_from_cam": [1, 2, 3]}, "prior.world_from_cam"),
                       ({"world_from_cam": {"pos": [0, 0, 0]}}, "prior.world_from_cam.pos"),
                       ({"world_from_cam": {"quaternion_xyzw": [0, 0, 1]}},
                        "prior.world_from_cam.quaternion_xyzw"),
                       ({"world_from_cam": answer, "position": [0, 0, 0], "radius_m": 1},
                        "prior.world_from_cam")):
        with pytest.raises(InvalidInputError) as e:
            PosePrior.from_mapping(bad)
        assert e.value.details["field"] == field
