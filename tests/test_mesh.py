"""`colporf mesh`: the refined field's surface against the bundled scene's exact geometry, the
files it writes, and its errors.

Geometry: the mesh of a 500-iteration joint stage run (256 rays an iteration) on the default refine's output
(``--no-feature-stage``, seed 0; by default the joint stage, which trains the field, does not run
on CPU: conftest's ``default_refine`` has no field, and `colporf mesh` of it says to rerun with
--iters) is put into the ground-truth frame by a Sim(3) (Umeyama) from the refined cameras' centres
to the gt ones (by name), and compared with points of the exact scene that some gt camera sees
(2 x 2 rays per gt pixel, cast with examples/make_scene.py's ``trace``): mesh -> gt from
area-uniform mesh samples in the objects' region (|xy| <= 1, z >= -0.05), gt -> mesh from
area-uniform seen points, exactly to the triangles. Distances are fractions of the scene radius,
1.0 = the ground disk's radius in the gt frame; the Chamfer distance is the mean of the two means.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import shutil
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pycolmap
import pytest
import torch
from PIL import Image

from colporf.colmap.writer import align_centres
from colporf.config import FieldConfig
from colporf.porf.fields.sdf import SceneField
from colporf.porf.mesh import extract_mesh, load_field
from conftest import BUNDLED, run_cli, tree_hashes

SEED = 0
SCENE_RADIUS = 1.0  # the ground disk's radius (gt units)
SAMPLES = 200_000
# Measured in three runs of this budget (the default refine with 500 iterations, the default before
# 2026-12-19; mesh at resolution 256) with the code of 2026-12-15: mesh->gt 0.057-0.062, gt->mesh 0.073,
# mean 0.065-0.067 of the radius; with the code of 2026-12-19, one run: 0.071, 0.086, mean 0.078; the
# joint stage alone on the default refine's output (this fixture), one run: 0.067, 0.094, mean 0.081; on
# 2026-12-22, one run each: 512 rays 0.057, 0.079, mean 0.068; 256 rays (this fixture, half the time)
# 0.043, 0.066, mean 0.055; 128 rays 0.086, 0.138, mean 0.112 (too few). The target is 0.01: the
# default field is still a soft shell around the objects after 500 iterations (NeuS sharpness s ~ 18).
# The bound is the measured value with a margin, so a regression shows (0.09 before 2026-12-22).
CHAMFER_BOUND = 0.08


def make_scene():
    spec = importlib.util.spec_from_file_location("make_scene", BUNDLED.parent / "make_scene.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def centres(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {im.name: im.projection_center() for im in rec.images.values() if im.has_pose}


def visible_surface() -> o3d.geometry.PointCloud:
    """Points of the exact scene (ground disk and objects) that the gt cameras see (~0.005 apart in each view)."""
    scene, gt = make_scene(), pycolmap.Reconstruction(str(BUNDLED / "gt"))
    pts = []
    for image in gt.images.values():
        cam = gt.cameras[image.camera_id]
        u, v = np.meshgrid(np.arange(0, cam.width, 0.5) + 0.25, np.arange(0, cam.height, 0.5) + 0.25)
        xy = cam.cam_from_img(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
        w_from_c = image.cam_from_world().inverse()
        d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ w_from_c.rotation.matrix().T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(np.asarray(w_from_c.translation), d.shape).copy()
        t, _, idx = scene.trace(o, d)
        pts.append(o[idx >= 0] + t[idx >= 0, None] * d[idx >= 0])
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))


def sample_surface(verts: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n area-uniform points on a triangle mesh."""
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(faces), n, p=area / area.sum())
    a, b = rng.random((2, n, 1))
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tri[pick]
    return t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])


