"""Read a COLMAP project (model, verified matches, images) through pycolmap, read-only.

Every problem with the user's files is raised as one :class:`ColporfError` line that names
the file and the problem; nothing here writes to the inputs.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from .. import ColporfError, logger
from ..profiling import step
from .cameras import checked_unprojection
from .rigs import check_rigs

MODEL_FILES = ("cameras", "images", "points3D")
VERIFIED = {
    pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
    pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED,
    pycolmap.TwoViewGeometryConfiguration.PLANAR,
    pycolmap.TwoViewGeometryConfiguration.PANORAMIC,
    pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC,
    pycolmap.TwoViewGeometryConfiguration.CALIBRATED_RIG,
}
MAX_SIZE = 100_000  # px: a camera larger than this is a damaged model, not a photo
MIN_INLIERS = 15  # pairs with fewer verified inliers carry no usable geometry
STEP = 1e-4  # Jacobian step in normalised units: well inside the linear range, far above round-off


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


PROBE = """
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[3]), int(sys.argv[3])))
import pycolmap
try:
    getattr(pycolmap.Reconstruction(), "read_" + sys.argv[2])(sys.argv[1])
except MemoryError:
    sys.exit("COLMAP's reader ran out of memory (truncated or damaged files?)")
except Exception as e:
    sys.exit(str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__)
"""


def probe_model(sparse_dir: Path, ext: str) -> None:
    """Read the model once in a child process, bounded in time and memory, and turn any failure
    into one line. COLMAP's binary reader has no end-of-file checks: on a truncated points3D.bin it
    loops reading garbage track lengths (12 GB in two minutes, measured), and damaged files can
    crash it; neither may take colporf down or hang it."""
    size = sum(p.stat().st_size for p in sparse_dir.iterdir() if p.is_file())
    memory, seconds = (2 << 30) + 50 * size, 60 + size / 20e6  # pycolmap itself maps 0.4 GB
    cmd = [sys.executable, "-c", PROBE, str(sparse_dir), "binary" if ext == "bin" else "text", str(memory)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, errors="replace", timeout=seconds)
    except subprocess.TimeoutExpired:
        raise ColporfError(f"cannot read the COLMAP model in {sparse_dir}: COLMAP's reader did not finish in"
                           f" {seconds:.0f} s (truncated or damaged files?)") from None
    if proc.returncode < 0:
        raise ColporfError(f"cannot read the COLMAP model in {sparse_dir}: COLMAP's reader crashed"
                           f" ({signal.Signals(-proc.returncode).name}; damaged files?)")
    if proc.returncode:
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        reason = lines[-1] if lines else f"exit status {proc.returncode}"
        legacy = [f"{n}.{ext}" for n in ("rigs", "frames") if not (sparse_dir / f"{n}.{ext}").is_file()]
        if len(legacy) == 1:  # COLMAP 3.x models have neither, 4.x models both
            reason += f" ({legacy[0]} is missing, its partner is not)"
        raise ColporfError(f"cannot read the COLMAP model in {sparse_dir}: {reason}")


def read_model(sparse_dir: Path) -> pycolmap.Reconstruction:
    """Read and sanity-check a COLMAP model; reject what colporf cannot refine."""
    ext = model_format(sparse_dir)
    probe_model(sparse_dir, ext)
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
        if not (0 < cam.width <= MAX_SIZE and 0 < cam.height <= MAX_SIZE):
            raise ColporfError(f"camera {cam_id} has an invalid image size {cam.width}x{cam.height}")
        size = max(cam.width, cam.height)
        if not np.all(np.isfinite(cam.params)) or not 1e-3 * size < cam.mean_focal_length() < 1e3 * size:
            raise ColporfError(f"camera {cam_id} has invalid parameters {list(cam.params)}")
    names = [im.name for im in rec.images.values()]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[0]
        raise ColporfError(f"the model in {sparse_dir} has two images named {dup!r}")
    check_rigs(rec, str(sparse_dir))  # before any image pose is read through an uncalibrated rig
    for image in rec.images.values():
        if image.has_pose and not (np.all(np.isfinite(image.cam_from_world().matrix()))):
            raise ColporfError(f"image {image.name} has a non-finite pose in {sparse_dir}")
    return rec


def find_database(sparse_dir: Path, database: Path | None) -> Path:
    """The database path: the one given, else COLMAP's usual layouts next to the model."""
    if database is not None:
        return database
    for cand in (sparse_dir.parent.parent / "database.db", sparse_dir.parent / "database.db"):
        if cand.is_file():
            return cand
        if cand.exists():
            raise ColporfError(f"{cand} is not a file; pass the COLMAP database with --database PATH")
    raise ColporfError(
        f"no database.db found next to {sparse_dir} (looked in ../../ and ../); pass --database PATH"
    )



