"""colporf refine: a COLMAP project in, a refined COLMAP model (and report.json) out.

Stages: check everything (model, database, images) and build the private workspace; feature
stage (denser SIFT + bundle adjustment, candidates per camera layout, then keypoint adjustment and
the bundle adjustment again; the same once more on the database's own matches; opt-in, the
featuremetric BA); joint PoRF optimisation (its budget by device:
:func:`colporf.config.joint_budget`); refit on all pairs; re-triangulation. Every stage is decided
on the held-out pairs (:mod:`colporf.features.evidence`), which no stage saw; the user's other verified
matches, triangulated with a stage's cameras, are a sanity bound.

OUT_DIR is assembled in the output's run folder (:mod:`colporf.rundir`: lock, checkpoints,
staging) and moved into place at the end, so it is written whole or not at all; the inputs
are only read.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
import time
from pathlib import Path

import numpy as np
import pycolmap
import torch

from . import ColporfError, logger
from .cluster import HERE, Pool
from .colmap.cameras import image_observations, invertible_fraction, set_freedom
from .colmap.colmap_io import (ImageStore, find_database, load_images, model_format, read_matches, read_model,
                               read_verified_pairs)
from .colmap.rigs import scale_fixed
from .colmap.workspace import Workspace, build_workspace, to_user_names, with_user_heldout_pairs
from .colmap.writer import (align_centres, check_finite, refined_camera, sim3_apply, to_world, triangulate,
                            updated_model)
from .config import RefineConfig, joint_budget, validate
from .features.evidence import Evidence, evidence, heldout_distances, own_noise, significantly_lower
from .features.featuremetric import featuremetric_ba, intrinsics_blocks
from .features.keypoints import adjust_keypoints, read_shapes, write_adjusted
from .features.sift_ba import FeatureResult, adjust, camera_groups, densify, with_heldout_pairs
from .geometry import rotation_angle_deg
from .porf.fields.sdf import FIELD_FILE
from .porf.model import PoRFModel
from .porf.scene import Scene, build_scene
from .porf.trainer import TrainResult, train
from .profiling import recorded, reset, step
from .report import NOT_RUN_FOR_TIME, make_report, plot_report
from .rundir import RunDir, StopSignals, atomic_write, check_overlap, fingerprint, produce, torch_save


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ColporfError("--device cuda was asked for but PyTorch sees no CUDA device")
    if name not in ("cpu", "cuda"):
        raise ColporfError(f"unknown device {name!r} (auto, cpu or cuda)")
    return torch.device(name)


def gate(name: str, new: Evidence, ref: Evidence, stages: dict, first: Evidence | None = None) -> bool:
    """Keep a stage only if it is not worse on the user's matches than what it started from (and
    than ``first``, the input, so tolerances cannot add up); record the decision."""
    kept = new.not_worse_than(ref) and (first is None or new.not_worse_than(first))
    stages[name] = {"evidence": new.to_dict(), "kept": kept}
    if not kept:
        logger.warning("%s not kept: on the database's verified matches it gives %.3f px / %d observations,"
                       " against %.3f px / %d before it", name, new.mean_reprojection_error_px, new.observations,
                       ref.mean_reprojection_error_px, ref.observations)
    return kept


DENSE_DB = "database_dense.db"  # the feature stage's denser SIFT, in the run's feature folder
USER_TRACKS = "user_tracks"  # the feature stage on the database's own matches: its stage and folder name
# The database's own tracks replace the denser ones only where the held-out pairs prefer them by at
# least this share of their mean, not by any significant difference: where they led by less, the
# denser tracks were mostly the better ones (DTU scan65, intrinsics given, 800x600: a 0.45 % lead,
# 0.1416 deg with the own tracks against 0.1273 with the denser; at 1600x1200 a 0.25 % lead, 0.1230
# against 0.1266, the one case the other way), and where the own tracks served better they led by far
# more (tank 8.0 %, the plain scene 3.6 % over the input). Mouse's own tracks, 0.17 % ahead, now stay
# out: held-out 0.7744 against 0.7731 px (2026-12-22, docs/measurements.md)
USER_TRACKS_MARGIN = 0.01


# Keypoint adjustment of the database's own tracks is not run where it would have to lower their held-out
# distances by more than this fraction for them to win (:func:`own_ka_must_gain`). What it gained there, measured:
# 0.13 % (mouse), 0.24 % (DTU scan65), 0.66 % (bundled), 1.6 % (1000 synthetic images: 0.2697 -> 0.2654 px,
# where they would have had to gain 12 %: 288 s of keypoint adjustment and its BA rounds for nothing)
OWN_KA_REACH = 0.05


def own_ka_must_gain(own: np.ndarray, before: np.ndarray) -> float:
    """The fraction by which keypoint adjustment would have to lower the own tracks' held-out
    distances (``own``) for :func:`own_tracks_win` to keep them over ``before``: negative where
    they already lead by the margin."""
    return 1.0 - (1.0 - USER_TRACKS_MARGIN) * float(before.mean()) / max(float(own.mean()), 1e-12)


def own_tracks_win(own: np.ndarray, before: np.ndarray) -> bool:
    """Whether the held-out distances under the own tracks' cameras (``own``) beat those of the
    result they would replace (``before``, the same matches): significantly, and by at least
    ``USER_TRACKS_MARGIN`` of the mean."""
    return significantly_lower(own, before) and bool(own.mean() <= (1.0 - USER_TRACKS_MARGIN) * before.mean())


CANDIDATES = {"feature_stage": "physical", "feature_stage_cameras_apart": "apart",
              "feature_stage_own_intrinsics": "own"}  # feature-stage candidate -> camera layout

# What an optional step is expected to take, in units of the first candidate's bundle adjustment rounds
# (Clock.unit). Measured, per unit: the bundled scene (4.5 s) KA and its BA 2.0, the database's own tracks
# with KA 3.1, the refit 2.4, the own noise 0.4; tank at 4000x3000 (57 s) 1.5 and 1.2; another camera layout
# repeats the unit
STEP_UNITS = {"feature_stage_cameras_apart": 1.0, "feature_stage_own_intrinsics": 1.0, "keypoint_adjustment": 2.0,
              USER_TRACKS: 3.0, "refit_all_pairs": 3.0, "own_noise": 0.5}


@dataclasses.dataclass
class Clock:
    """The run's time budget: ``budget`` seconds from ``t0`` (``RefineConfig.time_budget``; 0: none).
    An optional step starts only if the time spent plus what it is expected to take (``STEP_UNITS``
    times ``unit``, the first candidate's bundle adjustment rounds, which every optional step
    repeats in part) stays within the budget; else the step is recorded as not run. The mandatory
    steps (checks, denser SIFT and its matching, the first candidate, the held-out decision, the
    final triangulation) always run, so the output never waits on the budget: it is the best of
    what ran. A capture of many verified pairs (a video matched exhaustively: 200 frames of 1080p,
    5000 pairs) spends most of 30 min on 2 cores in those alone."""
    t0: float
    budget: float
    unit: float = 0.0

    def permits(self, seconds: float, what: str = "another bundle adjustment round") -> bool:
        """Whether ``what``, expected to take ``seconds``, ends within the budget (logged where not)."""
        spent = time.perf_counter() - self.t0
        if not self.budget or spent + seconds <= self.budget:
            return True
        logger.warning("%s not run: %.0f s spent and about %.0f s more expected, beyond the time budget of %.0f s"
                       " (--set time_budget=0 runs every step)", what, spent, seconds, self.budget)
        return False

    def allows(self, step: str, stages: dict) -> bool:
        """Whether the optional ``step`` (a key of ``STEP_UNITS``) may start; recorded in ``stages`` where not."""
        need = STEP_UNITS[step] * self.unit
        if self.permits(need, step.replace("_", " ")):
            return True
        stages[step] = {"kept": False, "decided_by": NOT_RUN_FOR_TIME, "expected_s": need,
                        "at_s": time.perf_counter() - self.t0}
        return False


def feature_stage(ws: Workspace, conf: RefineConfig, ev_in: Evidence, stages: dict, folder: Path, log: Path,
                  show_progress: bool, images: ImageStore, image_ids: list[int], clock: Clock,
                  pool: Pool = HERE) -> tuple[FeatureResult, pycolmap.Reconstruction, Evidence]:
    """Denser SIFT + bundle adjustment: (result, the model the joint stage starts from, its
    evidence). Candidates (:data:`CANDIDATES`): the photos' physical cameras each refined as one;
    where that grouped any cameras, every COLMAP camera on its own; and, where some camera is
    seen in too few images to refine its intrinsics with the evidence rule, every camera on its
    own with its own intrinsics freed (if that frees anything). The held-out pairs choose among
    them and the input (:func:`choose_feature_stage`). Then keypoint adjustment
    (:func:`keypoint_stage`), and the stage once more on the database's own matches
    (:func:`user_tracks_stage`). The denser database grows in ``folder`` (an interrupted run
    continues it). Every step after the first candidate runs as ``clock`` allows."""
    f, mode = conf.features, conf.intrinsics.mode
    dense = densify(ws, f, folder / DENSE_DB, log, show_progress, pool) if f.densify else ws.database
    t = time.perf_counter()
    with step("physical cameras"):
        physical = adjust(ws, dense, mode, f, log, show_progress, may_continue=clock.permits)
    clock.unit = time.perf_counter() - t
    if not f.bundle_adjust:
        return physical, physical.rec, ev_in
    candidates = {"feature_stage": physical}
    if any(len(g.camera_ids) > 1 for g in physical.groups) and clock.allows("feature_stage_cameras_apart", stages):
        logger.info("feature stage again with every COLMAP camera on its own")
        with step("cameras apart"):
            candidates["feature_stage_cameras_apart"] = adjust(ws, dense, mode, f, log, show_progress, layout="apart",
                                                               may_continue=clock.permits)
    apart = candidates.get("feature_stage_cameras_apart", physical)
    if (mode != "none" and any(len(g.image_ids) < f.min_images for g in apart.groups)
            and clock.allows("feature_stage_own_intrinsics", stages)):
        logger.info("feature stage again with every COLMAP camera on its own, refining its own intrinsics")
        with step("own intrinsics"):
            own = adjust(ws, dense, mode, f, log, show_progress, layout="own", may_continue=clock.permits)
        if [g.free for g in own.groups] != [g.free for g in apart.groups]:
            candidates["feature_stage_own_intrinsics"] = own
    name, first, evs = choose_feature_stage(ws, candidates, ev_in, stages, log)
    # the input kept: keypoint adjustment and the own tracks still work on the candidate ranked first
    pick = name if name != "input" else first
    stages[pick]["tracks_used"] = True
    feat = candidates[pick]
    start, ev_start = (feat.rec, evs[name]) if name != "input" else (ws.rec, ev_in)
    if conf.keypoints.adjust and clock.allows("keypoint_adjustment", stages):
        feat, start, ev_start = keypoint_stage(ws, conf, feat, start, ev_start, ev_in, CANDIDATES[pick], stages,
                                               folder, log, show_progress, images, image_ids, clock, pool)
    if f.densify and f.user_tracks:
        feat, start, ev_start = user_tracks_stage(ws, conf, feat, start, ev_start, ev_in, CANDIDATES[pick], stages,
                                                  folder / USER_TRACKS, log, show_progress, images, image_ids, clock,
                                                  pool)
    if conf.featuremetric.adjust and start is not ws.rec:
        feat, start, ev_start = featuremetric_stage(ws, conf, feat, ev_start, ev_in, stages, log, show_progress,
                                                    images, image_ids)
    return feat, start, ev_start


def choose_feature_stage(ws: Workspace, candidates: dict[str, FeatureResult], ev_in: Evidence, stages: dict,
                         log: Path) -> tuple[str, str, dict[str, Evidence]]:
    """(The decision, the candidate ranked first, each candidate's evidence.) The decision is the
    candidate ranked first where the held-out pairs' matches agree significantly better with its
    cameras than with the input's, else "input". Candidates come in order of freedom (shared
    cameras first): a later one ranks above an earlier only if significantly better, so a tie
    keeps the camera model with fewer parameters.
    The ranking holds where the input is kept too, since 2026-12-25 (before, the lowest mean: on
    tank with a tenth of its pairs deleted, every image's own intrinsics at 1.0493 px against the
    shared camera's 1.0529 sent the database's own tracks into the worse layout). Candidates that
    fail the database's sanity bound (:meth:`Evidence.sane`) are out, unless all do. Without
    held-out pairs, the first candidate not worse than the input on the database's matches. Each
    candidate's figures go into ``stages``."""
    evs = {k: evidence(c.rec, ws, log) for k, c in candidates.items()}
    d = heldout_distances({"input": ws.rec, **{k: c.rec for k, c in candidates.items()}}, ws.heldout)
    judged = len(d["input"]) >= 2
    first = next(iter(candidates))
    if judged:
        best = None
        for k in (k for k in candidates if evs[k].sane(ev_in)):
            if best is None or significantly_lower(d[k], d[best]):
                best = k
        chosen = best if best is not None and significantly_lower(d[best], d["input"]) else "input"
        first = best or first
    else:
        chosen = next((k for k in candidates if evs[k].not_worse_than(ev_in)), "input")
    stages.setdefault("input", {"evidence": ev_in.to_dict(), "kept": True})["heldout_px"] = (
        float(d["input"].mean()) if judged else None)
    for k, c in candidates.items():
        stages[k] = {"evidence": evs[k].to_dict(), "kept": k == chosen, "decided_by": "heldout" if judged else
                     "evidence", "heldout_px": float(d[k].mean()) if judged else None,
                     "sane": evs[k].sane(ev_in), "groups": [g.describe() for g in c.groups]}
    (logger.info if chosen != "input" else logger.warning)(
        "feature stage: %s kept; held-out Sampson %s px (input %s)", chosen.replace("_", " "),
        ", ".join(f"{CANDIDATES[k]} {stages[k]['heldout_px']:.4f}"
                  if judged else k for k in candidates), f"{stages['input']['heldout_px']:.4f}" if judged else "-")
    return chosen, first, evs


