"""colporf refine: a COLMAP project in, a refined COLMAP model (and report.json) out.

OUT_DIR is assembled in a sibling staging folder and moved into place at the end, so it is
written whole or not at all; the database is read from a private copy, so the inputs stay
byte-identical.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import pycolmap
import torch

from . import ColporfError, logger
from .colmap_io import find_database, load_project, model_format, private_database_copy, read_model
from .config import RefineConfig
from .features import prepare
from .model import PoRFModel
from .report import make_report, plot_report
from .scene import build_scene
from .trainer import train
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
        start, db_copy = prepare(rec, db_copy, images_dir, conf.intrinsics.mode, conf.features,
                                 staging / "work", staging / "colmap.log")
        project = load_project(start, images_dir, db_copy, with_distortion=conf.intrinsics.mode == "all")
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
                cameras[cam.camera_id] = refined_camera(start.cameras[cam.camera_id], result.focal[k], result.pp[k],
                                                        result.dist_delta[k])
        posed = updated_model(rec, project.image_ids, R_out, C_out, cameras)
        final = triangulate(posed, db_copy, images_dir, staging / "work" / "triangulation", staging / "colmap.log")
        shutil.rmtree(staging / "work")
        (final.write_binary if fmt == "bin" else final.write_text)(str(staging))
        report = make_report(conf, project, rec, start, final, result, sim, scene.norm,
                             time.perf_counter() - t0, t_load, device)
        (staging / "report.json").write_text(json.dumps(report, indent=1))
        plot_report(report, staging / "report.png")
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
