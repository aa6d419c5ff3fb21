#!/usr/bin/env python
"""Real captures (issue 8): default `colporf refine` on the projects in ../shared/data/real.

    python benchmarks/real.py                      # tank (as-built database) and mouse
    python benchmarks/real.py --captures tank --set render.rays=256
    python benchmarks/real.py --quick                # the bundled scene, 20 iterations, no KA or refit
                                                     # (the suite runs it)
    python benchmarks/real.py --captures tank --upscale 6.25   # tank at 4000x3000 (12 MP)
    python benchmarks/real.py --captures tank-one,mouse-one --score-removed 0.1   # one-camera projects,
                                                     # scored on 10 % of the pairs deleted before the run

``tank-one`` and ``mouse-one`` are derived from tank and mouse (their landscape photos) as a user
with COLMAP's ``single_camera`` gets them: one SIMPLE_RADIAL camera, the databases' keypoints and
verified pairs, pycolmap's incremental mapper (tests/variants.py ``one_camera``; under a minute each).

``--score-removed F`` deletes a random share F of the verified pairs from a copy of each database
before the run, and scores those pairs' matches (mean capped Sampson distance, px) under the input
and the output afterwards: pairs the run never saw and did not choose, as a user who holds out pairs
of their own sees it. The input's SfM did see them (it fitted the whole database).

``--upscale S`` first derives each capture at S times its size (images bicubic, cameras, the model's
observations and the database's keypoints and two-view geometries scaled), a stand-in for
the 12 MP captures no one here has: the time and memory figures at that size, the same matches.

Each capture runs as its own process (`colporf refine`, defaults), timed, with its peak RSS read
from the kernel (getrusage of the child). The tables come from each run's report.json: its summary
(stages kept, the held-out pairs' mean Sampson distance of input and output, the rotation change,
the cameras regrouped), then per stage the held-out figure that decided it, the database's own
verified matches triangulated with its cameras (mean reprojection error, observations: the sanity
bound) and whether it was kept. No ground truth exists for these captures: these are the GT-free
figures.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
import sys
from pathlib import Path

import click
import numpy as np
from scenes import BUNDLED, REAL
from timing import timed

import colporf  # noqa: F401  (system zlib before pycolmap)
import pycolmap
from colporf.colmap.colmap_io import MIN_INLIERS, VERIFIED
from colporf.colmap.workspace import HeldOutPair
from colporf.features.evidence import heldout_distances

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from variants import one_camera, read_db, upscaled  # noqa: E402
CAPTURES = {  # name -> (model, images, database), relative to REAL (or absolute)
    "tank": ("tank/sparse/0", "tank/images", "tank/database_asbuilt.db"),  # ids differ from the model's
    "tank-matched": ("tank/sparse/0", "tank/images", "tank/database.db"),
    "mouse": ("mouse/sparse/0", "mouse/images", "mouse/database.db"),  # COLMAP 3.8 schema
    "bundled": (BUNDLED / "sparse" / "0", BUNDLED / "images", BUNDLED / "database.db"),  # for --quick
}
ONE_CAMERA = {"tank-one": ("tank", None), "mouse-one": ("mouse", (1920, 1440))}  # name -> capture, photo size


def without_pairs(model: Path, database: Path, share: float, dest: Path,
                  seed: int = 0) -> tuple[Path, list[HeldOutPair]]:
    """``dest``/database.db: a copy of ``database`` without a random ``share`` of the verified pairs
    between ``model``'s registered images (deleted with sqlite3: the user's schema stays as it was),
    and those pairs' matches (model image ids) for :func:`colporf.features.evidence.heldout_distances`.
    colporf's own held-out pairs are a hash of the image names: this is another split."""
    rec = pycolmap.Reconstruction(model)
    by_name = {im.name: i for i, im in rec.images.items() if im.has_pose}
    kps, pairs = read_db(database)
    verified = [(a, b, np.asarray(g.inlier_matches).reshape(-1, 2)) for a, b, g in pairs
                if a in by_name and b in by_name and g.config in VERIFIED and len(g.inlier_matches) >= MIN_INLIERS]
    rng = np.random.default_rng(seed)
    picked = [verified[k] for k in sorted(rng.choice(len(verified), int(share * len(verified)), replace=False))]
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / "database.db"
    shutil.copyfile(database, out)
    con = sqlite3.connect(out)
    try:
        ids = dict(con.execute("SELECT name, image_id FROM images"))
        gone = [(pycolmap.image_pair_to_pair_id(ids[a], ids[b]),) for a, b, _ in picked]
        con.executemany("DELETE FROM two_view_geometries WHERE pair_id = ?", gone)
        con.executemany("DELETE FROM matches WHERE pair_id = ?", gone)
        con.commit()
    finally:
        con.close()
    return out, [HeldOutPair(by_name[a], by_name[b], kps[a][m[:, 0], :2].astype(np.float64),
                             kps[b][m[:, 1], :2].astype(np.float64)) for a, b, m in picked]


def project(name: str, out_root: Path) -> tuple[Path, Path, Path]:
    """A capture's model, images and database (a one-camera capture derived into ``out_root`` once)."""
    capture, size = ONE_CAMERA.get(name, (name, None))
    paths = tuple(REAL / p for p in CAPTURES[capture])
    return one_camera(paths, out_root / f"{name}-input", size) if capture != name else paths


