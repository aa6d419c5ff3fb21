"""Rays from refined cameras, samples along them, and NeuS volume rendering of the SDF.

Sampling: stratified inside the unit sphere (where the object is), then uniform in inverse
depth out to ``far``, optionally (``importance``) plus samples drawn from the current field's
weights, and (``surface_samples``) samples at the surface: around the known depth on rays cast at
a triangulated point's pixel (``track_rays``), from the field's weights on the others. Every point
goes through the mip-NeRF 360 contraction, so one field holds object and background and no masks
are needed. Opacity uses the discrete NeuS form
alpha_i = max((Phi(s f_i) - Phi(s f_{i+1})) / Phi(s f_i), 0) on SDF values at the sample
points, which needs no normals; the transmittance left after the last sample takes the
colour of the last sample (an opaque far shell).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ..config import RenderConfig
from ..geometry import contract, undistorted_normalised
from .fields.sdf import SceneField
from .scene import Scene


@dataclass
class RayBatch:
    origins: Tensor  # [R x 3]
    dirs: Tensor  # [R x 3] unit
    rgb: Tensor  # [R x 3] target colours in [0, 1]
    image: Tensor  # [R] image index
    valid: Tensor  # [R] bool: the camera model unprojects this pixel (else it takes no part in the loss)
    point: Tensor  # [R] the triangulated point seen at this pixel (index into scene.track_xyz), -1: none


def camera_rays(scene: Scene, image: Tensor, uv: Tensor, R: Tensor, C: Tensor, f: Tensor, c: Tensor,
                dk: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """World rays (origins, unit dirs) [R x 3] and validity [R] of COLMAP image points ``uv``
    [R x 2] of images ``image``, under the refined poses and per-camera intrinsics."""
    cam = scene.cam_index[image]
    u = scene.unproject(cam.cpu().numpy(), uv.double().cpu().numpy())
    dev = uv.device
    x0, Gy, Gk = (torch.as_tensor(a, dtype=torch.float32, device=dev) for a in (u.x0, u.Gy, u.Gk))
    x = undistorted_normalised(x0, Gy, Gk, uv, f[cam], c[cam], scene.f0[cam], scene.c0[cam], dk[cam])
    d_cam = torch.cat([x, torch.ones_like(x[:, :1])], dim=-1)
    dirs = F.normalize((R[image] @ d_cam[..., None])[..., 0], dim=-1)
    return C[image], dirs, torch.as_tensor(u.valid, device=dev)


def sample_rays(scene: Scene, R: Tensor, C: Tensor, f: Tensor, c: Tensor, dk: Tensor,
                conf: RenderConfig, gen: torch.Generator) -> RayBatch:
    """``conf.rays`` stored pixels from ``conf.images_per_batch`` random images: a share
    ``conf.track_rays`` of each image's at its triangulated points' pixels, the rest at random."""
    dev = scene.rgb.device
    n_img = min(conf.images_per_batch, scene.num_images, conf.rays)  # at least one ray per image drawn
    per = conf.rays // n_img
    images = torch.randperm(scene.num_images, generator=gen, device=dev)[:n_img]
    image = images.repeat_interleave(per)
    size = scene.pix_size[image]
    pix = (torch.rand(len(image), generator=gen, device=dev) * (size[:, 0] * size[:, 1])).long()
    point = torch.full_like(pix, -1)
    if conf.track_rays > 0 and len(scene.obs_point):  # a model without points: random rays only
        count = scene.obs_count[image]
        track = (torch.arange(len(image), device=dev) % per < round(conf.track_rays * per)) & (count > 0)
        obs = scene.obs_offset[image] + (torch.rand(len(image), generator=gen, device=dev) * count).long()
        obs = torch.where(track, obs, 0)
        pix = torch.where(track, scene.obs_pixel[obs], pix)
        point = torch.where(track, scene.obs_point[obs], point)
    col_row = torch.stack([pix % size[:, 0], torch.div(pix, size[:, 0], rounding_mode="floor")], -1)
    uv = (col_row.float() + 0.5) * scene.pix_scale[image]  # full-resolution COLMAP coordinates
    origins, dirs, valid = camera_rays(scene, image, uv, R, C, f, c, dk)
    rgb = scene.rgb[scene.pix_offset[image] + pix].float() / 255.0
    return RayBatch(origins, dirs, rgb, image, valid, point)


def sample_depths(origins: Tensor, dirs: Tensor, conf: RenderConfig, gen: torch.Generator | None) -> Tensor:
    """Sample boundaries t [R x (n_in + n_out + 1)], stratified when ``gen`` is given."""
    near = 0.05
    b = (origins * dirs).sum(-1)
    disc = b * b - (origins.square().sum(-1) - 1)
    root = disc.clamp_min(0).sqrt()
    t_out = torch.where(disc > 0, (-b + root).clamp_min(near + 1e-3), torch.full_like(b, near + 1e-3))
    t_in = torch.minimum((-b - root).clamp_min(near), t_out - 1e-3)
    n_in, n_out = conf.samples, conf.samples_outside
    s = torch.linspace(0, 1, n_in + n_out + 1, device=origins.device).expand(len(origins), -1)
    if gen is not None:
        jitter = torch.rand(s.shape, generator=gen, device=origins.device) - 0.5
        s = (s + jitter / (n_in + n_out)).clamp(0, 1)
    split = n_in / (n_in + n_out)
    u_in = (s / split).clamp(max=1)
    t_lin = t_in[:, None] + u_in * (t_out - t_in)[:, None]
    u_out = ((s - split) / (1 - split)).clamp(min=0)
    inv = 1 / t_out[:, None] * (1 - u_out) + 1 / conf.far * u_out  # linear in inverse depth
    t = torch.where(s <= split, t_lin, 1 / inv)
    return torch.sort(t, dim=-1).values


def neus_weights(sdf: Tensor, inv_s: Tensor) -> tuple[Tensor, Tensor]:
    """Discrete NeuS opacity of the intervals between samples [R x S+1] -> (weights [R x S],
    transmittance [R x S+1]; its last column is what passes all samples)."""
    cdf = torch.sigmoid(sdf * inv_s)
    alpha = ((cdf[:, :-1] - cdf[:, 1:]) / (cdf[:, :-1] + 1e-6)).clamp(0, 1)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha + 1e-7], -1), -1)
    return alpha * trans[:, :-1], trans


def importance_depths(field: SceneField, origins: Tensor, dirs: Tensor, t: Tensor, n: int,
                      gen: torch.Generator | None) -> Tensor:
    """``n`` more depths per ray drawn from the current field's weights on ``t`` (no gradient),
    merged with ``t``: samples gather where the surface is, as NeuS' up-sampling does."""
    return torch.sort(torch.cat([t, weight_draws(field, origins, dirs, t, n, gen)], -1), dim=-1).values


