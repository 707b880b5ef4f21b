"""Startup: every valid map is served, a corrupt one is skipped with a clear log line."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pytest

from app.registry import MapRegistry
from tests.app.conftest import ADMIN, Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio


def corrupt(npz: Path) -> None:
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))


async def test_corrupt_map_is_skipped_at_startup(models: Path, demo: Demo,
                                                 caplog: pytest.LogCaptureFixture) -> None:
    shutil.copytree(models / "demo", models / "broken")
    corrupt(models / "broken" / "keypoints3d.npz")
    (models / "not-a-map").mkdir()  # no map.json
    (models / ".hidden").mkdir()     # hidden dirs are not even looked at
    (models / "stray-file").write_text("x")
    q = demo.queries[0]
    with caplog.at_level(logging.INFO, logger="app"):
        async with serve(models) as (_, c):
            r = await c.get("/readyz")
            assert r.status_code == 200
            assert r.json()["maps_loaded"] == 1
            r = await c.post("/localize", files=image_file(q.data), data=q.form())
            assert r.status_code == 200
            assert r.json()["success"] is True
            r = await c.post("/localize", files=image_file(q.data), data=q.form(map_id="broken"))
            assert_error(r, 404, "map_not_found")
            listing = (await c.get("/maps", headers=ADMIN)).json()
    assert [m["id"] for m in listing["maps"]] == ["demo"]
    failed = {f["id"]: f["reason"] for f in listing["failed"]}
    assert set(failed) == {"broken", "not-a-map"}
    assert "checksum" in failed["broken"]
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert any("skipping map 'broken'" in m and "checksum" in m for m in lines), lines


def test_registry_swap_and_remove(models: Path) -> None:
    import dataclasses

    from core.errors import MapNotFoundError

    reg = MapRegistry(models)
    reg.load_all()
    old = reg.get("demo")
    new = dataclasses.replace(old, version="v2")
    assert reg.put(new) is old
    assert reg.get("demo") is new
    assert old.version != "v2"
    assert reg.remove("demo") is new
    with pytest.raises(MapNotFoundError):
        reg.get("demo")
    assert (models / "demo").is_dir()  # remove() only stops serving; delete() removes files
    reg.put(old)
    reg.delete("demo")
    assert not (models / "demo").exists()
    assert "demo" not in reg
    assert not [p for p in models.iterdir() if p.name.startswith(".demo")]


def test_map_dir_name_wins_over_map_json_id(models: Path) -> None:
    shutil.copytree(models / "demo", models / "copy")
    reg = MapRegistry(models)
    reg.load_all()
    assert reg.get("copy").map_id == "copy"
    assert reg.get("demo").map_id == "demo"


async def test_failed_reasons_name_no_server_paths(models: Path,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    """Issue 12: GET /maps failed[].reason showed absolute server paths; they stay in the log."""
    (models / "not-a-map").mkdir()  # "no map at <dir> (map.json missing)"
    shutil.copytree(models / "demo", models / "bad-json")
    (models / "bad-json" / "map.json").write_text("{not json")
    shutil.copytree(models / "demo", models / "no-npz")
    (models / "no-npz" / "matcher.npz").unlink()  # the OSError's text holds the file's path
    with caplog.at_level(logging.INFO, logger="app"):
        async with serve(models) as (_, c):
            listing = (await c.get("/maps", headers=ADMIN)).json()
    failed = {f["id"]: f["reason"] for f in listing["failed"]}
    assert set(failed) == {"not-a-map", "bad-json", "no-npz"}, failed
    root = str(models.resolve())
    for map_id, reason in failed.items():
        assert root not in reason, reason
        assert str(models) not in reason, reason
        assert "/tmp" not in reason, reason
        assert map_id in reason, reason
    assert "map.json missing" in failed["not-a-map"]
    assert "not valid JSON" in failed["bad-json"]
    assert "matcher.npz is missing" in failed["no-npz"]
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    for map_id in failed:  # the log keeps the full reason, paths included
        assert any(f"skipping map {map_id!r}" in m and str(models / map_id) in m
                   for m in lines), (map_id, lines)
