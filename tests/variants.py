"""Projects a real user brings, derived exactly from the bundled scene (no SfM; seconds each, the rig ~40 s).

- ``distorted``: every image warped through one strongly distorted OPENCV camera, one COLMAP
  camera per image (COLMAP's default), focal lengths scattered by SfM-like noise;
- ``radial``: every image warped through one RADIAL camera (k1, k2) that the model's shared
  SIMPLE_RADIAL camera cannot express;
- ``layouts``: half the images turned to portrait (a camera per image, both orientations),
  names in sub-folders with spaces and non-ASCII characters, and a database whose image,
  camera, rig and frame ids, camera models and parameters all differ from the model's;
- ``overfitted``: a COLMAP camera per image whose intrinsics are off by a known amount (focal
  length, distortion), with each pose fitted to its wrong camera, as a per-image SfM leaves them;
- ``rig``: the scene seen by a 2- or 3-camera rig (COLMAP 4 rigs and frames), the non-reference
  sensors' views rendered by examples/make_scene.py's ray tracer, keypoints and matches by COLMAP.
- ``upscaled``: any project at a larger size, every match where it was (benchmarks/real.py
  --upscale: tank at 4000x3000, the 12 MP capture no one here has).
- ``one_camera``: any project rebuilt as COLMAP does with ``single_camera``: its photos of one size
  on one camera, its keypoints and verified matches, pycolmap's incremental mapper (benchmarks/real.py
  tank-one, mouse-one: the one-camera projects of real photos no one here has).

``rig`` is built once per set of sources (this file, the ray tracer, the library versions) and kept in
``.cache/derived/`` at the repository's root (``cached``): the suite's rig tests and benchmarks/rig.py
then copy it instead of rendering and matching it again (~50 s on 2 cores).

``distorted`` and ``layouts`` keep the bundled database's keypoints (moved exactly like the
pixels) and verified matches, and a ground truth (``gt/``) transformed the same way. Poses are
perturbed like the end-to-end test's (1 deg / 1 %).
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import importlib.util
import inspect
import multiprocessing
import os
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colporf.colmap.writer import native_stderr_to
from colporf.evaluate import perturb
from conftest import BUNDLED, PERTURB_DEG, PERTURB_FRAC, PERTURB_SEED

TRUE = pycolmap.Camera(model="PINHOLE", width=320, height=240, params=[300.0, 300.0, 161.5, 119.0])
DISTORTION = [-0.25, 0.08, 0.001, -0.0015]  # k1 k2 p1 p2: ~20 px at the corners of a 320x240 image
ROT90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera axes of a clockwise turn


def read_db(path: Path) -> tuple[dict[str, np.ndarray], list[tuple[str, str, pycolmap.TwoViewGeometry]]]:
    """Keypoints by image name and verified geometries by name pair, from a copy of a database."""
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copyfile(path, Path(tmp) / "db")
        db = pycolmap.Database.open(str(Path(tmp) / "db"))
        try:
            names = {im.image_id: im.name for im in db.read_all_images()}
            kps = {names[i]: db.read_keypoints(i) for i in names}
            pairs = [(names[a], names[b], g) for p, g in zip(*db.read_two_view_geometries())
                     for a, b in [pycolmap.pair_id_to_image_pair(p)]]
        finally:
            db.close()
    return kps, pairs


def read_bundled_db() -> tuple[dict[str, np.ndarray], list[tuple[str, str, pycolmap.TwoViewGeometry]]]:
    return read_db(BUNDLED / "database.db")


def write_db(path: Path, cameras: dict[str, pycolmap.Camera], ids: dict[str, int], kps: dict[str, np.ndarray],
             pairs: list[tuple[str, str, pycolmap.TwoViewGeometry]], rig_offset: int = 0) -> None:
    """A COLMAP 4 database: per name the given camera (its own id), image id, a rig and a frame."""
    db = pycolmap.Database.open(str(path))
    try:
        for k, (name, image_id) in enumerate(sorted(ids.items(), key=lambda x: x[1])):
            cam = cameras[name]
            if not db.exists_camera(cam.camera_id):
                db.write_camera(cam, use_camera_id=True)
                rig = pycolmap.Rig()
                rig.rig_id = cam.camera_id + rig_offset
                rig.add_ref_sensor(cam.sensor_id)
                db.write_rig(rig, use_rig_id=True)
            image = pycolmap.Image(name=name, camera_id=cam.camera_id, image_id=image_id)
            db.write_image(image, use_image_id=True)
            frame = pycolmap.Frame()
            frame.rig_id, frame.frame_id = cam.camera_id + rig_offset, image_id + 3 * rig_offset
            frame.add_data_id(image.data_id)
            db.write_frame(frame, use_frame_id=True)
            db.write_keypoints(image_id, kps[name].astype(np.float32))
        for a, b, g in pairs:
            db.write_two_view_geometry(ids[a], ids[b], g)
    finally:
        db.close()


CACHE = Path(__file__).resolve().parents[1] / ".cache" / "derived"


def cached(build: Callable[..., Path]) -> Callable[..., Path]:
    """``build(root, **options)`` made once and copied to ``root`` after that. An entry's name holds
    a hash of what the derivation reads that can change (this file, examples/make_scene.py,
    colporf's perturbation and its settings, the libraries' versions) and one of the options; a
    build lands whole (written beside the cache, then renamed) and under a lock, so a second
    worker that needs it meanwhile waits for it instead of building it again (with three workers
    the rig was built twice at once: 77 s and 151 s); it replaces the entries of older sources."""
    signature = inspect.signature(build)

    @functools.wraps(build)
    def wrapper(root: Path, **options: object) -> Path:
        bound = signature.bind(root, **options)
        bound.apply_defaults()
        options = {k: v for k, v in bound.arguments.items() if k != "root"}
        sources = hashlib.sha256()
        for source in (Path(__file__), BUNDLED.parent / "make_scene.py", Path(perturb.__code__.co_filename)):
            sources.update(source.read_bytes())
        sources.update(repr((pycolmap.__version__, np.__version__, cv2.__version__, PERTURB_DEG, PERTURB_FRAC,
                             PERTURB_SEED)).encode())
        version = sources.hexdigest()[:12]
        chosen = hashlib.sha256(repr(sorted(options.items())).encode()).hexdigest()[:8]
        entry = CACHE / f"{build.__name__}-{version}-{chosen}"
        CACHE.mkdir(parents=True, exist_ok=True)
        with open(CACHE / f".{entry.name}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # a second worker waits for the first one's build
            if not entry.is_dir():
                scratch = Path(tempfile.mkdtemp(prefix=f".{entry.name}-", dir=CACHE))
                try:
                    build(scratch / "scene", **options)
                    os.rename(scratch / "scene", entry)
                finally:
                    shutil.rmtree(scratch, ignore_errors=True)
                for stale in CACHE.glob(f"{build.__name__}-*"):  # built from other sources
                    if stale.name.split("-")[1] != version:
                        shutil.rmtree(stale, ignore_errors=True)
        shutil.copytree(entry, root)
        return root
    return wrapper


def finish(root: Path, gt: pycolmap.Reconstruction) -> Path:
    """Write gt/ and the perturbed model sparse/0 (the points are the ground truth's, none)."""
    (root / "gt").mkdir(parents=True)
    gt.write_binary(str(root / "gt"))
    (root / "sparse" / "0").mkdir(parents=True)
    perturb(gt, PERTURB_DEG, PERTURB_FRAC, PERTURB_SEED).write_binary(str(root / "sparse" / "0"))
    return root


def _warped(root: Path, cam: pycolmap.Camera) -> tuple[pycolmap.Reconstruction, dict[str, np.ndarray], list]:
    """The bundled images warped exactly through ``cam`` into ``root/images``, the ground truth on
    ``cam`` (one per image, ids the image's), the database's keypoints moved like the pixels, and
    its verified geometries."""
    src = pycolmap.Reconstruction(str(BUNDLED / "gt"))
    kps, pairs = read_bundled_db()
    # pixel of the distorted image -> pixel of the (pinhole) bundled image
    uu, vv = np.meshgrid(np.arange(320) + 0.5, np.arange(240) + 0.5)
    x = cam.cam_from_img(np.stack([uu.ravel(), vv.ravel()], 1))
    src_px = TRUE.img_from_cam(np.c_[x, np.ones(len(x))]) - 0.5  # cv2 pixel-centre convention
    map_x, map_y = (src_px[:, k].reshape(240, 320).astype(np.float32) for k in (0, 1))
    (root / "images").mkdir(parents=True)
    gt = pycolmap.Reconstruction()
    for image in sorted(src.images.values(), key=lambda im: im.name):
        img = cv2.imread(str(BUNDLED / "images" / image.name))
        cv2.imwrite(str(root / "images" / image.name), cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR,
                                                               borderMode=cv2.BORDER_REFLECT))
        c = pycolmap.Camera(cam.todict())
        c.camera_id = image.image_id
        gt.add_camera_with_trivial_rig(c)
        gt.add_image_with_trivial_frame(pycolmap.Image(name=image.name, camera_id=c.camera_id, image_id=image.image_id),
                                        image.cam_from_world())
        kp = kps[image.name].copy()  # bundled keypoints -> the same scene point in the distorted image
        kp[:, :2] = cam.img_from_cam(np.c_[TRUE.cam_from_img(kp[:, :2].astype(np.float64)), np.ones(len(kp))])
        kps[image.name] = kp
    return gt, kps, pairs


