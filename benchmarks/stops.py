#!/usr/bin/env python
"""How fast `colporf refine` stops on SIGINT / SIGTERM, at each stage (issue 10: "within a few seconds").

    python benchmarks/stops.py                       # the bundled scene
    python benchmarks/stops.py --capture tank --stages 2 --signals SIGTERM   # a real capture's BA
    python benchmarks/stops.py --quick               # the bundled scene's first stage, SIGINT (seconds)

For each stage a fresh run is started (with -v, so its log shows where it is), the signal is sent
as soon as the log line that opens the stage appears, and the time from the signal to the exit is
measured, with the exit code, what was kept and whether OUT_DIR stayed absent. The run folder left
for --resume is measured too (its size), then removed.
"""

from __future__ import annotations

import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import click

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from test_reliability import Watched, colporf_lines  # noqa: E402

from real import CAPTURES  # noqa: E402
from scenes import BUNDLED, REAL  # noqa: E402

STAGES = [  # (stage, log line that opens it)
    ("SIFT extraction", "denser SIFT: up to"),
    ("bundle adjustment", "cameras: "),
    ("joint optimisation", "checkpoint: iteration"),
    ("final triangulation", "re-triangulating the points"),
]


def folder_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and not p.is_symlink())


@click.command()
@click.option("--capture", default="", help="A real capture of benchmarks/real.py (default: the bundled scene).")
@click.option("--signals", default="SIGINT,SIGTERM", show_default=True)
@click.option("--stages", default="", help="Comma list of stage numbers (1-4) to run; default all.")
@click.option("--quick", is_flag=True, help="--stages 1 --signals SIGINT.")
def main(capture: str, signals: str, stages: str, quick: bool) -> None:
    if quick:
        stages, signals = "1", "SIGINT"
    if capture:
        model, images, database = (REAL / p for p in CAPTURES[capture])
    else:
        scene = BUNDLED
        model, images, database = scene / "sparse" / "0", scene / "images", scene / "database.db"
    rows = []
    with tempfile.TemporaryDirectory(prefix="colporf-stops-") as tmp:
        out = Path(tmp) / "out"
        chosen = [STAGES[int(k) - 1] for k in stages.split(",")] if stages else STAGES
        for stage, marker in chosen:
            for name in signals.split(","):
                signum = signal.Signals[name]
                run = Watched(model, images, "-o", out, "--database", database, "--set", "checkpoint_every=5",
                              "--iters", "500", "-v")  # a joint stage to stop in (not run by default on CPU)
                t0 = time.perf_counter()
                run.wait_for(marker)
                reached = time.perf_counter() - t0
                run.proc.send_signal(signum)
                sent = time.perf_counter()
                code, stderr = run.finish()
                latency = time.perf_counter() - sent
                last = (colporf_lines(stderr) or ["(no colporf line)"])[-1]
                kept = last.split("kept for --resume", 1)[-1].split(": ", 1)[-1] if "kept for" in last else "-"
                folder = out.parent / f".{out.name}.colporf"
                size = folder_size(folder) if folder.exists() else 0
                rows.append((stage, name, f"{reached:.0f}", code, f"{latency:.2f}", not out.exists(),
                             f"{size / 2**20:.0f} MB", kept))
                click.echo(" | ".join(map(str, rows[-1])))
                shutil.rmtree(folder, ignore_errors=True)
                shutil.rmtree(out, ignore_errors=True)
    click.echo("\n| stage | signal | reached after s | exit | stop latency s | no OUT_DIR | run folder | kept |")
    click.echo("|---|---|---|---|---|---|---|---|")
    for r in rows:
        click.echo("| " + " | ".join(map(str, r)) + " |")


if __name__ == "__main__":
    main()
