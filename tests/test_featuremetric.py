"""Featuremetric BA on exact ground truth: the bundled scene's true poses, its SIFT keypoints
triangulated with them, every pose then turned by a known angle."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colporf.colmap.cameras import CameraGroup
from colporf.colmap.colmap_io import ImageStore, load_images
from colporf.colmap.workspace import build_workspace, registered_ids
from colporf.colmap.writer import triangulate
from colporf.config import FeaturemetricConfig, KeypointConfig, RefineConfig
from colporf.evaluate import evaluate, perturb
from colporf.features.evidence import evidence
from colporf.features.featuremetric import featuremetric_ba, intrinsics_blocks
from colporf.features.sift_ba import FeatureResult, _solve
from colporf.refine import FEATUREMETRIC, featuremetric_stage
from conftest import BUNDLED

TURN = 0.1  # deg: every pose is turned this far about its centre (random axes)


@pytest.fixture(scope="module")
def turned(tmp_path_factory: pytest.TempPathFactory):
    """The workspace, its images and the SIFT tracks triangulated with the true poses, then turned."""
    tmp = tmp_path_factory.mktemp("fba")
    gt = pycolmap.Reconstruction(str(BUNDLED / "gt"))
    ws = build_workspace(gt, BUNDLED / "images", BUNDLED / "database.db", tmp / "ws")
    ids = registered_ids(ws.rec)
    images = load_images(ws.rec, ids, ws.images, 1600, show_progress=False)
    tri = triangulate(ws.rec, ws.database, ws.images, tmp / "triangulation", tmp / "colmap.log")
    return ws, ids, images, perturb(tri, TURN, 0.0, seed=0)


def rotation_error(rec: pycolmap.Reconstruction, ws) -> float:
    return evaluate(rec, ws.rec)["rotation_deg"]["mean"]


def test_featuremetric_ba_beats_the_geometric_ba_on_sift_keypoints(turned):
    """The geometric BA fits the SIFT keypoints' noise; the featuremetric one, where the images
    agree, does not: on the same tracks and start it must end well below the geometric BA."""
    ws, ids, images, start = turned
    geometric = pycolmap.Reconstruction(start)
    _solve(geometric, "none", set(), 2, set())  # poses and points, the true intrinsics fixed
    out, stats = featuremetric_ba(start, ws.database, images, ids, KeypointConfig(), FeaturemetricConfig(),
                                  show_progress=False)
    errors = {k: rotation_error(r, ws) for k, r in (("start", start), ("geometric", geometric), ("fba", out))}
    print(errors, stats)
    assert errors["start"] == pytest.approx(TURN, rel=1e-6)
    assert errors["fba"] < 0.6 * errors["geometric"] < 0.6 * TURN
    assert stats["observations"] > 0.9 * sum(p.track.length() for p in start.points3D.values())
    assert stats["cost_per_observation_after"] < 0.5 * stats["cost_per_observation_before"]
    assert all(np.allclose(out.cameras[c].params, start.cameras[c].params) for c in start.cameras)


def test_the_intrinsics_a_group_frees_are_all_that_moves_of_its_camera(turned):
    """With ``featuremetric.intrinsics`` the group's freed parameters (here focal length and principal
    point of the true camera) move with the poses, the rest of the camera stays, and the poses still
    end well below the turn."""
    ws, ids, images, start = turned
    cam_id = next(iter(start.cameras))
    group = CameraGroup([cam_id], ids, start.cameras[cam_id], free="focal-pp")
    blocks = intrinsics_blocks(start, [group], FeaturemetricConfig(intrinsics=True))
    assert intrinsics_blocks(start, [group], FeaturemetricConfig()) == []
    out, stats = featuremetric_ba(start, ws.database, images, ids, KeypointConfig(), FeaturemetricConfig(),
                                  show_progress=False, blocks=blocks)
    before, after = start.cameras[cam_id].params, out.cameras[cam_id].params
    freed = blocks[0][1]
    print(blocks, before, after, rotation_error(out, ws))
    assert stats["intrinsics_refined"] == [cam_id]
    assert not np.allclose(after[freed], before[freed], rtol=0, atol=1e-9)
    assert np.allclose(np.delete(after, freed), np.delete(before, freed))
    assert np.allclose(after[freed], ws.rec.cameras[cam_id].params[freed], rtol=2e-3, atol=0.5)
    assert rotation_error(out, ws) < 0.3 * TURN  # 0.0196 deg: freeing true intrinsics costs some accuracy


def test_plain_images_leave_the_poses_as_they_are(turned):
    """Images with no texture left (2 % contrast): no observation is usable, nothing moves."""
    ws, ids, images, start = turned
    pixels = images.pixels.astype(np.float64)
    plain = ImageStore(np.round(128 + 0.02 * (pixels - pixels.mean())).astype(np.uint8), images.offsets,
                       images.sizes, images.scale)
    out, stats = featuremetric_ba(start, ws.database, plain, ids, KeypointConfig(), FeaturemetricConfig(),
                                  show_progress=False)
    assert stats["observations"] == 0 and stats["steps_accepted"] == 0
    for i in ids:
        assert np.allclose(out.images[i].cam_from_world().matrix(), start.images[i].cam_from_world().matrix())


def test_the_held_out_pairs_keep_the_featuremetric_ba_where_it_helps(tmp_path: Path):
    """In refine, the featuremetric BA of the turned poses is kept (the held-out pairs' matches,
    which it never saw, agree better with it) and its figures go into the stage record; on images
    with no texture left nothing moves, so nothing is kept."""
    gt = pycolmap.Reconstruction(str(BUNDLED / "gt"))
    ws = build_workspace(gt, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws", holdout=0.1)
    ids = registered_ids(ws.rec)
    images = load_images(ws.rec, ids, ws.images, 1600, show_progress=False)
    log = tmp_path / "colmap.log"
    start = perturb(triangulate(ws.rec, ws.database, ws.images, tmp_path / "triangulation", log), TURN, 0.0, seed=0)
    feat, conf, ev_in = FeatureResult(start, ws.database, []), RefineConfig(), evidence(ws.rec, ws, log)
    pixels = images.pixels.astype(np.float64)
    plain = ImageStore(np.round(128 + 0.02 * (pixels - pixels.mean())).astype(np.uint8), images.offsets,
                       images.sizes, images.scale)
    for store, expect in ((images, True), (plain, False)):
        stages: dict = {}
        out, rec, _ = featuremetric_stage(ws, conf, feat, evidence(start, ws, log), ev_in, stages, log, False, store,
                                          ids)
        entry = stages[FEATUREMETRIC]
        print(entry["heldout"], rotation_error(rec, ws))
        assert entry["kept"] is expect and entry["decided_by"] == "heldout"
        assert (out.rec is rec) and (rec is not start) is expect
        if expect:
            held = entry["heldout"]["sampson_px"]
            assert held["with"] < held["without"]
            assert rotation_error(rec, ws) < 0.3 * TURN
