"""The held-out pairs: a fixed split that cuts no image off, kept out of the workspace database,
and a Sampson measure on them that ranks camera sets by their pose error and does not call a tie
a gain."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import pycolmap

from colporf.colmap.cameras import physical_groups
from colporf.colmap.colmap_io import load_images, read_matches, read_model
from colporf.colmap.workspace import (build_workspace, registered_ids, split_heldout, to_user_names,
                                      with_user_heldout_pairs)
from colporf.colmap.writer import triangulate
from colporf.config import RefineConfig
from colporf.evaluate import evaluate, perturb
from colporf.features.evidence import (Evidence, evidence, heldout_distances, own_noise, point_halves,
                                       significantly_lower)
from colporf.features.sift_ba import FeatureResult, adjust, bundle_adjust
from colporf.refine import (USER_TRACKS, Clock, choose_feature_stage, keypoint_gate, own_ka_must_gain, own_tracks_win,
                            refit_all_pairs, user_tracks_stage)
from colporf.report import LOOSE_PP_DEG, loose_camera

from conftest import BUNDLED


def test_split_is_fixed_and_leaves_every_image_its_pairs():
    names = {i: f"{i:03d}.png" for i in range(12)}
    pairs = [(a, b) for a in range(12) for b in range(a + 1, 12) if b - a <= 3]
    held = split_heldout(pairs, names, 0.25, min_pairs=3)
    assert held == split_heldout(list(reversed(pairs)), names, 0.25, min_pairs=3)  # order-free
    assert 0 < len(held) <= 0.25 * len(pairs)
    for i in names:
        assert sum(i in p for p in pairs if p not in held) >= 3
    assert split_heldout(pairs, names, 0.0) == set()


def test_heldout_pairs_are_out_of_the_database_and_rank_poses(tmp_path: Path):
    rec = read_model(BUNDLED / "sparse" / "0")
    full = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "full")
    ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws", holdout=0.1)
    held = {(p.image_id1, p.image_id2) for p in ws.heldout}
    assert len(held) == int(0.1 * len(full.pairs)) and not full.heldout
    in_db = set(read_matches(ws.database, sorted(ws.names)).pairs)
    assert in_db and not {frozenset(p) for p in in_db} & {frozenset(p) for p in held}
    assert len(in_db) + len(held) == len(full.pairs)
    every = with_user_heldout_pairs(ws, tmp_path / "all.db")  # for the refit on all pairs
    assert len(read_matches(every, sorted(ws.names)).pairs) == len(full.pairs)
    dist = heldout_distances({"sfm": ws.rec, **{f"{d}": perturb(pycolmap.Reconstruction(ws.rec), d, 0.0, 0)
                                                for d in (0.02, 0.05, 0.2, 1.0)}}, ws.heldout)
    assert len({len(v) for v in dist.values()}) == 1  # the same matches for every candidate
    err = {k: float(v.mean()) for k, v in dist.items()}
    print(err)
    assert err["sfm"] < 0.3  # px: the SfM poses (its own BA used these matches)
    assert err["sfm"] < err["0.02"] < err["0.05"] < err["0.2"] < err["1.0"]
    assert significantly_lower(dist["sfm"], dist["0.05"]) and significantly_lower(dist["0.05"], dist["1.0"])
    assert not significantly_lower(dist["1.0"], dist["sfm"])
    noise = np.random.default_rng(0).normal(0.0, 0.05, len(dist["sfm"]))
    assert not significantly_lower(dist["sfm"] + noise, dist["sfm"])  # a tie is not a gain


def test_keypoint_gate_keeps_only_what_the_heldout_pairs_prefer(tmp_path: Path):
    """Keypoint adjustment's cameras are kept when the held-out pairs agree better with them (the
    SfM poses against a 0.2 deg perturbation of them) and refused when they agree worse, with the
    figures. A tie keeps them, except against the input's cameras (or with ``tie_keeps`` off)."""
    rec = read_model(BUNDLED / "sparse" / "0")
    ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws", holdout=0.1)
    worse = perturb(pycolmap.Reconstruction(ws.rec), 0.2, 0.0, 0)
    ev = evidence(ws.rec, ws, tmp_path / "log")
    stats = {"keypoints_moved": 1}
    for start, adjusted, expected in ((worse, ws.rec, True), (ws.rec, worse, False)):
        stages: dict = {}
        assert keypoint_gate(ws, start, adjusted, ev, ev, ev, stats, stages) is expected
        ka = stages["keypoint_adjustment"]
        assert ka["kept"] is expected and ka["decided_by"] == "heldout" and ka["keypoints_moved"] == 1
        held = ka["heldout"]["sampson_px"]
        assert (held["with"] < held["without"]) is expected
    tied = pycolmap.Reconstruction(worse)
    assert keypoint_gate(ws, worse, tied, ev, ev, ev, stats, {})
    assert not keypoint_gate(ws, worse, tied, ev, ev, ev, stats, {}, tie_keeps=False)
    assert not keypoint_gate(ws, ws.rec, pycolmap.Reconstruction(ws.rec), ev, ev, ev, stats, {})
    stages = {}  # a tenth of the database's observations lost: refused whatever the held-out pairs say
    ev_lost = Evidence(ev.mean_reprojection_error_px, int(0.9 * ev.observations), ev.points)
    assert not keypoint_gate(ws, worse, ws.rec, ev_lost, ev, ev, stats, stages)


