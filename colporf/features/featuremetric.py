"""Featuremetric bundle adjustment: poses and points moved so that every projection of a 3D point
looks like the point's reference descriptor (the second half of Pixel-Perfect SfM).

Keypoint adjustment (:mod:`colporf.features.keypoints`) aligns each track to one fixed reference keypoint,
which keeps that keypoint's SIFT noise; here the 3D point is the gauge. Each point's reference is a
robust (Cauchy) mean of its observations' descriptors, fixed before the optimisation, and the
cost is sum rho(|d_ij(pi(T_i, X_j)) - f_j|^2) over the observations, with the same weight-free
descriptors, windows and SIFT-frame warps as keypoint adjustment (no dense map of a whole image).

The descriptor depends on the parameters only through the 2-D projection, so each Gauss-Newton
step is a geometric BA step with a 2 x 2 information matrix per observation (w J_d^T J_d: the
window's texture decides how much, and in which direction, an observation constrains); it is
solved with the points eliminated (Schur complement) and a Levenberg-Marquardt damping. Poses
and points move, and, where asked, the intrinsics the geometric BA freed (measured worse on DTU
scan65 and the bundled scene, so not by default). One image's pose is the gauge; the scale's
direction is held by the damping. Multi-camera rigs are not handled.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pycolmap
import scipy.sparse as sp
import torch
from tqdm import tqdm

from .. import logger
from ..colmap.cameras import CameraGroup
from ..colmap.colmap_io import ImageStore
from ..config import FeaturemetricConfig, KeypointConfig
from ..profiling import step
from .keypoints import (MAX_AFFINE, Describer, Tracks, contrast, crop_radius, extract_windows, read_shapes,
                        relative_warps)


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], -2)


def _exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices [n x 3 x 3] of axis-angle vectors [n x 3] (Rodrigues)."""
    theta = np.linalg.norm(w, axis=1)[:, None, None]
    K = _skew(w)
    small = theta < 1e-12
    theta = np.where(small, 1.0, theta)
    return np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta ** 2 * (K @ K)