def run(name: str, out_root: Path, extra: list[str], factor: float = 1.0, removed: float = 0.0) -> dict:
    model, images, database = project(name, out_root)
    out = out_root / name
    if factor != 1.0:
        model, images, database = upscaled((model, images, database), factor, out_root / f"{name}-x{factor:g}-input")
        out = out_root / f"{name}-x{factor:g}"
    held: list[HeldOutPair] = []
    if removed:
        database, held = without_pairs(model, database, removed, out_root / f"{out.name}-removed")
    cmd = [str(Path(sys.executable).with_name("colporf")), "refine", str(model), str(images), "-o", str(out),
           "--database", str(database), "--overwrite", "-q", *extra]
    code, wall, peak, stderr = timed(cmd)
    row = {"capture": name, "exit": code, "wall_s": wall, "peak_rss_gib": peak, "stderr": stderr.strip()[-400:]}
    if code == 0:
        report = json.loads((out / "report.json").read_text())
        row["stages"] = report["stages"]
        row["timings"] = report["timings_s"]
        row["warnings"] = report["warnings"]
        rot = np.array([p["rotation_change_deg"] for p in report["per_image"]])
        row["rotation_change_deg"] = {"mean": float(rot.mean()), "median": float(np.median(rot)), "max": float(rot.max())}
        row["summary"] = report["summary"]
        if held:
            d = heldout_distances({"input": pycolmap.Reconstruction(model), "output": pycolmap.Reconstruction(out)},
                                  held)
            row["removed_pairs"] = {"pairs": len(held), "matches": len(d["input"]), "input": float(d["input"].mean()),
                                    "output": float(d["output"].mean()),
                                    "change_percent": float(100 * (d["output"].mean() / d["input"].mean() - 1))}
    return row


@click.command()
@click.option("--captures", default="tank,mouse", show_default=True)
@click.option("--out", "out_root", type=click.Path(path_type=Path), default=ROOT / "runs" / "real", show_default=True)
@click.option("--set", "overrides", multiple=True)
@click.option("--quick", is_flag=True,
              help="The bundled scene, 20 iterations, no keypoint adjustment or refit: the tables' code, in seconds.")
@click.option("--upscale", type=click.FloatRange(min=1.0), default=1.0, show_default=True,
              help="Run each capture derived at this many times its size (tank 6.25: 4000x3000).")
@click.option("--score-removed", "removed", type=click.FloatRange(0.0, 0.5), default=0.0, show_default=True,
              help="Delete this random share of the verified pairs from each database first; score them after.")
def main(captures: str, out_root: Path, overrides: tuple[str, ...], quick: bool, upscale: float,
         removed: float) -> None:
    if quick:
        captures, overrides = "bundled", (*overrides, "iters=20", "keypoints.adjust=false", "features.refit=false")
    elif not REAL.is_dir():
        raise SystemExit(f"no real captures at {REAL}")
    extra = [a for o in overrides for a in ("--set", o)]
    rows = []
    for name in captures.split(","):
        print(f"== {name}", flush=True)
        row = run(name, out_root, extra, upscale, removed)
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "stages"}, indent=1), flush=True)
    print("\n| capture | exit | wall | peak RSS | held-out px in -> out | change | removed pairs px in -> out |"
          " rot change mean / max deg | own noise deg | stages kept | cameras regrouped |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["exit"] != 0:
            print(f"| {r['capture']} | {r['exit']} | {r['wall_s']:.0f} s | {r['peak_rss_gib']:.2f} GiB | failed: "
                  f"{r['stderr'].splitlines()[-1] if r['stderr'] else ''} | | | | | | |")
            continue
        s, rc = r["summary"], r["rotation_change_deg"]
        held = s["heldout_sampson_px"]
        groups = ", ".join(f"{len(g['camera_ids'])} as one ({len(g['turned'])} turned)"
                           for g in s["cameras_regrouped"]) or "-"
        noise = f"{s['own_noise']['noise_deg']:.3f}" if s.get("own_noise") else "-"
        rem = r.get("removed_pairs")
        rem = (f"{rem['input']:.4f} -> {rem['output']:.4f} ({rem['change_percent']:+.1f} %, {rem['pairs']} pairs)"
               if rem else "-")
        print(f"| {r['capture']} | 0 | {r['wall_s']:.0f} s | {r['peak_rss_gib']:.2f} GiB | {held['input']:.4f} ->"
              f" {held['output']:.4f} | {held['change_percent']:+.1f} % | {rem} | {rc['mean']:.3f} / {rc['max']:.3f} |"
              f" {noise} | {', '.join(s['stages_kept']) or 'none'} | {groups} |")
    print("\n| capture | stage | held-out px | reproj px | observations | kept |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        for k, (stage, st) in enumerate(r.get("stages", {}).items()):
            e = st.get("evidence") or {"mean_reprojection_error_px": float("nan"), "observations": "-"}  # failed
            held = st.get("heldout_px")
            if held is None and "heldout" in st:  # keypoint adjustment and joint stage: their own figures
                px = st["heldout"]["sampson_px"]
                held = px.get("with", px.get("joint"))
            print(f"| {r['capture'] if k == 0 else ''} | {stage} | {'-' if held is None else f'{held:.4f}'} |"
                  f" {e['mean_reprojection_error_px']:.4f} | {e['observations']} | {'yes' if st['kept'] else 'no'} |")
    for r in rows:
        if r["exit"] == 0:
            print(f"{r['capture']}: {r['summary']['line']}")
    (out_root / "real.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
