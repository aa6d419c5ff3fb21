"""``colporf mesh``: the surface of a refine's trained field as a coloured, cleaned PLY + a preview.

The SDF is sampled on a regular grid over [-1, 1]^3 of the normalised frame, only inside the
unit sphere (where the contraction is the identity and the samples were dense; beyond it the
field is the coarse background). Marching cubes (scikit-image, Lewiner) gives the zero level
set; triangles that touch the sphere's cut are dropped, so the mesh ends there open instead of
closing with a false wall. Small disconnected pieces (floaters) are removed, each vertex is
coloured by the colour head seen head-on (view direction = -normal), and the vertices are put
into the refined model's world frame. The preview is a numpy z-buffer rasterisation from one of
the refined model's cameras (no display or EGL needed).
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import pycolmap
import torch
from PIL import Image
from skimage.measure import marching_cubes as skimage_mc

from .. import ColporfError, logger
from ..config import FieldConfig
from ..geometry import contract
from .fields.sdf import FIELD_FILE, SceneField

MESH_FILE, PREVIEW_FILE = "mesh.ply", "mesh.png"
OUTSIDE = 1.0  # SDF value given to grid points beyond the unit sphere: never surface
CHUNK = 1 << 17  # points per field evaluation (bounds memory, not speed)
PREVIEW_SIZE = 640  # longest side of each panel of the preview, pixels


@dataclass
class LoadedField:
    """A trained field and the map from its normalised frame to the refined model's world frame."""

    field: SceneField
    centre: np.ndarray  # [3] x_norm = (x_world - centre) / scale
    scale: float
    sim_scale: float  # x_out = s R x_world + t
    sim_rotation: np.ndarray  # [3 x 3]
    sim_translation: np.ndarray  # [3]
    joint_kept: bool

    def to_output(self, x_norm: np.ndarray) -> np.ndarray:
        return self.sim_scale * (x_norm * self.scale + self.centre) @ self.sim_rotation.T + self.sim_translation


@dataclass
class MeshOutput:
    """What ``colporf mesh`` wrote, for its one-line summary."""

    ply: Path
    png: Path
    vertices: int
    triangles: int
    seconds: float


def first_line(e: Exception) -> str:
    """An exception's message fit for one error line (torch's and COLMAP's run to several)."""
    return (str(e).strip().splitlines() or [""])[0][:200]


def load_field(path: Path) -> LoadedField:
    """Rebuild the field saved by ``colporf refine``; every way the file can be wrong is a ColporfError."""
    if not path.is_file():
        raise ColporfError(f"{path} not found (it is written by `colporf refine`)")
    try:
        with warnings.catch_warnings():  # torch warns about odd pickle headers: the error below says it
            warnings.simplefilter("ignore")
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        raise ColporfError(f"{path} is not readable (truncated, damaged, or not written by `colporf refine`)") from None
    try:
        # asdict() + torch.save turn the tuple settings (resolutions, spans) into lists
        conf = FieldConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data["field_config"].items()})
        field = SceneField(conf)
        field.load_state_dict(data["state"])
        sim = data["sim"]
        loaded = LoadedField(field, np.asarray(data["centre"], dtype=np.float64), float(data["scale"]),
                             float(sim["scale"]), np.asarray(sim["rotation"], dtype=np.float64),
                             np.asarray(sim["translation"], dtype=np.float64), bool(data["joint_kept"]))
    except Exception as e:  # missing keys, wrong types or shapes: all mean "not a usable field.pt"
        raise ColporfError(f"{path} is not a readable colporf field ({type(e).__name__}: {first_line(e)})") from None
    if (loaded.centre.shape != (3,) or loaded.sim_rotation.shape != (3, 3) or loaded.sim_translation.shape != (3,)
            or not loaded.scale > 0 or not loaded.sim_scale > 0):
        raise ColporfError(f"{path} holds an invalid normalisation or Sim(3)")
    field.set_progress(1.0)  # the level mask is not saved (a buffer of the schedule): all levels on
    field.eval()
    return loaded


