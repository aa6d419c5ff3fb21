#!/usr/bin/env python
"""Multi-camera rigs (issue 20): the derived rig scenes of tests/variants.py (the bundled scene at 8
instants, seen by a 2- and a 3-camera rig with exact sensor_from_rig, frame poses perturbed by
1 deg), refined as rigs (default: sensor_from_rig fixed), with `--refine-rigs`, and with the rig
dissolved (every image its own frame: what refining the images one by one gives).

    python benchmarks/rig.py [--iters 500] [--sensors 2,3]
    python benchmarks/rig.py --quick      # the 3-camera rig, 20 iterations, rig vs dissolved

Per run: the mean rotation error against the exact poses (input -> output) and how far the output
is from being one rig: over the frames, the largest deviation of each frame's implied
sensor_from_rig (cam_from_world of the sensor times the reference's inverse) from the input's
(rotation deg, translation as % of the baseline). A rig refined as a rig has 0 by construction.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import click
import numpy as np
import pycolmap
from timing import timed

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from colporf.evaluate import evaluate  # noqa: E402
from colporf.geometry import rotation_angle_deg  # noqa: E402
from variants import rig  # noqa: E402


def dissolved(src: Path, dst: Path) -> Path:
    """A copy of the project whose model has every image in a frame of its own (a trivial rig
    per camera), the poses unchanged: the rig as colporf would see it without rig support."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("sparse"))
    rec = pycolmap.Reconstruction(str(src / "sparse" / "0"))
    out = pycolmap.Reconstruction()
    for cam in rec.cameras.values():
        out.add_camera_with_trivial_rig(pycolmap.Camera(cam.todict()))
    for image in rec.images.values():
        out.add_image_with_trivial_frame(pycolmap.Image(name=image.name, camera_id=image.camera_id,
                                                        image_id=image.image_id), image.cam_from_world())
    (dst / "sparse" / "0").mkdir(parents=True)
    out.write_binary(str(dst / "sparse" / "0"))
    return dst


def rig_spread(rec: pycolmap.Reconstruction, reference: pycolmap.Reconstruction) -> tuple[float, float]:
    """(deg, % of the baseline): the largest deviation over the frames of ``reference`` of the
    sensor_from_rig that ``rec``'s image poses imply from ``reference``'s rig."""
    rig = next(r for r in reference.rigs.values() if r.num_sensors() > 1)
    worst_r = worst_t = 0.0
    for frame in reference.frames.values():
        ids = {reference.images[d.id].camera_id: d.id for d in frame.image_ids}
        ref_pose = rec.images[ids[rig.ref_sensor_id.id]].cam_from_world()
        for sensor, true in rig.non_ref_sensors.items():
            implied = rec.images[ids[sensor.id]].cam_from_world() * ref_pose.inverse()
            worst_r = max(worst_r, float(rotation_angle_deg(true.rotation.matrix()[None],
                                                            implied.rotation.matrix()[None])[0]))
            baseline = np.linalg.norm(true.translation)
            worst_t = max(worst_t, 100 * float(np.linalg.norm(implied.translation - true.translation) / baseline))
    return worst_r, worst_t


@click.command()
@click.option("--iters", type=int, default=500, show_default=True)
@click.option("--sensors", default="2,3", show_default=True, help="Rig sizes to build (2 and/or 3).")
@click.option("--quick", is_flag=True, help="The 3-camera rig, 20 iterations, rig and dissolved only.")
@click.option("--work", type=click.Path(path_type=Path), help="Scratch folder (default: a temporary one).")
def main(iters: int, sensors: str, quick: bool, work: Path | None) -> None:
    sizes = [3] if quick else [int(s) for s in sensors.split(",")]
    iters = 20 if quick else iters
    modes = {"rig": [], "rig, --refine-rigs": ["--refine-rigs"], "images apart": None}
    if quick:
        modes.pop("rig, --refine-rigs")
    rows = []
    with tempfile.TemporaryDirectory(prefix="colporf-rig-", dir=work) as tmp:
        for n in sizes:
            project = rig(Path(tmp) / f"rig{n}", sensors=n)
            gt = pycolmap.Reconstruction(str(project / "gt"))
            start = pycolmap.Reconstruction(str(project / "sparse" / "0"))
            err_in = evaluate(start, gt)["rotation_deg"]["mean"]
            for mode, flags in modes.items():
                src = project if flags is not None else dissolved(project, Path(tmp) / f"rig{n}_apart")
                out = Path(tmp) / f"out{n}_{len(rows)}"
                cmd = [sys.executable, "-m", "colporf", "refine", str(src / "sparse" / "0"), str(src / "images"),
                       "-o", str(out), "--iters", str(iters), "--device", "cpu", "-q", *(flags or [])]
                code, wall, rss, err = timed(cmd)
                if code:
                    raise click.ClickException(f"{mode} ({n} cameras) failed: {err.strip().splitlines()[-1]}")
                rec = pycolmap.Reconstruction(str(out))
                spread = rig_spread(rec, gt)
                rows.append((n, mode, err_in, evaluate(rec, gt)["rotation_deg"]["mean"], *spread, wall, rss))
                click.echo(f"{n} cameras, {mode}: done in {wall:.0f} s", err=True)
    click.echo(f"\nDerived rig scenes (8 frames x N cameras, 320x240), {iters} iterations, 2 cores\n")
    click.echo("| cameras | refined as | rotation error in -> out (deg) | rig broken by (deg / % baseline) |"
               " wall (s) | peak RSS (GiB) |")
    click.echo("|---|---|---|---|---|---|")
    for n, mode, a, b, dr, dt, wall, rss in rows:
        click.echo(f"| {n} | {mode} | {a:.4f} -> {b:.4f} | {dr:.4f} / {dt:.2f} | {wall:.0f} | {rss:.2f} |")


if __name__ == "__main__":
    main()
