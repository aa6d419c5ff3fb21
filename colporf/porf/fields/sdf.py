"""The scene field: an SDF with a geometry feature, and a colour head, in contracted space.

Points arrive contracted (``geometry.contract``, ball of radius 2). Two SDFs share one
interface: ``GridSDF`` (default; dense grids + tiny MLP, finite-difference gradients) and
``MLPSDF`` (the paper's NeuS network, analytic gradients), both starting as a sphere.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...config import FieldConfig
from .encodings import DenseGrid, Fourier, TriPlane

FIELD_FILE = "field.pt"  # a SceneField in an output folder: written by refine.save_field, read by mesh.load_field


class GridSDF(nn.Module):
    """sdf(y) = |y| - r + head(grid(y/2), y): a sphere plus a learned residual, on dense grids
    or tri-planes (``conf.kind``)."""

    def __init__(self, conf: FieldConfig):
        super().__init__()
        if conf.kind == "triplane":
            self.grid = TriPlane(conf.plane_resolutions, conf.plane_channels, conf.coarse_to_fine)
        else:
            self.grid = DenseGrid(conf.resolutions, conf.channels, conf.coarse_to_fine)
        self.head = nn.Sequential(
            nn.Linear(self.grid.out_dim + 3, conf.hidden), nn.Softplus(beta=100),
            nn.Linear(conf.hidden, 1 + conf.geo_features),
        )
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)
        self.radius = conf.sphere_radius
        self.feature_dim = conf.geo_features

    def set_progress(self, progress: float) -> None:
        self.grid.set_progress(progress)

    def forward(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """y [P x 3] -> sdf [P], geometry feature [P x F]."""
        out = self.head(torch.cat([self.grid(y / 2), y], dim=-1))
        return y.norm(dim=-1) - self.radius + out[:, 0], out[:, 1:]

    def gradient(self, y: Tensor, eps: float) -> Tensor:
        """Central finite differences, step tied to the finest active grid cell (no double backward)."""
        h = max(eps, self.grid.finest_cell)  # half a finest cell in contracted units (the grid spans 4)
        offsets = torch.eye(3, dtype=y.dtype, device=y.device) * h
        pts = torch.cat([y[:, None] + offsets, y[:, None] - offsets], dim=1).reshape(-1, 3)
        sdf = self(pts)[0].view(-1, 2, 3)
        return (sdf[:, 0] - sdf[:, 1]) / (2 * h)


class MLPSDF(nn.Module):
    """The NeuS SDF network: PE, 8 x 256 softplus MLP with a skip at layer 4, geometric init."""

    def __init__(self, conf: FieldConfig):
        super().__init__()
        self.pe = Fourier(conf.mlp_freqs)
        dims = [self.pe.out_dim] + [conf.mlp_hidden] * conf.mlp_layers + [1 + conf.geo_features]
        self.skip = conf.mlp_layers // 2
        self.layers = nn.ModuleList()
        for i in range(len(dims) - 1):
            out_dim = dims[i + 1] - (self.pe.out_dim if i + 1 == self.skip else 0)
            layer = nn.Linear(dims[i], out_dim)
            if i == len(dims) - 2:  # geometric init: sdf ~ |y| - r
                nn.init.normal_(layer.weight, mean=(torch.pi / dims[i]) ** 0.5, std=1e-4)
                nn.init.constant_(layer.bias, -conf.sphere_radius)
            else:
                nn.init.normal_(layer.weight, 0.0, (2 / out_dim) ** 0.5)
                nn.init.zeros_(layer.bias)
                if i == 0:
                    nn.init.zeros_(layer.weight[:, 3:])
                elif i == self.skip:
                    nn.init.zeros_(layer.weight[:, -(self.pe.out_dim - 3):])
            self.layers.append(nn.utils.parametrizations.weight_norm(layer))
        self.feature_dim = conf.geo_features

    def set_progress(self, progress: float) -> None:
        """No coarse-to-fine schedule: the paper trains the MLP at full frequency."""

    def forward(self, y: Tensor) -> tuple[Tensor, Tensor]:
        e = self.pe(y)
        h = e
        for i, layer in enumerate(self.layers):
            if i == self.skip:
                h = torch.cat([h, e], dim=-1) / 2**0.5
            h = layer(h)
            if i < len(self.layers) - 1:
                h = F.softplus(h, beta=100)
        return h[:, 0], h[:, 1:]

    def gradient(self, y: Tensor, eps: float) -> Tensor:
        """Analytic gradient, differentiable (double backward), as NeuS does it."""
        with torch.enable_grad():
            y = y.detach().requires_grad_(True)
            sdf = self(y)[0]
            (g,) = torch.autograd.grad(sdf.sum(), y, create_graph=True)
        return g


class ColourHead(nn.Module):
    """rgb from the geometry feature, the contracted position and the view direction (Fourier 2)."""

    def __init__(self, feature_dim: int, hidden: int, layers: int):
        super().__init__()
        self.dir_enc = Fourier(2)
        dims = [feature_dim + 3 + self.dir_enc.out_dim] + [hidden] * layers + [3]
        mods: list[nn.Module] = []
        for i in range(len(dims) - 1):
            mods.append(nn.Linear(dims[i], dims[i + 1]))
            if i < len(dims) - 2:
                mods.append(nn.ReLU())
        self.mlp = nn.Sequential(*mods)

    def forward(self, feature: Tensor, y: Tensor, dirs: Tensor) -> Tensor:
        return torch.sigmoid(self.mlp(torch.cat([feature, y, self.dir_enc(dirs)], dim=-1)))


class SceneField(nn.Module):
    """SDF + colour + NeuS sharpness: everything the renderer queries."""

    def __init__(self, conf: FieldConfig):
        super().__init__()
        if conf.kind in ("grid", "triplane"):
            self.sdf = GridSDF(conf)
            self.colour = ColourHead(conf.geo_features, conf.hidden, 2)
        else:
            self.sdf = MLPSDF(conf)
            self.colour = ColourHead(conf.geo_features, conf.colour_hidden, conf.colour_layers)
        self.variance = nn.Parameter(torch.tensor(conf.init_variance))

    def inv_s(self) -> Tensor:
        return torch.exp(10 * self.variance).clamp(1e-3, 1e5)

    def set_progress(self, progress: float) -> None:
        self.sdf.set_progress(progress)