def chunked(fn: Callable[[torch.Tensor], torch.Tensor], x: np.ndarray) -> np.ndarray:
    """fn over float32 points [P x 3] in chunks, without autograd state kept."""
    out = []
    with torch.no_grad():
        for i in range(0, len(x), CHUNK):
            out.append(fn(torch.from_numpy(np.ascontiguousarray(x[i:i + CHUNK], dtype=np.float32))).numpy())
    return np.concatenate(out) if out else np.zeros((0,), np.float32)


def sdf_volume(field: SceneField, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """SDF on a resolution^3 grid over [-1, 1]^3 (axis order x, y, z), OUTSIDE beyond the unit
    sphere, and that mask; evaluated slab by slab so only the sphere's points are computed."""
    lin = np.linspace(-1.0, 1.0, resolution, dtype=np.float32)
    yy, zz = np.meshgrid(lin, lin, indexing="ij")
    vol = np.full((resolution,) * 3, OUTSIDE, dtype=np.float32)
    outside = np.ones_like(vol, dtype=bool)
    slabs = max(1, CHUNK // resolution**2)
    for i0 in range(0, resolution, slabs):
        xs = lin[i0:i0 + slabs]
        pts = np.stack(np.broadcast_arrays(xs[:, None, None], yy[None], zz[None]), -1)
        inside = (pts**2).sum(-1) <= 1.0
        vol[i0:i0 + len(xs)][inside] = chunked(lambda y: field.sdf(y)[0], pts[inside])
        outside[i0:i0 + len(xs)] = ~inside
    return vol, outside


def marching_cubes(vol: np.ndarray, outside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero level set (vertices in [-1, 1]^3, outward triangles) without the triangles on an edge
    to a masked point: those only close the surface along the sphere's cut."""
    n = vol.shape[0]
    if not np.isfinite(vol).all():
        raise ColporfError("the field gives non-finite SDF values (a diverged or damaged field.pt)")
    if not (vol.min() < 0.0 < vol.max()):
        raise ColporfError("the field has no surface inside the unit sphere (the SDF does not change sign)")
    verts, faces, _, _ = skimage_mc(vol, level=0.0, allow_degenerate=False)
    lo = np.floor(verts + 1e-6).astype(np.int64).clip(0, n - 1)
    hi = np.minimum(lo + (verts - lo > 1e-6), n - 1)
    cut = outside[tuple(lo.T)] | outside[tuple(hi.T)]
    faces = faces[~cut[faces].any(1)]
    return verts * (2.0 / (n - 1)) - 1.0, faces


def clean(verts: np.ndarray, faces: np.ndarray, min_fraction: float) -> o3d.geometry.TriangleMesh:
    """Drop degenerate/duplicated parts and connected pieces smaller than ``min_fraction`` of the
    largest one (floaters of the field in free space)."""
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts.astype(np.float64)),
                                     o3d.utility.Vector3iVector(faces.astype(np.int32)))
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    if len(mesh.triangles):
        clusters, counts, _ = mesh.cluster_connected_triangles()
        counts = np.asarray(counts)
        mesh.remove_triangles_by_mask(counts[np.asarray(clusters)] < min_fraction * counts.max())
    mesh.remove_unreferenced_vertices()
    if not len(mesh.triangles):
        raise ColporfError("the field has no surface inside the unit sphere (nothing left after cleaning)")
    return mesh


def vertex_colours(field: SceneField, verts: np.ndarray, eps: float) -> np.ndarray:
    """RGB [V x 3] of the colour head looking straight at the surface (dirs = -normal)."""
    def colour(x: torch.Tensor) -> torch.Tensor:
        y = contract(x)
        normal = torch.nn.functional.normalize(field.sdf.gradient(y, eps), dim=-1)
        return field.colour(field.sdf(y)[1], y, -normal)

    return chunked(colour, verts).clip(0.0, 1.0)


def extract_mesh(field_path: Path, resolution: int = 256, min_fraction: float = 0.01) -> o3d.geometry.TriangleMesh:
    """The field's surface in the refined model's world frame, with vertex colours and normals."""
    loaded = load_field(field_path)
    if not loaded.joint_kept:
        logger.warning("the refine kept the feature stage's cameras, not the joint stage's the field was trained "
                       "with: the mesh is put onto the kept cameras by the refine's Sim(3)")
    mesh = clean(*marching_cubes(*sdf_volume(loaded.field, resolution)), min_fraction)
    verts = np.asarray(mesh.vertices)
    mesh.vertex_colors = o3d.utility.Vector3dVector(
        vertex_colours(loaded.field, verts, 1.0 / (resolution - 1)).astype(np.float64))  # eps: half a cell
    mesh.vertices = o3d.utility.Vector3dVector(loaded.to_output(verts))
    mesh.compute_vertex_normals()
    return mesh


def preview_camera(rec: pycolmap.Reconstruction, verts: np.ndarray) -> pycolmap.Image:
    """The posed image that sees most of the mesh (on a vertex subsample), ties to the first name."""
    sample = verts[:: max(1, len(verts) // 5000)]
    best, best_seen = None, -1
    for image in sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name):
        cam = rec.cameras[image.camera_id]
        uv, z = project(image, cam, sample)
        seen = int(((z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < cam.width)
                    & (uv[:, 1] < cam.height)).sum())
        if seen > best_seen:
            best, best_seen = image, seen
    if best is None:
        raise ColporfError("the refined model has no posed image to preview the mesh from")
    return best


def project(image: pycolmap.Image, cam: pycolmap.Camera, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [P x 2] (NaN behind the camera) and camera-frame depth [P] of world points."""
    cam_from_world = image.cam_from_world().matrix()
    x_cam = pts @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    return cam.img_from_cam(x_cam), x_cam[:, 2]


def rasterise(uv: np.ndarray, z: np.ndarray, faces: np.ndarray, width: int, height: int,
              budget: int = 1 << 22) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Z-buffered triangles: (pixel index [K], face [K], barycentrics [K x 3]) of the nearest face
    at each covered pixel centre. Faces are grouped by the size of their pixel box so each group
    tests a fixed k x k block of candidate pixels in one vectorised step."""
    ok = np.isfinite(uv).all(1) & (z > 0)
    fid = np.flatnonzero(ok[faces].all(1))
    faces = faces[fid]
    tri = uv[faces]  # [F x 3 x 2]
    lo = np.ceil(tri.min(1) - 0.5).astype(np.int64).clip(0, [width - 1, height - 1])
    hi = np.floor(tri.max(1) - 0.5).astype(np.int64).clip(-1, [width - 1, height - 1])
    area = ((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
            - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1]))
    keep = (hi >= lo).all(1) & (area != 0)
    fid, faces, tri, lo, hi, area = fid[keep], faces[keep], tri[keep], lo[keep], hi[keep], area[keep]
    size = (hi - lo + 1).max(1)
    pix, face, bary, depth = [], [], [], []
    k = 1
    while k < 2 * max(int(size.max(initial=0)), 1):
        group = np.flatnonzero((size <= k) & (size > k // 2))
        off = np.stack(np.meshgrid(np.arange(k), np.arange(k), indexing="ij"), -1).reshape(-1, 2)
        for part in np.array_split(group, max(1, len(group) * k * k // budget)):
            if not len(part):
                continue
            px = lo[part, None] + off  # [f x k^2 x 2]
            c = px + 0.5
            t = tri[part]
            w = np.stack([
                (t[:, None, 1, 0] - c[..., 0]) * (t[:, None, 2, 1] - c[..., 1])
                - (t[:, None, 2, 0] - c[..., 0]) * (t[:, None, 1, 1] - c[..., 1]),
                (t[:, None, 2, 0] - c[..., 0]) * (t[:, None, 0, 1] - c[..., 1])
                - (t[:, None, 0, 0] - c[..., 0]) * (t[:, None, 2, 1] - c[..., 1]),
            ], -1) / area[part, None, None]
            w = np.concatenate([w, 1 - w.sum(-1, keepdims=True)], -1)
            hit = (w >= 0).all(-1) & (px[..., 0] < width) & (px[..., 1] < height)
            f_idx, c_idx = np.nonzero(hit)
            pix.append(px[f_idx, c_idx, 1] * width + px[f_idx, c_idx, 0])
            face.append(fid[part][f_idx])
            bary.append(w[f_idx, c_idx])
            depth.append((w[f_idx, c_idx] * z[faces[part][f_idx]]).sum(-1))
        k *= 2
    if not pix:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    pix, face, bary, depth = (np.concatenate(a) for a in (pix, face, bary, depth))
    order = np.lexsort((depth, pix))
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]]
    return pix[first], face[first], bary[first]


def render_preview(mesh: o3d.geometry.TriangleMesh, rec: pycolmap.Reconstruction) -> np.ndarray:
    """[H x 2W x 3] uint8: the mesh from the refined camera that sees most of it, grey-shaded
    by a head light (geometry) beside its vertex colours."""
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    image = preview_camera(rec, verts)
    cam = rec.cameras[image.camera_id]
    f = PREVIEW_SIZE / max(cam.width, cam.height)
    width, height = max(1, round(cam.width * f)), max(1, round(cam.height * f))
    uv, z = project(image, cam, verts)
    pix, face, bary = rasterise(uv * f, z, faces, width, height)
    centre = image.cam_from_world().inverse().translation
    to_eye = centre - verts
    to_eye /= np.linalg.norm(to_eye, axis=1, keepdims=True).clip(1e-12)
    shade = np.abs((np.asarray(mesh.vertex_normals) * to_eye).sum(1))
    grey = (0.15 + 0.85 * (bary * shade[faces[face]]).sum(1))[:, None].repeat(3, 1)
    rgb = (bary[..., None] * np.asarray(mesh.vertex_colors)[faces[face]]).sum(1)
    out = np.full((height, 2 * width, 3), 0.12)
    rows, cols = np.divmod(pix, width)
    out[rows, cols] = grey
    out[rows, cols + width] = rgb
    return (out.clip(0, 1) * 255 + 0.5).astype(np.uint8)


def replace_atomically(path: Path, write: Callable[[Path], None]) -> None:
    """Write through a temporary name beside ``path`` (same suffix, so writers pick the format)
    and move it into place: ``path`` is never half-written, and a failure leaves nothing behind."""
    tmp = path.with_name(f".{path.stem}-{os.getpid()}{path.suffix}")  # created by the writer: usual permissions
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_ply(mesh: o3d.geometry.TriangleMesh, path: Path) -> None:
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False,
                                      write_vertex_normals=True, write_vertex_colors=True):
        raise ColporfError(f"open3d could not write {path}")


def write_mesh(out_dir: Path, resolution: int = 256, min_fraction: float = 0.01) -> MeshOutput:
    """``OUT_DIR/mesh.ply`` and ``OUT_DIR/mesh.png`` from ``OUT_DIR/field.pt``; nothing else in
    OUT_DIR is touched. The model is read first, so a folder without one fails before the work."""
    t0 = time.perf_counter()
    if not out_dir.is_dir():
        raise ColporfError(f"{out_dir} is not a folder (expected the output of `colporf refine`)")
    field_path = out_dir / FIELD_FILE
    if not field_path.is_file():
        raise ColporfError(f"{out_dir} has no {FIELD_FILE}: `colporf refine` writes one where its joint optimisation"
                           " ran, which it does not by default on CPU; rerun that refine with --iters 500 (or more)")
    try:
        rec = pycolmap.Reconstruction(str(out_dir))
    except Exception as e:
        raise ColporfError(f"{out_dir} holds no readable COLMAP model ({first_line(e)})") from None
    mesh = extract_mesh(field_path, resolution, min_fraction)
    logger.info("mesh: %d vertices, %d triangles", len(mesh.vertices), len(mesh.triangles))
    preview = render_preview(mesh, rec)
    ply, png = out_dir / MESH_FILE, out_dir / PREVIEW_FILE
    replace_atomically(ply, lambda p: write_ply(mesh, p))
    replace_atomically(png, lambda p: Image.fromarray(preview).save(p))
    return MeshOutput(ply, png, len(mesh.vertices), len(mesh.triangles), time.perf_counter() - t0)
