"""Regenerate the bundled synthetic test scene in ``examples/scene/``.

Renders a textured Lambertian scene (sphere, rotated box, cylinder on a
ground disk, inside a textured background sphere) with pure-numpy ray
casting, writes the exact poses as a COLMAP model (``gt/``) and runs a real
COLMAP SfM with pycolmap (``database.db``, ``sparse/0``).  Deterministic.

Usage:  python examples/make_scene.py
"""
from __future__ import annotations

import multiprocessing
import shutil
import sqlite3
import tempfile
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pycolmap

SEED = 0
THREADS = 1  # COLMAP threads; >1 is faster but makes the SfM non-deterministic
W, H, S = 320, 240, 3  # image size, supersampling factor per axis
FX = FY = 300.0
CX, CY = W / 2 + 1.5, H / 2 - 1.0  # pp off centre (COLMAP px convention)
K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]])
LIGHT = np.array([0.45, -0.3, 0.84]) / np.linalg.norm([0.45, -0.3, 0.84])
BG_RADIUS, BG_SCALE = 8.0, 0.35  # background sphere radius, texture scale on it
AMBIENT = 0.45
OBJ_K = (10.0, 160.0)  # object texture wave-number range [rad/unit]
EPS = 1e-6
OUT = Path(__file__).resolve().parent / "scene"


def rot_z(a: float) -> np.ndarray:
    """Rotation matrix about the z axis by ``a`` radians."""
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


BOX_ROT = rot_z(0.5)
Hit = tuple[np.ndarray, np.ndarray]  # (t [N], normal [N,3]); t = inf on miss


def _pick(t: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return np.where(valid & (t > EPS), t, np.inf)


def _nz(x: np.ndarray) -> np.ndarray:
    return np.where(np.abs(x) < 1e-12, 1e-12, x)


def hit_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float, far: bool = False) -> Hit:
    """Ray/sphere; ``far`` picks the exit point (rays from inside)."""
    oc, b = o - c, np.einsum("ij,ij->i", o - c, d)
    disc = b * b - (np.einsum("ij,ij->i", oc, oc) - r * r)
    s = np.sqrt(np.maximum(disc, 0))
    t0, t1 = _pick(-b - s, disc >= 0), _pick(-b + s, disc >= 0)
    t = t1 if far else np.where(np.isfinite(t0), t0, t1)
    p = o + np.where(np.isfinite(t), t, 0)[:, None] * d
    return t, (p - c) / r


def hit_box(o: np.ndarray, d: np.ndarray, c: np.ndarray, half: np.ndarray) -> Hit:
    """Ray / box rotated by BOX_ROT about its centre (slab method)."""
    ol, dl = (o - c) @ BOX_ROT, _nz(d @ BOX_ROT)  # world -> box frame
    ta, tb = (-half - ol) / dl, (half - ol) / dl
    tn, tf = np.minimum(ta, tb), np.maximum(ta, tb)
    tmin, tmax, ax, i = tn.max(1), tf.min(1), tn.argmax(1), np.arange(len(d))
    nl = np.zeros_like(d)
    nl[i, ax] = -np.sign(dl[i, ax])
    return _pick(tmin, tmax >= np.maximum(tmin, EPS)), nl @ BOX_ROT.T


