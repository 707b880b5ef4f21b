"""core/build/viewcheck.py: training poses checked against the cloud before any expensive
stage (issue 30 item 1: a scene written world_from_cam built a useless map with exit 0)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.build.defaults import VIEWS
from core.build.mapbuild import build_map
from core.build.viewcheck import check_views
from core.datasets.synthetic import make_demo_scene
from core.errors import SceneFormatError
from core.io.clouds import PointCloud
from core.io.scenes import read_scene

SCENE: dict[str, Any] = {"n_train": 10, "n_query": 1, "point_spacing": 0.03,
                         "image_size": [320, 240], "focal": 262.5}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("viewcheck") / "scene"
    make_demo_scene(root, seed=0, config=SCENE)
    return root


def rewrite(scene: Path, dst: Path, change: Any) -> Path:
    """A copy of ``scene`` (files linked) whose training poses pass through ``change(k, R, t,
    train)`` -> (R, t)."""
    dst.mkdir()
    for p in scene.iterdir():
        if p.name != "cameras.json":
            (dst / p.name).symlink_to(p)
    doc = json.loads((scene / "cameras.json").read_text())
    train = [im for im in doc["images"] if im["split"] == "train"]
    for k, im in enumerate(train):
        R, t = change(k, np.array(im["R"]), np.array(im["t"]), train)
        im["R"], im["t"] = np.asarray(R).tolist(), np.asarray(t).tolist()
    (dst / "cameras.json").write_text(json.dumps(doc))
    return dst


def check(scene: Path, **cfg: Any) -> Any:
    s = read_scene(scene)
    return check_views(s.load_cloud(), s.split("train"), VIEWS | cfg)


def test_correct_poses_agree(scene: Path) -> None:
    result = check(scene)
    assert result.weak == ()
    assert result.coloured
    assert min(v.agreement for v in result.views) > 0.4
    assert result.to_dict()["median_agreement"] > 0.6


def test_inverted_poses_are_named_as_the_other_convention(scene: Path, tmp_path: Path) -> None:
    bad = rewrite(scene, tmp_path / "inv", lambda k, R, t, _: (R.T, -R.T @ t))
    with pytest.raises(SceneFormatError, match=r"look inverted.*world_from_cam") as e:
        check(bad)
    assert e.value.details["convention"] == "world_from_cam"


def test_one_bad_view_is_named_and_allow_weak_builds_without_it(scene: Path,
                                                               tmp_path: Path) -> None:
    def swap(k: int, R: Any, t: Any, train: list[dict[str, Any]]) -> Any:
        other = train[(k + 5) % len(train)]
        return (np.array(other["R"]), np.array(other["t"])) if k == 3 else (R, t)

    bad = rewrite(scene, tmp_path / "one", swap)
    name = [im.file for im in read_scene(bad).split("train")][3]
    with pytest.raises(SceneFormatError, match=rf"1 of 10 training views .*{name}") as e:
        check(bad)
    assert e.value.details["weak_views"] == [name]
    assert check(bad, allow_weak=True).weak == (name,)


def test_poses_in_another_frame_are_refused(scene: Path, tmp_path: Path) -> None:
    bad = rewrite(scene, tmp_path / "far", lambda k, R, t, _: (R, t + np.array([0.0, 0.0, 25.0])))
    with pytest.raises(SceneFormatError, match="not in the cloud's frame"):
        check(bad)


def test_a_grey_cloud_is_checked_by_coverage_only(scene: Path) -> None:
    s = read_scene(scene)
    cloud = s.load_cloud()
    grey = np.repeat(cloud.rgb.mean(1, keepdims=True).astype(np.uint8), 3, 1)
    result = check_views(PointCloud(cloud.xyz, grey), s.split("train"), VIEWS)
    assert not result.coloured
    assert result.weak == ()


def test_build_map_refuses_an_inverted_scene_at_once(scene: Path, tmp_path: Path) -> None:
    bad = rewrite(scene, tmp_path / "inv", lambda k, R, t, _: (R.T, -R.T @ t))
    t0 = time.monotonic()
    with pytest.raises(SceneFormatError, match="look inverted"):
        build_map(bad, tmp_path / "m", preset="fast", work_dir=tmp_path / "w")
    assert time.monotonic() - t0 < 10
    assert not (tmp_path / "m").exists()
