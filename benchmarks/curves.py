#!/usr/bin/env python
"""What the joint stage delivers over the feature stage (issue 9): pose and intrinsics error against
iteration, per field capacity and seed, on scenes with exact or calibrated ground truth.

    python benchmarks/curves.py --scenes plain,dtu --fields grid,triplane --seeds 0,1,2 --iters 2000
    python benchmarks/curves.py --quick --work /tmp/cq     # the bundled scene, 20 iterations (seconds)

Scenes: ``bundled`` (examples/scene), ``plain`` (benchmarks/plain_scene.py: little texture, white
background, thin rods; SfM is the limit; built into --work if missing), ``dtu`` (DTU scan65, protocol U:
the SfM model and calibration as benchmarks/dtu.py caches them in /tmp/colporf-dtu65; run dtu.py once
first). Fields: ``grid`` (dense 32-64-128^3, the default), ``triplane`` (64-512^2 tri-planes), ``mlp``
(the paper's NeuS MLP; slow). Each run is a full ``colporf refine`` (default settings otherwise); the
feature stage, which does not depend on the seed or the field, runs once per scene and is reused.

Per run it records the trajectory (benchmarks/trajectory.py; the last point is the iterate-averaged
result), the held-out gate's measures and decision, and whether that decision was right: the gate is
right when it keeps the joint stage exactly when the joint result has the lower true rotation error.
Prints a table, writes --work/curves.json and --work/curves.png.
"""

from __future__ import annotations

import copy
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import colporf  # noqa: F401  first: it loads the system zlib before pycolmap (see colporf/__init__.py)
import click
import numpy as np
import pycolmap

import colporf.refine as cref
from colporf.config import apply_overrides, confs
from colporf.features.sift_ba import FeatureResult
from scenes import BUNDLED, DTU as DTU_DATA
from trajectory import refine_logged

ROOT = Path(__file__).resolve().parents[1]
DTU_WORK = Path("/tmp/colporf-dtu65")  # benchmarks/dtu.py's default --work


def scene_paths(name: str, work: Path) -> tuple[Path, Path, Path, Path]:
    """(sparse, images, database, ground truth) of a benchmark scene."""
    if name == "bundled":
        s = BUNDLED
        return s / "sparse" / "0", s / "images", s / "database.db", s / "gt"
    if name == "plain":
        s = work / "plain_scene"
        if not (s / "sparse" / "0").is_dir():
            subprocess.run([sys.executable, str(ROOT / "benchmarks" / "plain_scene.py"), str(s)], check=True)
        return s / "sparse" / "0", s / "images", s / "database.db", s / "gt"
    if name == "dtu":
        if not (DTU_WORK / "gt").is_dir():
            raise click.ClickException(f"{DTU_WORK} has no DTU cache: run benchmarks/dtu.py --rows none first")
        return DTU_WORK / "sparse" / "0", DTU_DATA / "images", DTU_WORK / "database.db", DTU_WORK / "gt"
    raise click.BadParameter(f"unknown scene {name!r}", param_hint="--scenes")


class FeatureCache:
    """Runs colporf's feature stage once per scene and hands out copies (it is deterministic and
    independent of the seed and the field)."""

    def __init__(self, work: Path):
        self.work, self.saved, self.scene = work, {}, ""
        self.original = cref.feature_stage

    def __call__(self, ws, conf, ev_in, stages, *args):  # args: folder, log, show_progress, images, image ids
        if self.scene not in self.saved:
            feat, start, ev = self.original(ws, conf, ev_in, stages, *args)
            db = self.work / f"{self.scene}_features.db"
            shutil.copyfile(feat.database, db)
            self.saved[self.scene] = (FeatureResult(feat.rec, db, feat.groups, feat.log), start, ev,
                                      {k: v for k, v in stages.items() if k != "input"})
        feat, start, ev, st = self.saved[self.scene]
        stages.update(copy.deepcopy(st))
        return (FeatureResult(pycolmap.Reconstruction(feat.rec), feat.database, feat.groups, feat.log),
                pycolmap.Reconstruction(start), ev)


class HeldOutLog:
    """Keeps the held-out distances the joint-stage gate computed, so gate rules can be compared offline."""

    def __init__(self):
        self.original, self.last = cref.heldout_distances, {}

    def __call__(self, recs, heldout):
        self.last = self.original(recs, heldout)
        return self.last


