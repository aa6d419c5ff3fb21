#!/usr/bin/env python
"""Scale (issue 8): peak memory and time of `colporf refine` against image count, resolution and
camera layout, on synthetic captures rendered by examples/make_scene.py's ray tracer.

    python benchmarks/scale.py                                   # the whole table (long)
    python benchmarks/scale.py --sizes 1920x1080 --counts 50 --layouts single
    python benchmarks/scale.py --feature-stage --counts 50,100,200  # feature-stage time vs verified pairs
    python benchmarks/scale.py --feature-stage --counts 200 --neighbours 25  # a video matched exhaustively
    python benchmarks/scale.py --default --sizes 640x480 --counts 1000 --layouts single  # 1000 images (issue 36)
    python benchmarks/scale.py --quick                           # one small capture (seconds)

Captures: N views on two rings around the bundled scene's objects, rendered at 480 px wide and
upsampled (bicubic) to the target size, written as JPEG; one PINHOLE camera, or one identical
camera per image (COLMAP's default layout). The database holds exact synthetic matches: surface
points seen by a view and visible (ray-traced) from its ring neighbours (5 on each side by default,
``--neighbours``), so the verified pairs grow linearly with N, as a walk-around capture's or a
sequentially matched video's do; many neighbours stand for a video matched exhaustively, each view's
own points thinned so that an image keeps the same number of keypoints. The model is the exact poses
perturbed by 1 deg / 1 %.

Rows (each `colporf refine` is its own process; peak RSS of that process from wait4):
- default: `--no-feature-stage --iters 60` (loading, scene, joint stage, evidence, triangulation,
  writing): peak RSS against the target 4 GiB + 10 MB per image, and ms per joint iteration;
- `--feature-stage`: `--iters 1` with the feature stage: its seconds against the verified pairs;
- `--default`: the default `colporf refine` (every stage it runs by default): wall time, peak RSS and
  what the time budget left out.
"""

from __future__ import annotations

import json
import multiprocessing
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Callable

import click
import cv2
import numpy as np

from scenes import make_scene

ms = make_scene()

import colporf  # noqa: E402,F401  (system zlib before pycolmap)
import pycolmap  # noqa: E402

from colporf.evaluate import evaluate_paths, perturb  # noqa: E402
from timing import timed  # noqa: E402

RENDER_W = 480  # rendering width; images are upsampled from it
NEIGHBOURS = 5  # ring neighbours on each side that share matches (default)
KEYPOINTS_PER_VIEW = 1500 * (2 * NEIGHBOURS + 1)  # about what a view holds, its own points and its neighbours'


def ring_poses(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """n views on two rings (20 and 35 deg elevation), interleaved: (R_cw, C)."""
    poses = []
    for i in range(n):
        az = 2 * np.pi * i / n
        el = np.radians(20.0 if i % 2 == 0 else 35.0)
        C = 3.0 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append((ms.look_at(C, np.array([0.0, 0.0, 0.2]), 0.0), C))
    return poses


def set_camera(w: int, h: int) -> np.ndarray:
    """Point make_scene's renderer at a w x h camera (focal 0.8 w); returns K."""
    K = np.array([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1.0]])
    ms.W, ms.H, ms.S, ms.K = w, h, 1, K
    return K


def render_views(poses: list, w: int, h: int) -> list[np.ndarray]:
    set_camera(w, h)
    rng = np.random.default_rng(0)
    tex, bgtex = ms.SolidTexture(rng, kmin=ms.OBJ_K[0], kmax=ms.OBJ_K[1]), ms.SolidTexture(rng)
    pool = multiprocessing.get_context("fork").Pool(2)  # close/join, not `with`: SIGTERM makes glog dump stacks
    images = pool.starmap(ms.render, [(R, C, tex, bgtex) for R, C in poses])
    pool.close()
    pool.join()
    return images


