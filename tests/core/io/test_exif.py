"""EXIF camera tags (core.io.exif) and the intrinsics taken from them (core.query.intrinsics)."""

from __future__ import annotations

import io
import struct

import cv2
import numpy as np
import pytest

from core.errors import InvalidInputError
from core.io.exif import ExifCamera, read_exif
from core.query.intrinsics import exif_focal, resolve_intrinsics
from tests.exif_util import app1, exif_tiff, with_exif

JPEG = cv2.imencode(".jpg", np.full((48, 64, 3), 100, np.uint8))[1].tobytes()
TAGS = {"f35": 30, "focal": 4.2, "xres": 2500, "unit": 3, "pix_x": 1280, "pix_y": 960}


@pytest.mark.parametrize("little_endian", [True, False])
def test_reads_the_camera_tags_in_both_byte_orders(little_endian: bool) -> None:
    data = with_exif(JPEG, app1(exif_tiff(little_endian, orientation=6, **TAGS)))
    ex = read_exif(data)
    assert ex == ExifCamera(orientation=6, focal_length_mm=4.2, focal_length_35mm=30.0,
                            focal_plane_x_res=2500.0, focal_plane_unit=3,
                            pixel_x_dimension=1280, pixel_y_dimension=960)
    pil = pytest.importorskip("PIL.Image")  # an independent reader agrees
    sub = pil.open(io.BytesIO(data)).getexif().get_ifd(0x8769)
    assert (sub[0xA405], float(sub[0x920A]), sub[0xA002]) == (30, 4.2, 1280)


def test_exif_after_other_segments_and_png_without() -> None:
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00" + bytes(9)
    xmp = b"\xff\xe1" + struct.pack(">H", 12) + b"http://ns\x00"  # an APP1 that is not EXIF
    data = JPEG[:2] + app0 + xmp + app1(exif_tiff(True, f35=28)) + JPEG[2:]
    assert read_exif(data).focal_length_35mm == 28.0
    png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes()
    assert read_exif(png) == ExifCamera()
    assert read_exif(JPEG) == ExifCamera()


def _corruptions() -> list[bytes]:
    tiff = exif_tiff(False, orientation=1, **TAGS)
    full = with_exif(JPEG, app1(tiff))
    rng = np.random.default_rng(0)
    out = [b"", b"\xff\xd8", full[:30], b"\xff\xd8\xff\xe1\x00\x01", b"\xff\xd8\xff\xe1\xff\xff"
           + b"Exif\x00\x00MM\x00*"]
    out += [full[:n] for n in range(2, 2 + 4 + 6 + len(tiff), 3)]  # truncated anywhere
    for _ in range(300):  # random bytes written over the TIFF block
        b = bytearray(full)
        at = rng.integers(12, 12 + len(tiff), 4)
        b[at[0]:at[0] + 4] = rng.integers(0, 256, 4, dtype=np.uint8).tobytes()
        b[at[1]] = 0xFF
        out.append(bytes(b))
    # offsets pointing at themselves, past the end, a huge entry count
    out.append(with_exif(JPEG, app1(b"MM\x00*\x00\x00\x00\x08\xff\xff" + bytes(20))))
    out.append(with_exif(JPEG, app1(b"II*\x00\x08\x00\x00\x00\x01\x00\x69\x87\x04\x00\x01"
                                    b"\x00\x00\x00\x08\x00\x00\x00")))
    out.append(with_exif(JPEG, app1(b"II*\x00\xff\xff\xff\x7f")))
    out.append(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    return out


def test_truncated_or_garbage_exif_never_raises() -> None:
    for data in _corruptions():
        ex = read_exif(data)
        assert isinstance(ex, ExifCamera)
        exif_focal(ex, 640, 480)  # nor does the focal length from it


def test_focal_from_the_35mm_equivalent_and_the_focal_plane() -> None:
    # 30 mm over the 36 mm frame width on a 630 px long side: 525 px, whichever side is long
    assert exif_focal(ExifCamera(focal_length_35mm=30.0), 630, 480) == (525.0, "exif_35mm")
    assert exif_focal(ExifCamera(focal_length_35mm=30.0), 480, 630) == (525.0, "exif_35mm")
    # 4.2 mm * 2500 px/cm on a sensor of 1280 px stored at 640: 4.2 * 250 * 0.5 = 525 px
    fp = ExifCamera(focal_length_mm=4.2, focal_plane_x_res=2500.0, focal_plane_unit=3,
                    pixel_x_dimension=1280)
    f, src = exif_focal(fp, 640, 480) or (0.0, "")
    assert src == "exif_focal_plane"
    assert f == pytest.approx(525.0)
    # turned by EXIF orientation 6: the stored width is the displayed height
    turned = ExifCamera(orientation=6, focal_length_mm=4.2, focal_plane_x_res=2500.0,
                        focal_plane_unit=3, pixel_x_dimension=1280)
    assert exif_focal(turned, 480, 640) == pytest.approx((525.0, "exif_focal_plane"))
    # inches by default; FocalLength alone, an unknown unit or an absurd value give nothing
    inch = ExifCamera(focal_length_mm=4.2, focal_plane_x_res=125 * 25.4)
    assert exif_focal(inch, 640, 480) == pytest.approx((525.0, "exif_focal_plane"))
    assert exif_focal(ExifCamera(focal_length_mm=4.2), 640, 480) is None
    assert exif_focal(ExifCamera(focal_length_mm=4.2, focal_plane_x_res=1.0,
                                 focal_plane_unit=1), 640, 480) is None
    assert exif_focal(ExifCamera(focal_length_35mm=65535.0), 640, 480) is None
    assert exif_focal(ExifCamera(), 640, 480) is None


def test_resolve_intrinsics() -> None:
    ex = ExifCamera(focal_length_35mm=30.0)
    got = resolve_intrinsics(630, 480, exif=ex)
    assert (got.camera.fx, got.camera.fy, got.camera.cx, got.camera.cy) == (
        525.0, 525.0, 314.5, 239.5)
    assert got.to_dict() == {"fx": 525.0, "fy": 525.0, "cx": 314.5, "cy": 239.5,
                             "source": "exif_35mm", "dist": None}
    mine = resolve_intrinsics(630, 480, 500.0, 501.0, 300.0, 200.0, ex, [0.1, 0, 0, 0])
    assert mine.source == "request"
    assert mine.to_dict()["dist"] == [0.1, 0.0, 0.0, 0.0]
    assert (mine.camera.fx, mine.camera.cy) == (500.0, 200.0)
    with pytest.raises(InvalidInputError, match="send fx and fy") as e:
        resolve_intrinsics(630, 480, exif=ExifCamera())
    assert e.value.details["field"] == "fx"
    for kw, missing in (({"fx": 500.0}, "fy"), ({"fy": 500.0}, "fx"), ({"cx": 3.0}, "cy"),
                        ({"fx": 5.0, "fy": 5.0, "cy": 3.0}, "cx")):
        with pytest.raises(InvalidInputError, match=f"^{missing} is missing") as e:
            resolve_intrinsics(630, 480, exif=ex, **kw)  # type: ignore[arg-type]
        assert e.value.details["field"] == missing
