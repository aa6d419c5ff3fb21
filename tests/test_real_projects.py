"""Projects as users bring them (issues 8, 18): distorted per-image cameras, portrait and landscape
photos of one camera, per-image cameras over-fitted by SfM, names with sub-folders and spaces,
databases laid out differently from the model, and memory that does not grow per pixel beyond
the stored colour."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from colporf.colmap.cameras import radial_k2, turned
from colporf.colmap.workspace import build_workspace, to_user_names
from colporf.config import FeatureConfig, RefineConfig
from colporf.evaluate import evaluate
from colporf.features.evidence import SANE_LOSS, evidence
from colporf.features.sift_ba import adjust, bundle_adjust, camera_groups, densify
from colporf.refine import choose_feature_stage, load_scene
from conftest import BUNDLED, camera_layout, copy_project, run_cli, tree_hashes
from variants import DISTORTION, TRUE, distorted, layouts, one_camera, overfitted, radial, read_db, upscaled

BUNDLED_PROJECT = BUNDLED / "sparse" / "0", BUNDLED / "images", BUNDLED / "database.db"


def refine(project: Path, tmp_path: Path) -> tuple[pycolmap.Reconstruction, dict, dict]:
    """`colporf refine` with the CPU defaults (the feature stage; no joint stage after it), as a user runs it."""
    before = tree_hashes(project)
    out = tmp_path / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, "--device", "cpu", "-q")
    assert result.exit_code == 0, result.output + result.stderr
    assert tree_hashes(project) == before  # inputs untouched
    rec_in, rec_out = pycolmap.Reconstruction(str(project / "sparse" / "0")), pycolmap.Reconstruction(str(out))
    gt = pycolmap.Reconstruction(str(project / "gt"))
    # same images (ids, names), cameras (ids, models or the same + k2, sizes), rigs and frames
    assert {i: (im.name, im.camera_id, im.frame_id) for i, im in rec_in.images.items()} == \
           {i: (im.name, im.camera_id, im.frame_id) for i, im in rec_out.images.items()}
    assert camera_layout(rec_in) == camera_layout(rec_out)
    assert sorted(rec_in.rigs) == sorted(rec_out.rigs) and sorted(rec_in.frames) == sorted(rec_out.frames)
    assert rec_out.num_points3D() > 1000
    errors = {"in": evaluate(rec_in, gt)["rotation_deg"]["mean"], "out": evaluate(rec_out, gt)["rotation_deg"]["mean"]}
    report = json.loads((out / "report.json").read_text())
    print(f"rotation error {errors['in']:.3f} -> {errors['out']:.3f} deg; stages "
          + ", ".join(f"{k}: {v['evidence']['mean_reprojection_error_px']:.3f} px / {v['evidence']['observations']}"
                      f"{'' if v['kept'] else ' (not kept)'}" for k, v in report["stages"].items() if "evidence" in v))
    return rec_out, report, errors


def never_worse(report: dict) -> None:
    """The output agrees with the held-out pairs' matches at least as well as the input, and keeps
    the database's observations (the sanity bound)."""
    held = report["summary"]["heldout_sampson_px"]
    assert held["output"] <= held["input"]
    kept = [s["evidence"] for s in report["stages"].values() if s["kept"]]
    assert kept[-1]["observations"] >= (1 - SANE_LOSS) * kept[0]["observations"]


def test_a_stage_that_makes_things_worse_is_not_kept(tmp_path: Path):
    """A joint stage pushed off course (pose learning rate x200) is caught on the held-out matches:
    the output keeps the poses it started from, and the report says why."""
    project = copy_project(tmp_path / "project")
    out = tmp_path / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, "--iters", "40",
                     "--no-feature-stage", "--set", "pose.lr=1.0", "--set", "pose.start=0", "-q")
    assert result.exit_code == 0, result.stderr
    assert "joint_stage not kept" in result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["stages"]["joint_stage"]["kept"] is False
    rin, rout = pycolmap.Reconstruction(str(project / "sparse" / "0")), pycolmap.Reconstruction(str(out))
    for i, im in rin.images.items():
        assert np.abs(im.cam_from_world().matrix() - rout.images[i].cam_from_world().matrix()).max() < 1e-9
    assert report["summary"]["max_rotation_change_deg"] < 1e-4  # arccos near 1: ~1e-6 deg of round-off


