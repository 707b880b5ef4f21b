"""POST /localize on the real demo map: success close to ground truth, failure as 200."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import anyio
import cv2
import numpy as np
import pytest

from core.geometry import Pose, matrix_from_quat_wxyz
from core.io.scenes import load_image
from core.query.conventions import cam_from_world_from_arkit
from core.query.localize import LocalizationResult
from tests.app.conftest import Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio

STAGES = {"queue", "decode", "features2d", "candidates", "matcher", "pose", "refine", "confidence",
          "total", "render"}


async def test_localize_demo_queries_close_to_ground_truth(models: Path, demo: Demo) -> None:
    """Every pose the service reports is within 5 cm of the ground truth, and at least two of
    the three demo queries get one (the first always: `make serve` prints it as the demo)."""
    localized, refined = [], []
    async with serve(models) as (app, c):
        for q in demo.queries:
            r = await c.post("/localize", files=image_file(q.data), data=q.form())
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["map_id"] == "demo"
            assert set(body["timings_ms"]) == STAGES
            if not body["success"]:
                assert body["reason"]
                # a pose only when it was found and refused
                assert body["camera_center"] is None or "threshold" in body["reason"] \
                    or body["warnings"]
                continue
            localized.append(q.path.name)
            assert body["map_version"] == app.state.scanloc.registry.get("demo").version
            err = np.linalg.norm(np.array(body["camera_center"]) - q.center)
            assert err < 0.05, f"{q.path.name}: camera centre {err:.3f} m from ground truth"
            assert body["num_inliers"] >= 12
            assert body["num_matches"] >= body["num_inliers"]
            assert 0.0 < body["confidence"] <= 1.0
            assert body["reason"] is None
            assert body["timings_ms"]["total"] >= body["timings_ms"]["matcher"] > 0
            pose = Pose.from_Rt(body["cam_from_world"]["rotation"],
                                body["cam_from_world"]["translation"])
            np.testing.assert_allclose(pose.center, body["camera_center"], atol=1e-9)
            np.testing.assert_allclose(pose.quat_wxyz, body["cam_from_world"]["quaternion_wxyz"],
                                       atol=1e-9)
            wfc = body["world_from_cam"]
            np.testing.assert_allclose(wfc["position"], body["camera_center"], atol=1e-12)
            x, y, z, w = wfc["quaternion_xyzw"]
            np.testing.assert_allclose(matrix_from_quat_wxyz(np.array([w, x, y, z])), pose.R.T,
                                       atol=1e-9)
            back = cam_from_world_from_arkit(np.array(body["arkit_world_from_camera"]))
            np.testing.assert_allclose(back.R, pose.R, atol=1e-9)
            np.testing.assert_allclose(back.t, pose.t, atol=1e-9)
            refined.append(body["refined"])
    assert demo.queries[0].path.name in localized, localized
    assert len(localized) >= 2, localized
    assert any(refined), "the demo map refines (guided refinement on in its preset)"


async def test_localize_jpeg_with_explicit_size_and_map_id(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    ok, jpg = cv2.imencode(".jpg", load_image(q.path), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(jpg.tobytes(), "q.jpg", "image/jpeg"),
                         data=q.form(map_id="demo", width=q.width, height=q.height))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["success"] is True
    assert np.linalg.norm(np.array(body["camera_center"]) - q.center) < 0.05


async def test_uniform_grey_image_is_200_with_success_false(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    grey = np.full((q.height, q.width, 3), 128, np.uint8)
    png = cv2.imencode(".png", grey)[1].tobytes()
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(png), data=q.form())
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["success"] is False
    assert body["reason"]
    assert body["cam_from_world"] is None
    assert body["camera_center"] is None
    assert body["arkit_world_from_camera"] is None
    assert body["confidence"] == 0.0
    assert body["num_inliers"] == 0
    assert set(body["timings_ms"]) == STAGES


async def test_in_flight_query_finishes_on_the_map_it_started_with(models: Path,
                                                                  demo: Demo) -> None:
    """Swapping a map while a query runs: that query answers from the old map, the next one
    from the new map."""
    started, release = threading.Event(), threading.Event()
    seen: list[str] = []

    def slow(m, image, camera, **kw):
        seen.append(m.version)
        started.set()
        release.wait(10)
        return LocalizationResult(False, None, 0, 0, 0, 0, 0.0, "fake", {})

    q = demo.queries[0]
    async with serve(models) as (app, c):
        st = app.state.scanloc
        st.localize = slow
        old = st.registry.get("demo")
        results = {}

        async def first() -> None:
            results["first"] = await c.post("/localize", files=image_file(q.data), data=q.form())

        async with anyio.create_task_group() as tg:
            tg.start_soon(first)
            await anyio.to_thread.run_sync(started.wait, 10)
            st.registry.put(dataclasses.replace(old, version="swapped-in"))
            release.set()
        second = await c.post("/localize", files=image_file(q.data), data=q.form())
    assert results["first"].json()["map_version"] == old.version
    assert second.json()["map_version"] == "swapped-in"
    assert seen == [old.version, "swapped-in"]


async def test_unexpected_exception_is_json_500(models: Path, demo: Demo) -> None:
    def broken(m, image, camera):
        raise RuntimeError("boom")

    q = demo.queries[0]
    async with serve(models) as (app, c):
        app.state.scanloc.localize = broken
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert_error(r, 500, "internal")
        assert "boom" not in r.text  # no internals leak
        r = await c.get("/healthz")  # and the service keeps serving
        assert r.status_code == 200


async def test_http_and_cli_share_one_result_shape(models: Path, demo: Demo) -> None:
    """POST /localize answers LocalizationResult.to_dict() (what `scanloc localize` prints)
    plus the map's id and version and the intrinsics used (as the CLI adds them): the same
    field names, frames and values."""
    from core.map.mapio import load_map
    from core.query.localize import localize_image

    q = demo.queries[0]
    async with serve(models) as (_, c):
        body = (await c.post("/localize", files=image_file(q.data), data=q.form())).json()
    m = load_map(models / "demo")
    img = load_image(q.path)
    from core.geometry import Camera
    doc = localize_image(m, img, Camera(q.fx, q.fy, q.cx, q.cy, q.width, q.height)).to_dict()
    # the HTTP answer folds the CLI's estimated_intrinsics into its intrinsics
    assert set(body) == set(doc) - {"estimated_intrinsics"} | {
        "map_id", "map_version", "intrinsics", "attempts", "render_png", "render_jpeg"}
    for key in ("success", "num_keypoints", "num_matches", "num_inliers", "confidence_model"):
        assert body[key] == doc[key], key
    np.testing.assert_allclose(body["world_from_cam"]["position"],
                               doc["world_from_cam"]["position"], atol=1e-9)