@step("keypoint adjustment")
def keypoint_stage(ws: Workspace, conf: RefineConfig, feat: FeatureResult, start: pycolmap.Reconstruction,
                   ev_start: Evidence, ev_in: Evidence, layout: str, stages: dict, folder: Path, log: Path,
                   show_progress: bool, images: ImageStore, image_ids: list[int], clock: Clock,
                   pool: Pool = HERE) -> tuple[FeatureResult, pycolmap.Reconstruction, Evidence]:
    """Keypoint adjustment (:func:`adjusted_features`), kept as :func:`keypoint_gate` decides."""
    ka, stats = adjusted_features(ws, conf, feat, start, layout, folder, log, show_progress, images, image_ids,
                                  clock, pool)
    ev = evidence(ka.rec, ws, log)
    kept = keypoint_gate(ws, start, ka.rec, ev, ev_start, ev_in, stats, stages)
    return (ka, ka.rec, ev) if kept else (feat, start, ev_start)


@step("database's own matches")
def user_tracks_stage(ws: Workspace, conf: RefineConfig, feat: FeatureResult, start: pycolmap.Reconstruction,
                      ev_start: Evidence, ev_in: Evidence, layout: str, stages: dict, folder: Path, log: Path,
                      show_progress: bool, images: ImageStore, image_ids: list[int], clock: Clock,
                      pool: Pool = HERE) -> tuple[FeatureResult, pycolmap.Reconstruction, Evidence]:
    """The feature stage once more on the database's own matches instead of the denser ones: the
    bundle adjustment from the input, with the camera layout the held-out pairs ranked first, then
    keypoint adjustment on those tracks (kept as :func:`keypoint_gate` decides). COLMAP's tracks
    are fewer and stronger; where they serve the poses better than denser SIFT (tank: held-out
    Sampson 0.800 px against 0.868 with the denser tracks and 0.947 with the input; the plain
    scene: 0.16 deg against the input's 0.43, which the denser tracks could not show), they
    replace the denser result if the held-out pairs' matches agree significantly better with them
    and by at least ``USER_TRACKS_MARGIN`` (than with the denser result, or with the input where
    the denser result was refused; :func:`own_tracks_win`) and the database's matches pass the
    sanity bound. Denser first, because where the held-out pairs
    cannot tell the two apart the denser tracks were the better ones on every scene with ground
    truth (DTU scan65 0.139 against 0.168 deg, the bundled scene 0.006 against 0.009, both after
    keypoint adjustment). Their keypoint adjustment is left out where it would have to gain more
    than ``OWN_KA_REACH`` for them to win (:func:`own_ka_must_gain`; the largest gain measured was
    1.6 %). Without held-out pairs it is not tried: the only other judge, the
    database's matches, is what it fits. A failure of this optional candidate (no point
    triangulated, a non-finite result) leaves the run as it was; so does ``clock``'s refusal."""
    if not ws.heldout:
        stages[USER_TRACKS] = {"kept": False, "decided_by": "no held-out pairs"}
        return feat, start, ev_start
    if not clock.allows(USER_TRACKS, stages):
        return feat, start, ev_start
    try:
        own = adjust(ws, ws.database, conf.intrinsics.mode, conf.features, log, show_progress, layout=layout,
                     may_continue=clock.permits)
    except ColporfError as e:
        logger.warning("feature stage on the database's own matches not kept: %s", e)
        stages[USER_TRACKS] = {"kept": False, "decided_by": "error", "error": str(e)}
        return feat, start, ev_start
    ev = evidence(own.rec, ws, log)
    entry: dict = {"layout": layout, "groups": [g.describe() for g in own.groups]}
    d = heldout_distances({"input": ws.rec, "before": start, "own_matches": own.rec}, ws.heldout)
    if conf.keypoints.adjust:
        must_gain = own_ka_must_gain(d["own_matches"], d["before"])
        if must_gain > OWN_KA_REACH:
            entry["keypoint_adjustment"] = {"kept": False, "decided_by": f"not run: it would have to lower the"
                                            f" held-out distances by {must_gain:.1%} (more than {OWN_KA_REACH:.0%})"}
            logger.info("keypoint adjustment of the database's own matches not run: it would have to lower their"
                        " held-out distances by %.1f %%", 100 * must_gain)
        else:
            folder.mkdir(exist_ok=True)
            ka, stats = adjusted_features(ws, conf, own, own.rec, layout, folder, log, show_progress, images,
                                          image_ids, clock, pool)
            ev_ka = evidence(ka.rec, ws, log)
            inner: dict = {}
            if keypoint_gate(ws, own.rec, ka.rec, ev_ka, ev, ev_in, stats, inner,
                             "keypoint adjustment of the database's own matches"):
                own, ev = ka, ev_ka
                d = {**d, **heldout_distances({"own_matches": own.rec}, ws.heldout)}
            entry["keypoint_adjustment"] = inner["keypoint_adjustment"]
    kept = own_tracks_win(d["own_matches"], d["before"]) and ev.sane(ev_in)
    stages[USER_TRACKS] = {"evidence": ev.to_dict(), "kept": kept, "decided_by": "heldout",
                           "heldout_px": float(d["own_matches"].mean()) if len(d["own_matches"]) else None,
                           "heldout": heldout_summary(ws, d), **entry}
    if kept:  # what the denser tracks gave is replaced: the summary lists what the output is made of
        for k in (*CANDIDATES, "keypoint_adjustment"):
            if stages.get(k, {}).get("kept"):
                stages[k].update(kept=False, replaced_by=USER_TRACKS)
    held = stages[USER_TRACKS]["heldout"]["sampson_px"]
    (logger.info if kept else logger.warning)(
        "feature stage on the database's own matches %s: the held-out pairs' matches give %s px with it, %s px"
        " with the denser tracks' result, %s px with the input", "kept" if kept else "not kept",
        *(f"{held[k]:.4f}" if held[k] is not None else "-" for k in ("own_matches", "before", "input")))
    return (own, own.rec, ev) if kept else (feat, start, ev_start)