def stored_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """Image size kept for the photometric term: the longest side capped at ``max_size``
    (COLMAP's ``max_image_size`` convention; 0 keeps the full resolution)."""
    scale = min(1.0, max_size / max(width, height)) if max_size > 0 else 1.0
    return max(1, round(width * scale)), max(1, round(height * scale))


def read_images(images_dir: Path, names: list[str], sizes: list[tuple[int, int]], out: np.ndarray,
                offsets: np.ndarray, show_progress: bool) -> None:
    """Decode images into ``out`` ([sum w*h x 3] uint8 RGB, row-major from ``offsets``), area-
    downscaled to ``sizes``. EXIF orientation is ignored, as COLMAP ignores it: the pixels
    must be the ones its keypoints and cameras refer to."""
    flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    for k in tqdm(range(len(names)), desc="reading images", disable=not show_progress, dynamic_ncols=True):
        path = images_dir / names[k]
        bgr = cv2.imread(str(path), flags)
        if bgr is None:
            raise ColporfError(f"cannot decode image {path} (truncated or not an image?)")
        w, h = sizes[k]
        if bgr.shape[:2] != (h, w):
            bgr = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA)
        out[offsets[k]:offsets[k] + w * h] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).reshape(-1, 3)


@dataclass(frozen=True)
class Unprojection:
    """First-order camera model around COLMAP's parameters, for image points ``uv``.

    With y = (uv - c) / f the distorted normalised coordinates under refined (f, c), the
    undistorted normalised coordinates are x = x0 + Gy (y - y0) + Gk dk, where y0 uses the
    initial parameters and dk is a change of the distortion parameters. Exact for
    undistorted models (Gy = I, Gk zero); for distorted ones the neglected terms are
    second order in the (small, bounded) intrinsics residual. ``valid`` marks points the
    model unprojects to a unique ray (see ``cameras.checked_unprojection``); the others are zeros.
    """

    x0: np.ndarray  # [P x 2]
    Gy: np.ndarray  # [P x 2 x 2]
    Gk: np.ndarray  # [P x 2 x K], K = distortion parameters exposed (0 unless asked for), zero-padded
    valid: np.ndarray  # [P] bool


class Unprojector:
    """Exact unprojection (pycolmap) with numerical Jacobians, for any points of any camera.

    Computed for the points asked for: sampled pixels each iteration, matched keypoints once.
    Nothing is tabulated per pixel, so memory does not grow with resolution or camera count.
    """

    def __init__(self, cameras: list[pycolmap.Camera], num_dist: int):
        self.cameras = cameras
        self.num_dist = num_dist
        self._shifted: dict[int, list[tuple[pycolmap.Camera, pycolmap.Camera]]] = {}

    def _distortion_pairs(self, k: int) -> list[tuple[pycolmap.Camera, pycolmap.Camera]]:
        if k not in self._shifted:
            cam, pairs = self.cameras[k], []
            for idx in list(cam.extra_params_idxs())[: self.num_dist]:
                shifted = []
                for sign in (1, -1):
                    c = pycolmap.Camera(cam.todict())
                    params = np.array(c.params)
                    params[idx] += sign * STEP
                    c.params = params
                    shifted.append(c)
                pairs.append((shifted[0], shifted[1]))
            self._shifted[k] = pairs
        return self._shifted[k]

    def __call__(self, cam_index: np.ndarray, uv: np.ndarray) -> Unprojection:
        n = len(uv)
        x0, valid = np.zeros((n, 2)), np.zeros(n, bool)
        Gy, Gk = np.zeros((n, 2, 2)), np.zeros((n, 2, self.num_dist))
        for k in np.unique(cam_index):
            sel = np.nonzero(cam_index == k)[0]
            cam, p = self.cameras[k], np.ascontiguousarray(uv[sel], dtype=np.float64)
            x0[sel], ok = checked_unprojection(cam, p)
            valid[sel] = ok
            if not len(cam.extra_params_idxs()):
                Gy[sel] = np.eye(2)
                continue
            f, _ = pinhole_params(cam)
            for j in range(2):
                step = np.zeros(2)
                step[j] = STEP * f[j]
                with np.errstate(invalid="ignore"):
                    d = (cam.cam_from_img(p + step) - cam.cam_from_img(p - step)) / (2 * STEP)
                Gy[sel, :, j] = np.where(ok[:, None], d, 0.0)
            for j, (plus, minus) in enumerate(self._distortion_pairs(k)):
                with np.errstate(invalid="ignore"):
                    d = (plus.cam_from_img(p) - minus.cam_from_img(p)) / (2 * STEP)
                Gk[sel, :, j] = np.where(ok[:, None], d, 0.0)
        bad = ~np.all(np.isfinite(Gy.reshape(n, -1)), 1) | ~np.all(np.isfinite(Gk.reshape(n, -1)), 1)
        valid &= ~bad
        Gy[bad], Gk[bad] = 0.0, 0.0
        return Unprojection(x0, Gy, Gk, valid)


