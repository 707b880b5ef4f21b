"""Map-consistent reference poses: ICP of a query's own depth to the cloud undoes drift."""

from __future__ import annotations

import numpy as np
import pytest

from core.datasets.realistic import perturb_pose
from core.datasets.reference import add_icp_references
from core.datasets.registration import DEFAULT_REGISTRATION as REG
from core.datasets.sevenscenes import import_7scenes
from core.errors import SceneFormatError
from core.eval.evaluate import evaluate
from core.io.scenes import read_scene
from core.metrics import pose_errors
from tests.core.datasets.fake_7scenes import write_fake_7scenes

pytestmark = pytest.mark.slow  # ICP on fused clouds: ~15 s


@pytest.fixture(scope="module")
def drifted(tmp_path_factory):
    """Frames 0-9 train, 10-11 query; the queries' pose.txt drifted by 2 cm / 0.5 deg."""
    root = tmp_path_factory.mktemp("fake7")
    rng = np.random.default_rng(4)
    truth = write_fake_7scenes(root / "src", seed=1, drift=lambda n, p: perturb_pose(
        p, rng, 0.5, 0.02) if n >= 10 else p)
    import_7scenes(root / "src", root / "scene", slice(0, 10), slice(10, 12),
                   measure_registration=False, min_views=1)
    return root, truth


def test_icp_reference_undoes_drift(drifted):
    root, truth = drifted
    """Where a reference is written it is within millimetres of the truth; a frame whose ICP
    cannot be trusted (it sees much that the training frames did not) gets none."""
    root, truth = drifted
    stats = add_icp_references(root / "scene", root / "src")
    assert stats["frames"] >= 1
    assert stats["frames"] + stats["skipped"] == 2
    sc = read_scene(root / "scene")
    written = 0
    for im, n in zip(sc.split("query"), (10, 11), strict=True):
        colour_truth = REG.color_pose(truth[n])
        before = pose_errors(colour_truth, im.cam_from_world)
        assert before[0] > 0.015
        if "map_icp" in im.references:
            after = pose_errors(colour_truth, im.references["map_icp"])
            assert after[0] < 0.005, (before, after)
            assert after[1] < 0.2, (before, after)
            written += 1
    assert written == stats["frames"]


def test_evaluate_names_a_missing_reference(drifted):
    root, _ = drifted
    sc = read_scene(root / "scene")
    assert all(im.reference("nosuch") is None for im in sc.split("query"))
    with pytest.raises(SceneFormatError, match="no 'nosuch' reference"):
        evaluate(None, root / "scene", reference="nosuch")  # type: ignore[arg-type]


@pytest.mark.parametrize("refs", [5, {"map_icp": {"R": [[1, 0, 0]], "t": [0, 0, 0]}},
                                  {"map_icp": {"t": [0, 0, 0]}}])
def test_malformed_references_are_a_scene_format_error(drifted, tmp_path, refs):
    import json
    import shutil

    root, _ = drifted
    scene = tmp_path / "scene"
    shutil.copytree(root / "scene", scene)
    doc = json.loads((scene / "cameras.json").read_text())
    doc["images"][-1]["references"] = refs
    (scene / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(SceneFormatError, match=r"references|lacks key"):
        read_scene(scene)


def test_icp_reference_reads_the_scenes_cloud_in_any_format(drifted, tmp_path):
    """Issue 13: add_icp_references opened cloud.ply by name; a scene whose cloud is a .pcd
    (or any other readable format) gets the same references."""
    from tests.core.io.test_clouds import scene_copy

    root, _ = drifted
    ply = add_icp_references(root / "scene", root / "src")
    pcd_scene = scene_copy(root / "scene", tmp_path / "pcd", ".pcd")
    assert not (pcd_scene / "cloud.ply").exists()
    pcd = add_icp_references(pcd_scene, root / "src")
    assert pcd["frames"] == ply["frames"]
    a = [im.references.get("map_icp") for im in read_scene(root / "scene").split("query")]
    b = [im.references.get("map_icp") for im in read_scene(pcd_scene).split("query")]
    for x, y in zip(a, b, strict=True):
        assert (x is None) == (y is None)
        if x is not None and y is not None:
            assert np.linalg.norm(x.center - y.center) < 1e-4