FEATUREMETRIC = "featuremetric_ba"  # its stage name


@step("featuremetric BA")
def featuremetric_stage(ws: Workspace, conf: RefineConfig, feat: FeatureResult, ev_start: Evidence, ev_in: Evidence,
                        stages: dict, log: Path, show_progress: bool, images: ImageStore,
                        image_ids: list[int]) -> tuple[FeatureResult, pycolmap.Reconstruction, Evidence]:
    """Featuremetric BA (:func:`colporf.features.featuremetric.featuremetric_ba`) of the decided feature
    stage, kept as :func:`keypoint_gate` decides (a lower held-out mean: the feature stage it starts
    from was itself significantly better than the input). Rigs are left out (one pose per image)."""
    if any(len(frame.data_ids) > 1 for frame in feat.rec.frames.values()):
        stages[FEATUREMETRIC] = {"kept": False, "decided_by": "rigs are not supported"}
        return feat, feat.rec, ev_start
    rec, stats = featuremetric_ba(feat.rec, feat.database, images, image_ids, conf.keypoints, conf.featuremetric,
                                  show_progress, intrinsics_blocks(feat.rec, feat.groups, conf.featuremetric))
    ev = evidence(rec, ws, log)
    if keypoint_gate(ws, feat.rec, rec, ev, ev_start, ev_in, stats, stages, "featuremetric BA", FEATUREMETRIC,
                     tie_keeps=False):
        return FeatureResult(rec, feat.database, feat.groups, feat.log, feat.adjusted), rec, ev
    return feat, feat.rec, ev_start


