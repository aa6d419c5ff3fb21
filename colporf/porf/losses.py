"""Loss terms, as pure functions of tensors."""

from __future__ import annotations

from torch import Tensor

from ..geometry import fundamental, sampson_sq


def colour_l1(pred: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """L1 over RGB, mean over the rays whose pixel the camera model can unproject."""
    return ((pred - target).abs().sum(-1) * valid).sum() / valid.sum().clamp_min(1)


def eikonal(grad: Tensor) -> Tensor:
    return (grad.norm(dim=-1) - 1).square().mean()


def epipolar(x1: Tensor, x2: Tensor, R1: Tensor, C1: Tensor, K1: Tensor, R2: Tensor, C2: Tensor, K2: Tensor,
             threshold: float) -> tuple[Tensor, Tensor]:
    """The PoRF epipolar loss on matches x1 <-> x2 [P x M x 2] (undistorted pixels) of P pairs.

    Per pair: Sampson distances e (px), inliers e < threshold, inlier rate p; the pair's term
    is p^2 * mean(e over inliers), p carries no gradient. Returns (loss, inlier rate [P]).
    """
    err = sampson_sq(x1, x2, fundamental(R1, C1, K1, R2, C2, K2)).clamp_min(1e-12).sqrt()
    inlier = (err < threshold).float()
    p = inlier.mean(-1).detach()
    per_pair = (err * inlier).sum(-1) / inlier.sum(-1).clamp_min(1)
    return (p.square() * per_pair).mean(), p
