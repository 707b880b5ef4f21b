"""The OpenAPI document declares what the server enforces, and 405s name every method a path
serves (issue 12: schemathesis' positive/negative data and Allow header checks; `make fuzz`
runs schemathesis itself against a live server)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema_rs
import numpy as np
import pytest

from app.errors import ERROR_CODES
from app.main import create_app
from app.schemas import LocalizeResponse
from app.settings import Settings
from core.errors import InvalidInputError
from core.map.mapio import check_map_id
from tests.app.conftest import ADMIN, Demo, assert_error, image_file, serve

HTTP_METHODS = ("get", "put", "post", "delete", "options", "head", "patch", "trace")


@pytest.fixture(scope="module")
def doc() -> dict[str, Any]:
    return create_app(Settings.model_construct()).openapi()


def _operation(doc: dict[str, Any], method: str, path: str) -> dict[str, Any]:
    op: dict[str, Any] = doc["paths"][path][method]
    return op


def _param(doc: dict[str, Any], method: str, path: str, name: str) -> dict[str, Any]:
    p = next(p for p in _operation(doc, method, path)["parameters"] if p["name"] == name)
    schema: dict[str, Any] = p["schema"]
    return schema


def _body(doc: dict[str, Any], method: str, path: str, media_type: str) -> dict[str, Any]:
    content = _operation(doc, method, path)["requestBody"]["content"][media_type]
    schema = content["schema"]
    if "$ref" in schema:
        schema = doc["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
    out: dict[str, Any] = schema
    return out


def _valid(schema: dict[str, Any], value: object) -> bool:
    # JSON Schema's own (ECMA-262) regex semantics, as a client's or schemathesis' validator
    return bool(jsonschema_rs.Draft202012Validator(schema).is_valid(value))


def _server_accepts_map_id(map_id: str) -> bool:
    try:
        check_map_id(map_id)
    except InvalidInputError:
        return False
    return True


MAP_IDS = ["demo", "a", "0", "a-b_c", "x" * 64, "x" * 65, "", "Demo", "-a", "_a", "a/b", "..",
           "../demo", "demo\n", "\ndemo", "demo\r\n", " demo", "dé", "a.b", "d\x00emo"]


def test_map_id_pattern_is_what_the_server_enforces(doc: dict[str, Any]) -> None:
    for method in ("get", "delete"):
        schema = _param(doc, method, "/maps/{map_id}", "map_id")
        assert [m for m in MAP_IDS if _valid(schema, m)] == [
            m for m in MAP_IDS if _server_accepts_map_id(m)]
    for media_type in ("application/json", "multipart/form-data"):
        schema = _body(doc, "post", "/maps", media_type)["properties"]["map_id"]
        assert [m for m in MAP_IDS if _valid(schema, m)] == [
            m for m in MAP_IDS if _server_accepts_map_id(m)]
    # /localize: omitted or empty is the default map; several maps repeat the field
    schema = _body(doc, "post", "/localize", "multipart/form-data")["properties"]["map_id"]
    assert schema["type"] == "array"
    assert [m for m in MAP_IDS if _valid(schema, [m])] == [
        m for m in MAP_IDS if m == "" or _server_accepts_map_id(m)]
    assert _valid(schema, ["demo", "a-b_c"])
    assert not _valid(schema, ["demo", "a/b"])
    assert not _valid(schema, ["demo,a"])  # one id per field
    assert _valid(schema, ["a"] * 8)
    assert not _valid(schema, ["a"] * 9)


def test_localize_form_fields_declare_their_constraints(doc: dict[str, Any]) -> None:
    body = _body(doc, "post", "/localize", "multipart/form-data")
    props = body["properties"]
    # the intrinsics may come from the JPEG's EXIF (fx, fy) and the image centre (cx, cy)
    assert set(body["required"]) == {"image"}
    for name in ("fx", "fy"):
        assert props[name]["type"] == "number"
        assert props[name]["exclusiveMinimum"] == 0
    for name in ("cx", "cy"):
        assert props[name]["type"] == "number"
        assert props[name]["minimum"] == -0.5
    for name in ("width", "height"):  # a form part is never null: no {"type": "null"} branch
        assert props[name]["type"] == "integer"
        assert props[name]["exclusiveMinimum"] == 0
        assert "anyOf" not in props[name]
    assert props["map_id"]["type"] == "array"
    assert "anyOf" not in props["map_id"]
    encoding = _operation(doc, "post", "/localize")["requestBody"]["content"][
        "multipart/form-data"]["encoding"]
    assert encoding["image"]["contentType"] == "image/jpeg, image/png"


def test_create_map_bodies_are_as_strict_as_the_server(doc: dict[str, Any]) -> None:
    js = _body(doc, "post", "/maps", "application/json")
    mp = _body(doc, "post", "/maps", "multipart/form-data")
    cfg = {"localize": {"min_probability": 0.6}, "features3d": {"sift3d": {"edge_ratio": 5}},
           "matcher": {"search": "halving", "halving": {"eta": 2},
                       "coarse": {"builder": "binned"}, "fine": {"bins": [256, 1024]}}}
    accepted = [{"map_id": "x", "scene_path": "s"},
                {"map_id": "x", "scene_path": "s", "preset": "paper", "config": cfg}]
    refused = [{"map_id": "x"},  # neither archive nor scene_path: 400
               {"map_id": "x", "scene_path": None},
               {"map_id": "", "scene_path": "s"},
               {"map_id": "x", "scene_path": "s", "extra": 1},  # 422
               {"map_id": "x", "scene_path": "s", "preset": "best"},
               {"map_id": "x", "scene_path": "s\x00"},
               {"map_id": "x", "scene_path": "s", "config": {"nope": 1}},
               {"map_id": "x", "scene_path": "s", "config": {"localize": 5}},
               {"map_id": "x", "scene_path": "s", "config": {"pose": {"nope": 1}}},
               {"map_id": "x", "scene_path": "s", "config": {"localize": {"min_probability": 0.3}}},
               {"map_id": "x", "scene_path": "s", "config": {"localize": {"min_probability": 1}}},
               {"map_id": "x", "scene_path": "s", "config": {"matcher": {"search": None}}},
               {"map_id": "x", "scene_path": "s", "config": {"matcher": {"halving": {"eta": 1}}}},
               {"map_id": "x", "scene_path": "s",
                "config": {"matcher": {"coarse": {"builder": None}}}},
               {"map_id": "x", "scene_path": "s",
                "config": {"matcher": {"fine": {"bins": [256, 100_000]}}}},
               {"map_id": "x", "scene_path": "s",
                "config": {"matcher": {"fine": {"bins": 256}}}}]
    assert [_valid(js, b) for b in accepted] == [True] * len(accepted)
    assert [_valid(js, b) for b in refused] == [False] * len(refused)
    assert _valid(mp, {"map_id": "x", "archive": "...", "config": cfg})
    assert _valid(mp, {"map_id": "x", "scene_path": "s"})
    assert not _valid(mp, {"map_id": "x", "archive": "...", "scene_path": "s"})  # exactly one
    assert not _valid(mp, {"map_id": "x"})
    assert not _valid(mp, {"map_id": "x", "scene_path": "s", "other": "1"})
    encoding = _operation(doc, "post", "/maps")["requestBody"]["content"][
        "multipart/form-data"]["encoding"]
    assert encoding["config"]["contentType"] == "application/json"
    assert "application/gzip" in encoding["archive"]["contentType"]


def test_job_id_pattern_and_links(doc: dict[str, Any]) -> None:
    schema = _param(doc, "get", "/jobs/{job_id}", "job_id")
    assert _valid(schema, "0123456789abcdef" * 2)
    assert not any(_valid(schema, j) for j in ("0123", "0123456789ABCDEF" * 2, "x" * 32))
    op_ids = {op["operationId"] for item in doc["paths"].values()
              for m, op in item.items() if m in HTTP_METHODS}
    links = [link for item in doc["paths"].values() for m, op in item.items()
             if m in HTTP_METHODS for r in op["responses"].values()
             for link in r.get("links", {}).values()]
    assert links
    assert all(link["operationId"] in op_ids for link in links)
    job_link = _operation(doc, "post", "/maps")["responses"]["202"]["links"]["GetJob"]
    assert job_link["parameters"] == {"job_id": "$response.body#/id"}


@pytest.mark.anyio
async def test_job_ids_outside_the_pattern_are_404(models: Path) -> None:
    """The pattern is the form of the ids POST /maps issues; any other id is no job (404)."""
    async with serve(models) as (_, c):
        for job_id in ("not-a-job", "0" * 32, "0" * 33):
            assert_error(await c.get(f"/jobs/{job_id}", headers=ADMIN), 404, "job_not_found")


@pytest.mark.anyio
async def test_empty_optional_form_fields_are_the_defaults(models: Path, demo: Demo) -> None:
    """The schema has no null for map_id/width/height: an empty part is "not given"."""
    q = demo.queries[0]
    async with serve(models) as (_, c):
        r = await c.post("/localize", files=image_file(q.data),
                         data=q.form(map_id="", width="", height=""))
    assert r.status_code == 200, r.text
    assert r.json()["map_id"] == "demo"


def test_every_error_code_the_sources_emit_is_declared() -> None:
    """The OpenAPI enum of error codes (app.errors.ERROR_CODES) lists every code a ScanlocError
    class carries, every code= the app passes, and every HTTP status mapping."""
    import re

    from app import errors as app_errors
    from core import errors as core_errors

    root = Path(__file__).resolve().parents[2]
    emitted = set(app_errors._HTTP_CODES.values()) | {"validation_error", "internal",
                                                       "http_error"}

    def classes(c: type[core_errors.ScanlocError]) -> list[type[core_errors.ScanlocError]]:
        out = [c]
        for sub in c.__subclasses__():
            out += classes(sub)
        return out

    emitted |= {c.code for c in classes(core_errors.ScanlocError)}
    for path in [*(root / "app").rglob("*.py"), *(root / "core").rglob("*.py")]:
        emitted |= set(re.findall(r'\bcode="([a-z_]+)"', path.read_text()))
    assert emitted - set(app_errors.ERROR_CODES) == set()
    schema = app_errors.ErrorInfo.model_json_schema()["properties"]["code"]
    assert schema["enum"] == sorted(app_errors.ERROR_CODES)


def test_operation_ids_are_the_handlers_names() -> None:
    from app.openapi_export import openapi_text

    doc = json.loads(openapi_text())
    ids = sorted(op["operationId"] for path in doc["paths"].values() for op in path.values())
    assert ids == sorted(["localize", "create_map", "list_maps", "get_map", "delete_map",
                          "get_job", "list_jobs", "cancel_job", "healthz", "readyz",
                          "metrics"])
    links = [link["operationId"] for path in doc["paths"].values() for op in path.values()
             for resp in op.get("responses", {}).values()
             for link in resp.get("links", {}).values()]
    assert links
    assert set(links) <= set(ids)  # links name operations that exist


def _example_validator(doc: dict[str, Any], schema: dict[str, Any]) -> Any:
    """A validator of ``schema`` whose $refs resolve against the document's components."""
    return jsonschema_rs.Draft202012Validator(schema | {"components": doc["components"]})