def shift_keypoints(database: Path, image_ids: list[int], dx: float) -> None:
    """Every image's keypoints in ``database`` moved by ``dx`` px along x (a biased feature stage)."""
    db = pycolmap.Database.open(str(database))
    try:
        for i in image_ids:
            kp = db.read_keypoints(i)
            kp[:, 0] += dx
            db.update_keypoints(i, kp.astype(np.float32))
    finally:
        db.close()


def test_heldout_pairs_refuse_a_stage_that_fits_its_own_matches_better_and_the_truth_worse(tmp_path: Path):
    """Every third image's keypoints in the workspace database shifted by 1.5 px (what a biased
    feature stage gives): a bundle adjustment of the poses on them fits those matches better than
    the input does, and the truth worse. The old rule (lower is better on the database's matches)
    would keep it; the held-out pairs, which hold the unshifted keypoints, refuse it."""
    rec = read_model(BUNDLED / "sparse" / "0")
    ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / "ws", holdout=0.1)
    log, ids = tmp_path / "log", sorted(ws.names)
    shift_keypoints(ws.database, ids[::3], 1.5)
    ev_in = evidence(ws.rec, ws, log)
    tri = triangulate(ws.rec, ws.database, ws.images, tmp_path / "tri", log)
    groups = physical_groups(tri, registered_ids(tri), {})  # intrinsics fixed: only the poses absorb the shift
    biased = bundle_adjust(tri, groups, 1, log)
    ev = evidence(biased, ws, log)
    gt = read_model(BUNDLED / "gt")
    err = {k: evaluate(to_user_names(r, ws.names), gt)["rotation_deg"]["mean"] for k, r in (("input", ws.rec),
                                                                                          ("biased", biased))}
    print(f"database matches {ev_in.mean_reprojection_error_px:.3f} -> {ev.mean_reprojection_error_px:.3f} px;"
          f" rotation error {err['input']:.3f} -> {err['biased']:.3f} deg")
    assert ev.not_worse_than(ev_in) and ev.sane(ev_in)  # fits its own matches better
    assert err["biased"] > err["input"] + 0.05  # and the truth worse
    stages = {"input": {"kept": True}}
    chosen, _, _ = choose_feature_stage(ws, {"feature_stage": FeatureResult(biased, ws.database, groups)}, ev_in,
                                     stages, log)
    assert chosen == "input" and stages["feature_stage"]["kept"] is False
    assert stages["feature_stage"]["heldout_px"] > stages["input"]["heldout_px"]


