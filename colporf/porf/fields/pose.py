"""Residual fields on top of COLMAP's calibration: camera poses (PoRF or per-frame) and intrinsics."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from ...config import IntrinsicsConfig, PoseConfig
from ...geometry import so3_exp, so3_log_np

if TYPE_CHECKING:
    from ..scene import Scene


class InitialPoseResidual(nn.Module):
    """Initial frame poses (rig-to-world; camera-to-world for a frame of one image) plus a 6-D
    residual in the paper's additive composition: r = r0 + dr (axis-angle), t = t0 + dt (the rig's
    origin, normalised frame)."""

    def __init__(self, R0: Tensor, C0: Tensor):
        super().__init__()
        r0 = torch.as_tensor(so3_log_np(R0.double().cpu().numpy()), dtype=torch.float32, device=R0.device)
        self.register_buffer("r0", r0)
        self.register_buffer("t0", C0.clone())
        self.register_buffer("precond", torch.eye(6, device=R0.device).expand(len(R0), 6, 6).clone())

    def residual(self) -> Tensor:
        """[F x 6] (dr, dt)."""
        raise NotImplementedError

    def forward(self) -> tuple[Tensor, Tensor]:
        """Refined rig-to-world rotations [F x 3 x 3] and origins [F x 3] of all frames."""
        return self.compose(self.residual())

    def compose(self, d: Tensor) -> tuple[Tensor, Tensor]:
        """The poses of residual ``d`` [F x 6] (additive and linear: an average of residuals is a
        pose), through each frame's preconditioner (identity unless :func:`pose_preconditioner`)."""
        d = torch.einsum("nij,nj->ni", self.precond, d)
        return so3_exp(self.r0 + d[:, :3]), self.t0 + d[:, 3:]


class PoseResidualField(InitialPoseResidual):
    """PoRF: one MLP shared by all frames maps (i_norm, r0, t0) to an alpha-scaled 6-D residual.

    r0 is the axis-angle of the initial rig-to-world rotation, t0 the rig's origin (the camera
    centre for a frame of one image) in the normalised frame. The last layer starts at zero, so
    training starts exactly at COLMAP's poses.
    """

    def __init__(self, R0: Tensor, C0: Tensor, conf: PoseConfig):
        super().__init__(R0, C0)
        n = len(R0)
        index = 2 * torch.arange(n, dtype=torch.float32, device=R0.device) / n - 1
        self.register_buffer("inputs", torch.cat([index[:, None], self.r0, self.t0], dim=1))
        layers: list[nn.Module] = [nn.Linear(7, conf.hidden), nn.ELU()]
        for _ in range(conf.layers):
            layers += [nn.Linear(conf.hidden, conf.hidden), nn.ELU()]
        last = nn.Linear(conf.hidden, 6)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.mlp = nn.Sequential(*layers, last)
        self.alpha = conf.alpha

    def residual(self) -> Tensor:
        """[F x 6] (dr, dt) in the normalised frame, already alpha-scaled."""
        return self.alpha * self.mlp(self.inputs)


class PerFramePose(InitialPoseResidual):
    """The conventional baseline: a free zero-initialised 6-D residual per frame, same composition."""

    def __init__(self, R0: Tensor, C0: Tensor, conf: PoseConfig):
        super().__init__(R0, C0)
        self.delta = nn.Parameter(torch.zeros(len(R0), 6, device=R0.device))

    def residual(self) -> Tensor:
        return self.delta


def make_pose_model(R0: Tensor, C0: Tensor, conf: PoseConfig) -> InitialPoseResidual:
    return {"porf": PoseResidualField, "per-frame": PerFramePose}[conf.model](R0, C0, conf)


