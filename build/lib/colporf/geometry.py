"""Pure geometry on tensors: rotations, epipolar geometry, the scene contraction.

Conventions: OpenCV camera axes; poses are camera-to-world (R, C) with C the camera centre,
so x_world = R @ x_cam + C.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def skew(v: Tensor) -> Tensor:
    """[... x 3] -> [... x 3 x 3] cross-product matrices."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).reshape(*v.shape[:-1], 3, 3)


def so3_exp(r: Tensor) -> Tensor:
    """Axis-angle [... x 3] -> rotation matrices [... x 3 x 3] (Rodrigues, Taylor-safe at 0)."""
    theta2 = (r * r).sum(-1, keepdim=True)[..., None]  # [... x 1 x 1]
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    k = skew(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def so3_log_np(R: np.ndarray) -> np.ndarray:
    """Rotation matrices [N x 3 x 3] -> axis-angle [N x 3] (float64; used once, on input poses)."""
    out = np.zeros((len(R), 3))
    for i, m in enumerate(R):
        cos = np.clip((np.trace(m) - 1) / 2, -1.0, 1.0)
        theta = np.arccos(cos)
        w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
        if theta < 1e-6:
            out[i] = w / 2
        elif np.pi - theta < 1e-4:  # near pi: axis from the symmetric part
            axis = np.sqrt(np.clip((np.diag(m) + 1) / 2, 0, None))
            axis[1] *= 1 if m[0, 1] + m[1, 0] >= 0 else -1
            axis[2] *= 1 if m[0, 2] + m[2, 0] >= 0 else -1
            out[i] = theta * axis / np.linalg.norm(axis)
        else:
            out[i] = theta * w / (2 * np.sin(theta))
    return out


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle of Ra^T Rb in degrees, batched [N x 3 x 3]."""
    rel = np.einsum("nji,njk->nik", Ra, Rb)
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def relative_pose(R1: Tensor, C1: Tensor, R2: Tensor, C2: Tensor) -> tuple[Tensor, Tensor]:
    """Camera-2-from-camera-1 (R21, t21) for camera-to-world poses, batched."""
    R2t = R2.transpose(-1, -2)
    return R2t @ R1, (R2t @ (C1 - C2)[..., None])[..., 0]


def fundamental(R1: Tensor, C1: Tensor, K1: Tensor, R2: Tensor, C2: Tensor, K2: Tensor) -> Tensor:
    """F with x2^T F x1 = 0 in pixel coordinates, differentiable in poses and K. [B x 3 x 3]."""
    R21, t21 = relative_pose(R1, C1, R2, C2)
    E = skew(t21) @ R21
    return torch.linalg.inv(K2).transpose(-1, -2) @ E @ torch.linalg.inv(K1)


def sampson_sq(x1: Tensor, x2: Tensor, F: Tensor) -> Tensor:
    """Squared Sampson distance (px^2) of matches x1 [B x M x 2] <-> x2 [B x M x 2] under F [B x 3 x 3]."""
    h1 = torch.cat([x1, torch.ones_like(x1[..., :1])], -1)
    h2 = torch.cat([x2, torch.ones_like(x2[..., :1])], -1)
    Fx1 = h1 @ F.transpose(-1, -2)  # rows F x1
    Ftx2 = h2 @ F  # rows F^T x2
    num = (h2 * Fx1).sum(-1) ** 2
    den = Fx1[..., 0] ** 2 + Fx1[..., 1] ** 2 + Ftx2[..., 0] ** 2 + Ftx2[..., 1] ** 2
    return num / den.clamp_min(1e-12)


def contract(x: Tensor) -> Tensor:
    """mip-NeRF 360 contraction: identity inside the unit ball, |x| > 1 -> (2 - 1/|x|) x/|x|."""
    n = x.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.where(n <= 1, x, (2 - 1 / n) * x / n)


def undistorted_normalised(x0: Tensor, Gy: Tensor, Gk: Tensor, uv: Tensor, f: Tensor, c: Tensor,
                           f0: Tensor, c0: Tensor, dk: Tensor) -> Tensor:
    """Normalised camera coordinates [P x 2] of image points under refined intrinsics.

    First-order model (see ``colmap_io.Unprojection``): x = x0 + Gy ((uv - c)/f - (uv - c0)/f0) + Gk dk.
    f, c, f0, c0 are [P x 2] or [2]; dk is [P x K] or [K].
    """
    dy = (uv - c) / f - (uv - c0) / f0
    x = x0 + (Gy @ dy[..., None])[..., 0]
    if Gk.shape[-1]:
        x = x + (Gk @ dk.expand(*Gk.shape[:-2], Gk.shape[-1])[..., None])[..., 0]
    return x
