"""Physical cameras behind COLMAP's camera entries, what the evidence lets each one refine, and
where a camera model can be inverted.

COLMAP's default (``ImageReader.single_camera 0``) gives every image its own camera, and SfM
then fits each one separately: on a phone capture of 58 photos the focal lengths range from
689 to 1829 px around 1380; on a 96-photo capture of one camera from 389 to 4897 px, with
distortions that cannot be inverted over the image. Refining each such camera on its own lets
focal length, principal point and distortion absorb pose error, and their fitted values say
little about which photos one camera took. So the candidate physical cameras come from what the
photos say (:func:`physical_groups`: EXIF make, model and focal length where present, camera
model, image size, portrait or landscape), whatever their fitted intrinsics; a group is refined
as one camera, and the held-out pairs decide whether that grouping is kept. A photo turned by a
quarter turn shares its group's parameters with the axes swapped (:func:`turned`): COLMAP cannot
say so, so the written cameras stay one per image, consistent with each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
from PIL import Image as PILImage

from .. import logger
from .rigs import copy_rig, rig_cameras

MIN_FOCAL_TOLERANCE = 0.05  # a group's focal length may move this fraction from where it started ...
MAX_FOCAL_TOLERANCE = 0.5  # ... or up to this much, as far as its members' fitted focal lengths spread
MIN_PP_TOLERANCE = 0.02  # the same for the principal point, as a fraction of the image diagonal
MAX_PP_TOLERANCE = 0.1
REPOSE_MIN_INLIERS = 12  # 2D-3D inliers an image needs to be re-posed with its group's camera
TURNS = {  # quarter turn t -> parameter -> (source parameter, sign, offset by "width" or "height" of the source)
    1: {"fx": ("fy", 1, None), "fy": ("fx", 1, None), "cx": ("cy", -1, "height"), "cy": ("cx", 1, None),
        "p1": ("p2", 1, None), "p2": ("p1", -1, None), "sx1": ("sy1", -1, None), "sy1": ("sx1", 1, None)},
    -1: {"fx": ("fy", 1, None), "fy": ("fx", 1, None), "cx": ("cy", 1, None), "cy": ("cx", -1, "width"),
         "p1": ("p2", -1, None), "p2": ("p1", 1, None), "sx1": ("sy1", 1, None), "sy1": ("sx1", -1, None)},
}
RADIAL = {"f", "k", "k1", "k2", "k3", "k4", "k5", "k6", "omega"}  # unchanged by a quarter turn
WITH_K2 = {"SIMPLE_RADIAL": "RADIAL", "SIMPLE_RADIAL_FISHEYE": "RADIAL_FISHEYE"}  # the same + k2 (see radial_k2)


@dataclass
class CameraGroup:
    """Cameras refined as one: ``camera_ids`` share the parameters of ``camera`` (the group's
    frame), each turned by ``turns`` quarter turns (:func:`turned`; 0 where absent)."""

    camera_ids: list[int]
    image_ids: list[int]
    camera: pycolmap.Camera  # the shared initial parameters, id of the first member
    free: str = "none"  # none | focal-pp | all: what the evidence supports (see ``set_freedom``)
    initial: pycolmap.Camera | None = None  # ``camera`` as grouped, before any refinement
    turns: dict[int, int] = field(default_factory=dict)
    focal_tolerance: float = MIN_FOCAL_TOLERANCE  # relative focal change beyond which a BA ran away
    pp_tolerance: float = MIN_PP_TOLERANCE  # principal point shift (fraction of the diagonal) likewise

    def __post_init__(self) -> None:
        if self.initial is None:
            self.initial = pycolmap.Camera(self.camera.todict())

    def member(self, cam_id: int) -> pycolmap.Camera:
        """The group's camera as COLMAP camera ``cam_id`` sees it."""
        cam = turned(self.camera, self.turns.get(cam_id, 0))
        cam.camera_id = cam_id
        return cam

    def describe(self) -> dict:
        """What report.json records of the group."""
        return {"camera_ids": self.camera_ids, "images": len(self.image_ids), "model": self.camera.model_name,
                "size": [self.camera.width, self.camera.height], "refined": self.free,
                "turned": sorted(c for c in self.camera_ids if self.turns.get(c)),
                "params": list(map(float, self.camera.params))}


