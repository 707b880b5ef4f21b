"""Small E57 files for the E57 importer tests: one scan (pye57's writer) and images in
/images2D (libE57 nodes through pye57.libe57, as scanners write them): pinhole images with
poses, and optionally spherical, visual-reference-only and pose-less entries."""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from core.geometry import Camera, Pose, quat_wxyz_from_matrix

PIXEL_M = 5e-6  # pixel width written to pinholeRepresentation, metres
# the scan's pose (file_from_scan): 30 deg about z, then a shift: the scan's own coordinates
# differ from the file frame's, as for a scanner station
SCAN_R = np.array([[np.cos(0.5236), -np.sin(0.5236), 0.0], [np.sin(0.5236), np.cos(0.5236), 0.0],
                   [0.0, 0.0, 1.0]])
SCAN_T = np.array([1.0, -2.0, 0.5])


def e57_image_pose(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """The E57 pose (quaternion w, x, y, z; translation m) of a camera at cam_from_world
    ``pose`` (OpenCV axes), written out here rather than taken from the importer: the E57
    camera's axes are OpenCV's with y and z negated (x right, y up, looking along -z), and
    the pose maps them into the file frame, so its rotation is R^T diag(1, -1, -1)."""
    return quat_wxyz_from_matrix(pose.R.T @ np.diag([1.0, -1.0, -1.0])), pose.center


@dataclass(frozen=True)
class FakeImage:
    """A pinhole image to embed: ``data`` JPEG/PNG bytes (``fmt`` "jpg" / "png") of a
    ``camera`` at ``pose`` (cam_from_world); ``pose=None`` writes no pose node."""

    name: str
    data: bytes
    fmt: str
    camera: Camera
    pose: Pose | None


def encode(bgr: np.ndarray, fmt: str) -> bytes:
    ok, buf = cv2.imencode(f".{fmt}", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpg"
                           else [])
    assert ok
    return buf.tobytes()


def _floats(imf: Any, node: Any, values: dict[str, float]) -> None:
    from pye57 import libe57

    for k, v in values.items():
        node.set(k, libe57.FloatNode(imf, float(v)))


def _pose_node(imf: Any, q: np.ndarray, t: np.ndarray) -> Any:
    from pye57 import libe57

    pose, rot, tr = (libe57.StructureNode(imf) for _ in range(3))
    _floats(imf, rot, dict(zip("wxyz", q, strict=True)))
    _floats(imf, tr, dict(zip("xyz", t, strict=True)))
    pose.set("rotation", rot)
    pose.set("translation", tr)
    return pose


def _append_image(e57: Any, name: str, rep_name: str, rep_values: dict[str, float],
                  ints: dict[str, int], data: bytes, fmt: str,
                  pose: tuple[np.ndarray, np.ndarray] | None) -> None:
    """One Image2D: the blob is attached to the tree before its bytes are written (libE57)."""
    from pye57 import libe57

    imf = e57.image_file
    node = libe57.StructureNode(imf)
    node.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
    node.set("name", libe57.StringNode(imf, name))
    if pose is not None:
        node.set("pose", _pose_node(imf, *pose))
    rep = libe57.StructureNode(imf)
    blob = libe57.BlobNode(imf, len(data))
    rep.set("jpegImage" if fmt == "jpg" else "pngImage", blob)
    for k, v in ints.items():
        rep.set(k, libe57.IntegerNode(imf, int(v)))
    _floats(imf, rep, rep_values)
    node.set(rep_name, rep)
    e57.root["images2D"].append(node)
    blob.write(bytearray(data), 0, len(data))


def write_e57(path: Path, xyz: np.ndarray, rgb: np.ndarray | None,
              images: list[FakeImage], spherical: int = 0, visual: int = 0,
              intensity: np.ndarray | None = None) -> Path:
    """An E57 of one scan (world points ``xyz`` (N, 3) m stored in the scan's own frame
    with pose SCAN_R, SCAN_T; colour ``rgb`` (N, 3) uint8 and/or ``intensity`` (N,)) and
    ``images``, then ``spherical`` spherical and ``visual`` visual-reference-only images."""
    import pye57

    e57 = pye57.E57(str(path), mode="w")
    local = (xyz - SCAN_T) @ SCAN_R  # SCAN_R^T (x - t), row-wise
    data: dict[str, np.ndarray] = {k: local[:, i].astype(np.float64)
                                   for i, k in enumerate(("cartesianX", "cartesianY",
                                                          "cartesianZ"))}
    if rgb is not None:
        for i, k in enumerate(("colorRed", "colorGreen", "colorBlue")):
            data[k] = np.ascontiguousarray(rgb[:, i], np.uint8)
    if intensity is not None:
        data["intensity"] = intensity.astype(np.float32)
    e57.write_scan_raw(data, name="scan0", rotation=quat_wxyz_from_matrix(SCAN_R),
                       translation=SCAN_T)
    for im in images:
        c = im.camera
        ph = PIXEL_M * c.fx / c.fy
        _append_image(e57, im.name, "pinholeRepresentation",
                      {"focalLength": c.fx * PIXEL_M, "pixelWidth": PIXEL_M, "pixelHeight": ph,
                       "principalPointX": c.cx, "principalPointY": c.cy},
                      {"imageWidth": c.width, "imageHeight": c.height}, im.data, im.fmt,
                      None if im.pose is None else e57_image_pose(im.pose))
    pano = encode(np.full((32, 64, 3), 128, np.uint8), "png")
    for i in range(spherical):
        _append_image(e57, f"pano{i}", "sphericalRepresentation",
                      {"pixelWidth": 2 * np.pi / 64, "pixelHeight": np.pi / 32},
                      {"imageWidth": 64, "imageHeight": 32}, pano, "png",
                      (np.array([1.0, 0, 0, 0]), np.zeros(3)))
    for i in range(visual):
        _append_image(e57, f"preview{i}", "visualReferenceRepresentation", {},
                      {"imageWidth": 64, "imageHeight": 32}, pano, "png", None)
    e57.close()
    return path
