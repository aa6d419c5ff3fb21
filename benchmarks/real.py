#!/usr/bin/env python
"""Real captures (issue 8): default `colporf refine` on the projects in ../shared/data/real.

    python benchmarks/real.py                      # tank (as-built database) and mouse
    python benchmarks/real.py --captures tank --set render.rays=256
    python benchmarks/real.py --quick                # the bundled scene, 20 iterations, no KA or refit
                                                     # (the suite runs it)
    python benchmarks/real.py --captures tank --upscale 6.25   # tank at 4000x3000 (12 MP)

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
import sys
from pathlib import Path

import click
import numpy as np
from timing import timed

import colporf  # noqa: F401  (system zlib before pycolmap)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from variants import upscaled  # noqa: E402
REAL = ROOT.parent / "shared" / "data" / "real"
BUNDLED = ROOT / "examples" / "scene"
CAPTURES = {  # name -> (model, images, database), relative to REAL (or absolute)
    "tank": ("tank/sparse/0", "tank/images", "tank/database_asbuilt.db"),  # ids differ from the model's
    "tank-matched": ("tank/sparse/0", "tank/images", "tank/database.db"),
    "mouse": ("mouse/sparse/0", "mouse/images", "mouse/database.db"),  # COLMAP 3.8 schema
    "bundled": (BUNDLED / "sparse" / "0", BUNDLED / "images", BUNDLED / "database.db"),  # for --quick
}


def run(name: str, out_root: Path, extra: list[str], factor: float = 1.0) -> dict:
    model, images, database = (REAL / p for p in CAPTURES[name])
    out = out_root / name
    if factor != 1.0:
        model, images, database = upscaled((model, images, database), factor, out_root / f"{name}-x{factor:g}-input")
        out = out_root / f"{name}-x{factor:g}"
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
    return row


@click.command()
@click.option("--captures", default="tank,mouse", show_default=True)
@click.option("--out", "out_root", type=click.Path(path_type=Path), default=ROOT / "runs" / "real", show_default=True)
@click.option("--set", "overrides", multiple=True)
@click.option("--quick", is_flag=True,
              help="The bundled scene, 20 iterations, no keypoint adjustment or refit: the tables' code, in seconds.")
@click.option("--upscale", type=click.FloatRange(min=1.0), default=1.0, show_default=True,
              help="Run each capture derived at this many times its size (tank 6.25: 4000x3000).")
def main(captures: str, out_root: Path, overrides: tuple[str, ...], quick: bool, upscale: float) -> None:
    if quick:
        captures, overrides = "bundled", (*overrides, "iters=20", "keypoints.adjust=false", "features.refit=false")
    elif not REAL.is_dir():
        raise SystemExit(f"no real captures at {REAL}")
    extra = [a for o in overrides for a in ("--set", o)]
    rows = []
    for name in captures.split(","):
        print(f"== {name}", flush=True)
        row = run(name, out_root, extra, upscale)
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "stages"}, indent=1), flush=True)
    print("\n| capture | exit | wall | peak RSS | held-out px in -> out | change | rot change mean / max deg |"
          " stages kept | cameras regrouped |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["exit"] != 0:
            print(f"| {r['capture']} | {r['exit']} | {r['wall_s']:.0f} s | {r['peak_rss_gib']:.2f} GiB | failed: "
                  f"{r['stderr'].splitlines()[-1] if r['stderr'] else ''} | | | | |")
            continue
        s, rc = r["summary"], r["rotation_change_deg"]
        held = s["heldout_sampson_px"]
        groups = ", ".join(f"{len(g['camera_ids'])} as one ({len(g['turned'])} turned)"
                           for g in s["cameras_regrouped"]) or "-"
        print(f"| {r['capture']} | 0 | {r['wall_s']:.0f} s | {r['peak_rss_gib']:.2f} GiB | {held['input']:.4f} ->"
              f" {held['output']:.4f} | {held['change_percent']:+.1f} % | {rc['mean']:.3f} / {rc['max']:.3f} |"
              f" {', '.join(s['stages_kept']) or 'none'} | {groups} |")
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