def test_distorted_opencv_camera_per_image(tmp_path: Path):
    project = distorted(tmp_path / "project")
    rec, report, err = refine(project, tmp_path)
    assert err["out"] < 0.2 * err["in"]
    never_worse(report)
    assert report["summary"]["num_camera_groups"] == 1  # 24 COLMAP cameras, one physical camera
    k = np.array([c.params[4:] for c in rec.cameras.values()])
    assert np.abs(k - DISTORTION).max(0)[0] < 0.02  # k1 recovered (it starts at the truth, must stay)
    assert report["warnings"] == []


def test_portrait_landscape_subfolders_spaces_and_a_foreign_database(tmp_path: Path):
    project = layouts(tmp_path / "project")
    rec, report, err = refine(project, tmp_path)
    assert err["out"] < 0.2 * err["in"]
    never_worse(report)
    assert report["summary"]["num_camera_groups"] == 1  # portrait and landscape: one camera, half turned
    assert [len(g["turned"]) for g in report["summary"]["cameras_regrouped"]] == [12]
    landscape, portrait = (next(c for c in rec.cameras.values() if (c.width > c.height) == w) for w in (True, False))
    assert np.abs(np.array(turned(landscape, 1).params) - portrait.params).max() < 1e-6  # consistent cameras
    assert any(" " in im.name and "/" in im.name for im in rec.images.values())


def test_overfitted_cameras_per_image_are_refined_as_one_camera(tmp_path: Path):
    """A camera per image, each off the truth by up to 8 % in focal length and 0.03 in distortion,
    poses fitted to them (what a per-image SfM leaves): the photos say one camera, so the feature
    stage refines one, recovers it, and the held-out pairs keep it over the cameras apart."""
    project = overfitted(tmp_path / "project")
    gt = pycolmap.Reconstruction(str(project / "gt"))
    rec = pycolmap.Reconstruction(str(project / "sparse" / "0"))
    ws = build_workspace(rec, project / "images", project / "database.db", tmp_path / "ws", holdout=0.1)
    conf, log = FeatureConfig(), tmp_path / "log"
    dense = densify(ws, conf, tmp_path / "dense.db", log, show_progress=False)
    results = {shared: adjust(ws, dense, "all", conf, log, show_progress=False,
                              layout="physical" if shared else "apart") for shared in (True, False)}
    err = {k: evaluate(to_user_names(r.rec, ws.names), gt)["rotation_deg"]["mean"] for k, r in results.items()}
    cam = results[True].groups[0].camera
    print(f"rotation error: input {evaluate(rec, gt)['rotation_deg']['mean']:.3f}, one camera {err[True]:.4f},"
          f" cameras apart {err[False]:.4f} deg; camera {np.round(cam.params, 3)}")
    assert len(results[True].groups) == 1 and cam.model_name == "RADIAL"  # distortion freed: k2 too
    assert abs(cam.params[0] / TRUE.params[0] - 1) < 0.005
    assert np.abs(cam.params[1:3] - TRUE.params[2:4]).max() < 1.0
    assert err[True] < 0.7 * err[False]
    stages = {"input": {"kept": True}}
    chosen, _, _ = choose_feature_stage(ws, {"feature_stage": results[True], "feature_stage_cameras_apart":
                                          results[False]}, evidence(ws.rec, ws, log), stages, log)
    assert chosen == "feature_stage"
    assert stages["feature_stage"]["heldout_px"] < stages["feature_stage_cameras_apart"]["heldout_px"]
    assert stages["feature_stage"]["groups"][0]["camera_ids"] == sorted(rec.cameras)


