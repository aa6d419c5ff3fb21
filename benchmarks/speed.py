#!/usr/bin/env python
"""Per-iteration cost of the default field against the paper-faithful one, on the same machine.

    python benchmarks/speed.py                 # bundled scene, CPU or CUDA (auto)
    python benchmarks/speed.py --iters 30 --device cpu

Times full training iterations (rays, render, losses, backward, Adam) after a short warm-up,
and prints ms/iteration, iterations/s, peak RSS (and peak CUDA memory on a GPU) per preset.
Time-to-accuracy lives in benchmarks/dtu.py; this script measures cost only.
"""

from __future__ import annotations

import resource
import shutil
import tempfile
import time
from pathlib import Path

import click
import torch

from colporf.colmap_io import load_project, private_database_copy, read_model
from colporf.config import confs
from colporf.model import PoRFModel
from colporf.refine import pick_device
from colporf.scene import build_scene

SCENE = Path(__file__).resolve().parents[1] / "examples" / "scene"


def time_preset(name: str, scene, device: torch.device, iters: int, warmup: int) -> dict:
    """ms per iteration of one preset's training step on ``scene``."""
    conf = confs[name]()
    model = PoRFModel(scene, conf).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, foreach=True)
    gen = torch.Generator(device=device).manual_seed(0)
    model.field.set_progress(1.0)  # all grid levels on: the most expensive phase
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
    out = {"preset": name, "ms_per_iter": ms, "iters_per_s": 1000 / ms,
           "samples_per_ray": conf.render.samples + conf.render.samples_outside + 1 + conf.render.importance,
           "rays": conf.render.rays}
    if device.type == "cuda":
        out["peak_cuda_gib"] = torch.cuda.max_memory_allocated() / 2**30
    return out


@click.command()
@click.option("--iters", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--warmup", type=click.IntRange(min=0), default=3, show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def main(iters: int, warmup: int, device: str) -> None:
    dev = pick_device(device)
    work = Path(tempfile.mkdtemp(prefix="colporf-speed-"))
    try:
        rec = read_model(SCENE / "sparse" / "0")
        project = load_project(rec, SCENE / "images", private_database_copy(SCENE / "database.db", work), False)
        scene = build_scene(project).to(dev)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    rows = [time_preset(name, scene, dev, iters, warmup) for name in ("default", "paper")]
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    click.echo(f"device {dev}, torch threads {torch.get_num_threads()}, bundled scene "
               f"({scene.num_images} images), {iters} timed iterations after {warmup} warm-up")
    for r in rows:
        extra = f", peak CUDA {r['peak_cuda_gib']:.2f} GiB" if "peak_cuda_gib" in r else ""
        click.echo(f"{r['preset']:>8s}: {r['ms_per_iter']:8.1f} ms/iter  {r['iters_per_s']:6.2f} it/s  "
                   f"({r['rays']} rays x {r['samples_per_ray']} samples){extra}")
    click.echo(f"paper / default per-iteration cost: {rows[1]['ms_per_iter'] / rows[0]['ms_per_iter']:.1f}x; "
               f"peak RSS of the process {rss:.2f} GiB")


if __name__ == "__main__":
    main()
