"""Guided matching (colporf/features/guided.py): the blocked search near the epipolar lines gives
exactly what the same rules give over every pair of keypoints inside the band, finds the planted
matches, wherever the epipole is, and guides only pairs whose fundamental matrix fits their inliers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from conftest import BUNDLED, run_cli

from colporf.features.guided import Guide, band_matches, guide, line_distances
from colporf.geometry import skew

K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    return pycolmap.Rotation3d(np.asarray(axis) / np.linalg.norm(axis) * angle).matrix()


def two_views(t: np.ndarray, n: int = 1500, noise: float = 0.3, seed: int = 0):
    """Points seen by two cameras (the second at ``R, t``), their keypoints, and the pair's F."""
    rng = np.random.default_rng(seed)
    R = rotation([0.1, 1.0, 0.05], 0.15)
    X = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)]
    x1 = (X / X[:, 2:]) @ K.T
    Y = X @ R.T + t
    x2 = (Y / Y[:, 2:]) @ K.T
    inside = (x1[:, 0] > 0) & (x1[:, 0] < 640) & (x1[:, 1] > 0) & (x1[:, 1] < 480) & (x2[:, 0] > 0) & \
        (x2[:, 0] < 640) & (x2[:, 1] > 0) & (x2[:, 1] < 480) & (Y[:, 2] > 0)
    x1, x2 = x1[inside, :2], x2[inside, :2]
    F = np.linalg.inv(K).T @ skew(torch.from_numpy(t)).numpy() @ R @ np.linalg.inv(K)
    return x1 + rng.normal(0, noise, x1.shape), x2 + rng.normal(0, noise, x2.shape), F / np.abs(F).max(), rng


def descriptors(rng: np.random.Generator, n: int) -> np.ndarray:
    d = rng.gamma(0.6, size=(n, 128))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def to_uint8(d: np.ndarray) -> np.ndarray:
    return np.clip(np.round(512 * d), 0, 255).astype(np.uint8)


def scene(t: np.ndarray, seed: int = 0):
    """Keypoints and descriptors of two views: the true matches (noisy descriptors), distractors
    in the second image, and for a share of the matches a look-alike off its epipolar line (which
    a search over the whole image would let spoil the ratio test)."""
    x1, x2, F, rng = two_views(t, seed=seed)
    d1 = descriptors(rng, len(x1))
    d2 = d1 + 0.25 * descriptors(rng, len(x1))
    look = rng.choice(len(x1), len(x1) // 4, replace=False)
    extra_xy = np.c_[rng.uniform(0, 640, 800), rng.uniform(0, 480, 800)]
    extra_d = descriptors(rng, 800)
    extra_d[:len(look)] = d1[look] + 0.25 * descriptors(rng, len(look))
    kp2, desc2 = np.r_[x2, extra_xy], np.r_[d2, extra_d]
    perm = rng.permutation(len(kp2))
    truth = {(i, int(np.nonzero(perm == i)[0][0])) for i in range(len(x1))}
    return x1, kp2[perm], to_uint8(d1), to_uint8(desc2[perm]), F, truth


def reference(kp1, kp2, d1, d2, g: Guide, max_ratio=0.8, max_distance=0.7) -> set[tuple[int, int]]:
    """COLMAP's rules over every pair of keypoints, the candidates restricted to the band."""
    lines = np.c_[kp1, np.ones(len(kp1))] @ g.F.T
    lines /= np.hypot(lines[:, 0], lines[:, 1])[:, None]  # written out: the reference shares no code with it
    near = np.abs(lines @ np.c_[kp2, np.ones(len(kp2))].T) < g.band_px
    sim = np.where(near, (d1.astype(np.float64) @ d2.astype(np.float64).T) / 512.0**2, -2.0)

    def one_way(s: np.ndarray) -> dict[int, int]:
        out = {}
        for i, row in enumerate(s):
            order = np.argsort(-row)
            best, second = row[order[0]], row[order[1]] if len(row) > 1 else -2.0
            if best < -1.5:
                continue
            db, ds = np.arccos(min(best, 1.0)), np.arccos(min(second, 1.0)) if second > -1.5 else np.pi
            if db <= max_distance and db < max_ratio * ds:
                out[i] = int(order[0])
        return out

    forward, backward = one_way(sim), one_way(sim.T)
    return {(i, j) for i, j in forward.items() if backward.get(j) == i}


@pytest.mark.parametrize("t", [np.array([1.0, 0.1, 0.05]), np.array([0.6, -0.8, 0.2]), np.array([0.05, 0.03, 1.0])],
                         ids=["sideways", "diagonal", "forward: the epipole in the image"])
def test_band_matches_are_the_rules_over_every_pair_in_the_band(t: np.ndarray):
    kp1, kp2, d1, d2, F, truth = scene(t)
    g = Guide(F, 4.0)
    got = band_matches(kp1, kp2, d1, d2, g)
    assert got is not None and got.dtype == np.uint32
    got = {(int(i), int(j)) for i, j in got}
    assert got == reference(kp1, kp2, d1, d2, g)
    assert len(got & truth) > 0.9 * len(truth) and len(got - truth) < 0.02 * len(got)
    # over the whole image (no band) the look-alikes spoil the ratio test of their matches
    everywhere = reference(kp1, kp2, d1, d2, Guide(F, 1e6))
    assert len(everywhere & truth) < len(got & truth) - 0.1 * len(truth)


def test_a_guide_comes_from_a_verified_fundamental_matrix_that_fits_its_inliers():
    kp1, kp2, d1, d2, F, truth = scene(np.array([1.0, 0.1, 0.05]))
    i, j = map(list, zip(*sorted(truth)))
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    geometry.F = F
    assert line_distances(F, kp1[i], kp2[j]).max() < 3.0
    g = guide(geometry, kp1[i], kp2[j], 8.0)
    assert g is not None and g.band_px == 8.0
    wide = guide(geometry, kp1[i], kp2[j] + np.random.default_rng(1).normal(0, 6.0, (len(i), 2)), 8.0)
    assert wide is None or wide.band_px > 8.0
    assert guide(geometry, kp1[i], kp2[j] + 60.0, 8.0) is None  # F does not fit these: COLMAP matches them
    geometry.config = pycolmap.TwoViewGeometryConfiguration.PLANAR
    assert guide(geometry, kp1[i], kp2[j], 8.0) is None


def test_a_refine_with_guided_matching_removes_most_of_the_error(tmp_path: Path):
    """``features.guided=true`` end to end: the pairs with a fundamental matrix are matched guided, the
    rest (this database verified most pairs as a homography) by COLMAP, every pair verified."""
    out = tmp_path / "out"
    result = run_cli("refine", BUNDLED / "sparse" / "0", BUNDLED / "images", "-o", out, "--set", "features.guided=true",
                     "--set", "keypoints.adjust=false", "--set", "features.user_tracks=false", "--set",
                     "features.refit=false", "-q")
    assert result.exit_code == 0, result.stderr
    steps = {s["step"]: s for s in json.loads((out / "report.json").read_text())["profile"]}
    assert steps["feature stage/denser SIFT/guided matching and verification"]["calls"] == 1
    assert steps["feature stage/denser SIFT/matching and verification"]["calls"] == 1
    error = [json.loads(run_cli("evaluate", m, BUNDLED / "gt", "--json").stdout)["rotation_deg"]["mean"]
             for m in (BUNDLED / "sparse" / "0", out)]
    assert error[1] < 0.15 * error[0]  # 0.0247 from 0.3165 deg (2026-12-22); COLMAP's matcher alone: 0.0243
