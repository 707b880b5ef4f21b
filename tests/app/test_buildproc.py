"""app.buildproc: a map build in its own process fails its job, never the server: errors keep
their class and message, crashes and limits are reported in words (issue 33 item 2)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from app.buildproc import BuildFailedError, BuildLimits, run_build
from core.errors import InvalidInputError, SceneFormatError

FAKES = "tests.app.buildfakes"


def test_a_build_runs_in_its_process_and_relays_progress(tmp_path: Path) -> None:
    seen: list[tuple[str, float]] = []
    run_build(tmp_path, tmp_path / "m", limits=BuildLimits(), builder=f"{FAKES}:succeeds",
              progress=lambda s, f: seen.append((s, f)), preset="fast")
    assert seen == [("features3d: detecting", 0.5)]
    assert (tmp_path / "m" / "built").read_text() == "['preset']"


def test_the_builds_own_error_keeps_its_class_and_message(tmp_path: Path) -> None:
    with pytest.raises(SceneFormatError, match=r"images\[3\] lacks key 'K'"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(), builder=f"{FAKES}:scene_error")


def test_a_crash_in_the_build_is_a_failed_build_not_a_dead_server(tmp_path: Path) -> None:
    with pytest.raises(BuildFailedError, match="segmentation fault") as e:
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(), builder=f"{FAKES}:segfaults")
    assert e.value.details["signal"] == "SIGSEGV"


def test_memory_past_the_limit_fails_the_build(tmp_path: Path) -> None:
    t0 = time.monotonic()
    with pytest.raises(BuildFailedError, match=r"more memory than the job limit of 1\.0 GiB"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(memory_bytes=2**30),
                  builder=f"{FAKES}:allocates")
    assert time.monotonic() - t0 < 60


@pytest.mark.slow
def test_wall_and_cpu_limits_stop_the_build(tmp_path: Path) -> None:
    t0 = time.monotonic()
    with pytest.raises(BuildFailedError, match="longer than the job time limit of 3 s"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(wall_s=3),
                  builder=f"{FAKES}:hangs")
    assert time.monotonic() - t0 < 20
    with pytest.raises(BuildFailedError, match="CPU limit of 2 s"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(cpu_s=2),
                  builder=f"{FAKES}:spins")


def test_a_crashing_build_fails_its_job_and_the_next_job_runs(tmp_path: Path) -> None:
    """The job manager runs builds through run_build: a segfault is a failed job with a
    clear message, and the worker goes on with the next job."""
    import functools

    from app.jobs import BuildRequest, JobManager, JobStore
    from app.registry import MapRegistry
    from tests.app.test_jobs import wait_for

    calls = iter(["segfaults", "scene_error"])

    def build(scene: Path, out: Path, **kw: Any) -> None:
        run_build(scene, out, limits=BuildLimits(), builder=f"{FAKES}:{next(calls)}", **kw)

    store = JobStore(tmp_path / ".jobs.sqlite3")
    mgr = JobManager(store, MapRegistry(tmp_path), build=functools.partial(build))
    mgr.start()
    a = mgr.submit(BuildRequest("a", "fast", None, tmp_path, "scene_path"))
    wait_for(lambda: store.get(a.id).state == "failed")
    assert store.get(a.id).error == "the build process crashed (segmentation fault: a corrupt " \
                                    "input file?)"
    assert store.get(a.id).stage == "loading cloud"
    b = mgr.submit(BuildRequest("b", "fast", None, tmp_path, "scene_path"))
    wait_for(lambda: store.get(b.id).state == "failed")
    assert store.get(b.id).error == "cameras.json images[3] lacks key 'K'"
    assert mgr.stop()
    store.close()


def test_a_file_past_the_disk_limit_fails_the_build(tmp_path: Path) -> None:
    with pytest.raises(BuildFailedError, match=r"more than the job disk limit of 8 MiB"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(disk_bytes=8 * 2**20),
                  builder=f"{FAKES}:writes_a_big_file", work_dir=tmp_path / "w")
    assert (tmp_path / "w" / "big.bin").stat().st_size <= 8 * 2**20


def test_files_adding_up_past_the_disk_limit_stop_the_build(tmp_path: Path) -> None:
    t0 = time.monotonic()
    with pytest.raises(BuildFailedError, match="disk limit") as e:
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(disk_bytes=16 * 2**20),
                  builder=f"{FAKES}:writes_many_files", work_dir=tmp_path / "w")
    assert e.value.details["limit"] == "disk_bytes"
    assert time.monotonic() - t0 < 20


def test_an_upload_is_unpacked_in_the_build_process(tmp_path: Path) -> None:
    import io
    import tarfile

    from app.buildproc import Unpack
    from core.io.archive import Limits

    scene = tmp_path / "src"
    (scene / "images").mkdir(parents=True)
    (scene / "images" / "a.png").write_bytes(b"")
    (scene / "cameras.json").write_text(
        '{"images": [{"file": "images/a.png", "split": "train", "width": 4, "height": 3, '
        '"K": [[2, 0, 2], [0, 2, 1.5], [0, 0, 1]], "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], '
        '"t": [0, 0, 0]}]}')
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(scene, arcname="scene")
    (tmp_path / "upload").write_bytes(buf.getvalue())
    seen: list[str] = []
    unpack = Unpack(tmp_path / "upload", tmp_path / "x", Limits(1 << 20, 10))
    run_build(tmp_path / "unused", tmp_path / "m", limits=BuildLimits(), unpack=unpack,
              builder=f"{FAKES}:lists_its_scene", progress=lambda s, f: seen.append(s))
    assert (tmp_path / "m" / "built").read_text() == "cameras.json\nimages"
    assert seen == ["unpacking the upload"]
    bad = Unpack(tmp_path / "upload", tmp_path / "y", Limits(1 << 20, 2))
    with pytest.raises(InvalidInputError, match="more than 2 entries"):
        run_build(tmp_path / "unused", tmp_path / "m2", limits=BuildLimits(), unpack=bad,
                  builder=f"{FAKES}:lists_its_scene")
    assert not (tmp_path / "y").exists()


def test_a_cancelled_build_is_stopped(tmp_path: Path) -> None:
    from app.buildproc import BuildCancelledError

    t0 = time.monotonic()
    with pytest.raises(BuildCancelledError, match="cancelled"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(), builder=f"{FAKES}:hangs",
                  cancelled=lambda: time.monotonic() - t0 > 1.0)
    assert time.monotonic() - t0 < 15