def adjusted_features(ws: Workspace, conf: RefineConfig, feat: FeatureResult, start: pycolmap.Reconstruction,
                      layout: str, folder: Path, log: Path, show_progress: bool, images: ImageStore,
                      image_ids: list[int], clock: Clock, pool: Pool = HERE) -> tuple[FeatureResult, dict]:
    """The feature stage's tracks with adjusted keypoints (``folder/database_ka.db``), and its
    bundle adjustment again on them, continuing from ``start`` (its rounds as ``clock`` permits);
    KA's figures."""
    adjusted_db, figures = folder / "database_ka.db", folder / "keypoints.json"
    solved = None
    if adjusted_db.is_file() and figures.is_file():  # left by an interrupted run of the same settings
        stats = json.loads(figures.read_text())
        logger.info("keypoint adjustment: the saved result of the interrupted run")
    else:
        matches = read_matches(feat.database, image_ids)
        adjusted, stats, solved = adjust_keypoints(matches, read_shapes(feat.database, image_ids), images, image_ids,
                                                   conf.keypoints, show_progress, pool)
        atomic_write(figures, lambda tmp: tmp.write_text(json.dumps(stats)))
        write_adjusted(feat.database, adjusted_db, adjusted)
    result = adjust(ws, adjusted_db, conf.intrinsics.mode, conf.features, log, show_progress, layout=layout,
                    start=start, may_continue=clock.permits)
    result.adjusted = solved
    return result, stats


