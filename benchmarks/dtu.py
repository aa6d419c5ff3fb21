#!/usr/bin/env python
"""DTU scan65 pose-accuracy benchmark (issue 3): COLMAP -> baselines -> colporf rows vs the calibration.

    python benchmarks/dtu.py --short            # rows U, K, P4, P1 at the default budget, < 15 min on 2 CPU cores
    python benchmarks/dtu.py --rows U,K         # the opponent's table (below) at 800x600
    python benchmarks/dtu.py --full --rows U,K  # the same at the paper's resolution, 1600x1200 (../shared/data/dtu_scan65_full)
    python benchmarks/dtu.py --quick --work /tmp/dq   # the same rows on a stand-in, 20 iterations (seconds)
    python benchmarks/dtu.py --scene /tmp/colporf-plain --rows U,K --work /tmp/dp   # the plain scene's table
    python benchmarks/dtu.py --rows U,P1,P2,P3,P4,P4F,L4,L4F --iters 1000 --threads 2

Rows: U is the user's command (colporf defaults from the SfM model); K the same with the GT PINHOLE put into
the model and kept (``--refine-intrinsics none``, the paper's protocol). P1-P4 are the paper's ablation
under its conditions (GT PINHOLE put into the model, intrinsics fixed, joint optimisation only, no
feature stage); P4F and L4F add colporf's feature stage (denser SIFT + BA) to P4 and to L4 (P4 from
the noisy linear-init cameras).

The stand-in (``--quick``, so that the script cannot rot unseen): the bundled scene's 24 views and
exact poses written in DTU's layout (``images/``, ``cameras_800x600.npz`` at the images' own size,
``cameras_linear_init.npz`` at twice it with 2 deg noise, ``mask/`` from the ray tracer), through
the same code.

Cached in --work: the SfM (pycolmap: CPU SIFT, exhaustive matching, one SIMPLE_RADIAL camera, incremental
mapping, 1 thread, fixed seeds), ``gt/`` (calibration poses in DTU mm, GT PINHOLE), start models, runs.
Pixels: ``cameras_800x600.npz`` puts integer coordinates at pixel centres, COLMAP the first centre at
(0.5, 0.5): cx_colmap = cx_npz + 0.5 (and cy); ``sampson_check`` tests this on the verified matches.
Protocol P rows put the GT PINHOLE into the model; the database keypoints stay raw SIFT positions (SfM's
SIMPLE_RADIAL k is small here). Error-vs-iteration curves and the time to 0.2 deg use the poses colporf
logs every ``log_every`` iterations (benchmarks/trajectory.py), scored like ``colporf.evaluate``; the
first point is the start of the joint optimisation, after the feature stage.

The opponent (issue 35): one pycolmap bundle adjustment of the SfM model on its own tracks, run to
convergence, intrinsics freed: with the SfM's own camera and squared or Cauchy loss, and with the camera
turned into PINHOLE (fx, fy apart); with the GT intrinsics given and kept: squared and Cauchy. The closing
table puts colporf's U against the best freed BA and its K against the best given BA (the ratio: < 1 wins).

What the calibration is worth as the judge: every model's cameras (the calibration's, the SfM's, the plain BAs',
colporf's rows') scored on every verified match by their Sampson distance, no points fitted. On the stand-in
(exact poses) the truth scores lowest and the fitted models 0.1-1.1 % above it; a reference that scores above
the fitted models disagrees with the images by more than fitting explains. Whether its poses or only its camera
do: the calibration's poses held and a camera (RADIAL, PINHOLE fx fy, OPENCV) refitted to them on the first
colporf row's points; for scale, that row's own poses with every camera turned 0.02 deg the same way. Then its points
in two random halves, each bundle-adjusted alone: how far apart two estimates from halves of the evidence land.
"""

from __future__ import annotations

import json
import resource
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import colporf  # noqa: F401  first: it loads the system zlib before pycolmap (see colporf/__init__.py)
import click
import cv2
import numpy as np
import pycolmap

from colporf import ColporfError
from colporf.colmap.colmap_io import read_matches, read_model
from colporf.colmap.workspace import HeldOutPair
from colporf.colmap.writer import align_centres, triangulate, updated_model
from colporf.evaluate import evaluate, perturb
from colporf.features.evidence import heldout_distances, point_halves
from camera_models import bundle_adjust, start_params, with_model
from scenes import BUNDLED, DTU, DTU_FULL, make_scene
from trajectory import refine_logged, time_to

COLMAP_SHIFT = 0.5  # px: COLMAP image coordinates = npz (integer = pixel centre) coordinates + 0.5
Cameras = dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # name -> (K npz convention, R, t)


@dataclass(frozen=True)
class Row:
    """One colporf configuration of the benchmark."""
    start: str  # "sfm" (the SfM model as is), "sfm_gtK" (SfM poses, GT PINHOLE), "linear_gtK"
    pose_model: str
    intrinsics: str
    epipolar: bool
    features: bool  # colporf's feature stage (denser SIFT + BA) before the joint optimisation
    label: str


