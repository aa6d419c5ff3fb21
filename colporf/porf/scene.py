"""The normalised scene: everything training needs, as tensors, plus the Sim(3) that undoes it.

Built once from a checked model, its images and its matches. World -> normalised is
x_n = (x_w - centre) / scale, chosen so the object of interest fills the unit sphere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap
import torch
from torch import Tensor

from .. import ColporfError, logger
from ..colmap.cameras import CameraGroup, distortion_turn, turn_rotation
from ..colmap.colmap_io import ImageStore, Matches, Unprojection, Unprojector, pinhole_params
from ..colmap.rigs import frame_layout
from ..profiling import step


@dataclass(frozen=True)
class Normalisation:
    """x_norm = (x_world - centre) / scale."""

    centre: np.ndarray  # [3]
    scale: float

    def to_norm(self, x: np.ndarray) -> np.ndarray:
        return (x - self.centre) / self.scale

    def to_world(self, x: np.ndarray) -> np.ndarray:
        return x * self.scale + self.centre


def fit_normalisation(points: np.ndarray, centres: np.ndarray, quantile: float = 0.9) -> Normalisation:
    """A robust unit sphere around the sparse points, cameras kept outside its core.

    Centre: median of the points after dropping those beyond 5 median-absolute-deviations
    (SfM strays far from the object). Scale: the ``quantile`` of point distances, reduced if
    needed so the median camera sits at >= 1.5 radii: object-centric captures then have the
    cameras in the contracted region, where the field is coarse anyway.
    """
    if len(points) < 10:  # too few points to trust: use the cameras' centroid
        points = centres
    centre = np.median(points, axis=0)
    d = np.linalg.norm(points - centre, axis=1)
    mad = np.median(np.abs(d - np.median(d))) + 1e-12
    keep = d <= np.median(d) + 5 * 1.4826 * mad
    centre = np.median(points[keep], axis=0)
    d = np.linalg.norm(points[keep] - centre, axis=1)
    scale = float(np.quantile(d, quantile))
    cam_dist = float(np.median(np.linalg.norm(centres - centre, axis=1)))
    scale = min(scale, cam_dist / 1.5) if cam_dist > 0 else scale
    if not np.isfinite(scale) or scale <= 0:
        raise ColporfError("cannot normalise the scene: the sparse points and cameras are degenerate")
    return Normalisation(centre=centre, scale=scale)


@dataclass
class Scene:
    """Tensors for training. Images are ordered by name (index i); frames (index f) by their first
    image: PoRF refines one pose per frame, and image i's camera-to-world pose is its frame's
    composed with its fixed rig_from_sensor (``rig_R``, ``rig_t``; identity for a frame of one image).

    Cameras (index c) are the COLMAP cameras of the registered images; ``group`` [C] maps
    them to the physical camera whose intrinsics residual they share (turned members through
    ``focal_swap``, ``pp_turn`` and ``dist_turn``, so they stay the group's camera turned).
    Pixels are uint8 and unprojected when sampled (``unproject``, on the CPU); matched keypoints
    are unprojected once. Matches index the flat keypoint table: ``match_a``/``match_b`` [M], grouped by pair
    (``pair_i``/``pair_j`` image indices, ``pair_offset``/``pair_count``). The start model's triangulated
    points (``track_xyz``) and their observations, grouped by image (``obs_offset``/``obs_count``), give
    rays whose surface depth is known (``render.track_rays``).
    """

    image_ids: list[int]
    names: list[str]
    norm: Normalisation
    R0: Tensor  # [N x 3 x 3] initial camera-to-world, normalised frame
    C0: Tensor  # [N x 3]
    frame_index: Tensor  # [N] the image's frame
    frame_R0: Tensor  # [F x 3 x 3] initial rig-to-world, normalised frame
    frame_C0: Tensor  # [F x 3] the rig's origin
    rig_R: Tensor  # [N x 3 x 3] rig_from_sensor rotation
    rig_t: Tensor  # [N x 3] the sensor's centre in its rig, normalised units
    cam_index: Tensor  # [N]
    camera_ids: list[int]  # [C]
    group: Tensor  # [C] physical-camera index
    group_free: list[str]  # [G] none | focal-pp | all
    focal_swap: Tensor  # [C] bool: a turned member, whose (fx, fy) are the group's (fy, fx)
    pp_turn: Tensor  # [C x 2 x 2] the group's principal-point residual as the member sees it
    dist_turn: Tensor  # [C x D x D] likewise for the distortion residual (tangential terms rotate)
    f0: Tensor  # [C x 2]
    c0: Tensor  # [C x 2]
    side: Tensor  # [C] shorter image side (px)
    shared_focal: Tensor  # [C] bool: the model has one focal length
    n_dist: Tensor  # [C] distortion parameters exposed to refinement (zero-padded to dist_dim)
    dist_dim: int
    unproject: Unprojector
    rgb: Tensor  # [sum w*h x 3] uint8
    pix_offset: Tensor  # [N]
    pix_size: Tensor  # [N x 2] stored (w, h)
    pix_scale: Tensor  # [N x 2] full / stored
    kp: Unprojection  # tensors, [K] flat over all matched keypoints
    kp_uv: Tensor  # [K x 2] COLMAP image coordinates
    match_a: Tensor  # [M]
    match_b: Tensor
    pair_i: Tensor  # [P]
    pair_j: Tensor
    pair_offset: Tensor
    pair_count: Tensor
    track_xyz: Tensor  # [T x 3] normalised
    obs_point: Tensor  # [O] index into track_xyz
    obs_pixel: Tensor  # [O] stored-pixel index within its image (row-major)
    obs_offset: Tensor  # [N]
    obs_count: Tensor  # [N]

    @property
    def num_images(self) -> int:
        return len(self.image_ids)

    @property
    def num_frames(self) -> int:
        return len(self.frame_R0)

    def on_rigs(self, R_f: Tensor, C_f: Tensor) -> tuple[Tensor, Tensor]:
        """Every image's camera-to-world (R [N x 3 x 3], C [N x 3]) from its frame's (R_f [F x 3 x 3],
        C_f [F x 3]): x_world = R_f (R_rig x_cam + t_rig) + C_f. Exact for frames of one image."""
        R_f, C_f = R_f[self.frame_index], C_f[self.frame_index]
        return R_f @ self.rig_R, C_f + torch.einsum("nij,nj->ni", R_f, self.rig_t)

    def to(self, device: torch.device) -> "Scene":
        """Move every tensor to ``device`` (returns self; the scene is built for one device)."""
        for name, value in vars(self).items():
            if isinstance(value, Tensor):
                setattr(self, name, value.to(device))
        self.kp = Unprojection(*(t.to(device) for t in (self.kp.x0, self.kp.Gy, self.kp.Gk, self.kp.valid)))
        return self

    def nbytes(self) -> int:
        """Bytes held by the scene's tensors (the memory test's measure)."""
        tensors = [v for v in vars(self).values() if isinstance(v, Tensor)]
        tensors += [self.kp.x0, self.kp.Gy, self.kp.Gk, self.kp.valid]
        return sum(t.numel() * t.element_size() for t in tensors)


def _f32(a: np.ndarray) -> Tensor:
    return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)


@step("building the scene")
def build_scene(rec: pycolmap.Reconstruction, image_ids: list[int], names: list[str], images: ImageStore,
                matches: Matches, groups: list[CameraGroup], with_distortion: bool,
                with_tracks: bool = False) -> Scene:
    """Normalise the model and pack images, cameras and matches into tensors (float32), and with
    ``with_tracks`` the model's track observations (else none: track rays fall back to random ones).
    ``names`` are the user's image names (``rec`` may be a workspace model)."""
    poses = [rec.images[i].cam_from_world().inverse() for i in image_ids]
    R_c2w = np.stack([p.rotation.matrix() for p in poses])
    centres = np.stack([p.translation for p in poses])
    points = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    norm = fit_normalisation(points, centres)
    layout = frame_layout(rec, image_ids)
    rig_to_world = [rec.frames[f].rig_from_world.inverse() for f in layout.frame_ids]

    camera_ids = sorted({rec.images[i].camera_id for i in image_ids})
    cidx = {c: k for k, c in enumerate(camera_ids)}
    cams = [rec.cameras[c] for c in camera_ids]
    gidx = {c: g for g, grp in enumerate(groups) for c in grp.camera_ids}
    turns = {c: grp.turns.get(c, 0) for grp in groups for c in grp.camera_ids}
    dist_dim = max(len(c.extra_params_idxs()) for c in cams) if with_distortion else 0
    unproject = Unprojector(cams, dist_dim)
    f0, c0 = zip(*(pinhole_params(c) for c in cams))

    index = {image_id: k for k, image_id in enumerate(image_ids)}
    # flat table of the keypoints that take part in a match, unprojected once
    used: dict[int, list[np.ndarray]] = {i: [] for i in image_ids}
    for (id1, id2), m in zip(matches.pairs, matches.index):
        used[id1].append(m[:, 0])
        used[id2].append(m[:, 1])
    kp_start, kp_used, kp_uv, kp_cam, start = {}, {}, [], [], 0
    for image_id in image_ids:
        kp_used[image_id] = np.unique(np.concatenate(used[image_id])) if used[image_id] else np.zeros(0, np.int64)
        kp_start[image_id] = start
        start += len(kp_used[image_id])
        if len(kp_used[image_id]):
            kp_uv.append(matches.keypoints[image_id][kp_used[image_id]])
            kp_cam.append(np.full(len(kp_used[image_id]), cidx[rec.images[image_id].camera_id]))
    uv_all, cam_all = np.concatenate(kp_uv), np.concatenate(kp_cam)
    kp = unproject(cam_all, uv_all)

    def flat(image_id: int, idx: np.ndarray) -> np.ndarray:
        return kp_start[image_id] + np.searchsorted(kp_used[image_id], idx)

    a_all, b_all, pi, pj, counts = [], [], [], [], []
    for (id1, id2), m in zip(matches.pairs, matches.index):
        a, b = flat(id1, m[:, 0]), flat(id2, m[:, 1])
        keep = kp.valid[a] & kp.valid[b]  # keypoints a camera model cannot unproject are left out
        if keep.sum() < 8:
            continue
        a_all.append(a[keep])
        b_all.append(b[keep])
        pi.append(index[id1])
        pj.append(index[id2])
        counts.append(int(keep.sum()))
    if not counts:
        raise ColporfError("no verified matches are left inside the region the camera models can unproject")
    counts_np = np.array(counts)
    logger.debug("scene: %d keypoints, %d matches in %d pairs", len(uv_all), counts_np.sum(), len(counts))
    none = np.zeros(0, np.int64)
    tracks = (track_observations(rec, image_ids, images) if with_tracks
              else (np.zeros((0, 3)), [(none, none)] * len(image_ids)))
    obs_count = np.array([len(p) for _, p in tracks[1]])
    return Scene(
        image_ids=list(image_ids),
        names=list(names),
        norm=norm,
        R0=_f32(R_c2w),
        C0=_f32(norm.to_norm(centres)),
        frame_index=torch.as_tensor(layout.frame_index),
        frame_R0=_f32(np.stack([p.rotation.matrix() for p in rig_to_world])),
        frame_C0=_f32(norm.to_norm(np.stack([p.translation for p in rig_to_world]))),
        rig_R=_f32(layout.rig_R),
        rig_t=_f32(layout.rig_t / norm.scale),
        cam_index=torch.as_tensor([cidx[rec.images[i].camera_id] for i in image_ids]),
        camera_ids=camera_ids,
        group=torch.as_tensor([gidx[c] for c in camera_ids]),
        group_free=[g.free for g in groups],
        focal_swap=torch.as_tensor([turns.get(c, 0) != 0 for c in camera_ids]),
        pp_turn=_f32(np.stack([turn_rotation(turns.get(c, 0))[:2, :2] for c in camera_ids])),
        dist_turn=_f32(np.stack([distortion_turn(cam, turns.get(c, 0), dist_dim) for c, cam in zip(camera_ids, cams)])),
        f0=_f32(np.stack(f0)),
        c0=_f32(np.stack(c0)),
        side=_f32(np.array([min(c.width, c.height) for c in cams], np.float64)),
        shared_focal=torch.as_tensor([len(c.focal_length_idxs()) == 1 for c in cams]),
        n_dist=torch.as_tensor([min(len(c.extra_params_idxs()), dist_dim) for c in cams]),
        dist_dim=dist_dim,
        unproject=unproject,
        rgb=torch.from_numpy(images.pixels),
        pix_offset=torch.as_tensor(images.offsets),
        pix_size=torch.as_tensor(images.sizes),
        pix_scale=_f32(images.scale),
        kp=Unprojection(_f32(kp.x0), _f32(kp.Gy), _f32(kp.Gk), torch.as_tensor(kp.valid)),
        kp_uv=_f32(uv_all),
        match_a=torch.as_tensor(np.concatenate(a_all)),
        match_b=torch.as_tensor(np.concatenate(b_all)),
        pair_i=torch.as_tensor(pi),
        pair_j=torch.as_tensor(pj),
        pair_offset=torch.as_tensor(np.concatenate([[0], np.cumsum(counts_np)[:-1]])),
        pair_count=torch.as_tensor(counts_np),
        track_xyz=_f32(norm.to_norm(tracks[0]).reshape(-1, 3)),
        obs_point=torch.as_tensor(np.concatenate([q for q, _ in tracks[1]]).astype(np.int64)),
        obs_pixel=torch.as_tensor(np.concatenate([p for _, p in tracks[1]]).astype(np.int64)),
        obs_offset=torch.as_tensor(np.concatenate([[0], np.cumsum(obs_count)[:-1]]).astype(np.int64)),
        obs_count=torch.as_tensor(obs_count),
    )


