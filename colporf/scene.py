"""The normalised scene: everything training needs, as tensors, plus the Sim(3) that undoes it.

Built once from what :mod:`colporf.colmap_io` read. World -> normalised is
x_n = (x_w - centre) / scale, chosen so the object of interest fills the unit sphere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from . import ColporfError
from .colmap_io import Project, Unprojection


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
class CameraTable:
    """One COLMAP camera: its initial pinhole part and the unprojection of all its pixels."""

    camera_id: int
    width: int
    height: int
    f0: Tensor  # [2] fx, fy
    c0: Tensor  # [2] cx, cy
    shared_focal: bool  # model has one focal length (SIMPLE_*, RADIAL)
    n_dist: int  # distortion parameters exposed to refinement
    pixels: Unprojection  # tensors for all H*W pixel centres, row-major


@dataclass
class Scene:
    """Tensors for training. Images are ordered by name; index i is the frame index of PoRF.

    Keys: ``R0`` [N x 3 x 3] and ``C0`` [N x 3] initial camera-to-world in the normalised
    frame; ``cam_index`` [N] into ``cameras``; ``rgb`` [sum(H*W) x 3] all pixels flattened with
    ``pix_offset`` [N]; matches flattened: ``kp1``/``kp2`` Unprojections of [sum M] points with
    ``pair_i``/``pair_j`` [P] image indices, ``pair_offset``/``pair_count`` [P].
    """

    image_ids: list[int]
    names: list[str]
    norm: Normalisation
    R0: Tensor
    C0: Tensor
    cam_index: Tensor
    cameras: list[CameraTable]
    rgb: Tensor
    pix_offset: Tensor
    kp1: Unprojection
    kp2: Unprojection
    uv1: Tensor  # [sum M x 2] keypoints in pixels (COLMAP convention)
    uv2: Tensor
    pair_i: Tensor
    pair_j: Tensor
    pair_offset: Tensor
    pair_count: Tensor

    @property
    def num_images(self) -> int:
        return len(self.image_ids)

    def to(self, device: torch.device) -> "Scene":
        """Move every tensor to ``device`` (returns self; the scene is built for one device)."""
        def mv(u: Unprojection) -> Unprojection:
            return Unprojection(*(t.to(device) for t in (u.x0, u.Gy, u.Gk)))

        for name, value in vars(self).items():
            if isinstance(value, Tensor):
                setattr(self, name, value.to(device))
        self.kp1, self.kp2 = mv(self.kp1), mv(self.kp2)
        for cam in self.cameras:
            cam.f0, cam.c0, cam.pixels = cam.f0.to(device), cam.c0.to(device), mv(cam.pixels)
        return self


def _tensors(u: Unprojection) -> Unprojection:
    return Unprojection(*(torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32) for a in (u.x0, u.Gy, u.Gk)))


def _concat(parts: list[Unprojection]) -> Unprojection:
    return Unprojection(*(np.concatenate(a, axis=0) for a in zip(*((p.x0, p.Gy, p.Gk) for p in parts))))


def build_scene(project: Project) -> Scene:
    """Normalise the project and pack it into tensors (float32; geometry stays exact in float64 here)."""
    norm = fit_normalisation(project.points, project.centres)
    cam_ids = sorted(project.cameras)
    cameras = []
    for cam_id in cam_ids:
        cam = project.cameras[cam_id]
        cameras.append(CameraTable(
            camera_id=cam_id, width=cam.width, height=cam.height,
            f0=torch.as_tensor(cam.f0, dtype=torch.float32), c0=torch.as_tensor(cam.c0, dtype=torch.float32),
            shared_focal=cam.shared_focal, n_dist=cam.pixels.Gk.shape[-1], pixels=_tensors(cam.pixels),
        ))
    sizes = np.array([im.shape[0] * im.shape[1] for im in project.images])
    counts = np.array([len(u) for u in project.uv1])
    f32 = dict(dtype=torch.float32)
    return Scene(
        image_ids=list(project.image_ids),
        names=list(project.names),
        norm=norm,
        R0=torch.as_tensor(project.R_c2w, **f32),
        C0=torch.as_tensor(norm.to_norm(project.centres), **f32),
        cam_index=torch.as_tensor([cam_ids.index(c) for c in project.camera_ids]),
        cameras=cameras,
        rgb=torch.as_tensor(np.concatenate([im.reshape(-1, 3) for im in project.images]), **f32),
        pix_offset=torch.as_tensor(np.concatenate([[0], np.cumsum(sizes)[:-1]])),
        kp1=_tensors(_concat(project.kp1)),
        kp2=_tensors(_concat(project.kp2)),
        uv1=torch.as_tensor(np.concatenate(project.uv1), **f32),
        uv2=torch.as_tensor(np.concatenate(project.uv2), **f32),
        pair_i=torch.as_tensor([i for i, _ in project.pairs]),
        pair_j=torch.as_tensor([j for _, j in project.pairs]),
        pair_offset=torch.as_tensor(np.concatenate([[0], np.cumsum(counts)[:-1]])),
        pair_count=torch.as_tensor(counts),
    )
