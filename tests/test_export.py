"""colporf export: every format read back the way its tool reads it, checked against COLMAP.

The readers here follow the tools' own conventions, written independently of colporf.export:
NeuS/IDR (``P = world_mat @ scale_mat`` split by OpenCV's decomposeProjectionMatrix, as their
``load_K_Rt_from_P`` does; rays through integer pixel coordinates), nerfstudio and instant-ngp
(OpenGL camera-to-world, OPENCV distortion applied here in numpy; pixel centres at +0.5). The 3D
points of the model are projected with the exported cameras and compared with COLMAP's own
projections. For undistorted exports the images themselves are checked: a scene of Gaussian dots
drawn at COLMAP's projections through a strongly distorted camera, measured again (sub-pixel
centroids) in the exported images where the exported cameras say they are.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from conftest import BUNDLED, run_cli, tree_hashes
from variants import DISTORTION

SIGMA = 1.2  # px: the dots' Gaussian
WINDOW = 4  # px: half size of the window a dot's centroid is measured in


def colmap_projections(rec: pycolmap.Reconstruction, image_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(xyz, uv) of the model's points in front of the camera and inside the image, by COLMAP."""
    image = rec.images[image_id]
    cam = rec.cameras[image.camera_id]
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    x_cam = xyz @ image.cam_from_world().rotation.matrix().T + image.cam_from_world().translation
    front = x_cam[:, 2] > 1e-6
    uv = cam.img_from_cam(x_cam[front])
    inside = np.all((uv > 0) & (uv < [cam.width, cam.height]), axis=1)
    return xyz[front][inside], uv[inside]


def opencv_distort(x: np.ndarray, p: dict) -> np.ndarray:
    """nerfstudio's / instant-ngp's OPENCV model on normalised coordinates [N x 2]."""
    r2 = (x ** 2).sum(1)
    radial = 1 + r2 * (p.get("k1", 0) + r2 * (p.get("k2", 0) + r2 * (p.get("k3", 0) + r2 * p.get("k4", 0))))
    xy = x[:, 0] * x[:, 1]
    p1, p2 = p.get("p1", 0), p.get("p2", 0)
    dx = 2 * p1 * xy + p2 * (r2 + 2 * x[:, 0] ** 2)
    dy = p1 * (r2 + 2 * x[:, 1] ** 2) + 2 * p2 * xy
    return np.stack([x[:, 0] * radial + dx, x[:, 1] * radial + dy], 1)


def transforms_project(meta: dict, frame: dict, xyz: np.ndarray) -> np.ndarray:
    """Pixels (pixel centres at +0.5) of COLMAP-world points under one frame of a transforms.json."""
    p = {**meta, **frame}
    A = np.array(meta["applied_transform"])  # COLMAP world -> the file's world
    x = xyz @ A[:, :3].T + A[:, 3]
    c2w = np.array(frame["transform_matrix"])
    x_gl = (x - c2w[:3, 3]) @ c2w[:3, :3]  # inverse of a rotation + translation
    x_cv = x_gl * [1, -1, -1]
    d = opencv_distort(x_cv[:, :2] / x_cv[:, 2:], p)
    return d * [p["fl_x"], p["fl_y"]] + [p["cx"], p["cy"]]