def heldout_summary(ws: Workspace, d: dict[str, np.ndarray]) -> dict:
    """What report.json records of a held-out comparison: pairs, matches scored, mean per candidate."""
    return {"pairs": len(ws.heldout), "matches": len(next(iter(d.values()))),
            "sampson_px": {k: float(v.mean()) if len(v) else None for k, v in d.items()}}


def keypoint_gate(ws: Workspace, start: pycolmap.Reconstruction, adjusted: pycolmap.Reconstruction, ev: Evidence,
                  ev_start: Evidence, ev_in: Evidence, stats: dict, stages: dict,
                  label: str = "keypoint adjustment", name: str = "keypoint_adjustment",
                  tie_keeps: bool | None = None) -> bool:
    """Keep the adjusted keypoints' cameras (recorded as stage ``name``) unless the held-out pairs'
    matches agree significantly better with ``start``'s, or the database's matches fail the sanity
    bound. Where ``start`` is the input's cameras (or ``tie_keeps`` is off, as for the featuremetric
    BA), only if they agree significantly better with the adjusted ones: replacing the user's
    cameras takes a significant gain. A tie keeps the adjustment since 2026-12-25. On the synthetic
    scenes, whose poses are exact, it tied and was worth 0.0381 -> 0.0093 deg (the bundled scene's
    stand-in, ``benchmarks/dtu.py --quick``), 0.0090 -> 0.0052 with the intrinsics given, and
    0.432 -> 0.195 on the plain scene (the own tracks' adjustment, which then beat the input); it
    lost 0.111 -> 0.122 on the plain scene with its intrinsics given. On DTU scan65 at 1600x1200 it
    ties (0.02 %) and moves the error against the calibration from 0.114 to 0.128 deg, in a
    direction the images do not see (both explain every verified match alike), judged by a
    calibration the images reject by 14-18 % (docs/measurements.md). Moving keypoints lowers the
    reprojection error of the moved keypoints by construction, so that error cannot decide.
    Without held-out pairs, the database check alone."""
    tie_keeps = start is not ws.rec if tie_keeps is None else tie_keeps
    d = heldout_distances({"without": start, "with": adjusted}, ws.heldout)
    held = heldout_summary(ws, d)
    if len(d["with"]) < 2:
        kept, decided_by = ev.not_worse_than(ev_start) and ev.not_worse_than(ev_in), "evidence"
    else:
        better = (not significantly_lower(d["without"], d["with"]) if tie_keeps
                  else significantly_lower(d["with"], d["without"]))
        kept, decided_by = better and ev.sane(ev_in), "heldout"
    stages[name] = {**stats, "evidence": ev.to_dict(), "kept": kept, "decided_by": decided_by, "heldout": held}
    (logger.info if kept else logger.warning)(
        "%s %s: the held-out pairs' matches give %s px with it, %s px without; the database's matches %.3f px,"
        " against %.3f px with the input cameras", label, "kept" if kept else "not kept",
        *(f"{v:.4f}" if v is not None else "-" for v in (held["sampson_px"]["with"], held["sampson_px"]["without"])),
        ev.mean_reprojection_error_px, ev_in.mean_reprojection_error_px)
    return kept


@step("feature stage")
def resumable_feature_stage(ws: Workspace, conf: RefineConfig, ev_in: Evidence, stages: dict, run: RunDir,
                            log: Path, show_progress: bool, images: ImageStore, image_ids: list[int],
                            clock: Clock, pool: Pool = HERE) -> tuple[FeatureResult, pycolmap.Reconstruction, Evidence]:
    """:func:`feature_stage`, or its result as a run of the same inputs and settings saved it
    (``feature/result.pkl`` is written last: its presence means the stage is complete), with the
    ``clock``'s unit it measured."""
    done = run.feature / "result.pkl"
    if done.is_file():
        try:
            with open(done, "rb") as fh:
                saved = pickle.load(fh)
            rec = pycolmap.Reconstruction(str(run.feature / "model"))
        except Exception as e:
            raise ColporfError(f"cannot read the saved feature stage in {run.feature} ({e}); rerun without"
                               " --resume") from None
        feat = FeatureResult(rec, run.feature / saved["database"] if saved["database"] else ws.database,
                             saved["groups"], saved["log"])
        stages.update(saved["stages"])
        clock.unit = saved.get("unit_s", 0.0)
        logger.info("feature stage: the saved result of the interrupted run")
        return feat, feat.rec if saved["start_is_feature"] else ws.rec, saved["evidence"]
    run.joint.unlink(missing_ok=True)  # it belongs to a feature stage that is being redone
    run.feature.mkdir(exist_ok=True)
    feat, start, ev_start = feature_stage(ws, conf, ev_in, stages, run.feature, log, show_progress, images, image_ids,
                                          clock, pool)
    model = run.feature / "model"
    shutil.rmtree(model, ignore_errors=True)
    model.mkdir()
    feat.rec.write_binary(str(model))
    private = feat.database.is_relative_to(run.feature)  # the denser or adjusted database, else the workspace's
    saved = {"database": str(feat.database.relative_to(run.feature)) if private else None, "groups": feat.groups,
             "log": feat.log, "evidence": ev_start, "start_is_feature": start is feat.rec, "unit_s": clock.unit,
             "stages": {k: v for k, v in stages.items() if k.startswith(("input", "feature", "keypoint",
                                                                            USER_TRACKS))}}
    atomic_write(done, lambda tmp: tmp.write_bytes(pickle.dumps(saved)))
    logger.debug("checkpoint: feature stage saved")
    return feat, start, ev_start