def surface_depths(field: SceneField, origins: Tensor, dirs: Tensor, t: Tensor, n: int, depth: Tensor,
                   band: float, gen: torch.Generator | None) -> Tensor:
    """``n`` more depths per ray at the surface, merged with ``t``: stratified within ``band`` of
    ``depth`` where it is known (finite), drawn from the field's weights elsewhere."""
    known = torch.isfinite(depth)
    u = ((torch.arange(n, device=t.device) + 0.5) / n).expand(len(t), n)
    if gen is not None:
        u = u + (torch.rand(u.shape, generator=gen, device=t.device) - 0.5) / n
    extra = (depth.nan_to_num(1.0)[:, None] + band * (2 * u - 1)).clamp_min(0.05)
    if not known.all():
        far = ~known
        extra[far] = weight_draws(field, origins[far], dirs[far], t[far], n, gen)
    return torch.sort(torch.cat([t, extra], -1), dim=-1).values


def weight_draws(field: SceneField, origins: Tensor, dirs: Tensor, t: Tensor, n: int,
                 gen: torch.Generator | None) -> Tensor:
    """``n`` depths per ray [R x n] drawn from the current field's NeuS weights on ``t`` (no gradient)."""
    with torch.no_grad():
        y = contract(origins[:, None] + t[..., None] * dirs[:, None]).reshape(-1, 3)
        w, _ = neus_weights(field.sdf(y)[0].view(t.shape), field.inv_s())
        pdf = w + 1e-3 * w.sum(-1, keepdim=True).clamp_min(1e-3) / w.shape[-1]  # keep some everywhere
        cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
        cdf = cdf / cdf[:, -1:]
        u = (torch.arange(n, device=t.device) + 0.5) / n
        u = u.expand(len(t), n).contiguous()
        if gen is not None:
            u = u + (torch.rand(u.shape, generator=gen, device=t.device) - 0.5) / n
        idx = torch.searchsorted(cdf, u.clamp(0, 1 - 1e-6), right=True).clamp(1, t.shape[1] - 1)
        c0, c1 = cdf.gather(1, idx - 1), cdf.gather(1, idx)
        t0, t1 = t.gather(1, idx - 1), t.gather(1, idx)
        frac = ((u - c0) / (c1 - c0).clamp_min(1e-9)).clamp(0, 1)
        return t0 + frac * (t1 - t0)


def render(field: SceneField, origins: Tensor, dirs: Tensor, conf: RenderConfig,
           gen: torch.Generator | None = None, depth: Tensor | None = None) -> dict[str, Tensor]:
    """Volume-render rays; ``depth`` [R] (NaN: unknown) places ``conf.surface_samples``.

    Returns ``rgb`` [R x 3], ``weights`` [R x S], ``depth`` [R] (normalised units) and
    ``points`` [R*S x 3] (contracted sample positions, for the eikonal term).
    """
    # Depths are constants of the pose (as in BARF/NeuS): gradients reach the pose through
    # o + t d only, and rays that miss the unit sphere (sqrt at 0) cannot poison them.
    t = sample_depths(origins.detach(), dirs.detach(), conf, gen)  # [R x S+1]
    if conf.importance:
        t = importance_depths(field, origins, dirs, t, conf.importance, gen)
    if conf.surface_samples:
        known = torch.full_like(origins[:, 0], float("nan")) if depth is None else depth.detach()
        t = surface_depths(field, origins.detach(), dirs.detach(), t, conf.surface_samples, known,
                           conf.surface_band, gen)
    n_rays, n_pts = t.shape
    y = contract(origins[:, None] + t[..., None] * dirs[:, None]).reshape(-1, 3)
    sdf, feat = field.sdf(y)
    weights, trans = neus_weights(sdf.view(n_rays, n_pts), field.inv_s())
    colour = field.colour(feat, y, dirs[:, None].expand(-1, n_pts, -1).reshape(-1, 3)).view(n_rays, n_pts, 3)
    rgb = (weights[..., None] * colour[:, :-1]).sum(1) + trans[:, -1:] * colour[:, -1]
    mid = 0.5 * (t[:, :-1] + t[:, 1:])
    depth = (weights * mid).sum(1) + trans[:, -1] * t[:, -1]
    return {"rgb": rgb, "weights": weights, "depth": depth, "points": y}
