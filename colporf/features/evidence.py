"""The ground-truth-free checks of every stage.

Every stage is decided on pairs that no stage saw (``Workspace.heldout``): the Sampson distances
of their verified matches under each candidate's poses and cameras (:func:`heldout_distances`),
compared match by match (:func:`significantly_lower`) or by their mean. The user's other verified
matches, triangulated with a candidate's cameras (:func:`evidence`), are only a sanity bound
(:meth:`Evidence.sane`): the input's SfM and every bundle adjustment fitted exactly those matches,
so lower-is-better on them favours whatever was fitted (real capture tank: its per-image cameras
refined apart gave 0.707 px on them against the input's 0.724, and 1.112 px against 0.914 on the
held-out pairs). Without held-out pairs (a project too small to spare any), the old rule applies:
not worse on those matches (:meth:`Evidence.not_worse_than`, up to ``OBSERVATION_NOISE``: the
triangulator moves a handful of observations across its 4 px filter whatever the cameras).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch

from ..colmap.cameras import CameraGroup, checked_unprojection
from ..colmap.workspace import HeldOutPair, Workspace, registered_ids
from ..colmap.writer import triangulate
from ..geometry import rotation_angle_deg, sampson_sq, skew
from ..profiling import step
from .sift_ba import bundle_adjust

HELDOUT_CAP = 4.0  # px: Sampson distances are capped here (COLMAP's RANSAC threshold), so the few
# wrong matches a verified pair still holds weigh the same under every candidate
HELDOUT_Z = 2.0  # standard errors of the paired difference that make held-out distances significantly lower
OBSERVATION_NOISE = 0.001  # relative loss of observations below which two camera sets count as equal
SANE_LOSS = 0.05  # a stage that loses more of the database's observations than this is refused ...
SANE_ERROR = 1.5  # ... and one whose mean reprojection error on them grows beyond this factor


@dataclass(frozen=True)
class Evidence:
    mean_reprojection_error_px: float
    observations: int
    points: int

    def not_worse_than(self, other: "Evidence") -> bool:
        return (self.mean_reprojection_error_px <= other.mean_reprojection_error_px
                and self.observations >= (1 - OBSERVATION_NOISE) * other.observations)

    def sane(self, other: "Evidence") -> bool:
        """The sanity bound when held-out pairs decide: not many observations lost, the error not
        blown up. Not lower-is-better: the input's SfM, and every bundle adjustment, fitted these
        very matches (tank's per-image cameras apart: 0.707 px against the input's 0.724 on them,
        1.112 px against 0.914 Sampson on the held-out pairs)."""
        return (self.observations >= (1 - SANE_LOSS) * other.observations
                and self.mean_reprojection_error_px <= SANE_ERROR * other.mean_reprojection_error_px)

    def to_dict(self) -> dict:
        return asdict(self)


@step("held-out evidence")
def evidence(rec: pycolmap.Reconstruction, ws: Workspace, log: Path) -> Evidence:
    """Triangulate the user's verified matches with ``rec``'s poses and cameras (workspace names)."""
    tri = triangulate(rec, ws.database, None, ws.root / "evidence", log)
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
    """Capped Sampson distances (px) of the held-out matches under each model in ``recs``, every
    match in the same order for every model (so they can be compared match by match). A match a
    model's cameras cannot unproject (a distortion that folds over there) scores the cap for that
    model: dropping it would let a camera model that cannot explain the hard matches be judged on
    the easy ones only."""
    per_model: dict[str, list[np.ndarray]] = {k: [] for k in recs}
    for pair in heldout:
        for k, rec in recs.items():
            d, ok = _sampson_px(rec, pair)
            per_model[k].append(np.where(ok, np.minimum(d, HELDOUT_CAP), HELDOUT_CAP))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in per_model.items()}


def significantly_lower(new: np.ndarray, old: np.ndarray, z: float = HELDOUT_Z) -> bool:
    """Whether distances ``new`` are lower than ``old`` (paired, the same matches) by more than
    ``z`` standard errors of the mean difference (a tie is not a difference)."""
    diff = new - old
    if len(diff) < 2:
        return False
    return bool(diff.mean() < -z * diff.std(ddof=1) / np.sqrt(len(diff)))


def point_halves(rec: pycolmap.Reconstruction, seed: int = 0) -> tuple[pycolmap.Reconstruction, ...]:
    """``rec`` twice, each with one of two random halves of its points (the same halves for the same seed)."""
    ids = np.random.default_rng(seed).permutation(sorted(rec.points3D))
    parts = []
    for drop in (ids[len(ids) // 2:], ids[: len(ids) // 2]):
        part = pycolmap.Reconstruction(rec)
        for pid in drop.tolist():
            part.delete_point3D(pid)
        parts.append(part)
    return tuple(parts)


@step("own noise")
def own_noise(rec: pycolmap.Reconstruction, groups: list[CameraGroup], threads: int, log: Path,
              seed: int = 0) -> dict:
    """How precisely ``rec``'s own tracks fix its poses and freed cameras, without ground truth: its
    points in two random halves (:func:`point_halves`), each bundle-adjusted alone as the feature
    stage would (``groups``: cameras shared and freed alike), and the mean rotation between the two.
    Each half has half the evidence, so the two differ by about twice the whole's own noise. Errors
    both halves share (a wrong camera model, a biased calibration) do not show: the figure bounds
    the error from below. On the plain scene (1700 observations) the halves land 0.3-1.4 deg apart,
    on DTU scan65 0.02-0.07 (docs/measurements.md). The freed cameras' principal points and focal
    lengths are compared the same way (mean over the freed groups; None where none is freed), the
    principal point also as the rotation it is worth at the focal length: one the tracks fix only
    loosely turns the rotations with it (tank: halves 17 px apart, 0.68 deg)."""
    a, b = (bundle_adjust(part, copy.deepcopy(groups), threads, log) for part in point_halves(rec, seed))
    ids = registered_ids(rec)
    R = [np.stack([m.images[i].cam_from_world().rotation.matrix() for i in ids]) for m in (a, b)]
    apart = float(rotation_angle_deg(*R).mean())
    freed = [(a.cameras[g.camera_ids[0]], b.cameras[g.camera_ids[0]]) for g in groups if g.free != "none"]
    pp = np.array([np.hypot(ca.principal_point_x - cb.principal_point_x, ca.principal_point_y - cb.principal_point_y)
                   for ca, cb in freed]) / 2
    f = np.array([(ca.mean_focal_length() + cb.mean_focal_length()) / 2 for ca, cb in freed])
    focal = [100 * abs(ca.mean_focal_length() / cb.mean_focal_length() - 1) / 2 for ca, cb in freed]
    return {"halves_apart_deg": apart, "noise_deg": apart / 2, "points": rec.num_points3D(), "seed": seed,
            "principal_point_noise_px": float(pp.mean()) if freed else None,
            # the rotation a principal point shift of that size is worth
            "principal_point_noise_deg": float(np.degrees(np.arctan(pp / f)).mean()) if freed else None,
            "focal_noise_pct": float(np.mean(focal)) if freed else None}
