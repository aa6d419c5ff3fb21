"""The renderer on a known SDF: the sphere the field starts as."""

import torch

from colporf.config import FieldConfig, RenderConfig
from colporf.porf.fields.sdf import SceneField
from colporf.porf.render import importance_depths, render, sample_depths


def rays(n: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    origins = torch.tensor([[0.0, 0.0, -1.5]]).expand(n, 3)
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=torch.Generator().manual_seed(0)) * 0.02
                                         + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    return origins, dirs


def test_sphere_renders_opaque_at_its_surface():
    field = SceneField(FieldConfig(sphere_radius=0.5))
    with torch.no_grad():
        field.variance.fill_(0.5)  # inv_s = e^5: a fairly sharp surface
        out = render(field, *rays(), RenderConfig())
    assert torch.allclose(out["depth"], torch.full_like(out["depth"], 1.0), atol=0.05)  # |o| - r
    assert float(out["weights"].sum(-1).min()) > 0.95


def test_importance_samples_gather_at_the_surface():
    field = SceneField(FieldConfig(sphere_radius=0.5))
    o, d = rays()
    conf = RenderConfig(samples=32, samples_outside=8)
    t = sample_depths(o, d, conf, None)
    t_all = importance_depths(field, o, d, t, 32, torch.Generator().manual_seed(0))
    assert t_all.shape == (len(o), t.shape[1] + 32)
    assert bool((t_all[:, 1:] >= t_all[:, :-1]).all())
    near = lambda x: ((x - 1.0).abs() < 0.15).float().mean()  # noqa: E731
    assert float(near(t_all)) > 2 * float(near(t))


def test_rays_missing_the_sphere_give_finite_pose_gradients():
    field = SceneField(FieldConfig())
    origins = torch.tensor([[0.0, 0.0, -3.0], [0.0, 2.0, -3.0]], requires_grad=True)  # 2nd misses
    dirs = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], requires_grad=True)
    out = render(field, origins, dirs, RenderConfig(), torch.Generator().manual_seed(0))
    out["rgb"].sum().backward()
    assert torch.isfinite(origins.grad).all() and torch.isfinite(dirs.grad).all()
