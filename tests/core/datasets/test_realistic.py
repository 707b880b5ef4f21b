"""The realistic synthetic scene: each nuisance is there, with the configured size."""

import numpy as np
import pytest

from core.datasets.realistic import make_realistic_scene, perturb_pose
from core.datasets.synthetic import DEFAULT_CONFIG as ROOM
from core.datasets.synthetic import look_pose, make_cameras, make_world
from core.errors import InvalidInputError
from core.geometry import Camera
from core.io.scenes import read_scene
from core.metrics import pose_errors

TINY = {"room": {"n_train": 6, "n_query": 2, "image_size": [160, 120], "focal": 131.25,
                 "point_spacing": 0.02, "query_offset": [0.3, 0.6]}}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("realistic") / "scene"
    make_realistic_scene(root, seed=5, config=TINY)
    return root


def test_training_poses_are_written_off_and_queries_exact(scene):
    sc = read_scene(scene)
    room = ROOM | TINY["room"]
    cam = Camera(131.25, 131.25, 79.5, 59.5, 160, 120)
    trains, queries = make_cameras(make_world(5, room), cam, room, 5, query_yaw_sd=0.25)
    for im, truth in zip(sc.split("train"), trains, strict=True):
        dp, dr = pose_errors(truth, im.cam_from_world)
        assert dp == pytest.approx(0.005, abs=1e-9)
        assert dr == pytest.approx(0.3, abs=1e-6)
    for im, truth in zip(sc.split("query"), queries, strict=True):
        assert im.file.endswith(".jpg")
        assert (scene / im.file).read_bytes()[:2] == b"\xff\xd8"
        assert pose_errors(truth, im.cam_from_world)[0] < 1e-12


def test_cloud_carries_range_noise_along_the_normal(scene):
    xyz = read_scene(scene).load_cloud().xyz
    # a patch of the floor (the plane z = 0) away from the walls and the occluder boxes
    patch = np.all((xyz[:, :2] > 0.2) & (xyz[:, :2] < 0.8), axis=1) & (np.abs(xyz[:, 2]) < 0.05)
    floor = xyz[patch]
    assert len(floor) > 700
    assert np.std(floor[:, 2]) == pytest.approx(0.008, rel=0.1)


def test_perturb_pose_moves_by_the_asked_amount():
    rng = np.random.default_rng(0)
    p = look_pose(np.array([1.0, 2.0, 1.5]), 0.3, -0.1, 0.0)
    q = perturb_pose(p, rng, 0.5, 0.01)
    dp, dr = pose_errors(p, q)
    assert dp == pytest.approx(0.01)
    assert dr == pytest.approx(0.5)


def test_bad_knobs_are_rejected(tmp_path):
    with pytest.raises(InvalidInputError, match="normal_noise_m"):
        make_realistic_scene(tmp_path / "s", config={"normal_noise_m": -1.0})
    with pytest.raises(InvalidInputError, match="unknown option"):
        make_realistic_scene(tmp_path / "s", config={"cloud_noise": 0.01})
