"""Images that are NOT of a map's scene, for the out-of-map benchmark (bench_outofmap.py).

Every source is a generator ``generate(n, seed)`` of ``n`` samples ``(name, image, camera)``:
``image`` (H, W, 3) BGR uint8 and ``camera`` a core.geometry.Camera (pinhole, pixels) whose
width and height are the image's. The same (n, seed) gives the same images; names are unique
within a source. ``SOURCES`` is the registry, by name:

- ``synthetic``: views of core.datasets.synthetic rooms with seeds >= 1000 (demo maps use small
  seeds),
  the demo room's geometry with other textures. Plain renders, 640x480, f = 525 px.
- ``sklearn``: scikit-learn's two sample photos (china.jpg, flower.jpg) warped into many images
  by a random rotation, scale, crop and flip and core.datasets.realistic.photometric changes. The
  synthetic rooms' textures are crops of the same two photos, so against a synthetic map this
  is a hard case (real texture of the map, wrong geometry).
- ``7scenes``: colour frames of 7-Scenes redkitchen (../shared/data/7scenes-redkitchen),
  available only when that directory exists; exclude it for a 7-Scenes map. Intrinsics
  fx = fy = 525, cx = 320, cy = 240 px: the dataset README's colour figures (585 / 320 / 240 is
  the depth camera's K).
- ``procedural``: non-photographs: value noise, gradients, checkerboards, text, random shapes.
"""

from __future__ import annotations

import math
import string
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.config import merge_config
from core.datasets.realistic import DEFAULT_CONFIG as REALISTIC_CONFIG
from core.datasets.realistic import photometric
from core.datasets.synthetic import DEFAULT_CONFIG as ROOM_CONFIG
from core.datasets.synthetic import _sample_photos, make_cameras, make_world, render
from core.geometry import Camera

Sample = tuple[str, np.ndarray, Camera]  # name, (H, W, 3) BGR uint8, intrinsics (px)

SEVEN_SCENES_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen"
ROOM_SEED_BASE = 1000  # synthetic room seeds are ROOM_SEED_BASE + 1000 * seed + room index
VIEWS_PER_ROOM = 5  # synthetic views per room (on the room's camera loop)
SIZE = (640, 480)  # width, height px of the generated images (sklearn: or portrait)


