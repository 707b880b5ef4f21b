"""core.datasets.site: a scene cut into overlapping blocks (sub-scenes of a large site)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.cli.main import main
from core.datasets.site import split_scene
from core.datasets.synthetic import make_demo_scene
from core.errors import InvalidInputError
from core.io.scenes import read_scene

pytestmark = pytest.mark.slow  # a demo scene cut into blocks: ~3 s

SCENE: dict[str, Any] = {"n_train": 16, "n_query": 6, "point_spacing": 0.03}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("site") / "scene"
    make_demo_scene(root, seed=0, config=SCENE)
    doc = json.loads((root / "cameras.json").read_text())
    doc["origin"] = [1000.0, 2000.0, 5.0]  # a georeferenced frame: the blocks keep it
    (root / "cameras.json").write_text(json.dumps(doc))
    return root


def _centre(im: Any) -> np.ndarray:
    return -im.cam_from_world.R.T @ im.cam_from_world.t


def test_blocks_cover_the_scene_with_overlap(scene: Path, tmp_path: Path) -> None:
    whole = read_scene(scene)
    xyz = whole.load_cloud().xyz
    ext = xyz.max(axis=0) - xyz.min(axis=0)
    block = float(np.sort(ext)[-1]) / 2 + 1e-3  # two blocks along the widest axis
    plan = split_scene(scene, tmp_path / "site", block, overlap_m=0.5, min_train=1)
    assert len(plan.blocks) >= 2
    assert np.argmin(ext) not in plan.axes  # the plan axes are the two widest
    site = json.loads((tmp_path / "site" / "site.json").read_text())
    assert [b["name"] for b in site["blocks"]] == [b.name for b in plan.blocks]
    in_core = np.zeros(len(xyz), int)
    queries: list[str] = []
    for b in plan.blocks:
        sub = read_scene(plan.out_dir / b.name)
        np.testing.assert_array_equal(sub.origin, whole.origin)
        pts = sub.load_cloud().xyz
        assert len(pts) == b.n_points
        assert np.all((pts >= b.bounds[0] - 1e-6) & (pts <= b.bounds[1] + 1e-6))
        in_core += np.all((xyz >= b.core[0]) & (xyz < b.core[1]), axis=1)
        grown = np.all((xyz >= b.bounds[0]) & (xyz <= b.bounds[1]), axis=1)
        assert grown.sum() == b.n_points  # every point within the bounds, none else
        # training images: every one whose centre is within the bounds, poses unchanged
        want = [im for im in whole.split("train")
                if np.all((_centre(im) >= b.bounds[0]) & (_centre(im) <= b.bounds[1]))]
        got = sub.split("train")
        assert len(got) == len(want) == b.n_train
        for g, w in zip(got, want, strict=True):
            assert g.path.resolve() == w.path.resolve()
            np.testing.assert_allclose(g.cam_from_world.t, w.cam_from_world.t, atol=1e-9)
            np.testing.assert_allclose(g.cam_from_world.R, w.cam_from_world.R, atol=1e-12)
        queries += [q.path.resolve().name for q in sub.split("query")]
    # every point in exactly one block's core (half-open squares)
    assert in_core.min() == in_core.max() == 1
    # each query in exactly one block
    assert sorted(queries) == sorted(q.path.name for q in whole.split("query"))


def test_blocks_with_too_few_training_images_are_left_out(scene: Path, tmp_path: Path) -> None:
    plan = split_scene(scene, tmp_path / "site", 0.5, overlap_m=0.0, min_train=4)
    assert plan.skipped
    assert all(n < 4 for _, n in plan.skipped)
    assert all(b.n_train >= 4 for b in plan.blocks)
    names = {p.name for p in (tmp_path / "site").iterdir()}
    assert names == {b.name for b in plan.blocks} | {"site.json"}


@pytest.mark.parametrize("kw", [{"block_m": 0.0}, {"block_m": float("nan")},
                                {"block_m": 2.0, "overlap_m": -1.0},
                                {"block_m": 2.0, "min_train": 0},
                                {"block_m": 2.0, "prefix": "Bad Name"}])
def test_bad_arguments_are_refused(scene: Path, tmp_path: Path, kw: dict[str, Any]) -> None:
    with pytest.raises(InvalidInputError):
        split_scene(scene, tmp_path / "site", **kw)
    assert not (tmp_path / "site").exists()


def test_cli_refuses_a_non_empty_out_dir(scene: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "keep.txt").write_text("mine")
    assert main(["split-scene", str(scene), str(tmp_path / "site"), "--block-m", "2"]) == 2
    assert "not an empty directory" in capsys.readouterr().err
    assert (tmp_path / "site" / "keep.txt").read_text() == "mine"
    assert main(["split-scene", str(scene), str(tmp_path / "new"), "--block-m", "100"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [b["name"] for b in out["blocks"]] == ["block-0-0"]
