"""Map-build stage: fit the confidence model (core.pose.confidence) on images the matcher never saw.

Cross-fitting: a *fold map* is built from the training images minus a held-out set
(``holdout_fraction`` of them, ``min_holdout``-``max_holdout``, in ``holdout_blocks`` runs of
consecutive images, evenly spaced over the scene's order): its matcher is trained
with the hyper-parameters the full map's grid search chose (no search, at most
``fit_max_samples`` rows, so a little weaker than the full map's: the calibration errs on the
cautious side), its shortlist index and lifted views lack the held-out images. With
``holdout_gap_m`` > 0 the fold map also lacks the training views within that distance of a
held-out image (not localized themselves; nearest first, at most ``max_gap_fraction`` of the
views): a held-out image's neighbours along a dense capture are a few centimetres away, a
query's nearest training view is typically 0.3-0.7 (m + rad) away, and poses (their errors,
the sigmas fitted to them) from a fold map that still has the neighbours are better than a
query's. The fold map then localizes calibration images, each with a known answer:

- ``holdout``: the held-out training images at their written poses (good when within
  0.10 m / 5 deg of them),
- ``crop``: ``crops_per_image`` random crops of each (``crop_fraction`` of the image side,
  intrinsics shifted): fewer, clustered matches, the regime where poses go wrong,
- ``degraded``: ``degraded_per_image`` copies of each, blurred (``degrade_blur_px``), darkened
  (``degrade_exposure``) and noisier: the whole view with weaker evidence, as a query taken in
  worse conditions than the scan's images (good when within the thresholds),
- ``occluded``: ``occluded_per_image`` copies of each with a random rectangle of
  ``occlude_fraction`` of the area filled with the image's mean colour: the whole view with
  part of it not in the map, as people or moved furniture do,
- ``shuffle``: each held-out image cut into ``tiles`` x ``tiles`` blocks and permuted with no
  block in place: the scene's own texture in a geometry that exists nowhere (always wrong),
- ``foreign``: ``foreign_images`` renderings of synthetic rooms (core.datasets.synthetic, seeds from
  500 up, never a scene's) with the first training camera's intrinsics (always wrong).

The logistic model is fitted on the posed results, the success threshold chosen as the lowest
(at least 0.5) at which at most ``max_false_success`` of the calibration images reaching it
have a wrong pose (core.pose.confidence.success_threshold), and
the sigma scales and floors (core.pose.confidence.fit_sigma) so that 68 % of the good poses'
errors fall within 1 sigma. The degraded and occluded copies are the full view with less
evidence, as real queries are; without them weak evidence is seen only in crops, and full
views far from the training frames were refused for looking like one (docs/decisions/0020).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import replace
from functools import lru_cache
from typing import Any

import numpy as np

from core.errors import InvalidInputError
from core.features.lifted import LiftedFeatures
from core.geometry import Camera, Pose, view_distance
from core.io.scenes import SceneImage, load_image
from core.map.mapio import Map
from core.matching.candidates import CandidateIndex
from core.matching.matcher import DescriptorMatcher, train_matcher
from core.matching.trainingset import TrainingSet
from core.metrics import pose_errors
from core.parallel import Parallel
from core.pose.confidence import (
    GOOD_POSITION_M,
    GOOD_ROTATION_DEG,
    MAX_FOCAL_BIAS,
    MAX_K1_BIAS,
    Calibration,
    OwnCamera,
    PoseQuality,
    fit_calibration,
)
from core.query.camera import focal_warning, k1_warning

FOREIGN_SEED = 500  # synthetic room seeds used here start at this (bench/ uses >= 1000)
VIEWS_PER_ROOM = 10
SAMPLES_PER_TASK = 4  # calibration images localized per task (each task rebuilds the fold map)
# share of the calibration's time its fold matcher takes (the rest: localizing the
# samples), for its progress; measured on fresh 7-Scenes (fast) and demo builds: 0.37, 0.54
FOLD_SHARE = 0.45
OWN_CAMERA = ("holdout", "degraded", "occluded")  # kinds sent with the scan's own intrinsics
MIN_BIAS_SAMPLES = 5  # good poses of them a focal bias needs

Sample = tuple[str, np.ndarray, Camera, Pose | None]  # (kind, BGR image, camera, truth)


def check_config(cfg: Mapping[str, Any]) -> None:
    f = cfg["holdout_fraction"]
    if not isinstance(f, int | float) or not 0.0 < f < 1.0:
        raise InvalidInputError(f"calibrate.holdout_fraction must be in (0, 1), got {f!r}")
    lo, hi = cfg["crop_fraction"]
    if not 0.05 <= lo <= hi <= 1.0:
        raise InvalidInputError("calibrate.crop_fraction must be [lo, hi] in [0.05, 1]")
    if not 0.0 <= float(cfg["max_false_success"]) < 1.0:
        raise InvalidInputError("calibrate.max_false_success must be in [0, 1)")
    for key in ("crops_per_image", "degraded_per_image", "occluded_per_image",
                "shuffles_per_image", "zoomed_per_image", "misreported_per_image",
                "foreign_images"):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise InvalidInputError(f"calibrate.{key} must be an integer >= 0, got {v!r}")
    for key in ("degrade_blur_px", "degrade_exposure", "occlude_fraction",
                "zoom_magnification", "focal_error"):
        v = cfg[key]
        if (not isinstance(v, list | tuple) or len(v) != 2
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
                or not 0.0 <= v[0] <= v[1]):
            raise InvalidInputError(f"calibrate.{key} must be [lo, hi] with 0 <= lo <= hi")
    if cfg["occlude_fraction"][1] >= 1.0 or cfg["degrade_exposure"][0] <= 0.0:
        raise InvalidInputError("calibrate.occlude_fraction must stay below 1 and "
                                "calibrate.degrade_exposure above 0")
    if not 1.0 <= cfg["zoom_magnification"][0] <= cfg["zoom_magnification"][1] <= 8.0:
        raise InvalidInputError("calibrate.zoom_magnification must be [lo, hi] in [1, 8]")
    if cfg["focal_error"][1] >= 0.5:
        raise InvalidInputError("calibrate.focal_error must stay below 0.5")
    if int(cfg["tiles"]) < 2:
        raise InvalidInputError("calibrate.tiles must be >= 2")
    g, m = cfg["holdout_gap_m"], cfg["max_gap_fraction"]
    if isinstance(g, bool) or not isinstance(g, int | float) or not 0.0 <= g < math.inf:
        raise InvalidInputError(f"calibrate.holdout_gap_m must be a number >= 0, got {g!r}")
    if isinstance(m, bool) or not isinstance(m, int | float) or not 0.0 <= m < 1.0:
        raise InvalidInputError(f"calibrate.max_gap_fraction must be in [0, 1), got {m!r}")


def holdout_indices(n: int, cfg: Mapping[str, Any]) -> np.ndarray:
    """Indices of the held-out training images: ``holdout_blocks`` runs of consecutive images
    (scene order, so a held-out view's neighbours along the trajectory are held out too, as a
    query's are missing from a map), evenly spaced; none when fewer than 2 * min_holdout."""
    k = round(n * float(cfg["holdout_fraction"]))
    k = min(int(cfg["max_holdout"]), max(int(cfg["min_holdout"]), k))
    if n < 2 * k:
        return np.zeros(0, np.int64)
    blocks = max(1, min(int(cfg["holdout_blocks"]), k))
    lengths = [len(b) for b in np.array_split(np.arange(k), blocks)]
    starts = np.linspace(0, n - max(lengths), blocks + 2)[1:-1].round().astype(np.int64)
    return np.unique(np.concatenate([s + np.arange(m) for s, m in zip(starts, lengths,
                                                                         strict=True)]))


def gap_indices(poses: Sequence[Pose], hold: np.ndarray, cfg: Mapping[str, Any]) -> np.ndarray:
    """Training images (indices into ``poses``, ``hold`` not among them) that the fold map
    also leaves out: those within ``holdout_gap_m`` of a held-out image, nearest first, at
    most ``max_gap_fraction`` of all (module docstring)."""
    gap = float(cfg["holdout_gap_m"])
    rest = np.setdiff1d(np.arange(len(poses)), hold)
    if gap <= 0 or len(hold) == 0 or len(rest) == 0:
        return np.zeros(0, np.int64)
    centers = np.array([p.center for p in poses])
    axes = np.array([p.R[2] for p in poses])
    # nearest held-out image of each other one (the measure core.pose.refine ranks views by)
    d = np.min([view_distance(poses[int(h)], centers[rest], axes[rest])[0] for h in hold],
               axis=0)
    cap = int(len(poses) * float(cfg["max_gap_fraction"]))
    near = np.argsort(d, kind="stable")[:cap]
    return np.sort(rest[near[d[near] < gap]])


def _fold_matcher(ts: TrainingSet, keep: np.ndarray, desc3d: np.ndarray,
                  final: DescriptorMatcher, matcher_cfg: Mapping[str, Any],
                  fit_max_samples: int, par: Parallel | None = None) -> DescriptorMatcher:
    """The matcher trained without the held-out images, at the full map's hyper-parameters."""
    pos = np.flatnonzero(keep)
    remap = np.full(len(keep), -1, np.int64)
    remap[pos] = np.arange(len(pos))
    neg = remap[ts.neg_pos] >= 0
    fold = TrainingSet(ts.pos_desc2d[pos], ts.pos_kp3d[pos], ts.pos_image[pos],
                       remap[ts.neg_pos[neg]], ts.neg_kp3d[neg])
    X, y = fold.pairs(desc3d)
    c, f = final.report["coarse"], final.report["fine"]
    cfg = dict(matcher_cfg) | {
        "fit_max_samples": fit_max_samples,
        "coarse": dict(matcher_cfg["coarse"]) | {"max_splits": [c["max_splits"]],
                                                 "positive_weight": [c["positive_weight"]]},
        "fine": dict(matcher_cfg["fine"]) | {"n_trees": [f["n_trees"]],
                                             "max_splits": [f["max_splits"]],
                                             "positive_weight": [f["positive_weight"]]}}
    return train_matcher(X, y, ts.pos_desc2d.shape[1], cfg, par=par)


def fold_map(cfg: Mapping[str, Any], hold: np.ndarray, ts: TrainingSet, kp_xyz: np.ndarray,
             desc3d: np.ndarray, final: DescriptorMatcher,
             views: Sequence[tuple[np.ndarray, np.ndarray]], view_poses: Sequence[Pose],
             par: Parallel | None = None) -> Map:
    """An in-memory map of the training images minus ``hold`` (indices into them: the
    held-out images and the gap around them)."""
    keep = ~np.isin(ts.pos_image, hold)
    matcher = _fold_matcher(ts, keep, desc3d, final, cfg["matcher"],
                            int(cfg["calibrate"]["fit_max_samples"]), par)
    cand = None
    if cfg["candidates"]["enabled"]:
        cand = CandidateIndex.build(ts.pos_desc2d[keep], ts.pos_kp3d[keep], cfg["candidates"])
    lifted = None
    if views:
        rest = [i for i in range(len(views)) if i not in set(hold.tolist())]
        lifted = LiftedFeatures.from_views([views[i] for i in rest], [view_poses[i] for i in rest])
    return Map("calibration-fold", "fold", {"config": dict(cfg)}, kp_xyz, desc3d, matcher,
               cand, lifted)


def fold_arrays(fm: Map) -> dict[str, Any]:
    """The fold map as plain arrays and numbers (what a task receives: no faiss object)."""
    return {"config": fm.meta["config"], "xyz": fm.xyz, "descriptors": fm.descriptors,
            "matcher": fm.matcher.arrays(), "report": fm.matcher.report,
            "candidates": fm.candidates.arrays() if fm.candidates is not None else None,
            "lifted": fm.lifted.arrays() if fm.lifted is not None else None}


def _localize_task(chunk: Sequence[tuple[np.ndarray, Camera]], fold: Mapping[str, Any],
                   overrides: Mapping[str, Any]
                   ) -> list[tuple[bool, PoseQuality | None, Pose | None, int]]:
    """(success, evidence, pose, warnings other than the focal and k1 ones) of each
    calibration image of ``chunk`` in the fold map (rebuilt from ``fold_arrays``: the same
    map in this process or in a worker); the pose also where it was refused."""
    from core.query.localize import localize_image

    cand = fold["candidates"]
    lifted = fold["lifted"]
    fm = Map("calibration-fold", "fold", {"config": fold["config"]}, fold["xyz"],
             fold["descriptors"], DescriptorMatcher.from_arrays(fold["matcher"], fold["report"]),
             CandidateIndex.from_arrays(cand, fold["config"]["candidates"]) if cand else None,
             LiftedFeatures.from_arrays(lifted) if lifted is not None else None)
    lcfg = fold["config"]["localize"]
    out = []
    for img, cam in chunk:
        res = localize_image(fm, img, cam, overrides)
        q = res.quality
        own = 0 if q is None else own_camera_warnings(q, lcfg, OwnCamera())
        out.append((res.success, q, res.cam_from_world, len(res.warnings) - own))
    return out


def crop_view(img: np.ndarray, cam: Camera, rng: np.random.Generator, frac: Sequence[float]
          ) -> tuple[np.ndarray, Camera]:
    """A random crop of ``img`` (side ``frac`` [lo, hi] of the image's) with its intrinsics."""
    f = rng.uniform(float(frac[0]), float(frac[1]))
    w, h = max(16, int(cam.width * f)), max(16, int(cam.height * f))
    x0, y0 = int(rng.integers(0, cam.width - w + 1)), int(rng.integers(0, cam.height - h + 1))
    return (np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w]),
            Camera(cam.fx, cam.fy, cam.cx - x0, cam.cy - y0, w, h))