def test_the_databases_own_matches_replace_denser_tracks_only_where_the_heldout_pairs_prefer_them(tmp_path: Path):
    """The feature stage on the database's own matches (:func:`user_tracks_stage`) against a
    result of other tracks. Where those other tracks are biased (every third image's keypoints
    1.5 px off), the own matches' cameras are kept, the other stages are marked replaced, and
    the refit on all pairs takes the held-out pairs from the user's matches. Where the database's
    own keypoints are the biased ones, they are refused and the other result stays, without
    their keypoint adjustment (they are too far behind for it to matter)."""
    rec, gt = read_model(BUNDLED / "sparse" / "0"), read_model(BUNDLED / "gt")
    conf = RefineConfig()
    err = lambda r, ws: evaluate(to_user_names(r, ws.names), gt)["rotation_deg"]["mean"]  # noqa: E731
    results = {}
    for biased in ("other", "own"):
        ws = build_workspace(rec, BUNDLED / "images", BUNDLED / "database.db", tmp_path / biased / "ws", holdout=0.1)
        log, ids, folder = tmp_path / biased / "log", sorted(ws.names), tmp_path / biased / "feature"
        folder.mkdir()
        other_db = folder / "other.db"
        other_db.write_bytes(ws.database.read_bytes())
        shift_keypoints(other_db if biased == "other" else ws.database, ids[::3], 1.5)
        other = adjust(ws, other_db, conf.intrinsics.mode, conf.features, log, False)
        images = load_images(ws.rec, ids, ws.images, conf.render.max_image_size, show_progress=False)
        ev_in, ev_other = evidence(ws.rec, ws, log), evidence(other.rec, ws, log)
        stages = {"feature_stage": {"kept": True, "tracks_used": True}}
        feat, start, _ = user_tracks_stage(ws, conf, other, other.rec, ev_other, ev_in, "physical", stages,
                                           folder / USER_TRACKS, log, False, images, ids, Clock(0.0, 0.0))
        own = stages[USER_TRACKS]
        results[biased] = (err(other.rec, ws), err(start, ws), own["heldout"]["sampson_px"])
        print(biased, results[biased])
        if biased == "other":
            assert own["kept"] and own["decided_by"] == "heldout" and start is feat.rec
            assert feat.database == folder / USER_TRACKS / "database_ka.db"  # its keypoint adjustment kept
            assert stages["feature_stage"]["kept"] is False and stages["feature_stage"]["replaced_by"] == USER_TRACKS
            assert err(start, ws) < 0.5 * err(other.rec, ws)
            refit = refit_all_pairs(ws, conf, feat, start, ev_in, stages, folder, log, False, images, ids,
                                    Clock(0.0, 0.0))
            assert refit is not None and stages["refit_all_pairs"]["kept"]
            assert len(read_matches(refit.database, ids).pairs) == len(ws.pairs) + len(ws.heldout)
            assert err(refit.rec, ws) < 0.5 * err(other.rec, ws)
        else:
            assert not own["kept"] and start is other.rec and feat is other
            assert stages["feature_stage"]["kept"] and "replaced_by" not in stages["feature_stage"]
            assert own["heldout"]["sampson_px"]["own_matches"] > own["heldout"]["sampson_px"]["before"]
            # so far behind that their keypoint adjustment could not make them win: it is not run
            assert own["keypoint_adjustment"]["decided_by"].startswith("not run")
            assert not (folder / USER_TRACKS / "database_ka.db").exists()