def track_observations(rec: pycolmap.Reconstruction, image_ids: list[int], images: ImageStore,
                       max_error: float = 2.0) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """The model's points seen in >= 2 images within ``max_error`` px, and per image (in order) the
    (point index, stored-pixel index) of its observations of them: the pixels whose surface depth
    the start model already knows."""
    ids = [pid for pid, p in rec.points3D.items() if p.track.length() >= 2 and p.error <= max_error]
    index = {pid: k for k, pid in enumerate(ids)}
    xyz = np.array([rec.points3D[pid].xyz for pid in ids]).reshape(-1, 3)
    per_image = []
    for k, image_id in enumerate(image_ids):
        obs = [(index[p2d.point3D_id], p2d.xy) for p2d in rec.images[image_id].points2D
               if p2d.has_point3D() and p2d.point3D_id in index]
        point = np.array([q for q, _ in obs], np.int64)
        uv = np.array([xy for _, xy in obs], np.float64).reshape(-1, 2)
        w, h = images.sizes[k]
        col_row = np.floor(uv / images.scale[k]).astype(np.int64)
        inside = (col_row[:, 0] >= 0) & (col_row[:, 0] < w) & (col_row[:, 1] >= 0) & (col_row[:, 1] < h)
        per_image.append((point[inside], col_row[inside, 1] * w + col_row[inside, 0]))
    return xyz, per_image