ROWS = {
    "U": Row("sfm", "porf", "default", True, True, "U: colporf defaults, SfM intrinsics refined"),
    "K": Row("sfm_gtK", "porf", "none", True, True, "K: colporf defaults, GT intrinsics given"),
    "P1": Row("sfm_gtK", "per-frame", "none", False, False, "P1: GT K, per-frame, no epipolar"),
    "P2": Row("sfm_gtK", "porf", "none", False, False, "P2: GT K, PoRF, no epipolar"),
    "P3": Row("sfm_gtK", "per-frame", "none", True, False, "P3: GT K, per-frame + epipolar"),
    "P4": Row("sfm_gtK", "porf", "none", True, False, "P4: GT K, PoRF + epipolar"),
    "P4F": Row("sfm_gtK", "porf", "none", True, True, "P4F: GT K, feature stage + P4"),
    "L4": Row("linear_gtK", "porf", "none", True, False, "L4: GT K, P4 from linear init"),
    "L4F": Row("linear_gtK", "porf", "none", True, True, "L4F: GT K, feature stage + P4, linear init"),
}
ABLATION = ("P1", "P2", "P3", "P4")
QUICK_ROWS = ("U", "K", "P4", "P1")
SHORT_ITERS = 500  # the default budget; 4 rows x (~0.24 s/iter at 1 torch thread + ~40 s feature stage for U, K)
QUICK_ITERS = 20
REFITS = {"RADIAL": "RADIAL", "PINHOLE": "PINHOLE fx fy", "OPENCV": "OPENCV"}  # cameras fitted to the calibration's poses
TURN_DEG = 0.02  # the scale of the check against the images: what a turn this small of every camera costs