def neus_cameras(npz: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(K, camera-to-world in the unit-sphere frame, scale_mat) per index, as NeuS loads them."""
    data = np.load(npz)
    out, i = [], 0
    while f"world_mat_{i}" in data:
        scale = data[f"scale_mat_{i}"]
        P = (data[f"world_mat_{i}"] @ scale)[:3, :4]
        K, R, t = cv2.decomposeProjectionMatrix(P)[:3]
        pose = np.eye(4)
        pose[:3, :3] = R.T
        pose[:3, 3] = (t[:3] / t[3])[:, 0]
        out.append((K / K[2, 2], pose, scale))
        i += 1
    return out


def neus_project(K: np.ndarray, pose: np.ndarray, scale: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Pixels in NeuS's convention (integer coordinates are pixel centres)."""
    x_n = (xyz - scale[:3, 3]) / scale[0, 0]
    x_cam = (x_n - pose[:3, 3]) @ pose[:3, :3]
    uv = x_cam @ K.T
    return uv[:, :2] / uv[:, 2:]


def export(model: Path, images: Path, out: Path, fmt: str, *extra: str) -> None:
    res = run_cli("export", str(model), str(images), "-o", str(out), "--format", fmt, "-q", *extra)
    assert res.exit_code == 0, res.stderr


def check_transforms(out: Path, rec: pycolmap.Reconstruction) -> tuple[dict, float]:
    """Max reprojection difference (px) of a transforms.json export against COLMAP."""
    meta = json.loads((out / "transforms.json").read_text())
    frames = {f["colmap_im_id"]: f for f in meta["frames"]}
    assert set(frames) == set(rec.reg_image_ids())
    worst = 0.0
    for image_id, frame in frames.items():
        assert (out / frame["file_path"]).is_file()
        xyz, uv = colmap_projections(rec, image_id)
        worst = max(worst, float(np.abs(transforms_project(meta, frame, xyz) - uv).max()))
    return meta, worst


def round_trip(model: Path, images: Path, out: Path, fmt: str, rec: pycolmap.Reconstruction, scene: str) -> dict:
    """Export a transforms.json format and check it within 0.01 px of COLMAP; its contents."""
    export(model, images, out, fmt)
    meta, worst = check_transforms(out, rec)
    print(f"{scene} {fmt}: max reprojection difference {worst:.2e} px")
    assert worst < 0.01, (fmt, worst)
    return meta


def check_neus(out: Path, rec: pycolmap.Reconstruction) -> float:
    """Max difference (px) of the NeuS cameras' projections against COLMAP's camera without its
    distortion (what the images were undistorted into), in the exported (cropped) images."""
    index = json.loads((out / "cameras.json").read_text())
    w, h = index["size"]
    cams = neus_cameras(out / "cameras_sphere.npz")
    assert len(cams) == len(index["frames"]) == rec.num_reg_images()
    by_name = {im.name: im for im in rec.images.values()}
    worst = 0.0
    for k, ((K, pose, scale), frame) in enumerate(zip(cams, index["frames"])):
        assert frame["file"] == f"image/{k:06d}.png"  # NeuS pairs world_mat_k with the k-th of sorted image/*.png
        img = cv2.imread(str(out / frame["file"]))
        assert img.shape[:2] == (h, w)
        mask = cv2.imread(str(out / "mask" / Path(frame["file"]).name), cv2.IMREAD_GRAYSCALE)
        assert mask.shape == (h, w) and set(np.unique(mask)) <= {0, 255}
        assert abs((mask == 255).mean() - frame["valid_fraction"]) < 1e-4
        image = by_name[frame["name"]]
        c = rec.cameras[image.camera_id]
        pin = pycolmap.Camera(model="PINHOLE", width=c.width, height=c.height, params=[
            c.focal_length_x, c.focal_length_y, c.principal_point_x, c.principal_point_y])
        xyz, _ = colmap_projections(rec, image.image_id)
        x_cam = xyz @ image.cam_from_world().rotation.matrix().T + image.cam_from_world().translation
        expected = pin.img_from_cam(x_cam)
        if frame["turned_clockwise"]:  # the image turned 90 degrees clockwise: (u, v) -> (height - v, u)
            expected = np.stack([c.height - expected[:, 1], expected[:, 0]], 1)
        expected -= 0.5 + np.array(frame["crop"])  # COLMAP's pixel corners -> NeuS's pixel centres
        worst = max(worst, float(np.abs(neus_project(K, pose, scale, xyz) - expected).max()))
    return worst


def test_bundled_scene_round_trips(tmp_path: Path):
    """All three formats on the bundled scene (one SIMPLE_RADIAL camera): < 0.01 px."""
    model, images = BUNDLED / "sparse" / "0", BUNDLED / "images"
    before = tree_hashes(BUNDLED)
    rec = pycolmap.Reconstruction(str(model))
    for fmt in ("nerfstudio", "instant-ngp"):
        meta = round_trip(model, images, tmp_path / fmt, fmt, rec, "bundled")
        assert "fl_x" in meta and "k1" in meta and "fl_x" not in meta["frames"][0]  # one camera: shared
    ns = json.loads((tmp_path / "nerfstudio" / "transforms.json").read_text())
    assert ns["camera_model"] == "OPENCV"
    assert np.allclose(ns["applied_transform"], [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0]])
    ply = (tmp_path / "nerfstudio" / ns["ply_file_path"]).read_bytes()
    assert f"element vertex {len(rec.points3D)}\n".encode() in ply[:300]
    ngp = json.loads((tmp_path / "instant-ngp" / "transforms.json").read_text())
    # instant-ngp: x_ngp = x * scale + offset; the sphere of interest and the cameras inside its cube
    A = np.array(ngp["applied_transform"])
    pts = np.array([p.xyz for p in rec.points3D.values()]) @ A[:, :3].T + A[:, 3]
    assert np.mean(np.linalg.norm(pts, axis=1) < 1) > 0.2  # the objects; the rest is the ground around them
    centres = np.array([f["transform_matrix"] for f in ngp["frames"]])[:, :3, 3]
    assert np.linalg.norm(centres, axis=1).min() > 1  # cameras outside the unit sphere, twice inside the cube
    assert np.all(2 * np.abs(centres * ngp["scale"]) <= ngp["aabb_scale"] / 2) and ngp["offset"] == [0.5] * 3
    up = np.array([f["transform_matrix"] for f in ngp["frames"]])[:, :3, 1].mean(0)
    assert up[2] / np.linalg.norm(up) > 0.999  # the mean camera up is +z

    export(model, images, tmp_path / "neus", "neus")
    worst = check_neus(tmp_path / "neus", rec)
    print(f"bundled neus: max reprojection difference {worst:.2e} px")
    assert worst < 0.01
    assert tree_hashes(BUNDLED) == before


