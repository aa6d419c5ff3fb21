"""Normalisation, the pose residual field at init, and the intrinsics bound."""

from types import SimpleNamespace

import numpy as np
import pycolmap
import pytest
import torch

from colporf.colmap.cameras import distortion_turn, turn_rotation, turned
from colporf.colmap.colmap_io import pinhole_params
from colporf.colmap.writer import refined_camera
from colporf.config import IntrinsicsConfig, PoseConfig
from colporf.geometry import so3_exp, so3_log_np
from colporf.porf.fields.pose import IntrinsicsResidual, PerFramePose, PoseResidualField
from colporf.porf.scene import fit_normalisation


def test_normalisation_inverse_is_identity_and_robust_to_outliers():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2000, 3)) * 2 + np.array([10.0, -3.0, 5.0])
    cams = rng.normal(size=(20, 3)) * 0.5 + np.array([10.0, -3.0, 5.0]) + np.array([0, 0, 15.0])
    norm = fit_normalisation(points, cams)
    assert np.abs(norm.to_world(norm.to_norm(points)) - points).max() < 1e-9
    strays = np.concatenate([points, rng.normal(size=(100, 3)) * 1e4])
    norm2 = fit_normalisation(strays, cams)
    assert np.linalg.norm(norm2.centre - norm.centre) < 0.1 * norm.scale
    assert abs(norm2.scale / norm.scale - 1) < 0.1
    inside = np.linalg.norm(norm.to_norm(points), axis=1)
    assert 0.8 < np.quantile(inside, 0.9) <= 1.0 + 1e-9


