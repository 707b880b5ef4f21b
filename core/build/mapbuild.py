"""Map building: scene directory -> stored map (features3d, training set, matcher, index,
and, where the preset refines poses, the training SIFT lifted through the cloud's depth).

Stage outputs (3D features, per-image pairs, the trained matcher) are kept in a work
directory (default: a hidden sibling of the output, ``.NAME.work``) keyed by a hash of what
produces them (options; for the matcher, its training data), so an interrupted build resumes
where it stopped and a changed option recomputes only the stages it affects.
The map itself is written atomically (core.map.mapio.save_map).

The stages' independent tasks (per training image, per matcher grid point and sub-forest, per
calibration images) run through core.parallel: in this process (``jobs=1``), on local worker
processes (``jobs=N``) or on a dask.distributed cluster (``scheduler``). Tasks are pure (the
parent reads the inputs and writes the caches) and the map is the same bit for bit whichever
runs them.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from core.build.calibrate import calibrate
from core.build.lift import correct_view_pose, lift_keypoints
from core.build.presets import build_config
from core.build.viewcheck import check_views
from core.errors import ImageDecodeError, InvalidInputError, SceneFormatError
from core.features import tiles
from core.features.features2d import extract_2d
from core.features.lifted import LiftedFeatures, quantize
from core.geometry import Camera, Pose
from core.io.scenes import (
    PointCloud,
    Scene,
    SceneImage,
    check_image_files,
    decode_image,
    read_scene,
)
from core.map.mapio import check_map_id, json_default, save_map
from core.map.preview import make_preview
from core.matching.candidates import CandidateIndex
from core.matching.matcher import DescriptorMatcher, train_matcher
from core.matching.trainingset import TrainingSet, pairs_for_image, sample_negatives, zbuffer
from core.parallel import Parallel
from core.pose.confidence import Calibration
from core.progress import StagedProgress

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class BuildReport:
    map_dir: Path
    version: str
    n_points: int
    n_keypoints3d: int
    n_train_images: int
    n_positives: int
    n_negatives: int
    seconds: float
    stage_seconds: dict[str, float]


def _hash(*parts: object) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    return h.hexdigest()


def _cached(path: Path, key: str) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["_key"]) != key:
                return None
            return {k: z[k] for k in z.files if k != "_key"}
    except (OSError, ValueError, KeyError):
        return None  # a torn or foreign file: recompute


def _store(path: Path, key: str, arrays: Mapping[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, _key=np.array(key), **arrays)  # type: ignore[arg-type]
    tmp.replace(path)


def _calibration(ctx: BuildContext, matcher_key: str, ts: TrainingSet, kp_xyz: np.ndarray,
                 desc3d: np.ndarray, matcher: DescriptorMatcher,
                 views: list[tuple[np.ndarray, np.ndarray]], view_poses: list[Pose]
                 ) -> tuple[Calibration | None, str | None]:
    """The map's confidence model (core.build.calibrate), cached in the work dir; (None, why) when
    the scene cannot be calibrated (too few training images or results to fit); (None, None)
    when the preset does not calibrate."""
    cfg, work, train = ctx.cfg, ctx.work, ctx.train
    if not cfg["calibrate"]["enabled"]:
        return None, None
    query_cfg = {k: cfg[k] for k in ("features2d", "candidates", "pose", "lift", "refine",
                                      "calibrate", "localize", "matcher")}
    key = _hash(matcher_key, query_cfg, [im.file for im in train])
    got = _cached(work / "calibration.npz", key)
    if got is not None:
        doc = json.loads(str(got["calibration"]))
        return (Calibration.from_dict(doc) if doc else None), str(got["note"]) or None
    try:
        cal, note = calibrate(cfg, train, ts, kp_xyz, desc3d, matcher, views, view_poses,
                              progress=ctx.progress.stage("calibrate"), par=ctx.par), None
    except InvalidInputError as e:
        cal, note = None, f"not calibrated, heuristic confidence: {e.message}"
    _store(work / "calibration.npz", key,
           {"calibration": np.array(json.dumps(cal.to_dict() if cal else None,
                                               default=json_default)),
            "note": np.array(note or "")})
    return cal, note


# expected seconds of each stage of a fresh build, in build order (core.progress.StagedProgress
# maps each stage's own fraction to the share of the whole build): the mean of fresh builds
# of the 7-Scenes dev scene (fast, 173 s) and the demo scene (demo, 143 s), 2 cores
# (docs/benchmarks/service.md)
STAGE_SECONDS: dict[str, float] = {
    "checking": 2.5, "features3d": 23.0, "trainingset": 25.0, "matcher": 44.0,
    "candidates": 6.0, "calibrate": 58.0, "preview": 0.1, "writing": 0.4}


@dataclass(frozen=True)
class BuildContext:
    """What every stage of one build reads: the merged config, the work directory (stage
    outputs), the training images, the cloud file's identity (path, size, mtime: it keys the
    caches), the progress callback and where the tasks run (entered core.parallel.Parallel)."""

    cfg: dict[str, Any]
    work: Path
    train: list[SceneImage]
    cloud_key: tuple[object, ...]
    progress: StagedProgress
    par: Parallel


def features3d_stage(ctx: BuildContext, cloud: PointCloud) -> tuple[np.ndarray, np.ndarray, str]:
    """3D keypoints (N3, 3) m and RIFT descriptors (N3, D) of the cloud, and their cache key."""
    k3 = _hash(ctx.cloud_key, ctx.cfg["features3d"])
    f3 = _cached(ctx.work / "features3d.npz", k3)
    if f3 is None:
        kp = tiles.extract(cloud.xyz, cloud.rgb, ctx.cfg["features3d"],
                        progress=lambda s, f: ctx.progress.report("features3d",
                                                                  f"features3d: {s}", f),
                        par=ctx.par)
        f3 = {"xyz": kp.xyz, "descriptors": kp.descriptors}
        _store(ctx.work / "features3d.npz", k3, f3)
    kp_xyz, desc3d = f3["xyz"], f3["descriptors"].astype(np.float32)
    if len(kp_xyz) < 10:
        raise SceneFormatError(f"only {len(kp_xyz)} 3D keypoints found: cloud too small or "
                               "textureless for this preset")
    return kp_xyz, desc3d, k3


@dataclass(frozen=True)
class ImageTask:
    """One training image's work (``image_task``): its file's bytes, intrinsics and written
    pose, and which outputs the stage cache lacks (training pairs, lifted SIFT)."""

    file: str
    data: bytes
    camera: Camera
    pose: Pose
    pairs: bool
    lift: bool


def image_task(task: ImageTask, cloud_xyz: np.ndarray, kp_xyz: np.ndarray,
               cfg: Mapping[str, Any]
               ) -> tuple[dict[str, np.ndarray] | None, dict[str, np.ndarray] | None]:
    """The training pairs and the SIFT lifted through the cloud (xyz (N, 3) m) of one training
    image, those ``task`` asks for (else None); reads and writes no file (a worker's task)."""
    try:
        f2d = extract_2d(decode_image(task.data), cfg["features2d"])
    except ImageDecodeError as e:
        raise SceneFormatError(f"training image {task.file}: {e.message}") from e
    cam, pose = task.camera, task.pose
    # one z-buffer of the cloud at the written pose serves the pairs and the lifting
    depth = zbuffer(cam.K, pose, cloud_xyz, cam.width, cam.height)
    pr = got = lifted = None
    if task.pairs:
        pr = pairs_for_image(cam, pose, cloud_xyz, kp_xyz, f2d.keypoints, cfg["trainingset"],
                             depth)
        got = {"desc2d": f2d.descriptors[pr.kp2d].astype(np.float32), "kp3d": pr.kp3d}
    if task.lift:
        if cfg["lift"]["correct_poses"]:
            pr = pr or pairs_for_image(cam, pose, cloud_xyz, kp_xyz, f2d.keypoints,
                                       cfg["trainingset"], depth)
            pose = correct_view_pose(cam, pose, f2d.keypoints[pr.kp2d], kp_xyz[pr.kp3d],
                                     cfg["lift"])
        idx, xyz = lift_keypoints(cam, pose, cloud_xyz, f2d.keypoints, cfg["lift"],
                                  depth if pose is task.pose else None)
        lifted = {"xyz": xyz, "descriptors": quantize(f2d.descriptors[idx]), "R": pose.R,
                  "t": pose.t}
    return got, lifted


@dataclass(frozen=True)
class ImageOutputs:
    """The training set of all images and, when refining, the lifted views (xyz, uint8
    descriptors) with the poses they were lifted with."""

    ts: TrainingSet
    views: list[tuple[np.ndarray, np.ndarray]]
    view_poses: list[Pose]


def trainingset_stage(ctx: BuildContext, cloud_xyz: np.ndarray, kp_xyz: np.ndarray,
                      desc3d: np.ndarray, k3: str) -> ImageOutputs:
    """Per training image: SIFT, back ray tracing, DBF, one-to-one pairing (and lifting);
    then the negatives (paper, Sec. 3.2)."""
    cfg = ctx.cfg
    tcfg = cfg["trainingset"]  # only these options shape the positives (negatives come later)
    pairs_key = _hash(k3, cfg["features2d"], tcfg["alpha_px"], tcfg["tau_px"], tcfg["phi_m"])
    lift_key = _hash(ctx.cloud_key, cfg["features2d"], cfg["lift"])
    lift_on = bool(cfg["refine"]["enabled"])
    (ctx.work / "pairs").mkdir(exist_ok=True)
    (ctx.work / "lift").mkdir(exist_ok=True)
    # each image's outputs are cached under its file, intrinsics and pose
    keys = []
    for i, im in enumerate(ctx.train):
        view = (im.file, im.camera.K.tolist(), im.cam_from_world.R.tolist(),
                im.cam_from_world.t.tolist())
        keys.append((ctx.work / "pairs" / f"{i:06d}.npz", _hash(pairs_key, *view),
                     ctx.work / "lift" / f"{i:06d}.npz", _hash(lift_key, *view)))
    cached = [(_cached(pp, pk), _cached(lp, lk) if lift_on else None)
              for pp, pk, lp, lk in keys]
    missing = [got is None or (lifted is None and lift_on) for got, lifted in cached]
    computed = ctx.par.imap(image_task, (_image_task(ctx.train[i], cached[i], lift_on)
                                         for i in range(len(cached)) if missing[i]),
                            {"cloud_xyz": cloud_xyz, "kp_xyz": kp_xyz, "cfg": cfg},
                            threads=2)  # in-process: SIFT and the z-buffer release the GIL
    descs, kp3s, imgs = [], [], []
    views: list[tuple[np.ndarray, np.ndarray]] = []
    view_poses: list[Pose] = []
    n = len(ctx.train)
    for i, (got, lifted) in enumerate(cached):
        ctx.progress.report("trainingset", "training pairs", i / n)
        if missing[i]:
            new_got, new_lifted = next(computed)  # a task computes what the cache lacks
            if got is None and new_got is not None:
                got = new_got
                _store(keys[i][0], keys[i][1], got)
            if lifted is None and new_lifted is not None:
                lifted = new_lifted
                _store(keys[i][2], keys[i][3], lifted)
        if got is None:
            raise RuntimeError(f"no training pairs for image {i}")  # never
        descs.append(got["desc2d"])
        kp3s.append(got["kp3d"])
        imgs.append(np.full(len(got["kp3d"]), i, np.int64))
        if lifted is not None:
            views.append((lifted["xyz"], lifted["descriptors"]))
            view_poses.append(Pose(lifted["R"], lifted["t"]))
    pos_desc2d = np.concatenate(descs) if descs else np.zeros((0, 128), np.float32)
    pos_kp3d = np.concatenate(kp3s).astype(np.int64)
    if len(pos_kp3d) < 20:
        raise SceneFormatError(f"only {len(pos_kp3d)} matching 2D-3D pairs in the training "
                               "images: check the poses and intrinsics in cameras.json")
    neg_pos, neg_kp3d = sample_negatives(pos_kp3d, pos_desc2d, kp_xyz, desc3d, tcfg)
    ts = TrainingSet(pos_desc2d, pos_kp3d, np.concatenate(imgs), neg_pos, neg_kp3d)
    return ImageOutputs(ts, views, view_poses)


def _image_task(im: SceneImage, cached: tuple[object, object], lift_on: bool) -> ImageTask:
    """The task of a training image whose cached outputs are ``cached`` (pairs, lifted)."""
    try:
        data = im.path.read_bytes()
    except OSError as e:
        raise SceneFormatError(f"cannot read image {im.path}: {e}") from e
    return ImageTask(im.file, data, im.camera, im.cam_from_world, cached[0] is None,
                     lift_on and cached[1] is None)


def matcher_stage(ctx: BuildContext, ts: TrainingSet, desc3d: np.ndarray
                  ) -> tuple[DescriptorMatcher, str]:
    """The Descriptor-Matcher (grid search, then fit), cached under a digest of its training
    data, so options that do not change the pairs reuse it; and that key."""
    km = _hash(_digest(ts.pos_desc2d, ts.pos_kp3d, ts.neg_pos, ts.neg_kp3d, desc3d),
               ctx.cfg["matcher"])
    got = _cached(ctx.work / "matcher.npz", km)
    if got is not None:
        return DescriptorMatcher.from_arrays(got, json.loads(str(got["report"]))), km
    X, y = ts.pairs(desc3d)
    matcher = train_matcher(X, y, ts.pos_desc2d.shape[1], ctx.cfg["matcher"],
                            progress=ctx.progress.stage("matcher"), par=ctx.par)
    del X, y
    report = json.dumps(matcher.report, default=json_default)
    _store(ctx.work / "matcher.npz", km, matcher.arrays() | {"report": np.array(report)})
    return matcher, km


def candidates_stage(ctx: BuildContext, ts: TrainingSet) -> CandidateIndex | None:
    """The fast preset's shortlist index over the training descriptors (None when off)."""
    if not ctx.cfg["candidates"]["enabled"]:
        return None
    ctx.progress.report("candidates", "candidate index", 0.0)
    return CandidateIndex.build(ts.pos_desc2d, ts.pos_kp3d, ctx.cfg["candidates"])


def preview_stage(ctx: BuildContext, cloud: PointCloud) -> PointCloud:
    """The map's preview cloud for pictures (core.map.preview.make_preview: 2 cm voxels, at
    most 1.5 M points, float32), in the map's frame like the cloud."""
    ctx.progress.report("preview", "preview cloud", 0.0)
    return make_preview(cloud, ctx.cfg["cloud"]["voxel_size"])


class _Stopwatch:
    """Seconds per stage: ``with clock("name"): ...``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = time.perf_counter() - t0


def training_camera(train: list[SceneImage]) -> dict[str, float]:
    """The training images' median focal length (px, mean of fx and fy) and longer image side
    (px), for queries from other cameras (core.query.localize scales them to the map's pixel size);
    empty without training images."""
    if not train:
        return {}
    f = [0.5 * (im.camera.fx + im.camera.fy) for im in train]
    side = [max(im.camera.width, im.camera.height) for im in train]
    return {"train_focal_px": float(np.median(f)), "train_image_side_px": float(np.median(side))}


def build_map(scene_dir: str | Path, out_dir: str | Path, preset: str = "paper",
              overrides: Mapping[str, Any] | None = None, work_dir: str | Path | None = None,
              progress: Progress | None = None, jobs: int = 1,
              scheduler: str | None = None) -> BuildReport:
    """Build a map from the scene's ``train`` split into ``out_dir`` (replaced atomically):
    one function per stage, each output cached in the work directory. ``jobs``: local worker
    processes for the stages' tasks (1: this process); ``scheduler``: a dask.distributed
    scheduler address (tcp://HOST:PORT) whose workers run them instead. The map is the same
    bit for bit (map.json ``files`` checksums) whichever runs them."""
    par = Parallel(jobs, scheduler)  # bad values fail before any work
    out_dir = Path(out_dir)
    check_map_id(out_dir.name)
    cfg = build_config(preset, overrides)
    scene = read_scene(scene_dir)
    if not scene.split("train"):
        raise SceneFormatError("the scene has no images in the 'train' split")
    with par:
        return _build(scene, scene_dir, out_dir, preset, cfg, work_dir, progress, par)


def _build(scene: Scene, scene_dir: str | Path, out_dir: Path, preset: str,
           cfg: dict[str, Any], work_dir: str | Path | None, progress: Progress | None,
           par: Parallel) -> BuildReport:
    plan = StagedProgress(progress, STAGE_SECONDS)
    train = scene.split("train")
    check_image_files(train)  # sizes as declared, before anything is computed
    work = Path(work_dir) if work_dir else out_dir.parent / f".{out_dir.name}.work"
    work.mkdir(parents=True, exist_ok=True)
    t_all, clock = time.perf_counter(), _Stopwatch()
    st = scene.cloud_path.stat()
    # a georeferenced scene's origin is in the key: the cloud's local coordinates depend on it
    shifted = tuple(scene.origin.tolist()) if np.any(scene.origin) else ()
    # thinning on load changes every point: its voxel size is in the key too
    thin = (cfg["cloud"]["voxel_size"],) if cfg["cloud"]["voxel_size"] is not None else ()
    ctx = BuildContext(cfg, work, train, (str(scene.cloud_path.resolve()), st.st_size,
                                          st.st_mtime_ns, *shifted, *thin), plan, par)
    with clock("features3d"):
        plan.report("checking", "loading cloud", 0.0)
        cloud = scene.load_cloud(voxel_size=cfg["cloud"]["voxel_size"],
                                 max_points=int(cfg["cloud"]["max_points"]))
        plan.report("checking", "checking the training poses", 0.6)
        views = check_views(cloud, train, cfg["views"]) if cfg["views"]["check"] else None
        if views is not None and views.weak:  # views.allow_weak: built without them
            train = [im for im in train if im.file not in set(views.weak)]
            ctx = replace(ctx, train=train)
        kp_xyz, desc3d, k3 = features3d_stage(ctx, cloud)
    with clock("trainingset"):
        out = trainingset_stage(ctx, cloud.xyz, kp_xyz, desc3d, k3)
        lifted = (LiftedFeatures.from_views(out.views, out.view_poses)
                  if cfg["refine"]["enabled"] else None)
    ts = out.ts
    with clock("matcher"):
        matcher, km = matcher_stage(ctx, ts, desc3d)
    with clock("candidates"):
        cand = candidates_stage(ctx, ts)
    with clock("calibrate"):
        calibration, cal_note = _calibration(ctx, km, ts, kp_xyz, desc3d, matcher, out.views,
                                             out.view_poses)
    with clock("preview"):
        preview = preview_stage(ctx, cloud)
    plan.report("writing", "writing map", 0.0)
    meta = {
        "preset": preset, "config": cfg, "created_at": time.time(),
        "scene": {"path": str(Path(scene_dir).resolve()), "n_train_images": len(train),
                  "n_points": len(cloud), **training_camera(train)},
        "stats": {"n_keypoints3d": len(kp_xyz), "n_positives": len(ts.pos_kp3d),
                  "n_negatives": len(ts.neg_pos), "stage_seconds": clock.seconds,
                  "n_lifted": len(lifted) if lifted is not None else 0},
        "calibration": calibration.to_dict() if calibration is not None else None,
        "origin": scene.origin.tolist(),  # m; map frame = world - origin (SCENE_FORMAT.md)
        "views": views.to_dict() if views is not None else None,
    }
    if cal_note:
        meta["calibration_error"] = cal_note
    version = save_map(out_dir, meta, kp_xyz, desc3d, matcher, cand, lifted, preview)
    plan.done("done")
    return BuildReport(out_dir, version, len(cloud), len(kp_xyz), len(train), len(ts.pos_kp3d),
                       len(ts.neg_pos), time.perf_counter() - t_all, clock.seconds)
