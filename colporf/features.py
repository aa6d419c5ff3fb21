"""Feature geometry before the joint optimisation: denser SIFT tracks, then bundle adjustment.

Why this stage exists: COLMAP's mapper keeps the principal point at the image centre, and a
principal-point shift is almost a per-camera rotation (the two differ by x^2/f^2 at the image
border), so neither the photometric term nor two-view epipolar geometry sees it well. Many
multi-view tracks and a robust loss do. DTU scan65, mean rotation error after one BA with focal,
principal point and distortion free: 0.368 deg on the mapper's 3.3k tracks with a squared loss
(COLMAP's), 0.220 with a Cauchy loss, 0.187 on the 7.8k tracks of denser SIFT with a Cauchy loss.

Everything runs on the private database copy; the user's database is never touched.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pycolmap

from . import ColporfError, logger
from .colmap_io import read_matches
from .config import FeatureConfig
from .writer import align_centres, native_stderr_to, triangulate


def matched_pairs(database: Path, rec: pycolmap.Reconstruction) -> list[tuple[str, str]]:
    """Image-name pairs the user's matching verified: the covisibility graph the denser features reuse."""
    return [(rec.images[p.image_id1].name, rec.images[p.image_id2].name) for p in read_matches(database, rec)]


def densify(database: Path, images_dir: Path, rec: pycolmap.Reconstruction, conf: FeatureConfig,
            work: Path, log: Path) -> Path:
    """A new database beside ``database`` with denser SIFT features of the model's images, matched
    and verified on the pairs the original already verified. Images, cameras and ids are kept."""
    pairs = matched_pairs(database, rec)
    dense = work / "database_dense.db"
    with sqlite3.connect(database) as src, sqlite3.connect(dense) as dst:
        src.backup(dst)  # a consistent copy, WAL pages included
    db = pycolmap.Database.open(str(dense))
    try:
        for clear in (db.clear_two_view_geometries, db.clear_matches, db.clear_descriptors, db.clear_keypoints):
            clear()
    finally:
        db.close()
    extract = pycolmap.FeatureExtractionOptions()
    extract.use_gpu, extract.num_threads = False, conf.threads
    extract.sift.max_num_features, extract.sift.peak_threshold = conf.max_features, conf.peak_threshold
    match, verify = pycolmap.FeatureMatchingOptions(), pycolmap.TwoViewGeometryOptions()
    match.use_gpu, match.num_threads = False, conf.threads
    verify.ransac.random_seed = 0
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(work / "pairs.txt")
    (work / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    names = sorted(im.name for im in rec.images.values() if im.has_pose)
    try:
        with native_stderr_to(log):
            pycolmap.extract_features(dense, images_dir, image_names=names, extraction_options=extract,
                                      device=pycolmap.Device.cpu)
            pycolmap.match_image_pairs(dense, matching_options=match, pairing_options=pairing,
                                       verification_options=verify, device=pycolmap.Device.cpu)
    except Exception as e:
        raise ColporfError(f"denser feature extraction/matching failed: {e} (see {log.name})") from None
    db = pycolmap.Database.open(str(dense))
    try:
        n_kp = sum(db.num_keypoints_for_image(i) for i in rec.images if db.exists_image(i))
        n_pairs = db.num_verified_image_pairs()
    finally:
        db.close()
    logger.info("denser SIFT: %d keypoints in %d images, %d verified pairs", n_kp, len(names), n_pairs)
    return dense


def bundle_adjust(rec: pycolmap.Reconstruction, mode: str, threads: int, log: Path) -> pycolmap.Reconstruction:
    """pycolmap's global BA on a copy: poses and points, plus the intrinsics ``mode`` frees
    ('focal-pp': focal and principal point; 'all': distortion too). The result is put back onto
    the input's camera centres by a Sim(3), so its frame is the user's."""
    out, opts = pycolmap.Reconstruction(rec), pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_principal_point = mode != "none"
    opts.refine_extra_params = mode == "all"
    opts.print_summary, opts.ceres.solver_options.num_threads = False, threads
    # robust to the outliers tracks keep; scan65, denser tracks, all free: 0.187 deg vs 0.211 squared
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    with native_stderr_to(log):
        pycolmap.bundle_adjustment(out, opts)
    ids = sorted(i for i, im in rec.images.items() if im.has_pose)
    src = np.stack([out.images[i].projection_center() for i in ids])
    tgt = np.stack([rec.images[i].projection_center() for i in ids])
    out.transform(align_centres(src, tgt, robust=False))
    logger.info("bundle adjustment (%s): mean reprojection error %.3f -> %.3f px", mode,
                rec.compute_mean_reprojection_error(), out.compute_mean_reprojection_error())
    return out


def observations(rec: pycolmap.Reconstruction) -> int:
    return sum(p.track.length() for p in rec.points3D.values())


def prepare(rec: pycolmap.Reconstruction, database: Path, images_dir: Path, mode: str, conf: FeatureConfig,
            work: Path, log: Path) -> tuple[pycolmap.Reconstruction, Path]:
    """The start of the joint optimisation and the database its epipolar term reads.

    Tracks are triangulated with the input poses, then bundle adjustment and re-triangulation
    alternate while the tracks keep growing: from poses a degree or more off the first
    triangulation keeps few, mostly two-view tracks (DTU scan65 from its 1.8 deg linear-init
    cameras: 2.5k observations, and a BA on them makes the poses worse, 4.9 deg), and each round
    with better poses recovers more (30k, then 45k observations: 0.39 deg).
    """
    if conf.densify:
        database = densify(database, images_dir, rec, conf, work, log)
    if not (conf.densify or conf.bundle_adjust):
        return rec, database
    rec = triangulate(rec, database, images_dir, work / "triangulation", log)
    if not conf.bundle_adjust:
        return rec, database
    if rec.num_points3D() == 0:
        raise ColporfError("no 3D point could be triangulated from the matches with the input poses")
    for round_ in range(conf.max_rounds):
        rec = bundle_adjust(rec, mode, conf.threads, log)
        if round_ == conf.max_rounds - 1:
            break
        retri = triangulate(rec, database, images_dir, work / "triangulation", log)
        seen, grown = observations(rec), observations(retri)
        logger.info("re-triangulation: %d -> %d track observations", seen, grown)
        if grown < 1.02 * seen:
            break
        rec = retri
    return rec, database