def dot_project(root: Path, seed: int = 0) -> tuple[Path, Path, dict[str, np.ndarray]]:
    """The bundled model's poses and points with a strongly distorted OPENCV camera per image
    (focal lengths scattered by 2 %, every fourth image portrait, as phones mix them), and images of
    Gaussian dots drawn exactly where COLMAP projects well-separated 3D points (returned by image
    name)."""
    rng = np.random.default_rng(seed)
    src = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    rec = pycolmap.Reconstruction()
    for k, image in enumerate(sorted(src.images.values(), key=lambda im: im.name)):
        f = 300.0 * (1 + rng.uniform(-0.02, 0.02))
        w, h, cx, cy = (240, 320, 119.0, 161.5) if k % 4 == 3 else (320, 240, 161.5, 119.0)
        cam = pycolmap.Camera(model="OPENCV", width=w, height=h, params=[f, f * 1.001, cx, cy, *DISTORTION])
        cam.camera_id = image.image_id
        rec.add_camera_with_trivial_rig(cam)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=image.name, camera_id=cam.camera_id,
                                                        image_id=image.image_id), image.cam_from_world())
    for p in src.points3D.values():
        rec.add_point3D(p.xyz, pycolmap.Track(), p.color)
    (root / "sparse").mkdir(parents=True)
    rec.write_binary(str(root / "sparse"))
    (root / "images").mkdir()
    drawn = {}
    for image_id in rec.reg_image_ids():
        cam = rec.cameras[rec.images[image_id].camera_id]
        size = np.array([cam.width, cam.height])
        xyz, uv = colmap_projections(rec, image_id)
        chosen: list[int] = []
        for k in rng.permutation(len(uv)):
            if np.all((uv[k] > 8) & (uv[k] < size - 8)) and all(np.linalg.norm(uv[k] - uv[c]) > 12 for c in chosen):
                chosen.append(k)
        vv, uu = np.mgrid[0:cam.height, 0:cam.width] + 0.5
        img = np.zeros((cam.height, cam.width))
        for q in uv[chosen]:
            img += np.exp(-((uu - q[0]) ** 2 + (vv - q[1]) ** 2) / (2 * SIGMA ** 2))
        name = rec.images[image_id].name
        assert name.endswith(".png")  # lossless
        cv2.imwrite(str(root / "images" / name), np.repeat(np.round(255 * img.clip(0, 1))[..., None], 3, 2).astype(np.uint8))
        drawn[name] = xyz[chosen]
    return root / "sparse", root / "images", drawn


