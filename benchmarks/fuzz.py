#!/usr/bin/env python
"""The fuzz campaign (issue 10): hundreds of hostile projects and command lines through `colporf refine`.

    python benchmarks/fuzz.py                       # every case; random mutations with seeds 0..6
    python benchmarks/fuzz.py --seeds 3 --workers 2 --only model,database
    python benchmarks/fuzz.py --table runs/fuzz/outcomes.jsonl   # the table of a finished run
    python benchmarks/fuzz.py --quick --out /tmp/fuzz            # one case per class (seconds)

The cases and the judge are `tests/fuzzing.py` (the test suite runs a fixed sample of them): each
mutates a fresh copy of the bundled project, runs `colporf refine` with a 2-iteration budget as a
subprocess (300 s timeout), and must end in a success with a valid model or in exactly one
`colporf: error:` line; never a traceback, an internal error, a hang, a crash, a modified input
or a half-written output. Outcomes are appended to `outcomes.jsonl` as they come (a stopped
campaign keeps what it ran); the table gives the counts per class and lists every failure.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
import traceback
from collections import Counter
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path

import click

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from fuzzing import FAILURES, all_cases, cleanup, run_case  # noqa: E402

CLASSES = ("model", "database", "images", "arguments", "export")


def table(rows: list[dict]) -> str:
    kinds = ["success", "error", *FAILURES, "harness-error"]
    lines = ["| class | cases | " + " | ".join(kinds) + " |", "|---" * (len(kinds) + 2) + "|"]
    for cls in (*CLASSES, "all"):
        sel = [r for r in rows if cls in ("all", r["cls"])]
        count = Counter(r["kind"] for r in sel)
        lines.append(f"| {cls} | {len(sel)} | " + " | ".join(str(count.get(k, 0)) for k in kinds) + " |")
    failures = [r for r in rows if r["kind"] not in ("success", "error")]
    lines.append(f"\nfailures: {len(failures)}")
    lines += [f"- {r['cls']} / {r['name']} (seed {r['seed']}): {r['kind']}: {r['detail'][:240]!r}" for r in failures]
    secs = [r["seconds"] for r in rows]
    if secs:
        lines.append(f"\nper case: median {sorted(secs)[len(secs) // 2]:.1f} s, max {max(secs):.1f} s")
    return "\n".join(lines)


@click.command()
@click.option("--seeds", default=7, show_default=True, help="Seeds per random mutation (fixed cases run once).")
@click.option("--workers", default=2, show_default=True)
@click.option("--only", default=",".join(CLASSES), show_default=True, help="Classes to run.")
@click.option("--timeout", default=300.0, show_default=True, help="Seconds before a case counts as a hang.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=ROOT / "runs" / "fuzz", show_default=True)
@click.option("--table", "table_of", type=click.Path(path_type=Path, exists=True), help="Only print the table of a run.")
@click.option("--quick", is_flag=True, help="The first case of each class, one seed (benchmarks/quick.py).")
def main(seeds: int, workers: int, only: str, timeout: float, out_dir: Path, table_of: Path | None,
         quick: bool) -> None:
    if table_of:
        click.echo(table([json.loads(ln) for ln in table_of.read_text().splitlines() if ln.strip()]))
        return
    classes = set(only.split(","))
    jobs = [(c, s) for c in all_cases() if c.cls in classes for s in (range(seeds) if c.random else [0])]
    if quick:
        jobs = [next(j for j in jobs if j[0].cls == cls) for cls in CLASSES if cls in classes]
    out_dir.mkdir(parents=True, exist_ok=True)
    log = out_dir / "outcomes.jsonl"
    log.write_text("")
    click.echo(f"{len(jobs)} cases ({', '.join(f'{k} {v}' for k, v in Counter(c.cls for c, _ in jobs).items())}),"
               f" {workers} at a time -> {log}")
    rows: list[dict] = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="colporf-fuzz-") as tmp, ThreadPoolExecutor(workers) as pool:
        def one(k: int) -> dict:
            case, seed = jobs[k]
            work = Path(tmp) / f"case{k:04d}"
            try:
                return asdict(run_case(case, seed, work, timeout))
            except Exception:  # the harness failed, not colporf: recorded, and the campaign goes on
                return {"cls": case.cls, "name": case.name, "seed": seed, "kind": "harness-error",
                        "detail": traceback.format_exc()[-600:], "seconds": 0.0}
            finally:
                cleanup(work)

        futures = [pool.submit(one, k) for k in range(len(jobs))]
        for n, fut in enumerate(as_completed(futures), 1):
            row = fut.result()
            rows.append(row)
            with open(log, "a") as f:
                f.write(json.dumps(row) + "\n")
            flag = "  <-- FAILURE" if row["kind"] not in ("success", "error") else ""
            click.echo(f"[{n}/{len(jobs)} {time.perf_counter() - t0:6.0f} s] {row['cls']:9s} {row['name'][:40]:40s}"
                       f" seed {row['seed']}: {row['kind']}{flag}")
            sys.stdout.flush()
    click.echo("\n" + table(rows))
    (out_dir / "table.md").write_text(table(rows) + "\n")


if __name__ == "__main__":
    main()