def decompose(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P (3x4, any scale and sign) = s K [R | t]: K with K[2,2] = 1 and positive diagonal, det R = +1."""
    K, R, C = cv2.decomposeProjectionMatrix(P)[:3]
    C = C[:3, 0] / C[3, 0]
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    R = -R if np.linalg.det(R) < 0 else R
    K, t = K / K[2, 2], -R @ C
    Pn = (K @ np.hstack([R, t[:, None]])).ravel()
    s = float(P.ravel() @ Pn / (Pn @ Pn))
    assert np.abs(P.ravel() - s * Pn).max() < 1e-6 * np.abs(P).max(), "decomposition does not reproduce P"
    return K, R, t


def image_names(data: Path) -> list[str]:
    """The views in order: world_mat_i belongs to the i-th name (DTU: 000000.jpg ... 000048.jpg)."""
    return sorted(p.name for p in (data / "images").iterdir() if p.suffix.lower() in (".jpg", ".png"))


def image_size(data: Path) -> tuple[int, int]:
    h, w = cv2.imread(str(data / "images" / image_names(data)[0])).shape[:2]
    return w, h


def load_cameras(path: Path, half: bool, names: list[str]) -> Cameras:
    """image name -> (K at the images' size, npz convention; world-to-camera R, t in mm)."""
    d, out = np.load(path), {}
    for i, name in enumerate(names):
        K, R, t = decompose(d[f"world_mat_{i}"][:3].astype(np.float64))
        if half:  # 1600x1200 -> 800x600, both with integer = pixel centre
            K = np.diag([0.5, 0.5, 1.0]) @ K
            K[:2, 2] -= 0.25
        out[name] = (K, R, t)
    return out


def pinhole(K: np.ndarray, camera_id: int, size: tuple[int, int]) -> pycolmap.Camera:
    """A COLMAP PINHOLE camera from an npz-convention K (its skew, ~1e-4 px, is dropped)."""
    params = [K[0, 0], K[1, 1], K[0, 2] + COLMAP_SHIFT, K[1, 2] + COLMAP_SHIFT]
    return pycolmap.Camera(model="PINHOLE", width=size[0], height=size[1], params=params, camera_id=camera_id)


def write_standin(dest: Path, scene: Path = BUNDLED) -> Path:
    """``scene`` (the bundled scene's layout: images/, gt/) in DTU's layout (see the module
    docstring); built once. Masks only for the bundled scene, whose geometry the tracer holds."""
    if (dest / "mask").is_dir():
        return dest
    ms, tmp = make_scene(), dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    (tmp / "mask").mkdir()
    gt = pycolmap.Reconstruction(str(scene / "gt"))
    rng, mats, lin = np.random.default_rng(0), {}, {}
    for i, im in enumerate(sorted(gt.images.values(), key=lambda im: im.name)):
        cam = gt.cameras[im.camera_id]
        K = cam.calibration_matrix().copy()
        K[:2, 2] -= COLMAP_SHIFT
        pose = im.cam_from_world()
        R, t = pose.rotation.matrix(), pose.translation
        mats[f"world_mat_{i}"] = np.vstack([K @ np.c_[R, t], [0, 0, 0, 1]])
        noise = pycolmap.Rotation3d(rng.normal(size=3) * np.deg2rad(2.0) / np.sqrt(3)).matrix()
        K2 = K.copy()  # at twice the size: what load_cameras(half=True) halves back
        K2[:2, 2] += 0.25
        K2 = np.diag([2.0, 2.0, 1.0]) @ K2
        lin[f"world_mat_{i}"] = np.vstack([K2 @ np.c_[noise @ R, noise @ t], [0, 0, 0, 1]])
        shutil.copyfile(scene / "images" / im.name, tmp / "images" / f"{i:06d}.png")
        if scene != BUNDLED:
            continue
        col, row = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        rays = cam.cam_from_img(np.c_[col.ravel(), row.ravel()])
        d = np.c_[rays, np.ones(len(rays))] @ R  # world directions (R^T applied to each row)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        _, _, idx = ms.trace(np.broadcast_to(im.projection_center(), d.shape), d)
        cv2.imwrite(str(tmp / "mask" / f"{i:03d}.png"), np.where(idx.reshape(col.shape) >= 1, 255, 0).astype(np.uint8))
    np.savez(tmp / "cameras_800x600.npz", **mats)
    np.savez(tmp / "cameras_linear_init.npz", **lin)
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)
    return dest


def build_sfm(work: Path, images: Path, threads: int = 1) -> dict:
    """database.db + sparse/0 (the largest model), built once; returns the build timings. SIFT and
    matching on ``threads`` threads (the same features and matches), the mapper on one (its result
    depends on the order)."""
    sparse, db, timing = work / "sparse" / "0", work / "database.db", work / "sfm_timing.json"
    if (sparse / "images.bin").is_file():
        return json.loads(timing.read_text()) if timing.is_file() else {}
    work.mkdir(parents=True, exist_ok=True)
    for p in (db, work / "mapper", work / "sparse"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    pycolmap.set_random_seed(0)
    t0, t = time.perf_counter(), {}
    reader, extract = pycolmap.ImageReaderOptions(), pycolmap.FeatureExtractionOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    extract.num_threads, extract.use_gpu = threads, False
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extract, device=pycolmap.Device.cpu)
    t["extract_s"] = time.perf_counter() - t0
    match, verify = pycolmap.FeatureMatchingOptions(), pycolmap.TwoViewGeometryOptions()
    match.num_threads, match.use_gpu = threads, False
    verify.ransac.random_seed = 0
    pycolmap.match_exhaustive(db, matching_options=match, verification_options=verify, device=pycolmap.Device.cpu)
    t["match_s"] = time.perf_counter() - t0 - t["extract_s"]
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = opts.mapper.num_threads = 1
    opts.random_seed = opts.mapper.random_seed = 0
    recs = pycolmap.incremental_mapping(db, images, work / "mapper", options=opts)
    tmp = work / "sparse" / "0.tmp"
    tmp.mkdir(parents=True)
    max(recs.values(), key=lambda r: r.num_reg_images()).write_binary(str(tmp))
    tmp.rename(sparse)
    shutil.rmtree(work / "mapper")
    t.update(map_s=time.perf_counter() - t0 - t["extract_s"] - t["match_s"], num_models=len(recs))
    timing.write_text(json.dumps(t, indent=1))
    return t


def build_gt(work: Path, gt: Cameras, size: tuple[int, int]) -> pycolmap.Reconstruction:
    """gt/: calibration poses, GT PINHOLE (one shared camera if all K agree to 0.01 px), database ids."""
    db = pycolmap.Database.open(str(work / "database.db"))
    ids = {im.name: im.image_id for im in db.read_all_images()}
    db.close()
    rec, Ks = pycolmap.Reconstruction(), np.stack([K for K, _, _ in gt.values()])
    shared = float(np.abs(Ks - Ks.mean(0)).max()) < 0.01
    if shared:
        rec.add_camera_with_trivial_rig(pinhole(Ks.mean(0), 1, size))
    for name, image_id in sorted(ids.items()):
        K, R, t = gt[name]
        if not shared:
            rec.add_camera_with_trivial_rig(pinhole(K, image_id, size))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1 if shared else image_id,
                                                        image_id=image_id), pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    (work / "gt").mkdir(exist_ok=True)
    rec.write_binary(str(work / "gt"))
    return rec


def with_camera(rec: pycolmap.Reconstruction, cam: pycolmap.Camera) -> pycolmap.Reconstruction:
    """A copy of ``rec`` whose every camera gets ``cam``'s model and parameters."""
    out = pycolmap.Reconstruction(rec)
    for c in out.cameras.values():
        c.model, c.params = cam.model, cam.params
    return out


