"""Pose error against a reference during a colporf refine, for the benchmarks' time-to-accuracy.

``refine_logged`` runs ``colporf.refine.main`` and records the poses the trainer evaluates every
``log_every`` iterations (its no-grad calls of the pose module), scored like ``colporf evaluate``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pycolmap
import torch

import colporf.refine as cref
from colporf.colmap.writer import align_centres, sim3_apply
from colporf.config import RefineConfig
from colporf.evaluate import camera_poses
from colporf.geometry import rotation_angle_deg
from colporf.porf.model import PoRFModel
from colporf.porf.trainer import TrainResult


def pose_errors(names: list[str], R: np.ndarray, C: np.ndarray, ref: dict) -> tuple[float, float]:
    """Mean rotation (deg) / centre (reference units) error of camera-to-world (R, C) after Umeyama."""
    R_g, C_g = np.stack([ref[n][0] for n in names]), np.stack([ref[n][1] for n in names])
    R_a, C_a = sim3_apply(align_centres(C, C_g, robust=False), R, C)
    return float(rotation_angle_deg(R_g, R_a).mean()), float(np.linalg.norm(C_a - C_g, axis=1).mean())


def intrinsics_errors(names: list[str], f: np.ndarray, c: np.ndarray, ref: dict) -> dict[str, float]:
    """Mean relative focal error and principal point error (px) of per-image intrinsics f, c [N x 2]."""
    f_g = np.array([[ref[n].focal_length_x, ref[n].focal_length_y] for n in names])
    c_g = np.array([[ref[n].principal_point_x, ref[n].principal_point_y] for n in names])
    return {"focal_rel": float(np.abs(f / f_g - 1).mean()), "pp_px": float(np.linalg.norm(c - c_g, axis=1).mean())}


def refine_logged(conf: RefineConfig, sparse: Path, images: Path, out: Path, database: Path | None,
                  reference: pycolmap.Reconstruction, show_progress: bool) -> tuple[list[dict], dict, float]:
    """colporf refine with its trajectory: [{iteration, train_s, wall_s, rotation_deg, centre, focal_rel,
    pp_px}], the report, and the wall seconds of the whole refine. Entry 0 is the joint
    optimisation's start (after the feature stage), the last one its (iterate-averaged) result."""
    ref, traj, orig_train = camera_poses(reference), [], cref.train
    ref_cams = {im.name: reference.cameras[im.camera_id] for im in reference.images.values()}

    def train_logged(model: PoRFModel, conf: RefineConfig, show_progress: bool = True, **kwargs) -> TrainResult:
        snaps = []

        def snapshot(_m, _i, out) -> None:  # the trainer's no-grad pose() calls are its log points
            if not torch.is_grad_enabled():
                f, c, _ = model.intrinsics()
                snaps.append(tuple(x.detach().double().cpu().numpy() for x in (*model.scene.on_rigs(*out), f, c)))

        hook = model.pose.register_forward_hook(snapshot)
        try:
            result = orig_train(model, conf, show_progress, **kwargs)  # checkpoint, stop
        finally:
            hook.remove()
        # history entry `it` holds the poses after it + 1 optimiser steps; the result's poses are
        # the iterate average (PoseConfig.average), recorded as the last entry
        s = model.scene
        its = [0] + [h["iteration"] + 1 for h in result.history]
        train_s = [0.0] + [h["seconds"] for h in result.history]
        snaps = [tuple(x.double().cpu().numpy() for x in (s.R0, s.C0, s.f0, s.c0))] + snaps
        snaps.append((result.R, result.C, result.focal, result.pp))
        if len(snaps) == len(its) + 1:
            for k, (it, ts, (R, C, f, c)) in enumerate(zip(its + its[-1:], train_s + train_s[-1:], snaps)):
                rot, cen = pose_errors(s.names, R, C, ref)
                point = {"iteration": it, "train_s": ts, "rotation_deg": rot, "centre": cen}
                cam = s.cam_index.cpu().numpy()
                point.update(intrinsics_errors(s.names, f[cam], c[cam], ref_cams))
                traj.append(point | ({"averaged": True} if k == len(its) else {}))
        return result

    cref.train, t0 = train_logged, time.perf_counter()
    try:
        cref.main(conf, sparse, images, out, database=database, overwrite=True, show_progress=show_progress)
    finally:
        cref.train = orig_train
    wall = time.perf_counter() - t0
    report = json.loads((out / "report.json").read_text())
    for p in traj:  # reading, feature stage and scene tensors come before iteration 0
        p["wall_s"] = report["timings_s"]["before_training"] + p["train_s"]
    return traj, report, wall


def time_to(traj: list[dict], bars: tuple[float, ...]) -> dict[str, dict | None]:
    """Wall seconds and iteration at which the logged rotation error first reaches each bar."""
    out = {}
    for bar in bars:
        hit = next((p for p in traj if p["rotation_deg"] <= bar), None)
        out[f"{bar:g}"] = None if hit is None else {"wall_s": hit["wall_s"], "iteration": hit["iteration"]}
    return out
