#!/usr/bin/env python
"""Every benchmark's quick mode, one after the other, so that none rots unseen (CI runs this after
the test suite: ``.ci/run``). Each must exit 0 and print its closing figures; the scripts that need
``../shared`` run on stand-ins built from the bundled scene.

    python benchmarks/quick.py [--only curves,dtu] [--work DIR]

``tests/test_benchmarks.py`` checks that every script here is listed, in ``QUICK`` or in ``SUITE``
(the quick modes the test suite itself runs, with assertions on their figures).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import click

HERE = Path(__file__).resolve().parent

# script -> (arguments, with {work} for the scratch folder; text its output must hold). In this order:
# mesh_dtu.py meshes the run dtu.py left.
QUICK: dict[str, tuple[list[str], str]] = {
    "camera_models.py": (["--quick"], "| RADIAL, all free |"),
    "curves.py": (["--quick", "--work", "{work}/curves"], "gate right in"),
    "dtu.py": (["--quick", "--work", "{work}/dtu", "--threads", "2"], "wrote"),
    "mesh_dtu.py": (["{work}/dtu/runs/U_it20", "--masks", "{work}/dtu/standin/mask", "--resolution", "64"],
                    "silhouette IoU"),
    "export.py": (["--quick", "--out", "{work}/export"], "| bundled | neus |"),
    "fuzz.py": (["--quick", "--out", "{work}/fuzz"], "| all |"),
    "plain_scene.py": (["--quick", "{work}/plain"], "rotation error"),
    "rig.py": (["--quick", "--work", "{work}"], "| 3 | rig |"),
    "scale.py": (["--quick", "--work", "{work}"], "| 640x480 | 12 |"),
    "speed.py": (["--quick"], "ms/iter"),
    "stops.py": (["--quick"], "| SIGINT |"),
}
SUITE = {"keypoints.py": "tests/test_keypoints.py", "real.py": "tests/test_real_projects.py",
         "room.py": "tests/test_real_projects.py"}
LIBRARIES = {"trajectory.py": "dtu.py, curves.py", "timing.py": "export.py, scale.py, real.py",
             "quick.py": "this runner"}


@click.command()
@click.option("--only", default="", help="Comma list of scripts (default: all of QUICK).")
@click.option("--work", type=click.Path(path_type=Path), help="Scratch folder (default: a temporary one).")
def main(only: str, work: Path | None) -> None:
    chosen = [s if s.endswith(".py") else f"{s}.py" for s in only.split(",") if s] or list(QUICK)
    if bad := [s for s in chosen if s not in QUICK]:
        raise click.BadParameter(f"no quick mode listed for {bad}", param_hint="--only")
    with tempfile.TemporaryDirectory(prefix="colporf-quick-", dir=work) as tmp:
        rows, failed = [], []
        for name in chosen:
            args, marker = QUICK[name]
            cmd = [sys.executable, str(HERE / name), *(a.format(work=tmp) for a in args)]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE)
            wall = time.perf_counter() - t0
            ok = proc.returncode == 0 and marker in proc.stdout
            rows.append((name, proc.returncode, ok, wall))
            click.echo(f"{name:15s} exit {proc.returncode}  {'ok' if ok else 'FAILED'}  {wall:6.1f} s", err=True)
            if not ok:
                failed.append(name)
                click.echo(f"--- {' '.join(cmd)}\n--- stdout (end)\n{proc.stdout[-3000:]}\n--- stderr (end)\n"
                           f"{proc.stderr[-3000:]}", err=True)
    click.echo("\n| script | exit | figures printed | wall s |\n|---|---|---|---|")
    for name, code, ok, wall in rows:
        click.echo(f"| {name} | {code} | {'yes' if ok else 'NO'} | {wall:.1f} |")
    if failed:
        raise SystemExit(f"quick modes failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