def test_scene_holds_three_bytes_per_pixel(tmp_path: Path):
    """Memory per input pixel after the scene is built: the uint8 colour, nothing per pixel else
    (no unprojection tables), whatever the resolution; above the cap, images are stored capped."""
    factor, conf = 4, RefineConfig()
    conf.render.max_image_size = 0  # full resolution: the worst case
    small = load_scene(pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0")), BUNDLED / "images",
                       BUNDLED / "database.db", tmp_path / "ws1", conf)
    model, images, database = upscaled(BUNDLED_PROJECT, factor, tmp_path / "big")
    big = load_scene(pycolmap.Reconstruction(str(model)), images, database, tmp_path / "ws2", conf)
    px_small, px_big = len(small.rgb), len(big.rgb)
    assert px_big == factor**2 * px_small
    per_pixel = (big.nbytes() - small.nbytes()) / (px_big - px_small)
    print(f"scene bytes: {small.nbytes() / 2**20:.1f} MiB at {px_small} px, {big.nbytes() / 2**20:.1f} MiB at"
          f" {px_big} px: {per_pixel:.3f} B per added pixel")
    assert per_pixel <= 3.01
    conf.render.max_image_size = 640  # the cap: stored at 640x480, rays still through the full cameras
    capped = load_scene(pycolmap.Reconstruction(str(model)), images, database, tmp_path / "ws3", conf)
    assert len(capped.rgb) == 4 * px_small
    assert float(capped.pix_scale.max()) == float(capped.pix_scale.min()) == factor / 2


def test_real_benchmark_quick_mode_prints_the_summary(tmp_path: Path):
    """benchmarks/real.py --quick (the bundled scene through the same code as tank and mouse) runs
    and prints the summary table and line, so the real-capture benchmark cannot rot; with
    --score-removed, the run's database lacks exactly the pairs it scores afterwards."""
    root = Path(__file__).resolve().parents[1]
    before = tree_hashes(BUNDLED)
    done = subprocess.run([sys.executable, str(root / "benchmarks" / "real.py"), "--quick", "--score-removed", "0.1",
                           "--out", str(tmp_path)], capture_output=True, text=True, cwd=root / "benchmarks")
    assert done.returncode == 0, done.stderr[-2000:]
    assert tree_hashes(BUNDLED) == before
    rows = json.loads((tmp_path / "real.json").read_text())
    assert rows[0]["exit"] == 0 and rows[0]["summary"]["heldout_sampson_px"]["output"] is not None
    assert "| bundled | 0 |" in done.stdout and f"bundled: {rows[0]['summary']['line']}" in done.stdout
    assert f" | {rows[0]['summary']['own_noise']['noise_deg']:.3f} | feature_stage" in done.stdout  # its column
    removed = rows[0]["removed_pairs"]
    _, pairs = read_db(BUNDLED / "database.db")
    _, kept = read_db(tmp_path / "bundled-removed" / "database.db")
    names = {(a, b) for a, b, _ in pairs}
    assert {(a, b) for a, b, _ in kept} < names and len(names) - len(kept) == removed["pairs"] > 0
    assert f"{removed['input']:.4f} -> {removed['output']:.4f}" in done.stdout
    assert removed["output"] < removed["input"]  # the bundled SfM's poses are 0.3 deg off: pairs it never saw agree


def test_room_benchmark_quick_mode_bounds_the_held_out_figure(tmp_path: Path):
    """benchmarks/room.py --quick: on the bundled scene (poses 0.3 deg off), poses fitted to the
    held-out pairs themselves score far below the input there, and lower still with the cameras'
    focal length and principal point (0.7 and 1.8 px off the truth) fitted too; the same fit on the
    other pairs comes close to that; the input re-adjusted without the held-out pairs scores above
    the same re-adjustment with them."""
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, str(root / "benchmarks" / "room.py"), "--quick", "--out", str(tmp_path)],
                          capture_output=True, text=True, cwd=root / "benchmarks")
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads((tmp_path / "room.json").read_text())["bundled"]
    assert r["fitted_cameras"] < r["fitted"] < 0.8 * r["input"]
    assert r["fitted_cameras"] < r["fitted_others_cameras"] < 0.8 * r["input"]
    assert r["readjusted_all"] < r["readjusted"]
    assert f"| bundled | {r['pairs']} | {r['matches']} | {r['input']:.4f} |" in done.stdout


