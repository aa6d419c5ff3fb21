"""Keypoint adjustment on exact ground truth: the bundled scene's ray tracer says where every
keypoint's 3D point is seen in the other images."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch

from colporf.colmap.colmap_io import ImageStore, Matches, load_images, read_matches
from colporf.colmap.workspace import build_workspace, registered_ids
from colporf.config import KeypointConfig
from colporf.features import keypoints
from colporf.features.keypoints import adjust_keypoints, build_tracks, read_shapes
from conftest import BUNDLED

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("make_scene", ROOT / "examples" / "make_scene.py")
make_scene = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("make_scene", make_scene)
_spec.loader.exec_module(make_scene)

JITTER = 1.5  # px: every moving keypoint is put this far from where its reference's point is seen


def surface_points(rec: pycolmap.Reconstruction, image_id: int, uv: np.ndarray) -> np.ndarray:
    """The scene points [N x 3] seen at pixels ``uv`` of an image (objects, else the background sphere)."""
    image, cam = rec.images[image_id], rec.cameras[rec.images[image_id].camera_id]
    pose = image.cam_from_world()
    R, C = pose.rotation.matrix(), image.projection_center()
    x = np.hstack([cam.cam_from_img(uv), np.ones((len(uv), 1))])
    d = x @ R  # R^T x
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(C, d.shape).copy()
    t, _, idx = make_scene.trace(o, d)
    tb, _ = make_scene.hit_sphere(o, d, np.zeros(3), make_scene.BG_RADIUS, far=True)
    return o + np.where(idx >= 0, t, tb)[:, None] * d


def visible_projections(rec: pycolmap.Reconstruction, image_id: int, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of points ``X`` in an image, and whether each is seen there (not occluded, inside)."""
    image, cam = rec.images[image_id], rec.cameras[rec.images[image_id].camera_id]
    pose = image.cam_from_world()
    uv = cam.img_from_cam(X @ pose.rotation.matrix().T + pose.translation)  # NaN behind the camera
    inside = np.isfinite(uv).all(1) & (uv > 3).all(1) & (uv < [cam.width - 3, cam.height - 3]).all(1)
    uv = np.where(inside[:, None], uv, 0.0)
    back = surface_points(rec, image_id, uv)
    seen = np.linalg.norm(back - X, axis=1) < 1e-3 * np.linalg.norm(X - image.projection_center(), axis=1)
    return uv, seen & inside


@pytest.fixture(scope="module")
def bundled(tmp_path_factory: pytest.TempPathFactory):
    """GT model, its images and its verified matches (the bundled database, workspace ids)."""
    gt = pycolmap.Reconstruction(str(BUNDLED / "gt"))
    ws = build_workspace(gt, BUNDLED / "images", BUNDLED / "database.db", tmp_path_factory.mktemp("ka") / "ws")
    ids = registered_ids(ws.rec)
    images = load_images(ws.rec, ids, ws.images, 1600, show_progress=False)
    return gt, ids, images, read_matches(ws.database, ids), read_shapes(ws.database, ids)


def jittered(gt: pycolmap.Reconstruction, ids: list[int], matches: Matches,
             rng: np.random.Generator) -> tuple[Matches, dict[int, np.ndarray], dict[int, np.ndarray]]:
    """The matches with every non-reference keypoint of a track put ``JITTER`` px (random direction)
    from the exact projection of its reference keypoint's scene point; the exact positions and
    which keypoints are scored (seen without occlusion)."""
    tracks, _ = build_tracks(matches, ids)
    kps = {i: k.copy() for i, k in matches.keypoints.items()}
    truth = {i: k.copy() for i, k in matches.keypoints.items()}
    scored = {i: np.zeros(len(k), bool) for i, k in matches.keypoints.items()}
    ref_uv = np.array([matches.keypoints[ids[tracks.image[r]]][tracks.keypoint[r]] for r in tracks.reference])
    X = np.zeros((len(ref_uv), 3))
    for k, i in enumerate(ids):
        sel = tracks.image[tracks.reference] == k
        if sel.any():
            X[sel] = surface_points(gt, i, ref_uv[sel])
    movable = tracks.reference != np.arange(len(tracks.image))
    for k, i in enumerate(ids):
        sel = np.flatnonzero((tracks.image == k) & movable)
        if not len(sel):
            continue
        uv, seen = visible_projections(gt, i, X[sel])
        angle = rng.uniform(0, 2 * np.pi, len(sel))
        kp = tracks.keypoint[sel]
        truth[i][kp] = uv
        kps[i][kp] = uv + JITTER * np.stack([np.cos(angle), np.sin(angle)], 1)
        scored[i][kp] = seen
    return Matches(matches.pairs, matches.index, kps), truth, scored


