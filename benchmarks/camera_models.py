#!/usr/bin/env python
"""Which camera model the poses need (issue 17): one pycolmap bundle adjustment of a refined model's
tracks per camera model and freedom, scored against the ground truth (mean rotation error after a
Sim(3) on the centres, as ``colporf evaluate``), with the intrinsics each ends at.

    python benchmarks/camera_models.py MODEL GT      # e.g. a `colporf refine` output of DTU scan65 and its calibration
    python benchmarks/camera_models.py --quick       # the bundled SfM model (the CI runs it)

Rows: the model as it is; the same BA with SIMPLE_RADIAL, RADIAL (k1, k2), PINHOLE (fx, fy) and OPENCV
(k1, k2, p1, p2), each started from the model's camera (no distortion term where the model has none,
k2 = 0 where it has one); the calibration's intrinsics held fixed; RADIAL with the calibration's
principal point held (what the principal point alone is worth); and RADIAL on half the points, four
random halves (the spread says whether a principal point off the calibration is noise or bias).
A BA with the camera model free only reads the model's own tracks, so the rows compare camera
models on equal observations; the feature stage (``features.radial_k2``) makes the choice in a refine.
"""

from __future__ import annotations

from pathlib import Path

import colporf  # noqa: F401  first: it loads the system zlib before pycolmap (see colporf/__init__.py)
import click
import numpy as np
import pycolmap

from colporf.colmap.colmap_io import read_model
from colporf.evaluate import evaluate
from scenes import BUNDLED



def with_model(rec: pycolmap.Reconstruction, model: str, params: list[float]) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with every camera replaced by ``model`` with ``params`` (ids, sizes kept)."""
    out = pycolmap.Reconstruction(rec)
    for cam_id in list(out.cameras):
        cam = pycolmap.Camera(out.cameras[cam_id].todict())
        cam.model, cam.params = getattr(pycolmap.CameraModelId, model), params
        out.cameras[cam_id] = cam
    return out


def start_params(cam: pycolmap.Camera, model: str) -> list[float]:
    """``model``'s parameters from ``cam``: its focal length(s) and principal point, its first
    radial term where both have one, every other term 0."""
    f, (cx, cy) = cam.mean_focal_length(), (cam.principal_point_x, cam.principal_point_y)
    k = float(cam.params[cam.extra_params_idxs()[0]]) if cam.model_name in ("SIMPLE_RADIAL", "RADIAL") else 0.0
    return {"SIMPLE_RADIAL": [f, cx, cy, k], "RADIAL": [f, cx, cy, k, 0.0], "PINHOLE": [f, f, cx, cy],
            "OPENCV": [f, f, cx, cy, k, 0.0, 0.0, 0.0]}[model]


def bundle_adjust(rec: pycolmap.Reconstruction, focal: bool = True, pp: bool = True, extra: bool = True,
                  loss: str = "CAUCHY", threads: int = -1, poses: bool = True) -> pycolmap.Reconstruction:
    """A BA of a copy of ``rec`` to convergence: poses (unless ``poses`` is False: every one held),
    points and what is freed; Cauchy loss (the feature stage's) unless ``loss`` names another
    pycolmap.LossFunctionType (TRIVIAL: squared)."""
    out = pycolmap.Reconstruction(rec)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length, opts.refine_principal_point, opts.refine_extra_params = focal, pp, extra
    opts.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, loss)
    opts.ceres.solver_options.max_num_iterations = 1000  # converged, not cut at COLMAP's 100
    opts.ceres.solver_options.num_threads = threads
    opts.print_summary = False
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in out.reg_image_ids():
        config.add_image(image_id)
    if poses:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    else:
        for frame_id in out.reg_frame_ids():
            config.set_constant_rig_from_world_pose(frame_id)
    pycolmap.create_default_bundle_adjuster(opts, config, out).solve()
    out.update_point_3d_errors()
    return out


def rows(rec: pycolmap.Reconstruction, gt: pycolmap.Reconstruction, halves: int = 4) -> list[tuple]:
    """(name, rotation error deg, mean reprojection error px, model, parameters) per variant."""
    cam, true = rec.cameras[next(iter(rec.cameras))], gt.cameras[next(iter(gt.cameras))]
    true_f = true.focal_length_y if true.model_name == "PINHOLE" else true.mean_focal_length()
    true_pp = [true.principal_point_x, true.principal_point_y]
    variants = [("the model as it is", rec)]
    variants += [(f"{m}, all free", bundle_adjust(with_model(rec, m, start_params(cam, m))))
                 for m in ("SIMPLE_RADIAL", "RADIAL", "PINHOLE", "OPENCV")]
    if true.model_name in ("PINHOLE", "SIMPLE_PINHOLE"):
        variants.append(("the calibration's intrinsics, fixed",
                         bundle_adjust(with_model(rec, true.model_name, list(true.params)), False, False, False)))
    radial = start_params(cam, "RADIAL")
    variants.append(("RADIAL, the calibration's principal point held",
                     bundle_adjust(with_model(rec, "RADIAL", [radial[0], *true_pp, *radial[3:]]), pp=False)))
    variants.append(("RADIAL, the calibration's f and principal point held",
                     bundle_adjust(with_model(rec, "RADIAL", [true_f, *true_pp, *radial[3:]]), False, False)))
    rng = np.random.default_rng(0)
    for h in range(halves):
        half = with_model(rec, "RADIAL", radial)
        ids = np.array(sorted(half.point3D_ids()))
        for point_id in rng.choice(ids, len(ids) // 2, replace=False):
            half.delete_point3D(int(point_id))
        variants.append((f"RADIAL, all free, half the points ({h + 1})", bundle_adjust(half)))
    out = []
    for name, r in variants:
        c = r.cameras[next(iter(r.cameras))]
        out.append((name, evaluate(r, gt)["rotation_deg"]["mean"], r.compute_mean_reprojection_error(), c.model_name,
                    [float(p) for p in c.params]))
    return out


@click.command()
@click.argument("model", required=False, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("gt", required=False, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--quick", is_flag=True, help="The bundled SfM model against its exact poses.")
def main(model: Path | None, gt: Path | None, quick: bool) -> None:
    if quick:
        model, gt = BUNDLED / "sparse" / "0", BUNDLED / "gt"
    if model is None or gt is None:
        raise click.UsageError("give MODEL and GT, or --quick")
    rec, ref = read_model(model), read_model(gt)
    if len(rec.cameras) != 1:
        raise click.UsageError(f"{model} has {len(rec.cameras)} cameras; this benchmark compares one shared camera")
    print(f"{model}: {rec.num_images()} images, {rec.num_points3D()} points,"
          f" {sum(p.track.length() for p in rec.points3D.values())} observations")
    print(f"| variant | rot deg | reproj px | model | parameters |\n|---|---|---|---|---|")
    for name, rot, reproj, m, params in rows(rec, ref):
        print(f"| {name} | {rot:.4f} | {reproj:.4f} | {m} | {' '.join(f'{p:.4g}' for p in params)} |")


if __name__ == "__main__":
    main()
