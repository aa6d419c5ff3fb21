"""The feature stage: denser SIFT on the private workspace, then a BA that frees the intrinsics."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colporf import ColporfError
from colporf.colmap.cameras import physical_groups, set_freedom
from colporf.colmap.colmap_io import read_matches, read_model
from colporf.colmap.workspace import build_workspace, registered_ids
from colporf.colmap.writer import triangulate
from colporf.config import FeatureConfig
from colporf.evaluate import perturb
from colporf.features import sift_ba
from colporf.features.sift_ba import (MIN_MATCH_FEATURES, MIN_SIFT_SIZE, adjust, bundle_adjust, dense_database, densify,
                                      match_features, sift_image_size)
from conftest import BUNDLED, tree_hashes

TRUE_PP = np.array([161.5, 119.0])  # examples/make_scene.py; SfM left it at the centre (160, 120)


def test_densify_keeps_images_and_cameras_and_adds_matches(tmp_path: Path):
    before = tree_hashes(BUNDLED)
    rec = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws")
    dense = densify(ws, FeatureConfig(), tmp_path / "dense.db", tmp_path / "log", show_progress=False)
    src, dst = pycolmap.Database.open(str(ws.database)), pycolmap.Database.open(str(dense))
    try:
        assert {(i.image_id, i.name, i.camera_id) for i in src.read_all_images()} == \
               {(i.image_id, i.name, i.camera_id) for i in dst.read_all_images()}
        assert [c.params.tolist() for c in src.read_all_cameras()] == [c.params.tolist() for c in dst.read_all_cameras()]
        print(f"keypoints {src.num_keypoints()} -> {dst.num_keypoints()}")
        assert dst.num_keypoints() > src.num_keypoints()
    finally:
        src.close()
        dst.close()
    ids = sorted(ws.names)
    n_src = sum(len(m) for m in read_matches(ws.database, ids).index)
    n_dst = sum(len(m) for m in read_matches(dense, ids).index)
    print(f"verified inlier matches: {n_src} -> {n_dst}")
    assert n_dst > n_src
    assert tree_hashes(BUNDLED) == before


def test_sift_runs_at_the_largest_size_within_the_pixel_budget():
    conf = FeatureConfig()
    assert sift_image_size([(1600, 1200)] * 49, conf) == conf.max_image_size  # DTU: within the budget
    photos = [(4000, 3000)] * 48 + [(3000, 4000)] * 48  # 96 photos of 12 MP, both orientations
    side = sift_image_size(photos, conf)
    assert side == math.floor(math.sqrt(conf.sift_pixels / (96 * 0.75)))  # 12 MP * (side / 4000)^2 each
    assert sift_image_size([(4000, 3000)] * 100000, conf) == MIN_SIFT_SIZE  # the floor, not coarser


def test_matching_features_shrink_with_the_pairs_within_both_budgets():
    conf = FeatureConfig()
    assert match_features(994, conf) == int(math.sqrt(1e11 / 994))  # tank: the squared budget, as before
    assert match_features(1400, conf) == int(math.sqrt(1e11 / 1400))  # both budgets meet at 1440 pairs
    assert match_features(4500, conf) == int(1.2e7 / 4500)  # a video matched exhaustively: the work budget
    assert match_features(50_000, conf) == MIN_MATCH_FEATURES  # never below the floor ...
    assert match_features(10**6, conf) == int(math.sqrt(1e11 / 1e6))  # ... unless the squared budget says so
    assert match_features(0, conf) == conf.max_features


def test_bundle_adjustment_rounds_stop_where_the_time_budget_says(tmp_path: Path):
    """Poses 3 deg off: the first triangulation keeps few tracks, the first round recovers most, so
    a second runs, unless ``may_continue`` (the run's clock) refuses it."""
    rec = perturb(read_model(BUNDLED / "sparse" / "0"), 3.0, 0.03, 0)
    ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws", holdout=0.1)
    asked: list[float] = []
    free = adjust(ws, ws.database, "all", FeatureConfig(), tmp_path / "log", False)
    stopped = adjust(ws, ws.database, "all", FeatureConfig(), tmp_path / "log", False,
                     may_continue=lambda seconds: asked.append(seconds) or False)
    assert len(free.log) > 2 and free.log[1]["observations"] > 2 * free.log[0]["observations"]
    assert [r["round"] for r in stopped.log] == [0, 1] and stopped.log[1]["stopped_by"] == "time budget"
    assert asked == [pytest.approx(stopped.log[1]["seconds"] - stopped.log[0]["seconds"])]
    assert stopped.rec.num_points3D() > 0 and "stopped_by" not in free.log[-1]


def test_the_pixel_budget_reaches_the_extraction(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    rec = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws")
    monkeypatch.setattr(sift_ba, "MIN_SIFT_SIZE", 16)
    n_kp = []
    for pixels in (1e9, len(ws.names) * 160 * 120):  # full size (320 x 240), then half
        dense = densify(ws, FeatureConfig(sift_pixels=pixels), tmp_path / f"dense{pixels:g}.db", tmp_path / "log",
                        show_progress=False)
        db = pycolmap.Database.open(str(dense))
        try:
            kp = np.concatenate([db.read_keypoints(i)[:, :2] for i in ws.names])
        finally:
            db.close()
        n_kp.append(len(kp))
        assert kp.max(0)[0] < 320 and kp.max(0)[1] < 240  # full-resolution coordinates either way
    print(f"keypoints at 320 px {n_kp[0]}, at 160 px {n_kp[1]}")
    assert n_kp[1] < 0.6 * n_kp[0]


def test_the_peak_threshold_is_raised_until_the_features_fit_the_cap():
    """Past the cap COLMAP drops the finest octaves; the threshold search keeps the count below it
    instead: the base where it fits (one extraction), else the lowest threshold found within
    ``PEAK_FILL`` of the cap, in at most ``PEAK_STEPS`` more extractions."""
    calls: list[float] = []

    def dtu_like(t: float) -> float:  # DTU 1600x1200: 30.2k features at 0.002, 23.0k at 0.004, 8.9k at 0.0067
        calls.append(t)
        return float(np.interp(np.log(t), np.log([0.002, 0.004, 0.0067, 0.05]), [30223, 22991, 8911, 100]))

    assert sift_ba.peak_threshold(dtu_like, 0.002, 40000) == 0.002 and len(calls) == 1
    calls.clear()
    t = sift_ba.peak_threshold(dtu_like, 0.002, 11952)
    target = sift_ba.PEAK_FILL * 11952
    print(f"threshold {t:.5f}: {dtu_like(t):.0f} features, {len(calls) - 1} extractions")
    assert 0.85 * target <= dtu_like(t) <= target and len(calls) - 1 <= 1 + sift_ba.PEAK_STEPS
    calls.clear()

    def slow(t: float) -> float:  # a synthetic capture: 3.9k features at 0.002, 2.6k at 0.014, 350 at 0.05
        calls.append(t)
        return float(np.interp(np.log(t), np.log([0.002, 0.014, 0.05]), [3870, 2621, 353]))

    t = sift_ba.peak_threshold(slow, 0.002, 2666)  # never reaches 80 % of the cap in its steps:
    assert t == max(calls) and slow(t) > sift_ba.PEAK_FILL * 2666  # the highest tried, not the bound


def test_bundle_adjustment_finds_the_principal_point_and_keeps_the_frame(tmp_path: Path):
    rec = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws")
    tri = triangulate(ws.rec, ws.database, ws.images, tmp_path / "tri", tmp_path / "log")
    groups = physical_groups(tri, registered_ids(tri), {})
    obs = {i: im.num_points3D for i, im in tri.images.items()}
    set_freedom(groups, obs, "focal-pp", 3, 300, 3000)
    assert [g.free for g in groups] == ["focal-pp"]
    out = bundle_adjust(tri, groups, 1, tmp_path / "log")
    cam_in, cam_out = rec.cameras[1], out.cameras[1]
    err_in, err_out = (np.abs([c.principal_point_x - TRUE_PP[0], c.principal_point_y - TRUE_PP[1]]).max()
                       for c in (cam_in, cam_out))
    print(f"principal point error {err_in:.3f} -> {err_out:.3f} px")
    assert err_out < 0.5 * err_in
    assert cam_out.params[3] == cam_in.params[3]  # focal-pp: distortion stays
    ids = sorted(rec.images)
    c_in = np.stack([rec.images[i].projection_center() for i in ids])
    c_out = np.stack([out.images[i].projection_center() for i in ids])
    spread = np.linalg.norm(c_in - c_in.mean(0), axis=1).mean()
    assert np.linalg.norm(c_out - c_in, axis=1).max() < 0.01 * spread  # still the input's frame and scale
    groups = physical_groups(tri, registered_ids(tri), {})
    set_freedom(groups, obs, "none", 3, 300, 3000)
    fixed = bundle_adjust(tri, groups, 1, tmp_path / "log")
    assert fixed.cameras[1].params.tolist() == cam_in.params.tolist()


def test_an_interrupted_dense_database_is_cleaned_of_half_writes(tmp_path: Path):
    """What a stop between COLMAP's two writes leaves: keypoints without descriptors, matches
    without a verified geometry. Both go, so extraction and matching redo exactly those."""
    rec = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws")
    dense = tmp_path / "dense.db"
    shutil.copyfile(ws.database, dense)  # keypoints (no descriptors) and verified geometries
    (a, b), rest = ws.pairs[0], ws.pairs[1:]
    db = pycolmap.Database.open(str(dense))
    geom = db.read_two_view_geometry(a, b)
    db.delete_two_view_geometry(a, b)
    db.write_matches(a, b, np.asarray(geom.inlier_matches, dtype=np.uint32))
    sift = np.zeros((db.num_keypoints_for_image(a), 128), np.uint8)
    db.write_descriptors(a, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, sift))
    db.close()
    db = dense_database(ws, dense)
    try:
        assert db.exists_keypoints(a) and db.exists_descriptors(a)  # complete: kept
        assert not any(db.exists_keypoints(i) for i in ws.names if i != a)  # keypoints without descriptors: gone
        assert not db.exists_matches(a, b) and not db.exists_two_view_geometry(a, b)
        assert all(db.exists_two_view_geometry(i, j) for i, j in rest)
    finally:
        db.close()


def test_a_non_finite_bundle_adjustment_stops_the_stage(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A NaN pose out of the bundle adjustment is one error line, never the joint stage's start."""
    rec = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws")

    def nan_pose(tri: pycolmap.Reconstruction, *args) -> pycolmap.Reconstruction:
        out = pycolmap.Reconstruction(tri)
        image = out.images[registered_ids(out)[0]]
        out.frames[image.frame_id].set_cam_from_world(image.camera_id, pycolmap.Rigid3d(
            pycolmap.Rotation3d(), np.array([np.nan, 0.0, 0.0])))
        return out

    monkeypatch.setattr(sift_ba, "bundle_adjust", nan_pose)
    with pytest.raises(ColporfError, match="the feature stage produced non-finite values"):
        sift_ba.adjust(ws, ws.database, "all", FeatureConfig(), tmp_path / "log", show_progress=False)