class _Problem:
    """The observations of ``rec``'s points with their windows, warps and reference descriptors."""

    def __init__(self, rec: pycolmap.Reconstruction, database: Path, images: ImageStore, image_ids: list[int],
                 kconf: KeypointConfig):
        self.rec, self.image_ids, self.kconf = rec, image_ids, kconf
        pos = {i: k for k, i in enumerate(image_ids)}
        img, kp, pt, self.point_ids = [], [], [], []
        for pid, p in rec.points3D.items():
            elements = [e for e in p.track.elements if e.image_id in pos]
            if len(elements) < 2:
                continue
            img += [pos[e.image_id] for e in elements]
            kp += [e.point2D_idx for e in elements]
            pt += [len(self.point_ids)] * len(elements)
            self.point_ids.append(pid)
        self.img, self.kp, self.pt = np.array(img, np.int64), np.array(kp, np.int64), np.array(pt, np.int64)
        self.by_image = [np.flatnonzero(self.img == k) for k in range(len(image_ids))]  # observations per image
        xy_all = {i: np.array([q.xy for q in rec.images[i].points2D]) for i in image_ids}
        self.uv0 = np.stack([xy_all[image_ids[k]][j] for k, j in zip(self.img, self.kp)]) if len(img) else \
            np.zeros((0, 2))
        first = np.concatenate([[0], np.flatnonzero(np.diff(self.pt)) + 1]) if len(pt) else np.zeros(0, np.int64)
        tracks = Tracks(self.img, self.kp, self.pt, first[self.pt])
        shapes = read_shapes(database, image_ids)
        self.warps = relative_warps(tracks, [shapes.get(i, np.zeros((len(xy_all[i]), 2, 2))) for i in image_ids],
                                    images.scale)
        self.radius = crop_radius(kconf)
        self.windows, self.origin = extract_windows(images, tracks, self.uv0, self.radius)
        self.scale = images.scale[self.img]  # full-resolution px per stored px, x and y
        self.xy0 = self.window_xy(self.uv0)
        self.usable = np.concatenate([
            (contrast(self.windows[sl], torch.from_numpy(self.xy0[sl]).float(), kconf.patch)
             >= kconf.min_contrast).numpy() for sl in self.chunks()]) if len(img) else np.zeros(0, bool)
        if not self.usable.any():  # nothing to align (no track, or no texture): nothing will move
            self.reference = np.zeros((len(self.point_ids), 0))
            return
        self.reference = self._references()
        if kconf.affine:  # the rest of each window's warp, fitted against the reference, then the reference again
            self._fit_affine()
            self.reference = self._references()

    def window_xy(self, uv: np.ndarray) -> np.ndarray:
        return uv / self.scale - 0.5 - self.origin

    def chunks(self) -> list[slice]:
        step = self.kconf.chunk
        return [slice(b, min(b + step, len(self.img))) for b in range(0, len(self.img), step)]

    def describe(self, xy: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Unit descriptors [n x D] at window positions ``xy``, and their Jacobian [n x D x 2]."""
        ds, Js = [], []
        with torch.no_grad():
            for sl in self.chunks():
                desc = Describer(self.windows[sl], self.kconf, self.warps[sl])
                theta = torch.from_numpy(xy[sl]).float()
                if jacobian:
                    d, J = desc.with_jacobian(theta)
                    Js.append(J.double().numpy())
                else:
                    d = desc(theta)
                ds.append(d.double().numpy())
        return np.concatenate(ds), (np.concatenate(Js) if jacobian else None)

    def _fit_affine(self, iters: int = 5) -> None:
        """Each observation's affine window correction (what the SIFT frames miss of the warp between
        the views; KA's, here against the point's reference), folded into ``warps``; its position
        stays. Gauss-Newton on the A columns of the descriptor Jacobian, bounded like KA's."""
        target = self.reference[self.pt]
        with torch.no_grad():
            for sl in self.chunks():
                desc = Describer(self.windows[sl], self.kconf, self.warps[sl])
                theta = torch.cat([torch.from_numpy(self.xy0[sl]).float(), torch.zeros(sl.stop - sl.start, 4)], 1)
                f = torch.from_numpy(target[sl]).float()
                for _ in range(iters):
                    d, J = desc.with_jacobian(theta)
                    Ja = J[..., 2:]
                    H = Ja.transpose(1, 2) @ Ja + 1e-3 * torch.eye(4)
                    step = torch.linalg.solve(H, (Ja.transpose(1, 2) @ (d - f)[..., None]))[..., 0]
                    theta[:, 2:] = (theta[:, 2:] - step).clamp(-MAX_AFFINE, MAX_AFFINE)
                A = theta[:, 2:].view(-1, 2, 2).double().numpy()
                self.warps[sl] = self.warps[sl] @ (np.eye(2) + A)

    def _references(self) -> np.ndarray:
        """[points x D]: each point's robust mean descriptor (Cauchy IRLS) over its usable observations."""
        d, _ = self.describe(self.xy0, jacobian=False)
        c2 = self.kconf.cauchy ** 2
        w = self.usable.astype(np.float64)
        f = np.zeros((len(self.point_ids), d.shape[1]))
        for _ in range(5):
            f[:] = 0
            np.add.at(f, self.pt, w[:, None] * d)
            f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
            r2 = ((d - f[self.pt]) ** 2).sum(1)
            w = self.usable / (1 + r2 / c2)
        return f


