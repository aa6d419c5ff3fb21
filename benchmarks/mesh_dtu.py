#!/usr/bin/env python
"""Mesh silhouettes against the DTU scan65 object masks (issue 9): IoU per view.

    python benchmarks/mesh_dtu.py RUN_DIR [--resolution 256] [--masks DIR]

RUN_DIR is the output of a ``colporf refine`` of scan65 (e.g. a run of benchmarks/curves.py or
benchmarks/dtu.py). ``colporf mesh`` is run on it (unless RUN_DIR/mesh.ply exists), the mesh is
rasterised into every view with the refined cameras (the mesh is in their frame, so no alignment
to the calibration is involved), and the covered pixels are compared with the dataset's masks
(grey, threshold 128). The mesh is everything the field holds inside the unit sphere, the table
included where the sphere reaches it: the IoU measures the object and what is around it.
"""

from __future__ import annotations

from pathlib import Path

import colporf  # noqa: F401  first: it loads the system zlib before pycolmap (see colporf/__init__.py)
import click
import cv2
import numpy as np
import open3d as o3d
import pycolmap

from colporf.porf.mesh import MESH_FILE, project, rasterise, write_mesh
from scenes import DTU

MASKS = DTU / "mask"


@click.command()
@click.argument("run_dir", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("--resolution", type=int, default=256, show_default=True)
@click.option("--masks", type=click.Path(path_type=Path, exists=True, file_okay=False), default=MASKS,
              help="NNN.png per view NNNNNN.* (default: scan65's; benchmarks/dtu.py --quick writes a stand-in's).")
def main(run_dir: Path, resolution: int, masks: Path) -> None:
    if not (run_dir / MESH_FILE).is_file():
        out = write_mesh(run_dir, resolution)
        click.echo(f"mesh: {out.vertices} vertices, {out.triangles} triangles in {out.seconds:.1f} s")
    mesh = o3d.io.read_triangle_mesh(str(run_dir / MESH_FILE))
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    rec = pycolmap.Reconstruction(str(run_dir))
    ious = {}
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        cam = rec.cameras[image.camera_id]
        mask = cv2.imread(str(masks / f"{int(Path(image.name).stem):03d}.png"), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            continue
        uv, z = project(image, cam, verts)
        pix, _, _ = rasterise(uv, z, faces, cam.width, cam.height)
        sil = np.zeros(cam.width * cam.height, bool)
        sil[pix] = True
        obj = (mask >= 128).ravel()
        ious[image.name] = float((sil & obj).sum() / max((sil | obj).sum(), 1))
    v = np.array(list(ious.values()))
    worst = min(ious, key=ious.get)
    click.echo(f"{len(v)} views: silhouette IoU mean {v.mean():.3f}, median {np.median(v):.3f}, min {v.min():.3f} "
               f"({worst}); views >= 0.95: {(v >= 0.95).sum()}/{len(v)}")


if __name__ == "__main__":
    main()