def test_a_capture_rebuilt_on_one_camera_registers_its_photos_on_one_camera(tmp_path: Path):
    """``variants.one_camera`` (benchmarks/real.py tank-one, mouse-one): the photos of one size on
    one camera, its keypoints and verified pairs, COLMAP's incremental mapper, the input untouched."""
    before = tree_hashes(BUNDLED)
    model, images, database = one_camera(BUNDLED_PROJECT, tmp_path / "one")
    assert tree_hashes(BUNDLED) == before and images == BUNDLED / "images"
    assert database.parent == tmp_path / "one" and database.is_file()
    rec, src = pycolmap.Reconstruction(str(model)), pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0"))
    assert len(rec.cameras) == 1 and rec.num_reg_images() == src.num_reg_images()
    assert {im.name for im in rec.images.values()} == {im.name for im in src.images.values()}
    cam = next(iter(rec.cameras.values()))
    assert cam.model_name == "SIMPLE_RADIAL" and abs(cam.params[0] / src.cameras[1].params[0] - 1) < 0.05
    assert rec.compute_mean_reprojection_error() < 1.0


def test_a_capture_derived_at_a_larger_size_keeps_every_match_where_it_was(tmp_path: Path):
    """``variants.upscaled`` (benchmarks/real.py --upscale's derived capture): images, cameras, the
    model's observations and the database's keypoints and two-view geometries at twice the size."""
    before = tree_hashes(BUNDLED)
    model, images, database = upscaled(BUNDLED_PROJECT, 2.0, tmp_path / "x2")
    assert tree_hashes(BUNDLED) == before
    shutil.copy(BUNDLED / "database.db", tmp_path / "bundled.db")  # pycolmap writes to a database it opens
    src, big = pycolmap.Reconstruction(str(BUNDLED / "sparse" / "0")), pycolmap.Reconstruction(str(model))
    for cam_id, cam in src.cameras.items():
        c2 = big.cameras[cam_id]
        assert (c2.width, c2.height) == (2 * cam.width, 2 * cam.height)
        np.testing.assert_allclose(c2.params[:3], 2 * np.asarray(cam.params[:3]))  # SIMPLE_RADIAL f, cx, cy
    for image_id, img in src.images.items():
        cam = src.cameras[img.camera_id]
        assert cv2.imread(str(images / img.name)).shape[:2] == (2 * cam.height, 2 * cam.width)
        xy, xy2 = (np.array([p.xy for p in im.points2D]) for im in (img, big.images[image_id]))
        np.testing.assert_allclose(xy2, 2 * xy)
        seen = [k for k, p in enumerate(img.points2D) if p.has_point3D()]
        uv2 = big.cameras[img.camera_id].img_from_cam(big.images[image_id].cam_from_world() *
                                                      np.array([big.points3D[img.points2D[k].point3D_id].xyz for k in seen]))
        np.testing.assert_allclose(uv2, 2 * src.cameras[img.camera_id].img_from_cam(
            img.cam_from_world() * np.array([src.points3D[img.points2D[k].point3D_id].xyz for k in seen])), atol=1e-6)
    db, db2 = pycolmap.Database.open(str(tmp_path / "bundled.db")), pycolmap.Database.open(str(database))
    try:
        checked = 0
        for (pair_id, g), g2 in zip(zip(*db.read_two_view_geometries()), db2.read_two_view_geometries()[1]):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            m = np.asarray(g.inlier_matches)
            x1, x2 = (np.c_[db.read_keypoints(i)[m[:, k], :2], np.ones(len(m))] for k, i in ((0, a), (1, b)))
            y1, y2 = (np.c_[db2.read_keypoints(i)[m[:, k], :2], np.ones(len(m))] for k, i in ((0, a), (1, b)))
            np.testing.assert_allclose(y1[:, :2], 2 * x1[:, :2], rtol=1e-6)
            if g.F is not None:  # x2' F' x1' = x2 F x1: the epipolar geometry moved with the pixels
                np.testing.assert_allclose(np.einsum("ij,jk,ik->i", y2, g2.F, y1),
                                           np.einsum("ij,jk,ik->i", x2, g.F, x1), atol=1e-6)
            if g.H is not None:  # H' x1' = 2 H x1 (homogeneous)
                h, h2 = x1 @ g.H.T, y1 @ g2.H.T
                np.testing.assert_allclose(h2[:, :2] / h2[:, 2:], 2 * h[:, :2] / h[:, 2:], rtol=1e-6, atol=1e-6)
            checked += len(m) * ((g.F is not None) + (g.H is not None))
    finally:
        db.close()
        db2.close()
    assert checked > 1000
    assert tree_hashes(BUNDLED) == before