def opponent(sfm: pycolmap.Reconstruction, gt_cam: pycolmap.Camera) -> dict[str, tuple[str, pycolmap.Reconstruction]]:
    """The plain BAs a user can run in seconds: name -> ("freed" or "given", the adjusted model)."""
    cam = sfm.cameras[next(iter(sfm.cameras))]
    pinhole_start = with_model(sfm, "PINHOLE", start_params(cam, "PINHOLE"))
    given = with_camera(sfm, gt_cam)
    return {"BA L2, SfM camera": ("freed", bundle_adjust(sfm, loss="TRIVIAL", threads=1)),
            "BA Cauchy, SfM camera": ("freed", bundle_adjust(sfm, threads=1)),
            "BA L2, PINHOLE fx fy": ("freed", bundle_adjust(pinhole_start, loss="TRIVIAL", threads=1)),
            "BA Cauchy, PINHOLE fx fy": ("freed", bundle_adjust(pinhole_start, threads=1)),
            "BA L2, GT K kept": ("given", bundle_adjust(given, False, False, False, loss="TRIVIAL", threads=1)),
            "BA Cauchy, GT K kept": ("given", bundle_adjust(given, False, False, False, threads=1))}


def verified_matches(db_path: Path, image_ids: list[int]) -> list[HeldOutPair]:
    """The inlier keypoints of every verified pair between ``image_ids`` (colporf's reader)."""
    m = read_matches(db_path, image_ids)
    return [HeldOutPair(i, j, m.keypoints[i][k[:, 0]], m.keypoints[j][k[:, 1]]) for (i, j), k in zip(m.pairs, m.index)]


def against_the_images(db_path: Path, models: dict[str, pycolmap.Reconstruction]) -> tuple[dict[str, float], int, int]:
    """Mean Sampson distance (px, capped as colporf's held-out gate caps it) of every verified match
    under each model's poses and cameras, no points fitted: how well each explains the images' own
    two-view geometry. A model fitted to these matches has 6 pose parameters per image against
    1400 (scan65 at 800x600) to 3600 (1600x1200) matches per image, so fitting alone lowers it by
    well under 1 %; a reference farther above the fitted models than that disagrees with the images.
    Pairs of images that some model leaves unposed are left out. Returns the means, the images
    scored and the matches scored."""
    posed = set.intersection(*({i for i, im in m.images.items() if im.has_pose} for m in models.values()))
    d = heldout_distances(models, verified_matches(db_path, sorted(posed)))
    return {k: float(v.mean()) for k, v in d.items()}, len(posed), len(next(iter(d.values())))


def halves(rec: pycolmap.Reconstruction, gt_rec: pycolmap.Reconstruction, seed: int = 0) -> dict:
    """The model's tracks split into two random halves of its points, each bundle-adjusted alone
    (Cauchy, its camera freed): their rotation difference from each other is the estimate's own
    noise (about twice that of the whole, which has twice the evidence), against their error from
    the calibration."""
    parts = [bundle_adjust(part, threads=1) for part in point_halves(rec, seed)]
    return {"half_vs_half_deg": evaluate(parts[0], parts[1])["rotation_deg"]["mean"],
            "halves_vs_calibration_deg": [evaluate(p, gt_rec)["rotation_deg"]["mean"] for p in parts]}


def held_poses(rec: pycolmap.Reconstruction, poses: pycolmap.Reconstruction, model: str) -> pycolmap.Reconstruction:
    """``rec``'s points and tracks with ``poses``' camera poses put in and held (by image name, ``rec``
    first moved onto them by its centres) and one ``model`` camera refitted to them by a BA, started
    from ``rec``'s: the best those poses can explain the images with some camera."""
    names = {im.name: im for im in poses.images.values() if im.has_pose}
    ids = [i for i in rec.reg_image_ids() if rec.images[i].name in names]
    out = pycolmap.Reconstruction(rec)
    out.transform(align_centres(np.array([rec.images[i].projection_center() for i in ids]),
                                np.array([names[rec.images[i].name].projection_center() for i in ids]), robust=False))
    for i in ids:
        image = out.images[i]
        out.frames[image.frame_id].set_cam_from_world(image.camera_id, names[image.name].cam_from_world())
    cam = rec.cameras[next(iter(rec.cameras))]
    return bundle_adjust(with_model(out, model, start_params(cam, model)), threads=1, poses=False)


