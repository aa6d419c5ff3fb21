#!/usr/bin/env python
"""Keypoint adjustment (issue 17): the feature stage with and without it, per descriptor, on the
scenes with ground truth (rotation error) and the real captures (held-out Sampson).

    python benchmarks/keypoints.py                                   # bundled, plain, dtu, tank, mouse
    python benchmarks/keypoints.py --scenes dtu --descriptors ncc,orientations --tracks dense,user
    python benchmarks/keypoints.py --quick                           # the bundled scene, ncc (the suite runs it)

Per scene it builds colporf's workspace (10 % of the verified pairs held out), runs the feature stage
without keypoint adjustment (``tracks=dense``: denser SIFT + BA, the default; ``user``: the BA on the
database's own tracks), then, per descriptor, keypoint adjustment and the BA again on the adjusted
keypoints, from where the first pass ended (``colporf.refine.adjusted_features``), and, for the first
descriptor, the featuremetric BA of what the keypoint gate decided (``colporf.features.featuremetric``, judged by
``colporf.refine.keypoint_gate``) and the refit on all pairs of what the gates decided
(``colporf.refine.refit_all_pairs``; the held-out pairs then have been fitted, so it has no held-out
figure). Both candidates are scored whatever the gate decides: mean rotation error against the
ground truth where there is one, and the held-out pairs' mean Sampson distance (px, capped at 4)
everywhere; the gate's decision is printed beside them. Scenes: ``bundled`` (examples/scene),
``plain`` (benchmarks/plain_scene.py, built into --work), ``dtu`` (DTU scan65 protocol U, from
benchmarks/dtu.py's cache: run ``dtu.py --rows none`` once), ``dtu_gtK`` (the same SfM poses with the
calibration's PINHOLE intrinsics; with ``--intrinsics none`` they stay fixed), ``tank`` and ``mouse``
(../shared/data/real, no ground truth). The joint stage is not run.
"""

from __future__ import annotations

import json
import resource
import shutil
import time
from pathlib import Path

import colporf  # noqa: F401  first: it loads the system zlib before pycolmap (see colporf/__init__.py)
import click
import pycolmap

import colporf.refine as cref
from colporf.colmap.colmap_io import load_images, read_model
from colporf.colmap.workspace import build_workspace, to_user_names
from colporf.config import apply_overrides, confs
from colporf.evaluate import evaluate
from colporf.features.evidence import evidence, heldout_distances
from colporf.features.featuremetric import featuremetric_ba, intrinsics_blocks
from curves import DTU_WORK, scene_paths
from scenes import REAL



def paths(name: str, work: Path) -> tuple[Path, Path, Path, Path | None]:
    if name in ("tank", "mouse"):
        s = REAL / name
        return s / "sparse" / "0", s / "images", s / "database.db", None
    if name == "dtu_gtK":  # the SfM poses with the calibration's PINHOLE intrinsics (dtu.py's sfm_gtK start)
        _, images, _, gt = scene_paths("dtu", work)
        return DTU_WORK / "starts" / "sfm_gtK", images, DTU_WORK / "database_gtK.db", gt
    return scene_paths(name, work)


def score(rec: pycolmap.Reconstruction, ws, gt: pycolmap.Reconstruction | None) -> float | None:
    return evaluate(to_user_names(rec, ws.names), gt)["rotation_deg"]["mean"] if gt is not None else None