def centroid_errors(img: np.ndarray, predicted: np.ndarray, centre_offset: float) -> np.ndarray:
    """Distances (px) between predicted dot positions and the dots' centroids in ``img``
    (``centre_offset``: the coordinate of pixel 0's centre, 0.5 for COLMAP, 0 for NeuS)."""
    grey = img[..., 0].astype(np.float64)
    h, w = grey.shape
    errs = []
    for q in predicted:
        c = np.round(q - centre_offset).astype(int)
        if np.any(c < WINDOW + 1) or c[0] >= w - WINDOW - 1 or c[1] >= h - WINDOW - 1:
            continue
        win = grey[c[1] - WINDOW:c[1] + WINDOW + 1, c[0] - WINDOW:c[0] + WINDOW + 1]
        if win.max() < 128:  # no dot there (a point that was not drawn)
            continue
        ys, xs = np.mgrid[-WINDOW:WINDOW + 1, -WINDOW:WINDOW + 1]
        m = win.sum()
        centroid = c + centre_offset + np.array([(win * xs).sum() / m, (win * ys).sum() / m])
        errs.append(np.linalg.norm(centroid - q))
    return np.array(errs)


@pytest.fixture(scope="module")
def dots(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, np.ndarray]]:
    return dot_project(tmp_path_factory.mktemp("dots"))


def test_distorted_cameras_round_trip_with_their_distortion(dots: tuple, tmp_path: Path):
    """nerfstudio and instant-ngp keep OPENCV distortion; per-frame intrinsics (and sizes) for
    per-image cameras."""
    model, images, _ = dots
    rec = pycolmap.Reconstruction(str(model))
    for fmt in ("nerfstudio", "instant-ngp"):
        meta = round_trip(model, images, tmp_path / fmt, fmt, rec, "distorted")
        assert "fl_x" not in meta and {"fl_x", "k1", "k2", "p1", "p2"} <= set(meta["frames"][0])
        assert meta["frames"][0]["k1"] == DISTORTION[0]


def dot_errors_neus(out: Path, drawn: dict[str, np.ndarray]) -> np.ndarray:
    index = json.loads((out / "cameras.json").read_text())
    return np.concatenate([
        centroid_errors(cv2.imread(str(out / frame["file"])), neus_project(K, pose, scale, drawn[frame["name"]]), 0.0)
        for (K, pose, scale), frame in zip(neus_cameras(out / "cameras_sphere.npz"), index["frames"])])


