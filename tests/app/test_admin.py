"""Admin endpoints: auth, map listing/deletion, and build jobs (real builds, hot swap)."""

from __future__ import annotations

import io
import json
import shutil
import tarfile
import time
from pathlib import Path
from typing import Any

import anyio
import httpx
import numpy as np
import pytest

from app.jobs import BuildRequest, JobStore
from tests.app.conftest import ADMIN, QUICK_OVERRIDES, Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio

ADMIN_CALLS = [("POST", "/maps"), ("DELETE", "/maps/demo"), ("GET", "/jobs/0123")]
# open to every client; a wrong key is still refused
PUBLIC_CALLS = [("GET", "/maps"), ("GET", "/maps/demo")]


def targz(src: Path, arcname: str = "scene") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tf:
        tf.add(src, arcname=arcname)
    return buf.getvalue()


async def wait_job(c: httpx.AsyncClient, job_id: str, timeout: float = 150) -> dict[str, Any]:
    with anyio.fail_after(timeout):
        while True:
            r = await c.get(f"/jobs/{job_id}", headers=ADMIN)
            assert r.status_code == 200, r.text
            job = r.json()
            if job["state"] in ("succeeded", "failed"):
                return job
            await anyio.sleep(0.2)


@pytest.mark.parametrize(("method", "path"), ADMIN_CALLS)
async def test_admin_auth(models: Path, method: str, path: str) -> None:
    async with serve(models) as (_, c):
        assert_error(await c.request(method, path), 401, "unauthorized")
        assert_error(await c.request(method, path, headers={"X-API-Key": "wrong"}), 403,
                     "forbidden")
        assert_error(await c.request(method, path, headers={"X-API-Key": ""}), 401)
    async with serve(models, api_key=None) as (_, c):  # admin disabled
        assert_error(await c.request(method, path, headers=ADMIN), 403, "forbidden")
        assert_error(await c.request(method, path), 403, "forbidden")


@pytest.mark.parametrize(("method", "path"), PUBLIC_CALLS)
async def test_map_discovery_is_open_and_a_wrong_key_is_refused(models: Path, method: str,
                                                                path: str) -> None:
    async with serve(models) as (_, c):
        r = await c.request(method, path)
        assert r.status_code == 200, r.text
        assert_error(await c.request(method, path, headers={"X-API-Key": "wrong"}), 403,
                     "forbidden")
    async with serve(models, api_key=None) as (_, c):  # admin disabled: still open
        assert (await c.request(method, path)).status_code == 200


async def test_public_listing_shows_no_secrets(models: Path) -> None:
    (models / "broken").mkdir()
    (models / "broken" / "map.json").write_text("{not json")
    async with serve(models) as (app, c):
        public = (await c.get("/maps")).json()
        admin = (await c.get("/maps", headers=ADMIN)).json()
    (info,) = public["maps"]
    m = app.state.scanloc.registry.get("demo")
    assert info["id"] == "demo"
    assert info["version"] == m.version
    assert info["n_keypoints3d"] == m.n_keypoints
    assert info["confidence_model"] == "calibrated"
    # what min_confidence trades, per map (issue 35): at the map's own threshold as measured
    assert info["success_threshold"] == m.calibration.success_threshold
    curve = {p["threshold"]: p for p in info["success_tradeoff"]}
    own = curve[m.calibration.success_threshold]
    assert own["success_rate_good"] == pytest.approx(
        m.calibration.stats["success_rate_good"])
    assert own["false_success_rate"] == pytest.approx(
        m.calibration.stats["false_success_rate"])
    rates = [curve[t]["success_rate_good"] for t in sorted(curve)]
    assert rates == sorted(rates, reverse=True)
    np.testing.assert_allclose(info["bounds"]["min"], m.xyz.min(axis=0))
    np.testing.assert_allclose(info["bounds"]["max"], m.xyz.max(axis=0))
    assert info["stats"] is None
    assert public["failed"] is None
    assert admin["maps"][0]["stats"]["n_keypoints3d"] == m.n_keypoints
    assert [f["id"] for f in admin["failed"]] == ["broken"]
    assert "/" not in admin["failed"][0]["reason"].replace("map.json", "")