def joint_gate(ws: Workspace, start: pycolmap.Reconstruction, posed: pycolmap.Reconstruction, ev: Evidence,
               ev_start: Evidence, ev_in: Evidence, stages: dict, tie_keeps: bool = True) -> bool:
    """Keep the joint stage's cameras unless the held-out pairs' matches agree significantly
    better with the cameras it started from, or agree worse with them than with the input's
    (significantly better is needed where it started from the input), or the database's matches
    fail the sanity bound; without held-out matches, only if the user's matches are not worse
    (:func:`gate`). Both measures go into ``stages``. A tie with its start keeps the joint stage:
    with the iterate average it ended at or below its start in 9 of 12 benchmark runs with ground
    truth (the other 3 within 0.0013 deg; benchmarks/curves.py), and a difference the held-out
    matches cannot see is one that does not matter to them. Where the feature stage would be
    refitted on all pairs (``tie_keeps`` false: :func:`refit_all_pairs`, worth 0.011 deg on DTU
    scan65 against the joint stage's +-0.0013), the joint stage must be significantly better."""
    d = heldout_distances({"input": ws.rec, "start": start, "joint": posed}, ws.heldout)
    held = heldout_summary(ws, d)
    if len(d["joint"]) < 2:
        kept = gate("joint_stage", ev, ev_start, stages, ev_in)
        stages["joint_stage"].update(decided_by="evidence", heldout=held)
        return kept
    vs_input = (significantly_lower(d["joint"], d["input"]) if start is ws.rec
                else bool(d["joint"].mean() <= d["input"].mean()))
    vs_start = not significantly_lower(d["start"], d["joint"]) if tie_keeps else significantly_lower(d["joint"],
                                                                                                   d["start"])
    kept = vs_start and vs_input and ev.sane(ev_in)
    stages["joint_stage"] = {"evidence": ev.to_dict(), "kept": kept, "decided_by": "heldout", "heldout": held,
                             "tie_keeps": tie_keeps}
    (logger.info if kept else logger.warning)(
        "joint_stage %s: the held-out pairs' matches give %.4f px with its cameras, %.4f px with those it"
        " started from, %.4f px with the input's; the database's matches %.3f px, against %.3f px with the input"
        " cameras", "kept" if kept else "not kept", d["joint"].mean(), d["start"].mean(), d["input"].mean(),
        ev.mean_reprojection_error_px, ev_in.mean_reprojection_error_px)
    return kept


def joint_not_run(ws: Workspace, start: pycolmap.Reconstruction, stages: dict, by_default: bool) -> None:
    """Record a joint stage of no iterations (``by_default``: the CPU default after the feature
    stage, :func:`colporf.config.joint_budget`; else --iters 0), with the held-out figures of the
    cameras it leaves."""
    d = heldout_distances({"input": ws.rec, "start": start}, ws.heldout)
    reason = ("the CPU default after the feature stage (measured not to pay on 2 cores; --iters N runs it)"
              if by_default else "--iters 0")
    stages["joint_stage"] = {"kept": False, "iterations": 0, "decided_by": f"not run: {reason}",
                             "heldout": heldout_summary(ws, d)}
    logger.info("joint optimisation not run: %s", reason)


@step("refit on all pairs")
def refit_all_pairs(ws: Workspace, conf: RefineConfig, feat: FeatureResult, start: pycolmap.Reconstruction,
                    ev_in: Evidence, stages: dict, folder: Path, log: Path, show_progress: bool, images: ImageStore,
                    image_ids: list[int], clock: Clock, pool: Pool = HERE) -> FeatureResult | None:
    """The decided feature stage (``start``, its layout and tracks) fitted again with the held-out
    pairs in too, so the written cameras and points use every pair: holding 10 % out cost
    DTU scan65 0.011 deg (0.173 against 0.162 with every pair fitted from the start). Nothing is
    left to judge it but the database's sanity bound; ``None`` where it fails that. Only for a
    feature stage with held-out pairs (``refittable`` in :func:`_refine`): the denser tracks get
    the held-out pairs matched into their database (``DENSE_DB`` in ``folder``), the database's
    own tracks take them from the user's matches
    (:func:`colporf.colmap.workspace.with_user_heldout_pairs`)."""
    own = stages.get(USER_TRACKS, {}).get("kept", False)
    if own:
        layout, ka = stages[USER_TRACKS]["layout"], stages[USER_TRACKS].get("keypoint_adjustment", {})
        folder = folder / USER_TRACKS
        folder.mkdir(exist_ok=True)
        database = with_user_heldout_pairs(ws, folder / "database_all.db")
    else:
        layout = next(CANDIDATES[k] for k, v in stages.items() if v.get("tracks_used"))
        ka = stages.get("keypoint_adjustment", {})
        database = with_heldout_pairs(ws, folder / DENSE_DB, folder / "database_all.db", conf.features, log,
                                      show_progress, pool)
    redone: dict = {}
    if ka.get("kept"):  # keypoint adjustment is redone on the tracks of all pairs, from what it found on the others
        adjusted, redone["keypoint_adjustment"], _ = adjust_keypoints(
            read_matches(database, image_ids), read_shapes(database, image_ids), images, image_ids, conf.keypoints,
            show_progress, pool, known=feat.adjusted)
        write_adjusted(database, folder / "database_all_ka.db", adjusted)
        database = folder / "database_all_ka.db"
    refit = adjust(ws, database, conf.intrinsics.mode, conf.features, log, show_progress, layout=layout, start=start,
                   may_continue=clock.permits)
    if stages.get(FEATUREMETRIC, {}).get("kept"):  # and the featuremetric BA on those tracks
        rec, _ = featuremetric_ba(refit.rec, database, images, image_ids, conf.keypoints, conf.featuremetric,
                                  show_progress, intrinsics_blocks(refit.rec, refit.groups, conf.featuremetric))
        refit = FeatureResult(rec, refit.database, refit.groups, refit.log)
    ev = evidence(refit.rec, ws, log)
    R = [np.stack([rec.images[i].cam_from_world().rotation.matrix() for i in sorted(ws.names)])
         for rec in (start, refit.rec)]
    moved = rotation_angle_deg(*R)
    kept = ev.sane(ev_in)
    stages["refit_all_pairs"] = {"evidence": ev.to_dict(), "kept": kept, "decided_by": "evidence",
                                 "pairs_added": len(ws.heldout), "mean_rotation_change_deg": float(np.mean(moved)),
                                 **redone}
    (logger.info if kept else logger.warning)(
        "refit on all pairs (%d held-out pairs added) %s: rotation change %.4f deg on average", len(ws.heldout),
        "kept" if kept else "not kept (the database's matches fail the sanity bound)", float(np.mean(moved)))
    return refit if kept else None


