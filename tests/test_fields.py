"""The scene field's encodings (capacity) and the trainer's iterate averaging."""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch
from torch import nn

from colporf.colmap.colmap_io import read_model
from colporf.config import RefineConfig
from colporf.porf.fields.encodings import DenseGrid, TriPlane
from colporf.porf.model import PoRFModel
from colporf.porf.trainer import train
from colporf.refine import load_scene

from conftest import BUNDLED


def fit_error(encoding: nn.Module, steps: int = 100) -> float:
    """Mean absolute error of encoding + linear head fitted to stripes of period 0.12 along x in
    [-1, 1]^3: under two cells of a 32^3 grid (0.065 per cell), eight of a 128^2 plane. The
    default field has the same 4x ratio at 128^3 against 512^2."""
    torch.manual_seed(0)
    encoding.set_progress(1.0)
    head = nn.Linear(encoding.out_dim, 1)
    opt = torch.optim.Adam([*encoding.parameters(), *head.parameters()], lr=1e-2)
    x = torch.rand(8000, 3) * 2 - 1
    target = torch.sin(2 * torch.pi * x[:, 0] / 0.12)
    for _ in range(steps):
        loss = (head(encoding(x))[:, 0] - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        x = torch.rand(8000, 3) * 2 - 1  # unseen points
        return float((head(encoding(x))[:, 0] - torch.sin(2 * torch.pi * x[:, 0] / 0.12)).abs().mean())


def test_triplanes_resolve_what_the_dense_grid_cannot():
    dense = fit_error(DenseGrid((8, 16, 32), 4, (0.0, 1.0)))
    planes = fit_error(TriPlane((16, 32, 64, 128), 4, (0.0, 1.0)))
    print(f"stripes of period 0.12: dense 32^3 error {dense:.3f}, tri-planes 128^2 {planes:.3f}")
    assert planes < 0.5 * dense


def test_result_is_the_average_of_the_final_iterates():
    conf = RefineConfig()
    conf.iters, conf.log_every, conf.pose.start, conf.pose.average = 12, 1000, 0.0, 0.5
    with tempfile.TemporaryDirectory() as tmp:
        scene = load_scene(read_model(BUNDLED / "sparse" / "0"), BUNDLED / "images", BUNDLED / "database.db",
                           Path(tmp), conf)
    model = PoRFModel(scene, conf)
    seen: list[torch.Tensor] = []
    residual = model.pose.residual
    model.pose.residual = lambda: seen.append(residual()) or seen[-1] if not torch.is_grad_enabled() else residual()
    result = train(model, conf, show_progress=False)
    assert len(seen) == 8  # no-grad calls: the log points 0 and 11, and the averaging after iterations 6..11
    averaged = torch.stack(seen[1:7]).mean(0)
    R, C = model.pose.compose(averaged)
    assert torch.allclose(torch.as_tensor(result.R, dtype=torch.float32), R, atol=1e-6)
    assert torch.allclose(torch.as_tensor(result.C, dtype=torch.float32), C, atol=1e-6)
    assert not torch.allclose(seen[1], seen[6])  # the poses did move over the averaged window
