#!/usr/bin/env python
"""An exact-ground-truth scene where sparse SIFT is the limit (issue 9): the bundled scene's
geometry plus three thin rods, with faint low-frequency texture on the objects and a plain white
background, rendered by examples/make_scene.py's ray tracer, with COLMAP SfM run on it.

    python benchmarks/plain_scene.py [OUT]      # default /tmp/colporf-plain
    python benchmarks/plain_scene.py --quick /tmp/pq   # one ray per pixel (4x faster render, noisier)
    python benchmarks/plain_scene.py --seed 2 /tmp/colporf-plain2   # another jitter of the views and texture

Seeds 0, 2 and 4 register (19, 18, 18 of 24 views on 2026-12-25); 1 and 3 stop with "SfM did not
register enough images". The seeds give weak scenes with exact poses on which a decision rule can
be judged on more than one draw of the noise (docs/measurements.md, 2026-12-25).

Writes OUT/{images, gt, sparse/0, database.db} like examples/scene.
"""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from scenes import make_scene

ms = make_scene()

RODS = [((-0.55, -0.45), 0.025, 0.9), ((0.65, 0.05), 0.02, 0.7), ((-0.1, 0.7), 0.03, 0.8)]  # xy, radius, height
_trace_objects = ms.trace
CONTRAST = 0.45


def trace(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """make_scene's objects plus the thin rods (object index 3, the cylinder's tint)."""
    t, n, idx = _trace_objects(o, d)
    for xy, r, h in RODS:
        tr, nr = ms.hit_cylinder(o, d, np.array(xy), r, h)
        closer = tr < t
        t, n, idx = np.where(closer, tr, t), np.where(closer[:, None], nr, n), np.where(closer, 3, idx)
    return t, n, idx


class FaintTexture:
    """Low-contrast, low-frequency solid texture: a few sinusoids, +-CONTRAST around a light grey."""

    def __init__(self, rng: np.random.Generator, n: int = 16, kmin: float = 4.0, kmax: float = 60.0):
        self.base = ms.SolidTexture(rng, n=n, kmin=kmin, kmax=kmax)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return 0.75 + CONTRAST * (self.base(p) - 0.5) / 0.45


def white(p: np.ndarray) -> np.ndarray:
    return np.full((len(p), 3), 1.0 / 0.9)  # make_scene scales the background by 0.9


def textures(rng: np.random.Generator) -> tuple:
    return FaintTexture(rng), white


@click.command()
@click.argument("out", type=click.Path(path_type=Path), default=Path("/tmp/colporf-plain"))
@click.option("--quick", is_flag=True, help="One ray per pixel instead of 2x2 (benchmarks/quick.py).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="The views' jitter, the texture and the SfM's seed (0: the scene every figure here used).")
def main(out: Path, quick: bool, seed: int) -> None:
    ms.trace, ms.SEED = trace, seed
    ms.W, ms.H, ms.S = 640, 480, 1 if quick else 2  # twice the bundled size: at 320 x 240 SfM cannot register it
    ms.FX = ms.FY = 600.0
    ms.CX, ms.CY = ms.W / 2 + 3.0, ms.H / 2 - 2.0
    ms.K = np.array([[ms.FX, 0, ms.CX], [0, ms.FY, ms.CY], [0, 0, 1.0]])
    # one ray per pixel renders aliased edges: SfM registered 16 of the 24 quick views on 2026-12-19
    ms.main(out, textures, min_registered=0.5 if quick else 0.75)


if __name__ == "__main__":
    main()
