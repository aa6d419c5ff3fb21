"""Read a COLMAP project (model, verified matches, images) through pycolmap, read-only.

Every problem with the user's files is raised as one :class:`ColporfError` line that names
the file and the problem; nothing here writes to the inputs.
"""

from __future__ import annotations

import shutil
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from . import ColporfError, logger

MODEL_FILES = ("cameras", "images", "points3D")
VERIFIED = {
    pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
    pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED,
    pycolmap.TwoViewGeometryConfiguration.PLANAR,
    pycolmap.TwoViewGeometryConfiguration.PANORAMIC,
    pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC,
    pycolmap.TwoViewGeometryConfiguration.CALIBRATED_RIG,
}


@dataclass(frozen=True)
class PairMatches:
    """Verified inlier matches of one image pair, as COLMAP image coordinates (pixel centres +0.5)."""

    image_id1: int
    image_id2: int
    xy1: np.ndarray  # [M x 2] float64
    xy2: np.ndarray  # [M x 2] float64


def model_format(sparse_dir: Path) -> str:
    """'bin' or 'txt': which complete COLMAP model the folder holds."""
    if not sparse_dir.is_dir():
        raise ColporfError(f"model folder {sparse_dir} does not exist")
    for ext in ("bin", "txt"):
        if all((sparse_dir / f"{name}.{ext}").is_file() for name in MODEL_FILES):
            return ext
    found = sorted(p.name for p in sparse_dir.iterdir())
    raise ColporfError(
        f"{sparse_dir} holds no COLMAP model (needs cameras, images, points3D as .bin or .txt;"
        f" found: {', '.join(found) or 'nothing'})"
    )


def read_model(sparse_dir: Path) -> pycolmap.Reconstruction:
    """Read and sanity-check a COLMAP model; reject what colporf cannot refine."""
    ext = model_format(sparse_dir)
    try:
        rec = pycolmap.Reconstruction()
        (rec.read_binary if ext == "bin" else rec.read_text)(str(sparse_dir))
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError on bad files
        reason = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise ColporfError(f"cannot read the COLMAP model in {sparse_dir}: {reason}") from None
    if rec.num_reg_images() < 2:
        raise ColporfError(f"the model in {sparse_dir} has {rec.num_reg_images()} registered images; need at least 2")
    for cam_id, cam in rec.cameras.items():
        if not cam.is_perspective() or cam.is_spherical():
            raise ColporfError(
                f"camera {cam_id} uses the {cam.model_name} model, which is not a perspective camera; "
                "colporf supports perspective COLMAP models (PINHOLE, SIMPLE_RADIAL, OPENCV, ...)"
            )
        if not np.all(np.isfinite(cam.params)) or cam.mean_focal_length() <= 0:
            raise ColporfError(f"camera {cam_id} has invalid parameters {list(cam.params)}")
    for frame_id, frame in rec.frames.items():
        if frame.has_pose and len(frame.image_ids) > 1:
            raise ColporfError(
                f"frame {frame_id} holds {len(frame.image_ids)} images of a multi-camera rig;"
                " colporf refines single-camera frames only"
            )
    return rec


def find_database(sparse_dir: Path, database: Path | None) -> Path:
    """The database path: the one given, else COLMAP's usual layouts next to the model."""
    if database is not None:
        return database
    for cand in (sparse_dir.parent.parent / "database.db", sparse_dir.parent / "database.db"):
        if cand.is_file():
            return cand
    raise ColporfError(
        f"no database.db found next to {sparse_dir} (looked in ../../ and ../); pass --database PATH"
    )


def private_database_copy(path: Path, work: Path) -> Path:
    """Copy a COLMAP database (with its WAL file, if any) into ``work`` and check it there.

    The original is never opened by SQLite: even a read-only connection to a WAL-mode
    database creates -shm/-wal files beside it, and pycolmap upgrades old schemas on open.
    """
    if not path.is_file():
        raise ColporfError(f"database {path} does not exist")
    with open(path, "rb") as f:
        if f.read(16) != b"SQLite format 3\x00":
            raise ColporfError(f"database {path} is not an SQLite file")
    copy = work / "database.db"
    shutil.copyfile(path, copy)
    wal = path.with_name(path.name + "-wal")
    if wal.is_file():  # committed pages not yet checkpointed into the main file
        shutil.copyfile(wal, work / "database.db-wal")
    try:
        with sqlite3.connect(copy) as con:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.DatabaseError as e:
        raise ColporfError(f"database {path} is not a readable SQLite file ({e})") from None
    missing = {"cameras", "images", "keypoints", "two_view_geometries"} - tables
    if missing:
        raise ColporfError(f"{path} is not a COLMAP database (missing tables: {', '.join(sorted(missing))})")
    return copy


