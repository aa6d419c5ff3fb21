"""What a run leaves for a person to check: report.json (numbers) and report.png (curves)."""

from __future__ import annotations

import platform
import sys

import numpy as np
import pycolmap
import torch

from . import __version__, logger
from .colmap.cameras import intrinsics_change
from .colmap.rigs import describe_rigs
from .config import RefineConfig
from .features.sift_ba import FeatureResult
from .geometry import rotation_angle_deg
from .porf.scene import Normalisation
from .porf.trainer import TrainResult


FOCAL_FLAG = 0.05  # relative focal change reported as large
PP_FLAG = 0.02  # principal point shift, fraction of the shorter side
ROTATION_FLAG_DEG = 2.0  # per-image rotation change reported as large (inputs are expected ~1 deg off)
MAX_IMAGE_FLAGS = 10  # beyond this many large per-image changes, one line says how many
LOOSE_PP_DEG = 0.1  # the principal point's own noise, as the rotation it is worth, beyond which the report warns


def loose_camera(noise: dict | None) -> list[str]:
    """A warning where the tracks fix the freed principal point only loosely (its own noise worth
    more than ``LOOSE_PP_DEG`` of rotation): the rotations trade against it, so they are uncertain
    with it, and only a calibrated camera removes that. The plain scene (faint texture, 1700
    observations): 3.2 px, 0.31 deg; 0.195 deg off the truth freed, 0.12 with the true camera
    given. DTU scan65 and the bundled scene stay below 0.04 deg."""
    if not noise or noise["principal_point_noise_deg"] is None or noise["principal_point_noise_deg"] <= LOOSE_PP_DEG:
        return []
    return [f"the tracks fix the principal point only to about {noise['principal_point_noise_px']:.1f} px (own noise,"
            f" worth {noise['principal_point_noise_deg']:.2f} deg of rotation): the rotations are as uncertain with"
            " it; a calibrated camera in the model, kept with --refine-intrinsics none, removes that"]


