"""Every bad /localize input gets a 4xx with the stable error body, never a 500."""

from __future__ import annotations

import struct
import zlib
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from core.io.scenes import load_image
from tests.app.conftest import ADMIN, Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bomb(w: int, h: int) -> bytes:
    """A tiny, well-formed PNG whose header claims w x h pixels."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
            + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + _png_chunk(b"IEND", b""))


@pytest.fixture
def jpeg(demo: Demo) -> bytes:
    return cv2.imencode(".jpg", load_image(demo.queries[0].path))[1].tobytes()


def _bmp(demo: Demo) -> bytes:
    return cv2.imencode(".bmp", load_image(demo.queries[0].path))[1].tobytes()


async def test_image_content_errors(models: Path, demo: Demo, jpeg: bytes) -> None:
    q = demo.queries[0]
    cases = [
        (b"", 400, "invalid_image"),                          # empty file
        (b"this is not an image at all", 415, "unsupported_media_type"),
        (b"GIF89a" + b"\x00" * 100, 415, "unsupported_media_type"),
        (_bmp(demo), 415, "unsupported_media_type"),
        (q.data[: len(q.data) // 2], 400, "invalid_image"),  # truncated PNG
        (q.data[:40], 400, "invalid_image"),                 # PNG header only
        (jpeg[: len(jpeg) // 2], 400, "invalid_image"),      # truncated JPEG
        (b"\xff\xd8\xff" + b"\x00" * 200, 400, "invalid_image"),  # JPEG magic, garbage
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 200, 400, "invalid_image"),
        (png_bomb(100_000, 100_000), 413, "payload_too_large"),  # pixels, from the header
    ]
    async with serve(models) as (_, c):
        for data, status, code in cases:
            r = await c.post("/localize", files=image_file(data), data=q.form())
            err = assert_error(r, status, code)
            assert r.headers["content-type"] == "application/json"
            assert "Traceback" not in err["message"]


async def test_corrupt_png_body_is_400(models: Path, demo: Demo) -> None:
    """Well-formed chunk structure (IHDR ... IEND), undecodable pixel data."""
    q = demo.queries[0]
    data = bytearray(q.data)
    # bytes 100..4000 lie inside the first IDAT chunk: the chunk walk still reaches IEND, but
    # the zeroed zlib stream is invalid (a stored block whose LEN/NLEN do not match) and the
    # chunk CRC is wrong, so libpng cannot decode it at all (no partial image)
    assert data[37:41] == b"IDAT"
    assert 41 + struct.unpack(">I", data[33:37])[0] >= 4000
    data[100:4000] = b"\x00" * 3900
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(bytes(data)), data=q.form())
    assert_error(r, 400, "invalid_image")


async def test_size_limits(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models, max_image_bytes=10_000) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert_error(r, 413, "payload_too_large")
        # far over the limit: refused by Content-Length before the body is parsed
        r = await c.post("/localize", files=image_file(b"\x00" * (3 << 20)), data=q.form())
        assert_error(r, 413, "payload_too_large")

        async def chunked() -> AsyncIterator[bytes]:  # no Content-Length: counted as it comes
            yield b"--b\r\nContent-Disposition: form-data; name=image; filename=q\r\n\r\n"
            for _ in range(40):
                yield b"\x00" * 65536

        r = await c.post("/localize", content=chunked(),
                         headers={"content-type": "multipart/form-data; boundary=b"})
        assert "content-length" not in r.request.headers
        assert_error(r, 413, "payload_too_large")
    async with serve(models, max_image_pixels=q.width * q.height - 1) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        err = assert_error(r, 413, "payload_too_large")
        assert err["details"]["width"] == q.width
        assert err["details"]["height"] == q.height


@pytest.mark.parametrize("field", ["fx", "fy", "cx", "cy"])
async def test_bad_intrinsics_name_the_field(models: Path, demo: Demo, field: str) -> None:
    q = demo.queries[0]
    bad_values = ["nan", "inf", "-inf", "abc", ""]
    if field in ("fx", "fy"):
        bad_values += ["0", "-525"]
    async with serve(models) as (_, c):
        form = q.form()
        del form[field]  # fx without fy (cx without cy): a 422 naming the missing one
        r = await c.post("/localize", files=image_file(q.data), data=form)
        err = assert_error(r, 422, "invalid_field")
        assert err["details"]["field"] == field
        assert err["message"].startswith(f"{field} is missing")
        bad_values.remove("")  # an empty field is an omitted one
        for v in bad_values:
            r = await c.post("/localize", files=image_file(q.data), data=q.form(**{field: v}))
            err = assert_error(r, 422, "validation_error")
            assert err["details"]["fields"] == [field], (v, err)
            assert err["message"].startswith(field)


async def test_missing_image_and_non_multipart(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", data=q.form())
        err = assert_error(r, 422, "validation_error")
        assert err["details"]["fields"] == ["image"]
        r = await c.post("/localize", json={"fx": 1})
        assert_error(r, 422, "validation_error")
        r = await c.post("/localize", files={"image": ("q.png", q.data, "image/png")},
                         data=q.form(fx="525", width="abc"))
        assert assert_error(r, 422)["details"]["fields"] == ["width"]


async def test_size_mismatch(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        for extra, field in (({"width": q.width + 1}, "width"),
                             ({"height": q.height // 2}, "height")):
            r = await c.post("/localize", files=image_file(q.data), data=q.form(**extra))
            err = assert_error(r, 422, "invalid_field")
            assert err["details"]["field"] == field


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """The JPEG with an APP1 EXIF segment holding only the orientation tag (1-8)."""
    ifd = struct.pack(">H", 1) + struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0)
    tiff = b"MM\x00*" + struct.pack(">I", 8) + ifd + struct.pack(">I", 0)
    app1 = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


async def test_principal_point_outside_the_image(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        for field, value in (("cx", q.width + 10.0), ("cy", -3.0)):
            r = await c.post("/localize", files=image_file(q.data), data=q.form(**{field: value}))
            err = assert_error(r, 422, "invalid_field")
            assert err["details"]["field"] == field
            assert "outside" in err["message"]


async def test_exif_rotated_photo_names_the_orientation(models: Path, demo: Demo,
                                                        jpeg: bytes) -> None:
    # a phone photo stored landscape with "rotate 90" in EXIF is decoded as displayed
    # (portrait); intrinsics of the stored pixels get a 422 that says why
    q = demo.queries[0]
    turned = _with_exif_orientation(jpeg, 6)
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(turned),
                         data=q.form(width=q.width, height=q.height))  # the stored size
        err = assert_error(r, 422, "invalid_field")
        assert "EXIF orientation" in err["message"]
        assert err["details"]["actual"] == q.height  # width of the displayed image
        # the displayed image's intrinsics are accepted (the pose is another question)
        form = q.form(width=q.height, height=q.width, cx=q.height / 2, cy=q.width / 2)
        r = await c.post("/localize", files=image_file(turned), data=form)
        assert r.status_code == 200, r.text


async def test_unknown_and_malformed_map_ids(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form(map_id="nope"))
        assert_error(r, 404, "map_not_found")
        for bad in ("../demo", "..", "Demo", "a/b", "demo/../demo", "/etc/passwd", "x" * 65,
                    ".hidden", "d\x00emo", "demo%2F..", " demo"):
            r = await c.post("/localize", files=image_file(q.data), data=q.form(map_id=bad))
            err = assert_error(r, 400, "invalid_input")
            assert err["details"]["field"] == "map_id"


async def test_default_map_missing_is_404(tmp_path: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(tmp_path / "empty") as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert_error(r, 404, "map_not_found")
        assert_error(await c.get("/readyz"), 503, "not_ready")
        assert (await c.get("/healthz")).status_code == 200


async def test_http_errors_use_the_same_body(models: Path) -> None:
    async with serve(models) as (_, c):
        assert_error(await c.get("/no/such/route"), 404, "not_found")
        assert_error(await c.get("/localize"), 405, "method_not_allowed")
        r = await c.post("/localize", content=b"--x\r\ngarbage",
                         headers={"content-type": "multipart/form-data; boundary=x"})
        assert_error(r, r.status_code)
        assert r.status_code in (400, 422)
        r = await c.post("/localize", content=b"\x00" * 100,
                         headers={"content-type": "multipart/form-data"})  # no boundary
        assert_error(r, r.status_code)
        assert r.status_code in (400, 422)


def test_png_bomb_is_valid_png() -> None:
    """The crafted header decodes as a PNG header (so the 413 above is the pixel check)."""
    from app.imaging import inspect

    info = inspect(png_bomb(7, 5), max_pixels=100)
    assert (info.format, info.width, info.height) == ("png", 7, 5)
    assert np.prod([info.width, info.height]) == 35


@pytest.mark.parametrize(("w", "h"), [(1024, 1), (2050, 2), (1, 1024)])
async def test_extreme_aspect_ratio_is_400_not_500(models: Path, w: int, h: int) -> None:
    """Issue 12: downscaling to the fast preset's 512 px gave a 0-px side and cv2.resize
    raised (500); the error now says why."""
    rng = np.random.default_rng(0)
    png = cv2.imencode(".png", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))[1].tobytes()
    form = {"fx": "500", "fy": "500", "cx": "0", "cy": "0"}
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(png), data=form)
    err = assert_error(r, 400, "invalid_input")
    assert "aspect ratio" in err["message"]
    assert "rounds to 0" in err["message"]
    assert err["details"]["field"] == "image"
    assert (err["details"]["width"], err["details"]["height"]) == (w, h)


async def test_map_id_with_a_trailing_newline_is_400(models: Path, demo: Demo) -> None:
    """Issue 12: `re.match(...$)` let "demo\\n" through the map id check: 404, not 400."""
    q = demo.queries[0]
    async with serve(models) as (_, c):
        for bad in ("demo\n", "demo\r\n", "nl\n"):
            r = await c.post("/localize", files=image_file(q.data), data=q.form(map_id=bad))
            err = assert_error(r, 400, "invalid_input")
            assert err["details"]["field"] == "map_id"
        assert_error(await c.get("/maps/demo%0A", headers=ADMIN), 400, "invalid_input")
        assert_error(await c.delete("/maps/demo%0A", headers=ADMIN), 400, "invalid_input")
        r = await c.post("/maps", headers=ADMIN, json={"map_id": "nl\n", "scene_path": "x"})
        assert_error(r, 400, "invalid_input")
    assert sorted(p.name for p in models.iterdir() if "nl" in p.name) == []


async def test_405_names_every_method_of_the_path(models: Path) -> None:
    """Issue 12: `OPTIONS /maps` answered `Allow: POST` (Starlette names the first route
    whose path matches), while GET /maps exists too."""
    async with serve(models) as (app, c):
        doc = app.openapi()
        r = await c.options("/maps", headers=ADMIN)
        assert_error(r, 405, "method_not_allowed")
        assert r.headers["allow"] == "GET, POST"
        for path, item in doc["paths"].items():
            url = path.replace("{map_id}", "demo").replace("{job_id}", "0" * 32)
            declared = {m.upper() for m in item if m in ("get", "post", "delete", "put", "patch")}
            for method in ("OPTIONS", "PUT", "PATCH", "TRACE"):
                if method in declared:
                    continue
                r = await c.request(method, url, headers=ADMIN)
                assert_error(r, 405, "method_not_allowed")
                allowed = {m.strip() for m in r.headers["allow"].split(",")}
                assert allowed - {"HEAD"} == declared, (method, path, r.headers["allow"])


# issue 33 item 4: unauthenticated 500s found by the probe, each now a 422 naming its field
PROBE_REPROS = [
    ({"prior": '{"position": [0, 0, 0], "radius_m": 1' + "0" * 400 + "}"}, "prior.radius_m"),
    ({"prior": '{"position": [1' + "0" * 400 + ', 0, 0], "radius_m": 1}'}, "prior.position"),
    ({"prior": '{"position": [1e300, 0, 0], "radius_m": 1}'}, "prior.position"),
    ({"prior": '{"rotation_wxyz": [1, 0, 0, 0], "rotation_tolerance_deg": 1' + "0" * 400 + "}"},
     "prior.rotation_tolerance_deg"),
    ({"prior": "[" * 1999}, "prior"),
    ({"prior": '{"position": [NaN, 0, 0], "radius_m": 1}'}, "prior.position"),
    ({"fx": "5e-324", "fy": "5e-324", "dist": "0.1,0,0,0"}, "fx"),
    ({"fx": "1.3e308", "fy": "1.3e308",
      "prior": '{"position": [0, 0, 0], "radius_m": 1}'}, "fx"),
    ({"fx": "1e12", "fy": "1e12"}, "fx"),
    ({"fx": "525", "fy": "2000"}, "fy"),
]


@pytest.mark.parametrize(("fields", "field"), PROBE_REPROS)
async def test_probe_repros_are_422_naming_the_field(models: Path, demo: Demo,
                                                     fields: dict[str, str], field: str) -> None:
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form(**fields),
                         params={"render": "true"})
    err = assert_error(r, 422)
    assert err["details"]["field"] == field, err
    assert len(err["message"]) < 400


@pytest.mark.parametrize("twice", ["image", "fx", "prior"])
async def test_a_field_sent_twice_is_a_422(models: Path, demo: Demo, twice: str) -> None:
    """Issue 33 item 6: two image parts were accepted silently (the last won)."""
    q = demo.queries[0]
    form: dict[str, Any] = dict(q.form())
    files = [("image", ("q.png", q.data, "image/png"))]
    if twice == "image":
        files.append(("image", ("r.png", q.data, "image/png")))
    elif twice == "prior":
        form["prior"] = ['{"position": [0, 0, 0], "radius_m": 5}'] * 2
    else:
        form[twice] = [form[twice]] * 2
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=files, data=form)
    err = assert_error(r, 422)
    assert err["details"]["field"] == twice

