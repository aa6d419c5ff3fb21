"""Residual fields on top of COLMAP's calibration: camera poses (PoRF or per-frame) and intrinsics."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..config import IntrinsicsConfig, PoseConfig
from ..geometry import so3_exp, so3_log_np


class InitialPoseResidual(nn.Module):
    """Initial camera-to-world poses plus a 6-D residual in the paper's additive composition:
    r = r0 + dr (axis-angle), t = t0 + dt (camera centre, normalised frame)."""

    def __init__(self, R0: Tensor, C0: Tensor):
        super().__init__()
        r0 = torch.as_tensor(so3_log_np(R0.double().cpu().numpy()), dtype=torch.float32, device=R0.device)
        self.register_buffer("r0", r0)
        self.register_buffer("t0", C0.clone())

    def residual(self) -> Tensor:
        """[N x 6] (dr, dt)."""
        raise NotImplementedError

    def forward(self) -> tuple[Tensor, Tensor]:
        """Refined camera-to-world rotations [N x 3 x 3] and centres [N x 3] of all frames."""
        d = self.residual()
        return so3_exp(self.r0 + d[:, :3]), self.t0 + d[:, 3:]


class PoseResidualField(InitialPoseResidual):
    """PoRF: one MLP shared by all frames maps (i_norm, r0, t0) to an alpha-scaled 6-D residual.

    r0 is the axis-angle of the initial camera-to-world rotation, t0 the camera centre in the
    normalised frame. The last layer starts at zero, so training starts exactly at COLMAP's poses.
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
        """[N x 6] (dr, dt) in the normalised frame, already alpha-scaled."""
        return self.alpha * self.mlp(self.inputs)


class PerFramePose(InitialPoseResidual):
    """The conventional baseline: a free zero-initialised 6-D residual per image, same composition."""

    def __init__(self, R0: Tensor, C0: Tensor, conf: PoseConfig):
        super().__init__(R0, C0)
        self.delta = nn.Parameter(torch.zeros(len(R0), 6, device=R0.device))

    def residual(self) -> Tensor:
        return self.delta


def make_pose_model(R0: Tensor, C0: Tensor, conf: PoseConfig) -> InitialPoseResidual:
    return {"porf": PoseResidualField, "per-frame": PerFramePose}[conf.model](R0, C0, conf)


class IntrinsicsResidual(nn.Module):
    """A bounded residual per COLMAP camera on focal length(s), principal point and distortion.

    f = f0 * exp(max_focal * tanh(a)), c = c0 + max_pp * min(W, H) * tanh(b),
    dk = max_dist * tanh(k). The tanh bounds stop the run-away a free principal point shows on
    weakly constrained captures; ``prior`` is a quadratic pull on (a, b, k). Cameras with one
    focal length keep fx = fy.
    """

    def __init__(self, cameras: list, conf: IntrinsicsConfig):
        super().__init__()
        self.conf = conf
        n = len(cameras)
        self.focal = nn.Parameter(torch.zeros(n, 2))
        self.pp = nn.Parameter(torch.zeros(n, 2))
        self.dist = nn.ParameterList(nn.Parameter(torch.zeros(cam.n_dist)) for cam in cameras)
        self.register_buffer("shared", torch.tensor([cam.shared_focal for cam in cameras]))
        self.register_buffer("f0", torch.stack([cam.f0 for cam in cameras]))
        self.register_buffer("c0", torch.stack([cam.c0 for cam in cameras]))
        self.register_buffer("side", torch.tensor([float(min(cam.width, cam.height)) for cam in cameras]))
        self.requires_grad_(conf.mode != "none")

    def forward(self) -> tuple[Tensor, Tensor, list[Tensor]]:
        """Refined (f [C x 2], c [C x 2], dk per camera [K_c])."""
        a = torch.where(self.shared[:, None], self.focal.mean(1, keepdim=True).expand(-1, 2), self.focal)
        f = self.f0 * torch.exp(self.conf.max_focal * torch.tanh(a))
        c = self.c0 + self.conf.max_pp * self.side[:, None] * torch.tanh(self.pp)
        dk = [self.conf.max_dist * torch.tanh(k) for k in self.dist]
        return f, c, dk

    def prior(self) -> Tensor:
        terms = [self.focal.square().sum(), self.pp.square().sum()] + [k.square().sum() for k in self.dist]
        return self.conf.prior * sum(terms)