def errors(kps: dict[int, np.ndarray], truth: dict[int, np.ndarray], scored: dict[int, np.ndarray]) -> np.ndarray:
    return np.concatenate([np.linalg.norm(kps[i][scored[i]] - truth[i][scored[i]], axis=1) for i in kps])


def test_tracks_hold_each_image_once(bundled):
    _, ids, _, matches, _ = bundled
    tracks, edges = build_tracks(matches, ids)
    key = tracks.track * len(ids) + tracks.image
    assert len(np.unique(key)) == len(key)  # no image twice in a track
    assert (tracks.track[edges[:, 0]] == tracks.track[edges[:, 1]]).all()
    assert (tracks.track[tracks.reference] == tracks.track).all()
    sizes = np.bincount(tracks.track)
    print(f"{tracks.num_tracks} tracks, {len(key)} keypoints, sizes median {np.median(sizes):.0f} max {sizes.max()}")
    assert sizes.min() >= 2


def test_a_component_with_an_image_twice_is_split_strongest_pairs_first():
    """Keypoints 0 and 1 of the first image are joined through the two others; the weakest pair's
    match is the one left out, and no track holds an image twice."""
    kps = {i: np.zeros((4, 2)) for i in (1, 2, 3)}
    pairs = [(1, 2), (2, 3), (1, 3)]
    index = [np.array([[0, 0], [2, 2], [3, 3]]), np.array([[0, 0], [2, 2]]), np.array([[1, 0]])]  # 3, 2, 1 inliers
    tracks, edges = build_tracks(Matches(pairs, index, kps), [1, 2, 3])
    nodes = list(zip(tracks.image.tolist(), tracks.keypoint.tolist()))
    assert (0, 1) not in nodes and tracks.num_tracks == 3  # the weak match's keypoint is cut off
    first = {n for n, t in zip(nodes, tracks.track) if t == tracks.track[nodes.index((0, 0))]}
    assert first == {(0, 0), (1, 0), (2, 0)}
    assert len(edges) == 5  # all but the weak match


@pytest.mark.parametrize("descriptor", ["ncc", "orientations"])
def test_jittered_keypoints_come_back(bundled, descriptor: str):
    gt, ids, images, matches, shapes = bundled
    noisy, truth, scored = jittered(gt, ids, matches, np.random.default_rng(0))
    before = errors(noisy.keypoints, truth, scored)
    conf = KeypointConfig(descriptor=descriptor)
    adjusted, stats, _ = adjust_keypoints(noisy, shapes, images, ids, conf, show_progress=False)
    after = errors(adjusted, truth, scored)
    print(f"{descriptor}: {len(after)} scored keypoints, error median {np.median(before):.3f} -> {np.median(after):.3f}"
          f" px, 90th percentile {np.percentile(after, 90):.3f}; {stats}")
    assert np.median(after) < JITTER / 3


def test_a_later_adjustment_reuses_what_an_earlier_one_found(bundled):
    """KA on all pairs, seeded with KA on nine tenths of them (the refit on all pairs), finds what
    KA on all pairs alone finds: the nodes that kept their reference are taken over, the others solved."""
    _, ids, images, matches, shapes = bundled
    conf = KeypointConfig()
    fewer = Matches([p for k, p in enumerate(matches.pairs) if k % 10],
                    [m for k, m in enumerate(matches.index) if k % 10], matches.keypoints)
    _, first, solved = adjust_keypoints(fewer, shapes, images, ids, conf, show_progress=False)
    alone, stats, _ = adjust_keypoints(matches, shapes, images, ids, conf, show_progress=False)
    seeded, reused, _ = adjust_keypoints(matches, shapes, images, ids, conf, show_progress=False, known=solved)
    print(first, stats, reused)
    assert stats["keypoints_reused"] == 0 and 0.3 * stats["keypoints_in_tracks"] < reused["keypoints_reused"]
    assert reused["keypoints_reused"] < stats["keypoints_in_tracks"]  # some nodes got a new reference
    assert reused["keypoints_moved"] == stats["keypoints_moved"]
    assert max(np.abs(seeded[i] - alone[i]).max() for i in alone) < 1e-4


def test_plain_images_move_nothing(bundled):
    """Images with no texture left (the bundled ones at 2 % contrast): no keypoint moves, so nothing
    gets worse."""
    gt, ids, images, matches, shapes = bundled
    pixels = images.pixels.astype(np.float64)
    plain = ImageStore(np.round(128 + 0.02 * (pixels - pixels.mean())).astype(np.uint8), images.offsets,
                       images.sizes, images.scale)
    noisy, truth, scored = jittered(gt, ids, matches, np.random.default_rng(1))
    adjusted, stats, _ = adjust_keypoints(noisy, shapes, plain, ids, KeypointConfig(), show_progress=False)
    print(stats)
    assert stats["keypoints_moved"] == 0
    assert all(np.array_equal(adjusted[i], noisy.keypoints[i]) for i in ids)