def pose_preconditioner(scene: "Scene", pad: float, max_points: int = 256) -> Tensor:
    """CamP-style (Park et al. 2023) preconditioners [F x 6 x 6] of the frames' pose residuals: each
    frame's 6 residual directions mixed and rescaled so that a unit step moves its triangulated
    points' projections (in all of its images, through the rig) about equally, whatever the direction
    (a rotation about an image axis and a translation along the other are nearly the same motion,
    and motion along the optical axis barely shows): P = s (J^T J / n + pad * tr/6 I)^(-1/2), J the
    pinhole projection's Jacobian at the start poses, ``pad`` bounding how far a weak direction is
    amplified. The scale s (the frames' RMS sensitivity per unit step, unpreconditioned) keeps the
    learning rate's meaning. Images with < 3 points add none; frames without any get s I."""
    n = scene.num_frames
    r0 = torch.as_tensor(so3_log_np(scene.frame_R0.double().cpu().numpy()), dtype=torch.float64)
    C0, f0, c0, rig_R, rig_t = (t.double().cpu() for t in (scene.frame_C0, scene.f0, scene.c0, scene.rig_R,
                                                           scene.rig_t))
    xyz = scene.track_xyz.double().cpu()
    gen = torch.Generator().manual_seed(0)
    sigma = torch.zeros(n, 6, 6, dtype=torch.float64)
    seen = torch.zeros(n, dtype=torch.bool)
    for f in range(n):
        views = []  # (image, its points)
        for i in torch.nonzero(scene.frame_index.cpu() == f)[:, 0].tolist():
            start, count = int(scene.obs_offset[i]), int(scene.obs_count[i])
            if count >= 3:
                pick = torch.randperm(count, generator=gen)[:max_points] + start
                views.append((i, xyz[scene.obs_point[pick].cpu()]))
        if not views:
            continue
        points = sum(len(X) for _, X in views)

        def project(d: Tensor, f: int = f, views: list = views) -> Tensor:
            R_f = so3_exp(r0[f:f + 1] + d[None, :3])[0]
            out = []
            for i, X in views:
                R, C = R_f @ rig_R[i], C0[f] + d[3:] + R_f @ rig_t[i]
                x = (X - C) @ R  # camera coordinates: R^T (X - C)
                cam = int(scene.cam_index[i])
                out.append((f0[cam] * x[:, :2] / x[:, 2:].clamp_min(1e-6) + c0[cam]).reshape(-1))
            return torch.cat(out)

        J = torch.autograd.functional.jacobian(project, torch.zeros(6, dtype=torch.float64), vectorize=True,
                                               strategy="forward-mode")  # 6 inputs: 6 passes, not one per output
        sigma[f] = J.T @ J / points
        seen[f] = True
    if not seen.any():
        return torch.eye(6).expand(n, 6, 6).clone().to(scene.C0.device)
    trace = torch.diagonal(sigma, dim1=1, dim2=2).sum(-1)
    s = float((trace[seen] / 6).mean().sqrt())
    eye = torch.eye(6, dtype=torch.float64)
    e, V = torch.linalg.eigh(sigma[seen] + pad * (trace[seen] / 6)[:, None, None] * eye)
    out = s * eye.expand(n, 6, 6).clone()
    out[seen] = s * V @ torch.diag_embed(e.clamp_min(1e-12).rsqrt()) @ V.transpose(1, 2)
    return out.float().to(scene.C0.device)


class IntrinsicsResidual(nn.Module):
    """A bounded residual per physical camera (``scene.group``) on focal length(s), principal
    point and distortion, applied to each COLMAP camera of the group (to a turned member turned:
    fx and fy swapped, the principal point's and tangential terms' changes rotated).

    f = f0 * exp(max_focal * tanh(a)), c = c0 + max_pp * min(W, H) * tanh(b),
    dk = max_dist * tanh(k). Only what the group's ``free`` allows moves (the others are
    masked to zero); the tanh bounds stop the run-away a free principal point shows on
    weakly constrained captures; ``prior`` is a quadratic pull on (a, b, k). Cameras with one
    focal length keep fx = fy.
    """

    def __init__(self, scene: "Scene", conf: IntrinsicsConfig):
        super().__init__()
        self.conf = conf
        n_groups, dim = len(scene.group_free), scene.dist_dim
        self.focal = nn.Parameter(torch.zeros(n_groups, 2))
        self.pp = nn.Parameter(torch.zeros(n_groups, 2))
        self.dist = nn.Parameter(torch.zeros(n_groups, dim))
        free_fp = torch.tensor([f != "none" for f in scene.group_free], dtype=torch.float32)
        free_dist = torch.tensor([f == "all" for f in scene.group_free], dtype=torch.float32)
        n_dist = torch.zeros(n_groups, dtype=torch.long)
        for g, k in zip(scene.group.tolist(), scene.n_dist.tolist()):
            n_dist[g] = max(int(n_dist[g]), k)
        dist_mask = (torch.arange(dim)[None] < n_dist[:, None]).float() * free_dist[:, None]
        self.register_buffer("group", scene.group.clone())
        self.register_buffer("free_fp", free_fp)
        self.register_buffer("dist_mask", dist_mask)
        self.register_buffer("shared", scene.shared_focal.clone())
        self.register_buffer("focal_swap", scene.focal_swap.clone())
        self.register_buffer("pp_turn", scene.pp_turn.clone())
        self.register_buffer("dist_turn", scene.dist_turn.clone())
        self.register_buffer("f0", scene.f0.clone())
        self.register_buffer("c0", scene.c0.clone())
        self.register_buffer("side", scene.side.clone())
        self.requires_grad_(conf.mode != "none")

    def forward(self) -> tuple[Tensor, Tensor, Tensor]:
        """Refined (f [C x 2], c [C x 2], dk [C x D]) per COLMAP camera."""
        g = self.group
        a = self.focal[g] * self.free_fp[g, None]
        a = torch.where(self.shared[:, None], a.mean(1, keepdim=True).expand(-1, 2), a)
        a = torch.where(self.focal_swap[:, None], a.flip(1), a)
        f = self.f0 * torch.exp(self.conf.max_focal * torch.tanh(a))
        dc = self.conf.max_pp * self.side[:, None] * torch.tanh(self.pp[g] * self.free_fp[g, None])
        c = self.c0 + torch.einsum("cij,cj->ci", self.pp_turn, dc)
        dk = self.conf.max_dist * torch.tanh(self.dist[g]) * self.dist_mask[g]
        return f, c, torch.einsum("cij,cj->ci", self.dist_turn, dk)

    def prior(self) -> Tensor:
        return self.conf.prior * (self.focal.square().sum() + self.pp.square().sum() + self.dist.square().sum())