def test_undistorted_exports_put_the_pixels_where_their_cameras_say(dots: tuple, tmp_path: Path):
    """neus (always undistorted) and nerfstudio --undistort: every dot drawn through the distorted
    cameras is found in the exported images within 0.05 px of where the exported pinhole cameras
    project its 3D point."""
    model, images, drawn = dots
    rec = pycolmap.Reconstruction(str(model))
    base = []  # the measurement itself, in the drawn images: it must resolve far below 0.05 px
    for im in rec.images.values():
        x = drawn[im.name] @ im.cam_from_world().rotation.matrix().T + im.cam_from_world().translation
        base.append(centroid_errors(cv2.imread(str(images / im.name)), rec.cameras[im.camera_id].img_from_cam(x), 0.5))
    base = np.concatenate(base)
    print(f"drawn images: {len(base)} dots, centroid error mean {base.mean():.4f} / max {base.max():.4f} px")
    assert base.max() < 0.02
    export(model, images, tmp_path / "neus", "neus")
    errs = dot_errors_neus(tmp_path / "neus", drawn)
    print(f"distorted neus: {len(errs)} dots, centroid error mean {errs.mean():.4f} / 95 % {np.percentile(errs, 95):.4f}"
          f" / max {errs.max():.4f} px")
    assert len(errs) > 0.9 * len(base) and errs.max() < 0.05, (errs.mean(), errs.max())
    worst = check_neus(tmp_path / "neus", rec)
    print(f"distorted neus: max reprojection difference {worst:.2e} px")
    assert worst < 0.01
    frames = json.loads((tmp_path / "neus" / "cameras.json").read_text())["frames"]
    assert min(f["valid_fraction"] for f in frames) > 0.9  # barrel distortion: almost every pixel has a source
    assert sum(f["turned_clockwise"] for f in frames) == len(frames) // 4  # the portrait images, to one size

    export(model, images, tmp_path / "ns", "nerfstudio", "--undistort")
    meta = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    errs = []
    for frame in meta["frames"]:
        assert frame["file_path"].startswith("images/") and frame["k1"] == 0.0
        assert cv2.imread(str(tmp_path / "ns" / frame["mask_path"]), cv2.IMREAD_GRAYSCALE).mean() > 0.9 * 255
        img = cv2.imread(str(tmp_path / "ns" / frame["file_path"]))
        assert img.shape[:2] == (frame["h"], frame["w"])
        xyz = drawn[rec.images[frame["colmap_im_id"]].name]
        errs.append(centroid_errors(img, transforms_project(meta, frame, xyz), 0.5))
    errs = np.concatenate(errs)
    print(f"distorted nerfstudio --undistort: {len(errs)} dots, centroid error mean {errs.mean():.4f} / 95 %"
          f" {np.percentile(errs, 95):.4f} / max {errs.max():.4f} px")
    assert len(errs) > 0.9 * len(base) and errs.max() < 0.05, (errs.mean(), errs.max())


def test_export_errors_are_one_line(dots: tuple, tmp_path: Path):
    model, images, _ = dots
    out = tmp_path / "out"
    fov = tmp_path / "fov"
    rec = pycolmap.Reconstruction(str(model))
    for cam in rec.cameras.values():
        cam.model, cam.params = "FOV", [300.0, 300.0, 160.0, 120.0, 0.1]
    fov.mkdir()
    rec.write_binary(str(fov))
    cases = [
        ((str(model), str(images), "-o", str(out), "--format", "colmap"), "Invalid value for '--format'"),
        ((str(model), str(tmp_path / "none"), "-o", str(out), "--format", "nerfstudio"), "does not exist"),
        ((str(model), str(images), "-o", str(images / "x"), "--format", "neus"), "overlaps the input"),
        ((str(fov), str(images), "-o", str(out), "--format", "instant-ngp"), "add --undistort"),
    ]
    for args, message in cases:  # through the real entry point, ``python -m colporf``
        res = subprocess.run([sys.executable, "-m", "colporf", "export", *args], capture_output=True, text=True)
        assert res.returncode != 0 and message in res.stderr, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
        assert not out.exists()
    export(model, images, out, "nerfstudio")
    res = run_cli("export", str(model), str(images), "-o", str(out), "--format", "nerfstudio")
    assert res.exit_code == 1 and "already exists" in res.stderr
    export(model, images, out, "instant-ngp", "--overwrite")
    assert "aabb_scale" in json.loads((out / "transforms.json").read_text())
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_rotation_between_any_two_directions():
    """instant-ngp's up vector is turned to +z by the smallest rotation, also from straight down."""
    from colporf.export import rotation_between

    rng = np.random.default_rng(0)
    z = np.array([0.0, 0.0, 1.0])
    for a in [*rng.normal(size=(20, 3)), -z, z, np.array([0.0, 1e-9, -1.0])]:
        R = rotation_between(a, z)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(R @ (a / np.linalg.norm(a)), z, atol=1e-6), a