def sampson_check(db_path: Path, gt_rec: pycolmap.Reconstruction, gt: Cameras, shifts: np.ndarray) -> dict:
    """Median Sampson distance (px) of the verified inliers under the GT calibration, for shifts (dx, dy)
    added to the npz principal point. COLMAP's convention predicts the minimum at (0.5, 0.5)."""
    names = {i: im.name for i, im in gt_rec.images.items()}
    pairs = [(gt[names[p.image_id1]], gt[names[p.image_id2]], p.uv1, p.uv2)
             for p in verified_matches(db_path, sorted(i for i, n in names.items() if n in gt))]

    def median(shift: np.ndarray) -> float:
        d = []
        for (K1, R1, t1), (K2, R2, t2), x1, x2 in pairs:
            S = np.zeros((3, 3))
            S[:2, 2] = shift
            A1, A2 = np.linalg.inv(K1 + S), np.linalg.inv(K2 + S)
            R = R2 @ R1.T
            tx = np.cross(np.eye(3), t2 - R @ t1)  # [t]_x
            F = A2.T @ tx @ R @ A1
            h1, h2 = np.c_[x1, np.ones(len(x1))], np.c_[x2, np.ones(len(x2))]
            Fx1, Ftx2 = h1 @ F.T, h2 @ F
            den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
            d.append(np.abs(np.sum(h2 * Fx1, axis=1)) / np.sqrt(den))
        return float(np.median(np.concatenate(d)))

    grid = {(float(dx), float(dy)): median(np.array([dx, dy])) for dx in shifts for dy in shifts}
    best = min(grid, key=grid.get)
    x, y, m = np.array([[dx, dy, v] for (dx, dy), v in grid.items() if max(abs(dx - best[0]), abs(dy - best[1])) <= 0.75]).T
    c = np.linalg.lstsq(np.c_[x * x, y * y, x * y, x, y, np.ones_like(x)], m, rcond=None)[0]  # quadratic near best
    fit = np.linalg.solve([[2 * c[0], c[2]], [c[2], 2 * c[1]]], -c[3:5])
    return {"num_pairs": len(pairs), "num_matches": int(sum(len(p[2]) for p in pairs)),
            "median_px_no_shift": grid[(0.0, 0.0)], "median_px_shift_0.5": grid[(0.5, 0.5)],
            "best_shift_px": list(best), "median_px_best": grid[best], "fit_min_shift_px": fit.tolist(),
            "grid_dx_dy_median": [[dx, dy, m] for (dx, dy), m in sorted(grid.items())]}


def shared_rotation(res: dict) -> dict:
    """The rotation error's part every camera shares, and the mean without it (colporf evaluate)."""
    return {"common_rotation_deg": res["common_rotation_deg"],
            "without_common_deg": res["rotation_deg_without_common"]["mean"]}


def run_dir(work: Path, key: str, iters: int | None) -> Path:
    """Where row ``key``'s refined model is cached."""
    return work / "runs" / f"{key}_it{'default' if iters is None else iters}"


def run_row(key: str, iters: int | None, device: str, work: Path, data: Path, starts: dict[str, tuple[Path, Path]],
            gt_rec: pycolmap.Reconstruction, rerun: bool) -> dict:
    """One colporf refine through its Python API (cached as runs/KEY_itN[.json]), with its trajectory."""
    import torch
    from colporf.config import confs

    row, out = ROWS[key], run_dir(work, key, iters)
    record_path = out.parent / f"{out.name}.json"
    if record_path.is_file() and out.is_dir() and not rerun:
        record = json.loads(record_path.read_text())
        if "common_rotation_deg" not in record:  # saved before the split was recorded
            record.update(shared_rotation(evaluate(read_model(out), gt_rec)))
        return record
    conf = confs["default"]()
    conf.device, conf.iters, conf.pose.model = device, iters, row.pose_model
    if row.intrinsics != "default":
        conf.intrinsics.mode = row.intrinsics
    conf.features.densify = conf.features.bundle_adjust = row.features
    if not row.epipolar:
        conf.loss.epipolar = 0.0
    model_dir, database = starts[row.start]
    traj, report, wall = refine_logged(conf, model_dir, data / "images", out, database, gt_rec, sys.stderr.isatty())
    res = evaluate(read_model(out), gt_rec)
    record = {"row": key, "label": row.label, "config": asdict(row), "iters": report["settings"]["iters"], "wall_s": wall,
              "per_iteration_ms": report["timings_s"]["per_iteration_ms"], "device": report["device"],
              "feature_stage_s": report["timings_s"]["before_training"], "time_to_deg": time_to(traj, (0.2, 0.16)),
              "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
              "torch_threads": torch.get_num_threads(), "rotation_deg": res["rotation_deg"], **shared_rotation(res),
              "centre_mm": res["centre"], "num_images": res["num_images"], "cameras": report["cameras"],
              "final_losses": report["final_losses"], "trajectory": traj}
    record_path.write_text(json.dumps(record, indent=1))
    return record