@pytest.fixture(scope="module")
def meshed(default_refine: dict, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """`colporf mesh` (default resolution) on 500 joint iterations of 256 rays from the default refine's output."""
    assert default_refine["result"].exit_code == 0, default_refine["result"].stderr
    no_field = run_cli("mesh", default_refine["out"], "-q")  # the CPU default trains no field: the error says so
    assert no_field.exit_code == 1 and "rerun that refine with --iters 500" in no_field.stderr
    project, out = default_refine["project"], tmp_path_factory.mktemp("mesh") / "out"
    # the joint stage alone (the CPU default with --no-feature-stage: 500 iterations) from the refined
    # cameras, so the feature stage does not run a second time; 256 rays (the default's half: as good here)
    trained = run_cli("refine", default_refine["out"], project / "images", "--database", project / "database.db",
                      "-o", out, "--no-feature-stage", "--device", "cpu", "--set", "render.rays=256", "-q")
    assert trained.exit_code == 0, trained.stderr
    assert (out / "field.pt").is_file()
    before = tree_hashes(out)
    t0 = time.perf_counter()
    result = run_cli("mesh", out, "-q")
    return {"result": result, "out": out, "before": before, "seconds": time.perf_counter() - t0}


def test_mesh_is_close_to_the_exact_scene(meshed: dict):
    assert meshed["result"].exit_code == 0, meshed["result"].stderr
    mesh = o3d.io.read_triangle_mesh(str(meshed["out"] / "mesh.ply"))
    refined = centres(pycolmap.Reconstruction(str(meshed["out"])))
    gt = centres(pycolmap.Reconstruction(str(BUNDLED / "gt")))
    names = sorted(set(refined) & set(gt))
    sim = align_centres(np.stack([refined[n] for n in names]), np.stack([gt[n] for n in names]), robust=False)
    verts = np.asarray(mesh.vertices) @ (sim.scale * sim.rotation.matrix()).T + np.asarray(sim.translation)

    rng = np.random.default_rng(SEED)
    seen = visible_surface()
    dense = seen.voxel_down_sample(0.002)  # mesh -> gt: nearest of these, < 0.002 off the true surface
    even = np.asarray(seen.voxel_down_sample(0.01).points)  # gt -> mesh: ~area-uniform over the seen surface
    pts = sample_surface(verts, np.asarray(mesh.triangles), SAMPLES, rng)
    pts = pts[(np.linalg.norm(pts[:, :2], axis=1) <= 1.0) & (pts[:, 2] >= -0.05)]  # the objects' region

    to_gt = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).compute_point_cloud_distance(dense))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(
        o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), mesh.triangles)))
    to_mesh = scene.compute_distance(o3d.core.Tensor(even.astype(np.float32))).numpy()  # exact, to the triangles
    accuracy, completeness = to_gt.mean() / SCENE_RADIUS, to_mesh.mean() / SCENE_RADIUS
    chamfer = 0.5 * (accuracy + completeness)
    print(f"mesh in {meshed['seconds']:.1f} s, {len(mesh.vertices)} vertices; Chamfer (fraction of the scene radius) "
          f"mesh->gt {accuracy:.4f} (median {np.median(to_gt):.4f}), gt->mesh {completeness:.4f} "
          f"(median {np.median(to_mesh):.4f}), mean {chamfer:.4f}; target 0.01")
    assert chamfer <= CHAMFER_BOUND


def test_mesh_files_are_written_and_nothing_else_changes(meshed: dict):
    assert meshed["result"].exit_code == 0, meshed["result"].stderr
    out = meshed["out"]
    assert "mesh written to" in meshed["result"].stdout
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(mesh.triangles) > 10_000 and mesh.has_vertex_colors() and mesh.has_vertex_normals()
    colours = np.asarray(mesh.vertex_colors)
    assert colours.min() >= 0 and colours.max() <= 1 and colours.std(0).min() > 0.02  # not one flat colour
    with Image.open(out / "mesh.png") as png:
        assert png.format == "PNG" and png.mode == "RGB" and png.width > png.height > 100
        pixels = np.asarray(png)
    assert pixels.std() > 10  # something was drawn
    after = tree_hashes(out)
    assert {k: v for k, v in after.items() if k not in ("mesh.ply", "mesh.png")} == meshed["before"]
    assert set(after) - set(meshed["before"]) == {"mesh.ply", "mesh.png"}  # no temporary file left


