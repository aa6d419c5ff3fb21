#!/usr/bin/env python
"""Speed (issues 4, 9): per-iteration cost of the default field against the tri-plane field and the
paper-faithful one on the same machine, time to the accuracy bar, peak memory.

    python benchmarks/speed.py                  # bundled scene, CPU or CUDA (auto)
    python benchmarks/speed.py --quick          # 1 timed iteration of 64 rays, 20-iteration runs (it cannot rot;
                                                # not a measure)

1. Cost: full training iterations (rays, render, losses, backward, Adam) after a warm-up, all grid
   levels on (the most expensive phase), for the ``default`` preset (dense grids to 128^3), the
   default with ``field.kind=triplane`` (tri-planes to 512^2) and the ``paper`` preset, at equal
   rays and samples.
2. Time to the bar on the bundled scene from the 1 deg / 1 % perturbation the tests use:
   - the default command (feature stage + joint optimisation) to the issue's bar, 90 % less
     rotation error;
   - the joint optimisation alone (``--no-feature-stage``), default vs paper preset, to half the
     start error; the paper preset runs ``--paper-iters`` iterations and, if it has not reached the
     bar by then, is reported as not reached within that budget (with its last error).
DTU scan65 time-to-0.2-deg comes from benchmarks/dtu.py (its table's last column).
"""

from __future__ import annotations

import resource
import shutil
import tempfile
import time
from pathlib import Path

import colporf  # noqa: F401  first: it loads the system zlib before pycolmap (see colporf/__init__.py)
import click
import pycolmap
import torch

from colporf.colmap.colmap_io import read_model
from colporf.config import RefineConfig, confs
from colporf.evaluate import evaluate, perturb
from colporf.porf.model import PoRFModel
from colporf.refine import load_scene, pick_device
from scenes import BUNDLED
from trajectory import refine_logged, time_to

PERTURB = (1.0, 0.01, 0)  # deg, fraction of the camera spread, seed: as tests/conftest.py


def field_variants() -> dict[str, RefineConfig]:
    """The presets, the default with the tri-plane field (4x the dense grid's finest resolution), and
    the default with random rays only (no track rays, surface samples or surface term: issue 9's)."""
    triplane, random_rays = confs["default"](), confs["default"]()
    triplane.field.kind = "triplane"
    random_rays.render.track_rays, random_rays.render.surface_samples, random_rays.loss.surface = 0.0, 0, 0.0
    return {"default": confs["default"](), "random": random_rays, "triplane": triplane, "paper": confs["paper"]()}


def finest(conf: RefineConfig) -> str:
    f = conf.field
    return {"grid": f"{max(f.resolutions)}^3 grid", "triplane": f"{max(f.plane_resolutions)}^2 planes",
            "mlp": "MLP"}[f.kind]


def time_preset(name: str, conf: RefineConfig, scene, device: torch.device, iters: int, warmup: int) -> dict:
    """ms per iteration of one configuration's training step on ``scene``."""
    model = PoRFModel(scene, conf).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, fused=True)  # as colporf.porf.trainer.train
    gen = torch.Generator(device=device).manual_seed(0)
    model.field.set_progress(1.0)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    def step() -> None:
        terms = model(gen)
        opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        opt.step()

    for _ in range(warmup):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(iters):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    ms = 1000 * (time.perf_counter() - t0) / iters
    r = conf.render
    out = {"preset": name, "field": finest(conf), "ms_per_iter": ms, "iters_per_s": 1000 / ms, "rays": r.rays,
           "samples": f"{r.samples}+{r.importance}+{r.samples_outside}"}
    if device.type == "cuda":
        out["peak_cuda_gib"] = torch.cuda.max_memory_allocated() / 2**30
    return out


def time_to_bar(conf: RefineConfig, project: Path, gt: pycolmap.Reconstruction, work: Path, bar: float) -> dict:
    traj, report, wall = refine_logged(conf, project / "sparse" / "0", project / "images", work / "out",
                                       project / "database.db", gt, show_progress=False)
    final = evaluate(read_model(work / "out"), gt)["rotation_deg"]["mean"]  # the output, whatever the gates kept
    shutil.rmtree(work / "out")
    hit = time_to(traj, (bar,))[f"{bar:g}"]
    if hit is None and not traj and final <= bar:  # no joint iterations: the bar is reached when the run ends
        hit = {"wall_s": wall, "iteration": 0}
    return {"final_deg": final, "iters": report["settings"]["iters"], "wall_s": wall,
            "feature_stage_s": report["timings_s"]["before_training"], "hit": hit}