def test_every_request_and_response_has_a_valid_example(doc: dict[str, Any]) -> None:
    """Issue 14 item 6: examples for every request and response, each valid against its
    schema (so generated clients and docs show what the server really sends)."""
    missing, invalid = [], []
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            for media, content in op.get("requestBody", {}).get("content", {}).items():
                where = f"{method.upper()} {path} request {media}"
                if "example" not in content:
                    missing.append(where)
                    continue
                # an upload (format: binary) is named by a placeholder string
                if not _example_validator(doc, content["schema"]).is_valid(content["example"]):
                    invalid.append(where)
            for code, resp in op["responses"].items():
                for media, content in resp.get("content", {}).items():
                    where = f"{method.upper()} {path} {code} {media}"
                    if "example" not in content:
                        missing.append(where)
                    elif "schema" in content and content["schema"] and not _example_validator(
                            doc, content["schema"]).is_valid(content["example"]):
                        invalid.append(where)
    assert missing == []
    assert invalid == []


def test_localize_example_is_the_servers_own_shape(doc: dict[str, Any]) -> None:
    example = doc["paths"]["/localize"]["post"]["responses"]["200"]["content"][
        "application/json"]["example"]
    LocalizeResponse.model_validate(example)  # every field the server sends, and no other
    assert set(example) == set(LocalizeResponse.model_fields)


