"""core/parallel.py and the build through it: tasks in this process, on loky worker processes
(build-map --jobs 2) and on a dask.distributed LocalCluster on loopback (2 workers, as
build-map --scheduler) give the same map, bit for bit (map.json ``files`` checksums, and the
calibration fitted from the tasks' localizations); build-map's --jobs / --scheduler."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from core import parallel
from core.build.mapbuild import build_map
from core.cli import main as cli
from core.datasets.synthetic import make_demo_scene
from core.errors import InvalidInputError
from core.parallel import Parallel, ParallelError, check_jobs, check_scheduler
from tests.tiers import builds_map

# 24 small views (dense enough that the calibration's fold map localizes its held-out views),
# 2 cm cloud; a two-point grid for each matcher stage (grid tasks), 8 final trees (two
# sub-forests), a calibration of 5 held-out views, 5 crops, 5 degraded and 5 occluded copies,
# 5 shuffles and 8 foreign images (9 localization tasks) that fits a model: ~15-30 s a build
# on 2 busy cores (the 3D features, computed in the parent process, are built once and copied
# to the other builds' work dirs)
SCENE: dict[str, Any] = {"n_train": 24, "n_query": 1, "point_spacing": 0.02,
                         "image_size": [320, 240], "focal": 262.5}
BUILD: dict[str, Any] = {
    "features3d": {"voxel_size": 0.02, "max_keypoints": 1500},
    "matcher": {"grid_max_samples": 8000,
                "coarse": {"max_splits": [127, 255], "positive_weight": [4.0]},
                "fine": {"n_trees": [8], "max_splits": [511, 1023], "positive_weight": [1.0]}},
    "calibrate": {"foreign_images": 8, "crops_per_image": 1, "degraded_per_image": 1,
                  "occluded_per_image": 1, "min_inliers": 5},
}


PICKLED: list[int] = []  # Counted objects pickled by this process


class Counted:
    """An array that counts how often this process pickles it."""

    def __init__(self, a: np.ndarray) -> None:
        self.a = a

    def sum(self) -> float:
        return float(self.a.sum())

    def __reduce__(self) -> Any:
        PICKLED.append(1)
        return Counted, (self.a,)


def _task(item: int, arr: Any, offset: int) -> tuple[int, int, float, bool]:
    """(item + offset, the worker's pid, a sum of the shared array, whether it is mapped)."""
    return item + offset, os.getpid(), float(arr.sum()), isinstance(arr, np.memmap)


def _imported(name: str) -> bool:
    import sys

    return name in sys.modules


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """A dask.distributed LocalCluster on loopback: 2 worker processes of 1 thread."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as c:
        yield str(c.scheduler_address)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("parallel") / "scene"
    make_demo_scene(root, seed=0, config=SCENE)
    return root


@pytest.fixture(scope="module")
@builds_map
def in_process(scene: Path) -> dict[str, Any]:
    """map.json of the scene's map built in this process (jobs=1)."""
    out = scene.parent / "inproc"
    build_map(scene, out, preset="fast", overrides=BUILD, work_dir=scene.parent / "w-inproc")
    return dict(json.loads((out / "map.json").read_text()))


def test_map_keeps_item_order_and_maps_shared_arrays_once_on_loky() -> None:
    big = np.ones(300_000)  # 2.4 MB: memory-mapped for the workers, not pickled per task
    with Parallel(jobs=2) as par:
        got = par.map(_task, range(12), {"arr": big, "offset": 100})
    assert [g[0] for g in got] == list(range(100, 112))
    assert {g[2] for g in got} == {300_000.0}
    assert os.getpid() not in {g[1] for g in got}  # worker processes ran them
    assert all(g[3] for g in got)
    inproc = Parallel(jobs=1).map(_task, range(3), {"arr": big, "offset": 0}, threads=2)
    assert [(g[0], g[1], g[3]) for g in inproc] == [(i, os.getpid(), False) for i in range(3)]


def test_map_on_a_cluster_scatters_shared_inputs_once(cluster: str) -> None:
    PICKLED.clear()
    with Parallel(scheduler=cluster) as par:
        assert par.backend == "dask"
        got = par.map(_task, range(20), {"arr": Counted(np.ones(50_000)), "offset": 1})
    assert [g[0] for g in got] == list(range(1, 21))
    assert {g[2] for g in got} == {50_000.0}
    assert os.getpid() not in {g[1] for g in got}
    assert len(PICKLED) == 1, "scattered once, not once per task"


def test_check_jobs_and_scheduler() -> None:
    assert check_jobs(3) == 3
    assert check_jobs(-1) == max(1, os.cpu_count() or 1)
    for bad in (0, -2, 1.5, True, "2"):
        with pytest.raises(InvalidInputError, match="jobs must be"):
            check_jobs(bad)
    assert check_scheduler(" tcp://10.0.0.5:8786 ") == "tcp://10.0.0.5:8786"
    assert check_scheduler("tls://[::1]:8786") == "tls://[::1]:8786"
    assert check_scheduler("") is None
    assert check_scheduler(None) is None
    for bad in ("10.0.0.5:8786", "tcp://host", "tcp://host:99999", "http://h:1", "tcp://a b:1"):
        with pytest.raises(InvalidInputError, match="tcp://HOST:PORT"):
            check_scheduler(bad)
    assert Parallel(jobs=4, scheduler="tcp://h:1").jobs == 1  # the cluster wins


def test_unreachable_scheduler_fails_fast(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT_S", 1.0)
    with pytest.raises(ParallelError, match=r"cannot connect to the dask scheduler at "
                                            r"tcp://127\.0\.0\.1:9 within 1 s"), \
            Parallel(scheduler="tcp://127.0.0.1:9"):
        pass


def _build(scene: Path, name: str, **kw: Any) -> dict[str, Any]:
    """map.json of the map built with ``kw`` (jobs, scheduler); the 3D features come from the
    in-process build's work dir (that stage runs in this process whatever ``kw`` says)."""
    work = scene.parent / f"w-{name}"
    work.mkdir()
    shutil.copy(scene.parent / "w-inproc" / "features3d.npz", work)
    build_map(scene, scene.parent / name, preset="fast", overrides=BUILD, work_dir=work, **kw)
    return dict(json.loads((scene.parent / name / "map.json").read_text()))


def test_forest_tasks_grow_the_forests_own_trees() -> None:
    """The final forest's tasks (TREES_PER_TASK trees each) give the trees one
    RandomForestClassifier grows, in order: the map does not depend on the task size."""
    from sklearn.ensemble import RandomForestClassifier

    from core.matching import estimators, matcher

    rng = np.random.default_rng(0)
    X = rng.random((2000, 12), dtype=np.float32)
    y = (X[:, 0] + 0.3 * rng.random(2000) > 0.7).astype(np.int8)
    cfg = matcher.DEFAULT_CONFIG
    specs = estimators.forest_specs(10, 63, 4.0, 7)
    assert [(s[5], s[1]) for s in specs] == [(0, 4), (4, 8), (8, 10)]
    trees = [t for s in specs for t in estimators.fit_task(s, X, y, cfg, 1)]
    whole = RandomForestClassifier(n_estimators=10, max_leaf_nodes=64, random_state=7,
                                   class_weight={0: 1.0, 1: 4.0}, n_jobs=2).fit(X, y)
    assert len(trees) == 10
    for a, b in zip(trees, whole.estimators_, strict=True):
        for k in ("children_left", "children_right", "feature", "threshold", "value"):
            assert np.array_equal(getattr(a.tree_, k), getattr(b.tree_, k)), k


def _same_map(doc: dict[str, Any], ref: dict[str, Any]) -> None:
    assert set(doc["files"]) == {"keypoints3d.npz", "matcher.npz", "candidates.npz",
                                 "lifted.npz", "preview.npz"}
    assert doc["files"] == ref["files"]
    assert ref["calibration"] is not None, ref.get("calibration_error")
    assert doc["calibration"] == ref["calibration"]
    for k in ("coarse_grid", "fine_grid", "coarse", "fine", "n_fit_rows"):
        assert doc["matcher_report"][k] == ref["matcher_report"][k]


def test_build_on_two_local_processes_is_the_same_map(scene: Path,
                                                      in_process: dict[str, Any]) -> None:
    _same_map(_build(scene, "loky", jobs=2), in_process)
    assert len(in_process["matcher_report"]["coarse_grid"]) == 2  # the grids ran as tasks
    assert len(in_process["matcher_report"]["fine_grid"]) == 2


def test_build_on_a_dask_cluster_is_the_same_map(scene: Path, in_process: dict[str, Any],
                                                 cluster: str) -> None:
    from distributed import Client

    _same_map(_build(scene, "dask", scheduler=cluster), in_process)
    with Client(cluster, set_as_default=False) as client:  # both workers ran build tasks
        assert set(client.run(_imported, "core.build.mapbuild").values()) == {True}


def test_cli_build_map_jobs_and_scheduler(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    import core.build.mapbuild

    calls: list[dict[str, Any]] = []

    def fake_build(scene: str, out: str, **kw: Any) -> SimpleNamespace:
        calls.append(kw)
        return SimpleNamespace(map_id="m")

    monkeypatch.setattr(core.build.mapbuild, "build_map", fake_build)
    monkeypatch.delenv("SCANLOC_DASK_SCHEDULER", raising=False)
    args = ["build-map", str(tmp_path / "scene"), "--out", str(tmp_path / "m")]
    assert cli.main(args) == 0
    assert cli.main([*args, "--jobs", "2"]) == 0
    assert cli.main([*args, "--scheduler", "tcp://127.0.0.1:8786"]) == 0
    monkeypatch.setenv("SCANLOC_DASK_SCHEDULER", "tcp://10.1.2.3:8786")
    assert cli.main(args) == 0
    assert [(c["jobs"], c["scheduler"]) for c in calls] == [
        (1, None), (2, None), (1, "tcp://127.0.0.1:8786"), (1, "tcp://10.1.2.3:8786")]
    capsys.readouterr()


@pytest.mark.parametrize(("extra", "says"), [
    (["--jobs", "0"], "jobs must be a number of worker processes >= 1"),
    (["--scheduler", "localhost"], "must be tcp://HOST:PORT"),
    (["--scheduler", "tcp://127.0.0.1:9"], "cannot connect to the dask scheduler"),
])
def test_cli_bad_jobs_or_scheduler_is_one_error_line(
        tmp_path: Path, scene: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str], extra: list[str], says: str) -> None:
    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT_S", 1.0)
    monkeypatch.delenv("SCANLOC_DASK_SCHEDULER", raising=False)
    rc = cli.main(["build-map", str(scene), "--out", str(tmp_path / "m"), *extra])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.splitlines()) == 1, err
    assert err.startswith("scanloc: error: "), err
    assert says in err
    assert not (tmp_path / "m").exists()