def synthetic_matches(poses: list, K: np.ndarray, w: int, h: int, neighbours: int = NEIGHBOURS, seed: int = 0):
    """Keypoints per view and matches per pair of views ``neighbours`` or fewer apart on the ring,
    from ray-traced surface points."""
    rng = np.random.default_rng(seed)
    n = len(poses)
    per_view = KEYPOINTS_PER_VIEW // (2 * neighbours + 1)
    keypoints: list[list[np.ndarray]] = [[] for _ in range(n)]
    point_ids: list[list[np.ndarray]] = [[] for _ in range(n)]
    next_id = 0
    for i, (R, C) in enumerate(poses):
        pix = np.c_[rng.uniform(0, w, per_view), rng.uniform(0, h, per_view), np.ones(per_view)]
        d = (pix @ np.linalg.inv(K).T) @ R
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        t, _, idx = ms.trace(np.broadcast_to(C, d.shape), d)
        hit = idx >= 0
        X = C + t[hit, None] * d[hit]
        ids = np.arange(next_id, next_id + len(X))
        next_id += len(X)
        for j in range(i - neighbours, i + neighbours + 1):
            Rj, Cj = poses[j % n]
            x = (X - Cj) @ Rj.T
            uv = x[:, :2] / x[:, 2:] @ K[:2, :2].T + K[:2, 2]
            inside = (x[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            dj = X - Cj
            dist = np.linalg.norm(dj, axis=1)
            tj, _, _ = ms.trace(np.broadcast_to(Cj, dj.shape), dj / dist[:, None])
            seen = inside & (np.abs(tj - dist) < 1e-3)
            keypoints[j % n].append(uv[seen] + rng.normal(0, 0.3, (seen.sum(), 2)))
            point_ids[j % n].append(ids[seen])
    kps = [np.concatenate(k) for k in keypoints]
    pids = [np.concatenate(p) for p in point_ids]
    pairs = {}
    for a in range(n):
        for step in range(1, neighbours + 1):
            b = (a + step) % n
            common, ia, ib = np.intersect1d(pids[a], pids[b], return_indices=True)
            if len(common) >= 30:
                pairs[(min(a, b), max(a, b))] = np.c_[ia, ib] if a < b else np.c_[ib, ia]
    return kps, pairs


def make_capture(root: Path, n: int, size: tuple[int, int], layout: str, renders: dict,
                 neighbours: int = NEIGHBOURS) -> Path:
    """A COLMAP project (images/, database.db, sparse/0, gt/) at ``size`` with ``n`` views."""
    w, h = size
    rw, rh = RENDER_W, round(RENDER_W * h / w)
    poses = ring_poses(n)
    key = (n, rw, rh)
    if key not in renders:
        renders[key] = render_views(poses, rw, rh)
    K = set_camera(w, h)
    kps, pairs = synthetic_matches(poses, K, w, h, neighbours)
    (root / "images").mkdir(parents=True)
    names = [f"view_{i:04d}.jpg" for i in range(n)]
    for name, img in zip(names, renders[key]):
        big = cv2.resize(img[..., ::-1], (w, h), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(root / "images" / name), big, [cv2.IMWRITE_JPEG_QUALITY, 90])
    gt = pycolmap.Reconstruction()
    db = pycolmap.Database.open(str(root / "database.db"))
    try:
        for i, ((R, C), name) in enumerate(zip(poses, names)):
            cam_id = 1 if layout == "single" else i + 1
            cam = pycolmap.Camera(model="PINHOLE", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                                  camera_id=cam_id)
            if i == 0 or layout != "single":
                gt.add_camera_with_trivial_rig(cam)
                db.write_camera(cam, use_camera_id=True)
            image = pycolmap.Image(name=name, camera_id=cam_id, image_id=i + 1)
            gt.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ C))
            db.write_image(image, use_image_id=True)
            db.write_keypoints(i + 1, kps[i].astype(np.float32))
        for (a, b), m in pairs.items():
            g = pycolmap.TwoViewGeometry()
            g.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            g.inlier_matches = m.astype(np.uint32)
            db.write_two_view_geometry(a + 1, b + 1, g)
    finally:
        db.close()
    for d in ("gt", "sparse/0"):
        (root / d).mkdir(parents=True)
    gt.write_binary(str(root / "gt"))
    perturb(gt, 1.0, 0.01, 0).write_binary(str(root / "sparse" / "0"))
    return root


MODES = {  # what a row's `colporf refine` runs
    "memory": ["--no-feature-stage", "--iters", "60"],
    "feature-stage": ["--iters", "1"],
    "default": [],
}


@click.command()
@click.option("--sizes", default="1920x1080,4032x3024", show_default=True)
@click.option("--counts", default="50,100,200", show_default=True)
@click.option("--layouts", default="single,per-image", show_default=True)
@click.option("--feature-stage", is_flag=True, help="Time the feature stage (SIFT + BA) instead.")
@click.option("--default", "default_refine", is_flag=True,
              help="Time the default `colporf refine` (every stage it runs by default) instead.")
@click.option("--neighbours", default=NEIGHBOURS, show_default=True, type=click.IntRange(1, None),
              help="Ring neighbours on each side that a view is matched with.")