def make_starts(work: Path, data: Path, sfm: pycolmap.Reconstruction, gt_cam: pycolmap.Camera,
                lin: Cameras) -> dict[str, tuple[Path, Path]]:
    """(model, database) per start: SfM; SfM poses + GT PINHOLE; linear-init poses + GT PINHOLE
    (re-triangulated). COLMAP's triangulator (run by colporf at the end) requires the database camera
    model to equal the model's, so the GT-K starts get a database copy holding the GT camera."""
    db, db_gtk, tmp = work / "database.db", work / "database_gtK.db", work / "database_gtK.tmp"
    if not db_gtk.is_file():
        shutil.copyfile(db, tmp)
        d = pycolmap.Database.open(str(tmp))
        for cam in d.read_all_cameras():
            cam.model, cam.params = gt_cam.model, gt_cam.params
            d.update_camera(cam)
        d.close()
        tmp.rename(db_gtk)
    starts = {"sfm": (work / "sparse" / "0", db), "sfm_gtK": (work / "starts" / "sfm_gtK", db_gtk),
              "linear_gtK": (work / "starts" / "linear_gtK", db_gtk)}
    gtk = with_camera(sfm, gt_cam)
    if not starts["sfm_gtK"][0].is_dir():
        starts["sfm_gtK"][0].mkdir(parents=True)
        gtk.write_binary(str(starts["sfm_gtK"][0]))
    if not starts["linear_gtK"][0].is_dir():
        ids = sorted(i for i, im in gtk.images.items() if im.has_pose)
        Rt = [lin[gtk.images[i].name][1:] for i in ids]
        posed = updated_model(gtk, ids, np.stack([R.T for R, _ in Rt]), np.stack([-R.T @ t for R, t in Rt]), {})
        posed = triangulate(posed, db_gtk, data / "images", work / "starts" / "tri", work / "starts" / "colmap.log")
        shutil.rmtree(work / "starts" / "tri")
        starts["linear_gtK"][0].mkdir(parents=True)
        posed.write_binary(str(starts["linear_gtK"][0]))
    return starts


def against_the_opponent(base: dict, records: dict[str, dict]) -> list[dict]:
    """colporf's U against the best freed plain BA, its K against the best given one (where they ran)."""
    out = []
    for row, kind in (("U", "freed"), ("K", "given")):
        if row in records:
            which = min((k for k, b in base.items() if b["kind"] == kind), key=lambda k: base[k]["rotation_deg"])
            best, ours = base[which]["rotation_deg"], records[row]["rotation_deg"]["mean"]
            out.append({"intrinsics": kind, "start": base["SfM"]["rotation_deg"], "best_ba": best, "which": which,
                        "colporf": ours, "ratio": ours / best})
    return out