def radial_k2(cam: pycolmap.Camera, add: bool) -> pycolmap.Camera:
    """A copy of ``cam`` with a second radial coefficient (SIMPLE_RADIAL -> RADIAL, likewise the
    fisheye pair; k2 = 0 is the same projection), or (``add`` false) without it again. COLMAP's
    default model has one radial term, which suits an incremental SfM that starts from few views;
    a bundle adjustment of a whole model has the observations for two. On DTU scan65 (49 views,
    47k observations) SIMPLE_RADIAL fits k = 0.028 and leaves the poses 0.160 deg off the
    calibration; with k1, k2 (k2 = 0.53 from either start) they are 0.128."""
    out = pycolmap.Camera(cam.todict())
    simpler = {v: k for k, v in WITH_K2.items()}
    if add and cam.model_name in WITH_K2:
        out.model, out.params = getattr(pycolmap.CameraModelId, WITH_K2[cam.model_name]), [*cam.params, 0.0]
    elif not add and cam.model_name in simpler:
        out.model, out.params = getattr(pycolmap.CameraModelId, simpler[cam.model_name]), list(cam.params[:-1])
    return out


def can_turn(cam: pycolmap.Camera) -> bool:
    return set(cam.params_info.replace(" ", "").split(",")) <= RADIAL | set(TURNS[1])


def turned(cam: pycolmap.Camera, turn: int) -> pycolmap.Camera:
    """``cam`` for its images turned by a quarter turn clockwise (``turn`` 1: pixel (u, v) goes to
    (H - v, u), camera axes x' = -y, y' = x) or counter-clockwise (-1: (v, W - u)); 0 is a copy.
    Exact for the pinhole part, radial terms are unchanged, tangential and thin-prism terms rotate."""
    out = pycolmap.Camera(cam.todict())
    if turn == 0:
        return out
    names = cam.params_info.replace(" ", "").split(",")
    src = dict(zip(names, cam.params))
    size = {"width": cam.width, "height": cam.height}
    params = []
    for name in names:
        if name in RADIAL:
            params.append(src[name])
            continue
        other, sign, offset = TURNS[turn][name]
        params.append(sign * src[other] + (size[offset] if offset else 0.0))
    out.width, out.height = cam.height, cam.width
    out.params = params
    return out


def distortion_turn(cam: pycolmap.Camera, turn: int, dim: int) -> np.ndarray:
    """[dim x dim]: a change of the group's distortion parameters (``cam``'s extra parameters,
    zero-padded to ``dim``) as the member turned by ``turn`` sees it (:func:`turned`, linear)."""
    names = cam.params_info.replace(" ", "").split(",")
    extra = [names[i] for i in cam.extra_params_idxs()][:dim]
    out = np.eye(dim)
    if turn == 0:
        return out
    for row, name in enumerate(extra):
        if name not in RADIAL and name in TURNS[turn]:
            other, sign, _ = TURNS[turn][name]
            out[row] = 0.0
            out[row, extra.index(other)] = sign
    return out


def turn_rotation(turn: int) -> np.ndarray:
    """The camera axes of a turned image from the group's: x_turned = R x_group."""
    c, s = np.cos(turn * np.pi / 2), np.sin(turn * np.pi / 2)
    return np.array([[round(c), -round(s), 0.0], [round(s), round(c), 0.0], [0.0, 0.0, 1.0]])


def turn_pixels(uv: np.ndarray, turn: int, size: tuple[int, int]) -> np.ndarray:
    """Pixels of a turned image (COLMAP coordinates) in the group's frame, whose size is ``size``."""
    w, h = size
    u, v = uv[:, 0], uv[:, 1]
    if turn == 1:  # (u', v') = (h - v, u)
        return np.stack([v, h - u], 1)
    if turn == -1:  # (u', v') = (v, w - u)
        return np.stack([w - v, u], 1)
    return uv.copy()