async def test_maps_listing_and_details(models: Path) -> None:
    async with serve(models) as (app, c):
        r = await c.get("/maps", headers=ADMIN)
        assert r.status_code == 200
        body = r.json()
        assert body["default_map"] == "demo"
        assert body["failed"] == []
        (info,) = body["maps"]
        m = app.state.scanloc.registry.get("demo")
        assert info["id"] == "demo"
        assert info["version"] == m.version
        assert info["preset"] == "fast"
        assert info["default"] is True
        assert info["n_keypoints3d"] == m.n_keypoints > 0
        assert info["created_at"].endswith("Z")
        assert info["stats"]["n_train_images"] == 16
        assert (await c.get("/maps/demo", headers=ADMIN)).json() == info
        assert_error(await c.get("/maps/nope", headers=ADMIN), 404, "map_not_found")
        assert_error(await c.get("/maps/..", headers=ADMIN), 404)  # normalised away
        assert_error(await c.get("/maps/Bad.Id", headers=ADMIN), 400, "invalid_input")
        assert_error(await c.get("/jobs/nope", headers=ADMIN), 404, "job_not_found")


async def test_delete_maps(models: Path, demo: Demo) -> None:
    shutil.copytree(models / "demo", models / "other")
    async with serve(models) as (_, c):
        assert_error(await c.delete("/maps/nope", headers=ADMIN), 404, "map_not_found")
        assert_error(await c.delete("/maps/demo", headers=ADMIN), 409, "default_map")
        r = await c.delete("/maps/other", headers=ADMIN)
        assert r.status_code == 204
        assert r.content == b""
        assert not (models / "other").exists()
        assert_error(await c.get("/maps/other", headers=ADMIN), 404)
        r = await c.delete("/maps/demo", params={"force": "true"}, headers=ADMIN)
        assert r.status_code == 204
        assert not (models / "demo").exists()
        assert_error(await c.get("/readyz"), 503, "not_ready")
        q = demo.queries[0]
        assert_error(await c.post("/localize", files=image_file(q.data), data=q.form()), 404)


async def test_build_job_hot_swaps_the_served_map(models: Path, demo: Demo) -> None:
    """Upload the scene as tar.gz: the job builds 'demo' anew and the service swaps it in
    without a restart; queries then answer from the new version."""
    q = demo.queries[0]
    async with serve(models) as (app, c):
        old_version = app.state.scanloc.registry.get("demo").version
        r = await c.post("/maps", headers=ADMIN,
                         data={"map_id": "demo", "preset": "fast",
                               "config": json.dumps(QUICK_OVERRIDES)},
                         files={"archive": ("scene.tar.gz", targz(demo.scene), "application/gzip")})
        assert r.status_code == 202, r.text
        job = r.json()
        assert r.headers["location"] == f"/jobs/{job['id']}"
        assert job["state"] in ("queued", "running")
        assert job["map_id"] == "demo"
        assert job["source"] == "upload"
        assert job["progress"]["fraction"] < 1.0
        # a second job for the same map while this one is active is refused
        r2 = await c.post("/maps", headers=ADMIN, data={"map_id": "demo"},
                          files={"archive": ("s.tgz", targz(demo.scene), "application/gzip")})
        assert_error(r2, 409, "job_in_progress")
        # the old map keeps serving during the build
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200
        assert r.json()["map_version"] == old_version
        done = await wait_job(c, job["id"])
        assert done["state"] == "succeeded", done
        assert done["progress"] == {"stage": "done", "fraction": 1.0, "eta_s": None}
        assert done["started_at"]
        assert done["finished_at"]
        assert done["error"] is None
        new_version = done["map_version"]
        assert new_version
        assert new_version != old_version
        info = (await c.get("/maps/demo", headers=ADMIN)).json()
        assert info["version"] == new_version
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200
        assert r.json()["map_version"] == new_version
        metrics = (await c.get("/metrics")).text
        assert 'scanloc_jobs{state="succeeded"} 1.0' in metrics
    assert not (models / ".uploads").exists() or not any((models / ".uploads").iterdir())
    assert not (models / ".demo.work").exists()
    async with serve(models) as (_, c):  # the new map is what a restart loads too
        assert (await c.get("/maps/demo", headers=ADMIN)).json()["version"] == new_version


