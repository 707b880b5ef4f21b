"""Synthetic demo scene: readable, exact colours and occlusion, deterministic, SIFT-textured."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from core.config import merge_config
from core.datasets.synthetic import DEFAULT_CONFIG, make_demo_scene, make_world, render
from core.errors import InvalidInputError
from core.geometry import project
from core.io.scenes import Scene, load_image, read_scene

SMALL = {"n_train": 6, "n_query": 2, "point_spacing": 0.02}


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    dst = tmp_path_factory.mktemp("demo")
    make_demo_scene(dst, seed=3, config=SMALL)
    return dst


def test_reads_back_with_splits(scene_dir: Path) -> None:
    scene = read_scene(scene_dir)
    assert len(scene.split("train")) == 6
    assert len(scene.split("query")) == 2
    cloud = scene.load_cloud()
    assert 100_000 < len(cloud) < 1_500_000
    lo, hi = cloud.xyz.min(0), cloud.xyz.max(0)
    np.testing.assert_allclose(lo, 0.0, atol=0.02)
    np.testing.assert_allclose(hi, DEFAULT_CONFIG["room_size"], atol=0.02)
    for im in scene.images:
        assert (im.camera.width, im.camera.height, im.camera.fx) == (640, 480, 525.0)
        assert (im.camera.cx, im.camera.cy) == (319.5, 239.5)
        R = im.cam_from_world.R
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert load_image(im.path).shape == (480, 640, 3)


def test_queries_near_but_not_on_train_cameras(scene_dir: Path) -> None:
    scene = read_scene(scene_dir)
    trains = np.array([im.cam_from_world.center for im in scene.split("train")])
    for q in scene.split("query"):
        d = np.linalg.norm(trains - q.cam_from_world.center, axis=1).min()
        assert 0.1 - 1e-9 <= d <= 0.3 + 1e-9


def _segment_hits_box(c: np.ndarray, p: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) True where the open segment c -> p[i] passes through a (slightly shrunk) box."""
    d = p - c
    hit = np.zeros(len(p), bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for lo, hi in boxes:
            t1, t2 = (lo + 1e-6 - c) / d, (hi - 1e-6 - c) / d
            t_in = np.nanmax(np.minimum(t1, t2), axis=1)
            t_out = np.nanmin(np.maximum(t1, t2), axis=1)
            hit |= (t_in < t_out) & (t_out > 0) & (t_in < 1 - 1e-6)
    return hit


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 3) float colours of img (H, W, 3) at pixel positions uv (N, 2) inside the image."""
    u0 = np.minimum(np.floor(uv).astype(int), [img.shape[1] - 2, img.shape[0] - 2])
    fu, fv = (uv - u0).T[:, :, None]
    im = img.astype(float)
    x, y = u0[:, 0], u0[:, 1]
    return ((1 - fv) * ((1 - fu) * im[y, x] + fu * im[y, x + 1])
            + fv * ((1 - fu) * im[y + 1, x] + fu * im[y + 1, x + 1]))


def _projection(scene: Scene, k: int) -> tuple[np.ndarray, ...]:
    cloud = scene.load_cloud()
    im = scene.images[k]
    uv, z = project(im.camera.K, im.cam_from_world, cloud.xyz)
    inside = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] <= 639) & (uv[:, 1] >= 0) & (
        uv[:, 1] <= 479)
    return cloud.xyz[inside], cloud.rgb[inside].astype(float), uv[inside], z[inside]


def test_cloud_colours_match_images_and_occlusion_is_exact(scene_dir: Path) -> None:
    scene = read_scene(scene_dir)
    cfg = merge_config(DEFAULT_CONFIG, SMALL)
    world = make_world(3, cfg)
    n_occluded_total = 0
    for k, im in enumerate(scene.images):
        img = cv2.cvtColor(load_image(im.path), cv2.COLOR_BGR2RGB)
        rgb, depth, face = render(world, im.camera, im.cam_from_world)
        np.testing.assert_array_equal(rgb, img)  # the PNG is the exact render
        assert (face >= 0).all()  # closed room: every ray hits something
        xyz, col, uv, z = _projection(scene, k)
        # rendered depth at the 4 pixels around each projection. Visible: all 4 on one face
        # and 1/z interpolated bilinearly (exact on a plane) equals the point's 1/z.
        # Occluded: all 4 clearly in front. Silhouette pixels are neither.
        u0 = np.minimum(np.floor(uv).astype(int), [638, 478])
        fu, fv = (uv - u0).T
        corners = [(0, 0, (1 - fu) * (1 - fv)), (0, 1, fu * (1 - fv)), (1, 0, (1 - fu) * fv),
                   (1, 1, fu * fv)]
        zr = np.stack([depth[u0[:, 1] + dy, u0[:, 0] + dx] for dy, dx, _ in corners])
        fr = np.stack([face[u0[:, 1] + dy, u0[:, 0] + dx] for dy, dx, _ in corners])
        inv_z = sum(w / zr[i] for i, (_, _, w) in enumerate(corners))
        visible = np.all(fr == fr[0], axis=0) & (np.abs(inv_z * z - 1) < 1e-4)
        occluded = np.all(zr < 0.97 * z - 0.03, axis=0)
        ui = np.round(uv).astype(int)
        # independent check: analytic ray-box test agrees with the z-buffer
        blocked = _segment_hits_box(im.cam_from_world.center, xyz, world.boxes)
        assert np.all(blocked[occluded])
        assert not np.any(blocked[visible])
        # occluded points project onto a box face, and show the box's colours, not theirs
        box_of_face = np.array([f.box for f in world.faces])
        assert np.all(box_of_face[face[ui[occluded, 1], ui[occluded, 0]]] >= 0)
        n_occluded_total += int(occluded.sum())
        # visible points: the image reproduces the cloud colour
        samp = _bilinear(img, uv[visible])
        err = np.abs(samp - col[visible]).mean(1)
        assert visible.sum() > 10_000
        assert np.median(err) < 8, np.median(err)
        g_img, g_cloud = samp.mean(1), col[visible].mean(1)
        assert np.corrcoef(g_img, g_cloud)[0, 1] > 0.9
        if occluded.sum() > 500:  # hidden points do not match what the image shows
            samp_o = _bilinear(img, uv[occluded])
            assert np.median(np.abs(samp_o - col[occluded]).mean(1)) > 2 * np.median(err)
    assert n_occluded_total > 5000  # the occluders do hide part of the room in these views


@pytest.mark.slow
def test_deterministic_for_a_seed(tmp_path: Path, scene_dir: Path) -> None:
    make_demo_scene(tmp_path / "a", seed=3, config=SMALL)
    make_demo_scene(tmp_path / "b", seed=4, config=SMALL)
    for name in ("cameras.json", "cloud.ply", "images/train_0000.png", "images/query_0001.png"):
        assert (tmp_path / "a" / name).read_bytes() == (scene_dir / name).read_bytes()
    assert (tmp_path / "b" / "cameras.json").read_bytes() != (
        scene_dir / "cameras.json").read_bytes()
    assert (tmp_path / "b" / "images/train_0000.png").read_bytes() != (
        scene_dir / "images/train_0000.png").read_bytes()


def test_sift_finds_plenty_of_keypoints(scene_dir: Path) -> None:
    sift = cv2.SIFT_create()  # type: ignore[attr-defined]
    for im in read_scene(scene_dir).images:
        grey = cv2.cvtColor(load_image(im.path), cv2.COLOR_BGR2GRAY)
        assert len(sift.detect(grey, None)) > 300, im.file


@pytest.mark.parametrize("bad", [
    {"n_trian": 3},
    {"room_size": [0.5, 3.0, 2.5]},
    {"occluders": [{"min": [1.0, 1.0, 0.0], "max": [0.5, 2.0, 1.0]}]},
    {"occluders": [{"min": [1.0, 1.0, 0.0], "max": [5.0, 2.0, 1.0]}]},
    {"point_spacing": 0.001},
    {"point_spacing": -1},
    {"image_size": [8, 8]},
])
def test_rejects_bad_config(tmp_path: Path, bad: dict[str, object]) -> None:
    with pytest.raises(InvalidInputError):
        make_demo_scene(tmp_path / "x", config=bad)