def distorted(root: Path, seed: int = 0) -> Path:
    """One strongly distorted OPENCV camera per image; images warped exactly through it."""
    rng = np.random.default_rng(seed)
    cam = pycolmap.Camera(model="OPENCV", width=320, height=240, params=[300.0, 300.0, 161.5, 119.0, *DISTORTION])
    gt, kps, pairs = _warped(root, cam)
    cameras, ids = {}, {}
    for image in sorted(gt.images.values(), key=lambda im: im.name):
        noisy = pycolmap.Camera(gt.cameras[image.camera_id].todict())  # the database's cameras: what SfM started from
        noisy.params = np.r_[300.0 * (1 + rng.uniform(-0.01, 0.01)) * np.ones(2), 160.0, 120.0, np.zeros(4)]
        cameras[image.name], ids[image.name] = noisy, image.image_id
    write_db(root / "database.db", cameras, ids, kps, pairs)
    model = finish(root, gt)
    rec = pycolmap.Reconstruction(str(model / "sparse" / "0"))  # SfM-like per-image focal noise in the model too
    for cam_id, c in rec.cameras.items():
        p = np.array(c.params)
        p[:2] *= 1 + rng.uniform(-0.01, 0.01)
        c.params = p
    rec.write_binary(str(model / "sparse" / "0"))
    return model