def _project(prob: _Problem, R: np.ndarray, t: np.ndarray, X: np.ndarray, cams: dict[int, pycolmap.Camera],
             blocks: list[tuple[list[int], np.ndarray]] | None = None) -> tuple:
    """Window positions [n x 2] of every observation, which are in front of their camera, and,
    with ``blocks`` (the refined intrinsics: camera ids sharing them, parameter indices), the
    points in the camera frames [n x 3], d xy / d X_cam [n x 2 x 3], d xy / d intrinsics
    [n x 2 x P] and each of those P columns' index among the intrinsics (-1: none); central
    differences."""
    Xc = np.einsum("nab,nb->na", R[prob.img], X[prob.pt]) + t[prob.img]
    uv = np.zeros((len(Xc), 2))
    jac = blocks is not None
    width = max((len(idx) for _, idx in blocks), default=0) if jac else 0
    J, Jk, col = np.zeros((len(Xc), 2, 3)), np.zeros((len(Xc), 2, width)), np.full((len(Xc), width), -1)
    offsets, where = 0, {}
    for cam_ids, idx in blocks or ():
        where.update({c: (offsets, idx) for c in cam_ids})
        offsets += len(idx)
    for image_id, sel in zip(prob.image_ids, prob.by_image):
        if not len(sel):
            continue
        cam_id = prob.rec.images[image_id].camera_id
        cam = cams[cam_id]
        uv[sel] = cam.img_from_cam(Xc[sel], check_cheirality=False)
        if not jac:
            continue
        h = 1e-5 * np.abs(Xc[sel, 2:3]).clip(1e-9)
        for a in range(3):
            e = np.zeros(3)
            e[a] = 1.0
            J[sel, :, a] = (cam.img_from_cam(Xc[sel] + h * e, check_cheirality=False)
                            - cam.img_from_cam(Xc[sel] - h * e, check_cheirality=False)) / (2 * h)
        if cam_id in where:
            base, idx = where[cam_id]
            moved = pycolmap.Camera(cam.todict())
            for m, q in enumerate(idx):
                params = cam.params.copy()
                hq = 1e-6 * max(abs(params[q]), 1.0)
                params[q] += hq
                moved.params = params
                plus = moved.img_from_cam(Xc[sel], check_cheirality=False)
                params[q] -= 2 * hq
                moved.params = params
                Jk[sel, :, m] = (plus - moved.img_from_cam(Xc[sel], check_cheirality=False)) / (2 * hq)
                col[sel, m] = base + m
    xy = prob.window_xy(uv)
    if not jac:
        return xy, Xc[:, 2] > 0
    return xy, Xc[:, 2] > 0, Xc, J / prob.scale[:, :, None], Jk / prob.scale[:, :, None], col  # -> stored px


