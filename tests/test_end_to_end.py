"""`colporf refine` on the perturbed bundled scene, through the CLI, with the CPU defaults."""

from __future__ import annotations

import json
from pathlib import Path

import pycolmap
import pytest

from colporf.colmap.colmap_io import read_verified_pairs
from conftest import BUNDLED, TINY_JOINT_ARGS, camera_layout, run_cli, tree_hashes


def evaluate(model: Path) -> dict:
    result = run_cli("evaluate", model, BUNDLED / "gt", "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def identity(rec: pycolmap.Reconstruction) -> dict:
    return {
        "images": {i: (im.name, im.camera_id) for i, im in rec.images.items()},
        "cameras": camera_layout(rec),
    }


def test_refine_removes_90_percent_of_the_rotation_error(default_refine: dict):
    assert default_refine["result"].exit_code == 0, default_refine["result"].stderr
    before = evaluate(default_refine["project"] / "sparse" / "0")
    after = evaluate(default_refine["out"])
    print(f"rotation error {before['rotation_deg']['mean']:.4f} -> {after['rotation_deg']['mean']:.4f} deg")
    assert before["rotation_deg"]["mean"] > 0.8  # the perturbation really is there
    assert after["rotation_deg"]["mean"] <= 0.1 * before["rotation_deg"]["mean"]  # issue 3's bar
    assert after["centre"]["mean"] < before["centre"]["mean"]


def test_output_is_the_same_model_with_new_poses(default_refine: dict, tmp_path: Path):
    rin = pycolmap.Reconstruction(str(default_refine["project"] / "sparse" / "0"))
    rout = pycolmap.Reconstruction(str(default_refine["out"]))
    assert identity(rin) == identity(rout)
    assert rout.num_points3D() > 1000  # re-triangulated with the refined poses
    assert rout.compute_mean_reprojection_error() < 1.0
    pycolmap.undistort_images(str(tmp_path / "mvs"), str(default_refine["out"]), str(default_refine["project"] / "images"))
    assert len(list((tmp_path / "mvs" / "images").iterdir())) == rout.num_images()


def test_inputs_are_untouched(default_refine: dict):
    assert tree_hashes(default_refine["project"]) == default_refine["hashes_before"]


def test_report_is_complete(default_refine: dict):
    report = json.loads((default_refine["out"] / "report.json").read_text())
    rin = pycolmap.Reconstruction(str(default_refine["project"] / "sparse" / "0"))
    assert {r["image_id"] for r in report["per_image"]} == set(rin.images)
    assert all(r["rotation_change_deg"] >= 0 and r["centre_change"] >= 0 for r in report["per_image"])
    assert report["summary"]["mean_rotation_change_by_features_deg"] > 0.5  # the BA undid most of the 1 deg
    assert report["cameras"]["1"]["params_after_features"] != report["cameras"]["1"]["params_in"]
    # on CPU the joint optimisation does not run after the feature stage (config.joint_budget): no field, no losses
    assert report["settings"]["iters"] == 0 and report["loss_history"] == [] and report["alignment_to_input"] is None
    assert not (default_refine["out"] / "field.pt").exists()
    assert {"total", "before_training", "feature_stage", "train", "per_iteration_ms"} <= set(report["timings_s"])
    assert (default_refine["out"] / "report.png").stat().st_size > 10_000
    assert {"torch", "pycolmap"} <= set(report["versions"])
    joint = report["stages"]["joint_stage"]
    assert not joint["kept"] and joint["iterations"] == 0 and joint["decided_by"].startswith("not run: the CPU default")
    held = joint["heldout"]
    assert held["pairs"] > 5 and held["matches"] > 500
    verified = read_verified_pairs(default_refine["project"] / "database.db", sorted(rin.images))[0]
    assert report["summary"]["num_pairs"] + held["pairs"] == len(verified)  # the pairs trained on + held out
    px = held["sampson_px"]
    assert px["start"] < px["input"]  # the feature stage undid the perturbation
    summary = report["summary"]
    assert summary["stages_kept"][0] == "feature_stage" and summary["cameras_regrouped"] == []
    assert "joint_stage" not in summary["stages_kept"]
    out_px = summary["heldout_sampson_px"]
    assert out_px["input"] == pytest.approx(px["input"]) and out_px["output"] == pytest.approx(px["start"])
    assert out_px["output"] < 0.8 * out_px["input"]
    assert out_px["change_percent"] == pytest.approx(100 * (out_px["output"] / out_px["input"] - 1))
    assert summary["line"] in default_refine["result"].output  # the run's last words
    refit = report["stages"].get("refit_all_pairs")  # the decided feature stage, fitted again on every pair
    assert refit["kept"] and refit["pairs_added"] == held["pairs"] and out_px["refit_on_all_pairs"]
    assert summary["not_run_for_time"] == []  # the bundled scene is far inside the time budget
    noise = summary["own_noise"]  # the output's two halves of points apart: about twice its own noise
    assert 0 < noise["noise_deg"] < 0.05 and noise["halves_apart_deg"] == pytest.approx(2 * noise["noise_deg"])
    assert f"own noise about {noise['noise_deg']:.3f} deg" in summary["line"]
    assert 0 < noise["principal_point_noise_px"] < 0.5 and 0 < noise["focal_noise_pct"] < 0.1  # its camera, freed
    assert f"principal point {noise['principal_point_noise_px']:.2f} px" in summary["line"]
    assert noise["principal_point_noise_deg"] < 0.1 and not any("principal point only" in w for w in report["warnings"])



def test_report_profiles_every_step(default_refine: dict):
    """``profile``: every step that costs time, nested under its stage, summed over its calls."""
    report = json.loads((default_refine["out"] / "report.json").read_text())
    steps = {s["step"]: s for s in report["profile"]}
    sift = "feature stage/denser SIFT"
    for name in (f"{sift}/SIFT extraction", f"{sift}/matching and verification",
                 "feature stage/physical cameras/triangulation", "feature stage/physical cameras/bundle adjustment",
                 "feature stage/keypoint adjustment/adjusting keypoints", "refit on all pairs/bundle adjustment",
                 "held-out evidence", "triangulation"):
        assert steps[name]["calls"] >= 1 and steps[name]["seconds"] > 0 and steps[name]["peak_rss_gib"] > 0.1, name
    assert steps["feature stage/physical cameras/bundle adjustment"]["calls"] >= 2  # rounds while the tracks grow
    for key, s in steps.items():  # an outer step's time holds its inner steps'
        inner = [t["seconds"] for k, t in steps.items() if k.startswith(key + "/") and "/" not in k[len(key) + 1:]]
        assert sum(inner) <= s["seconds"] + 1e-3, key
    assert sum(s["seconds"] for k, s in steps.items() if "/" not in k) <= report["timings_s"]["total"]

def test_a_spent_time_budget_leaves_out_the_optional_steps_and_says_so(perturbed_project: Path, tmp_path: Path):
    """A budget the first candidate alone exhausts (1 s): keypoint adjustment, the database's own
    tracks and the refit on all pairs do not start; the output is the candidate the held-out pairs
    chose, complete, and the report and the run's last line name what was left out."""
    out = tmp_path / "out"
    result = run_cli("refine", perturbed_project / "sparse" / "0", perturbed_project / "images", "-o", out,
                     "--device", "cpu", "--set", "time_budget=1", "-q")
    assert result.exit_code == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    summary, stages = report["summary"], report["stages"]
    assert summary["not_run_for_time"] == ["keypoint_adjustment", "user_tracks", "refit_all_pairs", "own_noise"]
    for k in summary["not_run_for_time"]:
        assert stages[k]["decided_by"] == "not run: time budget" and not stages[k]["kept"]
        assert stages[k]["expected_s"] > 0 and stages[k]["at_s"] > 1
    assert summary["stages_kept"] == ["feature_stage"] and not summary["heldout_sampson_px"]["refit_on_all_pairs"]
    assert summary["line"].endswith("; not run for the time budget: keypoint adjustment, feature stage on the"
                                    " database's own matches, refit on all pairs, the own-noise check")
    assert summary["own_noise"] is None
    assert summary["line"] in result.output
    before, after = evaluate(perturbed_project / "sparse" / "0"), evaluate(out)
    print(f"rotation error {before['rotation_deg']['mean']:.4f} -> {after['rotation_deg']['mean']:.4f} deg")
    assert after["rotation_deg"]["mean"] <= 0.1 * before["rotation_deg"]["mean"]
    assert pycolmap.Reconstruction(str(out)).num_points3D() > 1000


def test_intrinsics_none_keeps_camera_parameters(perturbed_project: Path, tmp_path: Path):
    out = tmp_path / "out"
    result = run_cli("refine", perturbed_project / "sparse" / "0", perturbed_project / "images", "-o", out,
                     "--iters", "30", "--refine-intrinsics", "none", "-q")
    assert result.exit_code == 0, result.stderr
    rin = pycolmap.Reconstruction(str(perturbed_project / "sparse" / "0"))
    rout = pycolmap.Reconstruction(str(out))
    assert {i: list(c.params) for i, c in rin.cameras.items()} == {i: list(c.params) for i, c in rout.cameras.items()}
    assert identity(rin) == identity(rout)
    # --iters runs the joint stage after the feature stage too, and the held-out pairs decide it
    report = json.loads((out / "report.json").read_text())
    assert report["settings"]["iters"] == 30 and len(report["loss_history"]) > 1 and (out / "field.pt").is_file()
    assert report["final_losses"]["epipolar"] < 1.0  # px
    assert report["alignment_to_input"]["scale"] > 0 and report["timings_s"]["per_iteration_ms"] > 0
    joint = report["stages"]["joint_stage"]
    assert joint["decided_by"] == "heldout"
    px = joint["heldout"]["sampson_px"]
    # a refusal has a reason: worse than its start or the input, or, where the feature stage is refitted on all
    # pairs (tie_keeps false), not significantly better than its start; a kept one is not worse than the input
    assert joint["kept"] or not joint["tie_keeps"] or px["joint"] > px["start"] or px["joint"] > px["input"]
    assert not joint["kept"] or px["joint"] <= px["input"]
    refit = report["stages"].get("refit_all_pairs")
    assert joint["kept"] != bool(refit and refit["kept"])  # a kept joint stage is not refitted; else the refit is


def test_a_failed_own_noise_check_leaves_the_run_whole(perturbed_project: Path, tmp_path: Path, monkeypatch):
    """The own-noise check runs on the written model; where it fails, the run still ends with the
    model and says why in the report (no feature stage, no joint stage: the check alone matters)."""
    import colporf.refine as cref

    def fails(*args, **kwargs):
        raise RuntimeError("BundleAdjuster: no residuals")

    monkeypatch.setattr(cref, "own_noise", fails)
    out = tmp_path / "out"
    result = run_cli("refine", perturbed_project / "sparse" / "0", perturbed_project / "images", "-o", out,
                     "--iters", "0", "--no-feature-stage", "-q")
    assert result.exit_code == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["summary"]["own_noise"] is None and "own noise" not in report["summary"]["line"]
    assert report["stages"]["own_noise"] == {"kept": False, "decided_by": "error",
                                             "error": "BundleAdjuster: no residuals"}
    assert pycolmap.Reconstruction(str(out)).num_points3D() > 1000


def test_text_model_in_text_model_out(perturbed_project: Path, tmp_path: Path):
    text = tmp_path / "project" / "sparse" / "0"
    text.mkdir(parents=True)
    pycolmap.Reconstruction(str(perturbed_project / "sparse" / "0")).write_text(str(text))
    out, short = tmp_path / "out", ["--iters", "10", "--no-feature-stage", *TINY_JOINT_ARGS]  # the format, not accuracy
    result = run_cli("refine", text, perturbed_project / "images", "-o", out, *short,
                     "--database", perturbed_project / "database.db", "-q")
    assert result.exit_code == 0, result.stderr
    assert (out / "images.txt").is_file() and not (out / "images.bin").exists()
    overwrite = run_cli("refine", text, perturbed_project / "images", "-o", out, *short, "--overwrite",
                        "--database", perturbed_project / "database.db", "-q")
    assert overwrite.exit_code == 0, overwrite.stderr
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out")] == []