@click.command()
@click.option("--iters", type=click.IntRange(min=1), default=20, show_default=True, help="Timed iterations (cost).")
@click.option("--warmup", type=click.IntRange(min=0), default=3, show_default=True)
@click.option("--paper-iters", type=click.IntRange(min=1), default=300, show_default=True,
              help="Budget of the paper preset's time-to-bar run.")
@click.option("--quick", is_flag=True, help="--iters 1 --warmup 1 --paper-iters 2 at 64 rays, the other runs 20 "
              "iterations.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--cost-only", is_flag=True, help="Only the per-iteration cost (no time-to-bar runs).")
@click.option("--threads", type=click.IntRange(min=1), help="torch CPU threads (default: torch's).")
def main(iters: int, warmup: int, paper_iters: int, quick: bool, device: str, cost_only: bool,
         threads: int | None) -> None:
    from colporf.cli import setup_logging

    setup_logging(quiet=True, verbose=False)
    if threads:
        torch.set_num_threads(threads)
    if quick:
        iters, warmup, paper_iters = 1, 1, 2
    dev = pick_device(device)
    work = Path(tempfile.mkdtemp(prefix="colporf-speed-"))
    try:
        rec = read_model(BUNDLED / "sparse" / "0")
        scene = load_scene(rec, BUNDLED / "images", BUNDLED / "database.db", work / "ws", RefineConfig()).to(dev)
        variants = field_variants()
        if quick:  # the code of every preset, not its cost: the paper preset's 512 rays take 7 s an iteration
            for conf in variants.values():
                conf.render.rays = 64
        rows = [time_preset(name, conf, scene, dev, iters, warmup) for name, conf in variants.items()]
        click.echo(f"device {dev} ({torch.cuda.get_device_name() if dev.type == 'cuda' else 'CPU'}), torch threads "
                   f"{torch.get_num_threads()}, bundled scene ({scene.num_images} images), {iters} timed iterations "
                   f"after {warmup} warm-up")
        for r in rows:
            extra = f", peak CUDA {r['peak_cuda_gib']:.2f} GiB" if "peak_cuda_gib" in r else ""
            click.echo(f"{r['preset']:>8s} ({r['field']:>14s}): {r['ms_per_iter']:8.1f} ms/iter  "
                       f"{r['iters_per_s']:6.2f} it/s  ({r['rays']} rays x {r['samples']} samples){extra}")
        by = {r["preset"]: r["ms_per_iter"] for r in rows}
        click.echo(f"per-iteration cost: triplane / default {by['triplane'] / by['default']:.2f}x at 4x the finest "
                   f"resolution; paper / default {by['paper'] / by['default']:.1f}x; default / random rays only "
                   f"{by['default'] / by['random']:.2f}x")

        if cost_only:
            return
        proj = work / "project"
        shutil.copytree(BUNDLED, proj, ignore=shutil.ignore_patterns("gt"))
        perturb(read_model(proj / "sparse" / "0"), *PERTURB).write_binary(str(proj / "sparse" / "0"))
        gt = read_model(BUNDLED / "gt")
        start = evaluate(read_model(proj / "sparse" / "0"), gt)["rotation_deg"]["mean"]
        runs = []
        conf = confs["default"]()
        conf.device = device
        conf.iters = 20 if quick else conf.iters
        runs.append(("default command", 0.1 * start, conf))
        for name in ("default", "paper"):
            conf = confs[name]()
            conf.device, conf.features.densify, conf.features.bundle_adjust = device, False, False
            conf.iters = paper_iters if name == "paper" else 20 if quick else conf.iters
            if quick and name == "paper":
                conf.render.rays = 64
            runs.append((f"joint only, {name} preset", 0.5 * start, conf))
        click.echo(f"\ntime to the bar, bundled scene perturbed by {PERTURB[0]} deg (start {start:.3f} deg):")
        for label, bar, conf in runs:
            r = time_to_bar(conf, proj, gt, work, bar)
            got = (f"reached at {r['hit']['wall_s']:.1f} s (iteration {r['hit']['iteration']})" if r["hit"]
                   else f"not reached in {r['iters']} iterations")
            click.echo(f"  {label:28s} bar {bar:.3f} deg: {got}; {r['iters']} iterations -> {r['final_deg']:.3f} deg, "
                       f"whole refine {r['wall_s']:.1f} s (before iteration 0: {r['feature_stage_s']:.1f} s)")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    click.echo(f"peak RSS of this process: {rss:.2f} GiB")


if __name__ == "__main__":
    main()
