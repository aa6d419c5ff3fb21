"""Physical cameras behind COLMAP's camera entries, what the evidence lets each one refine, and
where a camera model can be inverted.

COLMAP's default (``ImageReader.single_camera 0``) gives every image its own camera, and SfM
then fits each one separately: on a phone capture of 58 photos the focal lengths range from
689 to 1829 px around 1380. Refining each such camera on its own lets focal length, principal
point and distortion absorb pose error (a bundle adjustment freeing four distortion terms per
image ran away on a 96-image capture). So cameras with the same model and image size whose
parameters agree are refined as one physical camera, and what is freed is set by how many
images and observations support it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

FOCAL_AGREE = 0.10  # relative focal difference from the group's median within which cameras are one camera
PP_AGREE = 0.02  # principal point difference, fraction of the image diagonal


@dataclass
class CameraGroup:
    """Cameras refined as one: ``camera_ids`` share the parameters of ``camera``."""

    camera_ids: list[int]
    image_ids: list[int]
    camera: pycolmap.Camera  # the shared initial parameters (element-wise median), id of the first member
    free: str = "none"  # none | focal-pp | all: what the evidence supports (see ``set_freedom``)
    initial: pycolmap.Camera | None = None  # ``camera`` as grouped, before any refinement

    def __post_init__(self) -> None:
        if self.initial is None:
            self.initial = pycolmap.Camera(self.camera.todict())


def group_cameras(rec: pycolmap.Reconstruction, image_ids: list[int], share: bool = True) -> list[CameraGroup]:
    """Cameras of the same model and size whose focal length and principal point agree with
    their group's median, grouped (if ``share``); every other camera is a group of its own."""
    images_of: dict[int, list[int]] = {}
    for i in image_ids:
        images_of.setdefault(rec.images[i].camera_id, []).append(i)
    by_kind: dict[tuple, list[int]] = {}
    for cam_id in sorted(images_of):
        cam = rec.cameras[cam_id]
        by_kind.setdefault((cam.model_name, cam.width, cam.height), []).append(cam_id)
    groups = []
    for members in by_kind.values():
        cams = [rec.cameras[c] for c in members]
        focal = np.array([c.mean_focal_length() for c in cams])
        pp = np.array([[c.principal_point_x, c.principal_point_y] for c in cams])
        diag = float(np.hypot(cams[0].width, cams[0].height))
        agree = (np.abs(focal / np.median(focal) - 1) <= FOCAL_AGREE) & (
            np.linalg.norm(pp - np.median(pp, axis=0), axis=1) <= PP_AGREE * diag)
        if not share:
            agree[:] = False
        if agree.sum() >= 2:
            shared = [c for c, a in zip(members, agree) if a]
            cam = pycolmap.Camera(rec.cameras[shared[0]].todict())
            cam.params = np.median(np.stack([rec.cameras[c].params for c in shared]), axis=0)
            groups.append(CameraGroup(shared, [i for c in shared for i in images_of[c]], cam))
        for c, a in zip(members, agree):
            if not a or agree.sum() < 2:
                groups.append(CameraGroup([c], list(images_of[c]), pycolmap.Camera(rec.cameras[c].todict())))
    return groups


def set_freedom(groups: list[CameraGroup], observations: dict[int, int], mode: str, min_images: int,
                min_obs_focal: int, min_obs_distortion: int) -> None:
    """What each group may refine, given ``mode`` (none | focal-pp | all) and its evidence.

    A camera seen in fewer than ``min_images`` images keeps its intrinsics: its focal length
    and principal point trade off against its one pose. Distortion needs
    ``min_obs_distortion`` observations, focal length and principal point ``min_obs_focal``.
    """
    for g in groups:
        obs = sum(observations.get(i, 0) for i in g.image_ids)
        if mode == "none" or len(g.image_ids) < min_images or obs < min_obs_focal:
            g.free = "none"
        elif mode == "all" and obs >= min_obs_distortion and len(g.camera.extra_params_idxs()):
            g.free = "all"
        else:
            g.free = "focal-pp"


def image_observations(rec: pycolmap.Reconstruction) -> dict[int, int]:
    """Triangulated observations per image."""
    return {i: im.num_points3D for i, im in rec.images.items() if im.has_pose}