def read_matches(database: Path, rec: pycolmap.Reconstruction, min_inliers: int = 15) -> list[PairMatches]:
    """Verified inlier matches between registered images, read from a COLMAP database.

    The database must be a private copy (``private_database_copy``): pycolmap upgrades older
    schemas on open. Database image ids are mapped onto the model by image name, so a model
    whose ids were renumbered still finds its matches.
    """
    try:
        db = pycolmap.Database.open(str(database))
        try:
            db_images = {im.image_id: im.name for im in db.read_all_images()}
            pair_ids, geoms = db.read_two_view_geometries()
            name_to_id = {im.name: im_id for im_id, im in rec.images.items() if im.has_pose}
            keypoints: dict[int, np.ndarray] = {}

            def xy(db_id: int) -> np.ndarray:
                if db_id not in keypoints:
                    keypoints[db_id] = db.read_keypoints(db_id)[:, :2].astype(np.float64)
                return keypoints[db_id]

            pairs = []
            for pair_id, geom in zip(pair_ids, geoms):
                id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
                m1, m2 = name_to_id.get(db_images.get(id1)), name_to_id.get(db_images.get(id2))
                inl = np.asarray(geom.inlier_matches)
                if m1 is None or m2 is None or geom.config not in VERIFIED or len(inl) < min_inliers:
                    continue
                pairs.append(PairMatches(m1, m2, xy(id1)[inl[:, 0]], xy(id2)[inl[:, 1]]))
        finally:
            db.close()
    except ColporfError:
        raise
    except Exception as e:
        raise ColporfError(f"cannot read matches from database {database}: {e}") from None
    if not pairs:
        raise ColporfError(
            f"database {database} has no verified image pairs (two_view_geometries with >= {min_inliers}"
            " inliers) between the model's registered images; run COLMAP matching first"
        )
    logger.info("read %d verified pairs from %s", len(pairs), database)
    return pairs


def read_images(images_dir: Path, rec: pycolmap.Reconstruction, image_ids: list[int]) -> dict[int, np.ndarray]:
    """RGB float32 images in [0, 1], keyed by image id; sizes must match their cameras."""
    if not images_dir.is_dir():
        raise ColporfError(f"images folder {images_dir} does not exist")
    out = {}
    for image_id in image_ids:
        image = rec.images[image_id]
        path = images_dir / image.name
        if not path.is_file():
            raise ColporfError(f"image {image.name} (id {image_id}) of the model is missing from {images_dir}")
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ColporfError(f"cannot decode image {path}")
        cam = rec.cameras[image.camera_id]
        if bgr.shape[:2] != (cam.height, cam.width):
            raise ColporfError(
                f"image {image.name} is {bgr.shape[1]}x{bgr.shape[0]} but its camera {image.camera_id}"
                f" is {cam.width}x{cam.height}"
            )
        out[image_id] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    return out


@dataclass(frozen=True)
class Unprojection:
    """First-order camera model around COLMAP's parameters, for image points ``uv``.

    With y = (uv - c) / f the distorted normalised coordinates under refined (f, c), the
    undistorted normalised coordinates are x = x0 + Gy (y - y0) + Gk dk, where y0 uses the
    initial parameters and dk is a change of the distortion parameters. Exact for
    undistorted models (Gy = I, Gk empty); for distorted ones the neglected terms are
    second order in the (small, bounded) intrinsics residual.
    """

    x0: np.ndarray  # [P x 2]
    Gy: np.ndarray  # [P x 2 x 2]
    Gk: np.ndarray  # [P x 2 x K], K = number of distortion parameters (0 unless asked for)


def pixel_centres(width: int, height: int) -> np.ndarray:
    """COLMAP image coordinates of all pixel centres, row-major [H*W x 2]: (col + 0.5, row + 0.5)."""
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([cols.ravel(), rows.ravel()], axis=1)


def pinhole_params(cam: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray]:
    """(fx, fy), (cx, cy) of any perspective COLMAP camera."""
    return (np.array([cam.focal_length_x, cam.focal_length_y], dtype=np.float64),
            np.array([cam.principal_point_x, cam.principal_point_y], dtype=np.float64))


