#!/usr/bin/env python
"""`colporf export` on real captures: every format, timed, checked by the round trip of the tests.

    python benchmarks/export.py                         # tank and mouse, the captures' own models
    python benchmarks/export.py --model-root runs/real  # the refined models benchmarks/real.py wrote
    python benchmarks/export.py --quick --out /tmp/exp  # the bundled scene (seconds)

Each export runs as its own process (wall time, peak RSS of the child). The transforms.json exports
are read back with tests/test_export.py's readers and the model's 3D points projected through them
against COLMAP's projections (max difference, px); for neus the NeuS cameras against COLMAP's
camera without its distortion. Prints one table row per capture and format.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import click
import numpy as np
import pycolmap
from scenes import BUNDLED, REAL
from timing import timed

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from test_export import check_neus, check_transforms  # noqa: E402  (the tests' own readers)

FORMATS = (("neus", []), ("nerfstudio", []), ("instant-ngp", []), ("nerfstudio", ["--undistort"]))


def size_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


@click.command()
@click.option("--captures", default="tank,mouse", show_default=True)
@click.option("--model-root", type=click.Path(path_type=Path),
              help="Folder with one refined model per capture (benchmarks/real.py's output); default: the captures' own sparse/0.")
@click.option("--out", type=click.Path(path_type=Path), default=ROOT / "runs" / "export", show_default=True)
@click.option("--quick", is_flag=True, help="Only the bundled scene (examples/scene), its own model.")
def main(captures: str, model_root: Path | None, out: Path, quick: bool) -> None:
    colporf = str(Path(sys.executable).with_name("colporf"))
    rows = []
    for name in ["bundled"] if quick else captures.split(","):
        project = BUNDLED if name == "bundled" else REAL / name
        model = model_root / name if model_root else project / "sparse" / "0"
        images = project / "images"
        rec = pycolmap.Reconstruction(str(model))
        for fmt, extra in FORMATS:
            dst = out / name / (fmt + "".join(extra).replace("--", "-"))
            shutil.rmtree(dst, ignore_errors=True)
            code, wall, peak, stderr = timed([colporf, "export", str(model), str(images), "-o", str(dst), "--format",
                                              fmt, "-q", *extra])
            row = {"capture": name, "format": " ".join([fmt, *extra]), "exit": code, "wall_s": round(wall, 1),
                   "peak_rss_gib": round(peak, 2)}
            if code:
                row["message"] = stderr.strip().splitlines()[-1] if stderr.strip() else ""
            else:
                row["size_mb"] = round(size_mb(dst), 1)
                if fmt == "neus":
                    row["round_trip_px"] = check_neus(dst, rec)
                    valid = [f["valid_fraction"] for f in json.loads((dst / "cameras.json").read_text())["frames"]]
                    row["valid_fraction_mean_min"] = [round(float(np.mean(valid)), 4), round(float(np.min(valid)), 4)]
                elif not extra:
                    row["round_trip_px"] = check_transforms(dst, rec)[1]
            rows.append(row)
            print(json.dumps(row), flush=True)
    print("\n| capture | format | exit | wall s | peak RSS GiB | size MB | round trip px | note |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        trip = f"{r['round_trip_px']:.1e}" if "round_trip_px" in r else ""
        note = r.get("message", "") or (f"valid pixels mean {r['valid_fraction_mean_min'][0]}, min "
                                        f"{r['valid_fraction_mean_min'][1]}" if "valid_fraction_mean_min" in r else "")
        print(f"| {r['capture']} | {r['format']} | {r['exit']} | {r['wall_s']} | {r['peak_rss_gib']} |"
              f" {r.get('size_mb', '')} | {trip} | {note} |")


if __name__ == "__main__":
    main()
