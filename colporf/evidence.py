"""The ground-truth-free check of every stage: the user's own verified matches, triangulated with a
stage's poses and cameras.

A stage is kept only if, on these same correspondences, its mean reprojection error is not
higher and no fewer observations survive COLMAP's triangulation (with its usual 4 px
filter) than with the cameras the stage started from, up to ``OBSERVATION_NOISE``: the
triangulator moves a handful of observations across its filter whatever the cameras (DTU
scan65: a feature stage that took the rotation error from 0.70 to 0.19 deg and the mean error
from 0.579 to 0.574 px kept 24254 of 24259 observations, -0.02 %). Neither stage is fitted to
these matches directly: the feature stage uses its own denser SIFT, the joint stage renders
pixels (the input was fitted to them by the user's SfM, which favours it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import pycolmap

from .workspace import Workspace
from .writer import triangulate

OBSERVATION_NOISE = 0.001  # relative loss of observations below which two camera sets count as equal


@dataclass(frozen=True)
class Evidence:
    mean_reprojection_error_px: float
    observations: int
    points: int

    def not_worse_than(self, other: "Evidence") -> bool:
        return (self.mean_reprojection_error_px <= other.mean_reprojection_error_px
                and self.observations >= (1 - OBSERVATION_NOISE) * other.observations)

    def to_dict(self) -> dict:
        return asdict(self)


def evidence(rec: pycolmap.Reconstruction, ws: Workspace, log: Path) -> Evidence:
    """Triangulate the user's verified matches with ``rec``'s poses and cameras (workspace names)."""
    tri = triangulate(rec, ws.database, ws.images, ws.root / "evidence", log)
    return Evidence(float(tri.compute_mean_reprojection_error()), int(tri.compute_num_observations()),
                    int(tri.num_points3D()))
