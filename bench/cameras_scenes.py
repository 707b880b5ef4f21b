"""Variant scene dirs of bench_cameras.py, the synthetic renderer of the rendered variants, and
the peer's cached runs on them.

A variant scene (docs/SCENE_FORMAT.md) holds ``images/orig`` (a symlink to the original
scene), the original cloud as a symlink, the transformed queries under ``images/query/`` and
a cameras.json whose training records point into ``images/orig`` and whose query records hold
the intrinsics REPORTED to the localizer as ``K`` (a guess where nothing is reported), the
ground-truth pose (turned with the camera frame by a portrait rotation, as are the named
reference poses), and bench keys: ``true_K`` (the delivered image's real intrinsics),
``reported`` (False: nothing was reported), ``variant`` and ``meta``.

The module is imported as ``cameras_scenes`` (bench scripts run as ``python bench/NAME.py``).
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from bench_peer import run_peer
from cameras_variants import VARIANTS, Query, guess_camera

from core.geometry import Camera, Pose
from core.io.clouds import CLOUD_SUFFIXES
from core.io.scenes import load_image

Renderer = Callable[[int, Camera], np.ndarray]  # (query index, camera) -> BGR image


def cloud_file(src: Path) -> Path:
    found = [p for p in sorted(src.iterdir()) if p.name.lower() in
             {f"cloud{s}" for s in CLOUD_SUFFIXES}]
    if len(found) != 1:
        raise SystemExit(f"{src}: expected one cloud.<ext>, found {[p.name for p in found]}")
    return found[0]


def query_records(doc: dict, every: int) -> list[tuple[int, dict]]:
    """(index in the query split, record) of every ``every``-th query of cameras.json."""
    q = [r for r in doc["images"] if r.get("split") == "query"]
    return list(enumerate(q))[::every]


def _turn(rec: dict, frame: np.ndarray) -> None:
    """Turn the record's pose and its references with the camera frame: x' = F x_cam."""
    for p in (rec, *rec.get("references", {}).values()):
        p["R"] = (frame @ np.asarray(p["R"], float)).tolist()
        p["t"] = (frame @ np.asarray(p["t"], float)).tolist()


def write_variant_scene(src: Path, doc: dict, queries: list[tuple[int, dict]], name: str,
                        dst: Path, render: Renderer | None = None) -> Path:
    """The variant ``name`` of the ``queries`` of scene ``src`` (cameras.json ``doc``) at
    ``dst`` (module docstring); returns ``dst``."""
    variant = VARIANTS[name]
    if variant.rendered and render is None:
        raise ValueError(f"variant {name} needs a renderer (--render)")
    (dst / "images" / "query").mkdir(parents=True, exist_ok=True)
    for link, target in ((dst / "images" / "orig", src), (dst / cloud_file(src).name,
                                                          cloud_file(src))):
        if not link.is_symlink():
            link.symlink_to(target.resolve())
    out = [{**r, "file": f"images/orig/{r['file']}"} for r in doc["images"]
           if r.get("split") == "train"]
    for i, rec in queries:
        img = load_image(src / rec["file"])
        cam = Camera.from_K(np.asarray(rec["K"], float), rec["width"], rec["height"])
        rq = None if render is None else (lambda c, i=i: render(i, c))
        shot = variant.make(Query(img, cam, i, rq))
        new = copy.deepcopy(rec)
        if name == "as-captured":
            new["file"] = f"images/orig/{rec['file']}"
        else:
            new["file"] = f"images/query/{i:04d}.png"
            if not cv2.imwrite(str(dst / new["file"]), shot.image):
                raise OSError(f"cannot write {dst / new['file']}")
        h, w = shot.image.shape[:2]
        if (w, h) != (shot.camera.width, shot.camera.height):
            raise AssertionError(f"{name}: image {w}x{h}, camera {shot.camera}")
        rep = shot.reported or guess_camera(w, h)
        new.update(width=w, height=h, K=rep.K.tolist(), true_K=shot.camera.K.tolist(),
                   reported=shot.reported is not None, variant=name, meta=shot.meta)
        _turn(new, shot.frame)
        out.append(new)
    head = {k: v for k, v in doc.items() if k != "images"}
    text = json.dumps({**head, "variant": {"name": name, "family": variant.family,
                                           "about": variant.about}, "images": out}, indent=1)
    (dst / "cameras.json").write_text(text)
    return dst


def peer_records(peer: Path, scene: Path, refs: list[str], cache: Path | None
                 ) -> dict[str, list[dict]]:
    """The peer's per-query records on variant ``scene`` against each reference, in query
    order. One peer run scores every reference: its scene (``scene/peer``) lists each query
    once per reference, the copies differing in their pose only (the peer re-lifts the
    training images on every run; a query is cheap). Cached in ``cache`` under a hash of the
    peer script, that cameras.json, the query images' bytes and the cloud's size and mtime."""
    doc = json.loads((scene / "cameras.json").read_text())
    train = [r for r in doc["images"] if r.get("split") == "train"]
    queries = [r for r in doc["images"] if r.get("split") == "query"]
    copies = []
    for ref in refs:
        for r in queries:
            c = dict(r)
            if ref != "dataset":
                c["R"], c["t"] = r["references"][ref]["R"], r["references"][ref]["t"]
            copies.append(c)
    pdir = scene / "peer"
    pdir.mkdir(exist_ok=True)
    cloud = cloud_file(scene)
    for link, target in ((pdir / "images", scene / "images"), (pdir / "cloud.ply", cloud)):
        if not link.is_symlink():
            link.symlink_to(target.resolve())
    text = json.dumps({**doc, "images": train + copies}, indent=1)
    (pdir / "cameras.json").write_text(text)
    h = hashlib.sha256(peer.read_bytes())
    h.update(text.encode())
    for r in queries:
        h.update((scene / r["file"]).read_bytes())
    st = cloud.stat()
    h.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
    key = None if cache is None else cache / f"cameras-peer-{h.hexdigest()[:16]}.json"
    if key is not None and key.is_file():
        recs = json.loads(key.read_text())
    else:
        recs = run_peer(peer, str(pdir), 1)
        if key is not None:
            key.parent.mkdir(parents=True, exist_ok=True)
            key.write_text(json.dumps(recs))
    n = len(queries)
    if len(recs) != n * len(refs):
        raise RuntimeError(f"the peer returned {len(recs)} records for {n * len(refs)} queries")
    return {ref: recs[k * n:(k + 1) * n] for k, ref in enumerate(refs)}


def synthetic_renderer(spec: str, doc: dict, src: Path) -> Renderer:
    """``demo:SEED`` or ``realistic:SEED``: the world of ``scanloc demo-scene --seed SEED``
    (``--realistic``: with that scene's query photometry and JPEG, seeded per query). Checked
    against the scene: query 0 rendered with its own camera must look like the stored one."""
    from core.datasets.realistic import DEFAULT_CONFIG as REAL
    from core.datasets.realistic import photometric
    from core.datasets.synthetic import DEFAULT_CONFIG as ROOM
    from core.datasets.synthetic import make_world
    from core.datasets.synthetic import render as render_view

    kind, _, seed = spec.partition(":")
    if kind not in ("demo", "realistic") or not seed.isdigit():
        raise SystemExit(f"--render expects demo:SEED or realistic:SEED, got {spec!r}")
    world = make_world(int(seed), ROOM)
    queries = [r for r in doc["images"] if r.get("split") == "query"]

    def pose(i: int) -> Pose:
        return Pose(np.asarray(queries[i]["R"], float), np.asarray(queries[i]["t"], float))

    def render(i: int, cam: Camera) -> np.ndarray:
        rgb, _, _ = render_view(world, cam, pose(i))
        if kind == "realistic":
            rgb = photometric(rgb, np.random.default_rng([i, 29]), REAL)
            _, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, int(REAL["jpeg_quality"])])
            return np.asarray(cv2.imdecode(buf, cv2.IMREAD_COLOR))
        return np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    r0 = queries[0]
    cam0 = Camera.from_K(np.asarray(r0["K"], float), r0["width"], r0["height"])
    a = cv2.cvtColor(render_view(world, cam0, pose(0))[0], cv2.COLOR_RGB2GRAY).astype(float)
    b = cv2.cvtColor(load_image(src / r0["file"]), cv2.COLOR_BGR2GRAY).astype(float)
    ncc = float(np.corrcoef(a.ravel(), b.ravel())[0, 1])
    if ncc < 0.8:
        raise SystemExit(f"--render {spec}: the rendered query 0 does not match the scene's "
                         f"(correlation {ncc:.2f}): wrong kind or seed")
    return render