def photo_tags(path: Path) -> tuple:
    """(make, model, focal length in mm) from a photo's EXIF, or () where it has none."""
    try:
        with PILImage.open(path) as im:
            exif = im.getexif()
            focal = exif.get_ifd(0x8769).get(0x920A)
    except Exception:  # an unreadable or EXIF-less file says nothing
        return ()
    make, model = exif.get(0x010F), exif.get(0x0110)
    if not (make or model):
        return ()
    return (str(make or "").strip(), str(model or "").strip(), round(float(focal), 2) if focal else None)


def _images_of(rec: pycolmap.Reconstruction, image_ids: list[int]) -> dict[int, list[int]]:
    """Camera id -> its images among ``image_ids``."""
    out: dict[int, list[int]] = {}
    for i in image_ids:
        out.setdefault(rec.images[i].camera_id, []).append(i)
    return out


def physical_groups(rec: pycolmap.Reconstruction, image_ids: list[int], tags: dict[int, tuple]) -> list[CameraGroup]:
    """Candidate physical cameras from what the photos say, whatever their fitted intrinsics:
    COLMAP cameras whose first image's EXIF ``tags`` (make, model, focal length; see
    :func:`photo_tags`), camera model and image size (either orientation) agree form one group.
    The orientation most of its images have is the group's frame; the others join it turned
    (:func:`turn_direction`). The shared start is the members' median in that frame, without
    distortion where the median's would not be invertible over the image. The sensors of a
    multi-camera rig are distinct cameras (and a rig cannot hold one camera twice): each stays
    a group of its own."""
    images_of = _images_of(rec, image_ids)
    alone = rig_cameras(rec)
    by_key: dict[tuple, list[int]] = {}
    for cam_id in sorted(images_of):
        cam = rec.cameras[cam_id]
        side = (max(cam.width, cam.height), min(cam.width, cam.height)) if can_turn(cam) else (cam.width, cam.height)
        key = ("rig sensor", cam_id) if cam_id in alone else (cam.model_name, side, tags.get(images_of[cam_id][0], ()))
        by_key.setdefault(key, []).append(cam_id)
    groups = []
    for members in by_key.values():
        cams = {c: rec.cameras[c] for c in members}
        landscape = sum(len(images_of[c]) * (cams[c].width >= cams[c].height) for c in members)
        wide = landscape * 2 >= sum(len(images_of[c]) for c in members)
        native = [c for c in members if (cams[c].width >= cams[c].height) == wide or cams[c].width == cams[c].height]
        turn = turn_direction([cams[c] for c in native], [cams[c] for c in members if c not in native])
        turns = {c: turn for c in members if c not in native}
        frame = np.stack([turned(cams[c], -turns.get(c, 0)).params for c in members])
        cam = turned(cams[native[0]], 0)
        cam.params = np.median(frame, axis=0)
        if invertible_fraction(cam) < 1.0:
            cam.params = [0.0 if k in cam.extra_params_idxs() else p for k, p in enumerate(cam.params)]
        focal = frame[:, cam.focal_length_idxs()].mean(1)
        spread = float(np.percentile(np.abs(focal / np.median(focal) - 1), 75))
        pp = frame[:, cam.principal_point_idxs()]
        pp_spread = float(np.percentile(np.linalg.norm(pp - np.median(pp, 0), axis=1), 75))
        diag = float(np.hypot(cam.width, cam.height))
        cam.camera_id = members[0]
        groups.append(CameraGroup(
            members, [i for c in members for i in images_of[c]], cam, turns=turns,
            focal_tolerance=float(np.clip(2 * spread, MIN_FOCAL_TOLERANCE, MAX_FOCAL_TOLERANCE)),
            # members that disagree on the focal length (SfM over-fits) say little of the principal
            # point either, even where it was never refined (tank: all at the centre, 31 px off it)
            pp_tolerance=float(np.clip(max(2 * pp_spread / diag, spread), MIN_PP_TOLERANCE, MAX_PP_TOLERANCE))))
    return groups