@dataclasses.dataclass
class JointRun:
    """What the joint optimisation leaves for the report and the field file."""
    scene: Scene
    model: PoRFModel
    result: TrainResult
    sim: pycolmap.Sim3d


def joint_model(start: pycolmap.Reconstruction, scene: Scene, result: TrainResult,
                mode: str) -> tuple[pycolmap.Reconstruction, pycolmap.Sim3d]:
    """``start`` with the trained poses (back in its frame by a robust Sim(3) on the centres, rigid
    where rigs fix the scale) and intrinsics; a camera whose refined distortion would stop being
    invertible keeps its own."""
    R_w, C_w = to_world(scene.norm, result.R, result.C)
    centres = np.stack([start.images[i].projection_center() for i in scene.image_ids])
    sim = align_centres(C_w, centres, robust=True, scale=not scale_fixed(start))
    R_out, C_out = sim3_apply(sim, R_w, C_w)
    cameras = {}
    if mode != "none":
        for k, cam_id in enumerate(scene.camera_ids):
            cam = refined_camera(start.cameras[cam_id], result.focal[k], result.pp[k], result.dist_delta[k])
            if invertible_fraction(cam) < invertible_fraction(start.cameras[cam_id]) - 1e-9:
                logger.warning("camera %d: the refined distortion is not invertible everywhere; kept as it was", cam_id)
                continue
            cameras[cam_id] = cam
    return updated_model(start, scene.image_ids, R_out, C_out, cameras), sim


def save_field(path: Path, model: PoRFModel, scene: Scene, sim: pycolmap.Sim3d, joint_kept: bool) -> None:
    """The trained scene field with what maps its normalised frame to the output's world frame
    (x_out = s R (x_norm * scale + centre) + t), for ``colporf mesh``."""
    torch_save({
        "field_config": dataclasses.asdict(model.conf.field),
        "state": {k: v.detach().cpu() for k, v in model.field.state_dict().items()},
        "centre": scene.norm.centre.tolist(), "scale": float(scene.norm.scale),
        "sim": {"scale": float(sim.scale), "rotation": sim.rotation.matrix().tolist(),
                "translation": np.asarray(sim.translation).tolist()},
        "joint_kept": joint_kept,
    }, path)


def load_scene(rec: pycolmap.Reconstruction, images_dir: Path, database: Path, work: Path,
               conf: RefineConfig) -> Scene:
    """The scene of a model as it stands (no feature stage), for benchmarks and tests."""
    ws = build_workspace(rec, images_dir, database, work)
    ids = sorted(ws.names, key=ws.names.get)
    images = load_images(rec, ids, images_dir, conf.render.max_image_size, show_progress=False)
    f = conf.features
    groups = camera_groups(ws, ws.rec, "physical")
    set_freedom(groups, image_observations(ws.rec), conf.intrinsics.mode, f.min_images, f.min_obs_focal,
                f.min_obs_distortion)
    return build_scene(ws.rec, ids, [ws.names[i] for i in ids], images, read_matches(ws.database, ids), groups,
                       conf.intrinsics.mode == "all", conf.uses_tracks)


def main(conf: RefineConfig, sparse_dir: Path, images_dir: Path, out_dir: Path, database: Path | None = None,
         overwrite: bool = False, show_progress: bool = True, resume: bool = False) -> pycolmap.Reconstruction:
    """Refine the model in ``sparse_dir`` and write it, with ``report.json``, to ``out_dir``.

    Everything is written in the output's run folder (:class:`RunDir`); ``out_dir`` appears whole at
    the end or not at all. SIGINT/SIGTERM stop between two steps (:class:`Interrupted`, with what
    was kept); ``resume`` continues from what a stopped run of the same inputs and settings kept."""
    t0 = time.perf_counter()
    reset()
    validate(conf)
    device = pick_device(conf.device)
    by_default = conf.iters is None
    conf = dataclasses.replace(conf, iters=joint_budget(conf, device.type))
    logger.info("config: %s", json.dumps(conf.to_dict()))
    database = find_database(sparse_dir, database)
    check_overlap(out_dir, [sparse_dir, images_dir, database])
    fmt = model_format(sparse_dir)
    rec = read_model(sparse_dir)
    # where the work runs and how long it may take change no result: a resume may change them
    settings = {k: v for k, v in conf.to_dict().items() if k not in ("checkpoint_every", "time_budget", "scheduler")}
    names = [rec.images[i].name for i in rec.reg_image_ids()]
    fp = fingerprint(settings, device.type, sparse_dir, images_dir, database, names)
    with Pool(conf.scheduler) as pool:
        final = produce(out_dir, overwrite, fp, lambda run, stop, resumed: _refine(
            conf, rec, fmt, images_dir, database, device, run, stop, show_progress, t0, resumed, by_default, pool),
            resume)
    logger.info("wrote %s", out_dir)
    return final


