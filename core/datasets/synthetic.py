"""Synthetic scene generator: a textured box room with box occluders, rendered exactly.

World frame: metres, z up, room corner at the origin, room = [0, L] x [0, W] x [0, H].
Every surface is a textured rectangle (floor, ceiling, 4 walls, 5 faces per occluder box;
a bottom face only if the box floats). Textures mix crops of the two real photographs
bundled with scikit-learn (china.jpg, flower.jpg; read from the package directory, no
download) tiled, flipped, rescaled and colour-shifted per face, with procedural multi-scale
noise and random shapes, so every face has SIFT texture and no two faces look alike.

Images are rendered by per-pixel ray casting against all rectangles at once (nearest
positive hit wins, so occlusion is exact) with bilinear texture sampling. The cloud is a
grid of points at ``point_spacing`` on every surface (minus surface hidden inside a box),
coloured from the same textures, so image and cloud colours agree.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from core.config import merge_config
from core.errors import InvalidInputError
from core.geometry import Camera, Pose
from core.io.scenes import PointCloud, image_record, write_scene

DEFAULT_CONFIG: dict[str, Any] = {
    "room_size": [4.0, 3.0, 2.5],  # L (x), W (y), H (z), metres
    "point_spacing": 0.01,  # cloud grid step on every surface, metres
    "texture_resolution": 200.0,  # texels per metre
    "image_size": [640, 480],  # width, height, pixels
    "focal": 525.0,  # fx = fy, pixels; principal point at the image centre
    "n_train": 48,  # train cameras on a closed trajectory around the room centre
    "n_query": 10,  # query cameras 10-30 cm from the nearest train camera
    "query_offset": [0.10, 0.30],  # metres, distance range to the nearest train camera
    "camera_height": [1.1, 1.7],  # metres
    "wall_margin": 0.5,  # metres between the camera loop and the walls
    "occluders": [  # axis-aligned boxes inside the camera loop: min / max corners, metres
        {"min": [0.95, 1.20, 0.0], "max": [1.45, 1.80, 0.9]},
        {"min": [2.30, 1.70, 0.0], "max": [2.90, 2.10, 1.3]},
        {"min": [2.20, 0.85, 0.0], "max": [2.80, 1.25, 0.6]},
    ],
    "seed": None,  # overrides make_demo_scene's seed argument when not None
}

_MIN_VIEW_DEPTH = 1.3  # m: re-draw a camera whose median rendered depth is closer


@dataclass(frozen=True)
class Face:
    """Textured rectangle ``origin + a * u + b * v``, 0 <= a <= size[0], 0 <= b <= size[1] m.

    ``texture`` (rows along v, cols along u) RGB uint8 at ``res`` texels per metre;
    ``box`` is the occluder index the face belongs to, -1 for the room.
    """

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    size: tuple[float, float]
    texture: np.ndarray
    res: float
    box: int

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u, self.v)


@dataclass(frozen=True)
class World:
    """The room's faces and occluder boxes ((B, 2, 3) min / max corners, metres)."""

    faces: tuple[Face, ...]
    boxes: np.ndarray
    room: np.ndarray  # (3,) L, W, H metres


def _sample_photos() -> list[np.ndarray]:
    """scikit-learn's bundled china.jpg and flower.jpg as RGB uint8 (found, not imported)."""
    spec = importlib.util.find_spec("sklearn")
    if spec is None or not spec.submodule_search_locations:
        raise InvalidInputError("scikit-learn is required for the synthetic textures")
    folder = Path(next(iter(spec.submodule_search_locations))) / "datasets" / "images"
    out = []
    for name in ("china.jpg", "flower.jpg"):
        img = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        if img is None:
            raise InvalidInputError(f"scikit-learn sample image missing: {folder / name}")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return out