def _cost(prob: _Problem, xy: np.ndarray, front: np.ndarray, c2: float,
          jacobian: bool = False) -> tuple[float, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Total Cauchy cost (an observation off its window's bound costs the largest distance), the
    residuals, IRLS weights, descriptor Jacobians and which observations count."""
    valid = prob.usable & front & (np.linalg.norm(xy - prob.xy0, axis=1) <= prob.kconf.max_offset)
    safe = np.where(valid[:, None], xy, prob.xy0)
    d, J = prob.describe(safe, jacobian)
    r = d - prob.reference[prob.pt]
    r2 = np.where(valid, (r * r).sum(1), 4.0)
    rho = c2 * np.log1p(r2 / c2)
    return float(rho[prob.usable].sum()), r, valid / (1 + r2 / c2), J, valid


def _step(prob: _Problem, R: np.ndarray, t: np.ndarray, X: np.ndarray, cams: dict[int, pycolmap.Camera],
          blocks: list[tuple[list[int], np.ndarray]], lam: float, c2: float) -> tuple[np.ndarray, np.ndarray,
                                                                                        np.ndarray]:
    """One damped Gauss-Newton step: pose increments [N x 6], intrinsics increments [P], point
    increments [M x 3]. The camera side (poses, then intrinsics) is solved on the points' Schur
    complement."""
    xy, front, Xc, Jxy, Jk, col = _project(prob, R, t, X, cams, blocks)
    _, r, w, Jd, valid = _cost(prob, xy, front, c2, jacobian=True)
    w = np.where(valid, w, 0.0)
    H = w[:, None, None] * np.einsum("nda,ndb->nab", Jd, Jd)  # [n x 2 x 2] per-observation information
    g = w[:, None] * np.einsum("nda,nd->na", Jd, r)
    N, M, P = len(prob.image_ids), len(prob.point_ids), sum(len(idx) for _, idx in blocks)
    n_cam = 6 * N + P
    # camera-side columns of each observation: its pose's 6, then its camera's intrinsics (padding -> a dummy)
    Jc = np.concatenate([Jxy @ np.concatenate([-_skew(Xc), np.broadcast_to(np.eye(3), Xc.shape + (3,))], 2), Jk], 2)
    cc = np.concatenate([6 * prob.img[:, None] + np.arange(6), np.where(col >= 0, 6 * N + col, n_cam)], 1)
    Jp = Jxy @ R[prob.img]  # [n x 2 x 3]
    U = Jc.transpose(0, 2, 1) @ H @ Jc  # [n x q x q]
    q = Jc.shape[2]
    Umat = sp.coo_matrix((U.ravel(), (np.repeat(cc, q, 1).ravel(), np.tile(cc, (1, q)).ravel())),
                         shape=(n_cam + 1, n_cam + 1)).toarray()[:n_cam, :n_cam]
    gc = np.bincount(cc.ravel(), np.einsum("nab,na->nb", Jc, g).ravel(), minlength=n_cam + 1)[:n_cam]
    V = np.zeros((M, 3, 3))
    np.add.at(V, prob.pt, Jp.transpose(0, 2, 1) @ H @ Jp)
    gp = np.zeros((M, 3))
    np.add.at(gp, prob.pt, np.einsum("nab,na->nb", Jp, g))
    Wo = Jc.transpose(0, 2, 1) @ H @ Jp  # [n x q x 3]
    rows = np.repeat(cc[:, :, None], 3, 2)
    cols = np.repeat((3 * prob.pt[:, None, None] + np.arange(3)[None, None, :]), q, 1)
    W = sp.csr_matrix((Wo.ravel(), (rows.ravel(), cols.ravel())), shape=(n_cam + 1, 3 * M))[:n_cam]
    eye3 = np.eye(3)
    Vinv = np.linalg.inv(V + lam * np.diagonal(V, axis1=1, axis2=2)[:, :, None] * eye3 + 1e-12 * eye3)
    Vinv_sp = sp.bsr_matrix((Vinv, np.arange(M), np.arange(M + 1)), shape=(3 * M, 3 * M)).tocsr()
    WV = W @ Vinv_sp
    S = Umat + lam * np.diag(np.diag(Umat)) - (WV @ W.T).toarray()
    rhs = -gc + WV @ gp.ravel()
    dc = np.zeros(n_cam)
    free = slice(6, None)  # the first image's pose is the gauge
    dc[free] = np.linalg.solve(S[free, free] + 1e-12 * np.eye(n_cam - 6), rhs[free])
    dp = (Vinv @ (-gp - (W.T @ dc).reshape(M, 3))[..., None])[..., 0]
    return dc[:6 * N].reshape(N, 6), dc[6 * N:], dp


def _with_intrinsics(cams: dict[int, pycolmap.Camera], blocks: list[tuple[list[int], np.ndarray]],
                     dk: np.ndarray) -> dict[int, pycolmap.Camera]:
    out = dict(cams)
    base = 0
    for cam_ids, idx in blocks:
        for c in cam_ids:
            cam = pycolmap.Camera(cams[c].todict())
            params = cam.params.copy()
            params[idx] += dk[base:base + len(idx)]
            cam.params = params
            out[c] = cam
        base += len(idx)
    return out


def intrinsics_blocks(rec: pycolmap.Reconstruction, groups: list[CameraGroup],
                      conf: FeaturemetricConfig) -> list[tuple[list[int], np.ndarray]]:
    """What the featuremetric BA refines of the intrinsics (nothing unless ``conf.intrinsics``):
    for each camera group that the geometric BA refined and whose members share their parameters
    as they are (no turned member), the member cameras and the parameter indices it freed (focal
    length and principal point, and the distortion where ``all``)."""
    blocks = []
    for g in groups if conf.intrinsics else ():
        if g.free == "none" or any(g.turns.get(c) for c in g.camera_ids):
            continue
        cam = rec.cameras[g.camera_ids[0]]
        idx = [*cam.focal_length_idxs(), *cam.principal_point_idxs()]
        if g.free == "all":
            idx += list(cam.extra_params_idxs())
        blocks.append((list(g.camera_ids), np.array(sorted(idx), np.int64)))
    return blocks


@step("featuremetric bundle adjustment")
def featuremetric_ba(rec: pycolmap.Reconstruction, database: Path, images: ImageStore, image_ids: list[int],
                     kconf: KeypointConfig, conf: FeaturemetricConfig, show_progress: bool,
                     blocks: list[tuple[list[int], np.ndarray]] = ()) -> tuple[pycolmap.Reconstruction, dict]:
    """``rec`` with its poses, points and the intrinsics in ``blocks`` (:func:`intrinsics_blocks`;
    none: the cameras as they are) refined on the featuremetric cost, and the figures for the
    report. ``database`` holds the SIFT frames of ``rec``'s keypoints (the windows' warps);
    ``images`` are the stored images, in ``image_ids`` order."""
    t0 = time.perf_counter()
    prob = _Problem(rec, database, images, image_ids, kconf)
    blocks = list(blocks)
    c2 = kconf.cauchy ** 2
    R = np.stack([rec.images[i].cam_from_world().rotation.matrix() for i in image_ids])
    t = np.stack([rec.images[i].cam_from_world().translation for i in image_ids])
    X = np.stack([rec.points3D[p].xyz for p in prob.point_ids]) if prob.point_ids else np.zeros((0, 3))
    cams = {c: pycolmap.Camera(cam.todict()) for c, cam in rec.cameras.items()}
    n_obs = int(prob.usable.sum())
    cost0 = cost = _cost(prob, *_project(prob, R, t, X, cams), c2)[0] if n_obs else 0.0
    lam, accepted = 1e-4, 0
    bar = tqdm(range(conf.iters if n_obs else 0), desc="featuremetric BA", unit="step", disable=not show_progress,
               dynamic_ncols=True)
    for _ in bar:
        dc, dk, dp = _step(prob, R, t, X, cams, blocks, lam, c2)
        dR = _exp(dc[:, :3])
        trial = (dR @ R, np.einsum("nab,nb->na", dR, t) + dc[:, 3:], X + dp, _with_intrinsics(cams, blocks, dk))
        new = _cost(prob, *_project(prob, *trial), c2)[0]
        if new < cost:
            (R, t, X, cams), cost, lam, accepted = trial, new, lam * 0.3, accepted + 1
        else:
            lam *= 10
        bar.set_postfix(cost=f"{cost / n_obs:.4f}")
    bar.close()
    out = pycolmap.Reconstruction(rec)
    for c, cam in cams.items():
        out.cameras[c].params = cam.params
    for k, image_id in enumerate(image_ids):
        image = out.images[image_id]
        out.frames[image.frame_id].set_cam_from_world(
            image.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R[k]), t[k]))
    for j, pid in enumerate(prob.point_ids):
        out.points3D[pid].xyz = X[j]
    xy = _project(prob, R, t, X, cams)[0]
    shift = np.linalg.norm((xy - prob.xy0) * prob.scale, axis=1)[prob.usable]
    stats = {"observations": n_obs, "points": len(prob.point_ids), "steps_accepted": accepted,
             "intrinsics_refined": [c for cam_ids, _ in blocks for c in cam_ids],
             "cost_per_observation_before": cost0 / max(n_obs, 1), "cost_per_observation_after": cost / max(n_obs, 1),
             "projection_to_keypoint_px_median": float(np.median(shift)) if len(shift) else 0.0,
             "seconds": time.perf_counter() - t0}
    logger.info("featuremetric BA: %d observations of %d points, cost per observation %.4f -> %.4f in %d steps"
                " (%.1f s)", stats["observations"], stats["points"], stats["cost_per_observation_before"],
                stats["cost_per_observation_after"], accepted, stats["seconds"])
    return out, stats