def test_a_second_radial_term_where_the_lens_has_one(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    """Images through a RADIAL lens (k1 -0.2, k2 0.3), modelled by COLMAP's default SIMPLE_RADIAL:
    the feature stage's bundle adjustment adds k2 (features.radial_k2), recovers the lens and
    halves the rotation error of the same stage without it; the written camera is RADIAL."""
    project = radial(tmp_path / "project")
    gt = pycolmap.Reconstruction(str(project / "gt"))
    rec = pycolmap.Reconstruction(str(project / "sparse" / "0"))
    ws = build_workspace(rec, project / "images", project / "database.db", tmp_path / "ws")
    results, err = {}, {}
    for k2 in (True, False):
        conf = FeatureConfig(densify=False, radial_k2=k2)
        results[k2] = adjust(ws, ws.database, "all", conf, tmp_path / "log", show_progress=False)
        err[k2] = evaluate(to_user_names(results[k2].rec, ws.names), gt)["rotation_deg"]["mean"]
    cams = {k: results[k].rec.cameras[1] for k in results}
    true = gt.cameras[next(iter(gt.cameras))]
    grid = np.stack(np.meshgrid(np.linspace(0, 320, 9), np.linspace(0, 240, 7)), -1).reshape(-1, 2)
    # the lens as a map of the image: where each camera's ray through a pixel meets the true image
    off = {k: np.abs(true.img_from_cam(np.c_[c.cam_from_img(grid), np.ones(len(grid))]) - grid).max()
           for k, c in cams.items()}
    print(f"rotation error: input {evaluate(rec, gt)['rotation_deg']['mean']:.4f}, with k2 {err[True]:.4f},"
          f" without {err[False]:.4f} deg; lens error {off[True]:.3f} / {off[False]:.3f} px;"
          f" camera {np.round(cams[True].params, 4)}")
    assert cams[True].model_name == "RADIAL" and cams[False].model_name == "SIMPLE_RADIAL"
    assert results[True].groups[0].free == "all"
    assert off[True] < 0.5 < off[False]
    assert err[True] < 0.5 * err[False]

    # a camera that runs away gives up the k2 it gained first, then distortion, then everything
    caplog.set_level("WARNING", logger="colporf")
    groups = camera_groups(ws, ws.rec, "physical")
    groups[0].free, groups[0].camera, groups[0].focal_tolerance = "all", radial_k2(groups[0].camera, True), 1e-12
    bundle_adjust(results[False].rec, groups, 1, tmp_path / "log")
    assert [m.split("; ")[-1] for m in caplog.messages if "ran away" in m] == [
        "again without k2", "again with focal length and principal point only", "its intrinsics stay fixed"]
    assert groups[0].free == "none" and groups[0].camera.model_name == "SIMPLE_RADIAL"


def test_a_cached_derivation_is_built_once_per_source_and_option(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """tests/variants.py ``cached`` (the rig's 50 s): the second call copies the first build, other
    options build anew, and a build from other sources replaces the old entries."""
    import variants

    monkeypatch.setattr(variants, "CACHE", tmp_path / "cache")
    calls = []

    def scene(root: Path, size: int = 1) -> Path:
        calls.append(size)
        root.mkdir(parents=True)
        (root / "data").write_text("x" * size)
        return root

    build = variants.cached(scene)
    build(tmp_path / "a")
    build(tmp_path / "b", size=1)  # the default, named: the same entry
    build(tmp_path / "c", size=2)
    assert calls == [1, 2]
    assert [(tmp_path / k / "data").read_text() for k in "abc"] == ["x", "x", "xx"]

    def entries() -> list[str]:  # folders: the lock files stay
        return sorted(p.name for p in (tmp_path / "cache").iterdir() if p.is_dir())

    assert len(entries()) == 2 and not [e for e in entries() if e.startswith(".")]  # no scratch folder left
    monkeypatch.setattr(variants, "PERTURB_SEED", variants.PERTURB_SEED + 1)  # other sources
    build(tmp_path / "d")
    assert calls == [1, 2, 1] and len(entries()) == 1  # both old options' entries gone
