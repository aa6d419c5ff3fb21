"""Input encodings for the fields: a multi-resolution dense grid and a Fourier encoding."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class DenseGrid(nn.Module):
    """Trilinear feature grids at several resolutions over [-1, 1]^3, with a coarse-to-fine mask.

    Dense grids are the fastest field in pure PyTorch on CPU (one grid_sample per level); the
    level mask (BARF-style) keeps early pose gradients smooth: finer levels fade in with
    ``set_progress``.
    """

    def __init__(self, resolutions: tuple[int, ...], channels: int, span: tuple[float, float]):
        super().__init__()
        self.grids = nn.ParameterList(
            nn.Parameter(1e-4 * torch.randn(1, channels, r, r, r)) for r in resolutions
        )
        self.span = span
        self.register_buffer("level_weight", torch.ones(len(resolutions)), persistent=False)
        self.out_dim = channels * len(resolutions)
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
        active = [g.shape[-1] for g, w in zip(self.grids, self.level_weight.tolist()) if w > 0]
        return 2.0 / (max(active) - 1)

    def forward(self, x: Tensor) -> Tensor:
        """x [P x 3] in [-1, 1] -> features [P x L*C]."""
        coords = x.view(1, -1, 1, 1, 3)
        feats = []
        for grid, w in zip(self.grids, self.level_weight):
            f = F.grid_sample(grid, coords, mode="bilinear", padding_mode="border", align_corners=True)
            feats.append(f.view(grid.shape[1], -1).t() * w)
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
