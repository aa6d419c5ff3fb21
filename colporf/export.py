"""colporf export: a COLMAP model's cameras in the files that neural reconstruction tools read.

- ``neus``: the IDR/NeuS/PoRF layout: ``cameras_sphere.npz`` (``world_mat_i`` = K [R|t],
  ``scale_mat_i`` maps the unit sphere of interest to the world), ``image/000000.png ...``
  undistorted and of one size (those loaders stack the images), ``mask/`` (white where an
  undistorted pixel has a source pixel, black where it has none), and ``cameras.json`` naming each
  index. Their rays go through integer pixel coordinates, so K's principal point is COLMAP's - 0.5.
- ``nerfstudio``: ``transforms.json`` as nerfstudio's COLMAP converter writes it (OpenGL camera axes
  in the world ``applied_transform`` maps COLMAP's to, OPENCV/OPENCV_FISHEYE parameters, per frame
  where the cameras differ) and ``sparse_pc.ply`` (the 3D points in that world, for splatfacto).
- ``instant-ngp``: its ``transforms.json``: the same cameras in a world rotated so the mean camera up
  is +z, centred on the sphere of interest and scaled to radius 1, with ``scale``/``offset`` putting
  that sphere in instant-ngp's unit cube and ``aabb_scale`` reaching past the cameras.

Undistortion (always for ``neus``, ``--undistort`` for the others) resamples each photo into its own
camera without the distortion: same focal lengths, principal point and size. COLMAP's undistorter
(image_undistorter) instead gives every camera its own crop and size, which one-size loaders cannot
stack, and on over-fitted per-image distortions makes crops like 128x96 of a 640x480 photo
(measured on a real capture); pixels without a source are masked here instead.

Images are referenced by relative paths: the user's own images when the cameras keep their
distortion, the export's ``images/`` when undistorted. The model and the images are only read.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from . import ColporfError, logger
from .colmap.cameras import checked_unprojection
from .colmap.colmap_io import pinhole_params, read_model
from .colmap.workspace import check_images, registered_ids
from .porf.scene import Normalisation, fit_normalisation
from .rundir import RunDir, StopSignals, check_overlap, produce

FORMATS = ("neus", "nerfstudio", "instant-ngp")
GL_FROM_CV = np.diag([1.0, -1.0, -1.0])  # camera axes: OpenCV (x right, y down, z forward) -> OpenGL
# The world nerfstudio's (and instant-ngp's) COLMAP converters put the cameras in: x <-> y, z flipped.
NERFSTUDIO_WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
NGP_SCALE = 0.5  # instant-ngp: x_ngp = x * scale + offset; the unit sphere then fills its unit cube
MAX_CROP = 0.1  # neus: images of different sizes are cropped to one size, losing at most this much
GRID = 2  # px: undistortion maps are computed exactly on this grid, interpolated in between
READ = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION  # the pixels COLMAP's cameras refer to


@dataclass(frozen=True)
class View:
    """One registered image as exported: where its pixels are and the camera they follow."""

    image_id: int
    name: str  # the model's image name
    file: str  # relative to the export folder
    source: Path  # the user's photo
    source_camera: pycolmap.Camera  # the model's camera of it
    camera: pycolmap.Camera  # the exported pixels' camera (PINHOLE when undistorted)
    cam_from_world: np.ndarray  # [3 x 4], OpenCV axes


@dataclass(frozen=True)
class ExportResult:
    out_dir: Path
    fmt: str
    images: int
    undistorted: bool


def opencv_params(cam: pycolmap.Camera, fisheye_ok: bool = True, k3_ok: bool = True) -> tuple[str, dict]:
    """(camera_model, fl_x/fl_y/cx/cy/w/h and distortion) of a COLMAP camera in nerfstudio's
    OPENCV / OPENCV_FISHEYE terms; one line naming ``--undistort`` where that cannot express it."""
    p = list(map(float, cam.params))
    name = cam.model_name
    dist: dict[str, float] | None = None
    model = "OPENCV"
    if name in ("SIMPLE_PINHOLE", "PINHOLE"):
        dist = {}
    elif name == "SIMPLE_RADIAL":
        dist = {"k1": p[3]}
    elif name == "RADIAL":
        dist = {"k1": p[3], "k2": p[4]}
    elif name == "OPENCV":
        dist = dict(zip(("k1", "k2", "p1", "p2"), p[4:8]))
    elif name == "FULL_OPENCV" and not any(p[9:12]) and (k3_ok or not p[8]):
        dist = dict(zip(("k1", "k2", "p1", "p2", "k3"), p[4:9]))  # no rational part: a polynomial
    elif fisheye_ok and name in ("SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "OPENCV_FISHEYE"):
        model = "OPENCV_FISHEYE"
        dist = dict(zip(("k1", "k2", "k3", "k4"), p[4:8] if name == "OPENCV_FISHEYE" else p[3:]))
    if dist is None:
        raise ColporfError(f"camera {cam.camera_id} ({name}) has a distortion this format cannot express;"
                           " add --undistort to export undistorted images with pinhole cameras")
    keys = ("k1", "k2", "k3", "k4") if model == "OPENCV_FISHEYE" else \
        ("k1", "k2", "p1", "p2") + (("k3",) if "k3" in dist else ())
    out = {"fl_x": float(cam.focal_length_x), "fl_y": float(cam.focal_length_y), "cx": float(cam.principal_point_x),
           "cy": float(cam.principal_point_y), "w": int(cam.width), "h": int(cam.height)}
    out.update({k: float(dist.get(k, 0.0)) for k in keys})
    return model, out


def c2w_opengl(cam_from_world: np.ndarray) -> np.ndarray:
    """[4 x 4] camera-to-world with OpenGL camera axes (x right, y up, z backward)."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    out = np.eye(4)
    out[:3, :3] = R.T @ GL_FROM_CV
    out[:3, 3] = -R.T @ t
    return out


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` to direction ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:  # opposite: half a turn about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def sphere_of_interest(rec: pycolmap.Reconstruction, ids: list[int]) -> Normalisation:
    """The unit sphere colporf's own field uses: around the sparse points, cameras outside its core."""
    points = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    centres = np.array([rec.images[i].projection_center() for i in ids])
    return fit_normalisation(points, centres)


def pinhole(cam: pycolmap.Camera) -> pycolmap.Camera:
    """The camera without its distortion: same focal lengths, principal point and size."""
    f, c = pinhole_params(cam)
    out = pycolmap.Camera(model="PINHOLE", width=cam.width, height=cam.height, params=[*f, *c])
    out.camera_id = cam.camera_id
    return out


def source_pixels(cam: pycolmap.Camera, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the rays of :func:`pinhole` pixels ``u`` [P x 2] land in the photo (COLMAP
    coordinates), and whether they have a source there: inside the photo's border and on the
    branch of the distortion that COLMAP's model inverts uniquely (an over-fitted distortion
    folds over near the corners: rays beyond the fold would pick up pixels of other rays)."""
    pin = pinhole(cam)
    x = np.concatenate([pin.cam_from_img(u), np.ones((len(u), 1))], 1)
    with np.errstate(invalid="ignore", over="ignore"):
        p = cam.img_from_cam(x, check_cheirality=False)
        ok = np.all(np.isfinite(p), 1)
        back, unique = checked_unprojection(cam, np.where(ok[:, None], p, 0.0))
        again = pin.img_from_cam(np.concatenate([back, np.ones((len(u), 1))], 1), check_cheirality=False)
        ok &= unique & (np.linalg.norm(again - u, axis=1) < 0.05)
    return np.where(ok[:, None], p, 0.0), ok


def undistort_image(cam: pycolmap.Camera, img: np.ndarray, step: int = GRID, rows: int = 256,
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``img`` resampled (Lanczos) into :func:`pinhole` of ``cam``, and the mask of the pixels with a
    source (:func:`source_pixels`). The map is computed exactly (pycolmap, any camera model) every
    ``step`` pixels and interpolated bilinearly in between, 4x less camera maths at step 2. Measured
    against the exact map at step 2: at most 0.0013 px on a camera with 20 px of distortion at the
    corners, 0.013 px on the over-fitted per-image distortions of a real capture (k2 = -3), 0.0002 px
    on a phone's SIMPLE_RADIAL. A pixel is valid where its four grid neighbours are."""
    h, w = img.shape[:2]
    rows_n, cols_n = (h - 1) // step + 2, (w - 1) // step + 2
    uu, vv = np.meshgrid(np.arange(cols_n) * step + 0.5, np.arange(rows_n) * step + 0.5)
    p, ok = source_pixels(cam, np.stack([uu.ravel(), vv.ravel()], 1))
    P, OK = p.reshape(rows_n, cols_n, 2), ok.reshape(rows_n, cols_n)
    c0, tc = np.divmod(np.arange(w), step)
    tc = (tc / step)[None, :, None]
    map_xy = np.empty((h, w, 2), np.float32)
    valid = np.empty((h, w), bool)
    for r in range(0, h, rows):  # bounded memory for large photos
        r0, tr = np.divmod(np.arange(r, min(h, r + rows)), step)
        tr = (tr / step)[:, None, None]
        A = P[r0] * (1 - tr) + P[r0 + 1] * tr  # [rows x cols_n x 2]
        m = A[:, c0] * (1 - tc) + A[:, c0 + 1] * tc
        v = OK[r0][:, c0] & OK[r0 + 1][:, c0] & OK[r0][:, c0 + 1] & OK[r0 + 1][:, c0 + 1]
        v &= np.all((m >= 0) & (m <= [cam.width, cam.height]), 2)
        map_xy[r:r + rows] = np.where(v[..., None], m - 0.5, -1.0)  # cv2 puts pixel centres at integers
        valid[r:r + rows] = v
    # Lanczos: the dots of tests/test_export.py come out 0.009 px (mean) from where the cameras put
    # them, against 0.017 bilinear (COLMAP's undistorter) and 0.027 bicubic; 0.003 is the measurement's own
    out = cv2.remap(img, map_xy, None, cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REPLICATE)
    out[~valid] = 0
    return out, valid


def common_crop(sizes: list[tuple[int, int]]) -> tuple[int, int]:
    """One (width, height) for images of (nearly) one size: NeuS-family loaders stack them."""
    w, h = min(s[0] for s in sizes), min(s[1] for s in sizes)
    if w < (1 - MAX_CROP) * max(s[0] for s in sizes) or h < (1 - MAX_CROP) * max(s[1] for s in sizes):
        shown = ", ".join(f"{a}x{b}" for a, b in sorted(set(sizes))[:4])
        raise ColporfError(f"the images come in sizes too different for one image size ({shown}), and NeuS-family"
                           " loaders stack them into one array: export a model of each size separately, or use"
                           " --format nerfstudio")
    if len(set(sizes)) > 1:
        logger.info("images centre-cropped to one size, %dx%d", w, h)
    return w, h


def read_photo(view: View) -> np.ndarray:
    img = cv2.imread(str(view.source), READ)
    if img is None:
        raise ColporfError(f"cannot decode image {view.source}")
    return img


def write_image(path: Path, pixels: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    jpeg = path.suffix.lower() in (".jpg", ".jpeg")
    if not cv2.imwrite(str(path), pixels, [cv2.IMWRITE_JPEG_QUALITY, 95] if jpeg else []):
        raise OSError(f"cannot write {path}")


def turned(K: np.ndarray, cam_from_world: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """A pinhole camera (K [3 x 3], [R|t]) whose image is turned 90 degrees clockwise: pixel (u, v)
    of the ``height`` rows tall image moves to (height - v, u), exactly a K and an axis swap."""
    K2 = np.array([[K[1, 1], 0.0, height - K[1, 2]], [0.0, K[0, 0], K[0, 2]], [0.0, 0.0, 1.0]])
    return K2, np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ cam_from_world


def write_neus(views: list[View], rec: pycolmap.Reconstruction, dst: Path, show_progress: bool) -> None:
    """``cameras_sphere.npz``, ``image/``, ``mask/``, ``cameras.json`` (see the module docstring).
    Images in the other orientation than most (a phone's portrait shots among landscape ones) are
    turned 90 degrees clockwise, with their cameras, so that all have one size."""
    norm = sphere_of_interest(rec, [v.image_id for v in views])
    scale_mat = np.diag([norm.scale] * 3 + [1.0])
    scale_mat[:3, 3] = norm.centre
    sizes = [(v.camera.width, v.camera.height) for v in views]
    most = max(set(sizes), key=lambda s: (sizes.count(s), s))
    turn = [s != most and s == most[::-1] for s in sizes]
    w, h = common_crop([s[::-1] if t else s for s, t in zip(sizes, turn)])
    mats: dict[str, np.ndarray] = {}
    index = []
    for k, v in enumerate(tqdm(views, desc="undistorting images", disable=not show_progress, dynamic_ncols=True)):
        img, valid = undistort_image(v.source_camera, read_photo(v))
        K = np.array([[v.camera.focal_length_x, 0.0, v.camera.principal_point_x],
                      [0.0, v.camera.focal_length_y, v.camera.principal_point_y], [0.0, 0.0, 1.0]])
        Rt = v.cam_from_world
        if turn[k]:
            img, valid = cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE), np.rot90(valid, -1)
            K, Rt = turned(K, Rt, v.camera.height)
        ox, oy = (img.shape[1] - w) // 2, (img.shape[0] - h) // 2
        write_image(dst / "image" / f"{k:06d}.png", img[oy:oy + h, ox:ox + w])
        write_image(dst / "mask" / f"{k:06d}.png", 255 * valid[oy:oy + h, ox:ox + w].astype(np.uint8))
        K4, Rt4 = np.eye(4), np.eye(4)
        K4[:3, :3] = K
        K4[:2, 2] -= [0.5 + ox, 0.5 + oy]  # the crop, and integer pixel coordinates are pixel centres
        Rt4[:3] = Rt
        for key, m in (("camera_mat", K4), ("world_mat", K4 @ Rt4), ("scale_mat", scale_mat)):
            mats[f"{key}_{k}"], mats[f"{key}_inv_{k}"] = m, np.linalg.inv(m)
        index.append({"index": k, "file": f"image/{k:06d}.png", "name": v.name, "image_id": v.image_id,
                      "turned_clockwise": bool(turn[k]), "crop": [int(ox), int(oy)],
                      "valid_fraction": round(float(valid[oy:oy + h, ox:ox + w].mean()), 4)})
    if any(turn):
        logger.info("%d images turned 90 degrees clockwise to %dx%d, like the others", sum(turn), w, h)
    np.savez(dst / "cameras_sphere.npz", **mats)
    (dst / "cameras.json").write_text(json.dumps({"size": [w, h], "frames": index}, indent=1))


def write_undistorted(views: list[View], dst: Path, show_progress: bool) -> dict[int, str]:
    """``images/NAME`` undistorted and ``masks/NAME.png`` for the transforms.json formats; returns
    each frame's mask path."""
    masks = {}
    for v in tqdm(views, desc="undistorting images", disable=not show_progress, dynamic_ncols=True):
        img, valid = undistort_image(v.source_camera, read_photo(v))
        write_image(dst / v.file, img)
        masks[v.image_id] = f"masks/{v.name}.png"
        write_image(dst / masks[v.image_id], 255 * valid.astype(np.uint8))
    return masks


def transforms(views: list[View], world: np.ndarray, masks: dict[int, str], fisheye_ok: bool, k3_ok: bool) -> dict:
    """The nerfstudio-style ``transforms.json`` body for cameras in ``world`` ([4 x 4] similarity
    from COLMAP's world): intrinsics at the top where every frame shares them, else per frame;
    ``mask_path`` per frame where ``masks`` has one (nerfstudio ignores the black pixels)."""
    params = {v.image_id: opencv_params(v.camera, fisheye_ok, k3_ok) for v in views}
    models = {m for m, _ in params.values()}
    if len(models) > 1:
        raise ColporfError("the cameras mix perspective and fisheye models, which one transforms.json cannot"
                           " hold; add --undistort")
    shared = all(p == params[views[0].image_id][1] for _, p in params.values())
    s = np.cbrt(np.linalg.det(world[:3, :3]))
    frames = []
    for v in views:
        c2w = world @ c2w_opengl(v.cam_from_world)
        c2w[:3, :3] /= s  # a rotation again: the scale belongs to the positions only
        frame = {"file_path": v.file, "transform_matrix": c2w.tolist(), "colmap_im_id": v.image_id}
        if v.image_id in masks:
            frame["mask_path"] = masks[v.image_id]
        frames.append(frame if shared else {**frame, **params[v.image_id][1]})
    out: dict = {"camera_model": models.pop()}
    if shared:
        out.update(params[views[0].image_id][1])
    out["frames"] = frames
    out["applied_transform"] = world[:3].tolist()
    return out


def write_ply_points(rec: pycolmap.Reconstruction, world: np.ndarray, path: Path) -> None:
    """The model's 3D points (float x, y, z, uchar red, green, blue; binary PLY) in ``world``."""
    pts = list(rec.points3D.values())
    data = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                     ("blue", "u1")])
    if pts:
        xyz = np.array([p.xyz for p in pts]) @ world[:3, :3].T + world[:3, 3]
        rgb = np.array([p.color for p in pts], dtype=np.uint8)
        for k, name in enumerate("xyz"):
            data[name] = xyz[:, k]
        for k, name in enumerate(("red", "green", "blue")):
            data[name] = rgb[:, k]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(data.tobytes())


def ngp_world(views: list[View], norm: Normalisation) -> np.ndarray:
    """COLMAP world -> instant-ngp's: nerfstudio's axes, mean camera up to +z, the sphere of
    interest centred at the origin with radius 1."""
    up = np.mean([(NERFSTUDIO_WORLD @ c2w_opengl(v.cam_from_world)[:3, :3])[:, 1] for v in views], axis=0)
    R = rotation_between(up, np.array([0.0, 0.0, 1.0])) @ NERFSTUDIO_WORLD
    out = np.eye(4)
    out[:3, :3] = R / norm.scale
    out[:3, 3] = -R @ norm.centre / norm.scale
    return out


def aabb_scale(views: list[View], world: np.ndarray) -> int:
    """instant-ngp's background cube (side ``aabb_scale`` around its unit cube's centre): the
    smallest power of two (1-128) reaching twice as far as the farthest camera, so the cameras and
    the background up to that far beyond them are inside."""
    far = max(np.linalg.norm((world @ c2w_opengl(v.cam_from_world))[:3, 3]) for v in views) * NGP_SCALE
    return int(min(128, 2 ** int(np.ceil(np.log2(max(4 * far, 1.0))))))


def export(model_dir: Path, images_dir: Path, out_dir: Path, fmt: str, undistorted: bool = False,
           overwrite: bool = False, show_progress: bool = True) -> ExportResult:
    """Write the model in ``model_dir`` (images in ``images_dir``) to ``out_dir`` in format ``fmt``;
    ``out_dir`` appears whole or not at all."""
    if fmt not in FORMATS:
        raise ColporfError(f"unknown export format {fmt!r} ({', '.join(FORMATS)})")
    check_overlap(out_dir, [model_dir, images_dir])
    rec = read_model(model_dir)
    check_images(rec, images_dir)
    ids = registered_ids(rec)
    undistorted = undistorted or fmt == "neus"
    if not undistorted:  # before any work: a camera the format cannot express
        for cid in {rec.images[i].camera_id for i in ids}:
            opencv_params(rec.cameras[cid], fisheye_ok=fmt == "nerfstudio", k3_ok=fmt == "nerfstudio")
    fp = {"export": fmt, "undistorted": undistorted, "model": str(model_dir.resolve()),
          "images": str(images_dir.resolve())}

    def build(run: RunDir, stop: StopSignals, _resumed: bool) -> ExportResult:
        dst, views = run.staging, []
        for i in ids:
            image, cam = rec.images[i], rec.cameras[rec.images[i].camera_id]
            file = (f"images/{image.name}" if undistorted else
                    Path(os.path.relpath(os.path.abspath(images_dir / image.name), os.path.abspath(out_dir))).as_posix())
            views.append(View(i, image.name, file, images_dir / image.name, cam, pinhole(cam) if undistorted else cam,
                              image.cam_from_world().matrix()))
        if fmt == "neus":
            write_neus(views, rec, dst, show_progress)
            return ExportResult(out_dir, fmt, len(views), undistorted)
        masks = write_undistorted(views, dst, show_progress) if undistorted else {}
        if fmt == "nerfstudio":
            world = np.eye(4)
            world[:3, :3] = NERFSTUDIO_WORLD
            body = transforms(views, world, masks, fisheye_ok=True, k3_ok=True)
            write_ply_points(rec, world, dst / "sparse_pc.ply")
            body["ply_file_path"] = "sparse_pc.ply"
        else:
            world = ngp_world(views, sphere_of_interest(rec, ids))
            body = transforms(views, world, masks, fisheye_ok=False, k3_ok=False)
            del body["camera_model"]  # instant-ngp reads the OPENCV parameters directly
            if "fl_x" in body:
                body["camera_angle_x"] = float(2 * np.arctan(body["w"] / (2 * body["fl_x"])))
                body["camera_angle_y"] = float(2 * np.arctan(body["h"] / (2 * body["fl_y"])))
            body.update(aabb_scale=aabb_scale(views, world), scale=NGP_SCALE, offset=[0.5, 0.5, 0.5])
        (dst / "transforms.json").write_text(json.dumps(body, indent=2))
        return ExportResult(out_dir, fmt, len(views), undistorted)

    result = produce(out_dir, overwrite, fp, build)
    logger.info("wrote %s", out_dir)
    return result