def unprojection(cam: pycolmap.Camera, uv: np.ndarray, with_distortion: bool) -> Unprojection:
    """Unproject image points through the camera model, with numerical Jacobians by pycolmap."""
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    x0 = cam.cam_from_img(uv)
    if not np.all(np.isfinite(x0)):
        raise ColporfError(f"camera {cam.camera_id} ({cam.model_name}) cannot unproject all its pixels")
    extra = list(cam.extra_params_idxs())
    if not extra:
        Gy = np.broadcast_to(np.eye(2), (len(uv), 2, 2)).copy()
        return Unprojection(x0, Gy, np.zeros((len(uv), 2, 0)))
    f, _ = pinhole_params(cam)
    h = 1e-4  # in normalised units: well inside the linear range, far above round-off
    Gy = np.empty((len(uv), 2, 2))
    for j in range(2):
        step = np.zeros(2)
        step[j] = h * f[j]
        Gy[:, :, j] = (cam.cam_from_img(uv + step) - cam.cam_from_img(uv - step)) / (2 * h)
    Gk = np.zeros((len(uv), 2, len(extra) if with_distortion else 0))
    if with_distortion:
        for j, idx in enumerate(extra):
            shifted = []
            for sign in (1, -1):
                c = pycolmap.Camera(cam.todict())
                params = np.array(c.params)
                params[idx] += sign * h
                c.params = params
                shifted.append(c.cam_from_img(uv))
            Gk[:, :, j] = (shifted[0] - shifted[1]) / (2 * h)
    return Unprojection(x0, Gy, Gk)


@dataclass(frozen=True)
class CameraData:
    """A COLMAP camera reduced to what training needs."""

    camera_id: int
    width: int
    height: int
    f0: np.ndarray  # [2]
    c0: np.ndarray  # [2]
    shared_focal: bool
    pixels: Unprojection  # all pixel centres, row-major


@dataclass(frozen=True)
class Project:
    """A COLMAP project as plain arrays, images ordered by name. Poses are camera-to-world."""

    image_ids: list[int]
    names: list[str]
    camera_ids: list[int]  # per image
    R_c2w: np.ndarray  # [N x 3 x 3]
    centres: np.ndarray  # [N x 3]
    cameras: dict[int, CameraData]
    points: np.ndarray  # [P x 3] sparse points
    images: list[np.ndarray]  # RGB float32 [H x W x 3] per image
    pairs: list[tuple[int, int]]  # image indices per verified pair
    kp1: list[Unprojection]  # per pair
    kp2: list[Unprojection]
    uv1: list[np.ndarray]
    uv2: list[np.ndarray]


def load_project(rec: pycolmap.Reconstruction, images_dir: Path, database: Path,
                 with_distortion: bool) -> Project:
    """Everything training needs from a checked model, its images and a private database copy."""
    image_ids = sorted((i for i, im in rec.images.items() if im.has_pose), key=lambda i: rec.images[i].name)
    images = read_images(images_dir, rec, image_ids)
    pairs = read_matches(database, rec)
    index = {image_id: k for k, image_id in enumerate(image_ids)}
    poses = [rec.images[i].cam_from_world().inverse() for i in image_ids]
    cameras = {}
    for cam_id in sorted({rec.images[i].camera_id for i in image_ids}):
        cam = rec.cameras[cam_id]
        f0, c0 = pinhole_params(cam)
        cameras[cam_id] = CameraData(
            cam_id, cam.width, cam.height, f0, c0, len(cam.focal_length_idxs()) == 1,
            unprojection(cam, pixel_centres(cam.width, cam.height), with_distortion),
        )

    def unproj(image_id: int, uv: np.ndarray) -> Unprojection:
        return unprojection(rec.cameras[rec.images[image_id].camera_id], uv, with_distortion)

    return Project(
        image_ids=image_ids,
        names=[rec.images[i].name for i in image_ids],
        camera_ids=[rec.images[i].camera_id for i in image_ids],
        R_c2w=np.stack([p.rotation.matrix() for p in poses]),
        centres=np.stack([p.translation for p in poses]),
        cameras=cameras,
        points=np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3),
        images=[images[i] for i in image_ids],
        pairs=[(index[p.image_id1], index[p.image_id2]) for p in pairs],
        kp1=[unproj(p.image_id1, p.xy1) for p in pairs],
        kp2=[unproj(p.image_id2, p.xy2) for p in pairs],
        uv1=[p.xy1 for p in pairs],
        uv2=[p.xy2 for p in pairs],
    )