def run_scene(name: str, tracks: str, descriptors: list[str], intrinsics: str, work: Path,
              show_progress: bool, holdout: float = 0.1, overrides: tuple[str, ...] = ()) -> list[dict]:
    sparse, images_dir, database, gt_dir = paths(name, work)
    gt = read_model(gt_dir) if gt_dir is not None else None
    conf = apply_overrides(confs["default"](), list(overrides))
    conf.intrinsics.mode = intrinsics
    conf.features.densify = tracks == "dense"
    conf.features.user_tracks = False  # the tracks are this benchmark's own axis (--tracks)
    conf.keypoints.adjust = False
    conf.holdout = holdout
    root = work / (f"{name}_{tracks}_{intrinsics}" + (f"_holdout{holdout:g}" if holdout != 0.1 else ""))
    shutil.rmtree(root / "ws", ignore_errors=True)
    (root / "feature").mkdir(parents=True, exist_ok=True)  # the denser database stays: KA does not change it
    log = root / "colmap.log"
    rec = read_model(sparse)
    ws = build_workspace(rec, images_dir, database, root / "ws", conf.holdout)
    ids = sorted(ws.names, key=ws.names.get)
    images = load_images(rec, ids, images_dir, conf.render.max_image_size, show_progress)
    ev_in = evidence(ws.rec, ws, log)
    t0, stages = time.perf_counter(), {}
    clock = cref.Clock(t0, 0.0)  # no time budget: every step, whatever it takes
    feat, start, ev_start = cref.feature_stage(ws, conf, ev_in, stages, root / "feature", log, show_progress, images,
                                               ids, clock)
    feature_s = time.perf_counter() - t0
    layout = next(cref.CANDIDATES[k] for k, v in stages.items() if v.get("tracks_used"))
    base = {k: v.mean() if len(v) else None for k, v in heldout_distances({"input": ws.rec, "start": start},
                                                                          ws.heldout).items()}
    rows = [{"scene": name, "tracks": tracks, "variant": "input", "rotation_deg": score(ws.rec, ws, gt),
             "heldout_px": base["input"]},
            {"scene": name, "tracks": tracks, "variant": "no KA", "rotation_deg": score(start, ws, gt),
             "heldout_px": base["start"], "seconds": feature_s,
             "kept": {k: v["kept"] for k, v in stages.items()}}]
    rows += [{"scene": name, "tracks": tracks, "variant": f"candidate {cref.CANDIDATES[k]}",
              "rotation_deg": None, "heldout_px": v["heldout_px"], "kept": v["kept"]}
             for k, v in stages.items() if k.startswith("feature_stage")]
    for descriptor in descriptors:
        conf.keypoints.descriptor = descriptor
        for leftover in ("database_ka.db", "keypoints.json"):
            (root / "feature" / leftover).unlink(missing_ok=True)
        t = time.perf_counter()
        ka, stats = cref.adjusted_features(ws, conf, feat, start, layout, root / "feature", log, show_progress, images,
                                           ids, clock)
        seconds = time.perf_counter() - t
        st: dict = {}
        kept = cref.keypoint_gate(ws, start, ka.rec, evidence(ka.rec, ws, log), ev_start, ev_in, stats, st)
        held = st["keypoint_adjustment"]["heldout"]["sampson_px"]
        rows.append({"scene": name, "tracks": tracks, "variant": f"KA {descriptor}",
                     "rotation_deg": score(ka.rec, ws, gt), "heldout_px": held["with"], "seconds": seconds,
                     "ka_seconds": stats["seconds"], "kept": kept, "ka": stats,
                     "gate": st["keypoint_adjustment"]["heldout"]})
        if descriptor == descriptors[0]:  # the featuremetric BA of what the keypoint gate decided
            decided = ka if kept else feat
            t = time.perf_counter()
            fba, fba_stats = featuremetric_ba(decided.rec, decided.database, images, ids, conf.keypoints,
                                              conf.featuremetric, show_progress,
                                              intrinsics_blocks(decided.rec, decided.groups, conf.featuremetric))
            seconds, fm = time.perf_counter() - t, {}
            fba_kept = cref.keypoint_gate(ws, decided.rec, fba, evidence(fba, ws, log), ev_start, ev_in, fba_stats,
                                          fm, "featuremetric BA", cref.FEATUREMETRIC)
            label = f"KA {descriptor}" if kept else "no KA"
            rows.append({"scene": name, "tracks": tracks, "variant": f"{label} + FBA",
                         "rotation_deg": score(fba, ws, gt),
                         "heldout_px": fm[cref.FEATUREMETRIC]["heldout"]["sampson_px"]["with"],
                         "seconds": seconds, "kept": fba_kept, "fba": fm[cref.FEATUREMETRIC]})
        if descriptor == descriptors[0] and conf.holdout > 0 and conf.features.densify:
            # the refit on all pairs (colporf.refine.refit_all_pairs) of what the gates decided
            decided, feat_decided = (ka.rec, ka) if kept else (start, feat)
            t = time.perf_counter()
            refit = cref.refit_all_pairs(ws, conf, feat_decided, decided, ev_in, {**stages, **st}, root / "feature",
                                         log, show_progress, images, ids, clock)
            if refit is not None:
                rows.append({"scene": name, "tracks": tracks,
                             "variant": f"refit (KA {descriptor} {'kept' if kept else 'not kept'})",
                             "rotation_deg": score(refit.rec, ws, gt), "heldout_px": None,
                             "seconds": time.perf_counter() - t})
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    for r in rows:
        r["peak_rss_gib"] = peak
    return rows


def fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


@click.command()
@click.option("--scenes", default="bundled,plain,dtu,tank,mouse", show_default=True)
@click.option("--descriptors", default="ncc,orientations", show_default=True)
@click.option("--tracks", "tracks_arg", default="dense", show_default=True,
              help="dense (denser SIFT, the default feature stage) and/or user (the database's own tracks).")
@click.option("--intrinsics", type=click.Choice(["none", "focal-pp", "all"]), default="all", show_default=True,
              help="What the bundle adjustments may refine (colporf's --refine-intrinsics).")
@click.option("--work", type=click.Path(path_type=Path), default=Path("/tmp/colporf-keypoints"), show_default=True)
@click.option("--holdout", default=0.1, show_default=True,
              help="Share of the verified pairs held out (0: every pair fitted; the gates then use the database).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="colporf settings (e.g. features.radial_k2=false); keypoints.adjust, the descriptor,"
                   " densify and intrinsics.mode are the benchmark's own.")
@click.option("--quick", is_flag=True, help="The bundled scene, ncc only.")
@click.option("--json-out", type=click.Path(path_type=Path))
def main(scenes: str, descriptors: str, tracks_arg: str, intrinsics: str, work: Path, holdout: float,
         overrides: tuple[str, ...], quick: bool, json_out: Path | None) -> None:
    from colporf.cli import setup_logging

    setup_logging(quiet=True, verbose=False)
    if quick:
        scenes, descriptors, tracks_arg = "bundled", "ncc", "dense"
    rows = []
    for scene in scenes.split(","):
        for tracks in tracks_arg.split(","):
            rows += run_scene(scene, tracks, descriptors.split(","), intrinsics, work, show_progress=False,
                              holdout=holdout, overrides=overrides)
            r0 = rows[-1]
            print(f"# {scene} ({tracks} tracks) done, peak RSS {r0['peak_rss_gib']:.2f} GiB", flush=True)
    print(f"{'scene':8} {'tracks':6} {'variant':16} {'rot deg':>8} {'held-out px':>11} {'s':>7} {'KA s':>6}"
          f" {'moved':>9} {'median px':>9} {'p95 px':>7}  kept")
    for r in rows:
        ka = r.get("ka", {})
        print(f"{r['scene']:8} {r['tracks']:6} {r['variant']:16} {fmt(r['rotation_deg'], '8.4f')} "
              f"{fmt(r['heldout_px'], '11.4f')} {fmt(r.get('seconds'), '7.1f')} {fmt(r.get('ka_seconds'), '6.1f')} "
              f"{ka.get('keypoints_moved', '-'):>9} {fmt(ka.get('displacement_px_median'), '9.3f')} "
              f"{fmt(ka.get('displacement_px_p95'), '7.3f')}  {r.get('kept', '')}")
    if json_out:
        json_out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