def regrouped(rec: pycolmap.Reconstruction, groups: list[CameraGroup]) -> pycolmap.Reconstruction:
    """A copy of ``rec`` (posed images and points) in which each group is one camera, for a
    bundle adjustment that shares its parameters. Image ids are kept; frames are trivial."""
    out = pycolmap.Reconstruction()
    for g in groups:
        cam = pycolmap.Camera(g.camera.todict())
        cam.camera_id = g.camera_ids[0]
        out.add_camera_with_trivial_rig(cam)
        for image_id in g.image_ids:
            src = rec.images[image_id]
            image = pycolmap.Image(name=src.name, points2D=pycolmap.Point2DList(
                [pycolmap.Point2D(p.xy) for p in src.points2D]), camera_id=cam.camera_id, image_id=image_id)
            out.add_image_with_trivial_frame(image, src.cam_from_world())
    for point in rec.points3D.values():
        track = pycolmap.Track()
        for el in point.track.elements:
            if out.exists_image(el.image_id):
                track.add_element(el.image_id, el.point2D_idx)
        if track.length() >= 2:
            out.add_point3D(point.xyz, track, point.color)
    return out


def apply_groups(rec: pycolmap.Reconstruction, grouped: pycolmap.Reconstruction,
                 groups: list[CameraGroup]) -> pycolmap.Reconstruction:
    """``rec`` (its layout: cameras, rigs, frames) with the poses and group intrinsics of
    ``grouped``, and no points (they are re-triangulated in that layout)."""
    out = pycolmap.Reconstruction(rec)
    for g in groups:
        g.camera = pycolmap.Camera(grouped.cameras[g.camera_ids[0]].todict())
        for cam_id in g.camera_ids:
            out.cameras[cam_id].params = g.camera.params
        for image_id in g.image_ids:
            image = out.images[image_id]
            out.frames[image.frame_id].set_cam_from_world(image.camera_id, grouped.images[image_id].cam_from_world())
    for point_id in list(out.point3D_ids()):
        out.delete_point3D(point_id)
    return out


def intrinsics_change(before: pycolmap.Camera, after: pycolmap.Camera) -> tuple[float, float]:
    """(relative change of the mean focal length, principal point shift in px)."""
    df = after.mean_focal_length() / before.mean_focal_length() - 1
    dpp = float(np.hypot(after.principal_point_x - before.principal_point_x,
                         after.principal_point_y - before.principal_point_y))
    return df, dpp


def checked_unprojection(cam: pycolmap.Camera, uv: np.ndarray, tol: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Normalised coordinates [P x 2] of image points ``uv`` (zeros where invalid) and which of
    them the camera model unprojects to a unique ray [P]: finite, back-projecting onto themselves
    within ``tol`` px, and with an orientation-preserving local map (a distortion that folds
    over converges to the wrong branch, or not at all)."""
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        x = cam.cam_from_img(uv)
        ok = np.all(np.isfinite(x), axis=1)
        x = np.where(ok[:, None], x, 0.0)
        back = cam.img_from_cam(np.concatenate([x, np.ones((len(x), 1))], 1), check_cheirality=False)
        ok &= np.all(np.isfinite(back), axis=1) & (np.linalg.norm(back - uv, axis=1) < tol)
        h = 1e-5  # normalised units: det of d(pixel)/d(normalised) by central differences
        J = []
        for step in (np.array([h, 0.0]), np.array([0.0, h])):
            a = cam.img_from_cam(np.concatenate([x + step, np.ones((len(x), 1))], 1), check_cheirality=False)
            b = cam.img_from_cam(np.concatenate([x - step, np.ones((len(x), 1))], 1), check_cheirality=False)
            J.append((a - b) / (2 * h))
        det = J[0][:, 0] * J[1][:, 1] - J[0][:, 1] * J[1][:, 0]
        ok &= np.isfinite(det) & (det > 0)
    return np.where(ok[:, None], x, 0.0), ok


def coverage_grid(cam: pycolmap.Camera, n: int = 48) -> np.ndarray:
    """An n x n grid over the whole image, borders and corners included, in COLMAP coordinates."""
    u = np.linspace(0.5, cam.width - 0.5, n)
    v = np.linspace(0.5, cam.height - 0.5, n)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], 1)


def invertible_fraction(cam: pycolmap.Camera) -> float:
    """Fraction of the image (on a grid) where the camera model has a unique inverse."""
    return float(checked_unprojection(cam, coverage_grid(cam))[1].mean())