def _poses(rec: pycolmap.Reconstruction, image_ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
    w_from_c = [rec.images[i].cam_from_world().inverse() for i in image_ids]
    return np.stack([p.rotation.matrix() for p in w_from_c]), np.stack([p.translation for p in w_from_c])


def large_changes(rec: pycolmap.Reconstruction, final: pycolmap.Reconstruction, image_ids: list[int],
                  rot: np.ndarray, regrouped: list[dict]) -> list[str]:
    """Plain-language flags for changes far beyond what pose refinement should do; cameras
    regrouped into one physical camera get one line per group, not one per camera."""
    def large(cam_id: int) -> bool:
        a, b = rec.cameras[cam_id], final.cameras[cam_id]
        df, dpp = intrinsics_change(a, b)
        return abs(df) > FOCAL_FLAG or dpp > PP_FLAG * min(a.width, a.height)

    flags, grouped = [], {c for g in regrouped for c in g["camera_ids"]}
    for g in (g for g in regrouped if any(large(c) for c in g["camera_ids"])):
        focal = [rec.cameras[c].mean_focal_length() for c in g["camera_ids"]]
        out = final.cameras[g["camera_ids"][0]]
        flags.append(f"cameras {', '.join(map(str, g['camera_ids'][:3]))}{', ...' if len(focal) > 3 else ''}"
                     f" ({len(focal)}) refined as one physical camera: focal lengths {min(focal):.1f}-{max(focal):.1f}"
                     f" -> {out.mean_focal_length():.1f}")
    for cam_id in sorted({rec.images[i].camera_id for i in image_ids} - grouped):
        if large(cam_id):
            a, b = rec.cameras[cam_id], final.cameras[cam_id]
            df, dpp = intrinsics_change(a, b)
            flags.append(f"camera {cam_id}: focal length {a.mean_focal_length():.1f} -> {b.mean_focal_length():.1f}"
                         f" ({100 * df:+.1f} %), principal point moved {dpp:.1f} px")
    turned = [(r, rec.images[i].name) for i, r in zip(image_ids, rot) if r > ROTATION_FLAG_DEG]
    if len(turned) > MAX_IMAGE_FLAGS:
        r, name = max(turned)
        flags.append(f"{len(turned)} images rotated by more than {ROTATION_FLAG_DEG:g} deg (the most: {name},"
                     f" {r:.2f} deg; report.json per_image has them all)")
    else:
        flags += [f"image {name}: rotated by {r:.2f} deg" for r, name in turned]
    return flags


STAGE_NAMES = {"feature_stage": "feature stage (physical cameras shared)",
               "feature_stage_cameras_apart": "feature stage (cameras apart)",
               "feature_stage_own_intrinsics": "feature stage (cameras apart, own intrinsics)",
               "keypoint_adjustment": "keypoint adjustment", "joint_stage": "joint stage",
               "user_tracks": "feature stage on the database's own matches",
               "featuremetric_ba": "featuremetric bundle adjustment", "refit_all_pairs": "refit on all pairs",
               "own_noise": "the own-noise check"}


NOT_RUN_FOR_TIME = "not run: time budget"  # a stage's decided_by where the run's time budget left it out


def summary_line(summary: dict) -> str:
    """The run in one line: stages kept, held-out Sampson input -> output, rotation change, regrouping,
    the steps the time budget left out."""
    kept = ", ".join(STAGE_NAMES.get(k, k) for k in summary["stages_kept"]) or "no stage (the output is the input)"
    held = summary["heldout_sampson_px"]
    if held["input"] is not None:
        held_txt = f"held-out Sampson {held['input']:.4f} -> {held['output']:.4f} px ({held['change_percent']:+.1f} %)"
        if held.get("refit_on_all_pairs"):
            held_txt += ", then refitted on all pairs"
    else:
        held_txt = "no held-out pairs"
    groups = summary["cameras_regrouped"]
    regroup = ("; cameras regrouped: " + ", ".join(
        f"{len(g['camera_ids'])} as one" + (f" ({len(g['turned'])} turned)" if g["turned"] else "") for g in groups)
        if groups else "")
    skipped = summary.get("not_run_for_time", [])
    timed_out = f"; not run for the time budget: {', '.join(STAGE_NAMES.get(k, k) for k in skipped)}" if skipped else ""
    noise = summary.get("own_noise")
    noise_txt = f"; own noise about {noise['noise_deg']:.3f} deg" if noise else ""
    if noise and noise["principal_point_noise_px"] is not None:
        noise_txt += (f" (principal point {noise['principal_point_noise_px']:.2f} px, focal length"
                      f" {noise['focal_noise_pct']:.2f} %)")
    return (f"kept: {kept}; {held_txt}; rotation change mean {summary['mean_rotation_change_deg']:.3f} / max"
            f" {summary['max_rotation_change_deg']:.3f} deg{noise_txt}{regroup}{timed_out}")


def make_report(conf: RefineConfig, ids: list[int], num_pairs: int, rec: pycolmap.Reconstruction,
                start: pycolmap.Reconstruction, final: pycolmap.Reconstruction, result: TrainResult | None,
                sim: pycolmap.Sim3d | None, norm: Normalisation | None, feat: FeatureResult, stages: dict,
                timings: dict, device: torch.device, heldout: dict, regrouped: list[dict],
                noise: dict | None) -> dict:
    """Everything a person needs to check a run: what each stage changed and whether it was kept
    (with its evidence), cameras and their groups, losses, settings, timings, warnings; ``summary``
    says it in a few numbers (``heldout``: mean Sampson px of the held-out pairs, input and output;
    ``regrouped``: the physical cameras the output shares; ``noise``: how precisely the output's
    own tracks fix its poses, :func:`colporf.features.evidence.own_noise`, None where not run).
    ``result``, ``sim`` and ``norm`` are the joint optimisation's (its losses, the Sim(3) back to
    the start's frame, the scene's normalisation), ``None`` where it did not run; ``num_pairs``:
    the verified pairs of the database the stages used."""
    (R_in, C_in), (R_st, _), (R_new, C_new) = _poses(rec, ids), _poses(start, ids), _poses(final, ids)
    rot, rot_feat = rotation_angle_deg(R_in, R_new), rotation_angle_deg(R_in, R_st)
    cen = np.linalg.norm(C_new - C_in, axis=1)
    per_image = [{"image_id": i, "name": rec.images[i].name, "camera_id": rec.images[i].camera_id,
                  "rotation_change_deg": float(r), "rotation_change_by_features_deg": float(rf),
                  "centre_change": float(c)} for i, r, rf, c in zip(ids, rot, rot_feat, cen)]
    group_of = {c: g for g, grp in enumerate(feat.groups) for c in grp.camera_ids}
    cameras = {str(cid): {"model": rec.cameras[cid].model_name, "model_out": final.cameras[cid].model_name,
                          "group": group_of.get(cid),
                          "refined": feat.groups[group_of[cid]].free if cid in group_of else "none",
                          "params_in": list(map(float, rec.cameras[cid].params)),
                          "params_after_features": list(map(float, start.cameras[cid].params)),
                          "params_out": list(map(float, final.cameras[cid].params))}
               for cid in sorted({rec.images[i].camera_id for i in ids})}
    warnings = large_changes(rec, final, ids, rot, regrouped)
    for w in warnings:
        logger.warning("large change: %s", w)
    for w in loose_camera(noise):
        logger.warning(w)
        warnings.append(w)
    history = result.history if result is not None else []
    last = history[-1] if history else {}
    train_s = result.seconds if result is not None else 0.0
    report = {
        "colporf_version": __version__,
        "versions": {"python": sys.version.split()[0], "torch": torch.__version__, "pycolmap": pycolmap.__version__,
                     "numpy": np.__version__, "platform": platform.platform()},
        "device": str(device),
        "settings": conf.to_dict(),
        "timings_s": {**timings, "train": train_s,
                      "per_iteration_ms": 1000 * train_s / conf.iters if conf.iters else None},
        "summary": {"num_images": len(per_image), "num_cameras": len(cameras), "num_camera_groups": len(feat.groups),
                    "num_pairs": num_pairs,
                    "mean_rotation_change_deg": float(rot.mean()),
                    "mean_rotation_change_by_features_deg": float(rot_feat.mean()),
                    "max_rotation_change_deg": float(rot.max()),
                    "mean_centre_change": float(cen.mean()), "num_points3D": final.num_points3D(),
                    "mean_reprojection_error_px": float(final.compute_mean_reprojection_error()),
                    "stages_kept": [k for k, v in stages.items() if k != "input" and v.get("kept")],
                    "heldout_sampson_px": heldout, "cameras_regrouped": regrouped,
                    "not_run_for_time": [k for k, v in stages.items() if v.get("decided_by") == NOT_RUN_FOR_TIME],
                    "num_frames": len({rec.images[i].frame_id for i in ids}), "rigs": describe_rigs(rec, final),
                    "own_noise": noise},
        "stages": stages,
        "feature_rounds": feat.log,
        "warnings": warnings,
        "final_losses": {k: last.get(k) for k in ("colour", "eikonal", "epipolar", "surface", "inlier_rate", "prior",
                                                  "total")},
        "alignment_to_input": None if sim is None else {
            "scale": float(sim.scale), "rotation_xyzw": sim.rotation.quat.tolist(),
            "translation": np.asarray(sim.translation).tolist()},
        "normalisation": None if norm is None else {"centre": norm.centre.tolist(), "scale": norm.scale},
        "cameras": cameras,
        "per_image": per_image,
        "loss_history": history,
    }
    report["summary"]["line"] = summary_line(report["summary"])
    return report


def plot_report(report: dict, path) -> None:
    """Loss terms and pose updates over the iterations, and the rotation change per image."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    hist = report["loss_history"]
    it = [h["iteration"] for h in hist]
    fig = Figure(figsize=(12, 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 3)
    if hist:
        ax[0].plot(it, [h["colour"] for h in hist], label="colour L1")
        ax[0].plot(it, [h["eikonal"] for h in hist], label="eikonal")
        ax[0].set(xlabel="iteration", title="rendering losses", yscale="log")
        ax[0].legend()
        ax[1].plot(it, [h["epipolar"] for h in hist], label="epipolar (px)")
        ax[1].plot(it, [h["mean_rotation_update_deg"] for h in hist], label="mean rotation update (deg)")
        ax[1].set(xlabel="iteration", title="epipolar term and pose updates")
        ax[1].legend()
    else:
        for a in ax[:2]:
            a.set_axis_off()
        ax[0].text(0.5, 0.5, "joint optimisation not run\n(report.json stages.joint_stage says why)",
                   ha="center", va="center", transform=ax[0].transAxes)
    per = report["per_image"]
    ax[2].bar(range(len(per)), [p["rotation_change_deg"] for p in per])
    ax[2].set(xlabel="image (by name)", ylabel="deg", title="rotation change applied, per image")
    fig.savefig(path, dpi=90)
