"""Schemathesis hooks of `make fuzz` (loaded through SCHEMATHESIS_HOOKS by scripts/fuzz.py).

The OpenAPI document declares every constraint a JSON Schema can hold; these hooks add what
it cannot, so that schema-valid ("positive") test cases are also valid requests and the
positive-data check tests the server rather than the generator:

- upload contents: the multipart encodings name the media types (``image/jpeg, image/png``
  for /localize, tar/gzip/bzip2/xz/zip for POST /maps); here each gets real files of its
  format: photos of the fuzz scene (and small noise images), and the fuzz scene as archives.
  A positive case whose part was drawn for plain ``format: binary`` instead (schemathesis
  4.32 does so in some fuzzing cases) gets one of these files;
- cross-field rules of a positive /localize case: ``width``/``height`` are the image's and
  ``cx``/``cy`` lie within it (the schema only gives their common lower bound -0.5); its
  ``prior``, a string that must hold a JSON pose prior (a schema can say neither), is a
  valid prior: a 100 m ball around the map's origin; ``fx``/``fy`` and ``cx``/``cy`` are
  given in pairs, fx/fy always (the photos have no EXIF focal length to fall back on);
- a positive POST /maps case that uploads a scene builds with the fuzz's small config
  (seconds per map, not the presets' grid search);
- a "positive" case whose body is not valid against the document is dropped (schemathesis
  4.32's coverage phase fills the required parts of such multipart bodies with "");
- ``DELETE /maps/<default map>?force=true`` is not sent: it takes the service out of
  readiness (503 on /readyz by design) for the rest of the run.

Negative cases are left alone. SCANLOC_FUZZ_DEBUG=FILE writes one JSON line per request.
"""

from __future__ import annotations

import bz2
import functools
import gzip
import io
import json
import lzma
import os
import tarfile
import urllib.request
import zipfile
import zlib
from pathlib import Path
from typing import Any

import cv2
import jsonschema_rs
import numpy as np
import schemathesis
from hypothesis import strategies as st

SCENE = Path(os.environ["SCANLOC_FUZZ_SCENE"])
ARCHIVE = Path(os.environ["SCANLOC_FUZZ_ARCHIVE"])
BUILD_CONFIG = os.environ["SCANLOC_FUZZ_CONFIG"]
DEFAULT_MAP = os.environ.get("SCANLOC_DEFAULT_MAP", "demo")


def _images() -> tuple[dict[str, list[bytes]], dict[bytes, tuple[int, int]]]:
    """Encoded images by media type, and each one's (width, height)."""
    photos = [cv2.imread(str(p)) for p in sorted((SCENE / "images").glob("*.png"))]
    rng = np.random.default_rng(0)
    pictures = photos[:4] + [cv2.resize(photos[0], (160, 120))] + [
        rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for w, h in ((64, 48), (31, 17))]
    out: dict[str, list[bytes]] = {"image/png": [], "image/jpeg": []}
    sizes: dict[bytes, tuple[int, int]] = {}
    for img in pictures:
        for media_type, ext in (("image/png", ".png"), ("image/jpeg", ".jpg")):
            data = cv2.imencode(ext, img)[1].tobytes()
            out[media_type].append(data)
            sizes[data] = (img.shape[1], img.shape[0])
    return out, sizes


def _archives() -> dict[str, bytes]:
    tar = ARCHIVE.read_bytes()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf, tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        for member in tf.getmembers():
            f = tf.extractfile(member) if member.isfile() else None
            if f is not None:
                zf.writestr(member.name, f.read())
    return {"application/x-tar": tar, "application/gzip": gzip.compress(tar, 1),
            "application/x-bzip2": bz2.compress(tar, 1), "application/x-xz": lzma.compress(tar),
            "application/zip": buf.getvalue()}


IMAGES, IMAGE_SIZES = _images()
ARCHIVES = _archives()
for _media_type, _samples in IMAGES.items():
    schemathesis.openapi.media_type(_media_type, st.sampled_from(_samples))
for _media_type, _data in ARCHIVES.items():
    schemathesis.openapi.media_type(_media_type, st.just(_data))


def _positive(case: Any) -> bool:
    meta = case.meta
    return meta is not None and meta.generation.mode.is_positive


def _route(case: Any) -> tuple[str, str]:
    return case.method.upper(), case.operation.path


with urllib.request.urlopen(os.environ["SCANLOC_FUZZ_URL"] + "/openapi.json") as _r:
    SPEC = json.load(_r)


@functools.cache
def _body_validator(method: str, path: str, media_type: str) -> Any:
    content = SPEC["paths"].get(path, {}).get(method.lower(), {}).get("requestBody", {}).get(
        "content", {})
    if media_type not in content:
        return None
    # the operation's body schema, its $refs resolved against the document's components
    schema = {"allOf": [content[media_type]["schema"]], "components": SPEC["components"]}
    return jsonschema_rs.Draft202012Validator(schema)