def test_a_failing_own_matches_stage_leaves_the_run_as_it_was(tmp_path: Path, monkeypatch):
    """The second feature stage is optional: where it fails (no point triangulated), the denser
    result stands and the report says why."""
    import colporf.refine as cref
    from colporf import ColporfError

    def fails(*a, **kw):
        raise ColporfError("no 3D point could be triangulated from the matches with the input poses")

    ws = build_workspace(read_model(BUNDLED / "sparse" / "0"), BUNDLED / "images", BUNDLED / "database.db",
                         tmp_path / "ws", holdout=0.1)
    feat, ev = FeatureResult(ws.rec, ws.database, []), Evidence(0.5, 100, 10)
    monkeypatch.setattr(cref, "adjust", fails)
    stages: dict = {}
    out = user_tracks_stage(ws, RefineConfig(), feat, ws.rec, ev, ev, "physical", stages, tmp_path / "own",
                            tmp_path / "log", False, None, sorted(ws.names), Clock(0.0, 0.0))
    assert out == (feat, ws.rec, ev)
    assert stages[USER_TRACKS]["kept"] is False and "no 3D point" in stages[USER_TRACKS]["error"]
    # without held-out pairs it is not tried: the database's matches would judge it on what it fits
    whole = build_workspace(read_model(BUNDLED / "sparse" / "0"), BUNDLED / "images", BUNDLED / "database.db",
                            tmp_path / "whole")
    stages = {}
    out = user_tracks_stage(whole, RefineConfig(), feat, whole.rec, ev, ev, "physical", stages, tmp_path / "own",
                            tmp_path / "log", False, None, sorted(whole.names), Clock(0.0, 0.0))
    assert out == (feat, whole.rec, ev)
    assert stages[USER_TRACKS] == {"kept": False, "decided_by": "no held-out pairs"}


def test_the_clock_starts_an_optional_step_only_if_it_ends_within_the_budget():
    stages: dict = {}
    clock = Clock(time.perf_counter() - 100.0, budget=150.0, unit=30.0)  # 100 s spent
    assert clock.allows("feature_stage_cameras_apart", stages) and stages == {}  # 1 unit: 130 s
    assert not clock.allows("keypoint_adjustment", stages)  # 2 units: 160 s
    entry = stages["keypoint_adjustment"]
    assert entry["kept"] is False and entry["decided_by"] == "not run: time budget"
    assert entry["expected_s"] == 60.0 and 100.0 <= entry["at_s"] < 110.0
    assert Clock(time.perf_counter() - 1e6, budget=0.0, unit=1e6).allows("refit_all_pairs", stages)  # 0: no budget


def test_the_databases_own_tracks_need_a_margin_besides_significance():
    """A difference the held-out pairs call significant but smaller than USER_TRACKS_MARGIN (DTU
    scan65: 0.25-0.45 %) leaves the denser tracks; a larger one (tank: 7.8 %) replaces them."""
    before = np.random.default_rng(0).uniform(0.1, 0.6, 20000)
    assert significantly_lower(0.995 * before, before) and not own_tracks_win(0.995 * before, before)
    assert own_tracks_win(0.95 * before, before) is True  # a bool: it goes into report.json
    assert not own_tracks_win(before, before) and not own_tracks_win(1.05 * before, before)


def test_what_the_own_tracks_keypoint_adjustment_would_have_to_gain():
    """The gain that would bring the own tracks to the margin: where they win without it, none;
    1000 synthetic images' own tracks (0.2697 against 0.2393 px) would have needed 12 %."""
    before = np.random.default_rng(0).uniform(0.1, 0.6, 20000)
    assert own_ka_must_gain(0.95 * before, before) < 0 and own_tracks_win(0.95 * before, before)
    assert abs(own_ka_must_gain(before, before) - 0.01) < 1e-12
    must = own_ka_must_gain(before * 0.2697 / 0.2393, before)
    assert 0.12 < must < 0.13
    assert not own_tracks_win((1 - must) * 1.001 * before * 0.2697 / 0.2393, before)
    assert own_tracks_win((1 - must) * 0.999 * before * 0.2697 / 0.2393, before)