def swing(traj: list[dict], share: float = 0.2) -> float:
    """Max - min of the raw iterate's rotation error over the last ``share`` of the iterations: how far
    the poses still move when they should have settled (issue 19 asks for <= 0.01 deg)."""
    raw = [p for p in traj if not p.get("averaged")]
    last = [p["rotation_deg"] for p in raw if p["iteration"] >= (1 - share) * raw[-1]["iteration"]]
    return float(max(last) - min(last))


def run(scene: str, field: str, seed: int, iters: int, work: Path, cache: FeatureCache, held: HeldOutLog,
        overrides: tuple[str, ...], variant: str = "") -> dict:
    sparse, images, database, gt_dir = scene_paths(scene, work)
    conf = apply_overrides(confs["default"](), list(overrides))
    conf.field.kind, conf.seed, conf.iters, conf.log_every = field, seed, iters, max(iters // 20, 1)
    conf.features.threads = 1
    cache.scene = scene
    tag = "_" + variant if variant else "_" + "_".join(overrides) if overrides else ""
    out = work / "runs" / f"{scene}_{field}_s{seed}_it{iters}{tag}"
    traj, report, wall = refine_logged(conf, sparse, images, out, database, pycolmap.Reconstruction(str(gt_dir)),
                                       show_progress=False)
    feature, joint = traj[0], traj[-1]
    st = report["stages"]
    kept = st["joint_stage"]["kept"]
    return {"scene": scene, "field": field, "variant": variant, "label": field + ("/" + variant if variant else ""),
            "seed": seed, "iters": iters, "set": list(overrides), "wall_s": wall, "swing_deg": swing(traj),
            "ms_per_iter": report["timings_s"]["per_iteration_ms"], "trajectory": traj,
            "feature_deg": feature["rotation_deg"], "joint_deg": joint["rotation_deg"],
            "last_iterate_deg": traj[-2]["rotation_deg"], "heldout": st["joint_stage"].get("heldout"), "kept": kept,
            "heldout_px": {k: v.tolist() for k, v in held.last.items()},
            "decided_by": st["joint_stage"].get("decided_by"),
            "gate_right": kept == (joint["rotation_deg"] < feature["rotation_deg"]),
            "final_losses": report["final_losses"], "inv_s": report["loss_history"][-1]["inv_s"]}


def plot(records: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = sorted({r["scene"] for r in records})
    fig, axes = plt.subplots(3, len(scenes), figsize=(5 * len(scenes), 10), squeeze=False)
    labels = sorted({r.get("label", r["field"]) for r in records})
    colours = {k: f"C{i % 10}" for i, k in enumerate(labels)}
    for col, scene in enumerate(scenes):
        for r in (r for r in records if r["scene"] == scene):
            t = [p for p in r["trajectory"] if not p.get("averaged")]
            it = [p["iteration"] for p in t]
            for row, key in enumerate(("rotation_deg", "focal_rel", "pp_px")):
                axes[row, col].plot(it, [p[key] for p in t], color=colours[r.get("label", r["field"])], lw=1,
                                    label=f"{r.get('label', r['field'])} seed {r['seed']}")
                axes[row, col].scatter([it[-1]], [r["trajectory"][-1][key]], s=12,
                                       color=colours[r.get("label", r["field"])])
        axes[0, col].set_title(f"{scene}: mean rotation error (deg)")
        axes[1, col].set_title("mean relative focal error")
        axes[2, col].set_title("mean principal point error (px)")
        axes[2, col].set_xlabel("joint iteration (dots: iterate-averaged result)")
        axes[0, col].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


@click.command()
@click.option("--scenes", default="plain,dtu", show_default=True)
@click.option("--fields", default="grid,triplane", show_default=True)
@click.option("--seeds", default="0,1,2", show_default=True)
@click.option("--iters", type=int, default=2000, show_default=True)
@click.option("--threads", type=int, default=2, show_default=True)
@click.option("--work", type=click.Path(path_type=Path), default=Path("/tmp/colporf-curves"), show_default=True)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="colporf settings for every run.")
@click.option("--variant", "variants", multiple=True, metavar="NAME:KEY=VALUE,...",
              help="A named set of settings run beside the others (repeatable; default: one run with --set only).")
@click.option("--quick", is_flag=True, help="--scenes bundled --fields grid --seeds 0 --iters 20.")
def main(scenes: str, fields: str, seeds: str, iters: int, threads: int, work: Path,
         overrides: tuple[str, ...], variants: tuple[str, ...], quick: bool) -> None:
    if quick:
        scenes, fields, seeds, iters = "bundled", "grid", "0", 20
    sets = {"": overrides}
    if variants:
        sets = {v.split(":", 1)[0]: (*overrides, *[kv for kv in v.split(":", 1)[1].split(",") if kv])
                for v in variants}
    import torch
    from colporf.cli import setup_logging

    setup_logging(quiet=True, verbose=False)
    torch.set_num_threads(threads)
    work.mkdir(parents=True, exist_ok=True)
    cache, held = FeatureCache(work), HeldOutLog()
    cref.feature_stage, cref.heldout_distances = cache, held
    results_path = work / "curves.json"
    records = json.loads(results_path.read_text()) if results_path.is_file() else []
    done = {(r["scene"], r["field"], r.get("variant", ""), r["seed"], r["iters"], tuple(r.get("set", ())))
            for r in records}
    for seed in map(int, seeds.split(",")):  # seeds outermost: a cut-short run still covers every scene and field
        for scene in [s for s in scenes.split(",") if s]:  # --scenes "": only the table of stored runs
            for field in fields.split(","):
                for variant, settings in sets.items():
                    if (scene, field, variant, seed, iters, settings) in done:
                        continue
                    t0 = time.perf_counter()
                    r = run(scene, field, seed, iters, work, cache, held, settings, variant)
                    records.append(r)
                    results_path.write_text(json.dumps(records, indent=1))  # after every run: resumable
                    click.echo(f"{scene:8s} {r['label']:9s} seed {seed}: feature {r['feature_deg']:.4f} -> joint "
                               f"{r['joint_deg']:.4f} deg (last iterate {r['last_iterate_deg']:.4f}, swing "
                               f"{r['swing_deg']:.4f}); gate {'kept' if r['kept'] else 'not kept'} "
                               f"({'right' if r['gate_right'] else 'WRONG'}); {r['ms_per_iter']:.0f} ms/iter, "
                               f"{time.perf_counter() - t0:.0f} s")
    for r in records:  # runs stored before variants existed
        r.setdefault("label", r["field"])
        r.setdefault("swing_deg", swing(r["trajectory"]))
    click.echo(f"\n{'scene':8s} {'field':9s} {'iters':>5s} {'feature deg':>11s} {'joint deg (seeds)':>30s} "
               f"{'change':>7s} {'swing max':>9s} {'gate right':>10s}")
    for scene in sorted({r["scene"] for r in records}):
        for label in sorted({r["label"] for r in records if r["scene"] == scene}):
            rs = [r for r in records if r["scene"] == scene and r["label"] == label and r["iters"] == iters]
            if not rs:
                continue
            fd, jd = rs[0]["feature_deg"], [r["joint_deg"] for r in rs]
            click.echo(f"{scene:8s} {label:9s} {iters:5d} {fd:11.4f} {' '.join(f'{d:.4f}' for d in jd):>30s} "
                       f"{100 * (np.mean(jd) / fd - 1):+6.1f}% {max(r['swing_deg'] for r in rs):9.4f} "
                       f"{sum(r['gate_right'] for r in rs)}/{len(rs):>8}")
    click.echo(f"\n{'scene':8s} {'field':9s} seed {'feature':>8s} {'joint':>8s} {'last it':>8s} {'focal %':>13s} "
               f"{'pp px':>13s} {'inv_s':>6s} {'colour':>6s} {'held-out px start/joint':>24s} kept right")
    for r in records:
        a, b = r["trajectory"][0], r["trajectory"][-1]
        ho = r["heldout"]["sampson_px"]
        click.echo(f"{r['scene']:8s} {r['label']:9s} {r['seed']:4d} {r['feature_deg']:8.4f} {r['joint_deg']:8.4f} "
                   f"{r['last_iterate_deg']:8.4f} {100 * a['focal_rel']:6.3f}>{100 * b['focal_rel']:6.3f} "
                   f"{a['pp_px']:6.2f}>{b['pp_px']:6.2f} {r['inv_s']:6.1f} {r['final_losses']['colour']:6.3f} "
                   f"{ho['start']:11.4f}/{ho['joint']:.4f} {'yes' if r['kept'] else 'no':>4s} "
                   f"{'-' if not r.get('heldout_px') else 'yes' if r['gate_right'] else 'NO':>5s}")
    right = [r["gate_right"] for r in records if r.get("heldout_px")]
    matters = [r["gate_right"] for r in records if r.get("heldout_px")
               and abs(r["joint_deg"] - r["feature_deg"]) > 0.005]
    click.echo(f"gate right in {sum(right)}/{len(right)} runs; in {sum(matters)}/{len(matters)} "
               f"of those where the two differ by more than 0.005 deg")
    plot(records, work / "curves.png")
    click.echo(f"wrote {results_path} and {work / 'curves.png'}")


if __name__ == "__main__":
    main()
