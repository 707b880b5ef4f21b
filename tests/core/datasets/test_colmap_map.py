"""COLMAP importer end to end (issue 13 item 2): a map built from a COLMAP model whose
images were taken by distorted cameras localizes its (distorted) queries."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from core.build.mapbuild import build_map
from core.datasets.colmap import import_colmap
from core.eval.evaluate import evaluate
from core.map.mapio import load_map
from tests.core.datasets.fake_colmap import CAMERAS, scaled, write_fake_colmap

E2E_SCENE: dict[str, Any] = {"n_train": 16, "n_query": 3, "point_spacing": 0.015}
E2E_BUILD: dict[str, Any] = {
    "features3d": {"voxel_size": 0.015, "max_keypoints": 3000},
    "matcher": {"grid_max_samples": 20000,
                "coarse": {"max_splits": [255], "positive_weight": [4.0]},
                "fine": {"n_trees": [10], "max_splits": [1023], "positive_weight": [1.0]}},
}


@pytest.mark.slow
def test_a_map_from_distorted_colmap_images_localizes_its_queries(tmp_path: Path) -> None:
    """End to end, 640x480: 16 training views taken by all seven cameras in turn (10 of them
    distorted), 3 distorted queries (OPENCV, FULL_OPENCV, SIMPLE_RADIAL); the map built from
    the imported scene localizes every query within 2 cm / 0.5 deg."""
    fake = write_fake_colmap(tmp_path, seed=0, config=E2E_SCENE, cameras=scaled(CAMERAS, 2.0),
                             assign=[k % 7 + 1 for k in range(16)] + [5, 6, 3])
    rep = import_colmap(tmp_path / "sparse_bin", fake.images, fake.cloud, tmp_path / "scene",
                        "*query*")
    assert (rep.n_train, rep.n_query, rep.n_undistorted) == (16, 3, 13)
    build_map(tmp_path / "scene", tmp_path / "map", preset="fast", overrides=E2E_BUILD,
              work_dir=tmp_path / "work")
    res = evaluate(load_map(tmp_path / "map"), tmp_path / "scene")
    errors = [(r["file"], r["position_error_m"], r["rotation_error_deg"]) for r in res["queries"]]
    print(errors)
    assert all(r["success"] for r in res["queries"])
    assert max(e[1] for e in errors) < 0.02
    assert max(e[2] for e in errors) < 0.5