def _plain(value: Any) -> Any:
    """A body as its schema sees it: binary parts (bytes, schemathesis' Binary) as strings."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if type(value) in (bool, int, float, str) or value is None:
        return value
    return ""


@schemathesis.hook
def filter_case(context: Any, case: Any) -> bool:
    if _route(case) == ("DELETE", "/maps/{map_id}"):
        force = str((case.query or {}).get("force", "")).lower() in ("true", "1", "yes", "on")
        if force and (case.path_parameters or {}).get("map_id") == DEFAULT_MAP:
            return False
    if _positive(case) and isinstance(case.body, dict) and case.media_type:
        # schemathesis 4.32's coverage phase fills the required parts of a multipart body with
        # custom encodings with "" (fx="", map_id="") and calls it positive
        validator = _body_validator(*_route(case), case.media_type)
        if validator is not None and not validator.is_valid(_plain(case.body)):
            return False
    return True


def _raw(value: Any) -> bytes | None:
    """The bytes of a binary part (bytes, or schemathesis' Binary wrapper)."""
    if isinstance(value, bytes | bytearray):
        return bytes(value)
    data = getattr(value, "data", None)
    return data if isinstance(data, bytes) else None


def _pick(samples: list[bytes], case: Any) -> bytes:
    """One of ``samples``, the same for the same case (the draw stays reproducible)."""
    key = json.dumps(_plain(case.body), sort_keys=True, default=str).encode()
    return samples[zlib.crc32(key) % len(samples)]


@schemathesis.hook
def map_case(context: Any, case: Any) -> Any:
    if not _positive(case) or not isinstance(case.body, dict):
        return case
    route = _route(case)
    body = dict(case.body)
    if route == ("POST", "/localize") and "image" in body:
        image = _raw(body["image"])
        if image not in IMAGE_SIZES:  # drawn for `format: binary`, not by our media types
            image = body["image"] = _pick(IMAGES["image/png"] + IMAGES["image/jpeg"], case)
        w, h = IMAGE_SIZES[image]
        for name, extent in (("width", w), ("height", h)):
            if name in body:
                body[name] = extent
        if "prior" in body:
            body["prior"] = json.dumps({"position": [0.0, 0.0, 0.0], "radius_m": 100.0})
        # fx, fy (and cx, cy) come in pairs, and without fx, fy the focal length must come
        # from the JPEG's EXIF, which these photos do not carry: a schema can say neither
        for a, b, value in (("fx", "fy", 500.0), ("cx", "cy", None)):
            if (a in body) != (b in body) or (value is not None and a not in body):
                have = body.get(a, body.get(b))
                v = have if isinstance(have, int | float) else value
                if v is None:
                    body.pop(a, None)
                    body.pop(b, None)
                else:
                    body[a] = body[b] = v
        # a focal length 0.05 to 50 times the longer side, fx / fy within a factor 2 (the
        # service's plausibility rule, core.query.intrinsics.check_focal: 422 otherwise)
        side = max(w, h)
        if isinstance(body.get("fx"), int | float) and isinstance(body.get("fy"), int | float):
            fx = min(max(float(body["fx"]), 0.05 * side), 50.0 * side)
            body["fx"] = fx
            body["fy"] = min(max(float(body["fy"]), fx / 2.0, 0.05 * side), 2.0 * fx, 50.0 * side)
        # after the pairing, which may copy cx to cy
        for name, extent in (("cx", w), ("cy", h)):
            if isinstance(body.get(name), int | float):
                body[name] = min(max(float(body[name]), -0.5), extent - 0.5)
    elif route == ("POST", "/maps") and "archive" in body:
        if _raw(body["archive"]) not in ARCHIVES.values():
            body["archive"] = _pick(sorted(ARCHIVES.values()), case)
        body["config"] = json.loads(BUILD_CONFIG)
    else:
        return case
    case.body = body
    # The edits keep the case schema-valid, but schemathesis would revalidate the edited body
    # and, as it holds binary parts, call it negative: take it as generated instead (what the
    # engine itself does with auth and overrides, schemathesis 4.32)
    case._record_starting_state()
    return case


DEBUG_LOG = os.environ.get("SCANLOC_FUZZ_DEBUG")  # a file: one JSON line per request sent


def _summary(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _summary(v) for k, v in value.items()}
    if isinstance(value, bytes | bytearray):
        return f"<{len(value)} bytes {bytes(value[:4])!r}>"
    return value if isinstance(value, bool | int | float | str | None) else repr(value)[:80]


if DEBUG_LOG:
    @schemathesis.hook
    def after_call(context: Any, case: Any, response: Any) -> None:
        meta = case.meta
        with open(DEBUG_LOG, "a") as f:
            f.write(json.dumps({
                "status": response.status_code, "route": " ".join(_route(case)),
                "mode": str(meta.generation.mode) if meta else None,
                "phase": str(meta.phase.name) if meta else None,
                "path": case.path_parameters, "query": case.query,
                "body": _summary(case.body)}, default=str) + "\n")
