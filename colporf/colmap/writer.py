"""Back to COLMAP: undo the normalisation, align onto the input, set poses/intrinsics, triangulate.

The refined model keeps every camera id/model, image id/name and rig/frame of the input;
only poses, the refined camera parameters and the 3D points (re-triangulated with the
refined poses held fixed) change.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pycolmap

from .. import ColporfError
from ..profiling import step

if TYPE_CHECKING:  # an annotation only: the joint stage's scene is above this package
    from ..porf.scene import Normalisation


def sim3_apply(sim: pycolmap.Sim3d, R: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Transform camera-to-world poses (R [N x 3 x 3], C [N x 3]) by a similarity."""
    Rs = sim.rotation.matrix()
    return Rs @ R, sim.scale * C @ Rs.T + sim.translation


def align_centres(src: np.ndarray, tgt: np.ndarray, robust: bool, scale: bool = True) -> pycolmap.Sim3d:
    """tgt_from_src on camera centres: Umeyama, or LO-RANSAC at 2% of the scene extent; without
    ``scale`` a rigid motion (rigs whose sensor offsets fix the scale: :func:`colporf.colmap.rigs.scale_fixed`).

    Fewer than 3 cameras do not fix a similarity: identity then.
    """
    if len(src) < 3:
        return pycolmap.Sim3d()
    estimate, estimate_robust = ((pycolmap.estimate_sim3d, pycolmap.estimate_sim3d_robust) if scale else
                                 (pycolmap.estimate_rigid3d, pycolmap.estimate_rigid3d_robust))
    found = None
    if robust:
        opts = pycolmap.RANSACOptions()
        opts.max_error = 0.02 * float(np.linalg.norm(tgt - tgt.mean(0), axis=1).mean()) + 1e-12
        opts.random_seed = 0
        found = estimate_robust(src, tgt, opts)
        found = found["tgt_from_src"] if isinstance(found, dict) else found
    if found is None:
        found = estimate(src, tgt)
    if found is None:
        raise ColporfError("cannot align the refined cameras onto the input ones (degenerate centres)")
    return found if scale else pycolmap.Sim3d(1.0, found.rotation, found.translation)


def refined_camera(cam: pycolmap.Camera, focal: np.ndarray, pp: np.ndarray, dist_delta: np.ndarray) -> pycolmap.Camera:
    """A copy of ``cam`` with refined focal length(s), principal point and distortion."""
    out = pycolmap.Camera(cam.todict())
    params = np.array(cam.params, dtype=np.float64)
    f_idx = list(cam.focal_length_idxs())
    params[f_idx] = focal.mean() if len(f_idx) == 1 else focal
    params[list(cam.principal_point_idxs())] = pp
    extra = list(cam.extra_params_idxs())
    if len(dist_delta) and extra:
        params[extra] += dist_delta[: len(extra)]
    out.params = params
    return out


def updated_model(rec: pycolmap.Reconstruction, image_ids: list[int], R_c2w: np.ndarray, C: np.ndarray,
                  cameras: dict[int, pycolmap.Camera]) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with new world poses for ``image_ids`` and the given cameras, no points.
    The images of one multi-camera frame must agree through its rig (they set the frame's pose
    in turn)."""
    out = pycolmap.Reconstruction(rec)
    for cam_id, cam in cameras.items():
        out.cameras[cam_id].params = cam.params
    for image_id, R, c in zip(image_ids, R_c2w, C):
        image = out.images[image_id]
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R.T), -R.T @ c)
        out.frames[image.frame_id].set_cam_from_world(image.camera_id, cam_from_world)
    for point_id in list(out.point3D_ids()):
        out.delete_point3D(point_id)
    return out


def check_finite(rec: pycolmap.Reconstruction, what: str) -> None:
    """Stop with one line if any camera parameter, pose or 3D point of ``rec`` is not finite:
    a NaN must never reach a written model."""
    bad = [f"camera {i}" for i, cam in rec.cameras.items() if not np.all(np.isfinite(cam.params))]
    bad += [f"image {im.name}" for im in rec.images.values()
            if im.has_pose and not np.all(np.isfinite(im.cam_from_world().matrix()))]
    n_points = sum(not np.all(np.isfinite(p.xyz)) for p in rec.points3D.values())
    if n_points:
        bad.append(f"{n_points} 3D points")
    if bad:
        raise ColporfError(f"{what} produced non-finite values ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''});"
                           " nothing was written")


@contextmanager
def native_stderr_to(path: Path) -> Iterator[None]:
    """Send C++-level stderr (COLMAP's glog) to ``path`` for a while: pycolmap's triangulation
    resets glog's level, so minloglevel alone does not keep a run quiet."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as log:
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


# Points-only refinements (each then completing, merging and filtering the tracks) of a triangulation no output
# keeps. COLMAP's five were 31 s of a call on 925k observations of 300 images, one 13 s (the observations within
# 0.01 %), and the bundle adjustment that follows refines the points again
INTERMEDIATE_REFINEMENTS = 1


@step("triangulation")
def triangulate(rec: pycolmap.Reconstruction, database: Path, images_dir: Path | None, work: Path,
                log: Path) -> pycolmap.Reconstruction:
    """3D points from the database's matches with the poses held fixed (COLMAP's point_triangulator),
    in a copy of ``rec`` (pycolmap replaces the points of the model it is given).

    ``database`` must be a workspace database (never the user's): its cameras are set to the model's first, since
    COLMAP requires them to agree (a model given other intrinsics than SfM's would fail). The points' colours
    are read from ``images_dir``. ``None`` is for the triangulations no output keeps (each bundle adjustment
    round's, each candidate's evidence): the points stay black, so COLMAP reads no image (a quarter of a call's
    time at 800x600: 2.5 against 3.4 s, the same points), and COLMAP refines them, then completes, merges and
    filters the tracks, once (:data:`INTERMEDIATE_REFINEMENTS`) instead of up to five times.
    """
    work.mkdir(parents=True, exist_ok=True)
    intermediate = images_dir is None
    if intermediate:  # COLMAP warns once per image it cannot read and goes on
        images_dir = work / "no-images"
        images_dir.mkdir(exist_ok=True)
    try:
        db = pycolmap.Database.open(str(database))
        try:
            for cam_id, cam in rec.cameras.items():
                if db.exists_camera(cam_id):
                    db.update_camera(cam)
        finally:
            db.close()
        # COLMAP's point triangulator refines the rigs' sensor_from_rig by default, which moves every
        # non-reference sensor's images (0.30 -> 0.28 of a 3-camera rig's baseline, measured): poses stay
        opts = pycolmap.IncrementalPipelineOptions()
        opts.ba_refine_sensor_from_rig = False
        if intermediate:
            opts.ba_global_max_refinements = INTERMEDIATE_REFINEMENTS
        with native_stderr_to(log):
            return pycolmap.triangulate_points(pycolmap.Reconstruction(rec), str(database), str(images_dir), str(work),
                                               clear_points=True, options=opts)
    except Exception as e:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()] if log.exists() else []
        raise ColporfError(f"point triangulation failed: {lines[-1] if lines else e}") from None


def to_world(norm: Normalisation, R: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised camera-to-world poses back into the input's world frame (exact inverse)."""
    return R.copy(), norm.to_world(C)