def _refine(conf: RefineConfig, rec: pycolmap.Reconstruction, fmt: str, images_dir: Path, database: Path,
            device: torch.device, run: RunDir, stop: StopSignals, show_progress: bool, t0: float,
            resumed: bool, budget_by_default: bool, pool: Pool) -> pycolmap.Reconstruction:
    """The stages, in the run folder; the complete output in ``run.staging`` (``budget_by_default``:
    the joint optimisation's budget is the device's default, not the user's; the independent steps
    run on ``pool``)."""
    torch.manual_seed(conf.seed)
    timings: dict[str, float] = {}
    log = run.staging / "colmap.log"
    ws = build_workspace(rec, images_dir, database, run.work, conf.holdout)
    image_ids = sorted(ws.names, key=ws.names.get)
    images = load_images(rec, image_ids, images_dir, conf.render.max_image_size, show_progress)
    timings["check_and_load"] = time.perf_counter() - t0
    ev_in = evidence(ws.rec, ws, log)
    stages: dict = {"input": {"evidence": ev_in.to_dict(), "kept": True}}
    logger.info("input cameras on the database's matches: %.3f px, %d observations",
                ev_in.mean_reprojection_error_px, ev_in.observations)

    t = time.perf_counter()
    clock = Clock(t0, conf.time_budget)
    feat, start, ev_start = resumable_feature_stage(ws, conf, ev_in, stages, run, log, show_progress, images,
                                                    image_ids, clock, pool)
    timings["feature_stage"] = time.perf_counter() - t

    t = time.perf_counter()
    timings["before_training"] = time.perf_counter() - t0
    refittable = (conf.features.refit and bool(ws.heldout) and start is not ws.rec
                  and (stages.get(USER_TRACKS, {}).get("kept", False) or (run.feature / DENSE_DB).is_file()))
    joint: JointRun | None = None
    if conf.iters:
        matches = read_matches(feat.database, image_ids)
        num_pairs = len(matches.pairs)
        scene = build_scene(start, image_ids, [ws.names[i] for i in image_ids], images, matches, feat.groups,
                            conf.intrinsics.mode == "all", conf.uses_tracks).to(device)
        model = PoRFModel(scene, conf).to(device)
        result = train(model, conf, show_progress=show_progress, checkpoint=run.joint, stop=stop)
        posed, sim = joint_model(start, scene, result, conf.intrinsics.mode)
        check_finite(posed, "the joint optimisation")
        joint = JointRun(scene, model, result, sim)
        decided = posed if joint_gate(ws, start, posed, evidence(posed, ws, log), ev_start, ev_in, stages,
                                      tie_keeps=not refittable) else start
    else:
        num_pairs = len(read_verified_pairs(feat.database, image_ids)[0])
        decided = start
        joint_not_run(ws, start, stages, by_default=budget_by_default)
    timings["joint_stage"] = time.perf_counter() - t
    chosen, refit = decided, None
    # a kept joint stage is fitted to 90 % of the pairs and not refitted
    if refittable and decided is start and clock.allows("refit_all_pairs", stages):
        t = time.perf_counter()
        refit = refit_all_pairs(ws, conf, feat, start, ev_in, stages, run.feature, log, show_progress, images,
                                image_ids, clock, pool)
        if refit is not None:
            feat, chosen = refit, refit.rec
        timings["refit_all_pairs"] = time.perf_counter() - t

    logger.info("re-triangulating the points with the refined cameras")
    final = to_user_names(triangulate(chosen, feat.database, ws.images, ws.root / "triangulation", log), ws.names)
    check_finite(final, "the final triangulation")
    noise = None
    if final.num_points3D() >= 2 and clock.allows("own_noise", stages):
        t = time.perf_counter()
        try:
            noise = own_noise(final, feat.groups, conf.features.threads, log)
            logger.info("own noise: the output's points in two random halves, each bundle-adjusted alone, land %.4f"
                        " deg apart (the whole's own noise about %.4f deg)", noise["halves_apart_deg"],
                        noise["noise_deg"])
        except (ColporfError, RuntimeError, ValueError) as e:  # a check of the written model must not fail the run
            stages["own_noise"] = {"kept": False, "decided_by": "error", "error": str(e)}
            logger.warning("own noise not measured: %s", e)
        timings["own_noise"] = time.perf_counter() - t
    out = run.staging
    (final.write_binary if fmt == "bin" else final.write_text)(str(out))
    # the cameras decided before any refit (the refit has seen the held-out pairs), as the joint gate scored them
    judged = stages["joint_stage"]["heldout"]
    a, b = judged["sampson_px"]["input"], judged["sampson_px"]["joint" if decided is not start else "start"]
    held = {"input": a, "output": b, "change_percent": None if a is None else 100 * (b / a - 1) if a > 0 else 0.0,
            "pairs": judged["pairs"], "matches": judged["matches"], "refit_on_all_pairs": refit is not None}
    regrouped = [g.describe() for g in feat.groups if len(g.camera_ids) > 1] if start is not ws.rec else []
    timings["total"] = time.perf_counter() - t0
    result, sim, norm = (joint.result, joint.sim, joint.scene.norm) if joint is not None else (None, None, None)
    report = make_report(conf, image_ids, num_pairs, rec, to_user_names(start, ws.names), final, result,
                         sim, norm, feat, stages, timings, device, held, regrouped, noise)
    report["resumed"] = resumed
    report["profile"] = recorded()  # what ran in this process: a resumed run's saved steps are not in it
    (out / "report.json").write_text(json.dumps(report, indent=1))
    if joint is not None:
        save_field(out / FIELD_FILE, joint.model, joint.scene, joint.sim, stages["joint_stage"]["kept"])
    plot_report(report, out / "report.png")
    return final
