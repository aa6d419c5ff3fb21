"""COLMAP 4 rigs (issue 20): frames of several cameras refine as rigs, one pose per frame, and the
written model is the same rig for COLMAP's tools."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import torch

from colporf.colmap.workspace import build_workspace, to_user_names
from colporf.config import FeatureConfig, RefineConfig
from colporf.evaluate import evaluate
from colporf.features.sift_ba import adjust
from colporf.porf.model import PoRFModel
from colporf.refine import load_scene
from conftest import run_cli, tree_hashes
from test_export import check_neus, export, round_trip


def rig_layout(rec: pycolmap.Reconstruction) -> tuple:
    """Rigs (sensors and sensor_from_rig matrices) and frames (rig and images) of a model."""
    rigs = {r: (rig.ref_sensor_id.id, {s.id: np.asarray(p.matrix()) for s, p in rig.non_ref_sensors.items()})
            for r, rig in rec.rigs.items()}
    frames = {f: (fr.rig_id, sorted(d.id for d in fr.image_ids)) for f, fr in rec.frames.items()}
    return rigs, frames


def test_a_three_camera_rig_refines_one_pose_per_frame(rig_refine: dict):
    result, out, project = rig_refine["result"], rig_refine["out"], rig_refine["project"]
    assert result.exit_code == 0, result.stderr
    assert tree_hashes(project) == rig_refine["hashes_before"]
    rin, gt = pycolmap.Reconstruction(str(project / "sparse" / "0")), pycolmap.Reconstruction(str(project / "gt"))
    rout = pycolmap.Reconstruction(str(out))  # COLMAP 4's reader: rigs.bin and frames.bin beside the rest
    assert (out / "rigs.bin").is_file() and (out / "frames.bin").is_file()
    err_in, err_out = (evaluate(r, gt)["rotation_deg"]["mean"] for r in (rin, rout))
    print(f"rig: rotation error {err_in:.4f} -> {err_out:.4f} deg")
    assert err_in > 0.9 and err_out < 0.2 * err_in
    (rigs_in, frames_in), (rigs_out, frames_out) = rig_layout(rin), rig_layout(rout)
    assert frames_out == frames_in and rigs_out.keys() == rigs_in.keys()
    for r, (ref, sensors) in rigs_in.items():
        assert rigs_out[r][0] == ref and rigs_out[r][1].keys() == sensors.keys()
        for s, m in sensors.items():
            assert np.array_equal(rigs_out[r][1][s], m)  # fixed mode: bit for bit the input's
    report = json.loads((out / "report.json").read_text())
    rigs = report["summary"]["rigs"]
    assert [r["camera_ids"] for r in rigs] == [[1, 2, 3]] and rigs[0]["frames"] == 8
    assert all(m["rotation_deg"] == 0 and m["translation"] == 0 for m in rigs[0]["sensor_from_rig_change"].values())
    assert report["summary"]["num_frames"] == 8 and report["summary"]["num_camera_groups"] == 3
    assert report["summary"]["heldout_sampson_px"]["output"] < report["summary"]["heldout_sampson_px"]["input"]


def test_a_refined_rig_exports_one_camera_per_image(rig_refine: dict, tmp_path: Path):
    """A 3-camera rig's refined model (COLMAP 4 frames): every format gets one camera per image, each
    where its frame and its sensor put it (tests/test_export.py's readers; here, not there: the lowest
    numpy that .ci/bounds.sh checks the exports with cannot run a refine)."""
    assert rig_refine["result"].exit_code == 0, rig_refine["result"].stderr
    model, images = rig_refine["out"], rig_refine["project"] / "images"
    rec = pycolmap.Reconstruction(str(model))
    meta = round_trip(model, images, tmp_path / "nerfstudio", "nerfstudio", rec, "rig")
    assert len(meta["frames"]) == 24
    export(model, images, tmp_path / "neus", "neus")
    worst = check_neus(tmp_path / "neus", rec)
    print(f"rig neus: max reprojection difference {worst:.2e} px")
    assert worst < 0.01


def test_the_joint_stage_moves_whole_frames(rig_project: Path, tmp_path: Path):
    """The pose field has one residual per frame; each image's pose is its frame's through the rig."""
    rec = pycolmap.Reconstruction(str(rig_project / "sparse" / "0"))
    conf = RefineConfig()
    scene = load_scene(rec, rig_project / "images", rig_project / "database.db", tmp_path / "ws", conf)
    assert scene.num_images == 24 and scene.num_frames == 8
    R, C = scene.on_rigs(scene.frame_R0, scene.frame_C0)  # the start: exactly the images' own poses
    assert torch.allclose(R, scene.R0, atol=1e-6) and torch.allclose(C, scene.C0, atol=1e-5)
    model = PoRFModel(scene, conf)
    d = torch.zeros(8, 6)
    d[2, :3] = torch.tensor([0.01, -0.02, 0.005])
    d[2, 3:] = torch.tensor([0.01, 0.0, -0.01])
    R, C = model.camera_poses(torch.zeros(8, 6))
    R2, C2 = model.camera_poses(d)
    moved = (R2 - R).abs().amax((1, 2)) > 1e-5
    assert moved.tolist() == (scene.frame_index == 2).tolist()  # the frame's three images, nothing else
    # and rigidly: the images' relative poses inside the frame are unchanged
    i, j = torch.nonzero(scene.frame_index == 2)[:2, 0].tolist()
    rel = lambda R, C: (R[i].T @ R[j], R[i].T @ (C[j] - C[i]))  # noqa: E731
    for a, b in zip(rel(R, C), rel(R2, C2)):
        assert torch.allclose(a, b, atol=1e-5)


def test_refine_rigs_recovers_a_wrong_sensor_offset(rig_project: Path, tmp_path: Path):
    """With a sensor_from_rig off by 1 deg and 3 cm, the fixed rig keeps the error; --refine-rigs
    frees it and brings the offset back (the held-out pairs then decide, like any feature stage)."""
    gt = pycolmap.Reconstruction(str(rig_project / "gt"))
    rec = pycolmap.Reconstruction(str(rig_project / "sparse" / "0"))
    sensor = rec.cameras[3].sensor_id
    true = rec.rigs[1].sensor_from_rig(sensor)
    off = pycolmap.Rigid3d(pycolmap.Rotation3d(np.radians([0.0, 1.0, 0.0])), np.array([0.03, 0.0, 0.0]))
    rec.rigs[1].set_sensor_from_rig(sensor, off * true)  # the sensor's images follow the wrong rig
    ws = build_workspace(rec, rig_project / "images", rig_project / "database.db", tmp_path / "ws", holdout=0.1)
    log = tmp_path / "log"
    errors, offsets = {}, {}
    for free in (False, True):
        conf = FeatureConfig(refine_rigs=free)
        result = to_user_names(adjust(ws, ws.database, "all", conf, log, show_progress=False).rec, ws.names)
        errors[free] = evaluate(result, gt)["rotation_deg"]["mean"]
        got = result.rigs[1].sensor_from_rig(sensor)
        offsets[free] = np.degrees(np.arccos(np.clip((np.trace(got.rotation.matrix().T @ true.rotation.matrix())
                                                      - 1) / 2, -1, 1)))
    print(f"wrong rig: rotation error fixed {errors[False]:.4f}, freed {errors[True]:.4f} deg; sensor 3 off by"
          f" {offsets[False]:.3f} / {offsets[True]:.3f} deg")
    assert abs(offsets[False] - 1.0) < 1e-6  # fixed means fixed
    assert offsets[True] < 0.1 and errors[True] < 0.5 * errors[False]


def test_an_uncalibrated_rig_is_one_line(rig_project: Path, tmp_path: Path):
    """A rig configured but never calibrated (COLMAP's text format can say so; its binary writer
    cannot even write one)."""
    model = tmp_path / "sparse"
    model.mkdir()
    pycolmap.Reconstruction(str(rig_project / "sparse" / "0")).write_text(str(model))
    rigs = (model / "rigs.txt").read_text().splitlines()
    fields = rigs[-1].split()
    assert fields[4:7] == ["CAMERA", "2", "1"]
    (model / "rigs.txt").write_text("\n".join(rigs[:-1] + [" ".join(fields[:6] + ["0"] + fields[14:])]) + "\n")
    result = run_cli("refine", model, rig_project / "images", "--database", rig_project / "database.db",
                     "-o", tmp_path / "out", "-q")
    assert result.exit_code != 0
    assert "rig 1 has no sensor_from_rig for camera 2" in result.stderr
    assert "Traceback" not in result.output + result.stderr and not (tmp_path / "out").exists()
