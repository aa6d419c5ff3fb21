#!/usr/bin/env python
"""Where a default ``colporf refine`` spends its time and memory (issue 36): the run's wall time and
peak RSS, then ``report.json``'s ``profile`` (every step, nested under its stage: SIFT, matching,
each triangulation and bundle adjustment summed over its calls, keypoint adjustment, the held-out
evidence, the refit), as a table.

    python benchmarks/stages.py --scene bundled
    python benchmarks/stages.py --scene dtu-full --threads 2   # DTU scan65 at 1600x1200; its pycolmap SfM is
                                                                # dtu.py's cache (/tmp/colporf-dtu65-full)
    python benchmarks/stages.py --scene tank                    # a real capture (real.py's CAPTURES)
    python benchmarks/stages.py --report RUN/report.json        # the profile of a run already made
    python benchmarks/stages.py --quick --work DIR              # bundled, the optional steps off (CI)

Extra ``--set KEY=VALUE`` go to the refine. The peak RSS of a step is the process's high-water mark
when that step last ended: the step where it jumps is the one that needed the memory.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from dtu import build_sfm
from real import CAPTURES, project
from scenes import BUNDLED, DTU, DTU_FULL
from timing import timed

DTU_WORK = {"dtu": (DTU, Path("/tmp/colporf-dtu65")), "dtu-full": (DTU_FULL, Path("/tmp/colporf-dtu65-full"))}
QUICK_SETTINGS = ("keypoints.adjust=false", "features.user_tracks=false", "features.refit=false")


def scene_paths(scene: str, work: Path, threads: int) -> tuple[Path, Path, Path]:
    """The model, images and database of ``scene`` (a DTU scan SfM'd once with pycolmap)."""
    if scene == "bundled":
        return BUNDLED / "sparse" / "0", BUNDLED / "images", BUNDLED / "database.db"
    if scene in DTU_WORK:
        data, sfm = DTU_WORK[scene]
        build_sfm(sfm, data / "images", threads)
        return sfm / "sparse" / "0", data / "images", sfm / "database.db"
    return project(scene, work)


def table(report: dict) -> str:
    """The profile as a Markdown table, each step indented by its depth."""
    total = report["timings_s"]["total"]
    rows = ["| step | calls | s | % of run | peak RSS GiB |", "|---|---|---|---|---|"]
    for s in report["profile"]:
        *outer, name = s["step"].split("/")
        rows.append(f"| {'. ' * len(outer)}{name} | {s['calls']} | {s['seconds']:.1f} | "
                    f"{100 * s['seconds'] / total:.1f} | {s['peak_rss_gib']:.2f} |")
    return "\n".join(rows)


@click.command()
@click.option("--scene", default="bundled", show_default=True,
              type=click.Choice(["bundled", *DTU_WORK, *(c for c in CAPTURES if c != "bundled")]))
@click.option("--report", "report_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Print the profile of this report.json instead of running a refine.")
@click.option("--work", type=click.Path(path_type=Path), default=Path("/tmp/colporf-stages"), show_default=True)
@click.option("--threads", type=int, default=2, show_default=True, help="The refine's CPU threads (features.threads).")
@click.option("--set", "overrides", multiple=True, help="KEY=VALUE for the refine.")
@click.option("--quick", is_flag=True, help="The bundled scene with keypoint adjustment, the database's own"
              " tracks and the refit off.")
def main(scene: str, report_path: Path | None, work: Path, threads: int, overrides: tuple[str, ...],
         quick: bool) -> None:
    if report_path is None:
        if quick:
            scene, overrides = "bundled", (*overrides, *QUICK_SETTINGS)
        model, images, database = scene_paths(scene, work, threads)
        out = work / scene
        sets = [a for kv in (f"features.threads={threads}", *overrides) for a in ("--set", kv)]
        cmd = [str(Path(sys.executable).with_name("colporf")), "refine", str(model), str(images), "-o", str(out),
               "--database", str(database), "--overwrite", "-q", *sets]
        code, wall, peak, stderr = timed(cmd)
        if code:
            raise SystemExit(f"refine failed ({code}): {stderr.strip()[-600:]}")
        report_path = out / "report.json"
        print(f"{scene}: refine {wall:.1f} s wall, peak RSS {peak:.2f} GiB ({' '.join(cmd[1:])})")
    report = json.loads(report_path.read_text())
    print(f"report: {report_path}, total {report['timings_s']['total']:.1f} s inside the run")
    print(table(report))


if __name__ == "__main__":
    main()
