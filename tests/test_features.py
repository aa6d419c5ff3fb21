"""The feature stage: denser SIFT on a private copy, then a BA that frees the intrinsics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from colporf.colmap_io import private_database_copy, read_matches
from colporf.config import FeatureConfig
from colporf.features import bundle_adjust, densify
from colporf.writer import triangulate
from conftest import BUNDLED, tree_hashes

TRUE_PP = np.array([161.5, 119.0])  # examples/make_scene.py; SfM left it at the centre (160, 120)


def test_densify_keeps_images_and_cameras_and_adds_matches(tmp_path: Path):
    before = tree_hashes(BUNDLED)
    rec = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    db = private_database_copy(BUNDLED / "database.db", tmp_path)
    dense = densify(db, BUNDLED / "images", rec, FeatureConfig(), tmp_path, tmp_path / "log")
    src, dst = pycolmap.Database.open(str(db)), pycolmap.Database.open(str(dense))
    try:
        assert {(i.image_id, i.name, i.camera_id) for i in src.read_all_images()} == \
               {(i.image_id, i.name, i.camera_id) for i in dst.read_all_images()}
        assert [c.params.tolist() for c in src.read_all_cameras()] == [c.params.tolist() for c in dst.read_all_cameras()]
        print(f"keypoints {src.num_keypoints()} -> {dst.num_keypoints()}")
        assert dst.num_keypoints() > src.num_keypoints()
    finally:
        src.close()
        dst.close()
    n_src = sum(len(p.xy1) for p in read_matches(db, rec))
    n_dst = sum(len(p.xy1) for p in read_matches(dense, rec))
    print(f"verified inlier matches: {n_src} -> {n_dst}")
    assert n_dst > n_src
    assert tree_hashes(BUNDLED) == before


def test_bundle_adjustment_finds_the_principal_point_and_keeps_the_frame(tmp_path: Path):
    rec = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    db = private_database_copy(BUNDLED / "database.db", tmp_path)
    tri = triangulate(rec, db, BUNDLED / "images", tmp_path / "tri", tmp_path / "log")
    out = bundle_adjust(tri, "focal-pp", 1, tmp_path / "log")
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
    fixed = bundle_adjust(tri, "none", 1, tmp_path / "log")
    assert fixed.cameras[1].params.tolist() == cam_in.params.tolist()
