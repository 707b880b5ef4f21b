"""POST /localize with several map ids: the best-supported answer, with every map's."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.geometry import Pose
from core.query.localize import LocalizationResult
from tests.app.conftest import Demo, assert_error, image_file, serve


@pytest.fixture
def two_maps(models: Path) -> Path:
    """The demo map twice: ``demo`` and a copy ``twin``."""
    shutil.copytree(models / "demo", models / "twin", symlinks=True)
    return models


def _fake(conf: dict[str, float]):
    """A localizer answering each map with its confidence (a success from 0.5 up)."""
    def localize(m, image, camera, **kw):
        assert "features" in kw  # the SIFT cache is shared between the maps
        c = conf[m.map_id]
        pose = Pose(np.eye(3), np.zeros(3)) if c >= 0.5 else None
        return LocalizationResult(c >= 0.5, pose, 100, 10, 20, int(c * 100), c,
                                  None if c >= 0.5 else "fake failure", {"matcher": 1.0})
    return localize


@pytest.mark.anyio
async def test_two_maps_answer_with_the_pose_of_a_single_one(
        two_maps: Path, demo: Demo, monkeypatch: pytest.MonkeyPatch) -> None:
    import core.query.localize

    sift: list[int] = []
    real = core.query.localize.extract_2d
    def counted(image: Any, cfg: Any) -> Any:
        sift.append(1)
        return real(image, cfg)

    monkeypatch.setattr(core.query.localize, "extract_2d", counted)
    q = demo.queries[0]
    async with serve(two_maps) as (_, c):
        one = (await c.post("/localize", files=image_file(q.data), data=q.form())).json()
        assert len(sift) == 1
        r = await c.post("/localize", files=image_file(q.data),
                         data=q.form() | {"map_id": ["twin", "demo"]})
        assert len(sift) == 2  # one SIFT extraction for both maps (same features2d config)
        assert r.status_code == 200, r.text
        both = r.json()
        rep = await c.post("/localize", files=image_file(q.data),
                           data=q.form() | {"map_id": ["demo", "twin"]})  # repeated fields
    assert one["success"]
    assert both["success"]
    assert [a["map_id"] for a in both["attempts"]] == ["twin", "demo"]
    assert both["map_id"] == "twin"  # the same answer in both: the first named wins the tie
    assert rep.json()["map_id"] == "demo"
    assert [a["map_id"] for a in rep.json()["attempts"]] == ["demo", "twin"]
    np.testing.assert_allclose(both["camera_center"], one["camera_center"], atol=1e-9)
    assert one["attempts"] == [{"map_id": "demo", "success": True,
                                "confidence": one["confidence"],
                                "num_inliers": one["num_inliers"], "reason": None}]


@pytest.mark.anyio
@pytest.mark.parametrize(("conf", "chosen"), [
    ({"demo": 0.2, "twin": 0.8}, "twin"),   # a success before a failure
    ({"demo": 0.9, "twin": 0.6}, "demo"),   # the higher confidence
    ({"demo": 0.1, "twin": 0.3}, "twin"),   # no success: the most confident failure
])
async def test_the_best_supported_answer_is_chosen(two_maps: Path, demo: Demo,
                                                   conf: dict[str, float], chosen: str) -> None:
    q = demo.queries[0]
    async with serve(two_maps) as (app, c):
        app.state.scanloc.localize = _fake(conf)
        r = await c.post("/localize", files=image_file(q.data),
                         data=q.form() | {"map_id": ["demo", "twin"]})
    body = r.json()
    assert r.status_code == 200, r.text
    assert body["map_id"] == chosen
    assert body["confidence"] == conf[chosen]
    assert body["success"] is (conf[chosen] >= 0.5)
    assert {a["map_id"]: a["confidence"] for a in body["attempts"]} == conf
    if not body["success"]:
        assert body["reason"] == "fake failure"


@pytest.mark.anyio
async def test_map_lists_are_checked_before_any_work(two_maps: Path, demo: Demo) -> None:
    q = demo.queries[0]
    calls: list[str] = []

    def never(m, image, camera, **kw):
        calls.append(m.map_id)
        raise AssertionError("localized despite a bad map list")

    async with serve(two_maps) as (app, c):
        app.state.scanloc.localize = never
        post = lambda ids: c.post("/localize", files=image_file(q.data),  # noqa: E731
                                  data=q.form() | {"map_id": ids})
        err = assert_error(await post(["demo", "demo2"]), 404, "map_not_found")
        assert "demo2" in err["message"]
        err = assert_error(await post(["demo"] * 9), 422)
        assert err["details"]["field"] == "map_id"
        assert "at most 8" in err["message"]
        assert_error(await post(["demo", "twin,demo"]), 400, "invalid_input")
        assert_error(await post(["demo", "Twin"]), 400, "invalid_input")
        # a map named twice counts once; an empty field is the default map
        app.state.scanloc.localize = _fake({"demo": 0.9, "twin": 0.1})
        r = await post(["demo", "twin", ""])
    assert r.status_code == 200, r.text
    assert [a["map_id"] for a in r.json()["attempts"]] == ["demo", "twin"]
    assert calls == []
