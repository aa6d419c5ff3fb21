"""The ground-truth-free check of every stage: the user's own verified matches, triangulated with a
stage's poses and cameras.

A stage is kept only if, on these same correspondences, its mean reprojection error is not
higher and no fewer observations survive COLMAP's triangulation (with its usual 4 px
filter) than with the cameras the stage started from. Neither stage is fitted to these
matches directly: the feature stage uses its own denser SIFT, the joint stage renders pixels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import pycolmap

from .workspace import Workspace
from .writer import triangulate


@dataclass(frozen=True)
class Evidence:
    mean_reprojection_error_px: float
    observations: int
    points: int

    def not_worse_than(self, other: "Evidence") -> bool:
        return (self.mean_reprojection_error_px <= other.mean_reprojection_error_px
                and self.observations >= other.observations)

    def to_dict(self) -> dict:
        return asdict(self)


def evidence(rec: pycolmap.Reconstruction, ws: Workspace, log: Path) -> Evidence:
    """Triangulate the user's verified matches with ``rec``'s poses and cameras (workspace names)."""
    tri = triangulate(rec, ws.database, ws.images, ws.root / "evidence", log)
    return Evidence(float(tri.compute_mean_reprojection_error()), int(tri.compute_num_observations()),
                    int(tri.num_points3D()))