def hit_cylinder(o: np.ndarray, d: np.ndarray, cxy: np.ndarray, r: float, h: float) -> Hit:
    """Ray / vertical cylinder standing on z=0 with a top cap (h=0: a ground disk)."""
    ox, oy = o[:, 0] - cxy[0], o[:, 1] - cxy[1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2 + 1e-12
    b = ox * d[:, 0] + oy * d[:, 1]
    disc = b * b - a * (ox**2 + oy**2 - r * r)
    ts = (-b - np.sqrt(np.maximum(disc, 0))) / a
    zs = o[:, 2] + ts * d[:, 2]
    ts = _pick(ts, (disc >= 0) & (zs >= 0) & (zs <= h))
    tc = (h - o[:, 2]) / _nz(d[:, 2])
    px, py = ox + tc * d[:, 0], oy + tc * d[:, 1]
    tc = _pick(tc, (px**2 + py**2 <= r * r) & (d[:, 2] < 0))
    p = o + np.where(np.isfinite(ts), ts, 0)[:, None] * d
    ns = np.stack([p[:, 0] - cxy[0], p[:, 1] - cxy[1], np.zeros(len(d))], 1) / r
    cap = tc < ts
    return np.where(cap, tc, ts), np.where(cap[:, None], [0, 0, 1.0], ns)


def trace(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest object hit: (t, normal, object index); index -1 = miss."""
    hits = [
        hit_cylinder(o, d, np.zeros(2), 1.0, 0.0),  # ground disk
        hit_sphere(o, d, np.array([0.3, -0.25, 0.35]), 0.35),
        hit_box(o, d, np.array([-0.35, 0.15, 0.25]), np.array([0.25, 0.18, 0.25])),
        hit_cylinder(o, d, np.array([0.3, 0.5]), 0.15, 0.6),
    ]
    ts, i = np.stack([h[0] for h in hits]), np.arange(len(d))
    idx = ts.argmin(0)
    n = np.stack([h[1] for h in hits])[idx, i]
    return ts[idx, i], n, np.where(np.isfinite(ts[idx, i]), idx, -1)


class SolidTexture:
    """3D solid texture: multi-frequency sinusoids per channel times a 3D checker."""

    def __init__(self, rng: np.random.Generator, n: int = 24, kmin: float = 8.0, kmax: float = 100.0):
        dirs = rng.normal(size=(3, n, 3))
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        mags = np.exp(rng.uniform(np.log(kmin), np.log(kmax), size=(3, n, 1)))
        self.k = dirs * mags
        self.phase = rng.uniform(0, 2 * np.pi, size=(3, n))

    def __call__(self, p: np.ndarray) -> np.ndarray:
        out = np.zeros((len(p), 3))
        for c in range(3):
            f = np.zeros(len(p))
            for k, ph in zip(self.k[c], self.phase[c]):
                f += np.sin(p @ k + ph)
            out[:, c] = 0.5 + 0.45 * np.tanh(2.0 * f / np.sqrt(len(self.k[c])))
        checker = np.floor(p * 4.0).sum(1) % 2
        return out * (0.75 + 0.25 * checker[:, None])


def render(R: np.ndarray, C: np.ndarray, tex: SolidTexture, bgtex: SolidTexture) -> np.ndarray:
    """Render one uint8 RGB view with S x S supersampling. R = cam_from_world rotation."""
    sub = (np.arange(S) + 0.5) / S
    # COLMAP convention: pixel (col,row) covers [col,col+1) x [row,row+1), centre at +0.5
    uu, vv = np.meshgrid((np.arange(W)[:, None] + sub).ravel(), (np.arange(H)[:, None] + sub).ravel())
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], 1)
    d = (pix @ np.linalg.inv(K).T) @ R  # camera ray -> world (R^T d)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(C, d.shape)
    t, n, idx = trace(o, d)
    obj = idx >= 0
    rgb = np.zeros_like(d)
    # background: unlit textured sphere (exit point of the rays)
    tb, _ = hit_sphere(o[~obj], d[~obj], np.zeros(3), BG_RADIUS, far=True)
    pb = o[~obj] + tb[:, None] * d[~obj]
    rgb[~obj] = 0.9 * bgtex(pb * BG_SCALE)
    # objects: Lambertian with a directional light, ambient and hard shadows
    p, nn = o[obj] + t[obj, None] * d[obj], n[obj]
    tint = np.array([[1.0, 0.95, 0.85], [1.0, 0.7, 0.6], [0.6, 0.8, 1.0], [0.7, 1.0, 0.7]])[idx[obj]]
    lit = np.isinf(trace(p + 1e-4 * nn, np.broadcast_to(LIGHT, p.shape).copy())[0])
    rgb[obj] = tex(p) * tint * (AMBIENT + (1 - AMBIENT) * np.maximum(nn @ LIGHT, 0) * lit)[:, None]
    img = rgb.reshape(H, S, W, S, 3).mean((1, 3))
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def look_at(C: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """cam_from_world rotation, OpenCV axes (x right, y down, z forward), world z up."""
    z = (target - C) / np.linalg.norm(target - C)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    return rot_z(roll) @ np.stack([x, np.cross(z, x), z])


def make_poses(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """24 views on two rings (20 and 40 deg elevation) with small jitter: (R_cw, C)."""
    poses = []
    for ring, elev in enumerate([20.0, 40.0]):
        for i in range(12):
            az = np.deg2rad(30.0 * i + 15.0 * ring + rng.uniform(-4, 4))
            el = np.deg2rad(elev + rng.uniform(-3, 3))
            dist = 3.0 + rng.uniform(-0.15, 0.15)
            C = dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            target = np.array([0, 0, 0.2]) + rng.uniform(-0.05, 0.05, 3)
            poses.append((look_at(C, target, np.deg2rad(rng.uniform(-3, 3))), C))
    return poses


def write_gt(poses: list[tuple[np.ndarray, np.ndarray]], names: list[str], path: Path) -> None:
    """Write the exact poses + PINHOLE intrinsics as a binary COLMAP model."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[FX, FY, CX, CY], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    for i, ((R, C), name) in enumerate(zip(poses, names)):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ C)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1), pose)
    path.mkdir(parents=True)
    rec.write(path)


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Sim(3) (s, R, t) minimising |dst - (s R src + t)|^2."""
    ms, md = src.mean(0), dst.mean(0)
    xs, xd = src - ms, dst - md
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    E = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ E @ Vt
    s = np.trace(np.diag(D) @ E) / (xs**2).sum(1).mean()
    return s, R, md - s * R @ ms


def run_sfm(out: Path) -> pycolmap.Reconstruction:
    """COLMAP SfM (CPU SIFT, one shared SIMPLE_RADIAL camera, exhaustive matching)."""
    db = out / "database.db"
    reader = pycolmap.ImageReaderOptions(camera_model="SIMPLE_RADIAL")
    extract = pycolmap.FeatureExtractionOptions(num_threads=THREADS, use_gpu=False)
    pycolmap.extract_features(db, out / "images", camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extract, device=pycolmap.Device.cpu)
    match = pycolmap.FeatureMatchingOptions(num_threads=THREADS, use_gpu=False)
    pycolmap.match_exhaustive(db, matching_options=match, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions(num_threads=THREADS, random_seed=SEED)
    with tempfile.TemporaryDirectory() as tmp:
        recs = pycolmap.incremental_mapping(db, out / "images", tmp, options=opts)
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    (out / "sparse" / "0").mkdir(parents=True)
    rec.write(out / "sparse" / "0")
    con = sqlite3.connect(db, isolation_level=None)  # autocommit; VACUUM needs no open txn
    con.execute("DELETE FROM descriptors")  # keep the database small
    con.execute("VACUUM")
    con.close()
    return rec


def report(rec: pycolmap.Reconstruction, gt: pycolmap.Reconstruction) -> None:
    """Print SfM statistics and Sim(3)-aligned accuracy versus ground truth."""
    print(f"registered {rec.num_reg_images()}/{gt.num_images()} images, {rec.num_points3D()} points, "
          f"mean reprojection error {rec.compute_mean_reprojection_error():.3f} px")
    byname = {im.name: im for im in rec.images.values() if im.has_pose}
    gts = [im for im in gt.images.values() if im.name in byname]
    cg = np.array([im.projection_center() for im in gts])
    cs = np.array([byname[im.name].projection_center() for im in gts])
    s, Ra, t = umeyama(cs, cg)
    cerr = np.linalg.norm(s * cs @ Ra.T + t - cg, axis=1)
    rel = [im.cam_from_world().rotation.matrix().T @ byname[im.name].cam_from_world().rotation.matrix()
           @ Ra.T for im in gts]  # R_gt^T R_sfm, both in the gt world frame
    rerr = [np.rad2deg(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))) for r in rel]
    print(f"rotation error  mean {np.mean(rerr):.3f} deg, max {np.max(rerr):.3f} deg")
    print(f"centre error    mean {cerr.mean():.4f}, max {cerr.max():.4f} (gt units; cam dist ~3)")
    cam = next(iter(rec.cameras.values()))
    print(f"camera {cam.model_name} params {np.round(cam.params, 3).tolist()}  "
          f"(true fx=fy={FX}, cx={CX}, cy={CY})")


def main(out: Path = OUT, textures: Callable[[np.random.Generator], tuple] | None = None,
         min_registered: float = 1.0) -> None:
    """Render the views into ``out`` and run SfM; ``textures(rng)`` -> (object, background)
    texture callables replaces the default ones (benchmarks/plain_scene.py: a low-texture variant,
    where SfM may register only ``min_registered`` of the views)."""
    t0 = time.time()
    rng = np.random.default_rng(SEED)
    shutil.rmtree(out, ignore_errors=True)
    (out / "images").mkdir(parents=True)
    if textures is None:
        tex, bgtex = SolidTexture(rng, kmin=OBJ_K[0], kmax=OBJ_K[1]), SolidTexture(rng)
    else:
        tex, bgtex = textures(rng)
    poses = make_poses(rng)
    names = [f"{i:03d}.png" for i in range(len(poses))]
    pool = multiprocessing.Pool(2)  # close/join, not `with`: SIGTERM makes glog dump stacks
    imgs = pool.starmap(render, [(R, C, tex, bgtex) for R, C in poses])
    pool.close()
    pool.join()
    for img, name in zip(imgs, names):
        cv2.imwrite(str(out / "images" / name), img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"rendered {len(names)} views in {time.time() - t0:.1f} s")
    write_gt(poses, names, out / "gt")
    gt = pycolmap.Reconstruction(out / "gt")
    for (R, C), im in zip(poses, sorted(gt.images.values(), key=lambda im: im.name)):
        assert np.allclose(im.cam_from_world().rotation.matrix(), R, atol=1e-9)
        assert np.allclose(im.projection_center(), C, atol=1e-9)
    pycolmap.set_random_seed(SEED)
    pycolmap.logging.minloglevel = pycolmap.logging.WARNING  # silence COLMAP's INFO log
    rec = run_sfm(out)
    report(rec, gt)
    assert rec.num_reg_images() >= min_registered * len(names), "SfM did not register enough images"
    print(f"total {time.time() - t0:.1f} s")


if __name__ == "__main__":
    main()
