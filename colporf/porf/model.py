"""Wiring: pose field + intrinsics residual + scene field -> the loss terms of one iteration."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..config import RefineConfig
from ..geometry import contract, undistorted_normalised
from . import losses
from .fields.pose import IntrinsicsResidual, make_pose_model, pose_preconditioner
from .fields.sdf import SceneField
from .render import render, sample_rays
from .scene import Scene


def intrinsic_matrix(f: Tensor, c: Tensor) -> Tensor:
    """Pinhole K [... x 3 x 3] from f, c [... x 2]."""
    K = torch.zeros(*f.shape[:-1], 3, 3, dtype=f.dtype, device=f.device)
    K[..., 0, 0], K[..., 1, 1] = f[..., 0], f[..., 1]
    K[..., 0, 2], K[..., 1, 2] = c[..., 0], c[..., 1]
    K[..., 2, 2] = 1
    return K


class PoRFModel(nn.Module):
    """All trainable parts. ``forward`` computes one iteration's losses (a dict of scalars)."""

    def __init__(self, scene: Scene, conf: RefineConfig):
        super().__init__()
        self.scene = scene
        self.conf = conf
        self.pose = make_pose_model(scene.frame_R0, scene.frame_C0, conf.pose)
        if conf.pose.precondition:
            self.pose.precond.copy_(pose_preconditioner(scene, conf.pose.precondition_pad))
        self.intrinsics = IntrinsicsResidual(scene, conf.intrinsics)
        self.field = SceneField(conf.field)

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Separate groups: each gets its own learning rate and schedule in the trainer."""
        groups = {"field": list(self.field.parameters()), "pose": list(self.pose.parameters())}
        if self.conf.intrinsics.mode != "none":
            groups["intrinsics"] = list(self.intrinsics.parameters())
        return groups

    def camera_poses(self, d: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Every image's camera-to-world (R [N x 3 x 3], C [N x 3]): the pose field's frame poses (or
        those of the residual ``d`` [F x 6]) through the fixed rigs (:meth:`Scene.on_rigs`)."""
        return self.scene.on_rigs(*(self.pose() if d is None else self.pose.compose(d)))

    def keypoints(self, idx: Tensor, cam: Tensor, f: Tensor, c: Tensor, dk: Tensor) -> Tensor:
        """Undistorted pixel coordinates (refined pinhole) of flat keypoint indices ``idx``."""
        s = self.scene
        x = undistorted_normalised(s.kp.x0[idx], s.kp.Gy[idx], s.kp.Gk[idx], s.kp_uv[idx], f[cam], c[cam],
                                   s.f0[cam], s.c0[cam], dk[cam])
        return x * f[cam] + c[cam]

    def epipolar(self, R: Tensor, C: Tensor, f: Tensor, c: Tensor, dk: Tensor,
                 gen: torch.Generator) -> tuple[Tensor, Tensor]:
        """PoRF epipolar loss on random pairs; depends on poses and intrinsics only."""
        s, lc = self.scene, self.conf.loss
        dev = s.match_a.device
        n = len(s.pair_i)
        pairs = torch.randperm(n, generator=gen, device=dev)[: min(lc.pairs, n)]
        u = torch.rand(len(pairs), lc.matches, generator=gen, device=dev)
        m = s.pair_offset[pairs, None] + (u * s.pair_count[pairs, None]).long()
        i, j = s.pair_i[pairs], s.pair_j[pairs]
        ci, cj = s.cam_index[i][:, None].expand_as(m), s.cam_index[j][:, None].expand_as(m)
        x1 = self.keypoints(s.match_a[m], ci, f, c, dk)
        x2 = self.keypoints(s.match_b[m], cj, f, c, dk)
        K = intrinsic_matrix(f, c)
        return losses.epipolar(x1, x2, R[i], C[i], K[s.cam_index[i]], R[j], C[j], K[s.cam_index[j]], lc.threshold)

    def forward(self, gen: torch.Generator) -> dict[str, Tensor]:
        """Loss terms of one iteration: ``colour``, ``eikonal``, ``epipolar``, ``surface``, ``prior``,
        ``inlier_rate`` (monitoring only) and ``total``."""
        lc = self.conf.loss
        R, C = self.camera_poses()
        f, c, dk = self.intrinsics()
        rays = sample_rays(self.scene, R, C, f, c, dk, self.conf.render, gen)
        known = rays.point >= 0  # none where the model has no points (then track rays are random ones)
        X = self.scene.track_xyz[rays.point.clamp_min(0)] if known.any() else rays.origins
        depth = torch.where(known, ((X - rays.origins) * rays.dirs).sum(-1), float("nan")).detach()
        out = render(self.field, rays.origins, rays.dirs, self.conf.render, gen, depth)
        terms = {"colour": losses.colour_l1(out["rgb"], rays.rgb, rays.valid)}
        if lc.surface > 0 and known.any():  # the start model's points lie on the surface: the field only
            terms["surface"] = self.field.sdf(contract(X[known]))[0].abs().mean()
        else:
            terms["surface"] = torch.zeros((), device=R.device)
        pts = out["points"].detach()
        n_eik = self.conf.render.eikonal_points
        sel = torch.randint(len(pts), (n_eik // 2,), generator=gen, device=pts.device)
        uniform = (torch.rand(n_eik - len(sel), 3, generator=gen, device=pts.device) * 2 - 1) * 1.5
        grad = self.field.sdf.gradient(torch.cat([pts[sel], uniform]), self.conf.render.fd_eps)
        terms["eikonal"] = losses.eikonal(grad)
        if lc.epipolar > 0:
            terms["epipolar"], p = self.epipolar(R, C, f, c, dk, gen)
            terms["inlier_rate"] = p.mean().detach()
        else:
            terms["epipolar"] = terms["inlier_rate"] = torch.zeros((), device=R.device)
        terms["prior"] = self.intrinsics.prior()
        terms["total"] = (lc.colour * terms["colour"] + lc.eikonal * terms["eikonal"]
                          + lc.epipolar * terms["epipolar"] + lc.surface * terms["surface"] + terms["prior"])
        return terms
