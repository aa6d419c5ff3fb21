"""colporf export: a COLMAP model's cameras in the files that neural reconstruction tools read.

- ``neus``: the IDR/NeuS/PoRF layout: ``cameras_sphere.npz`` (``world_mat_i`` = K [R|t],
  ``scale_mat_i`` maps the unit sphere of interest to the world), ``image/000000.png ...`` undistorted
  by COLMAP's undistorter and cropped to one size (those loaders stack the images), white ``mask/``
  images (their loaders require masks; train without them), and ``cameras.json`` naming each index.
  Their rays go through integer pixel coordinates, so K's principal point is COLMAP's minus 0.5.
- ``nerfstudio``: ``transforms.json`` as nerfstudio's COLMAP converter writes it (OpenGL camera axes
  in the world ``applied_transform`` maps COLMAP's to, OPENCV/OPENCV_FISHEYE parameters, per frame
  where the cameras differ) and ``sparse_pc.ply`` (the 3D points in that world, for splatfacto).
- ``instant-ngp``: its ``transforms.json``: the same cameras in a world rotated so the mean camera up
  is +z, centred on the sphere of interest and scaled to radius 1, with ``scale``/``offset`` putting
  that sphere in instant-ngp's unit cube and ``aabb_scale`` reaching past the cameras.

Images are referenced by relative paths: the user's own images when the cameras are kept with
their distortion, ``images/`` (or ``image/``) in the export when undistorted (``--undistort``, always
for ``neus``). The model and the images are only read.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from . import ColporfError, logger
from .colmap_io import read_model
from .rundir import StopSignals, check_overlap, produce
from .scene import Normalisation, fit_normalisation
from .workspace import check_images, registered_ids, safe_name

FORMATS = ("neus", "nerfstudio", "instant-ngp")
GL_FROM_CV = np.diag([1.0, -1.0, -1.0])  # camera axes: OpenCV (x right, y down, z forward) -> OpenGL
# The world nerfstudio's (and instant-ngp's) COLMAP converters put the cameras in: x <-> y, z flipped.
NERFSTUDIO_WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
NGP_SCALE = 0.5  # instant-ngp: x_ngp = x * scale + offset; the unit sphere then fills its unit cube
MAX_CROP = 0.1  # neus: images of different sizes are cropped to one size, losing at most this much
CHUNK = 8  # images per undistorter call: a progress step, and the latency of a stop


@dataclass(frozen=True)
class View:
    """One registered image as exported: where its pixels are and the camera they follow."""

    image_id: int
    name: str  # the model's image name
    file: str  # relative to the export folder
    camera: pycolmap.Camera  # the exported pixels' camera (undistorted: PINHOLE, cropped for neus)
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
    keys = ("k1", "k2", "k3", "k4") if model == "OPENCV_FISHEYE" else ("k1", "k2", "p1", "p2", *dist.keys() - {
        "k1", "k2", "p1", "p2"})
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


def undistort(rec: pycolmap.Reconstruction, ids: list[int], images_dir: Path, work: Path,
              show_progress: bool) -> tuple[dict[int, pycolmap.Camera], dict[int, Path]]:
    """Undistorted (PINHOLE) cameras and images, by COLMAP's own undistorter with the options
    ``colmap image_undistorter`` uses for MVS. Runs on safe names (spaces, sub-folders and non-ASCII
    characters never reach COLMAP). Returns the camera per camera id and the image file per image id."""
    model, links, out = work / "model", work / "images", work / "undistorted"
    model.mkdir(parents=True)
    links.mkdir()
    safe = pycolmap.Reconstruction(rec)
    for i in ids:
        safe.images[i].name = safe_name(i, rec.images[i].name)
        os.symlink((images_dir / rec.images[i].name).resolve(), links / safe.images[i].name)
    safe.write_binary(str(model))
    opts = pycolmap.UndistortCameraOptions()
    names = [safe.images[i].name for i in ids]
    chunks = [names[k:k + CHUNK] for k in range(0, len(names), CHUNK)]
    for chunk in tqdm(chunks, desc="undistorting images", unit="chunk", disable=not show_progress,
                      dynamic_ncols=True):
        try:
            pycolmap.undistort_images(str(out), str(model), str(links), image_names=chunk, undistort_options=opts)
        except Exception as e:
            reason = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
            raise ColporfError(f"COLMAP's undistorter failed: {reason}") from None
    files = {i: out / "images" / safe.images[i].name for i in ids}
    missing = [rec.images[i].name for i in ids if not files[i].is_file()]
    if missing:
        raise ColporfError(f"COLMAP's undistorter wrote no image for {missing[0]} (and {len(missing) - 1} more)"
                           if len(missing) > 1 else f"COLMAP's undistorter wrote no image for {missing[0]}")
    cams = {cid: pycolmap.undistort_camera(opts, rec.cameras[cid]) for cid in {rec.images[i].camera_id for i in ids}}
    return cams, files


def common_crop(sizes: dict[int, tuple[int, int]]) -> tuple[int, int]:
    """One (width, height) for images of (nearly) one size: NeuS-family loaders stack them."""
    w, h = min(s[0] for s in sizes.values()), min(s[1] for s in sizes.values())
    big = max(sizes.values(), key=lambda s: s[0] * s[1])
    if w < (1 - MAX_CROP) * max(s[0] for s in sizes.values()) or h < (1 - MAX_CROP) * max(s[1] for s in sizes.values()):
        shown = ", ".join(f"{a}x{b}" for a, b in sorted(set(sizes.values()))[:4])
        raise ColporfError(f"the undistorted images come in sizes too different for one NeuS image size ({shown});"
                           " NeuS-family loaders need one size: export the portrait and landscape images"
                           " separately, or use --format nerfstudio")
    if (w, h) != big:
        logger.info("undistorted images cropped to one size, %dx%d (largest %dx%d)", w, h, *big)
    return w, h


def write_neus(views: list[View], files: dict[int, Path], rec: pycolmap.Reconstruction, dst: Path,
               show_progress: bool) -> None:
    """``cameras_sphere.npz``, ``image/``, ``mask/``, ``cameras.json`` (see the module docstring)."""
    norm = sphere_of_interest(rec, [v.image_id for v in views])
    scale_mat = np.diag([norm.scale] * 3 + [1.0])
    scale_mat[:3, 3] = norm.centre
    w, h = common_crop({v.image_id: (v.camera.width, v.camera.height) for v in views})
    (dst / "image").mkdir()
    (dst / "mask").mkdir()
    mask = np.full((h, w), 255, np.uint8)
    mats: dict[str, np.ndarray] = {}
    index = []
    for k, v in enumerate(tqdm(views, desc="writing images", disable=not show_progress, dynamic_ncols=True)):
        ox, oy = (v.camera.width - w) // 2, (v.camera.height - h) // 2
        img = cv2.imread(str(files[v.image_id]), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if img is None:
            raise ColporfError(f"cannot read the undistorted image of {v.name}")
        for folder, pixels in (("image", img[oy:oy + h, ox:ox + w]), ("mask", mask)):
            if not cv2.imwrite(str(dst / folder / f"{k:06d}.png"), pixels):
                raise OSError(f"cannot write {dst / folder / f'{k:06d}.png'}")
        K = np.eye(4)
        K[0, 0], K[1, 1] = v.camera.focal_length_x, v.camera.focal_length_y
        K[0, 2] = v.camera.principal_point_x - 0.5 - ox  # integer pixel coordinates are pixel centres
        K[1, 2] = v.camera.principal_point_y - 0.5 - oy
        Rt = np.eye(4)
        Rt[:3] = v.cam_from_world
        world = K @ Rt
        for key, m in (("camera_mat", K), ("world_mat", world), ("scale_mat", scale_mat)):
            mats[f"{key}_{k}"], mats[f"{key}_inv_{k}"] = m, np.linalg.inv(m)
        index.append({"index": k, "file": f"image/{k:06d}.png", "name": v.name, "image_id": v.image_id})
    np.savez(dst / "cameras_sphere.npz", **mats)
    (dst / "cameras.json").write_text(json.dumps({"size": [w, h], "frames": index}, indent=1))


def transforms(views: list[View], world: np.ndarray, fisheye_ok: bool, k3_ok: bool) -> dict:
    """The nerfstudio-style ``transforms.json`` body for cameras in ``world`` ([4 x 4] similarity
    from COLMAP's world): intrinsics at the top where every frame shares them, else per frame."""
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

    def build(run, stop: StopSignals, _resumed: bool) -> ExportResult:
        dst = run.staging
        if undistorted:
            cams, files = undistort(rec, ids, images_dir, run.work, show_progress)
        else:
            cams = {cid: rec.cameras[cid] for cid in {rec.images[i].camera_id for i in ids}}
            files = {i: images_dir / rec.images[i].name for i in ids}
        views = []
        for i in ids:
            image = rec.images[i]
            file = (f"images/{image.name}" if undistorted else
                    Path(os.path.relpath(os.path.abspath(images_dir / image.name), os.path.abspath(out_dir))).as_posix())
            views.append(View(i, image.name, file, cams[image.camera_id], image.cam_from_world().matrix()))
        if fmt == "neus":
            write_neus(views, files, rec, dst, show_progress)
        else:
            if undistorted:
                for v in views:
                    (dst / v.file).parent.mkdir(parents=True, exist_ok=True)
                    shutil.move(files[v.image_id], dst / v.file)
            world = np.eye(4)
            if fmt == "nerfstudio":
                world[:3, :3] = NERFSTUDIO_WORLD
                body = transforms(views, world, fisheye_ok=True, k3_ok=True)
                write_ply_points(rec, world, dst / "sparse_pc.ply")
                body["ply_file_path"] = "sparse_pc.ply"
            else:
                world = ngp_world(views, sphere_of_interest(rec, ids))
                body = transforms(views, world, fisheye_ok=False, k3_ok=False)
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
