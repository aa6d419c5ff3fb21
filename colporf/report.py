"""What a run leaves for a person to check: report.json (numbers) and report.png (curves)."""

from __future__ import annotations

import platform
import sys

import numpy as np
import pycolmap
import torch

from . import __version__
from .colmap_io import Project
from .config import RefineConfig
from .evaluate import camera_poses
from .geometry import rotation_angle_deg
from .scene import Normalisation
from .trainer import TrainResult


def make_report(conf: RefineConfig, project: Project, rec: pycolmap.Reconstruction, start: pycolmap.Reconstruction,
                final: pycolmap.Reconstruction, result: TrainResult, sim: pycolmap.Sim3d, norm: Normalisation,
                seconds: float, load_seconds: float, device: torch.device) -> dict:
    """Everything a person needs to check a run: per-image changes, losses, settings, timings."""
    per_image = []
    pose_in, pose_new = camera_poses(rec), camera_poses(final)
    R_in, C_in = np.stack([pose_in[n][0] for n in project.names]), np.stack([pose_in[n][1] for n in project.names])
    R_new, C_new = np.stack([pose_new[n][0] for n in project.names]), np.stack([pose_new[n][1] for n in project.names])
    rot = rotation_angle_deg(R_in, R_new)
    rot_ba = rotation_angle_deg(R_in, project.R_c2w)  # the feature stage's share of the change
    cen = np.linalg.norm(C_new - C_in, axis=1)
    for image_id, name, r, rb, c in zip(project.image_ids, project.names, rot, rot_ba, cen):
        per_image.append({"image_id": image_id, "name": name, "rotation_change_deg": float(r),
                          "rotation_change_by_features_deg": float(rb), "centre_change": float(c)})
    cameras = {str(cid): {"model": cam.model_name, "params_in": list(map(float, rec.cameras[cid].params)),
                          "params_after_features": list(map(float, start.cameras[cid].params)),
                          "params_out": list(map(float, final.cameras[cid].params))}
               for cid, cam in final.cameras.items()}
    last = result.history[-1] if result.history else {}
    return {
        "colporf_version": __version__,
        "versions": {"python": sys.version.split()[0], "torch": torch.__version__, "pycolmap": pycolmap.__version__,
                     "numpy": np.__version__, "platform": platform.platform()},
        "device": str(device),
        "settings": conf.to_dict(),
        "timings_s": {"total": seconds, "load_and_features": load_seconds, "train": result.seconds,
                      "per_iteration_ms": 1000 * result.seconds / max(conf.iters, 1)},
        "summary": {"num_images": len(per_image), "num_pairs": len(project.pairs),
                    "mean_rotation_change_deg": float(rot.mean()),
                    "mean_rotation_change_by_features_deg": float(rot_ba.mean()), "max_rotation_change_deg": float(rot.max()),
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


def plot_report(report: dict, path) -> None:
    """Loss terms and pose updates over the iterations, and the rotation change per image."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    hist = report["loss_history"]
    it = [h["iteration"] for h in hist]
    fig = Figure(figsize=(12, 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 3)
    ax[0].plot(it, [h["colour"] for h in hist], label="colour L1")
    ax[0].plot(it, [h["eikonal"] for h in hist], label="eikonal")
    ax[0].set(xlabel="iteration", title="rendering losses", yscale="log")
    ax[0].legend()
    ax[1].plot(it, [h["epipolar"] for h in hist], label="epipolar (px)")
    ax[1].plot(it, [h["mean_rotation_update_deg"] for h in hist], label="mean rotation update (deg)")
    ax[1].set(xlabel="iteration", title="epipolar term and pose updates")
    ax[1].legend()
    per = report["per_image"]
    ax[2].bar(range(len(per)), [p["rotation_change_deg"] for p in per])
    ax[2].set(xlabel="image (by name)", ylabel="deg", title="rotation change applied, per image")
    fig.savefig(path, dpi=90)
