"""Input encodings for the fields: multi-resolution dense grids, multi-resolution tri-planes
(K-Planes style), and a Fourier encoding."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class LevelMask(nn.Module):
    """Coarse-to-fine weights of L resolution levels (BARF-style): finer levels fade in with
    ``set_progress``, so early pose gradients come from smooth levels only."""

    def __init__(self, resolutions: tuple[int, ...], span: tuple[float, float]):
        super().__init__()
        self.resolutions = tuple(resolutions)
        self.span = span
        self.register_buffer("level_weight", torch.ones(len(resolutions)), persistent=False)
        self.set_progress(0.0)

    def set_progress(self, progress: float) -> None:
        """progress in [0, 1]: level l (of L) is fully on once progress passes its share of the span."""
        a, b = self.span
        n = len(self.level_weight)
        ramp = (progress - a) / max(b - a, 1e-9) * max(n - 1, 1)
        w = torch.clamp(ramp - torch.arange(n, dtype=torch.float32) + 1, 0.0, 1.0)
        w[0] = 1.0
        self.level_weight.copy_(w)

    @property
    def finest_cell(self) -> float:
        """Size of the finest active cell in [-1, 1] units (for finite differences)."""
        active = [r for r, w in zip(self.resolutions, self.level_weight.tolist()) if w > 0]
        return 2.0 / (max(active) - 1)


class DenseGrid(LevelMask):
    """Trilinear feature grids at several resolutions over [-1, 1]^3 (one grid_sample per level:
    the fastest dense field in pure PyTorch on CPU, but memory and Adam cost grow with r^3)."""

    def __init__(self, resolutions: tuple[int, ...], channels: int, span: tuple[float, float]):
        super().__init__(resolutions, span)
        self.grids = nn.ParameterList(
            nn.Parameter(1e-4 * torch.randn(1, channels, r, r, r)) for r in resolutions
        )
        self.out_dim = channels * len(resolutions)

    def forward(self, x: Tensor) -> Tensor:
        """x [P x 3] in [-1, 1] -> features [P x L*C]."""
        coords = x.view(1, -1, 1, 1, 3)
        feats = []
        for grid, w in zip(self.grids, self.level_weight):
            f = F.grid_sample(grid, coords, mode="bilinear", padding_mode="border", align_corners=True)
            feats.append(f.view(grid.shape[1], -1).t() * w)
        return torch.cat(feats, dim=-1)


class TriPlane(LevelMask):
    """Multi-resolution tri-planes: per level, the Hadamard product of bilinear features on the
    xy, xz and yz planes (K-Planes). Memory and cost grow with r^2, not r^3: 512^2 planes cost
    less per iteration on CPU than a dense 128^3 grid (benchmarks/speed.py), at 4x its resolution.
    """

    def __init__(self, resolutions: tuple[int, ...], channels: int, span: tuple[float, float]):
        super().__init__(resolutions, span)
        # product of three planes: start near a constant (K-Planes init), the head learns the rest
        self.planes = nn.ParameterList(nn.Parameter(torch.empty(3, channels, r, r).uniform_(0.1, 0.5))
                                       for r in resolutions)
        self.channels = channels
        self.out_dim = channels * len(resolutions)

    def forward(self, x: Tensor) -> Tensor:
        """x [P x 3] in [-1, 1] -> features [P x L*C]."""
        coords = torch.stack([x[:, [0, 1]], x[:, [0, 2]], x[:, [1, 2]]]).view(3, -1, 1, 2)
        feats = []
        for plane, w in zip(self.planes, self.level_weight):
            f = F.grid_sample(plane, coords, mode="bilinear", padding_mode="border", align_corners=True)
            feats.append(f.view(3, self.channels, -1).prod(0).t() * w)
        return torch.cat(feats, dim=-1)


class Fourier(nn.Module):
    """NeRF positional encoding [x, sin(2^k x), cos(2^k x)], k < n_freqs."""

    def __init__(self, n_freqs: int, in_dim: int = 3):
        super().__init__()
        self.register_buffer("freqs", 2.0 ** torch.arange(n_freqs, dtype=torch.float32), persistent=False)
        self.out_dim = in_dim * (1 + 2 * n_freqs)

    def forward(self, x: Tensor) -> Tensor:
        xf = (x[..., None] * self.freqs).flatten(-2)
        return torch.cat([x, torch.sin(xf), torch.cos(xf)], dim=-1)