def turn_direction(native: list[pycolmap.Camera], others: list[pycolmap.Camera]) -> int:
    """The quarter turn (1 clockwise, -1 counter-clockwise) that brings the turned cameras'
    fitted principal points closest to the others' (a tie, e.g. all at the centre, is
    clockwise: the difference is then only the principal point's offset from the centre, which
    the bundle adjustment refines)."""
    if not native or not others:
        return 1
    ref = np.median([[c.principal_point_x, c.principal_point_y] for c in native], axis=0)
    cost = {}
    for t in (1, -1):
        pp = np.median([[u.principal_point_x, u.principal_point_y] for c in others for u in [turned(c, -t)]], axis=0)
        cost[t] = float(np.linalg.norm(pp - ref))
    return -1 if cost[-1] < cost[1] - 0.5 else 1


def apart_groups(rec: pycolmap.Reconstruction, image_ids: list[int]) -> list[CameraGroup]:
    """Every COLMAP camera on its own."""
    images_of = _images_of(rec, image_ids)
    return [CameraGroup([c], images_of[c], pycolmap.Camera(rec.cameras[c].todict())) for c in sorted(images_of)]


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


def _turned_pose(pose: pycolmap.Rigid3d, turn: int) -> pycolmap.Rigid3d:
    """cam_from_world of the image turned by ``turn`` from that of the unturned one."""
    return pycolmap.Rigid3d(pycolmap.Rotation3d(turn_rotation(turn)), np.zeros(3)) * pose


def regrouped(rec: pycolmap.Reconstruction, groups: list[CameraGroup]) -> pycolmap.Reconstruction:
    """A copy of ``rec`` (posed images and points) in which each group is one camera, for a
    bundle adjustment that shares its parameters: a turned image's keypoints and pose are turned
    back into the group's frame. Image ids are kept. Multi-camera rigs and their frames are kept
    (their sensors are groups of one, never turned: :func:`physical_groups`; rig and frame ids may
    change); every other image gets a frame of its own on its group camera's rig."""
    out = pycolmap.Reconstruction()
    in_rigs = rig_cameras(rec)
    for g in groups:
        cam = pycolmap.Camera(g.camera.todict())
        cam.camera_id = g.camera_ids[0]
        if cam.camera_id in in_rigs:
            out.add_camera(cam)
            continue
        out.add_camera_with_trivial_rig(cam)
        for image_id in g.image_ids:
            src = rec.images[image_id]
            turn = g.turns.get(src.camera_id, 0)
            out.add_image_with_trivial_frame(_copy_image(src, cam, turn), _turned_pose(src.cam_from_world(), -turn))
    registered = {i for g in groups for i in g.image_ids}
    rig_ids = {}
    for rig_id in sorted(r for r in rec.rigs if rec.rigs[r].num_sensors() > 1):
        rig_ids[rig_id] = max(out.rigs, default=0) + 1  # clear of the trivial rigs' ids (their cameras')
        out.add_rig(copy_rig(rec.rigs[rig_id], rig_ids[rig_id]))
    for src_frame in rec.frames.values():
        if src_frame.rig_id in rig_ids and src_frame.has_pose():
            frame = pycolmap.Frame(frame_id=max(out.frames, default=0) + 1, rig_id=rig_ids[src_frame.rig_id])
            frame.rig_from_world = src_frame.rig_from_world
            images = [_copy_image(rec.images[d.id], out.cameras[rec.images[d.id].camera_id], 0, frame.frame_id)
                      for d in src_frame.image_ids if d.id in registered]
            for image in images:
                frame.add_data_id(image.data_id)
            out.add_frame(frame)
            for image in images:
                out.add_image(image)
    for point in rec.points3D.values():
        track = pycolmap.Track()
        for el in point.track.elements:
            if out.exists_image(el.image_id):
                track.add_element(el.image_id, el.point2D_idx)
        if track.length() >= 2:
            out.add_point3D(point.xyz, track, point.color)
    return out