RADIAL_TRUE = [300.0, 161.5, 119.0, -0.2, 0.3]  # RADIAL f cx cy k1 k2: -6 px at the corners; k1 alone fits it to 2 px


def radial(root: Path) -> Path:
    """Images warped through one RADIAL camera (k1, k2) that COLMAP's default SIMPLE_RADIAL cannot
    express; the model and database have one shared SIMPLE_RADIAL camera (k 0, principal point at
    the centre), as a single-camera COLMAP SfM would start it."""
    gt, kps, pairs = _warped(root, pycolmap.Camera(model="RADIAL", width=320, height=240, params=RADIAL_TRUE))
    start = pycolmap.Camera(model="SIMPLE_RADIAL", width=320, height=240, params=[300.0, 160.0, 120.0, 0.0],
                            camera_id=1)
    write_db(root / "database.db", {im.name: start for im in gt.images.values()},
             {im.name: im.image_id for im in gt.images.values()}, kps, pairs)
    model = finish(root, gt)
    rec = pycolmap.Reconstruction(str(model / "sparse" / "0"))
    out = pycolmap.Reconstruction()
    out.add_camera_with_trivial_rig(start)
    for image in rec.images.values():
        out.add_image_with_trivial_frame(pycolmap.Image(name=image.name, camera_id=1, image_id=image.image_id),
                                         image.cam_from_world())
    out.write_binary(str(model / "sparse" / "0"))
    return model


