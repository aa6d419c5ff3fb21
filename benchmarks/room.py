#!/usr/bin/env python
"""How far below the input the held-out pairs' figure can go on a capture at all (issue 18's bar:
most captures at least 2 % below the input).

    python benchmarks/room.py                        # tank, mouse, tank-one, mouse-one
    python benchmarks/room.py --captures mouse
    python benchmarks/room.py --quick                # the bundled scene (the suite runs it)

On colporf's own held-out pairs (the split `colporf refine` makes, ``RefineConfig.holdout``), the
mean capped Sampson distance (px, :func:`colporf.evidence.heldout_distances`) of the matches under:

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
- **poses, focal, principal point fitted to them**: the same with each camera's focal length and
  principal point fitted too (on the normalised coordinates; the input's distortion stays): the
  room for a refinement that also corrects the pinhole part of the cameras.

The table prints each figure and its difference from the input in %. Captures as in benchmarks/real.py
(``tank-one``, ``mouse-one``: the photos on one camera, built by COLMAP's incremental mapper).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import click
import numpy as np
import torch

import colporf  # noqa: F401  (system zlib before pycolmap)
import pycolmap
from colporf.cameras import checked_unprojection
from colporf.config import RefineConfig
from colporf.evidence import HELDOUT_CAP, heldout_distances
from colporf.geometry import sampson_sq, skew, so3_exp
from colporf.workspace import HeldOutPair, build_workspace, with_user_heldout_pairs
from colporf.writer import triangulate
from real import BUNDLED, REAL, project

BUNDLED_PROJECT = BUNDLED / "sparse" / "0", BUNDLED / "images", BUNDLED / "database.db"


def readjusted(ws_rec: pycolmap.Reconstruction, database: Path, images: Path, work: Path,
               rounds: int = 2) -> pycolmap.Reconstruction:
    """``ws_rec`` re-triangulated from ``database``'s matches and bundle-adjusted with COLMAP's
    defaults, ``rounds`` times (the workspace's names and images)."""
    rec = ws_rec
    for k in range(rounds):
        rec = triangulate(rec, database, images, work / f"round{k}", work / "colmap.log")
        pycolmap.bundle_adjustment(rec, pycolmap.BundleAdjustmentOptions())
    return rec


def fitted_to(rec: pycolmap.Reconstruction, heldout: list[HeldOutPair], cameras: bool = False,
              iters: int = 300) -> np.ndarray:
    """The held-out matches' capped Sampson distances (px) after fitting every image's pose to those
    matches, one array in :func:`heldout_distances`' order; ``rec``'s cameras stay, or (``cameras``)
    each camera's focal length and principal point are fitted too, as x (1 + s) + d on the
    normalised coordinates x (exact for the pinhole part; the distortion stays ``rec``'s)."""
    ids = sorted({i for p in heldout for i in (p.image_id1, p.image_id2)})
    index = {image_id: k for k, image_id in enumerate(ids)}
    R0 = torch.tensor(np.stack([rec.images[i].cam_from_world().rotation.matrix() for i in ids]))
    t0 = torch.tensor(np.stack([rec.images[i].cam_from_world().translation for i in ids]))
    cam_index = {c: k for k, c in enumerate(sorted({rec.images[i].camera_id for i in ids}))}
    x1, x2, ok, pair, focal = [], [], [], [], []
    for k, p in enumerate(heldout):
        cam1, cam2 = (rec.cameras[rec.images[i].camera_id] for i in (p.image_id1, p.image_id2))
        (u1, ok1), (u2, ok2) = checked_unprojection(cam1, p.uv1), checked_unprojection(cam2, p.uv2)
        x1.append(u1), x2.append(u2), ok.append(ok1 & ok2)
        pair.append(np.full(len(u1), k)), focal.append(np.full(len(u1), 0.5 * (cam1.mean_focal_length() +
                                                                                 cam2.mean_focal_length())))
    ok = np.concatenate(ok)
    x1, x2 = (torch.tensor(np.concatenate(x)[ok]) for x in (x1, x2))
    pair, focal = (torch.tensor(np.concatenate(x)[ok]) for x in (pair, focal))
    a = torch.tensor([index[p.image_id1] for p in heldout])
    b = torch.tensor([index[p.image_id2] for p in heldout])
    ca, cb = (torch.tensor([cam_index[rec.images[i].camera_id] for i in ids])[k][pair] for k in (a, b))
    intr = torch.zeros(len(cam_index), 3, dtype=torch.float64, requires_grad=True)  # s, d per camera
    w = torch.zeros(len(ids), 3, dtype=torch.float64, requires_grad=True)
    dt = torch.zeros(len(ids), 3, dtype=torch.float64, requires_grad=True)
    free = torch.ones(len(ids), 1, dtype=torch.float64)
    free[0] = 0.0  # the gauge: the first image stays (the scale is free: unit baselines)

    def distances() -> torch.Tensor:
        R = so3_exp(w * free) @ R0
        t = t0 + dt * free
        rel = R[b] @ R[a].transpose(-1, -2)
        base = t[b] - (rel @ t[a][..., None])[..., 0]
        E = skew(base / base.norm(dim=-1, keepdim=True)) @ rel
        y1, y2 = ((x * (1 + intr[c, :1]) + intr[c, 1:])[:, None] for x, c in ((x1, ca), (x2, cb)))
        return sampson_sq(y1, y2, E[pair])[:, 0].clamp_min(1e-30).sqrt() * focal

    opt = torch.optim.LBFGS([w, dt, intr] if cameras else [w, dt], max_iter=iters, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-12, tolerance_change=1e-14)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = torch.log1p(distances() ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    out = np.full(len(ok), HELDOUT_CAP)
    with torch.no_grad():
        out[ok] = np.minimum(distances().numpy(), HELDOUT_CAP)
    return out


def room(paths: tuple[Path, Path, Path], work: Path) -> dict:
    model, images, database = paths
    rec = pycolmap.Reconstruction(model)
    ws = build_workspace(rec, images, database, work / "ws", RefineConfig().holdout)
    figures = {k: float(v.mean()) for k, v in heldout_distances(
        {"input": ws.rec, "readjusted": readjusted(ws.rec, ws.database, ws.images, work / "readjusted")},
        ws.heldout).items()}
    figures["fitted"] = float(fitted_to(ws.rec, ws.heldout).mean())
    figures["fitted_cameras"] = float(fitted_to(ws.rec, ws.heldout, cameras=True).mean())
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
          " poses fitted to them | poses, focal, principal point fitted to them |")
    print("|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        rel = {k: f"{r[k]:.4f} ({100 * (r[k] / r['input'] - 1):+.2f} %)"
               for k in ("readjusted", "readjusted_all", "fitted", "fitted_cameras")}
        print(f"| {name} | {r['pairs']} | {r['matches']} | {r['input']:.4f} | {rel['readjusted']} |"
              f" {rel['readjusted_all']} | {rel['fitted']} | {rel['fitted_cameras']} |")


if __name__ == "__main__":
    main()
