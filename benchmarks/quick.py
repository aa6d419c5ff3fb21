#!/usr/bin/env python
"""Every benchmark's quick mode, one after the other, so that none rots unseen (CI runs this after
the test suite: ``.ci/run``). Each must exit 0 and print its closing figures; the scripts that need
``../shared`` run on stand-ins built from the bundled scene.

    python benchmarks/quick.py [--only curves,dtu] [--work DIR] [--jobs 2]

Two scripts run at a time by default, each with one torch thread (two processes with torch's
default two threads each on 2 cores wait on each other's threads), the longest first; a script
that reads another's output (``AFTER``) starts when that one has passed.

``tests/test_benchmarks.py`` checks that every script here is listed, in ``QUICK`` or in ``SUITE``
(the quick modes the test suite itself runs, with assertions on their figures).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import click

HERE = Path(__file__).resolve().parent

# script -> (arguments, with {work} for the scratch folder; text its output must hold), the longest first
QUICK: dict[str, tuple[list[str], str]] = {
    "rig.py": (["--quick", "--work", "{work}"], "| 3 | rig |"),
    "dtu.py": (["--quick", "--work", "{work}/dtu", "--threads", "2"], "colporf / best plain BA"),
    "speed.py": (["--quick"], "ms/iter"),
    "curves.py": (["--quick", "--work", "{work}/curves"], "gate right in"),
    "mesh_dtu.py": (["{work}/dtu/runs/U_it20", "--masks", "{work}/dtu/standin/mask", "--resolution", "64"],
                    "silhouette IoU"),
    "scale.py": (["--quick", "--work", "{work}"], "| 640x480 | 12 |"),
    "plain_scene.py": (["--quick", "{work}/plain"], "rotation error"),
    "export.py": (["--quick", "--out", "{work}/export"], "| bundled | neus |"),
    "fuzz.py": (["--quick", "--out", "{work}/fuzz"], "| all |"),
    "camera_models.py": (["--quick"], "| RADIAL, all free |"),
    "stops.py": (["--quick"], "| SIGINT |"),
    "stages.py": (["--quick", "--work", "{work}/stages", "--threads", "1"], "| . . SIFT extraction |"),
}
AFTER = {"mesh_dtu.py": "dtu.py"}  # script -> the script whose output it reads
SUITE = {"keypoints.py": "tests/test_keypoints.py", "real.py": "tests/test_real_projects.py",
         "room.py": "tests/test_real_projects.py"}
LIBRARIES = {"trajectory.py": "dtu.py, curves.py, speed.py", "timing.py": "export.py, scale.py, real.py, rig.py",
             "scenes.py": "the scripts that read a scene or capture", "quick.py": "this runner"}


def run_one(name: str, tmp: str, env: dict[str, str]) -> tuple[str, int, bool, float, str]:
    """(name, exit code, passed, wall s, what to show if it failed) of one script's quick mode."""
    args, marker = QUICK[name]
    cmd = [sys.executable, str(HERE / name), *(a.format(work=tmp) for a in args)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE, env=env)
    wall = time.perf_counter() - t0
    ok = proc.returncode == 0 and marker in proc.stdout
    shown = "" if ok else (f"--- {' '.join(cmd)}\n--- stdout (end)\n{proc.stdout[-3000:]}\n--- stderr (end)\n"
                           f"{proc.stderr[-3000:]}")
    return name, proc.returncode, ok, wall, shown


@click.command()
@click.option("--only", default="", help="Comma list of scripts (default: all of QUICK).")
@click.option("--work", type=click.Path(path_type=Path), help="Scratch folder (default: a temporary one).")
@click.option("--jobs", type=click.IntRange(min=1), default=2, show_default=True, help="Scripts at a time.")
def main(only: str, work: Path | None, jobs: int) -> None:
    chosen = [s if s.endswith(".py") else f"{s}.py" for s in only.split(",") if s] or list(QUICK)
    if bad := [s for s in chosen if s not in QUICK]:
        raise click.BadParameter(f"no quick mode listed for {bad}", param_hint="--only")
    chosen = [s for s in QUICK if s in chosen]  # QUICK's order: a script before those that read its output
    env = {**os.environ, "OMP_NUM_THREADS": "1"} if jobs > 1 else dict(os.environ)
    finished = {name: threading.Event() for name in chosen}
    passed: set[str] = set()
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="colporf-quick-", dir=work) as tmp:
        def job(name: str) -> tuple[str, int, bool, float, str]:
            try:
                first = AFTER.get(name)
                if first in finished:  # it reads what a script of this run writes (listed before it)
                    finished[first].wait()
                    if first not in passed:
                        return name, -1, False, 0.0, f"not run: {first} failed"
                result = run_one(name, tmp, env)
                if result[2]:
                    passed.add(name)
                click.echo(f"{name:16s} exit {result[1]}  {'ok' if result[2] else 'FAILED'}  {result[3]:6.1f} s",
                           err=True)
                return result
            finally:
                finished[name].set()  # whatever happened: what waits on it goes on

        with ThreadPoolExecutor(jobs) as pool:
            rows = list(pool.map(job, chosen))
    failed = [name for name, _, ok, _, _ in rows if not ok]
    for name, _, ok, _, shown in rows:
        if not ok:
            click.echo(f"{name}: FAILED\n{shown}", err=True)
    click.echo("\n| script | exit | figures printed | wall s |\n|---|---|---|---|")
    for name, code, ok, wall, _ in rows:
        click.echo(f"| {name} | {code} | {'yes' if ok else 'NO'} | {wall:.1f} |")
    click.echo(f"\n{len(rows)} quick modes, {jobs} at a time: {time.perf_counter() - t_all:.0f} s")
    if failed:
        raise SystemExit(f"quick modes failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