def test_retry_after_is_declared_on_the_overload_503(doc: dict[str, Any]) -> None:
    resp = doc["paths"]["/localize"]["post"]["responses"]["503"]
    assert resp["headers"]["Retry-After"]["schema"]["type"] == "integer"
    assert resp["content"]["application/json"]["example"]["error"]["code"] == "overloaded"


def test_example_error_codes_are_declared_codes(doc: dict[str, Any]) -> None:
    for ops in doc["paths"].values():
        for op in ops.values():
            for code, resp in op["responses"].items():
                ex = resp.get("content", {}).get("application/json", {}).get("example")
                if int(code) >= 400 and ex is not None:
                    assert ex["error"]["code"] in ERROR_CODES, (code, ex)


def test_the_examples_pose_quaternions_are_its_matrix(doc: dict[str, Any]) -> None:
    """Issue 30 item 5: the 200 example's quaternion encoded R^T and contradicted its own
    matrix. Each quaternion, the ARKit matrix and the position agree with the rotation."""
    from core.geometry import matrix_from_quat_wxyz

    ex = doc["paths"]["/localize"]["post"]["responses"]["200"]["content"][
        "application/json"]["example"]
    R = np.array(ex["cam_from_world"]["rotation"])
    t = np.array(ex["cam_from_world"]["translation"])
    np.testing.assert_allclose(matrix_from_quat_wxyz(np.array(
        ex["cam_from_world"]["quaternion_wxyz"])), R, atol=1e-9)
    x, y, z, w = ex["world_from_cam"]["quaternion_xyzw"]
    np.testing.assert_allclose(matrix_from_quat_wxyz(np.array([w, x, y, z])), R.T, atol=1e-9)
    np.testing.assert_allclose(ex["world_from_cam"]["position"], -R.T @ t, atol=1e-9)
    np.testing.assert_allclose(ex["camera_center"], -R.T @ t, atol=1e-9)
    arkit = np.array(ex["arkit_world_from_camera"])
    np.testing.assert_allclose(arkit[:3, 3], -R.T @ t, atol=1e-9)
    np.testing.assert_allclose(arkit[:3, :3] @ np.diag([1.0, -1.0, -1.0]), R.T, atol=1e-9)