def degrade(img: np.ndarray, rng: np.random.Generator, cfg: Mapping[str, Any]) -> np.ndarray:
    """``img`` blurred, darkened and noisier (``degrade_*`` of the calibrate config)."""
    from core.datasets.realistic import photometric

    return photometric(img, rng, {"exposure": cfg["degrade_exposure"], "white_balance": 0.1,
                                  "blur_sigma_px": cfg["degrade_blur_px"], "noise_sd": 4.0})


def occlude(img: np.ndarray, rng: np.random.Generator, frac: Sequence[float]) -> np.ndarray:
    """``img`` with a random axis-aligned rectangle of ``frac`` [lo, hi] of its area (aspect
    1:2 to 2:1, inside the image) filled with the image's mean colour."""
    h, w = img.shape[:2]
    area = rng.uniform(float(frac[0]), float(frac[1])) * h * w
    aspect = math.exp(rng.uniform(-math.log(2.0), math.log(2.0)))
    rw = int(min(w, max(1.0, math.sqrt(area * aspect))))
    rh = int(min(h, max(1.0, area / rw)))
    x0, y0 = int(rng.integers(0, w - rw + 1)), int(rng.integers(0, h - rh + 1))
    out = img.copy()
    out[y0:y0 + rh, x0:x0 + rw] = img.reshape(-1, img.shape[2]).mean(axis=0).astype(img.dtype)
    return out


