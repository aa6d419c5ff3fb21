"""Feature geometry before the joint optimisation: denser SIFT tracks, then bundle adjustment.

Why this stage exists: COLMAP's mapper keeps the principal point at the image centre, and a
principal-point shift is almost a per-camera rotation (the two differ by x^2/f^2 at the image
border), so neither the photometric term nor two-view epipolar geometry sees it well. Many
multi-view tracks and a robust loss do. DTU scan65, mean rotation error after one BA with focal,
principal point and distortion free: 0.368 deg on the mapper's 3.3k tracks with a squared loss
(COLMAP's), 0.220 with a Cauchy loss, 0.187 on the 7.8k tracks of denser SIFT with a Cauchy loss.

Intrinsics are refined per physical camera (:mod:`colporf.colmap.cameras`), only as far as the
evidence supports, and a bundle adjustment that leaves a camera model non-invertible where it
was invertible is undone. Everything runs on the private workspace; the user's database is never
touched.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pycolmap
from tqdm import tqdm

from .. import ColporfError, logger
from ..colmap.cameras import (WITH_K2, CameraGroup, apart_groups, apply_groups, image_observations, intrinsics_change,
                              invertible_fraction, onto_groups, photo_tags, physical_groups, radial_k2, regrouped,
                              set_freedom)
from ..colmap.rigs import non_reference_cameras, rig_freedom, scale_fixed
from ..colmap.workspace import Workspace, registered_ids
from ..colmap.writer import align_centres, check_finite, native_stderr_to, triangulate
from ..cluster import HERE, Pool
from ..config import FeatureConfig
from ..profiling import step
from .guided import guided_match, workspace_guides
from .keypoints import Solved
from .tasks import (empty_copy, extract_task, extraction_options, match_listed, match_task, skeleton, write_features,
                    write_pairs)

DEMOTE = {"all": "focal-pp", "focal-pp": "none"}  # what a camera that ran away frees next


@dataclass
class FeatureResult:
    """The start of the joint optimisation (workspace names), the database its epipolar term
    reads, the camera groups, what happened (for the report) and, after keypoint adjustment, its
    result per node (the refit on all pairs takes what it can from there)."""

    rec: pycolmap.Reconstruction
    database: Path
    groups: list[CameraGroup]
    log: list[dict] = field(default_factory=list)
    adjusted: Solved | None = None  # what keypoint adjustment found per node, where it made ``database``


def dense_database(ws: Workspace, dense: Path) -> pycolmap.Database:
    """``dense``, opened; created as a copy of the workspace database without features or matches
    (under a temporary name, so its existence means it was prepared), or, left by an interrupted
    run, cleared of the last image's keypoints without descriptors and of matches without a
    verified geometry: what a stop between COLMAP's two writes can leave."""
    if not dense.is_file():
        tmp = dense.with_name(dense.name + ".tmp")
        empty_copy(ws.database, tmp)
        os.replace(tmp, dense)
    db = pycolmap.Database.open(str(dense))
    half = [i for i in ws.names if db.exists_keypoints(i) and not db.exists_descriptors(i)]
    for a, b in ws.pairs:
        if db.exists_matches(a, b) and not db.exists_two_view_geometry(a, b):
            db.delete_matches(a, b)
    if half:
        db.close()
        with sqlite3.connect(dense) as con:
            con.executemany("DELETE FROM keypoints WHERE image_id = ?", [(i,) for i in half])
        db = pycolmap.Database.open(str(dense))
    return db


MIN_SIFT_SIZE = 1024  # the pixel budget never takes SIFT below this longest side (a capture of many
# images then costs more, not coarser keypoints)


