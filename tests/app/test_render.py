"""POST /localize?render=true: the picture of the localization, as `scanloc visualize` draws
it, in the JSON answer."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.app.conftest import Demo, assert_error, image_file, serve


@pytest.mark.anyio
async def test_render_returns_the_picture_of_the_answer(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        plain = (await c.post("/localize", files=image_file(q.data), data=q.form())).json()
        r = await c.post("/localize?render=true", files=image_file(q.data), data=q.form())
    assert r.status_code == 200, r.text
    body = r.json()
    assert plain["render_png"] is None
    assert body["success"] is True
    assert body["camera_center"] == pytest.approx(plain["camera_center"], abs=1e-9)
    png = base64.b64decode(body["render_png"], validate=True)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    pic = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert pic is not None
    # three panels of the query's size side by side, a caption strip below
    assert pic.shape[1] == 3 * q.width
    assert pic.shape[0] > q.height
    # the middle panel is the map's cloud seen from the pose: mostly drawn, not blank
    cloud_panel = pic[:q.height, q.width:2 * q.width]
    assert np.count_nonzero(cloud_panel.max(axis=2) > 0) > 0.5 * q.width * q.height
    assert body["timings_ms"]["render"] > 0
    # a form field asks for it as the query parameter does
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form(render="true"))
    assert r.status_code == 200, r.text
    assert base64.b64decode(r.json()["render_png"], validate=True)[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.anyio
async def test_render_as_jpeg_is_a_fraction_of_the_png(models: Path, demo: Demo) -> None:
    """Issue 30 item 5: render_png was 1.66 MB of base64 on a VGA query."""
    q = demo.queries[0]
    async with serve(models) as (_, c):
        png = (await c.post("/localize?render=true", files=image_file(q.data),
                            data=q.form())).json()
        r = await c.post("/localize?render=true&render_format=jpeg", files=image_file(q.data),
                         data=q.form())
        bad = await c.post("/localize?render=true&render_format=gif", files=image_file(q.data),
                           data=q.form())
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["render_png"] is None
    jpeg = base64.b64decode(body["render_jpeg"], validate=True)
    assert jpeg[:3] == b"\xff\xd8\xff"
    pic = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    ref = cv2.imdecode(np.frombuffer(base64.b64decode(png["render_png"]), np.uint8),
                       cv2.IMREAD_COLOR)
    assert pic is not None
    assert ref is not None
    assert pic.shape == ref.shape
    assert np.mean(np.abs(pic.astype(float) - ref)) < 8  # the same picture
    assert len(body["render_jpeg"]) < len(png["render_png"]) / 3
    assert png["render_jpeg"] is None
    assert_error(bad, 422)


@pytest.mark.anyio
async def test_render_on_a_map_without_preview_is_a_409(models: Path, demo: Demo) -> None:
    meta_path = models / "demo" / "map.json"
    meta = json.loads(meta_path.read_text())
    del meta["files"]["preview.npz"]  # a map built before previews
    meta_path.write_text(json.dumps(meta))
    (models / "demo" / "preview.npz").unlink()
    q = demo.queries[0]
    async with serve(models) as (_, c):
        err = assert_error(await c.post("/localize?render=true", files=image_file(q.data),
                                        data=q.form()), 409, "no_preview")
        assert err["details"]["map_id"] == "demo"
        ok = await c.post("/localize", files=image_file(q.data), data=q.form())
    assert ok.status_code == 200
    assert ok.json()["success"] is True