def shuffle_tiles(img: np.ndarray, tiles: int, rng: np.random.Generator) -> np.ndarray:
    """``img`` cut into tiles x tiles blocks (the remainder cropped) and permuted so that no
    block stays in place."""
    h, w = img.shape[0] // tiles, img.shape[1] // tiles
    n = tiles * tiles
    perm = np.arange(n)
    while np.any(perm == np.arange(n)):
        perm = rng.permutation(n)
    blocks = [img[(i // tiles) * h:(i // tiles + 1) * h, (i % tiles) * w:(i % tiles + 1) * w]
              for i in range(n)]
    rows = [np.hstack([blocks[perm[r * tiles + c]] for c in range(tiles)]) for r in range(tiles)]
    out = np.zeros_like(img)
    out[:h * tiles, :w * tiles] = np.vstack(rows)
    return out


def foreign_images(n: int, cam: Camera) -> Iterator[tuple[np.ndarray, Camera]]:
    """``n`` renderings of synthetic rooms of seeds FOREIGN_SEED.., with ``cam``'s intrinsics
    (rendered once per process and camera: they are the same for every map)."""
    for img in _foreign(n, cam):
        yield img, cam


@lru_cache(maxsize=2)
def _foreign(n: int, cam: Camera) -> tuple[np.ndarray, ...]:
    out = []
    for img in _render_foreign(n, cam):
        img.flags.writeable = False
        out.append(img)
    return tuple(out)


def _render_foreign(n: int, cam: Camera) -> Iterator[np.ndarray]:
    from core.datasets import synthetic

    syn = synthetic.DEFAULT_CONFIG
    done, seed = 0, FOREIGN_SEED
    while done < n and seed < FOREIGN_SEED + 10 * n:
        world = synthetic.make_world(seed, syn)
        try:
            trains, _ = synthetic.make_cameras(world, cam, syn, seed)
        except InvalidInputError:  # a room whose trajectory does not fit: the next seed
            seed += 1
            continue
        step = max(1, len(trains) // VIEWS_PER_ROOM)
        for pose in trains[::step][:min(VIEWS_PER_ROOM, n - done)]:
            rgb, _, _ = synthetic.render(world, cam, pose)
            done += 1
            yield np.ascontiguousarray(rgb[:, :, ::-1])
        seed += 1


def zoom_view(img: np.ndarray, cam: Camera, rng: np.random.Generator, mag: Sequence[float]
              ) -> tuple[np.ndarray, Camera]:
    """A zoomed camera's view: a random crop of 1 / m of the side (m uniform in ``mag``
    [lo, hi]) resampled to the full size, with its intrinsics (cv2's pixel-centre
    convention): the query of a phone zoomed in, at another scale than the training views."""
    import cv2

    m = rng.uniform(float(mag[0]), float(mag[1]))
    w, h = max(16, round(cam.width / m)), max(16, round(cam.height / m))
    x0, y0 = int(rng.integers(0, cam.width - w + 1)), int(rng.integers(0, cam.height - h + 1))
    s = w / cam.width
    out = cv2.resize(np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w]), (cam.width, cam.height),
                     interpolation=cv2.INTER_LINEAR)
    return out, Camera(cam.fx / s, cam.fy / s, (cam.cx - x0 + 0.5) / s - 0.5,
                       (cam.cy - y0 + 0.5) / s - 0.5, cam.width, cam.height)


def misreported(cam: Camera, rng: np.random.Generator, err: Sequence[float]) -> Camera:
    """``cam`` with its focal lengths reported off by a relative error uniform in ``err``
    [lo, hi], of either sign: intrinsics a client guessed (EXIF, a device profile)."""
    f = 1.0 + float(rng.choice([-1.0, 1.0])) * rng.uniform(float(err[0]), float(err[1]))
    return Camera(cam.fx * f, cam.fy * f, cam.cx, cam.cy, cam.width, cam.height)


def samples(train: Sequence[SceneImage], hold: np.ndarray, cfg: Mapping[str, Any]
            ) -> Iterator[tuple[Sample, int]]:
    """The calibration images (module docstring), deterministic by ``cfg["seed"]``, each
    with its group: the held-out block (run of consecutive held-out images) it comes from;
    the foreign images are dealt to the blocks in turn."""
    rng = np.random.default_rng(int(cfg["seed"]))
    # the view-wide kinds draw from their own stream: the crops stay those of maps before them
    rng_view = np.random.default_rng([int(cfg["seed"]), 1])
    rng_cam = np.random.default_rng([int(cfg["seed"]), 2])  # the other cameras, likewise
    block = np.cumsum(np.diff(hold, prepend=hold[:1]) != 1) - 1
    for i, b in zip(hold, block.tolist(), strict=True):
        im = train[int(i)]
        img = load_image(im.path)
        yield ("holdout", img, im.camera, im.cam_from_world), b
        for _ in range(int(cfg["crops_per_image"])):
            c_img, c_cam = crop_view(img, im.camera, rng, cfg["crop_fraction"])
            yield ("crop", c_img, c_cam, im.cam_from_world), b
        for _ in range(int(cfg["degraded_per_image"])):
            yield ("degraded", degrade(img, rng_view, cfg), im.camera, im.cam_from_world), b
        for _ in range(int(cfg["occluded_per_image"])):
            yield (("occluded", occlude(img, rng_view, cfg["occlude_fraction"]), im.camera,
                    im.cam_from_world), b)
        for _ in range(int(cfg["shuffles_per_image"])):
            yield ("shuffle", shuffle_tiles(img, int(cfg["tiles"]), rng), im.camera, None), b
        for _ in range(int(cfg["zoomed_per_image"])):
            z_img, z_cam = zoom_view(img, im.camera, rng_cam, cfg["zoom_magnification"])
            yield ("zoomed", z_img, z_cam, im.cam_from_world), b
        for _ in range(int(cfg["misreported_per_image"])):
            yield (("misreported", img, misreported(im.camera, rng_cam, cfg["focal_error"]),
                    im.cam_from_world), b)
    groups = int(block.max()) + 1 if len(block) else 1
    for j, (img, cam) in enumerate(foreign_images(int(cfg["foreign_images"]),
                                                  train[0].camera)):
        yield ("foreign", img, cam, None), j % groups


def calibrate(cfg: Mapping[str, Any], train: Sequence[SceneImage], ts: TrainingSet,
              kp_xyz: np.ndarray, desc3d: np.ndarray, final: DescriptorMatcher,
              views: Sequence[tuple[np.ndarray, np.ndarray]], view_poses: Sequence[Pose],
              progress: Callable[[str, float], None] | None = None,
              par: Parallel | None = None) -> Calibration:
    """Fit the map's confidence model (module docstring). Raises InvalidInputError when the
    scene has too few training images to hold any out, or the samples cannot be fitted.
    ``par`` runs the fold matcher's fit and the localizations, SAMPLES_PER_TASK images a
    task (default: in this process); the model is the same whichever runs them."""
    par = par or Parallel()
    say = progress or (lambda stage, frac: None)
    ccfg = cfg["calibrate"]
    check_config(ccfg)
    hold = holdout_indices(len(train), ccfg)
    if len(hold) == 0:
        raise InvalidInputError(f"{len(train)} training images are too few to hold out "
                                f"{ccfg['min_holdout']} for the calibration")
    gap = gap_indices([im.cam_from_world for im in train], hold, ccfg)
    say("calibration: fold matcher", 0.0)
    fm = fold_map(cfg, np.union1d(hold, gap), ts, kp_xyz, desc3d, final, views, view_poses,
                  par)
    todo = list(samples(train, hold, ccfg))
    overrides = {"localize": {"min_confidence": 0.0},
                 "pose": {"min_inliers": int(ccfg["min_inliers"])}}
    chunks = [[(img, cam) for (_, img, cam, _), _ in todo[j:j + SAMPLES_PER_TASK]]
              for j in range(0, len(todo), SAMPLES_PER_TASK)]
    say("calibration: localizing", FOLD_SHARE)
    results = []
    # in this process two tasks at once (localizing releases the GIL in SIFT, faiss, the
    # tree kernels and PoseLib); the results and their order are the same either way
    for got in par.imap(_localize_task, chunks, {"fold": fold_arrays(fm),
                                                 "overrides": overrides},
                        threads=2 if par.in_process else 1):
        results.extend(got)
        say("calibration: localizing", FOLD_SHARE + (1 - FOLD_SHARE) * len(results) / len(todo))
    kinds = [kind for (kind, _, _, _), _ in todo]
    errors = [pose_errors(truth, pose) if truth is not None else (math.inf, math.inf)
              for ((_, _, _, truth), _), (_, _, pose, _) in zip(todo, results, strict=True)]
    own = OwnCamera(own_offset(kinds, results, errors, "focal_offset", MAX_FOCAL_BIAS),
                    own_offset(kinds, results, errors, "k1", MAX_K1_BIAS))
    qualities: list[PoseQuality | None] = []
    for success, q, _, others in results:
        # a refused pose counts as none (the calibration learns what the gate lets through),
        # the focal and k1 checks judged against the map's own offsets
        ok = q is not None and others == 0 and (
            success or own_camera_warnings(q, cfg["localize"], own) == 0)
        qualities.append(q if ok else None)
    good = [pe <= GOOD_POSITION_M and re_ <= GOOD_ROTATION_DEG for pe, re_ in errors]
    g, k = np.array(good), np.array(kinds)
    per_kind = {name: {"images": int((k == name).sum()), "good": int(g[k == name].sum())}
                for name in dict.fromkeys(kinds)}
    pos_err, rot_err = (np.array([e[j] for e in errors]) for j in (0, 1))
    cal = fit_calibration(qualities, g, pos_err, rot_err,
                          float(ccfg["regularization"]), float(ccfg["max_false_success"]),
                          {"held_out_training_images": len(hold),
                           "gap_training_images": len(gap), "samples": per_kind},
                          groups=np.array([grp for _, grp in todo]))
    # every sample's evidence and outcome, for inspection and reliability plots
    records = [{"kind": kind, "good": bool(gd), "position_error_m": _num(pe),
                "rotation_error_deg": _num(re_),
                "confidence": cal.probability(q) if q is not None else 0.0,
                "features": q.features() if q is not None else None,
                "position_sigma_m": _num(q.position_sigma_m) if q is not None else None,
                "rotation_sigma_deg": _num(q.rotation_sigma_deg) if q is not None else None}
               for kind, gd, (pe, re_), q in zip(kinds, good, errors, qualities, strict=True)]
    return replace(cal, stats=cal.stats | {"records": records}, focal_bias=own.focal_offset,
                   k1_bias=own.k1)


def own_camera_warnings(q: PoseQuality, lcfg: Mapping[str, Any], own: OwnCamera) -> int:
    """How many of the warnings core.query.camera.exact_check gives from ``q``'s focal and
    k1 fits (``localize`` config ``lcfg``) when judged against ``own``: one for the focal
    length, one for k1."""
    focal = focal_warning(q.focal_offset, q.focal_sigma, float(lcfg["focal_tolerance"]),
                          own.focal_offset) is not None
    radial = k1_warning(q.k1, q.k1_sigma, float(lcfg["k1_tolerance"]), own.k1) is not None
    return int(focal) + int(radial)


def own_offset(kinds: Sequence[str], results: Sequence[tuple[bool, PoseQuality | None,
                                                               Pose | None, int]],
               errors: Sequence[tuple[float, float]], name: str, bound: float) -> float:
    """What the map's own images fit of the intrinsics check's ``name`` (``focal_offset`` or
    ``k1``, core.query.camera.exact_check): the median over the whole-view calibration images
    sent with their own intrinsics (held out, degraded, occluded) whose pose, refused or not,
    is good; 0 with fewer than MIN_BIAS_SAMPLES, clipped to +-``bound``. Their intrinsics are
    the scan's and its images' as written: an offset there is the map's (e.g. colour and
    depth not quite registered, a lens distortion nobody wrote down), not the request's, and
    an exact request is judged against it."""
    off = [getattr(q, name) for kind, (_, q, _, _), (pe, re_) in zip(kinds, results, errors,
                                                                     strict=True)
           if kind in OWN_CAMERA and q is not None and math.isfinite(getattr(q, name))
           and pe <= GOOD_POSITION_M and re_ <= GOOD_ROTATION_DEG]
    if len(off) < MIN_BIAS_SAMPLES:
        return 0.0
    return float(np.clip(np.median(off), -bound, bound))


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None