def plot(rows: list[dict], base: dict, path: Path, title: str) -> None:
    """Mean rotation error vs iteration per colporf row (ablation rows solid), baselines as lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for r in rows:
        tr, label = r["trajectory"], f"{r['label']} ({r['rotation_deg']['mean']:.3f})"
        if tr:
            ax.plot([p["iteration"] for p in tr], [p["rotation_deg"] for p in tr],
                    "-" if r["row"] in ABLATION else "--", label=label)
        else:
            ax.plot([r["iters"]], [r["rotation_deg"]["mean"]], "o", label=label + " final only")
    for key, colour in (("SfM", "black"), ("BA Cauchy, SfM camera", "tab:brown"), ("BA Cauchy, GT K kept", "grey")):
        ax.axhline(base[key]["rotation_deg"], color=colour, ls=":", label=f"{key} ({base[key]['rotation_deg']:.3f})")
    ax.set(xlabel="iteration", ylabel="mean rotation error vs calibration (deg)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@click.command()
@click.option("--work", type=click.Path(path_type=Path), help="Scratch folder (default /tmp/colporf-dtu65, with --full "
              "/tmp/colporf-dtu65-full, on a stand-in /tmp/colporf-standin-NAME).")
@click.option("--full", is_flag=True, help=f"The 1600x1200 images ({DTU_FULL}) instead of the 800x600 ones.")
@click.option("--rows", "rows_arg", help=f"Comma list of {','.join(ROWS)}, or 'none' (baselines only). "
              f"Default: all; --short, --quick: {','.join(QUICK_ROWS)}.")
@click.option("--iters", type=click.IntRange(min=1),
              help=f"Iterations per row (default: colporf's; --short: {SHORT_ITERS}; --quick: {QUICK_ITERS}).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="torch CPU threads (and the SfM's SIFT and matching); more threads than free cores makes "
              "colporf ~10x slower.")
@click.option("--short", is_flag=True, help=f"Rows {','.join(QUICK_ROWS)} at {SHORT_ITERS} iterations.")
@click.option("--quick", is_flag=True, help=f"Rows {','.join(QUICK_ROWS)} at {QUICK_ITERS} iterations, on the stand-in.")
@click.option("--scene", "scene_dir", type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="A synthetic scene in the bundled scene's layout (images/, gt/) as the stand-in, e.g. "
              "benchmarks/plain_scene.py's output; default with --quick: the bundled scene. Without --quick, "
              "the rows asked for at colporf's default budget.")
@click.option("--rerun", is_flag=True, help="Ignore cached colporf runs.")
@click.option("--json-out", type=click.Path(path_type=Path), help="Also write the results here.")
def main(work: Path | None, full: bool, rows_arg: str | None, iters: int | None, device: str, threads: int, short: bool,
         quick: bool, scene_dir: Path | None, rerun: bool, json_out: Path | None) -> None:
    """DTU scan65: COLMAP, BA baselines and colporf rows against the calibration (mean errors)."""
    import torch
    from colporf.cli import setup_logging
    from colporf.config import confs, joint_budget
    from colporf.refine import pick_device

    setup_logging(quiet=False, verbose=False)
    torch.set_num_threads(threads)
    keys = list(QUICK_ROWS if quick or short else ROWS) if rows_arg is None else \
        [] if rows_arg == "none" else [k.strip() for k in rows_arg.split(",")]
    if bad := [k for k in keys if k not in ROWS]:
        raise click.BadParameter(f"unknown rows {bad}; choose from {list(ROWS)}", param_hint="--rows")
    iters = iters or (QUICK_ITERS if quick else SHORT_ITERS if short else None)  # None: colporf's default
    if (quick or scene_dir) and full:
        raise click.UsageError("--quick and --scene run on a stand-in; leave out --full")
    standin = scene_dir or (BUNDLED if quick else None)
    work = work or Path(f"/tmp/colporf-standin-{standin.name}" if standin else
                        "/tmp/colporf-dtu65-full" if full else "/tmp/colporf-dtu65")
    data = write_standin(work / "standin", standin) if standin else DTU_FULL if full else DTU
    # the calibration at the images' own size: the 800x600 copy has its own file, the full-size one the original
    calibration, linear_half = ("cameras.npz", False) if full else ("cameras_800x600.npz", True)
    budget = "colporf's default budget" if iters is None else f"{iters} iterations each"
    mode = f"{'QUICK (stand-in)' if quick else 'SHORT' if short else 'full'} mode{f' on {standin}' if standin else ''}: rows {','.join(keys) or 'none'} at {budget}"
    click.echo(f"== {mode} (default on {device}: {joint_budget(confs['default'](), pick_device(device).type)} iterations after the"
               f" feature stage; short budgets are not converged)")

    t0 = time.perf_counter()
    sfm_timing = build_sfm(work, data / "images", threads)
    click.echo(f"SfM: {time.perf_counter() - t0:.1f} s this run; build timings {sfm_timing}")
    sfm, gt_cal = read_model(work / "sparse" / "0"), load_cameras(data / calibration, half=False, names=image_names(data))
    gt_rec = build_gt(work, gt_cal, image_size(data))
    gt_cam = next(iter(gt_rec.cameras.values()))
    t1 = time.perf_counter()
    check = sampson_check(work / "database.db", gt_rec, gt_cal, np.arange(-1.0, 2.01, 0.25))
    click.echo(f"Sampson check ({time.perf_counter() - t1:.1f} s; {check['num_matches']} inliers of "
               f"{check['num_pairs']} pairs; GT calibration): median {check['median_px_no_shift']:.4f} px with the "
               f"npz pp, {check['median_px_shift_0.5']:.4f} px with +0.5 px, best {check['median_px_best']:.4f} px "
               f"at (dx, dy) = {check['best_shift_px']}, quadratic-fit minimum {np.round(check['fit_min_shift_px'], 2)}")

    starts = make_starts(work, data, sfm, gt_cam, load_cameras(data / "cameras_linear_init.npz", half=linear_half,
                                                                names=image_names(data)))
    t1 = time.perf_counter()
    plain = opponent(sfm, gt_cam)
    ba_wall = (time.perf_counter() - t1) / len(plain)
    models = {"SfM": ("start", sfm, 0.0), **{k: (kind, rec, ba_wall) for k, (kind, rec) in plain.items()},
              "linear init": ("start", read_model(starts["linear_gtK"][0]), 0.0)}
    base, table = {}, []
    for name, (kind, rec, wall) in models.items():
        res = evaluate(rec, gt_rec)
        base[name] = {"rotation_deg": res["rotation_deg"]["mean"], "centre_mm": res["centre"]["mean"], "kind": kind,
                      "wall_s": wall, "iters": None, "num_images": res["num_images"], **shared_rotation(res),
                      "cameras": {str(k): [c.model_name, list(map(float, c.params))] for k, c in rec.cameras.items()}}
        table.append({"row": name, **{k: base[name][k] for k in ("rotation_deg", "centre_mm", "wall_s", "iters",
                                                                 "common_rotation_deg", "without_common_deg")}})

    records = []
    for key in keys:
        click.echo(f"== {ROWS[key].label}, {budget}")
        try:
            r = run_row(key, iters, device, work, data, starts, gt_rec, rerun)
        except ColporfError as e:
            raise click.ClickException(f"row {key}: {e}") from None
        records.append(r)
        hit = (r.get("time_to_deg") or {}).get("0.2")
        table.append({"row": r["label"], "rotation_deg": r["rotation_deg"]["mean"], "centre_mm": r["centre_mm"]["mean"],
                      "wall_s": r["wall_s"], "iters": r["iters"], "to_0.2_s": hit and hit["wall_s"],
                      **{k: r[k] for k in ("common_rotation_deg", "without_common_deg")}})
        if r["trajectory"]:
            click.echo(f"   trajectory end {r['trajectory'][-1]['rotation_deg']:.4f} deg, final model "
                       f"{r['rotation_deg']['mean']:.4f} deg (they agree unless the gate refused the joint stage);"
                       f" {r['per_iteration_ms']:.0f} ms/iter")

    size = "x".join(map(str, image_size(data)))
    click.echo(f"\n{f'stand-in {standin.name}' if standin else 'DTU scan65'} at {size}, {sfm.num_reg_images()}/{len(gt_cal)} images "
               f"registered; {mode}")
    click.echo("(shared: the rotation every camera shares against the calibration once the centres are aligned;"
               " rest: the mean without it)")
    click.echo(f"{'row':50s} {'rot deg':>8s} {'shared':>7s} {'rest':>7s} {'centre mm':>10s} {'wall s':>8s}"
               f" {'iters':>6s} {'to 0.2 deg s':>12s}")
    for t in table:
        to = t.get("to_0.2_s")
        click.echo(f"{t['row']:50s} {t['rotation_deg']:8.4f} {t['common_rotation_deg']:7.4f} "
                   f"{t['without_common_deg']:7.4f} {t['centre_mm']:10.4f} {t['wall_s']:8.1f} "
                   f"{t['iters'] or '-':>6} {'-' if to is None else f'{to:.1f}':>12s}")
    duel = against_the_opponent(base, {r["row"]: r for r in records})
    if duel:
        click.echo("\nagainst the opponent (mean rotation error, deg; ratio < 1: colporf wins)")
        click.echo("| intrinsics | SfM start | best plain BA (which) | colporf | colporf / best plain BA |\n|---|---|---|---|---|")
        for d in duel:
            click.echo(f"| {d['intrinsics']} | {d['start']:.4f} | {d['best_ba']:.4f} ({d['which']}) | {d['colporf']:.4f} "
                       f"| {d['ratio']:.3f} |")
    outputs = {"calibration": gt_rec, **{k: rec for k, (_, rec, _) in models.items() if k != "linear init"},
               **{f"colporf {r['row']}": read_model(run_dir(work, r["row"], iters)) for r in records}}
    t1 = time.perf_counter()
    source = f"colporf {records[0]['row']}" if records else "SfM"  # whose points and camera the refits start from
    outputs.update({f"the calibration's poses held, {label} refitted": held_poses(outputs[source], gt_rec, model)
                    for model, label in REFITS.items()})
    outputs[f"{source}, every camera turned {TURN_DEG} deg, RADIAL refitted (the scale)"] = held_poses(
        outputs[source], perturb(outputs[source], TURN_DEG, 0.0, seed=0), "RADIAL")
    images_say, num_images, num_matches = against_the_images(work / "database.db", outputs)
    ref = images_say["calibration"]
    click.echo(f"\nthe calibration against the images ({time.perf_counter() - t1:.1f} s): mean Sampson distance of"
               f" the {num_matches} verified matches of the {num_images} images every model poses, under each"
               f" model's cameras, no points fitted (a fitted model: about {6 * num_images} pose parameters against"
               " those matches)")
    click.echo("| model | Sampson px | against the calibration |\n|---|---|---|")
    for k, v in images_say.items():
        click.echo(f"| {k} | {v:.4f} | {100 * (v / ref - 1):+.2f} % |")
    noise = None
    if records:
        first = records[0]["row"]
        noise = {"row": first, **halves(outputs[f"colporf {first}"], gt_rec)}
        click.echo(f"colporf {first}'s points in two random halves, each bundle-adjusted alone: half against half "
                   f"{noise['half_vs_half_deg']:.4f} deg (the whole's own noise is about half that); each half"
                   f" against the calibration {', '.join(f'{v:.4f}' for v in noise['halves_vs_calibration_deg'])} deg")
    out = {"mode": mode, "quick": quick, "full": full, "image_size": size, "against_the_opponent": duel, "iters": iters, "device": device, "torch_threads": torch.get_num_threads(),
           "against_the_images_px": images_say, "halves": noise,
           "sfm_timing_s": sfm_timing, "sfm_registered": sfm.num_reg_images(), "sampson_check": check,
           "table": table, "baselines": base, "rows": records, "total_wall_s": time.perf_counter() - t0}
    for p in [work / "results.json"] + ([json_out] if json_out else []):
        p.write_text(json.dumps(out, indent=1))
    if records:
        plot(records, base, work / "rotation_vs_iter.png",
             f"DTU scan65: mean rotation error vs calibration during each run ({mode});\n"
             "poses logged every 25 iterations within one run per row; learning rates decay over the budget")
    click.echo(f"wrote {work / 'results.json'}" + (f" and {work / 'rotation_vs_iter.png'}" if records else ""))


if __name__ == "__main__":
    main()