def test_benchmark_quick_mode_and_ka_and_fba_help_the_bundled_scene(tmp_path: Path):
    """benchmarks/keypoints.py --quick runs (so it cannot rot), and on the bundled scene's exact
    ground truth the feature stage with keypoint adjustment ends with a lower rotation error, and
    the featuremetric BA after it lower still."""
    out = tmp_path / "rows.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "keypoints.py"), "--quick", "--work", str(tmp_path),
                    "--json-out", str(out)], check=True, cwd=ROOT / "benchmarks")
    rows = {r["variant"]: r for r in json.loads(out.read_text())}
    print({k: r["rotation_deg"] for k, r in rows.items()})
    assert rows["KA ncc"]["rotation_deg"] < 0.7 * rows["no KA"]["rotation_deg"] < rows["input"]["rotation_deg"]
    assert rows["KA ncc"]["ka"]["keypoints_moved"] > 0.5 * rows["KA ncc"]["ka"]["keypoints_in_tracks"]
    fba = rows["KA ncc + FBA"]
    assert fba["rotation_deg"] < rows["KA ncc"]["rotation_deg"]
    assert fba["fba"]["observations"] > 0.5 * rows["KA ncc"]["ka"]["keypoints_in_tracks"]


def test_converged_nodes_leave_the_solve_early(monkeypatch: pytest.MonkeyPatch):
    """Pairs of windows of a smooth random texture, the second shifted by a known sub-pixel amount:
    the shifts come back, the same as when every node runs all iterations (no early stop), on well
    under half the node-iterations (the trial steps' descriptors). A node whose step was refused
    keeps its normal equations: fewer Jacobians than node-iterations."""
    conf = KeypointConfig(affine=False)
    side, n = 2 * keypoints.crop_radius(conf) + 1, 400
    rng = np.random.default_rng(0)
    shifts = rng.uniform(-1.5, 1.5, (n // 2, 2))
    windows = np.empty((n, side, side), np.uint8)
    for k, (dx, dy) in enumerate(shifts):
        texture = cv2.GaussianBlur(rng.uniform(0, 255, (side, side)), (0, 0), 1.5)
        texture = 128 + 3 * (texture - texture.mean())
        windows[2 * k] = np.clip(texture, 0, 255).round()
        moved = cv2.warpAffine(texture, np.float64([[1, 0, dx], [0, 1, dy]]), (side, side), flags=cv2.INTER_CUBIC,
                               borderMode=cv2.BORDER_REFLECT)
        windows[2 * k + 1] = np.clip(moved, 0, 255).round()
    start = torch.full((n, 2), (side - 1) / 2)
    ref = torch.arange(n) // 2 * 2
    movable = ref != torch.arange(n)
    jacobian, raw = keypoints.Describer.with_jacobian, keypoints.Describer.raw

    def solve_counted() -> tuple[torch.Tensor, int, int]:
        jacobians, trials = [], []

        def counted_jacobian(self: keypoints.Describer, theta: torch.Tensor, h: float = 0.25):
            jacobians.append(len(theta))
            return jacobian(self, theta, h)

        def counted_raw(self: keypoints.Describer, theta: torch.Tensor):
            trials.append(len(theta))
            return raw(self, theta)

        monkeypatch.setattr(keypoints.Describer, "with_jacobian", counted_jacobian)
        monkeypatch.setattr(keypoints.Describer, "raw", counted_raw)
        delta, ok = keypoints.solve(keypoints.Describer(windows, conf), start, ref, movable, conf)
        assert ok[movable].float().mean() > 0.95
        return delta, sum(trials[2:]), sum(jacobians)  # the first two: the start's cost and the targets

    early, work, jacobians = solve_counted()
    monkeypatch.setattr(keypoints, "STEP_TOL", 0.0)
    full, work_full, _ = solve_counted()
    error = (early[1::2].double() - torch.from_numpy(shifts)).norm(dim=1)
    print(f"shift error median {error.median():.4f} px; node-iterations {work} of {work_full}, {jacobians} Jacobians;"
          f" max difference {(early - full).norm(dim=1).max():.5f} px")
    assert error.median() < 0.05
    assert (early - full).norm(dim=1).max() < 0.01
    assert work < 0.5 * work_full
    assert jacobians < work