@click.option("--work", type=click.Path(path_type=Path), default=None, help="Folder for the temporary captures (deleted afterwards).")
@click.option("--reports", type=click.Path(path_type=Path), default=None,
              help="Keep each run's report.json here (its profile: `benchmarks/stages.py --report FILE`).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="colporf settings for every run.")
@click.option("--quick", is_flag=True, help="One capture: 12 images of 640x480, a camera per image; the memory and"
              " the default rows.")
def main(sizes: str, counts: str, layouts: str, feature_stage: bool, default_refine: bool, neighbours: int,
         work: Path | None, reports: Path | None, overrides: tuple[str, ...], quick: bool) -> None:
    modes = ["default" if default_refine else "feature-stage" if feature_stage else "memory"]
    if quick:
        sizes, counts, layouts, modes = "640x480", "12", "per-image", ["memory", "default"]
    colporf_bin = str(Path(sys.executable).with_name("colporf"))
    tmp = Path(tempfile.mkdtemp(prefix="colporf-scale-", dir=work))
    renders: dict = {}
    rows: dict[str, list[dict]] = {m: [] for m in modes}
    try:
        for size in sizes.split(","):
            w, h = map(int, size.split("x"))
            for n in map(int, counts.split(",")):
                for layout in layouts.split(","):
                    root = make_capture(tmp / f"{w}x{h}_{n}_{layout}", n, (w, h), layout, renders,
                                        min(neighbours, (n - 1) // 2))
                    for mode in modes:
                        keep = None if reports is None else reports / f"{w}x{h}_{n}_{layout}_{mode}.json"
                        row = run(colporf_bin, root, MODES[mode] + [a for item in overrides for a in ("--set", item)],
                                  keep)
                        rows[mode].append({"size": size, "images": n, "layout": layout, "mode": mode, **row})
                        print(json.dumps(rows[mode][-1]), flush=True)
                    shutil.rmtree(root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for mode, found in rows.items():
        TABLES[mode](found)


def run(colporf_bin: str, root: Path, args: list[str], keep: Path | None = None) -> dict:
    """One `colporf refine` of the capture in ``root`` with ``args``: its figures (its report copied to
    ``keep``)."""
    out = root / "out"
    shutil.rmtree(out, ignore_errors=True)
    n = len(list((root / "images").iterdir()))
    code, wall, rss, err = timed([colporf_bin, "refine", str(root / "sparse" / "0"), str(root / "images"), "-o",
                                  str(out), "-q", *args])
    row = {"exit": code, "wall_s": wall, "peak_rss_gib": rss, "target_gib": 4 + 0.01 * n,
           "error": err.strip().splitlines()[-1] if code and err.strip() else ""}
    if code == 0:
        rep = json.loads((out / "report.json").read_text())
        if keep is not None:
            keep.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(out / "report.json", keep)
        t = rep["timings_s"]
        row.update(ms_per_iter=t["per_iteration_ms"], feature_stage_s=t.get("feature_stage", 0.0),
                   pairs=rep["summary"]["num_pairs"], check_and_load_s=t["check_and_load"],
                   refit_s=t.get("refit_all_pairs", 0.0), not_run_for_time=rep["summary"]["not_run_for_time"],
                   line=rep["summary"]["line"], rotation_deg=[evaluate_paths(m, root / "gt")["rotation_deg"]["mean"]
                                                               for m in (root / "sparse" / "0", out)])
    return row


TABLES: dict[str, Callable[[list[dict]], None]] = {
    "memory": lambda rows: print_table(
        rows, ["peak RSS GiB", "target GiB", "joint ms/iter", "load s", "wall s"],
        lambda r: [f"{r['peak_rss_gib']:.2f}", f"{r['target_gib']:.2f}", f"{r['ms_per_iter']:.0f}",
                   f"{r['check_and_load_s']:.1f}", f"{r['wall_s']:.0f}"]),
    "feature-stage": lambda rows: print_table(
        rows, ["verified pairs", "feature stage s", "s per pair", "peak RSS GiB"],
        lambda r: [r["pairs"], f"{r['feature_stage_s']:.1f}", f"{r['feature_stage_s'] / r['pairs']:.3f}",
                   f"{r['peak_rss_gib']:.2f}"]),
    "default": lambda rows: print_table(
        rows, ["verified pairs", "wall s", "feature stage s", "refit s", "peak RSS GiB", "left out for time",
               "rotation error deg (start -> out)"],
        lambda r: [r["pairs"], f"{r['wall_s']:.0f}", f"{r['feature_stage_s']:.0f}", f"{r['refit_s']:.0f}",
                   f"{r['peak_rss_gib']:.2f}", ", ".join(r["not_run_for_time"]) or "nothing",
                   "{:.4f} -> {:.4f}".format(*r["rotation_deg"])]),
}


def print_table(rows: list[dict], columns: list[str], cells: Callable[[dict], list]) -> None:
    """A Markdown table: size, images, layout, then ``columns`` (``cells(row)``), or the error of a failed run."""
    print(f"\n| size | images | layout | {' | '.join(columns)} |")
    print("|---" * (3 + len(columns)) + "|")
    for r in rows:
        rest = cells(r) if r["exit"] == 0 else [f"failed: {r['error']}"] + [""] * (len(columns) - 1)
        print(f"| {r['size']} | {r['images']} | {r['layout']} | {' | '.join(map(str, rest))} |")

if __name__ == "__main__":
    main()