def _copy_image(src: pycolmap.Image, cam: pycolmap.Camera, turn: int, frame_id: int | None = None) -> pycolmap.Image:
    """``src`` (name, id, keypoints turned by ``turn`` into ``cam``'s frame) on camera ``cam``."""
    uv = turn_pixels(np.array([p.xy for p in src.points2D]).reshape(-1, 2), turn, (cam.width, cam.height))
    image = pycolmap.Image(name=src.name, points2D=pycolmap.Point2DList([pycolmap.Point2D(x) for x in uv]),
                           camera_id=cam.camera_id, image_id=src.image_id)
    if frame_id is not None:
        image.frame_id = frame_id
    return image


def apply_groups(rec: pycolmap.Reconstruction, grouped: pycolmap.Reconstruction,
                 groups: list[CameraGroup]) -> pycolmap.Reconstruction:
    """``rec`` (its layout: cameras, rigs, frames) with the poses and group intrinsics of
    ``grouped`` (turned back for turned members) and its rigs' sensor_from_rig (matched by
    reference sensor), and no points (they are re-triangulated in that layout)."""
    out = pycolmap.Reconstruction(rec)
    by_ref = {r.ref_sensor_id: r for r in grouped.rigs.values() if r.num_sensors() > 1}
    for rig in out.rigs.values():
        fitted = by_ref.get(rig.ref_sensor_id)
        for sensor, sensor_from_rig in (fitted.non_ref_sensors.items() if fitted else ()):
            if sensor_from_rig is not None:
                rig.set_sensor_from_rig(sensor, sensor_from_rig)
    for g in groups:
        g.camera = pycolmap.Camera(grouped.cameras[g.camera_ids[0]].todict())
        for cam_id in g.camera_ids:
            cam = g.member(cam_id)
            if cam.model_name != out.cameras[cam_id].model_name:  # gained k2 (radial_k2)
                out.cameras[cam_id] = cam
            else:
                out.cameras[cam_id].params = cam.params
        for image_id in g.image_ids:
            image = out.images[image_id]
            pose = _turned_pose(grouped.images[image_id].cam_from_world(), g.turns.get(image.camera_id, 0))
            out.frames[image.frame_id].set_cam_from_world(image.camera_id, pose)
    for point_id in list(out.point3D_ids()):
        out.delete_point3D(point_id)
    return out


def onto_groups(rec: pycolmap.Reconstruction, groups: list[CameraGroup], tol: float = 1e-6) -> pycolmap.Reconstruction:
    """A copy of ``rec`` in which every camera has its group's parameters, and every image whose
    camera that changed is posed again with them, on its triangulated keypoints (robust absolute
    pose, then refinement): poses an SfM fitted together with per-image intrinsics that were off
    would otherwise start the shared bundle adjustment far from its optimum. An image with too
    few inliers keeps its pose. Points are kept (re-triangulate before trusting them)."""
    out = pycolmap.Reconstruction(rec)
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.random_seed = 0
    moved = kept = 0
    for g in groups:
        for cam_id in g.camera_ids:
            cam = g.member(cam_id)
            before = np.asarray(out.cameras[cam_id].params)
            out.cameras[cam_id].params = cam.params
            if np.allclose(before, cam.params, rtol=tol, atol=tol):
                continue
            for image_id in (i for i in g.image_ids if out.images[i].camera_id == cam_id):
                image = out.images[image_id]
                if len(out.frames[image.frame_id].image_ids) > 1:  # one sensor may not move its rig's frame
                    kept += 1
                    continue
                obs = [(p.xy, out.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
                found = None
                if len(obs) >= REPOSE_MIN_INLIERS:
                    uv, xyz = (np.array(v, dtype=np.float64) for v in zip(*obs))
                    found = pycolmap.estimate_and_refine_absolute_pose(uv, xyz, cam, opts)
                if found is not None and int(np.sum(found["inlier_mask"])) >= REPOSE_MIN_INLIERS:
                    out.frames[image.frame_id].set_cam_from_world(cam_id, found["cam_from_world"])
                    moved += 1
                else:
                    kept += 1
    if moved or kept:
        logger.info("cameras: %d images posed again with their group's camera (%d kept their pose: too few"
                    " inliers, or in a multi-camera frame)", moved, kept)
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