def layouts(root: Path) -> Path:
    """Portrait and landscape cameras (one per image), names with sub-folders, spaces and non-ASCII
    characters, and a database laid out differently from the model."""
    src = pycolmap.Reconstruction(str(BUNDLED / "gt"))
    kps, pairs = read_bundled_db()
    images = sorted(src.images.values(), key=lambda im: im.name)
    rename = {im.name: f"{'portrait' if k % 2 else 'landscape'}/view {k:02d} é.png" for k, im in enumerate(images)}
    gt, cameras, ids = pycolmap.Reconstruction(), {}, {}
    for k, image in enumerate(images):
        name, portrait = rename[image.name], k % 2 == 1
        img = cv2.imread(str(BUNDLED / "images" / image.name))
        pose, kp = image.cam_from_world(), kps[image.name].copy()
        fx, fy, cx, cy = TRUE.params
        if portrait:  # turned clockwise: u' = H - v, v' = u; camera axes x' = -y, y' = x
            img = cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)
            kp[:, 0], kp[:, 1] = 240 - kps[image.name][:, 1], kps[image.name][:, 0]
            turn = pycolmap.Rigid3d(pycolmap.Rotation3d(ROT90), np.zeros(3))
            pose = turn * pose
            cam = pycolmap.Camera(model="PINHOLE", width=240, height=320, params=[fy, fx, 240 - cy, cx])
        else:
            cam = pycolmap.Camera(TRUE.todict())
        (root / "images" / name).parent.mkdir(parents=True, exist_ok=True)
        ok, buf = cv2.imencode(".png", img)
        (root / "images" / name).write_bytes(buf.tobytes())
        cam.camera_id = image.image_id
        gt.add_camera_with_trivial_rig(cam)
        gt.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=cam.camera_id, image_id=image.image_id), pose)
        # the database: other ids (reversed, offset), SIMPLE_RADIAL cameras at the image centre
        db_cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=cam.width, height=cam.height,
                                 params=[280.0, cam.width / 2, cam.height / 2, 0.0])
        db_cam.camera_id = 100 + len(images) - k
        cameras[name], ids[name], kps[name] = db_cam, 500 + len(images) - k, kp
    renamed = [(rename[a], rename[b], g) for a, b, g in pairs]
    write_db(root / "database.db", cameras, ids, kps, renamed, rig_offset=40)
    return finish(root, gt)


def upscaled(paths: tuple[Path, Path, Path], factor: float, dest: Path) -> tuple[Path, Path, Path]:
    """The capture at ``factor`` times its size in ``dest`` (made once): model, images, database.
    Pixel coordinates (corner origin) scale by the factor, so every match stays where it was."""
    model, images, database = paths
    out = dest / "sparse" / "0", dest / "images", dest / "database.db"
    if (dest / "complete").exists():
        return out
    shutil.rmtree(dest, ignore_errors=True)
    out[0].mkdir(parents=True)
    out[1].mkdir()
    rec = pycolmap.Reconstruction(model)
    for cam in rec.cameras.values():
        cam.rescale(factor)
    for img in rec.images.values():
        for p in img.points2D:
            p.xy = p.xy * factor
    rec.write(out[0])
    for f in sorted(images.iterdir()):
        im = cv2.imread(str(f), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        size = (round(im.shape[1] * factor), round(im.shape[0] * factor))
        jpeg = [cv2.IMWRITE_JPEG_QUALITY, 95] if f.suffix.lower() in (".jpg", ".jpeg") else []
        cv2.imwrite(str(out[1] / f.name), cv2.resize(im, size, interpolation=cv2.INTER_CUBIC), jpeg)
    shutil.copy(database, out[2])
    S = np.diag([factor, factor, 1.0])  # x_new = S x_old (homogeneous)
    Si = np.linalg.inv(S)
    db = pycolmap.Database.open(out[2])
    try:
        for cam in db.read_all_cameras():
            cam.rescale(factor)
            db.update_camera(cam)
        for img in db.read_all_images():
            kp = db.read_keypoints(img.image_id).copy()
            # x, y and the affine shape (6 columns) or the scale (4 columns: x, y, scale, orientation)
            kp[:, :kp.shape[1] if kp.shape[1] != 4 else 3] *= factor
            db.update_keypoints(img.image_id, kp.astype(np.float32))
        pair_ids, geoms = db.read_two_view_geometries()
        for pair_id, g in zip(pair_ids, geoms):
            if g.F is not None:
                g.F = Si.T @ g.F @ Si
            if g.H is not None:
                g.H = S @ g.H @ Si
            db.update_two_view_geometry(*pycolmap.pair_id_to_image_pair(pair_id), g)
    finally:
        db.close()
    (dest / "complete").touch()
    return out


def one_camera(paths: tuple[Path, Path, Path], dest: Path,
               size: tuple[int, int] | None = None) -> tuple[Path, Path, Path]:
    """The capture in ``dest`` (made once) as a user with ``single_camera`` gets it: the images of the
    model of ``size`` (default: the most common) on one SIMPLE_RADIAL camera at COLMAP's default
    prior (focal length 1.2 x the longest side), the database's keypoints and verified pairs
    between them, and pycolmap's incremental mapper (its largest model). The images folder is the
    capture's own: the model names only its images of that size."""
    model, images, database = paths
    out = dest / "sparse" / "0", images, dest / "database.db"
    if (dest / "complete").exists():
        return out
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    rec = pycolmap.Reconstruction(model)
    sizes = {im.name: (rec.cameras[im.camera_id].width, rec.cameras[im.camera_id].height)
             for im in rec.images.values() if im.has_pose}
    size = size or max(set(sizes.values()), key=list(sizes.values()).count)
    names = sorted(n for n, s in sizes.items() if s == size)
    cam = pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=size[0], height=size[1],
                          params=[1.2 * max(size), size[0] / 2, size[1] / 2, 0.0])
    kps, pairs = read_db(database)
    ids = {n: k + 1 for k, n in enumerate(names)}
    write_db(out[2], {n: cam for n in names}, ids, kps,
             [(a, b, g) for a, b, g in pairs if a in ids and b in ids])
    with native_stderr_to(dest / "mapper.log"):
        models = pycolmap.incremental_mapping(str(out[2]), str(images), str(dest / "sparse"))
    if not models:
        raise RuntimeError(f"the incremental mapper found no model for {model} (see {dest / 'mapper.log'})")
    best = max(models.values(), key=lambda r: r.num_reg_images())
    shutil.rmtree(dest / "sparse")
    out[0].mkdir(parents=True)
    best.write(out[0])
    (dest / "complete").touch()
    return out