def random_poses(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return so3_exp(torch.randn(n, 3, generator=g)), torch.randn(n, 3, generator=g) * 2


def test_pose_fields_start_at_the_initial_pose_and_stay_within_alpha():
    torch.manual_seed(0)  # the MLPs' initial weights: the bounds below hold to float32 round-off
    R0, C0 = random_poses(12)
    for cls in (PoseResidualField, PerFramePose):
        field = cls(R0, C0, PoseConfig())
        R, C = field()
        assert (R - R0).abs().max() < 1e-5 and (C - C0).abs().max() < 1e-6
    porf = PoseResidualField(R0, C0, PoseConfig(alpha=0.01))
    with torch.no_grad():  # any last layer: the residual is alpha times an O(1) MLP output
        torch.nn.init.normal_(porf.mlp[-1].weight, std=1.0 / 16)
        raw = porf.mlp(porf.inputs)
        assert torch.allclose(porf.residual(), 0.01 * raw)
        R, C = porf()
        dr = (porf.r0 + porf.residual()[:, :3]) - porf.r0
        assert torch.allclose(R, so3_exp(porf.r0 + dr), atol=1e-6)
        assert (C - C0).abs().max() <= 0.01 * raw[:, 3:].abs().max() + 1e-7


def cameras(shared: bool = True, free: tuple[str, ...] = ("all",), n: int = 1) -> SimpleNamespace:
    """What IntrinsicsResidual reads of a scene: ``n`` 320x240 cameras in groups ``free``."""
    return SimpleNamespace(group=torch.arange(n) % len(free), group_free=list(free),
                           f0=torch.tensor([[300.0, 300.0]]).repeat(n, 1), c0=torch.tensor([[160.0, 120.0]]).repeat(n, 1),
                           side=torch.full((n,), 240.0), shared_focal=torch.full((n,), shared),
                           n_dist=torch.full((n,), 1), dist_dim=1,
                           focal_swap=torch.zeros(n, dtype=torch.bool), pp_turn=torch.eye(2).repeat(n, 1, 1),
                           dist_turn=torch.eye(1).repeat(n, 1, 1))


def test_intrinsics_residual_cannot_run_away():
    conf = IntrinsicsConfig()
    model = IntrinsicsResidual(cameras(), conf)
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    for _ in range(500):  # an adversary pushing the principal point and focal length to infinity
        f, c, _ = model()
        loss = -(c.sum() + f.sum()) + model.prior()
        opt.zero_grad()
        loss.backward()
        opt.step()
    f, c, _ = model()
    assert float((c - model.c0).detach().abs().max()) <= conf.max_pp * 240 + 1e-4
    assert float((f / model.f0).log().abs().max().detach()) <= conf.max_focal + 1e-6
    assert torch.allclose(f[0, 0], f[0, 1])  # one focal length stays one


def test_intrinsics_residual_starts_at_colmap_values():
    f, c, dk = IntrinsicsResidual(cameras(shared=False), IntrinsicsConfig())()
    assert torch.equal(f[0], torch.tensor([300.0, 300.0])) and torch.equal(c[0], torch.tensor([160.0, 120.0]))
    assert torch.equal(dk, torch.zeros(1, 1))


def test_intrinsics_move_per_physical_camera_and_only_where_freed():
    """Cameras 0 and 2 share group 0 (all free), camera 1 is group 1 (fixed): one residual per group."""
    model = IntrinsicsResidual(cameras(free=("all", "none"), n=3), IntrinsicsConfig())
    with torch.no_grad():
        model.focal.fill_(1.0)
        model.pp.fill_(1.0)
        model.dist.fill_(1.0)
    f, c, dk = model()
    assert torch.equal(f[0], f[2]) and torch.equal(c[0], c[2]) and torch.equal(dk[0], dk[2])
    assert float(f[0, 0].detach()) > 300 and float(dk[0, 0].detach()) > 0
    assert torch.equal(f[1], torch.tensor([300.0, 300.0])) and torch.equal(c[1], torch.tensor([160.0, 120.0]))
    assert float(dk[1, 0].detach()) == 0


def test_a_turned_member_stays_its_group_camera_turned():
    """An OPENCV camera and its portrait twin (turned clockwise) in one group: whatever the
    residual, the refined twin is the refined camera turned (focal lengths swapped, principal
    point and tangential terms rotated), so the written cameras stay consistent."""
    native = pycolmap.Camera(model="OPENCV", width=320, height=240,
                             params=[300, 290, 161, 119, -0.1, 0.01, 0.002, -0.001])
    cams = [native, turned(native, 1)]
    pinhole = [pinhole_params(c) for c in cams]
    scene = SimpleNamespace(group=torch.zeros(2, dtype=torch.long), group_free=["all"],
                            f0=torch.tensor(np.stack([p[0] for p in pinhole]), dtype=torch.float32),
                            c0=torch.tensor(np.stack([p[1] for p in pinhole]), dtype=torch.float32),
                            side=torch.full((2,), 240.0), shared_focal=torch.zeros(2, dtype=torch.bool),
                            n_dist=torch.full((2,), 4), dist_dim=4, focal_swap=torch.tensor([False, True]),
                            pp_turn=torch.tensor(np.stack([turn_rotation(t)[:2, :2] for t in (0, 1)]),
                                                 dtype=torch.float32),
                            dist_turn=torch.tensor(np.stack([distortion_turn(c, t, 4) for c, t in zip(cams, (0, 1))]),
                                                   dtype=torch.float32))
    model = IntrinsicsResidual(scene, IntrinsicsConfig())
    with torch.no_grad():
        model.focal.copy_(torch.tensor([[0.5, -0.3]]))
        model.pp.copy_(torch.tensor([[0.4, -0.7]]))
        model.dist.copy_(torch.tensor([[0.3, -0.2, 0.5, -0.6]]))
    f, c, dk = (t.detach().double().numpy() for t in model())
    refined = [refined_camera(cam, f[k], c[k], dk[k]) for k, cam in enumerate(cams)]
    assert np.abs(np.array(refined[0].params) - native.params).max() > 1e-3  # it did move
    assert np.abs(np.array(turned(refined[0], 1).params) - refined[1].params).max() < 1e-4


@pytest.fixture(scope="module")
def bundled_scene(tmp_path_factory: pytest.TempPathFactory):
    """The bundled scene's tensors, as the joint stage gets them (no feature stage)."""
    from pathlib import Path

    from colporf.colmap.colmap_io import read_model
    from colporf.config import RefineConfig
    from colporf.refine import load_scene

    root = Path(__file__).resolve().parents[1] / "examples" / "scene"
    conf = RefineConfig()
    conf.render.track_rays = 0.5  # so that the scene holds the track observations
    return load_scene(read_model(root / "sparse" / "0"), root / "images", root / "database.db",
                      tmp_path_factory.mktemp("ws"), conf)


def test_a_single_camera_project_is_one_frame_per_image_exactly(bundled_scene):
    """Without rigs every image is its own frame with an identity rig: the poses the pose field's
    frames give are the images' own, bit for bit, so single-camera results do not change."""
    scene = bundled_scene
    assert scene.num_frames == scene.num_images and scene.frame_index.tolist() == list(range(scene.num_images))
    R, C = scene.on_rigs(scene.frame_R0, scene.frame_C0)
    assert torch.equal(R, scene.R0) and torch.equal(C, scene.C0)
    assert torch.equal(scene.rig_R, torch.eye(3).expand_as(scene.rig_R)) and not scene.rig_t.any()


def test_track_rays_pass_through_their_points_and_get_samples_at_their_depth(bundled_scene):
    from colporf.config import RenderConfig
    from colporf.porf.render import sample_depths, sample_rays, surface_depths

    scene = bundled_scene
    conf = RenderConfig(rays=512, images_per_batch=8, track_rays=0.5)
    f, c = scene.f0, scene.c0
    dk = torch.zeros(len(f), scene.dist_dim)
    rays = sample_rays(scene, scene.R0, scene.C0, f, c, dk, conf, torch.Generator().manual_seed(0))
    known = rays.point >= 0
    per_image = known.view(8, -1).sum(1)
    assert (per_image == 32).all(), per_image  # half of each image's 64 rays
    X = scene.track_xyz[rays.point[known]]
    o, d = rays.origins[known], rays.dirs[known]
    t = ((X - o) * d).sum(-1)
    miss = (X - o - t[:, None] * d).norm(dim=-1)
    # the ray through the pixel centre passes the point within its reprojection error (<= 2 px) plus
    # half a pixel's diagonal, at its depth
    px = (miss / t) * scene.f0[scene.cam_index[rays.image[known]], 0]
    assert px.max() < 2.0 + 0.75, px.max()
    assert px.median() < 1.0
    depth = torch.where(known, ((scene.track_xyz[rays.point.clamp_min(0)] - rays.origins) * rays.dirs).sum(-1),
                        float("nan"))
    t0 = sample_depths(rays.origins, rays.dirs, conf, None)
    both = surface_depths(None, rays.origins[known], rays.dirs[known], t0[known], 16, depth[known], 0.05, None)
    extra = both.shape[1] - t0.shape[1]
    near = ((both - depth[known][:, None]).abs() <= 0.05 + 1e-6).sum(1)
    assert extra == 16 and (near >= 16).all()


def test_pose_preconditioner_equalises_the_projection_sensitivity(bundled_scene):
    from colporf.porf.fields.pose import pose_preconditioner

    scene = bundled_scene
    pad = 0.1
    P = pose_preconditioner(scene, pad).double()
    ident = pose_preconditioner(scene, 1e6).double()  # huge pad: s I / sqrt(pad tr/6), no reshaping
    for i in (0, 7, 15):
        Pi = P[i] / P[i].det().abs() ** (1 / 6)
        Ii = ident[i] / ident[i].det().abs() ** (1 / 6)
        assert torch.allclose(Ii, torch.eye(6, dtype=Ii.dtype), atol=1e-6)
        assert torch.allclose(Pi, Pi.T, atol=1e-6)
    # the preconditioned residual moves the projections about equally in every direction: the
    # Jacobian's Gram matrix in the new coordinates has condition number <= (1 + pad) / pad; without
    # it, far above
    i = 3
    s = int(scene.obs_offset[i])
    X = scene.track_xyz[scene.obs_point[s:s + 200]].double()
    cam = int(scene.cam_index[i])

    r0 = torch.as_tensor(so3_log_np(scene.R0[i:i + 1].double().numpy()))

    def condition(Pi: torch.Tensor) -> float:
        def project(d: torch.Tensor) -> torch.Tensor:
            d = Pi @ d
            R = so3_exp(r0 + d[None, :3])[0]
            x = (X - (scene.C0[i].double() + d[3:])) @ R
            return (scene.f0[cam].double() * x[:, :2] / x[:, 2:]).reshape(-1)

        J = torch.autograd.functional.jacobian(project, torch.zeros(6, dtype=torch.float64))
        ev = torch.linalg.eigvalsh(J.T @ J)
        return float(ev.max() / ev.min())

    assert condition(P[i]) <= (1 + pad) / pad * 1.5
    assert condition(torch.eye(6, dtype=torch.float64)) > 10 * condition(P[i])
