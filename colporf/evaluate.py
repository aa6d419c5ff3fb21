"""The paper's pose protocol: Sim(3) (Umeyama on camera centres, by image name), then errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from . import ColporfError
from .colmap.colmap_io import read_model
from .colmap.writer import align_centres, sim3_apply
from .geometry import rotation_angle_deg


def camera_poses(rec: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (camera-to-world R, centre) of every posed image."""
    out = {}
    for image in rec.images.values():
        if image.has_pose:
            w_from_c = image.cam_from_world().inverse()
            out[image.name] = (w_from_c.rotation.matrix(), np.asarray(w_from_c.translation))
    return out


def common_rotation(R_a: np.ndarray, R_r: np.ndarray) -> np.ndarray:
    """The world rotation G that best turns the reference orientations ``R_r`` into ``R_a``
    (camera-to-world, [N x 3 x 3]): the chordal mean of R_a R_r^T."""
    U, _, Vt = np.linalg.svd((R_a @ R_r.transpose(0, 2, 1)).sum(0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def evaluate(model: pycolmap.Reconstruction, reference: pycolmap.Reconstruction) -> dict:
    """Per-image and summary rotation (deg) / centre (reference units) errors after alignment,
    and the rotation error's part that every camera shares: the centres fix the alignment's
    rotation, so where they are off the same way the orientations are all turned by one rotation
    (DTU scan65's refined models: 0.08-0.10 deg of their 0.12-0.13 deg mean, a plain BA's 0.13-0.34,
    docs/measurements.md). ``rotation_deg_without_common`` is what is left once that one is removed."""
    pred, ref = camera_poses(model), camera_poses(reference)
    names = sorted(set(pred) & set(ref))
    if len(names) < 3:
        raise ColporfError(f"only {len(names)} images are in both models (by name); need at least 3")
    R_p = np.stack([pred[n][0] for n in names])
    C_p = np.stack([pred[n][1] for n in names])
    R_r = np.stack([ref[n][0] for n in names])
    C_r = np.stack([ref[n][1] for n in names])
    sim = align_centres(C_p, C_r, robust=False)
    R_a, C_a = sim3_apply(sim, R_p, C_p)
    rot = rotation_angle_deg(R_r, R_a)
    G = common_rotation(R_a, R_r)
    rest = rotation_angle_deg(R_r, G.T @ R_a)
    cen = np.linalg.norm(C_a - C_r, axis=1)
    return {
        "num_images": len(names),
        "rotation_deg": {"mean": float(rot.mean()), "median": float(np.median(rot)), "max": float(rot.max())},
        "common_rotation_deg": float(rotation_angle_deg(np.eye(3)[None], G[None])[0]),
        "rotation_deg_without_common": {"mean": float(rest.mean()), "median": float(np.median(rest)),
                                        "max": float(rest.max())},
        "centre": {"mean": float(cen.mean()), "median": float(np.median(cen)), "max": float(cen.max())},
        "sim3": {"scale": float(sim.scale), "rotation_xyzw": sim.rotation.quat.tolist(),
                 "translation": np.asarray(sim.translation).tolist()},
        "per_image": [{"name": n, "rotation_deg": float(r), "centre": float(c)} for n, r, c in zip(names, rot, cen)],
    }


def evaluate_paths(model: Path, reference: Path) -> dict:
    return evaluate(read_model(model), read_model(reference))


def perturb(rec: pycolmap.Reconstruction, rotation_deg: float, centre_frac: float, seed: int) -> pycolmap.Reconstruction:
    """A copy with every pose disturbed: a random-axis rotation of exactly ``rotation_deg`` about
    the camera centre, and a random centre shift of ``centre_frac`` x the camera spread radius.
    A multi-camera frame moves as one, about its first image's centre (its rig stays as it is).
    For robustness studies and tests; points are left as they are."""
    rng = np.random.default_rng(seed)
    out = pycolmap.Reconstruction(rec)
    centres = np.stack([im.projection_center() for im in rec.images.values() if im.has_pose])
    radius = float(np.linalg.norm(centres - centres.mean(0), axis=1).mean())
    moved: set[int] = set()
    for image in out.images.values():
        if not image.has_pose or image.frame_id in moved:
            continue
        moved.add(image.frame_id)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        dR = pycolmap.Rotation3d(axis * np.radians(rotation_deg)).matrix()
        shift = rng.normal(size=3)
        shift *= centre_frac * radius / np.linalg.norm(shift)
        w_from_c = image.cam_from_world().inverse()
        R = dR @ w_from_c.rotation.matrix()
        C = np.asarray(w_from_c.translation) + shift
        out.frames[image.frame_id].set_cam_from_world(image.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R.T), -R.T @ C))
    return out