OVERFIT_FOCAL, OVERFIT_K = 0.08, 0.03  # per-image focal length off by up to 8 %, radial k up to +-0.03


def overfitted(root: Path, seed: int = 0) -> Path:
    """The bundled SfM model with one SIMPLE_RADIAL camera per image, each off the true camera
    by a known amount (focal length, principal point at the image centre, radial distortion),
    and every pose fitted to its own wrong camera on the model's 2D-3D observations (robust
    absolute pose): what a per-image SfM leaves (real capture tank: focal lengths 389-4897 px
    for one camera). The images and the database's keypoints and matches are the bundled ones."""
    rng = np.random.default_rng(seed)
    src = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    kps, pairs = read_bundled_db()
    shutil.copytree(BUNDLED / "images", root / "images")
    rec, cameras, ids = pycolmap.Reconstruction(), {}, {}
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.random_seed = 0
    for image in sorted(src.images.values(), key=lambda im: im.name):
        cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=320, height=240, params=[
            TRUE.params[0] * (1 + rng.uniform(-OVERFIT_FOCAL, OVERFIT_FOCAL)), 160.0, 120.0,
            rng.uniform(-OVERFIT_K, OVERFIT_K)])
        cam.camera_id = image.image_id
        obs = [(p.xy, src.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
        uv, xyz = (np.array(v, dtype=np.float64) for v in zip(*obs))
        pose = pycolmap.estimate_and_refine_absolute_pose(uv, xyz, cam, opts)["cam_from_world"]
        rec.add_camera_with_trivial_rig(cam)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=image.name, camera_id=cam.camera_id,
                                                        image_id=image.image_id), pose)
        cameras[image.name], ids[image.name] = cam, image.image_id
    write_db(root / "database.db", cameras, ids, kps, pairs)
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(root / "sparse" / "0"))
    (root / "gt").mkdir()
    pycolmap.Reconstruction(str(BUNDLED / "gt")).write_binary(str(root / "gt"))
    return root


RIG_FRAMES = slice(0, None, 3)  # every third bundled view is a frame: 8 frames
RIG_SENSORS = (  # rig_from_sensor of each non-reference sensor: (rotation vector, centre in the rig), exact
    (np.radians([2.0, 8.0, 0.0]), np.array([-0.3, 0.0, 0.0])),
    (np.radians([-3.0, -8.0, 3.0]), np.array([0.3, 0.05, 0.02])),
)


def _make_scene_module():
    """examples/make_scene.py (its ray tracer and the bundled scene's textures), imported by path."""
    path = BUNDLED.parent / "make_scene.py"
    spec = importlib.util.spec_from_file_location("make_scene", path)
    ms = importlib.util.module_from_spec(spec)
    sys.modules["make_scene"] = ms  # the render pool pickles its functions by module name
    spec.loader.exec_module(ms)
    return ms