async def test_failed_job_leaves_the_old_map_served(models: Path, demo: Demo,
                                                    tmp_path: Path) -> None:
    scene = tmp_path / "badscene"
    shutil.copytree(demo.scene, scene)
    (scene / "cloud.ply").write_bytes(b"ply\nthis is not a point cloud\n")
    before = {p.name: p.read_bytes() for p in (models / "demo").iterdir()}
    q = demo.queries[0]
    async with serve(models, scene_root=tmp_path) as (app, c):
        old_version = app.state.scanloc.registry.get("demo").version
        r = await c.post("/maps", headers=ADMIN, json={"map_id": "demo", "scene_path": "badscene"})
        assert r.status_code == 202, r.text
        assert r.json()["source"] == "scene_path"
        done = await wait_job(c, r.json()["id"])
        assert done["state"] == "failed"
        assert "cloud" in done["error"]
        assert done["finished_at"]
        assert (await c.get("/maps/demo", headers=ADMIN)).json()["version"] == old_version
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200
        assert r.json()["map_version"] == old_version
        assert r.json()["success"] is True
    assert {p.name: p.read_bytes() for p in (models / "demo").iterdir()} == before


async def test_create_map_validation(models: Path, demo: Demo, tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    root = tmp_path / "scenes"
    shutil.copytree(demo.scene, root / "ok")
    tgz = targz(demo.scene)
    async with serve(models) as (_, c):  # scene_root unset: scene_path is disabled
        r = await c.post("/maps", headers=ADMIN, json={"map_id": "x", "scene_path": "ok"})
        assert_error(r, 403, "scene_path_disabled")
    async with serve(models, scene_root=root) as (_, c):
        cases: list[tuple[dict[str, Any], int, str]] = [
            ({"json": {"map_id": "x", "scene_path": "../outside"}}, 400, "invalid_input"),
            ({"json": {"map_id": "x", "scene_path": str(outside)}}, 400, "invalid_input"),
            ({"json": {"map_id": "x", "scene_path": "missing"}}, 400, "invalid_input"),
            ({"json": {"map_id": "../x", "scene_path": "ok"}}, 400, "invalid_input"),
            ({"json": {"map_id": "x", "scene_path": "ok", "preset": "best"}}, 422,
             "validation_error"),
            ({"json": {"map_id": "x", "scene_path": "ok", "bogus": 1}}, 422, "validation_error"),
            ({"json": {"scene_path": "ok"}}, 422, "validation_error"),
            ({"json": {"map_id": "x", "scene_path": "ok", "config": {"nope": 1}}}, 400,
             "invalid_input"),
            ({"json": {"map_id": "x", "scene_path": "ok", "config": [1]}}, 422,
             "validation_error"),
            ({"json": {"map_id": "x"}}, 400, "invalid_input"),  # neither archive nor path
            ({"json": ["x"]}, 400, "invalid_input"),
            ({"content": b"{not json", "headers": {"content-type": "application/json"}}, 400,
             "invalid_input"),
            ({"content": b"map_id=x", "headers": {"content-type": "text/plain"}}, 415,
             "unsupported_media_type"),
            ({"data": {"map_id": "x", "scene_path": "ok"},
              "files": {"archive": ("s.tgz", tgz, "application/gzip")}}, 400, "invalid_input"),
            ({"data": {"map_id": "x", "config": "{bad"},
              "files": {"archive": ("s.tgz", tgz, "application/gzip")}}, 400, "invalid_input"),
            ({"data": {"map_id": "x", "archive": "scene.tgz"}}, 400, "invalid_input"),
            ({"data": {"map_id": "x"}, "files": {"archive": ("s.txt", b"hello", "text/plain")}},
             415, "unsupported_media_type"),
        ]
        for kw, status, code in cases:
            kw["headers"] = ADMIN | kw.get("headers", {})
            r = await c.post("/maps", **kw)
            assert_error(r, status, code)
        assert (await c.get("/metrics")).text.count('scanloc_jobs{state="queued"} 0.0') == 1
    assert not (models / "x").exists()
    assert not (models / ".uploads").exists() or not any((models / ".uploads").iterdir())


async def test_bad_archives_are_failed_jobs_unpacked_in_the_build_process(
        models: Path, demo: Demo, tmp_path: Path) -> None:
    """An upload is only sniffed before the 202: a truncated archive, one without a scene and
    one with too many members fail their job in the build's process, in words, in seconds
    (issue 33: a 100,001-member archive took 30 s to refuse, in the server)."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "x.txt").write_text("no scene here")
    many = io.BytesIO()
    with tarfile.open(fileobj=many, mode="w:gz") as tf:
        for i in range(12):
            info = tarfile.TarInfo(f"scene/f{i}")
            tf.addfile(info, io.BytesIO(b""))
    cases = [(targz(demo.scene)[:5000], "not a valid (or is a truncated) tar file"),
             (targz(outside), "archive holds no scene"),
             (many.getvalue(), "archive has more than 10 entries")]
    async with serve(models, max_archive_files=10) as (_, c):
        for data, words in cases:
            t0 = time.monotonic()
            r = await c.post("/maps", headers=ADMIN, data={"map_id": "x"},
                             files={"archive": ("s.tgz", data, "application/gzip")})
            assert r.status_code == 202, r.text
            job = await wait_job(c, r.json()["id"], timeout=60)
            assert job["state"] == "failed"
            assert words in job["error"], job
            assert job["progress"]["stage"] == "unpacking the upload"
            assert time.monotonic() - t0 < 30
    assert not (models / "x").exists()
    assert not any((models / ".uploads").iterdir())


async def test_jobs_are_listed_and_a_running_build_is_cancelled(models: Path, demo: Demo
                                                                ) -> None:
    """Issue 30 item 3: GET /jobs lists (newest first, by state), DELETE /jobs/{id} stops a
    real build: the job is cancelled and its record removed, its work dir is gone, the old
    map keeps serving (were: GET /jobs 404, DELETE 405)."""
    before = {p.name: p.read_bytes() for p in (models / "demo").iterdir()}
    async with serve(models) as (app, c):
        old_version = app.state.scanloc.registry.get("demo").version
        r = await c.post("/maps", headers=ADMIN,
                         data={"map_id": "demo", "config": json.dumps(QUICK_OVERRIDES)},
                         files={"archive": ("s.tgz", targz(demo.scene), "application/gzip")})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        with anyio.fail_after(60):
            while (await c.get(f"/jobs/{job_id}", headers=ADMIN)).json()["state"] != "running":
                await anyio.sleep(0.1)
        listed = (await c.get("/jobs", headers=ADMIN, params={"state": "running"})).json()
        assert [j["id"] for j in listed["jobs"]] == [job_id]
        assert (await c.get("/jobs", headers=ADMIN, params={"state": "failed"})).json() == {
            "jobs": []}
        assert_error(await c.get("/jobs", headers=ADMIN, params={"state": "done"}), 422)
        r = await c.delete(f"/jobs/{job_id}", headers=ADMIN)
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "cancelled"
        assert r.json()["finished_at"]
        assert_error(await c.get(f"/jobs/{job_id}", headers=ADMIN), 404, "job_not_found")
        assert_error(await c.delete(f"/jobs/{job_id}", headers=ADMIN), 404, "job_not_found")
        assert not (models / ".demo.work").exists()
        assert not list(models.glob(".demo.staging-*"))
        assert app.state.scanloc.registry.get("demo").version == old_version
        q = demo.queries[0]
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.json()["map_version"] == old_version
        assert (await c.get("/jobs", headers=ADMIN)).json() == {"jobs": []}
    assert {p.name: p.read_bytes() for p in (models / "demo").iterdir()} == before
    assert not any((models / ".uploads").iterdir())


async def test_a_scene_with_inverted_poses_fails_its_job_at_once(models: Path, demo: Demo,
                                                                 tmp_path: Path) -> None:
    """Issue 30 item 1: poses written world_from_cam built a useless map (exit 0, 41 training
    pairs); now the job fails in seconds, naming the convention."""
    scene = tmp_path / "scenes" / "inverted"
    shutil.copytree(demo.scene, scene)
    doc = json.loads((scene / "cameras.json").read_text())
    for im in doc["images"]:
        R, t = np.array(im["R"]), np.array(im["t"])
        im["R"], im["t"] = R.T.tolist(), (-R.T @ t).tolist()
    (scene / "cameras.json").write_text(json.dumps(doc))
    async with serve(models, scene_root=tmp_path / "scenes") as (_, c):
        t0 = time.monotonic()
        r = await c.post("/maps", headers=ADMIN, json={"map_id": "inv", "scene_path": "inverted"})
        assert r.status_code == 202, r.text
        job = await wait_job(c, r.json()["id"], timeout=60)
        assert time.monotonic() - t0 < 15
        assert job["state"] == "failed"
        assert "look inverted" in job["error"], job
        assert "world_from_cam" in job["error"]
    assert not (models / "inv").exists()


async def test_upload_size_limit(models: Path, demo: Demo) -> None:
    async with serve(models, max_upload_bytes=1000) as (_, c):
        r = await c.post("/maps", headers=ADMIN, data={"map_id": "x"},
                         files={"archive": ("s.tgz", targz(demo.scene), "application/gzip")})
        assert_error(r, 413, "payload_too_large")


async def test_jobs_survive_restart_and_interrupted_ones_fail(models: Path,
                                                              tmp_path: Path) -> None:
    """A job record left 'running' by a process that died is failed at the next startup."""
    store = JobStore(models / ".jobs.sqlite3")
    running = store.create(BuildRequest("demo", "fast", None, tmp_path, "scene_path"))
    store.update(running.id, state="running", started_at=time.time(), stage="features3d")
    queued = store.create(BuildRequest("other", "paper", {"pose": {}}, tmp_path, "upload"))
    done = store.create(BuildRequest("third", "fast", None, tmp_path, "upload"))
    store.update(done.id, state="succeeded", map_version="v1", finished_at=time.time())
    store.close()
    async with serve(models) as (_, c):
        j = (await c.get(f"/jobs/{running.id}", headers=ADMIN)).json()
        assert j["state"] == "failed"
        assert j["error"] == "interrupted by restart"
        assert j["progress"]["stage"] == "features3d"
        assert j["started_at"]
        j = (await c.get(f"/jobs/{queued.id}", headers=ADMIN)).json()
        assert j["state"] == "failed"
        assert j["error"].startswith("interrupted by restart")
        assert j["preset"] == "paper"
        j = (await c.get(f"/jobs/{done.id}", headers=ADMIN)).json()
        assert j["state"] == "succeeded"
        assert j["map_version"] == "v1"


def test_corrupt_job_database_is_moved_aside(tmp_path: Path) -> None:
    db = tmp_path / ".jobs.sqlite3"
    db.write_bytes(b"this is not sqlite" * 100)
    store = JobStore(db)
    assert store.counts() == {}
    store.close()
    assert list(tmp_path.glob(".jobs.sqlite3.corrupt-*"))


async def test_scene_path_with_a_nul_byte_is_400(models: Path, tmp_path: Path) -> None:
    """Issue 12: Path.resolve raised ValueError (embedded null byte): a 500."""
    root = tmp_path / "scenes"
    (root / "ok").mkdir(parents=True)
    async with serve(models, scene_root=root) as (_, c):
        for kw in ({"json": {"map_id": "x", "scene_path": "ok\x00/../ok"}},
                   {"json": {"map_id": "x", "scene_path": "\x00"}},
                   {"data": {"map_id": "x", "scene_path": "o\x00k"}}):
            r = await c.post("/maps", headers=ADMIN, **kw)  # type: ignore[arg-type]
            err = assert_error(r, 400, "invalid_input")
            assert err["details"]["field"] == "scene_path"
            assert "NUL" in err["message"]
    assert not (models / "x").exists()


async def test_min_probability_below_one_half_is_refused(models: Path, demo: Demo,
                                                         tmp_path: Path) -> None:
    """Issue 12: localize.min_probability < 0.5 had no effect (the forest's early exit and the
    matcher cut at 0.5): refused at submit, before any job, with the reason."""
    root = tmp_path / "scenes"
    shutil.copytree(demo.scene, root / "ok")
    async with serve(models, scene_root=root) as (_, c):
        r = await c.post("/maps", headers=ADMIN, json={
            "map_id": "x", "scene_path": "ok", "config": {"localize": {"min_probability": 0.3}}})
        err = assert_error(r, 400, "invalid_input")
        assert "min_probability" in err["message"]
        assert "0.5" in err["message"]
        assert err["details"]["field"] == "config.localize.min_probability"
    assert not (models / "x").exists()


async def test_config_sections_must_be_objects(models: Path) -> None:
    """Issue 12: `{"localize": 5}` replaced the whole section and localize's config check
    then failed on it (500); a section that is not an object is now a 400 naming it."""
    async with serve(models) as (_, c):
        for config, field in (({"localize": 5}, "config.localize"),
                              ({"localize": None}, "config.localize"),
                              ({"pose": "fast"}, "config.pose"),
                              ({"features3d": {"sift3d": [1]}}, "config.features3d.sift3d")):
            r = await c.post("/maps", headers=ADMIN,
                             json={"map_id": "x", "scene_path": "s", "config": config})
            err = assert_error(r, 400, "invalid_input")
            assert err["details"]["field"] == field, err
        # the same in a multipart form
        r = await c.post("/maps", headers=ADMIN, data={"map_id": "x", "config": '{"lift": 1}'},
                         files={"archive": ("s.tgz", b"x", "application/gzip")})
        assert assert_error(r, 400, "invalid_input")["details"]["field"] == "config.lift"
        # sections that are objects still reach the next checks (scene_path disabled: 403)
        r = await c.post("/maps", headers=ADMIN, json={
            "map_id": "x", "scene_path": "s", "config": {"localize": {"two_way": False}}})
        assert_error(r, 403, "scene_path_disabled")


async def test_deeply_nested_json_is_a_400(models: Path) -> None:
    """Issue 33 item 5: a config of 5,000 `[` (form field or JSON body) was a 500."""
    deep = "[" * 5000 + "]" * 5000
    async with serve(models) as (_, c):
        r = await c.post("/maps", headers=ADMIN, data={"map_id": "x", "config": deep},
                         files={"archive": ("s.tgz", b"x", "application/gzip")})
        assert assert_error(r, 400, "invalid_input")["details"]["field"] == "config"
        r = await c.post("/maps", headers={**ADMIN, "content-type": "application/json"},
                         content='{"map_id": "x", "config": ' + deep + "}")
        assert "nested too deeply" in assert_error(r, 400, "invalid_input")["message"]


async def test_a_json_map_request_is_small(models: Path) -> None:
    """Issue 33 item 6: the POST /maps JSON body was read whole (up to 2 GiB) before parsing."""
    async with serve(models) as (_, c):
        body = b'{"map_id": "x", "scene_path": "s", "pad": "' + b"a" * (2 * 1024 * 1024) + b'"}'
        r = await c.post("/maps", headers={**ADMIN, "content-type": "application/json"},
                         content=body)
    assert assert_error(r, 413, "payload_too_large")["details"]["max_bytes"] == 1024 * 1024