def pinhole(width: int, height: int, hfov_deg: float) -> Camera:
    """Camera of a ``width`` x ``height`` px image with horizontal field of view ``hfov_deg``
    degrees, square pixels, principal point at the image centre."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return Camera(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


def _check(n: int, seed: int) -> None:
    if n < 0 or seed < 0:
        raise ValueError(f"n and seed must be >= 0, got n={n}, seed={seed}")


def synthetic_rooms(n: int, seed: int = 0) -> Iterator[Sample]:
    """``n`` views (640x480, f = 525 px) of core.datasets.synthetic rooms seeded
    ``ROOM_SEED_BASE + 1000 * seed + r``, ``VIEWS_PER_ROOM`` views of room r on its loop."""
    _check(n, seed)
    w, h = SIZE
    cfg = merge_config(ROOM_CONFIG, {"n_train": VIEWS_PER_ROOM, "n_query": 0}, "synthetic")
    cam = Camera(525.0, 525.0, (w - 1) / 2, (h - 1) / 2, w, h)
    done, room = 0, 0
    while done < n:
        room_seed = ROOM_SEED_BASE + 1000 * seed + room
        world = make_world(room_seed, cfg)
        poses, _ = make_cameras(world, cam, cfg, room_seed)
        for v, pose in enumerate(poses[: n - done]):
            rgb, _, _ = render(world, cam, pose)
            yield f"synthetic/room{room_seed}/view{v}", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), cam
            done += 1
        room += 1


def _warp_photo(photo: np.ndarray, rng: np.random.Generator, out_w: int, out_h: int
                ) -> np.ndarray:
    """A rotated (+-20 deg), scaled (1 to 2x the least zoom that fits) crop of ``photo``
    (H, W, 3), sampled to (out_h, out_w, 3), wholly inside the photo (no border)."""
    ph, pw = photo.shape[:2]
    theta = math.radians(rng.uniform(-20, 20))
    c, s = abs(math.cos(theta)), abs(math.sin(theta))
    # output px per photo px, so the rotated output rectangle fits in the photo (1 px margin)
    zoom_min = max((out_w * c + out_h * s) / (pw - 2), (out_w * s + out_h * c) / (ph - 2))
    zoom = zoom_min * rng.uniform(1.0, 2.0)
    half_w = (out_w * c + out_h * s) / zoom / 2  # half extent of the crop's bounding box, px
    half_h = (out_w * s + out_h * c) / zoom / 2
    cx = rng.uniform(half_w + 1, pw - 1 - half_w)
    cy = rng.uniform(half_h + 1, ph - 1 - half_h)
    A = cv2.getRotationMatrix2D((cx, cy), math.degrees(theta), zoom)  # photo -> output px
    A[:, 2] += [(out_w - 1) / 2 - cx, (out_h - 1) / 2 - cy]
    out = cv2.warpAffine(photo, A, (out_w, out_h), flags=cv2.INTER_AREA if zoom < 1
                         else cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out[:, ::-1].copy() if rng.random() < 0.5 else out


def sklearn_photos(n: int, seed: int = 0) -> Iterator[Sample]:
    """``n`` images made from china.jpg / flower.jpg (alternating): 640x480 or (one in four)
    480x640, a random warp (``_warp_photo``), core.datasets.realistic.photometric with its default
    query settings; horizontal field of view 45-75 degrees."""
    _check(n, seed)
    photos = _sample_photos()  # RGB, the files load_sample_images reads (without PIL)
    rng = np.random.default_rng([seed, 2])
    for i in range(n):
        which = i % len(photos)
        w, h = SIZE if rng.random() < 0.75 else SIZE[::-1]
        rgb = photometric(_warp_photo(photos[which], rng, w, h), rng, REALISTIC_CONFIG)
        name = ("china", "flower")[which] if which < 2 else str(which)
        cam = pinhole(w, h, rng.uniform(45, 75))
        yield f"sklearn/{name}/{i:04d}", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), cam


def seven_scenes_frames(root: Path) -> list[Path]:
    """The colour frames ``frame-NNNNNN.color.*`` of a 7-Scenes sequence directory, sorted."""
    return sorted(root.glob("frame-*.color.*"))


def seven_scenes(n: int, seed: int = 0, root: Path | None = None) -> Iterator[Sample]:
    """``n`` colour frames of 7-Scenes redkitchen, drawn without replacement (sorted), with
    fx = fy = 525, cx = 320, cy = 240 px. Raises FileNotFoundError when absent."""
    _check(n, seed)
    root = SEVEN_SCENES_DIR if root is None else root
    frames = seven_scenes_frames(root)
    if not frames:
        raise FileNotFoundError(f"no 7-Scenes colour frames in {root}")
    rng = np.random.default_rng([seed, 3])
    pick = np.sort(rng.choice(len(frames), size=min(n, len(frames)), replace=False))
    for k in pick:
        img = cv2.imread(str(frames[k]), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"cannot decode {frames[k]}")
        h, w = img.shape[:2]
        # 525 / 320 / 240 at 640x480, scaled if a frame had another size
        s = w / 640.0
        yield (f"7scenes/{frames[k].name.split('.')[0]}", img,
               Camera(525.0 * s, 525.0 * s, 320.0 * s, 240.0 * (h / 480.0), w, h))


def _noise(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Multi-scale colour value noise, float32 (h, w, 3) around 128."""
    out = np.zeros((h, w, 3), np.float32)
    for cell in rng.choice([2, 4, 8, 16, 32, 64], size=3, replace=False):
        small = rng.normal(0, 1, (h // cell + 2, w // cell + 2, 3)).astype(np.float32)
        out += rng.uniform(10, 40) * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return 128 + out


def _gradient(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A linear or radial two-colour gradient, float32 (h, w, 3)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    if rng.random() < 0.5:
        a = rng.uniform(0, 2 * np.pi)
        t = x * math.cos(a) + y * math.sin(a)
    else:
        t = np.hypot(x - rng.uniform(0, w), y - rng.uniform(0, h))
    t = (t - t.min()) / max(float(np.ptp(t)), 1e-6)
    c0, c1 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    return (c0 + t[..., None] * (c1 - c0)).astype(np.float32)


def _checkerboard(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A rotated checkerboard of random cell size (8-80 px) and colours, float32 (h, w, 3)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    a, cell = rng.uniform(0, np.pi / 2), rng.uniform(8, 80)
    u = (x * math.cos(a) + y * math.sin(a)) / cell
    v = (-x * math.sin(a) + y * math.cos(a)) / cell
    odd = ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)[..., None]
    c0, c1 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    return (c0 + odd * (c1 - c0)).astype(np.float32)


def _text(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Random lines of random characters in Hershey fonts on a flat background, float32."""
    img = np.full((h, w, 3), rng.integers(0, 256, 3), np.uint8)  # putText draws on uint8
    chars = string.ascii_letters + string.digits + "+-=/#%&"
    for _ in range(int(rng.integers(8, 25))):
        txt = "".join(rng.choice(list(chars), size=int(rng.integers(3, 16))))
        org = (int(rng.integers(-50, w)), int(rng.integers(10, h + 20)))
        colour = tuple(float(v) for v in rng.uniform(0, 255, 3))
        cv2.putText(img, txt, org, int(rng.choice([0, 1, 2, 3, 4, 6, 7])),
                    rng.uniform(0.5, 3.0), colour, int(rng.integers(1, 5)), cv2.LINE_AA)
    return img.astype(np.float32)


def _shapes(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Random filled circles, rectangles and lines over value noise, float32 (h, w, 3)."""
    img = _noise(rng, w, h)
    for _ in range(int(rng.integers(100, 400))):
        colour = tuple(float(v) for v in rng.uniform(0, 255, 3))
        p = (int(rng.integers(w)), int(rng.integers(h)))
        r = int(rng.integers(3, 40))
        kind = int(rng.integers(3))
        if kind == 0:
            cv2.circle(img, p, r, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, p, (p[0] + r, p[1] + int(rng.integers(3, 40))), colour, -1)
        else:
            q = (p[0] + int(rng.integers(-80, 81)), p[1] + int(rng.integers(-80, 81)))
            cv2.line(img, p, q, colour, int(rng.integers(1, 6)), cv2.LINE_AA)
    return img


PATTERNS: dict[str, Callable[[np.random.Generator, int, int], np.ndarray]] = {
    "noise": _noise, "gradient": _gradient, "checkerboard": _checkerboard, "text": _text,
    "shapes": _shapes,
}


def procedural(n: int, seed: int = 0) -> Iterator[Sample]:
    """``n`` 640x480 non-photographs cycling through ``PATTERNS``, each with light sensor noise
    (sd 2 grey levels); horizontal field of view 45-75 degrees."""
    _check(n, seed)
    rng = np.random.default_rng([seed, 4])
    kinds = list(PATTERNS)
    w, h = SIZE
    for i in range(n):
        kind = kinds[i % len(kinds)]
        img = PATTERNS[kind](rng, w, h) + rng.normal(0, 2, (h, w, 3)).astype(np.float32)
        yield (f"procedural/{kind}/{i:04d}", np.clip(img, 0, 255).astype(np.uint8),
               pinhole(w, h, rng.uniform(45, 75)))


@dataclass(frozen=True)
class Source:
    """A registry entry: ``generate(n, seed)`` yields samples; ``available()`` says whether
    it can run here (data present)."""

    description: str
    generate: Callable[[int, int], Iterator[Sample]]
    available: Callable[[], bool] = lambda: True


SOURCES: dict[str, Source] = {
    "synthetic": Source("core.datasets.synthetic rooms, seeds >= 1000", synthetic_rooms),
    "sklearn": Source("scikit-learn sample photos, warped and re-exposed", sklearn_photos),
    "7scenes": Source("7-Scenes redkitchen colour frames", seven_scenes,
                      lambda: bool(seven_scenes_frames(SEVEN_SCENES_DIR))),
    "procedural": Source("noise, gradients, checkerboards, text, shapes", procedural),
}
