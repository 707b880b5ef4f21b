"""POST /localize: calibrated confidence, success gating, uncertainty and the pose prior."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.app.conftest import Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio


async def test_calibrated_answer_with_uncertainty(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
    body = r.json()
    assert r.status_code == 200, body
    assert body["success"], body
    assert body["confidence_model"] == "calibrated"
    assert 0.5 <= body["success_threshold"] <= body["confidence"] <= 1.0
    assert 0.0 < body["position_sigma_m"] < 0.5
    assert 0.0 < body["rotation_sigma_deg"] < 10.0


async def test_prior_around_the_truth_localizes_and_far_prior_fails(models: Path,
                                                                    demo: Demo) -> None:
    q = demo.queries[0]
    near = {"position": np.add(q.center, [0.3, -0.2, 0.1]).tolist(), "radius_m": 1.0}
    far = {"position": np.add(q.center, [3.0, 0.0, 0.0]).tolist(), "radius_m": 1.0}
    async with serve(models) as (_, c):
        ok = (await c.post("/localize", files=image_file(q.data),
                           data=q.form(prior=json.dumps(near)))).json()
        bad = (await c.post("/localize", files=image_file(q.data),
                            data=q.form(prior=json.dumps(far)))).json()
    assert ok["success"], ok
    assert np.linalg.norm(np.array(ok["camera_center"]) - q.center) < 0.05
    assert not bad["success"]
    assert "prior" in bad["reason"] or "below the success threshold" in bad["reason"]
    if bad["camera_center"] is not None:  # a weak pose inside the prior, refused
        assert bad["confidence"] < bad["success_threshold"]


async def test_an_answers_world_from_cam_is_the_next_querys_prior(models: Path,
                                                                  demo: Demo) -> None:
    """Issue 30 item 4: the prior takes the pose in the form the answer gives it."""
    q = demo.queries[0]
    async with serve(models) as (_, c):
        first = (await c.post("/localize", files=image_file(q.data), data=q.form())).json()
        prior = {"world_from_cam": first["world_from_cam"], "radius_m": 0.3,
                 "rotation_tolerance_deg": 5}
        again = (await c.post("/localize", files=image_file(q.data),
                              data=q.form(prior=json.dumps(prior)))).json()
        turned = first["world_from_cam"] | {"quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]}
        wrong = (await c.post("/localize", files=image_file(q.data), data=q.form(
            prior=json.dumps({"world_from_cam": turned, "radius_m": 0.3,
                              "rotation_tolerance_deg": 5})))).json()
    assert first["success"]
    assert again["success"], again
    np.testing.assert_allclose(again["camera_center"], first["camera_center"], atol=0.01)
    assert not wrong["success"]


async def test_min_confidence_gates_success(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        body = (await c.post("/localize", files=image_file(q.data),
                             data=q.form(min_confidence=1.0))).json()
        low = (await c.post("/localize", files=image_file(q.data),
                            data=q.form(min_confidence=0.0))).json()
    assert low["success"]
    assert low["success_threshold"] == 0.0
    assert low["camera_center"] == body["camera_center"]
    assert not body["success"]
    assert body["success_threshold"] == 1.0
    assert 0.0 < body["confidence"] < 1.0  # the pose's confidence is still reported
    assert "below the success threshold" in body["reason"]
    # the refused pose is still given, with its sigmas: the client may take it at its own risk
    assert np.linalg.norm(np.array(body["camera_center"]) - q.center) < 0.05
    assert body["position_sigma_m"] is not None


@pytest.mark.parametrize(("prior", "field"), [
    ("{not json", "prior"),
    ("[1, 2, 3]", "prior"),
    ('{"position": [0, 0, NaN], "radius_m": 1}', "prior.position"),
    ('{"position": [0, 0, 1], "radius_m": -1}', "prior.radius_m"),
    ('{"position": [0, 0, 1]}', "prior.radius_m"),
    ('{"rotation_wxyz": [0, 0, 0, 0]}', "prior.rotation_wxyz"),
    ('{"position": [0, 0, 1], "radius_m": 1, "speed": 3}', "prior"),
])
async def test_bad_priors_are_422_naming_the_field(models: Path, demo: Demo, prior: str,
                                                   field: str) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form(prior=prior))
    err = assert_error(r, 422)
    assert err["details"].get("field", "").startswith(field), err


@pytest.mark.parametrize("value", ["1.5", "-0.1", "nan", "high"])
async def test_bad_min_confidence_is_422(models: Path, demo: Demo, value: str) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form(min_confidence=value))
    assert_error(r, 422)