def test_where_the_input_is_kept_the_candidate_ranked_first_keeps_fewer_parameters(monkeypatch):
    """Every candidate refused: the one ranked first (which keypoint adjustment and the database's
    own tracks then work on) is the first in order of freedom unless a later one is significantly
    better, not merely the lowest mean (tank with a tenth of its pairs deleted: 1.0493 against
    1.0529 px sent the own tracks into per-image intrinsics)."""
    import types
    import colporf.refine as cref

    rng = np.random.default_rng(0)
    base = 1.0 + rng.exponential(0.5, 4000)
    noise = rng.normal(0.0, 0.3, 4000)
    noise -= noise.mean()
    for apart, ranked in ((base - 0.003 + noise, "feature_stage"),  # lower mean, within the noise
                          (base - 0.2 + 0.1 * noise, "feature_stage_cameras_apart")):  # significantly lower
        dist = {"input": base - 0.5, "feature_stage": base, "feature_stage_cameras_apart": apart}
        assert apart.mean() < base.mean()
        monkeypatch.setattr(cref, "heldout_distances", lambda recs, heldout, d=dist: {k: d[k] for k in recs})
        monkeypatch.setattr(cref, "evidence", lambda rec, ws, log: Evidence(0.5, 1000, 100))
        ws = types.SimpleNamespace(rec="input cameras", heldout=[])
        candidates = {k: FeatureResult(k, Path("db"), []) for k in ("feature_stage", "feature_stage_cameras_apart")}
        stages: dict = {}
        chosen, first, _ = choose_feature_stage(ws, candidates, Evidence(0.5, 1000, 100), stages, Path("log"))
        assert chosen == "input" and first == ranked


def test_own_noise_grows_as_the_evidence_shrinks(tmp_path: Path):
    """The halves check (:func:`own_noise`): two random halves of the points, disjoint and together
    all of them, each bundle-adjusted alone; with a tenth of the points the halves' rotations,
    principal points and focal lengths land further apart than with all of them (the bundled SfM
    model, focal length and principal point freed); a held camera reports none."""
    rec = read_model(BUNDLED / "sparse" / "0")
    a, b = point_halves(rec)
    assert not set(a.points3D) & set(b.points3D) and set(a.points3D) | set(b.points3D) == set(rec.points3D)
    assert abs(a.num_points3D() - b.num_points3D()) <= 1 and set(point_halves(rec)[0].points3D) == set(a.points3D)
    few = pycolmap.Reconstruction(rec)
    for pid in [p for k, p in enumerate(sorted(few.points3D)) if k % 10]:
        few.delete_point3D(pid)
    noise = {}
    for name, model in (("all", rec), ("a tenth", few)):
        groups = physical_groups(model, registered_ids(model), {})
        for g in groups:
            g.free = "focal-pp"
        noise[name] = own_noise(model, groups, 1, tmp_path / "log")
    print({k: {f: round(v[f], 4) for f in ("halves_apart_deg", "principal_point_noise_px", "focal_noise_pct")}
           for k, v in noise.items()}, rec.num_points3D(), few.num_points3D())
    assert noise["all"]["points"] == rec.num_points3D() and noise["a tenth"]["points"] == few.num_points3D()
    for figure in ("halves_apart_deg", "principal_point_noise_px", "principal_point_noise_deg", "focal_noise_pct"):
        assert 0 < noise["all"][figure] < 0.5 * noise["a tenth"][figure], figure
    f = rec.cameras[next(iter(rec.cameras))].mean_focal_length()
    assert noise["all"]["principal_point_noise_deg"] == pytest.approx(
        np.degrees(np.arctan(noise["all"]["principal_point_noise_px"] / f)), rel=0.01)
    for g in groups:
        g.free = "none"  # a camera held: nothing of it to report
    held = own_noise(few, groups, 1, tmp_path / "log")
    assert held["principal_point_noise_px"] is None and held["focal_noise_pct"] is None


def test_a_loose_principal_point_is_warned_of():
    """The report warns where the own noise of the freed principal point is worth more than
    ``LOOSE_PP_DEG`` of rotation (the plain scene: 3.2 px, 0.31 deg), and says what removes it;
    not where it is tight, where no camera was freed or where the check did not run."""
    noise = {"principal_point_noise_px": 3.2, "principal_point_noise_deg": 0.31}
    (warning,) = loose_camera(noise)
    assert "3.2 px" in warning and "0.31 deg" in warning and "--refine-intrinsics none" in warning
    assert loose_camera({**noise, "principal_point_noise_deg": LOOSE_PP_DEG}) == []
    assert loose_camera({"principal_point_noise_px": None, "principal_point_noise_deg": None}) == []
    assert loose_camera(None) == []
