"""colporf refine: a COLMAP project in, a refined COLMAP model (and report.json) out.

OUT_DIR is assembled in a sibling staging folder and moved into place at the end, so it is
written whole or not at all; the database is read from a private copy, so the inputs stay
byte-identical.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap
import torch

from . import ColporfError, __version__, logger
from .colmap_io import Project, find_database, load_project, model_format, private_database_copy, read_model
from .config import RefineConfig
from .geometry import rotation_angle_deg
from .model import PoRFModel
from .scene import Normalisation, build_scene
from .trainer import TrainResult, train
from .writer import align_centres, refined_camera, sim3_apply, to_world, triangulate, updated_model


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ColporfError("--device cuda was asked for but PyTorch sees no CUDA device")
    if name not in ("cpu", "cuda"):
        raise ColporfError(f"unknown device {name!r} (auto, cpu or cuda)")
    return torch.device(name)


def check_output(out: Path, inputs: list[Path], overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise ColporfError(f"output {out} already exists (use --overwrite to replace it)")
    for p in inputs:
        r, o = p.resolve(), out.resolve()
        if r == o or o in r.parents or r in o.parents:
            raise ColporfError(f"output {out} overlaps the input {p}; choose another folder")


def main(conf: RefineConfig, sparse_dir: Path, images_dir: Path, out_dir: Path, database: Path | None = None,
         overwrite: bool = False, show_progress: bool = True) -> pycolmap.Reconstruction:
    """Refine the model in ``sparse_dir`` and write it, with ``report.json``, to ``out_dir``."""
    t0 = time.perf_counter()
    logger.info("config: %s", json.dumps(conf.to_dict()))
    database = find_database(sparse_dir, database)
    check_output(out_dir, [sparse_dir, images_dir, database], overwrite)
    fmt = model_format(sparse_dir)
    rec = read_model(sparse_dir)
    device = pick_device(conf.device)
    torch.manual_seed(conf.seed)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.colporf-", dir=out_dir.parent))
    try:
        (staging / "work").mkdir()
        db_copy = private_database_copy(database, staging / "work")
        project = load_project(rec, images_dir, db_copy, with_distortion=conf.intrinsics.mode == "all")
        scene = build_scene(project).to(device)
        t_load = time.perf_counter() - t0
        model = PoRFModel(scene, conf).to(device)
        result = train(model, conf, show_progress=show_progress)

        R_w, C_w = to_world(scene.norm, result.R, result.C)
        sim = align_centres(C_w, project.centres, robust=True)
        R_out, C_out = sim3_apply(sim, R_w, C_w)
        cameras = {}
        if conf.intrinsics.mode != "none":
            for k, cam in enumerate(scene.cameras):
                cameras[cam.camera_id] = refined_camera(rec.cameras[cam.camera_id], result.focal[k], result.pp[k],
                                                        result.dist_delta[k])
        posed = updated_model(rec, project.image_ids, R_out, C_out, cameras)
        final = triangulate(posed, db_copy, images_dir, staging / "work" / "triangulation", staging / "colmap.log")
        shutil.rmtree(staging / "work")
        (final.write_binary if fmt == "bin" else final.write_text)(str(staging))
        report = make_report(conf, project, rec, final, result, sim, scene.norm,
                             time.perf_counter() - t0, t_load, device)
        (staging / "report.json").write_text(json.dumps(report, indent=1))
        if out_dir.exists():  # --overwrite: swap only once the new model is complete
            old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
            os.replace(out_dir, old / "model")
            os.replace(staging, out_dir)
            shutil.rmtree(old)
        else:
            os.replace(staging, out_dir)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    logger.info("wrote %s", out_dir)
    return final


def make_report(conf: RefineConfig, project: Project, rec: pycolmap.Reconstruction,
                final: pycolmap.Reconstruction, result: TrainResult, sim: pycolmap.Sim3d, norm: Normalisation,
                seconds: float, load_seconds: float, device: torch.device) -> dict:
    """Everything a person needs to check a run: per-image changes, losses, settings, timings."""
    per_image = []
    R_in = project.R_c2w
    R_new = np.stack([final.images[i].cam_from_world().inverse().rotation.matrix() for i in project.image_ids])
    C_new = np.stack([final.images[i].projection_center() for i in project.image_ids])
    rot = rotation_angle_deg(R_in, R_new)
    cen = np.linalg.norm(C_new - project.centres, axis=1)
    for image_id, name, r, c in zip(project.image_ids, project.names, rot, cen):
        per_image.append({"image_id": image_id, "name": name, "rotation_change_deg": float(r), "centre_change": float(c)})
    cameras = {str(cid): {"model": cam.model_name, "params_in": list(map(float, rec.cameras[cid].params)),
                          "params_out": list(map(float, final.cameras[cid].params))}
               for cid, cam in final.cameras.items()}
    last = result.history[-1] if result.history else {}
    return {
        "colporf_version": __version__,
        "versions": {"python": sys.version.split()[0], "torch": torch.__version__, "pycolmap": pycolmap.__version__,
                     "numpy": np.__version__, "platform": platform.platform()},
        "device": str(device),
        "settings": conf.to_dict(),
        "timings_s": {"total": seconds, "load": load_seconds, "train": result.seconds,
                      "per_iteration_ms": 1000 * result.seconds / max(conf.iters, 1)},
        "summary": {"num_images": len(per_image), "num_pairs": len(project.pairs),
                    "mean_rotation_change_deg": float(rot.mean()), "max_rotation_change_deg": float(rot.max()),
                    "mean_centre_change": float(cen.mean()), "num_points3D": final.num_points3D(),
                    "mean_reprojection_error_px": float(final.compute_mean_reprojection_error())},
        "final_losses": {k: last.get(k) for k in ("colour", "eikonal", "epipolar", "inlier_rate", "prior", "total")},
        "alignment_to_input": {"scale": float(sim.scale), "rotation_xyzw": sim.rotation.quat.tolist(),
                               "translation": np.asarray(sim.translation).tolist()},
        "normalisation": {"centre": norm.centre.tolist(), "scale": norm.scale},
        "cameras": cameras,
        "per_image": per_image,
        "loss_history": result.history,
    }