def sift_image_size(sizes: list[tuple[int, int]], conf: FeatureConfig) -> int:
    """The longest side SIFT runs at: ``conf.max_image_size``, lowered (not below ``MIN_SIFT_SIZE``)
    until the images' pixels at that size, ``sizes`` (w, h) downscaled as COLMAP does, sum to at most
    ``conf.sift_pixels``: extraction time and memory grow with them (16 photos of 12 MP on 2 cores: 90 s
    and 1.4 GiB at 1666 px, 111 s and 2.6 GiB at 2400 px; 30 s at 1024 px), so many large photos do not
    make the stage unbounded."""
    def pixels(side: int) -> float:
        return sum(w * h * min(1.0, side / max(w, h)) ** 2 for w, h in sizes)

    lo, hi = min(MIN_SIFT_SIZE, conf.max_image_size), conf.max_image_size
    if pixels(hi) <= conf.sift_pixels:
        return hi
    while hi - lo > 1:  # the largest side within the budget
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if pixels(mid) <= conf.sift_pixels else (lo, mid)
    return lo


MAX_PEAK_THRESHOLD = 0.05  # the search for a peak threshold stops here (a few hundred features of a 2 MP photo)
PEAK_SAMPLE = 2  # images the peak threshold is searched on
PEAK_STEPS = 4  # extractions of that sample after the first
PEAK_FILL = 0.8  # the sample's mean number of features sought, as a fraction of the cap (most images then fit)


def peak_threshold(count: Callable[[float], float], base: float, cap: int, steps: int = PEAK_STEPS) -> float:
    """The lowest SIFT peak threshold, from ``base`` up, at which ``count(threshold)`` (the sample's
    mean number of features, uncapped; decreasing) is at most ``PEAK_FILL`` x ``cap``. Why: past its
    cap COLMAP drops an image's features of the finest octaves first, the best-localised ones (a DTU
    1600x1200 image at 0.002: 30k features; capped to 12k, median scale 1.46 px against 1.16 for all
    30k), and at the paper's resolution that cost a fifth of the accuracy (DTU scan65 0.136 deg at
    0.002 against 0.114 at 0.0067, 8.9k features an image); a higher threshold keeps the
    highest-contrast features of every scale instead. Regula falsi on log threshold against log
    count, in at most ``steps`` extractions after the first; the lowest threshold seen that fits,
    or, where the count falls too slowly for the steps to reach the target, the highest threshold
    tried (its extra features are then what COLMAP's cap drops: a synthetic capture's images held
    3.9k features at 0.002 and still 2.6k at 0.014, and ``MAX_PEAK_THRESHOLD`` would have left 350)."""
    target = PEAK_FILL * cap
    c = count(base)
    if c <= target:
        return base
    lo, c_lo, hi, c_hi = base, c, MAX_PEAK_THRESHOLD, None
    for _ in range(steps):
        if c_hi is None:  # no count above the target yet: a step as if the count fell as 1 / threshold
            t = min(hi, lo * c_lo / target)
        else:
            w = (np.log(c_lo) - np.log(target)) / (np.log(c_lo) - np.log(max(c_hi, 1.0)))
            t = float(np.exp(np.log(lo) + min(max(w, 0.1), 0.9) * (np.log(hi) - np.log(lo))))
        c = count(t)
        if c > target:
            lo, c_lo = t, c
        else:
            hi, c_hi = t, c
            if c >= 0.85 * target:
                break
    return hi if c_hi is not None else lo


def sample_counts(ws: Workspace, names: list[str], conf: FeatureConfig, size: int,
                  log: Path) -> Callable[[float], float]:
    """``count(threshold)``: the mean number of SIFT features of the images ``names`` at that peak
    threshold, uncapped (each call one extraction into a temporary database)."""
    def count(peak: float) -> float:
        with tempfile.TemporaryDirectory(prefix="colporf-") as tmp, native_stderr_to(log):
            database = Path(tmp) / "sample.db"
            pycolmap.extract_features(database, ws.images, image_names=names,
                                      extraction_options=extraction_options(conf, size, 10**7, peak),
                                      device=pycolmap.Device.cpu)
            db = pycolmap.Database.open(str(database))
            try:
                return float(np.mean([db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()]))
            finally:
                db.close()
    return count