def _texture(rng: np.random.Generator, photos: list[np.ndarray], h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 RGB: a transformed photo crop mixed with noise and random shapes."""
    photo = photos[int(rng.integers(len(photos)))]
    scale = rng.uniform(0.3, 0.7)
    photo = cv2.resize(photo, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    if rng.random() < 0.5:
        photo = np.ascontiguousarray(photo.transpose(1, 0, 2))
    tile = np.concatenate([photo, photo[::-1]], 0)  # mirror-tile so the crop never runs out
    tile = np.concatenate([tile, tile[:, ::-1]], 1)
    reps = (h // tile.shape[0] + 2, w // tile.shape[1] + 2, 1)
    tile = np.tile(tile, reps)
    y0, x0 = int(rng.integers(tile.shape[0] - h)), int(rng.integers(tile.shape[1] - w))
    img: np.ndarray = tile[y0:y0 + h, x0:x0 + w].astype(np.float32)
    mix = rng.dirichlet(np.ones(3) * 0.7, size=3).astype(np.float32)  # colour remix per face
    gain = rng.uniform(0.7, 1.2, 3).astype(np.float32)
    img = img @ (0.5 * np.eye(3, dtype=np.float32) + 0.5 * mix.T) * gain
    noise = np.zeros((h, w, 3), np.float32)
    for cell in (3, 9, 27):  # multi-scale value noise, texels per cell
        small = rng.normal(0, 1, (h // cell + 2, w // cell + 2, 3)).astype(np.float32)
        noise += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img = 0.65 * img + 0.35 * (128 + 30 * noise)
    for _ in range(int(h * w / 700)):  # shapes: corners and blobs for SIFT
        c = tuple(int(x) for x in rng.integers(0, 256, 3))
        p = (int(rng.integers(w)), int(rng.integers(h)))
        r = int(rng.integers(2, 14))
        kind = rng.integers(3)
        if kind == 0:
            cv2.circle(img, p, r, c, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, p, (p[0] + r, p[1] + int(rng.integers(2, 14))), c, -1)
        else:
            q = (p[0] + int(rng.integers(-25, 26)), p[1] + int(rng.integers(-25, 26)))
            cv2.line(img, p, q, c, int(rng.integers(1, 4)), cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)  # pre-filter: little aliasing at 1 px / texel
    return np.clip(img, 0, 255).astype(np.uint8)


Rect = tuple[np.ndarray, np.ndarray, np.ndarray]


def _rect_faces(lo: np.ndarray, hi: np.ndarray, bottom: bool) -> list[Rect]:
    """(origin, u, v) of an axis-aligned box's faces (all but the bottom unless asked)."""
    ex, ey, ez = np.eye(3)
    d = hi - lo
    out: list[Rect] = [(lo, ex * d[0], ey * d[1])] if bottom else []  # z = lo
    out += [(lo + ez * d[2], ex * d[0], ey * d[1]),  # top
            (lo, ex * d[0], ez * d[2]), (lo + ey * d[1], ex * d[0], ez * d[2]),  # y walls
            (lo, ey * d[1], ez * d[2]), (lo + ex * d[0], ey * d[1], ez * d[2])]  # x walls
    return out


def make_world(seed: int, config: Mapping[str, Any]) -> World:
    """Faces and textures of the room described by a merged ``config``."""
    rng = np.random.default_rng([seed, 1])
    photos = _sample_photos()
    room = np.asarray(config["room_size"], float)
    boxes = np.array([[b["min"], b["max"]] for b in config["occluders"]], float).reshape(-1, 2, 3)
    res = float(config["texture_resolution"])
    rects = [(r, -1) for r in _rect_faces(np.zeros(3), room, bottom=True)]
    for i, (lo, hi) in enumerate(boxes):
        rects += [(r, i) for r in _rect_faces(lo, hi, bottom=lo[2] > 1e-9)]
    faces = []
    for (o, du, dv), box in rects:
        lu, lv = float(np.linalg.norm(du)), float(np.linalg.norm(dv))
        tex = _texture(rng, photos, int(np.ceil(lv * res)) + 2, int(np.ceil(lu * res)) + 2)
        faces.append(Face(o.copy(), du / lu, dv / lv, (lu, lv), tex, res, box))
    return World(tuple(faces), boxes, room)


def _sample(tex: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup at texel coordinates (M,) -> (M, 3) uint8 (pads for cv2)."""
    m = len(col)
    k = 1024
    n = -(-m // k) * k
    cx, cy = np.zeros(n, np.float32), np.zeros(n, np.float32)
    cx[:m], cy[:m] = col, row
    out = cv2.remap(tex, cx.reshape(-1, k), cy.reshape(-1, k), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:m]


def _candidate_faces(world: World, pose: Pose) -> np.ndarray:
    """Indices of faces that can be a nearest hit: not wholly behind the camera and, for
    occluder boxes, facing the camera (a ray from outside meets a front face first)."""
    C = pose.center
    keep = []
    for i, f in enumerate(world.faces):
        du, dv = f.u * f.size[0], f.v * f.size[1]
        corners = f.origin + np.array([[0, 0], [1, 0], [0, 1], [1, 1]]) @ np.stack([du, dv])
        if (pose.transform(corners)[:, 2]).max() <= 1e-4:
            continue
        if f.box >= 0:
            mid = f.origin + (du + dv) / 2
            outward = f.normal * np.sign(f.normal @ (mid - world.boxes[f.box].mean(0)))
            if outward @ (C - mid) <= 0:
                continue
        keep.append(i)
    return np.array(keep, int)


def render(world: World, camera: Camera, pose: Pose
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast one view: RGB (H, W, 3) uint8, depth z (H, W) float32 m, face index (H, W).

    Nearest positive hit over all faces wins (exact z-buffer); face index -1 = no hit.
    """
    w, h = camera.width, camera.height
    xs = ((np.arange(w) - camera.cx) / camera.fx).astype(np.float32)  # ray = (x, y, 1) in camera
    ys = ((np.arange(h) - camera.cy) / camera.fy).astype(np.float32)
    C = pose.center
    cand = _candidate_faces(world, pose)
    faces = [world.faces[i] for i in cand]
    O = np.array([f.origin for f in faces])
    U = np.array([f.u for f in faces])
    V = np.array([f.v for f in faces])
    N = np.cross(U, V)
    size = np.array([f.size for f in faces], np.float32)

    def ray_dot(vecs: np.ndarray) -> np.ndarray:
        """(H * W, F) dot products of every pixel's world ray with world vectors (F, 3)."""
        A = (pose.R @ vecs.T).astype(np.float32)  # vectors in camera axes, (3, F)
        out = ys[:, None, None] * A[1] + A[2]
        return (xs[None, :, None] * A[0] + out).reshape(h * w, -1)  # no BLAS on big arrays

    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((O - C) * N).sum(1).astype(np.float32) / ray_dot(N)
    a = ((C - O) * U).sum(1).astype(np.float32) + t * ray_dot(U)
    b = ((C - O) * V).sum(1).astype(np.float32) + t * ray_dot(V)
    eps = np.float32(1e-4)
    ok = (t > 1e-4) & (a >= -eps) & (a <= size[:, 0] + eps) & (b >= -eps) & (b <= size[:, 1] + eps)
    t = np.where(ok, t, np.float32(np.inf))
    local = np.argmin(t, 1)
    depth = t[np.arange(h * w), local]
    face = np.where(np.isfinite(depth), cand[local], -1)
    rgb = np.full((h * w, 3), 127, np.uint8)
    for j, f in enumerate(faces):
        sel = np.nonzero(face == cand[j])[0]
        if len(sel):
            rgb[sel] = _sample(f.texture, a[sel, j] * f.res - 0.5, b[sel, j] * f.res - 0.5)
    return rgb.reshape(h, w, 3), depth.reshape(h, w), face.reshape(h, w)


def _inside_boxes(p: np.ndarray, boxes: np.ndarray, skip: int, eps: float = 1e-6) -> np.ndarray:
    """(N,) True where points lie inside or on a box other than ``skip``."""
    out = np.zeros(len(p), bool)
    for i, (lo, hi) in enumerate(boxes):
        if i != skip:
            out |= np.all((p >= lo - eps) & (p <= hi + eps), axis=1)
    return out


def make_cloud(world: World, spacing: float, normal_noise_m: float = 0.0,
               color_offset: np.ndarray | None = None, rng: np.random.Generator | None = None
               ) -> PointCloud:
    """Grid points every ``spacing`` m on all visible surface, coloured from the textures.

    Optionally (core.datasets.realistic): Gaussian noise of sd ``normal_noise_m`` along each face's
    normal (drawn from ``rng``), and colours sampled ``color_offset`` (3,) m away in-plane."""
    xyz, rgb = [], []
    rng = rng if rng is not None else np.random.default_rng(0)
    off = np.zeros(3) if color_offset is None else np.asarray(color_offset, float)
    for f in world.faces:
        na, nb = max(1, int(f.size[0] / spacing)), max(1, int(f.size[1] / spacing))
        ga = (np.arange(na) + 0.5) * (f.size[0] / na)
        gb = (np.arange(nb) + 0.5) * (f.size[1] / nb)
        A, B = (g.ravel() for g in np.meshgrid(ga, gb))
        p = f.origin + A[:, None] * f.u + B[:, None] * f.v
        keep = ~_inside_boxes(p, world.boxes, f.box)
        A, B, p = A[keep] + off @ f.u, B[keep] + off @ f.v, p[keep]
        if normal_noise_m > 0:
            p = p + rng.normal(0, normal_noise_m, (len(p), 1)) * f.normal
        xyz.append(p)
        rgb.append(_sample(f.texture, A * f.res - 0.5, B * f.res - 0.5))
    return PointCloud(np.concatenate(xyz), np.concatenate(rgb))


def look_pose(center: np.ndarray, yaw: float, pitch: float, roll: float) -> Pose:
    """cam_from_world of a camera at ``center`` (m) looking along yaw/pitch (rad, z up)."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    cr, sr = np.cos(roll), np.sin(roll)
    right, down = cr * right + sr * down, -sr * right + cr * down
    R = np.stack([right, down, fwd])
    return Pose(R, -R @ center)


def _clearance(p: np.ndarray, world: World) -> float:
    """Distance (m) from a point to the nearest wall or box surface (negative inside a box)."""
    walls = min(float(np.min(p)), float(np.min(world.room - p)))
    d = walls
    for lo, hi in world.boxes:
        outside = np.maximum(np.maximum(lo - p, p - hi), 0.0)
        dist = float(np.linalg.norm(outside)) if outside.any() else -1.0
        d = min(d, dist)
    return d


def _good_view(world: World, cam: Camera, pose: Pose) -> bool:
    small = Camera(cam.fx / 8, cam.fy / 8, cam.cx / 8, cam.cy / 8, cam.width // 8,
                   cam.height // 8)
    _, depth, _ = render(world, small, pose)
    return bool(np.median(depth) > _MIN_VIEW_DEPTH)


def make_cameras(world: World, cam: Camera, cfg: Mapping[str, Any], seed: int,
                 query_yaw_sd: float = 0.12) -> tuple[list[Pose], list[Pose]]:
    """Train poses on a loop around the room centre (half looking out, half across the
    room), query poses offset ``query_offset`` from a train camera, their view direction
    jittered by ``query_yaw_sd`` rad. Raises InvalidInputError if the occluders leave no
    room for the trajectory."""
    rng = np.random.default_rng([seed, 2])
    room = world.room
    centre = room / 2
    n_train, n_query = int(cfg["n_train"]), int(cfg["n_query"])
    h_lo, h_hi = (float(x) for x in cfg["camera_height"])
    margin = float(cfg["wall_margin"])
    radii = room[:2] / 2 - margin
    if np.any(radii <= 0.1):
        raise InvalidInputError("wall_margin leaves no room for the camera loop")
    phase = rng.uniform(0, 2 * np.pi)
    trains: list[Pose] = []
    for i in range(n_train):
        for attempt in range(50):
            th = 2 * np.pi * i / n_train + rng.normal(0, 0.02)
            c = np.array([centre[0] + radii[0] * np.cos(th), centre[1] + radii[1] * np.sin(th),
                          h_lo + (h_hi - h_lo) * (0.5 + 0.5 * np.sin(2 * th + phase))])
            c[:2] += rng.normal(0, 0.03, 2)
            # look across the room, sweeping left and right of the centre
            yaw = th + np.pi + 0.9 * np.sin(3 * th + phase) + rng.uniform(-0.3, 0.3)
            pose = look_pose(c, yaw, rng.uniform(-0.4, 0.1), rng.normal(0, 0.05))
            if _clearance(c, world) > 0.25 and (attempt > 40 or _good_view(world, cam, pose)):
                trains.append(pose)
                break
        else:
            raise InvalidInputError(f"no free space for train camera {i}: move the occluders")
    centres = np.array([p.center for p in trains])
    lo_off, hi_off = (float(x) for x in cfg["query_offset"])
    queries: list[Pose] = []
    for j in range(n_query):
        k = int((j + 0.5) * n_train / max(n_query, 1)) % n_train
        for _ in range(500):
            dirn = rng.normal(0, 1, 3) * [1.0, 1.0, 0.3]
            c = centres[k] + dirn / np.linalg.norm(dirn) * rng.uniform(lo_off, hi_off)
            near = float(np.min(np.linalg.norm(centres - c, axis=1)))
            if not (lo_off <= near <= hi_off and _clearance(c, world) > 0.2):
                continue
            fwd = trains[k].R[2]
            yaw = np.arctan2(fwd[1], fwd[0]) + rng.normal(0, query_yaw_sd)
            pitch = np.arcsin(np.clip(fwd[2], -1, 1)) + rng.normal(0, 0.08)
            pose = look_pose(c, yaw, pitch, rng.normal(0, 0.05))
            if _good_view(world, cam, pose):
                queries.append(pose)
                break
        else:
            raise InvalidInputError(f"could not place query camera {j} near the trajectory")
    return trains, queries


def check_config(cfg: Mapping[str, Any]) -> None:
    try:
        room = np.asarray(cfg["room_size"], float)
        boxes = [np.asarray([b["min"], b["max"]], float) for b in cfg["occluders"]]
        w, h = (int(x) for x in cfg["image_size"])
        spacing, res = float(cfg["point_spacing"]), float(cfg["texture_resolution"])
        n_train, n_query = int(cfg["n_train"]), int(cfg["n_query"])
        focal = float(cfg["focal"])
    except (KeyError, TypeError, ValueError) as e:
        raise InvalidInputError(f"synthetic config is malformed: {e}") from e
    if room.shape != (3,) or np.any(room < 1.0):
        raise InvalidInputError("room_size must be three lengths >= 1 m")
    for b in boxes:
        if b.shape != (2, 3) or np.any(b[1] <= b[0]) or np.any(b[0] < 0) or np.any(b[1] > room):
            raise InvalidInputError(f"occluder box {b.tolist()} must be min < max inside the room")
    if w < 16 or h < 16 or focal <= 0 or n_train < 1 or n_query < 0 or not 10 <= res <= 1000:
        raise InvalidInputError("image_size, focal, n_train, n_query or texture_resolution "
                                "out of range")
    area = 2 * (room[0] * room[1] + room[0] * room[2] + room[1] * room[2])
    area += sum(2 * float(np.prod(np.delete(b[1] - b[0], k))) for b in boxes for k in range(3))
    if not spacing > 0 or area / spacing**2 > 5e6:
        raise InvalidInputError(f"point_spacing {spacing} m gives more than 5M points")


def make_demo_scene(dst: Path, seed: int = 0, config: Mapping[str, Any] | None = None) -> None:
    """Write a synthetic scene (cloud.ply, cameras.json, images/*.png) to ``dst``.

    ``config`` overrides DEFAULT_CONFIG keys (unknown keys raise InvalidInputError); a
    non-None ``config["seed"]`` replaces ``seed``. Same seed and config, same bytes.
    """
    cfg = merge_config(DEFAULT_CONFIG, config, "synthetic")
    check_config(cfg)
    if cfg["seed"] is not None:
        seed = int(cfg["seed"])
    dst = Path(dst)
    world = make_world(seed, cfg)
    w, h = (int(x) for x in cfg["image_size"])
    f = float(cfg["focal"])
    cam = Camera(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    trains, queries = make_cameras(world, cam, cfg, seed)
    (dst / "images").mkdir(parents=True, exist_ok=True)
    records: list[dict[str, object]] = []
    for split, poses in (("train", trains), ("query", queries)):
        for i, pose in enumerate(poses):
            name = f"images/{split}_{i:04d}.png"
            rgb, _, _ = render(world, cam, pose)
            if not cv2.imwrite(str(dst / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                raise InvalidInputError(f"cannot write {dst / name}")
            records.append(image_record(name, split, cam, pose))
    write_scene(dst, make_cloud(world, float(cfg["point_spacing"])), records)
