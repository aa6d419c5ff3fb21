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

That check cannot tell the feature stage from the joint stage (both are near the same optimum
and both saw these matches, one through its BA tracks, the other through the epipolar term), so
the choice between them is made on pairs that no stage saw (``Workspace.heldout``): the Sampson
distances of their matches under each stage's poses and cameras (:func:`heldout_distances`),
compared match by match (:func:`significantly_lower`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch

from .cameras import checked_unprojection
from .geometry import sampson_sq, skew
from .workspace import HeldOutPair, Workspace
from .writer import triangulate

HELDOUT_CAP = 4.0  # px: Sampson distances are capped here (COLMAP's RANSAC threshold), so the few
# wrong matches a verified pair still holds weigh the same under every candidate
HELDOUT_Z = 2.0  # standard errors of the paired difference that make held-out distances significantly lower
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


def _sampson_px(rec: pycolmap.Reconstruction, pair: HeldOutPair) -> tuple[np.ndarray, np.ndarray]:
    """Sampson distances (px, mean focal length of the two cameras) of one pair's matches, and
    which matches both camera models unproject."""
    im1, im2 = rec.images[pair.image_id1], rec.images[pair.image_id2]
    cam1, cam2 = rec.cameras[im1.camera_id], rec.cameras[im2.camera_id]
    x1, ok1 = checked_unprojection(cam1, pair.uv1)
    x2, ok2 = checked_unprojection(cam2, pair.uv2)
    rel = im2.cam_from_world() * im1.cam_from_world().inverse()
    t = torch.as_tensor(rel.translation, dtype=torch.float64)
    E = skew(t / t.norm().clamp_min(1e-300)) @ torch.as_tensor(rel.rotation.matrix())  # unit baseline: any model scale
    err_sq = sampson_sq(torch.as_tensor(x1), torch.as_tensor(x2), E)  # normalised coordinates: F = E
    focal = 0.5 * (cam1.mean_focal_length() + cam2.mean_focal_length())
    return err_sq.sqrt().numpy() * focal, ok1 & ok2


def heldout_distances(recs: dict[str, pycolmap.Reconstruction],
                      heldout: list[HeldOutPair]) -> dict[str, np.ndarray]:
    """Capped Sampson distances (px) of the held-out matches under each model in ``recs``, on the
    matches that every model unprojects (all candidates are scored on the same matches, in the
    same order, so they can be compared match by match)."""
    per_model: dict[str, list[np.ndarray]] = {k: [] for k in recs}
    for pair in heldout:
        dists = {k: _sampson_px(rec, pair) for k, rec in recs.items()}
        ok = np.logical_and.reduce([v[1] for v in dists.values()])
        for k, (d, _) in dists.items():
            per_model[k].append(np.minimum(d[ok], HELDOUT_CAP))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in per_model.items()}


def significantly_lower(new: np.ndarray, old: np.ndarray, z: float = HELDOUT_Z) -> bool:
    """Whether distances ``new`` are lower than ``old`` (paired, the same matches) by more than
    ``z`` standard errors of the mean difference (a tie is not a difference)."""
    diff = new - old
    if len(diff) < 2:
        return False
    return bool(diff.mean() < -z * diff.std(ddof=1) / np.sqrt(len(diff)))
