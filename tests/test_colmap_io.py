"""COLMAP IO: pycolmap round trips, the pixel convention, the first-order camera model."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch

from colporf.colmap.colmap_io import Unprojector, read_matches, read_model
from colporf.colmap.workspace import build_workspace
from colporf.geometry import undistorted_normalised
from conftest import BUNDLED


def camera_table(rec: pycolmap.Reconstruction) -> dict:
    return {i: (c.model_name, c.width, c.height, tuple(c.params)) for i, c in rec.cameras.items()}


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_round_trip_keeps_cameras_ids_names_poses(tmp_path: Path, fmt: str):
    rec = read_model(BUNDLED / "sparse" / "0")
    (rec.write_binary if fmt == "bin" else rec.write_text)(str(tmp_path))
    back = read_model(tmp_path)
    assert camera_table(rec) == camera_table(back)
    assert {i: im.name for i, im in rec.images.items()} == {i: im.name for i, im in back.images.items()}
    for i, im in rec.images.items():
        a, b = im.cam_from_world().matrix(), back.images[i].cam_from_world().matrix()
        assert np.abs(a - b).max() < 1e-12


def test_pixel_centres_follow_colmap_convention():
    cam = pycolmap.Camera(model="PINHOLE", width=4, height=3, params=[100.0, 100.0, 2.0, 1.5])
    # the centre of pixel (col 1, row 1) is COLMAP image point (1.5, 1.5)
    u = Unprojector([cam], 0)(np.zeros(1, int), np.array([[1.5, 1.5]]))
    assert np.allclose(u.x0, [[-0.005, 0.0]]) and u.valid.all()


def test_first_order_model_tracks_refined_distorted_camera():
    cam = pycolmap.Camera(model="OPENCV", width=320, height=240,
                          params=[300, 305, 165, 118, -0.1, 0.02, 0.001, -0.002])
    uv = np.random.default_rng(0).uniform([0, 0], [320, 240], size=(2000, 2))
    table = Unprojector([cam], 4)(np.zeros(len(uv), int), uv)
    assert table.valid.all()
    moved = pycolmap.Camera(cam.todict())
    params = np.array(cam.params)
    params[:5] += [1.5, -1.0, 2.0, -2.5, 0.002]
    moved.params = params
    exact = moved.cam_from_img(uv)
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a))  # noqa: E731
    dk = t(params[4:] - np.array(cam.params)[4:])
    approx = undistorted_normalised(t(table.x0), t(table.Gy), t(table.Gk), t(uv), t(params[:2]), t(params[2:4]),
                                    t(np.array(cam.params[:2])), t(np.array(cam.params[2:4])), dk).numpy()
    assert np.abs(approx - exact).max() * 300 < 0.05  # pixels
    none = Unprojector([cam], 0)(np.zeros(len(uv), int), uv)
    assert np.abs(none.x0 - cam.cam_from_img(uv)).max() < 1e-12


def test_matches_are_read_from_a_private_workspace(tmp_path: Path):
    src = tmp_path / "project"
    src.mkdir()
    shutil.copyfile(BUNDLED / "database.db", src / "database.db")  # a WAL-mode database, as COLMAP 4 writes
    rec = read_model(BUNDLED / "sparse" / "0")
    ws = build_workspace(rec, BUNDLED / "images", src / "database.db", tmp_path / "work")
    m = read_matches(ws.database, sorted(ws.names))
    assert [p.name for p in src.iterdir()] == ["database.db"]  # no -wal/-shm appeared beside the original
    assert len(m.pairs) > 50
    (id1, id2), idx = m.pairs[0], m.index[0]
    xy1, xy2 = m.keypoints[id1][idx[:, 0]], m.keypoints[id2][idx[:, 1]]
    # verified matches agree with the model's geometry: small Sampson error under the SfM poses
    i1, i2 = rec.images[id1], rec.images[id2]
    rel = i2.cam_from_world() * i1.cam_from_world().inverse()
    E = pycolmap.essential_matrix_from_pose(rel)
    cam = rec.cameras[i1.camera_id]
    x1, x2 = cam.cam_from_img(xy1), cam.cam_from_img(xy2)
    err = np.sqrt(np.array(pycolmap.compute_squared_sampson_error(x1, x2, E))) * cam.mean_focal_length()
    assert np.median(err) < 1.0


def test_non_invertible_distortion_marks_pixels_invalid_instead_of_failing():
    # the tank capture's camera 96: k2 = -3.09 folds the image over near its corners
    cam = pycolmap.Camera(model="OPENCV", width=640, height=480,
                          params=[648.9, 589.9, 320, 240, 0.43, -3.09, 0.073, 0.105])
    uv = np.array([[320.0, 240.0], [1.0, 1.0], [639.0, 479.0], [330.0, 250.0]])
    u = Unprojector([cam], 4)(np.zeros(len(uv), int), uv)
    assert u.valid.tolist()[0] and u.valid.tolist()[3]
    assert not u.valid.all()
    assert np.isfinite(u.x0).all() and np.isfinite(u.Gy).all() and np.isfinite(u.Gk).all()


def test_png_writing_survives_pycolmap():
    """pycolmap's bundled zlib-ng must not hijack the system zlib (heap corruption on PNG writes)."""
    code = ("import colporf, pycolmap, zlib, numpy as np, cv2; "
            "assert len(zlib.compress(b'x' * 100000)) < 1000; "
            "cv2.imencode('.png', np.zeros((64, 64, 3), np.uint8))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


@pytest.mark.parametrize("model,params", [
    ("RADIAL", [300, 165, 118, -0.12, 0.03]),
    ("OPENCV", [300, 305, 165, 118, -0.1, 0.02, 0.001, -0.002]),
    ("FULL_OPENCV", [300, 305, 165, 118, -0.1, 0.02, 0.001, -0.002, 0.001, 0.0, 0.0, 0.0]),
    ("OPENCV_FISHEYE", [300, 305, 165, 118, 0.05, -0.01, 0.002, 0.0]),
])
def test_every_distorted_model_unprojects_and_follows_refinement(model: str, params: list[float]):
    cam = pycolmap.Camera(model=model, width=320, height=240, params=params)
    uv = np.random.default_rng(1).uniform([0, 0], [320, 240], size=(1000, 2))
    k = len(cam.extra_params_idxs())
    table = Unprojector([cam], k)(np.zeros(len(uv), int), uv)
    assert table.valid.all()
    assert np.abs(table.x0 - cam.cam_from_img(uv)).max() < 1e-12
    moved = pycolmap.Camera(cam.todict())
    p = np.array(cam.params)
    f_idx, c_idx, e_idx = (list(i) for i in (cam.focal_length_idxs(), cam.principal_point_idxs(),
                                             cam.extra_params_idxs()))
    p[f_idx] *= 1.005
    p[c_idx] += [1.0, -0.8]
    p[e_idx[0]] += 0.002
    moved.params = p
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    f0, f1 = (np.array([c.focal_length_x, c.focal_length_y]) for c in (cam, moved))
    c0, c1 = (np.array([c.principal_point_x, c.principal_point_y]) for c in (cam, moved))
    approx = undistorted_normalised(t(table.x0), t(table.Gy), t(table.Gk), t(uv), t(f1), t(c1), t(f0), t(c0),
                                    t(p[e_idx] - np.array(cam.params)[e_idx])).numpy()
    assert np.abs(approx - moved.cam_from_img(uv)).max() * 300 < 0.05  # pixels