def save_field_file(path: Path, field: SceneField, conf: FieldConfig, centre: np.ndarray, scale: float,
                    sim_scale: float = 1.0, sim_translation: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    """A field.pt as ``colporf refine`` writes it, with a Sim(3) without rotation."""
    torch.save({"field_config": dataclasses.asdict(conf), "state": field.state_dict(),
                "centre": centre.tolist(), "scale": scale,
                "sim": {"scale": sim_scale, "rotation": np.eye(3).tolist(), "translation": list(sim_translation)},
                "joint_kept": True}, path)


def synthetic_field(path: Path, radius: float, centre: np.ndarray, scale: float, **sim) -> None:
    """A field.pt holding the untrained grid field: exactly the sphere |x_norm| = radius."""
    conf = FieldConfig(sphere_radius=radius)
    save_field_file(path, SceneField(conf), conf, centre, scale, **sim)


def test_sphere_field_lands_where_the_frames_say(tmp_path: Path):
    centre = np.array([0.2, -0.1, 0.3])
    synthetic_field(tmp_path / "field.pt", 0.5, centre, 1.5, sim_scale=2.0, sim_translation=(0.5, 0.0, 0.0))
    mesh = extract_mesh(tmp_path / "field.pt", resolution=64)
    x_norm = ((np.asarray(mesh.vertices) - [0.5, 0.0, 0.0]) / 2.0 - centre) / 1.5
    assert np.abs(np.linalg.norm(x_norm, axis=1) - 0.5).max() < 1e-3
    normals = np.asarray(mesh.vertex_normals)
    assert ((normals * x_norm).sum(1) > 0).all()  # outward


@pytest.mark.parametrize("kind", ["grid", "triplane", "mlp"])
def test_trained_field_round_trips(tmp_path: Path, kind: str):
    """Every field kind loads strictly and evaluates as saved at the end of training (all levels
    on: the level mask is a non-persistent buffer), weight-norm parametrisations included."""
    torch.manual_seed(SEED)
    conf = FieldConfig(kind=kind)
    saved = SceneField(conf)
    saved.set_progress(1.0)
    with torch.no_grad():
        for p in saved.parameters():
            p.add_(0.01 * torch.randn_like(p))
    save_field_file(tmp_path / "field.pt", saved, conf, np.zeros(3), 1.0)
    loaded = load_field(tmp_path / "field.pt").field
    y = torch.rand(256, 3) * 2 - 1
    with torch.no_grad():
        (sdf_s, feat_s), (sdf_l, feat_l) = saved.sdf(y), loaded.sdf(y)
        assert torch.equal(sdf_s, sdf_l)
        assert torch.equal(saved.colour(feat_s, y, y), loaded.colour(feat_l, y, y))


def project_dir(dst: Path) -> Path:
    """A folder like a refine's output but with a chosen field.pt: the bundled SfM model."""
    dst.mkdir()
    for f in (BUNDLED / "sparse" / "0").iterdir():
        shutil.copyfile(f, dst / f.name)
    return dst


def test_mesh_of_a_synthetic_field_via_the_cli(tmp_path: Path):
    out = project_dir(tmp_path / "out")
    rec = pycolmap.Reconstruction(str(out))
    pts = np.stack([p.xyz for p in rec.points3D.values()])
    synthetic_field(out / "field.pt", 0.5, np.median(pts, 0), 1.0)
    result = run_cli("mesh", out, "--resolution", "48", "-q")
    assert result.exit_code == 0, result.stderr
    assert o3d.io.read_triangle_mesh(str(out / "mesh.ply")).has_vertex_colors()
    with Image.open(out / "mesh.png") as png:
        assert np.asarray(png).std() > 10


def write_garbage(p: Path) -> None:
    (p / "field.pt").write_bytes(b"\x80\x04not a pickle at all" * 10)


def write_truncated(p: Path) -> None:
    synthetic_field(p / "field.pt", 0.5, np.zeros(3), 1.0)
    data = (p / "field.pt").read_bytes()
    (p / "field.pt").write_bytes(data[: len(data) // 2])


def write_empty_surface(p: Path) -> None:
    synthetic_field(p / "field.pt", -0.5, np.zeros(3), 1.0)  # |x| + 0.5 > 0: no zero level set


def write_wrong_state(p: Path) -> None:
    synthetic_field(p / "field.pt", 0.5, np.zeros(3), 1.0)
    data = torch.load(p / "field.pt", weights_only=True)
    data["field_config"]["resolutions"] = [16, 32]
    torch.save(data, p / "field.pt")


@pytest.mark.parametrize("breakage", [None, write_garbage, write_truncated, write_empty_surface, write_wrong_state],
                         ids=["no-field", "garbage", "truncated", "empty-surface", "wrong-state"])
def test_bad_field_is_one_error_line(tmp_path: Path, breakage):
    out = project_dir(tmp_path / "out")
    if breakage is not None:
        breakage(out)
    before = tree_hashes(out)
    result = run_cli("mesh", out, "--resolution", "32")
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("colporf: error:"), result.stderr
    assert tree_hashes(out) == before  # nothing written, nothing left behind


def test_missing_folder_is_one_error_line(tmp_path: Path):
    result = run_cli("mesh", tmp_path / "nope")
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("colporf: error:") and "Traceback" not in result.output
