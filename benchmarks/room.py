#!/usr/bin/env python
"""How far below the input the held-out pairs' figure can go on a capture at all (issue 18's bar:
most captures at least 2 % below the input).

    python benchmarks/room.py                        # tank, mouse, tank-one, mouse-one
    python benchmarks/room.py --captures mouse
    python benchmarks/room.py --quick                # the bundled scene (the suite runs it)

On colporf's own held-out pairs (the split `colporf refine` makes, ``RefineConfig.holdout``), the
mean capped Sampson distance (px, :func:`colporf.features.evidence.heldout_distances`) of the matches under:

- **input**: the user's model. Its SfM fitted every pair, the held-out ones too.
- **re-adjusted without them**: the input's points re-triangulated from the other pairs' matches and
  bundle-adjusted with COLMAP's defaults (focal length and distortion free), twice, as every colporf
  stage is fitted: without the held-out pairs.
- **the same with them**: that re-adjustment with the held-out pairs' matches back. Its difference
  from the one without them is what not seeing those pairs costs a stage that is otherwise as good
  as the user's SfM: the input's head start on them.
- **poses fitted to them**: every image's pose (the input's cameras) fitted to the held-out pairs'
  matches themselves (Cauchy loss at 1 px, L-BFGS from the input). No refinement that keeps the
  input's cameras and fits other pairs gets there: what is left is keypoint noise, the cameras'
  error and whatever no rigid set of poses explains. It overstates the room (the fit spends six
  parameters per image on these very matches).
- **+ focal, principal point**: from there, each camera's focal length and principal point fitted
  too (on the normalised coordinates; the input's distortion stays): the room for a refinement
  that also corrects the pinhole part of the cameras. (Both fits minimise a Cauchy loss, not the
  capped mean the table prints, so this one may print a hair above the other.)
- **poses fitted to the other pairs** (and **+ focal, principal point**): the same two fits on the
  matches of every pair colporf fits, scored on the held-out ones: an epipolar-only refinement
  (PoRF's epipolar loss without the renderer). Where it does not come down with the fits above,
  what those found is particular to the held-out pairs (their matches' own errors), not poses
  the other pairs would lead to.

The table prints each figure and its difference from the input in %. Captures as in benchmarks/real.py
(``tank-one``, ``mouse-one``: the photos on one camera, built by COLMAP's incremental mapper).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Callable

import click
import numpy as np
import torch

import colporf  # noqa: F401  (system zlib before pycolmap)
import pycolmap
from colporf.colmap.cameras import checked_unprojection
from colporf.colmap.colmap_io import read_matches
from colporf.colmap.workspace import HeldOutPair, Workspace, build_workspace, with_user_heldout_pairs
from colporf.colmap.writer import triangulate
from colporf.config import RefineConfig
from colporf.features.evidence import HELDOUT_CAP, heldout_distances
from colporf.geometry import sampson_sq, skew, so3_exp
from real import project
from scenes import BUNDLED, REAL

BUNDLED_PROJECT = BUNDLED / "sparse" / "0", BUNDLED / "images", BUNDLED / "database.db"
COLUMNS = ("readjusted", "readjusted_all", "fitted", "fitted_cameras", "fitted_others", "fitted_others_cameras")


def readjusted(ws_rec: pycolmap.Reconstruction, database: Path, images: Path, work: Path,
               rounds: int = 2) -> pycolmap.Reconstruction:
    """``ws_rec`` re-triangulated from ``database``'s matches and bundle-adjusted with COLMAP's
    defaults, ``rounds`` times (the workspace's names and images)."""
    rec = ws_rec
    for k in range(rounds):
        rec = triangulate(rec, database, images, work / f"round{k}", work / "colmap.log")
        pycolmap.bundle_adjustment(rec, pycolmap.BundleAdjustmentOptions())
    return rec


def training_pairs(ws: Workspace) -> list[HeldOutPair]:
    """The verified pairs colporf fits (the workspace database's), as :class:`HeldOutPair`."""
    m = read_matches(ws.database, sorted(ws.names))
    return [HeldOutPair(a, b, m.keypoints[a][k[:, 0]], m.keypoints[b][k[:, 1]]) for (a, b), k in zip(m.pairs, m.index)]


def fitted_to(rec: pycolmap.Reconstruction, fit: list[HeldOutPair], score: list[HeldOutPair],
              iters: int = 300) -> tuple[np.ndarray, np.ndarray]:
    """The capped Sampson distances (px) of the matches of ``score`` (in :func:`heldout_distances`'
    order) after fitting every image's pose to the matches of ``fit`` with ``rec``'s cameras, and
    after fitting, from there, each camera's focal length and principal point too, as x (1 + s) + d
    on the normalised coordinates x (exact for the pinhole part; the distortion stays ``rec``'s)."""
    ids = sorted({i for p in fit + score for i in (p.image_id1, p.image_id2)})
    index = {image_id: k for k, image_id in enumerate(ids)}
    cams = torch.tensor([rec.images[i].camera_id for i in ids])
    cams = torch.unique(cams, return_inverse=True)[1]  # camera index per image
    R0 = torch.tensor(np.stack([rec.images[i].cam_from_world().rotation.matrix() for i in ids]))
    t0 = torch.tensor(np.stack([rec.images[i].cam_from_world().translation for i in ids]))
    w = torch.zeros(len(ids), 3, dtype=torch.float64, requires_grad=True)
    dt = torch.zeros(len(ids), 3, dtype=torch.float64, requires_grad=True)
    intr = torch.zeros(int(cams.max()) + 1, 3, dtype=torch.float64, requires_grad=True)  # s, d per camera
    free = torch.ones(len(ids), 1, dtype=torch.float64)
    free[0] = 0.0  # the gauge: the first image stays (the scale is free: unit baselines)

    def matches(pairs: list[HeldOutPair]) -> tuple[np.ndarray, Callable[[], torch.Tensor]]:
        x1, x2, ok, pair, f1, f2 = [], [], [], [], [], []
        for k, p in enumerate(pairs):
            cam1, cam2 = (rec.cameras[rec.images[i].camera_id] for i in (p.image_id1, p.image_id2))
            (u1, ok1), (u2, ok2) = checked_unprojection(cam1, p.uv1), checked_unprojection(cam2, p.uv2)
            x1.append(u1), x2.append(u2), ok.append(ok1 & ok2), pair.append(np.full(len(u1), k))
            f1.append(np.full(len(u1), cam1.mean_focal_length())), f2.append(np.full(len(u1), cam2.mean_focal_length()))
        ok = np.concatenate(ok)
        x1, x2, f1, f2 = (torch.tensor(np.concatenate(x)[ok]) for x in (x1, x2, f1, f2))
        pair = torch.tensor(np.concatenate(pair)[ok])
        a = torch.tensor([index[p.image_id1] for p in pairs])
        b = torch.tensor([index[p.image_id2] for p in pairs])
        ca, cb = cams[a][pair], cams[b][pair]

        def distances() -> torch.Tensor:
            R = so3_exp(w * free) @ R0
            t = t0 + dt * free
            rel = R[b] @ R[a].transpose(-1, -2)
            base = t[b] - (rel @ t[a][..., None])[..., 0]
            E = skew(base / base.norm(dim=-1, keepdim=True)) @ rel
            y1, y2 = ((x * (1 + intr[c, :1]) + intr[c, 1:])[:, None] for x, c in ((x1, ca), (x2, cb)))
            focal = 0.5 * (f1 / (1 + intr[ca, 0]) + f2 / (1 + intr[cb, 0]))  # px of the fitted cameras
            return sampson_sq(y1, y2, E[pair])[:, 0].clamp_min(1e-30).sqrt() * focal

        return ok, distances

    _, fitted = matches(fit)
    ok, scored = matches(score)
    results = []
    for params in ([w, dt], [w, dt, intr]):
        opt = torch.optim.LBFGS(params, max_iter=iters, line_search_fn="strong_wolfe",
                                tolerance_grad=1e-12, tolerance_change=1e-14)

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = torch.log1p(fitted() ** 2).sum()
            loss.backward()
            return loss

        opt.step(closure)
        out = np.full(len(ok), HELDOUT_CAP)
        with torch.no_grad():
            out[ok] = np.minimum(scored().numpy(), HELDOUT_CAP)
        results.append(out)
    return results[0], results[1]


def room(paths: tuple[Path, Path, Path], work: Path) -> dict:
    model, images, database = paths
    rec = pycolmap.Reconstruction(model)
    ws = build_workspace(rec, images, database, work / "ws", RefineConfig().holdout)
    figures = {k: float(v.mean()) for k, v in heldout_distances(
        {"input": ws.rec, "readjusted": readjusted(ws.rec, ws.database, ws.images, work / "readjusted")},
        ws.heldout).items()}
    poses, cameras = fitted_to(ws.rec, ws.heldout, ws.heldout)
    figures["fitted"], figures["fitted_cameras"] = float(poses.mean()), float(cameras.mean())
    poses, cameras = fitted_to(ws.rec, training_pairs(ws), ws.heldout)
    figures["fitted_others"], figures["fitted_others_cameras"] = float(poses.mean()), float(cameras.mean())
    # the same re-adjustment with the held-out pairs: what the difference above owes to not seeing them
    everything = with_user_heldout_pairs(ws, work / "all.db")
    figures["readjusted_all"] = float(heldout_distances(
        {"r": readjusted(ws.rec, everything, ws.images, work / "readjusted_all")}, ws.heldout)["r"].mean())
    figures["pairs"], figures["matches"] = len(ws.heldout), sum(len(p.uv1) for p in ws.heldout)
    return figures


@click.command()
@click.option("--captures", default="tank,mouse,tank-one,mouse-one", show_default=True)
@click.option("--out", "out_root", type=click.Path(path_type=Path), default=None,
              help="Where the one-camera captures are derived (kept) and room.json goes; default: a temporary folder.")
@click.option("--quick", is_flag=True, help="The bundled scene only: the table's code, in seconds.")
def main(captures: str, out_root: Path | None, quick: bool) -> None:
    if not quick and not REAL.is_dir():
        raise SystemExit(f"no real captures at {REAL}")
    names = ["bundled"] if quick else captures.split(",")
    with tempfile.TemporaryDirectory(prefix="colporf-room-") as tmp:
        root = out_root or Path(tmp)
        rows = {}
        for name in names:
            print(f"== {name}", flush=True)
            paths = BUNDLED_PROJECT if name == "bundled" else project(name, root)
            rows[name] = room(paths, Path(tempfile.mkdtemp(dir=tmp)))
            print(rows[name], flush=True)
        if out_root:
            (out_root / "room.json").write_text(json.dumps(rows, indent=1))
    print("\n| capture | pairs | matches | input px | re-adjusted without them | the same with them |"
          " poses fitted to them | + focal, principal point | poses fitted to the other pairs | + focal, principal point |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        rel = {k: f"{r[k]:.4f} ({100 * (r[k] / r['input'] - 1):+.2f} %)" for k in COLUMNS}
        print(f"| {name} | {r['pairs']} | {r['matches']} | {r['input']:.4f} | "
              + " | ".join(rel[k] for k in COLUMNS) + " |")


if __name__ == "__main__":
    main()