def pinhole_params(cam: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray]:
    """(fx, fy), (cx, cy) of any perspective COLMAP camera."""
    return (np.array([cam.focal_length_x, cam.focal_length_y], dtype=np.float64),
            np.array([cam.principal_point_x, cam.principal_point_y], dtype=np.float64))


@dataclass(frozen=True)
class Matches:
    """Verified inlier matches of the registered images, as indices into per-image keypoints."""

    pairs: list[tuple[int, int]]  # image ids
    index: list[np.ndarray]  # per pair [M x 2] keypoint indices into the two images' keypoints
    keypoints: dict[int, np.ndarray]  # image id -> [K x 2] COLMAP image coordinates (float64)


def read_verified_pairs(database: Path, image_ids: list[int],
                        min_inliers: int = MIN_INLIERS) -> tuple[list[tuple[int, int]], list[np.ndarray]]:
    """The verified pairs between ``image_ids`` in a workspace database and their inlier keypoint indices."""
    wanted = set(image_ids)
    db = pycolmap.Database.open(str(database))
    try:
        pair_ids, geoms = db.read_two_view_geometries()
    finally:
        db.close()
    pairs, index = [], []
    for pair_id, geom in zip(pair_ids, geoms):
        id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
        inl = np.asarray(geom.inlier_matches).reshape(-1, 2)
        if id1 in wanted and id2 in wanted and geom.config in VERIFIED and len(inl) >= min_inliers:
            pairs.append((id1, id2))
            index.append(inl.astype(np.int64))
    if not pairs:
        raise ColporfError(f"the database {database.name} has no verified image pairs left between the"
                           " registered images")
    return pairs, index


def read_matches(database: Path, image_ids: list[int], min_inliers: int = MIN_INLIERS) -> Matches:
    """Verified inlier matches between ``image_ids`` from a workspace database (the model's ids)."""
    pairs, index = read_verified_pairs(database, image_ids, min_inliers)
    used = {i for p in pairs for i in p}
    db = pycolmap.Database.open(str(database))
    try:
        keypoints = {i: db.read_keypoints(i)[:, :2].astype(np.float64) for i in used}
    finally:
        db.close()
    logger.info("read %d verified pairs from %s", len(pairs), database.name)
    return Matches(pairs, index, keypoints)


@dataclass(frozen=True)
class ImageStore:
    """Images for the photometric term, compact: uint8 RGB, one flat row-major block.

    Pixel (col, row) of stored image k covers the COLMAP image coordinates around
    ((col + 0.5) * scale[k, 0], (row + 0.5) * scale[k, 1]) of its full-resolution camera.
    """

    pixels: np.ndarray  # [sum w*h x 3] uint8
    offsets: np.ndarray  # [N] start of each image
    sizes: np.ndarray  # [N x 2] stored (w, h)
    scale: np.ndarray  # [N x 2] full size / stored size


@step("loading images")
def load_images(rec: pycolmap.Reconstruction, image_ids: list[int], images_dir: Path, max_size: int,
                show_progress: bool) -> ImageStore:
    """Decode the registered images once, downscaled to ``max_size`` (the longest side)."""
    full = [(rec.cameras[rec.images[i].camera_id].width, rec.cameras[rec.images[i].camera_id].height)
            for i in image_ids]
    sizes = np.array([stored_size(w, h, max_size) for w, h in full], dtype=np.int64)
    counts = sizes[:, 0] * sizes[:, 1]
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    pixels = np.empty((int(counts.sum()), 3), np.uint8)
    read_images(images_dir, [rec.images[i].name for i in image_ids], [tuple(s) for s in sizes], pixels, offsets,
                show_progress)
    return ImageStore(pixels, offsets, sizes, np.asarray(full, np.float64) / sizes)
