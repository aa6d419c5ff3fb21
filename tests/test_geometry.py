import numpy as np
import pycolmap
import torch

from colporf.geometry import contract, fundamental, rotation_angle_deg, sampson_sq, so3_exp, so3_log_np


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.stack([pycolmap.Rotation3d(rng.normal(size=3)).matrix() for _ in range(n)])


def test_so3_exp_matches_pycolmap_and_log_inverts_it():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(50, 3))
    r[0] = 0
    r[1] = 1e-9
    R = so3_exp(torch.as_tensor(r))
    ref = np.stack([pycolmap.Rotation3d(v).matrix() for v in r])
    assert np.abs(R.numpy() - ref).max() < 1e-10
    back = so3_exp(torch.as_tensor(so3_log_np(ref))).numpy()
    assert np.abs(back - ref).max() < 1e-9


def test_sampson_matches_pycolmap():
    rng = np.random.default_rng(1)
    F = rng.normal(size=(3, 3))
    x1 = rng.uniform(0, 640, size=(200, 2))
    x2 = rng.uniform(0, 480, size=(200, 2))
    ours = sampson_sq(torch.as_tensor(x1)[None], torch.as_tensor(x2)[None], torch.as_tensor(F)[None])[0].numpy()
    ref = np.array(pycolmap.compute_squared_sampson_error(x1, x2, F))
    assert np.allclose(ours, ref, rtol=1e-9, atol=1e-12)


def test_fundamental_vanishes_on_true_projections():
    rng = np.random.default_rng(2)
    K = torch.tensor([[300.0, 0, 160], [0, 310, 120], [0, 0, 1]], dtype=torch.float64)
    R = so3_exp(torch.as_tensor(rng.normal(size=(2, 3)) * 0.2))
    C = torch.as_tensor(rng.normal(size=(2, 3)))
    X = torch.as_tensor(rng.normal(size=(100, 3)) + np.array([0, 0, 6.0]))

    def project(i: int) -> torch.Tensor:
        xc = (X - C[i]) @ R[i]  # R is camera-to-world: x_cam = R^T (X - C)
        uv = xc @ K.T
        return uv[:, :2] / uv[:, 2:]

    F = fundamental(R[0:1], C[0:1], K[None], R[1:2], C[1:2], K[None])
    err = sampson_sq(project(0)[None], project(1)[None], F)
    assert err.max() < 1e-16
    shifted = project(1) + 3.0
    assert sampson_sq(project(0)[None], shifted[None], F).mean() > 0.5


def test_rotation_angle_and_contraction():
    rng = np.random.default_rng(3)
    R = random_rotations(10, rng)
    d = pycolmap.Rotation3d(np.array([0, 0, np.radians(2.5)])).matrix()
    assert np.allclose(rotation_angle_deg(R, R @ d), 2.5, atol=1e-9)
    x = torch.tensor([[0.3, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, -1e6, 0.0]])
    y = contract(x)
    assert torch.allclose(y[0], x[0]) and abs(float(y[1, 0]) - (2 - 1 / 3)) < 1e-6
    assert float(y.norm(dim=-1).max()) < 2.0


def test_evaluate_separates_the_rotation_every_camera_shares():
    """Every camera of the bundled ground truth turned by one world rotation about its centre:
    the mean error is that rotation, all of it shared; each turned its own random way instead, the
    shared part is small and removing it leaves the error."""
    from colporf.evaluate import evaluate, perturb
    from conftest import BUNDLED

    gt = pycolmap.Reconstruction(str(BUNDLED / "gt"))
    G = pycolmap.Rotation3d(np.radians(0.3) * np.array([0.6, 0.0, 0.8])).matrix()
    turned = pycolmap.Reconstruction(gt)
    for image in turned.images.values():
        w_from_c = image.cam_from_world().inverse()
        R, C = G @ w_from_c.rotation.matrix(), np.asarray(w_from_c.translation)
        turned.frames[image.frame_id].set_cam_from_world(image.camera_id,
                                                         pycolmap.Rigid3d(pycolmap.Rotation3d(R.T), -R.T @ C))
    res = evaluate(turned, gt)
    assert abs(res["rotation_deg"]["mean"] - 0.3) < 1e-6 and abs(res["common_rotation_deg"] - 0.3) < 1e-6
    assert res["rotation_deg_without_common"]["max"] < 1e-5
    res = evaluate(perturb(gt, 0.3, 0.0, seed=0), gt)
    assert abs(res["rotation_deg"]["mean"] - 0.3) < 1e-6
    assert res["common_rotation_deg"] < 0.15 and res["rotation_deg_without_common"]["mean"] > 0.25
