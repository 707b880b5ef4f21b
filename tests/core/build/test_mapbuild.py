"""core/build/mapbuild.py: the cloud stage's options (cloud.voxel_size, cloud.max_points) and their
place in the stage cache keys."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.build.mapbuild import build_map
from core.datasets.synthetic import make_demo_scene
from core.errors import InvalidInputError, SceneFormatError
from core.io.clouds import voxel_thin
from core.io.scenes import read_scene
from core.map.mapio import load_map

SCENE: dict[str, Any] = {"n_train": 8, "n_query": 2, "point_spacing": 0.03,
                         "image_size": [320, 240], "focal": 262.5}
BUILD: dict[str, Any] = {
    "features3d": {"voxel_size": 0.03, "max_keypoints": 500}, "calibrate": {"enabled": False},
    "matcher": {"grid_max_samples": 3000,
                "coarse": {"max_splits": [63], "positive_weight": [4.0]},
                "fine": {"n_trees": [4], "max_splits": [255], "positive_weight": [1.0]}},
}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("mapbuild") / "scene"
    make_demo_scene(root, seed=0, config=SCENE)
    return root


def _n_points(map_dir: Path) -> int:
    return int(json.loads((map_dir / "map.json").read_text())["scene"]["n_points"])


@pytest.mark.slow
def test_voxel_size_thins_the_cloud_and_keys_the_cache(scene: Path, tmp_path: Path) -> None:
    cloud = read_scene(scene).load_cloud()
    thinned = len(voxel_thin(cloud.xyz, cloud.rgb, 0.04)[0])
    assert thinned < len(cloud) * 0.7  # the option has something to do
    work = tmp_path / "work"
    build_map(scene, tmp_path / "thin", preset="fast",
              overrides=BUILD | {"cloud": {"voxel_size": 0.04}}, work_dir=work)
    assert _n_points(tmp_path / "thin") == thinned
    meta = json.loads((tmp_path / "thin" / "map.json").read_text())
    assert meta["config"]["cloud"]["voxel_size"] == 0.04
    # the same work dir without thinning: the cloud stages recompute on the whole cloud
    build_map(scene, tmp_path / "full", preset="fast", overrides=BUILD, work_dir=work)
    assert _n_points(tmp_path / "full") == len(cloud)
    thin_kp, full_kp = load_map(tmp_path / "thin").xyz, load_map(tmp_path / "full").xyz
    assert thin_kp.shape != full_kp.shape or not np.array_equal(thin_kp, full_kp)


def test_max_points_refuses_a_cloud_before_anything_is_written(scene: Path,
                                                               tmp_path: Path) -> None:
    with pytest.raises(SceneFormatError, match=r"limit of 100\b.*cloud\.voxel_size"):
        build_map(scene, tmp_path / "m", preset="fast",
                  overrides=BUILD | {"cloud": {"max_points": 100}}, work_dir=tmp_path / "w")
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("cloud", [{"voxel_size": -0.01}, {"voxel_size": 0},
                                   {"voxel_size": "1cm"}, {"voxel_size": True},
                                   {"max_points": 0}, {"max_points": 1.5}])
def test_unusable_cloud_options_are_refused_at_once(tmp_path: Path,
                                                    cloud: dict[str, Any]) -> None:
    with pytest.raises(InvalidInputError, match=r"config\.cloud\."):
        build_map(tmp_path / "no-scene", tmp_path / "m", overrides={"cloud": cloud})


def test_declared_image_size_is_checked_before_anything_is_computed(tmp_path: Path) -> None:
    """Issue 33 item 3: a training image smaller than cameras.json declares failed late."""
    import json

    from core.errors import SceneFormatError
    from tests.core.io.test_scenes import make

    make(tmp_path / "s")
    cams = tmp_path / "s" / "cameras.json"
    doc = json.loads(cams.read_text())
    doc["images"][0].update(width=3200, height=2400)
    cams.write_text(json.dumps(doc))
    with pytest.raises(SceneFormatError, match="declares 3200 x 2400"):
        build_map(tmp_path / "s", tmp_path / "m", preset="fast")
    assert not (tmp_path / "m").exists()
