"""POST /localize beyond pinhole intrinsics (issue 13 item 3): distortion coefficients, the
JPEG's EXIF focal length when fx, fy are omitted, the intrinsics used in the response."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from core.io.scenes import load_image
from tests.app.conftest import Demo, Query, assert_error, image_file, serve
from tests.exif_util import app1, exif_tiff, with_exif

pytestmark = pytest.mark.anyio


def _cropped_jpeg(q: Query, exif: bytes | None) -> bytes:
    """The query cropped to 630 x 480 around its centre (so that 30 mm over 36 mm of the long
    side is the demo's 525 px), as a JPEG with ``exif`` after SOI."""
    img = load_image(q.path)
    assert (q.width, q.fx, q.cx) == (640, 525.0, 319.5)
    jpeg = cv2.imencode(".jpg", img[:, 5:635], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    return jpeg if exif is None else with_exif(jpeg, exif)


def _jpeg_file(data: bytes) -> dict[str, tuple[str, bytes, str]]:
    return image_file(data, "q.jpg", "image/jpeg")


@pytest.mark.parametrize("little_endian", [True, False])
async def test_exif_focal_length_localizes_without_intrinsics(
        models: Path, demo: Demo, little_endian: bool) -> None:
    q = demo.queries[0]
    data = _cropped_jpeg(q, app1(exif_tiff(little_endian, orientation=1, f35=30)))
    exif = {"fx": 525.0, "fy": 525.0, "cx": 314.5, "cy": 239.5, "source": "exif_35mm",
            "dist": None}
    async with serve(models) as (_, c):
        # an EXIF focal length is approximate by default: estimated with the pose
        r = await c.post("/localize", files=_jpeg_file(data))
        assert r.status_code == 200, r.text
        body = r.json()
        used = body["intrinsics"]
        assert used["mode"] == "approximate"
        assert used["source"] == "estimated"
        assert used["given"] == exif
        assert used["fx"] == pytest.approx(525.0, rel=0.02)
        assert used["fx"] == pytest.approx(used["fy"])
        # the principal point is estimated too, around the image centre the EXIF implies
        assert abs(used["cx"] - 314.5) < 5
        assert abs(used["cy"] - 239.5) < 5
        assert used["focal_sigma_px"] > 0
        assert body["success"], body
        assert np.linalg.norm(np.array(body["camera_center"]) - q.center) < 0.03
        # taken as exact, it is used as is
        r = await c.post("/localize", files=_jpeg_file(data), data={"intrinsics": "exact"})
        used = r.json()["intrinsics"]
        assert {k: used[k] for k in exif} == exif
        assert used["mode"] == "exact"
        assert used["given"] is None
        assert used["focal_sigma_px"] is None
        assert r.json()["success"]


async def test_no_intrinsics_at_all_estimates_them_or_422_when_told_exact(
        models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    no_focal = app1(exif_tiff(True, orientation=1, focal=4.2))  # no sensor size: unusable
    async with serve(models) as (_, c):
        for files in (image_file(q.data), _jpeg_file(_cropped_jpeg(q, None)),
                      _jpeg_file(_cropped_jpeg(q, no_focal)),
                      _jpeg_file(_cropped_jpeg(q, app1(b"II*\x00\xff\xff")))):
            for mode in ("exact", "approximate"):
                r = await c.post("/localize", files=files,
                                 data={"cx": "300", "cy": "200", "intrinsics": mode})
                err = assert_error(r, 422, "invalid_field")
                assert err["details"]["field"] == "fx"
                assert "send fx and fy" in err["message"]
                assert "intrinsics=unknown" in err["message"]
        # without the mode: unknown, the focal length estimated from the matches alone
        r = await c.post("/localize", files=image_file(q.data))
        assert r.status_code == 200, r.text
        body = r.json()
        used = body["intrinsics"]
        assert used["mode"] == "unknown"
        assert used["source"] == "estimated"
        assert used["given"]["source"] == "guess"
        assert used["given"]["fx"] == 0.8 * 640
        assert used["fx"] == pytest.approx(q.fx, rel=0.02)
        assert body["success"], body
        assert np.linalg.norm(np.array(body["camera_center"]) - q.center) < 0.03
        r = await c.post("/localize", files=image_file(q.data), data={"intrinsics": "fuzzy"})
        assert_error(r, 422, "validation_error")


@pytest.mark.parametrize(("given", "missing"), [({"fx": "525"}, "fy"), ({"fy": "525"}, "fx"),
                                                ({"cx": "319.5"}, "cy"),
                                                ({"fx": "525", "fy": "525", "cy": "1"}, "cx")])
async def test_partial_intrinsics_name_what_is_missing(
        models: Path, demo: Demo, given: dict[str, str], missing: str) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=given)
    err = assert_error(r, 422, "invalid_field")
    assert err["details"]["field"] == missing
    assert err["message"].startswith(f"{missing} is missing")


async def test_request_intrinsics_and_distortion_are_echoed(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data),
                         data=q.form(dist="0, 0, 0, 0, 0"))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["success"]
        assert body["intrinsics"] == {"fx": q.fx, "fy": q.fy, "cx": q.cx, "cy": q.cy,
                                      "source": "request", "dist": [0.0] * 5,
                                      "mode": "exact", "given": None, "focal_sigma_px": None}
        # the EXIF is not read when fx, fy are given
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.json()["intrinsics"]["source"] == "request"
        assert r.json()["intrinsics"]["dist"] is None


@pytest.mark.parametrize("bad", ["1,2", "1,2,3", "1,2,3,4,5,6", "a,b,c,d", "0,0,nan,0",
                                 "1,,2"])
async def test_bad_distortion_is_422_naming_dist(models: Path, demo: Demo, bad: str) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form(dist=bad))
    # the schema's pattern refuses these (4 or 5 numbers); the parser checks the same
    err = assert_error(r, 422, "validation_error")
    assert err["details"]["fields"] == ["dist"]
    # in words, not pydantic's message quoting the pattern (issue 30 item 5)
    assert "4 or 5 numbers" in err["message"]
    assert "^" not in err["message"]
    assert "\\s" not in err["message"]


def test_the_dist_pattern_and_the_parser_agree() -> None:
    import re

    from app.routes.localize import DIST_PATTERN
    from core.errors import InvalidInputError
    from core.query.intrinsics import parse_distortion

    for text in ("", "  ", "-0.2,0.05,0,0", "1 2 3 4 5", " .1, +2e-3 ,3.,4 ", "1,2,3",
                 "1,2,3,4,5,6", "a,b,c,d", "0,0,nan,0", "1,,2", "1e99,0,0,0", "1e999,0,0,0"):
        matches = re.search(DIST_PATTERN, text) is not None
        try:
            parse_distortion(text)
            parses = True
        except InvalidInputError:
            parses = False
        # what the schema admits, the parser takes (the parser may refuse more)
        assert parses or not matches, text


async def test_distorted_photo_localizes_with_its_coefficients(models: Path, demo: Demo) -> None:
    from core.geometry import Camera
    from tests.core.query.test_distortion import DIST, distort_image

    q = demo.queries[1]
    cam = Camera(q.fx, q.fy, q.cx, q.cy, q.width, q.height)
    png = cv2.imencode(".png", distort_image(load_image(q.path), cam, DIST))[1].tobytes()
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(png),
                         data=q.form(dist=",".join(str(v) for v in DIST)))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["success"], body
    assert body["intrinsics"]["dist"] == DIST.tolist()
    assert np.linalg.norm(np.array(body["camera_center"]) - q.center) < 0.02