@cached
def rig(root: Path, sensors: int = 3) -> Path:
    """The bundled scene seen by a rig of ``sensors`` (2 or 3) cameras, one COLMAP 4 frame per
    instant: the reference sensor at every third bundled view (its images are the bundled ones),
    the others at exact sensor_from_rig offsets (:data:`RIG_SENSORS`), rendered by the same ray
    tracer. Each sensor is its own PINHOLE camera (the true one); keypoints and verified matches
    from COLMAP's SIFT on the rendered images; frame poses perturbed like the other variants'."""
    ms = _make_scene_module()
    rng = np.random.default_rng(ms.SEED)
    tex, bgtex = ms.SolidTexture(rng, kmin=ms.OBJ_K[0], kmax=ms.OBJ_K[1]), ms.SolidTexture(rng)
    refs = ms.make_poses(rng)[RIG_FRAMES]
    sensor_from_rig = [pycolmap.Rigid3d()] + [
        pycolmap.Rigid3d(pycolmap.Rotation3d(r), t).inverse() for r, t in RIG_SENSORS[:sensors - 1]]
    gt = pycolmap.Reconstruction()
    the_rig = pycolmap.Rig(rig_id=1)
    for s in range(sensors):
        cam = pycolmap.Camera(TRUE.todict())
        cam.camera_id = s + 1
        gt.add_camera(cam)
        if s == 0:
            the_rig.add_ref_sensor(cam.sensor_id)
        else:
            the_rig.add_sensor(cam.sensor_id, sensor_from_rig[s])
    gt.add_rig(the_rig)
    jobs, names, copies = [], [], {}
    bundled = sorted(p.name for p in (BUNDLED / "images").iterdir())[RIG_FRAMES]
    for f, (R, C) in enumerate(refs):
        frame = pycolmap.Frame(frame_id=f + 1, rig_id=1)
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ C)
        images = []
        for s in range(sensors):
            name = f"frame{f:02d}_cam{s}.png"
            image = pycolmap.Image(name=name, camera_id=s + 1, image_id=f * sensors + s + 1, frame_id=f + 1)
            frame.add_data_id(image.data_id)
            images.append(image)
            if s == 0:  # the reference sensor sits where a bundled view was rendered
                copies[name] = bundled[f]
                continue
            pose = sensor_from_rig[s] * frame.rig_from_world
            jobs.append((pose.rotation.matrix(), pose.inverse().translation))
            names.append(name)
        gt.add_frame(frame)
        for image in images:
            gt.add_image(image)
    (root / "images").mkdir(parents=True)
    pool = multiprocessing.get_context("fork").Pool(2)
    pixels = pool.starmap(ms.render, [(R, C, tex, bgtex) for R, C in jobs])
    pool.close()
    pool.join()
    for name, img in zip(names, pixels):
        cv2.imwrite(str(root / "images" / name), img[:, :, ::-1])
    for name, src in copies.items():
        shutil.copyfile(BUNDLED / "images" / src, root / "images" / name)
    with tempfile.TemporaryDirectory() as tmp, native_stderr_to(Path(tmp) / "log"):  # SIFT, verified matches
        scratch = Path(tmp) / "db"
        extract = pycolmap.FeatureExtractionOptions(num_threads=1, use_gpu=False)
        pycolmap.extract_features(scratch, root / "images", camera_mode=pycolmap.CameraMode.SINGLE,
                                  extraction_options=extract, device=pycolmap.Device.cpu)
        pycolmap.match_exhaustive(scratch, matching_options=pycolmap.FeatureMatchingOptions(num_threads=1,
                                                                                           use_gpu=False),
                                  device=pycolmap.Device.cpu)
        kps, pairs = read_db(scratch)
    db = pycolmap.Database.open(str(root / "database.db"))
    try:
        for cam in gt.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        db.write_rig(the_rig, use_rig_id=True)
        for frame in gt.frames.values():
            db.write_frame(frame, use_frame_id=True)
        ids = {}
        for image in gt.images.values():
            db.write_image(image, use_image_id=True)
            db.write_keypoints(image.image_id, kps[image.name].astype(np.float32))
            ids[image.name] = image.image_id
        for a, b, g in pairs:
            db.write_two_view_geometry(ids[a], ids[b], g)
    finally:
        db.close()
    return finish(root, gt)