MIN_MATCH_FEATURES = 1024  # the matching work budget never takes the features per image below this


def match_features(num_pairs: int, conf: FeatureConfig) -> int:
    """SIFT features per image for matching ``num_pairs`` pairs: the cap, lowered so that the
    features squared (``match_budget``) and, for many pairs, the features (``match_work``) summed
    over the pairs stay bounded, since matching time grows with both (mouse, 1216 pairs of
    1920x1440 photos at ~5.4k features: 0.17 s per pair on 2 cores)."""
    n = max(num_pairs, 1)
    return int(min(conf.max_features, np.sqrt(conf.match_budget / n), max(conf.match_work / n, MIN_MATCH_FEATURES)))


@step("denser SIFT")
def densify(ws: Workspace, conf: FeatureConfig, dense: Path, log: Path, show_progress: bool,
            pool: Pool = HERE) -> Path:
    """``dense``: a database with denser SIFT features of the registered images, matched and
    verified on the pairs the user's database verified (so its cost grows with those pairs).
    Extraction and matching run in chunks, for progress with a time estimate, here or on ``pool``'s
    cluster; what ``dense`` already holds (left by an interrupted run) is not done again."""
    db = dense_database(ws, dense)
    try:
        todo_images = [i for i in registered_ids(ws.rec) if not db.exists_keypoints(i)]
        todo_pairs = [(a, b) for a, b in ws.pairs if not db.exists_two_view_geometry(a, b)]
    finally:
        db.close()
    pairs = ws.pairs
    if len(todo_images) < len(ws.names) or len(todo_pairs) < len(pairs):
        logger.info("denser SIFT: resuming with %d of %d images and %d of %d pairs left", len(todo_images),
                    len(ws.names), len(todo_pairs), len(pairs))
    ids = registered_ids(ws.rec)
    cams = [ws.rec.cameras[ws.rec.images[i].camera_id] for i in ids]
    size = sift_image_size([(c.width, c.height) for c in cams], conf)
    n_features = match_features(len(pairs), conf)
    sample = [ws.rec.images[ids[(2 * k + 1) * len(ids) // (2 * PEAK_SAMPLE)]].name for k in range(PEAK_SAMPLE)]
    try:
        with step("SIFT peak threshold"):
            peak = peak_threshold(sample_counts(ws, sorted(set(sample)), conf, size, log), conf.peak_threshold,
                                  n_features) if todo_images else conf.peak_threshold
    except Exception as e:
        raise ColporfError(f"denser feature extraction failed: {e} (see {log.name})") from None
    logger.info("denser SIFT: up to %d features per image at <= %d px, peak threshold %.4g, matched on %d verified"
                " pairs", n_features, size, peak, len(pairs))
    names = [ws.rec.images[i].name for i in todo_images]
    chunks = [names[k:k + conf.chunk_images] for k in range(0, len(names), conf.chunk_images)]
    try:  # COLMAP's log goes to the log file around each call; the progress bars stay on the terminal
        with step("SIFT extraction"):
            if not pool.remote:
                extract = extraction_options(conf, size, n_features, peak)
                for _ in pool.map(lambda chunk: _extract_here(dense, ws.images, chunk, extract, log), chunks,
                                  desc="SIFT extraction", show_progress=show_progress):
                    pass
            else:
                ids = {ws.rec.images[i].name: i for i in todo_images}
                for _, found in pool.map(extract_task, chunks, conf, size, n_features, peak, desc="SIFT extraction",
                                         load=lambda chunk: {n: (ws.images / n).read_bytes() for n in chunk},
                                         show_progress=show_progress):
                    _write(dense, lambda db: write_features(db, ids, found))
    except Exception as e:
        raise ColporfError(f"denser feature extraction failed: {e} (see {log.name})") from None
    match_pairs(ws, dense, guided_first(ws, dense, todo_pairs, conf, log, show_progress), conf, log, show_progress,
                pool=pool)
    db = pycolmap.Database.open(str(dense))
    try:
        n_kp = sum(db.num_keypoints_for_image(i) for i in ws.names if db.exists_keypoints(i))
        n_pairs = db.num_verified_image_pairs()
    finally:
        db.close()
    logger.info("denser SIFT: %d keypoints in %d images, %d of %d pairs verified", n_kp, len(ws.names), n_pairs,
                len(pairs))
    return dense


def _extract_here(dense: Path, images: Path, names: list[str], extract: pycolmap.FeatureExtractionOptions,
                  log: Path) -> None:
    with native_stderr_to(log):
        pycolmap.extract_features(dense, images, image_names=names, extraction_options=extract,
                                  device=pycolmap.Device.cpu)


def _write(database: Path, write: Callable[[pycolmap.Database], None]) -> None:
    db = pycolmap.Database.open(str(database))
    try:
        write(db)
    finally:
        db.close()


@step("matching and verification")
def match_pairs(ws: Workspace, database: Path, pairs: list[tuple[int, int]], conf: FeatureConfig, log: Path,
                show_progress: bool, desc: str = "matching (verified pairs)", pool: Pool = HERE) -> None:
    """Match and verify ``pairs`` in ``database`` (its keypoints and descriptors), in chunks with a
    progress bar, here or on ``pool``'s cluster (each task sent the features of its pairs' images)."""
    chunks = [pairs[k:k + conf.chunk_pairs] for k in range(0, len(pairs), conf.chunk_pairs)]
    try:
        if not pool.remote:
            for _ in pool.map(lambda chunk: _match_here(ws, database, chunk, conf, log), chunks, desc=desc,
                              show_progress=show_progress):
                pass
            return

        def load(chunk: list[tuple[int, int]]) -> tuple[list[tuple[int, int]], dict]:
            db = pycolmap.Database.open(str(database))
            try:
                return chunk, {i: (db.read_keypoints(i), db.read_descriptors(i)) for i in sorted({*sum(chunk, ())})}
            finally:
                db.close()

        base = pool.share(skeleton(ws.database))
        for _, results in pool.map(match_task, chunks, base, conf, load=load, desc=desc, show_progress=show_progress):
            _write(database, lambda db: write_pairs(db, results))
    except Exception as e:
        raise ColporfError(f"feature matching failed: {e} (see {log.name})") from None


def _match_here(ws: Workspace, database: Path, chunk: list[tuple[int, int]], conf: FeatureConfig, log: Path) -> None:
    with native_stderr_to(log):
        names = [(ws.rec.images[a].name, ws.rec.images[b].name) for a, b in chunk]
        match_listed(database, ws.root / "pairs.txt", names, conf)


def guided_first(ws: Workspace, database: Path, pairs: list[tuple[int, int]], conf: FeatureConfig, log: Path,
                 show_progress: bool, desc: str = "guided matching (verified pairs)") -> list[tuple[int, int]]:
    """With ``conf.guided``, the ``pairs`` matched and verified near their epipolar lines
    (:mod:`colporf.features.guided`) in ``database``; the pairs left for COLMAP's matcher."""
    if not conf.guided or not pairs:
        return pairs
    names = {i: ws.rec.images[i].name for i in ws.names}
    return guided_match(database, pairs, workspace_guides(ws, conf.guided_band_px), names, conf,
                        ws.root / "pairs.txt", log, show_progress, desc)


def with_heldout_pairs(ws: Workspace, database: Path, out: Path, conf: FeatureConfig, log: Path,
                       show_progress: bool, pool: Pool = HERE) -> Path:
    """``out``: a copy of the denser ``database`` (keypoints with their descriptors) in which the
    held-out pairs are matched and verified too, for the refit on all pairs once every stage is
    decided. Redone whole if an interrupted run left one."""
    tmp = out.with_name(out.name + ".tmp")
    shutil.copyfile(database, tmp)
    held = [(p.image_id1, p.image_id2) for p in ws.heldout]
    match_pairs(ws, tmp, guided_first(ws, tmp, held, conf, log, show_progress, "guided matching (held-out pairs)"),
                conf, log, show_progress, desc="matching (held-out pairs)", pool=pool)
    os.replace(tmp, out)
    return out


# ceres stops once a step lowers the cost by less than this fraction (COLMAP's global BA: 0, on to the
# gradient tolerance). The steps it leaves out barely move the result: the default refine of DTU scan65
# 0.1283 against 0.1279 deg in 0.74x the time, of the bundled scene 0.00936 against 0.00940 deg, tank's
# held-out Sampson 0.8000 against 0.8002 px in 0.81x the time (2026-12-19). 1e-5 against 1e-6: one BA of
# 1000 images' written model (1.95M observations in tracks 34 views long, 20 s an iteration) 17 against 42
# iterations, the rotations within 0.00007 deg on average; DTU scan65 0.1276 against 0.1283 deg, the bundled
# scene 0.0094 against 0.0093, tank 0.8002 against 0.8016 px (2026-12-25)
BA_FUNCTION_TOLERANCE = 1e-5


def _solve(rec: pycolmap.Reconstruction, free: str, constant: set[int], threads: int,
           free_sensors: set[int]) -> None:
    """One pycolmap BA (Cauchy loss) on ``rec`` in place: frame poses and points, plus what ``free``
    says for every camera not in ``constant``, and the sensor_from_rig of the rig sensors (camera
    ids) in ``free_sensors``. Gauge: where fixed rigs fix the scale (:func:`colporf.colmap.rigs.scale_fixed`),
    one frame's pose (fixing a second camera's distance too would impose the start's scale against
    the rig's); else COLMAP's two cameras."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_principal_point = free != "none"
    opts.refine_extra_params = free == "all"
    opts.refine_sensor_from_rig = bool(free_sensors)
    opts.print_summary, opts.ceres.solver_options.num_threads = False, threads
    opts.ceres.solver_options.function_tolerance = BA_FUNCTION_TOLERANCE
    # robust to the outliers tracks keep; scan65, denser tracks, all free: 0.187 deg vs 0.211 squared
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    for cam_id in constant:
        config.set_constant_cam_intrinsics(cam_id)
    if free_sensors:  # the other sensors keep their sensor_from_rig
        for cam_id in non_reference_cameras(rec) - free_sensors:
            config.set_constant_sensor_from_rig_pose(rec.cameras[cam_id].sensor_id)
    if scale_fixed(rec) and not free_sensors:
        config.set_constant_rig_from_world_pose(min(rec.reg_frame_ids()))
    else:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()


def implausible(g: CameraGroup, after: pycolmap.Camera) -> str:
    """Why a bundle adjustment's camera for group ``g`` is not believable, or ''."""
    before = g.initial
    df, dpp = intrinsics_change(before, after)
    if not np.all(np.isfinite(after.params)):
        return "non-finite parameters"
    if abs(df) > g.focal_tolerance:
        return f"focal length {100 * df:+.1f} %"
    if dpp > g.pp_tolerance * np.hypot(before.width, before.height):
        return f"principal point moved {dpp:.1f} px"
    if invertible_fraction(after) < invertible_fraction(before) - 1e-9:
        return "distortion no longer invertible over the image"
    return ""


@step("bundle adjustment")
def bundle_adjust(rec: pycolmap.Reconstruction, groups: list[CameraGroup], threads: int,
                  log: Path, free_sensors: set[int] = frozenset()) -> pycolmap.Reconstruction:
    """Global BA of ``rec`` with each camera group's parameters shared and freed as far as its
    ``free`` says; the result has ``rec``'s layout and frame (a Sim(3) onto its camera centres),
    and no points. A group whose parameters run away (focal length, principal point beyond its
    tolerance, or a distortion that stops being invertible) frees less (a k2 it gained first,
    then :data:`DEMOTE`) and the BA is redone. The rig sensors (camera ids) in ``free_sensors``
    refine their sensor_from_rig; where rigs fix the scale, the alignment is rigid."""
    while True:
        grouped = regrouped(rec, groups)
        error_before = reprojection_errors(grouped)
        with native_stderr_to(log):
            # focal length and principal point first, distortion then from there (a warm start; on tank's
            # physical camera, started without distortion, freeing it still runs away and is demoted)
            steps = [(t, members) for t, members in (("focal-pp", ("focal-pp", "all")), ("all", ("all",)))
                     if any(g.free in members for g in groups)] or [("none", ())]
            for tier, members in steps:
                _solve(grouped, tier, {g.camera_ids[0] for g in groups if g.free not in members}, threads,
                       free_sensors)
        bad = [(g, why) for g in groups if g.free != "none"
               for why in [implausible(g, grouped.cameras[g.camera_ids[0]])] if why]
        if not bad:
            break
        for g, why in bad:
            if g.camera.model_name == WITH_K2.get(g.initial.model_name):  # k2 added by this stage goes first
                g.camera, then = radial_k2(g.camera, add=False), "again without k2"
            else:
                g.free = DEMOTE[g.free]
                then = ("its intrinsics stay fixed" if g.free == "none" else
                        "again with focal length and principal point only")
            logger.warning("bundle adjustment: camera %d (%d images) ran away (%s); %s", g.camera_ids[0],
                           len(g.image_ids), why, then)
    out = apply_groups(rec, grouped, groups)
    ids = registered_ids(rec)
    src = np.stack([out.images[i].projection_center() for i in ids])
    tgt = np.stack([rec.images[i].projection_center() for i in ids])
    out.transform(align_centres(src, tgt, robust=False, scale=not scale_fixed(rec)))
    logger.info("bundle adjustment: mean reprojection error %s -> %s", describe_errors(error_before),
                describe_errors(reprojection_errors(grouped)))
    return out


# A bundle adjustment leaves a few points far off (259k points of 1000 images: 261 beyond 100 px, one at
# 1e154 px, the poses sound), which the next triangulation drops; a mean over them says nothing
FAR_OFF_PX = 10.0


def reprojection_errors(rec: pycolmap.Reconstruction) -> np.ndarray:
    """Each point's mean reprojection error (px)."""
    rec.update_point_3d_errors()
    return np.fromiter((p.error for p in rec.points3D.values()), np.float64, rec.num_points3D())


def describe_errors(err: np.ndarray) -> str:
    near = err[err <= FAR_OFF_PX]
    mean = near.mean() if len(near) else float("nan")
    return f"{mean:.3f} px ({len(err) - len(near)} points beyond {FAR_OFF_PX:g} px)"


LAYOUTS = ("physical", "apart", "own")  # how COLMAP's cameras become the groups a bundle adjustment refines


def camera_groups(ws: Workspace, rec: pycolmap.Reconstruction, layout: str) -> list[CameraGroup]:
    """The physical cameras the photos say took ``rec``'s images (``physical``:
    :func:`physical_groups`, EXIF read from the workspace's links to them), or every COLMAP camera
    alone (``apart``, and ``own``, which lets each refine its intrinsics from its own images)."""
    ids = registered_ids(rec)
    if layout == "physical":
        return physical_groups(rec, ids, {i: photo_tags(ws.images / rec.images[i].name) for i in ids})
    return apart_groups(rec, ids)


def observations(rec: pycolmap.Reconstruction) -> int:
    return sum(p.track.length() for p in rec.points3D.values())


def adjust(ws: Workspace, database: Path, mode: str, conf: FeatureConfig, log: Path, show_progress: bool,
           layout: str = "physical", start: pycolmap.Reconstruction | None = None,
           may_continue: Callable[[float], bool] = lambda seconds: True) -> FeatureResult:
    """The start of the joint optimisation: tracks from ``database`` and bundle adjustment.

    Tracks are triangulated with the input poses, then bundle adjustment and re-triangulation
    alternate while the tracks keep growing: from poses a degree or more off the first
    triangulation keeps few, mostly two-view tracks (DTU scan65 from its 1.8 deg linear-init
    cameras: 2.5k observations, and a BA on them makes the poses worse, 4.9 deg), and each round
    with better poses recovers more (30k, then 45k observations: 0.39 deg). ``layout`` (see
    :func:`camera_groups`) ``physical`` refines the photos' physical cameras as one each, with
    every image whose camera changes posed again first (:func:`colporf.colmap.cameras.onto_groups`);
    ``apart`` every COLMAP camera alone, ``own`` likewise but a camera seen in a single image may
    refine its intrinsics too (``conf.min_images`` 1: phone photos whose crop or focus differs per
    image).
    ``start`` (workspace names, the input's layout) replaces the input poses and cameras as the
    starting point: a second pass on adjusted keypoints continues from the first pass's result.
    ``may_continue(seconds)`` says whether a round after the first, expected to take as long as the
    last, may start (the run's time budget).
    """
    rec = ws.rec if start is None else start
    groups = camera_groups(ws, rec, layout)
    freedom = (mode, 1 if layout == "own" else conf.min_images, conf.min_obs_focal, conf.min_obs_distortion)
    set_freedom(groups, image_observations(rec), *freedom)  # the input's tracks, until the stage has its own
    if not (conf.densify or conf.bundle_adjust):
        return FeatureResult(rec, database, groups)
    t0 = time.perf_counter()
    tri = triangulate(rec, database, None, ws.root / "triangulation", log)
    history = [{"round": 0, "observations": observations(tri), "seconds": time.perf_counter() - t0}]
    logger.info("triangulation with the input poses: %d points, %d observations", tri.num_points3D(),
                observations(tri))
    if not conf.bundle_adjust:
        check_finite(tri, "the feature stage")
        return FeatureResult(tri, database, groups, history)
    if tri.num_points3D() == 0:
        raise ColporfError("no 3D point could be triangulated from the matches with the input poses")
    if any(not np.allclose(rec.cameras[c].params, g.member(c).params) for g in groups for c in g.camera_ids):
        tri = triangulate(onto_groups(tri, groups), database, None, ws.root / "triangulation", log)
        logger.info("triangulation with the group cameras: %d points, %d observations", tri.num_points3D(),
                    observations(tri))
    set_freedom(groups, image_observations(tri), *freedom)
    for g in groups:
        if conf.radial_k2 and g.free == "all":
            g.camera = radial_k2(g.camera, add=True)
    free_sensors = rig_freedom(tri, conf.min_images if conf.refine_rigs else None)
    n_shared = sum(len(g.camera_ids) > 1 for g in groups)
    logger.info("cameras: %d COLMAP cameras as %d groups (%d shared); refined: %s", len(rec.cameras), len(groups),
                n_shared, ", ".join(f"{t} {sum(g.free == t for g in groups)}" for t in ("all", "focal-pp", "none")))
    rounds = tqdm(range(conf.max_rounds), desc="bundle adjustment rounds", disable=not show_progress,
                  dynamic_ncols=True)
    for round_ in rounds:
        posed = bundle_adjust(tri, groups, conf.threads, log, free_sensors)
        retri = triangulate(posed, database, None, ws.root / "triangulation", log)
        seen, grown = observations(tri), observations(retri)
        history.append({"round": round_ + 1, "observations": grown, "seconds": time.perf_counter() - t0})
        logger.info("round %d: re-triangulation %d -> %d track observations", round_ + 1, seen, grown)
        if grown < 0.99 * seen:  # the round lost tracks: keep the previous one
            break
        tri = retri
        if grown < 1.02 * seen:
            break
        if not may_continue(history[-1]["seconds"] - history[-2]["seconds"]):
            history[-1]["stopped_by"] = "time budget"
            break
    rounds.close()
    check_finite(tri, "the feature stage")  # a NaN never reaches the joint stage or a written model
    return FeatureResult(tri, database, groups, history)
