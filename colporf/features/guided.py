"""Guided matching: a verified pair's denser SIFT matched only near its epipolar lines.

COLMAP's matcher compares every keypoint of one image with every keypoint of the other (at 12k
features an 18-GFLOP product per pair; DTU scan65 at 1600x1200, 697 pairs: 213 s of a 450-s
refine). The pairs colporf matches are pairs the user's COLMAP verified, and the user's database
holds each one's fundamental matrix, fitted to its own inlier matches; the denser matches that
survive verification lie within its threshold (4 px) of a fundamental matrix like it. So a
keypoint of the first image is compared only with the keypoints of the second within a band
around its epipolar line (``FeatureConfig.guided_band_px``, widened where the pair's own inliers
lie further from their lines).

The search stays dense linear algebra: every epipolar line of the second image passes through its
epipole, so the lines and the second image's keypoints are sorted by their angle in that pencil,
and a block of consecutive lines meets one arc of keypoints (the block's span, widened by the
band) in one matrix product; the few keypoints close to the epipole, near every line, join every
block. Within the band the rules are COLMAP's (``SiftMatchingOptions``): angular descriptor
distance, maximum distance, ratio test, cross check. A pair without a fundamental matrix, or
whose own inliers lie too far from its lines, is left to COLMAP's matcher. Either way COLMAP's
geometric verification follows, as for any match.

Opt-in (``features.guided``): on DTU scan65 it matched in half the time at 1600x1200 with as
good poses, but at 800x600 its tracks gave worse ones (0.168 against 0.129 deg), though the
held-out pairs scored both alike (docs/measurements.md, "Guided matching").
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch
from tqdm import tqdm

from .. import ColporfError, logger
from ..colmap.workspace import Workspace
from ..colmap.writer import native_stderr_to
from ..config import FeatureConfig
from ..profiling import step
from .tasks import matching_options

WITH_F = {pycolmap.TwoViewGeometryConfiguration.CALIBRATED, pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED}
MAX_BAND_PX = 32.0  # a pair whose own inliers need a wider band is matched whole (COLMAP's matcher)
NEAR_BANDS = 8.0  # second-image keypoints within this many bands of the epipole are candidates of every line
DESCRIPTOR_NORM = 512.0**2  # COLMAP's uint8 SIFT descriptors have an L2 norm of ~512
BLOCK = 512  # first-image keypoints per matrix product


@dataclass
class Guide:
    """What guides one pair: its fundamental matrix (second image's line of a first-image point
    ``x1``: ``F @ [x1, 1]``) and the band (px) around those lines."""
    F: np.ndarray
    band_px: float


def guide(geometry: pycolmap.TwoViewGeometry, x1: np.ndarray, x2: np.ndarray, band_px: float) -> Guide | None:
    """The guide of a pair from its verified ``geometry`` and its inlier matches' keypoints
    ``x1``, ``x2`` (N x 2): None where there is no usable fundamental matrix, or its inliers lie
    so far from their lines that the band would exceed ``MAX_BAND_PX``."""
    if geometry.config not in WITH_F or geometry.F is None or len(x1) < 8:
        return None
    F = np.asarray(geometry.F, np.float64)
    if not np.isfinite(F).all() or not np.abs(F).max() > 0:
        return None
    spread = float(np.quantile(line_distances(F, x1, x2), 0.95))
    band = max(band_px, 2.0 * spread)
    return Guide(F, band) if band <= MAX_BAND_PX else None


def epipolar_lines(F: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """The second image's epipolar line (a, b, c) of each ``x1``, scaled so that a^2 + b^2 = 1:
    ``lines @ [x2, 1]`` is then a signed distance in px."""
    lines = np.c_[x1, np.ones(len(x1))] @ F.T
    return lines / np.hypot(lines[:, 0], lines[:, 1])[:, None]


def line_distances(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Distance (px) of each ``x2`` from the epipolar line of its ``x1``."""
    return np.abs(np.einsum("ij,ij->i", epipolar_lines(F, x1), np.c_[x2, np.ones(len(x2))]))


def _pencil(F: np.ndarray, lines: np.ndarray, kp2: np.ndarray,
            band_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Where the epipolar ``lines`` of the first image's keypoints and each second-image keypoint sit in the
    pencil of lines through the second image's epipole: the line's angle (mod pi) and the angle of
    the line through the epipole and the keypoint, the keypoints within ``NEAR_BANDS`` bands of the
    epipole (every line passes close to them: candidates of every line), and the half-width in
    angle within which the other keypoints' band lies."""
    e = np.linalg.svd(F)[0][:, 2]  # the left null vector: every line F x1 passes through it
    if abs(e[2]) < 1e-12 * np.linalg.norm(e[:2]):  # at infinity: parallel lines; a far point does as well
        e_xy = kp2.mean(0) - 1e9 * e[:2] / np.linalg.norm(e[:2])
    else:
        e_xy = e[:2] / e[2]
    phi1 = np.mod(np.arctan2(lines[:, 0], -lines[:, 1]), math.pi)  # the direction (-b, a) of each line
    v = kp2 - e_xy
    r = np.hypot(v[:, 0], v[:, 1])
    phi2 = np.mod(np.arctan2(v[:, 1], v[:, 0]), math.pi)
    near = r < NEAR_BANDS * band_px
    r_far = r[~near].min() if (~near).any() else math.inf
    return phi1, phi2, near, math.asin(min(1.0, band_px / r_far)) + 1e-9


def _arc(t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Positions in the sorted angles ``t`` (mod pi) within [lo, hi], which may wrap past 0 or pi."""
    if hi - lo >= math.pi:
        return np.arange(len(t))

    def span(a: float, b: float) -> np.ndarray:
        return np.arange(np.searchsorted(t, a, side="left"), np.searchsorted(t, b, side="right"))
    if lo < 0:
        return np.r_[span(0.0, hi), span(lo + math.pi, math.pi)]
    if hi > math.pi:
        return np.r_[span(lo, math.pi), span(0.0, hi - math.pi)]
    return span(lo, hi)


def band_matches(kp1: np.ndarray, kp2: np.ndarray, desc1: np.ndarray, desc2: np.ndarray, g: Guide,
                 max_ratio: float = 0.8, max_distance: float = 0.7) -> np.ndarray:
    """Matches (M x 2 indices) of the keypoints ``kp1``, ``kp2`` (N x 2 px) with uint8 SIFT
    descriptors ``desc1``, ``desc2``: mutual nearest neighbours by angular descriptor distance
    among the pairs whose second keypoint lies within ``g.band_px`` of the first's epipolar line,
    each passing the ratio test among those candidates and ``max_distance`` (COLMAP's rules)."""
    n1, n2 = len(kp1), len(kp2)
    if n1 == 0 or n2 == 0:
        return np.zeros((0, 2), np.uint32)
    lines = epipolar_lines(g.F, kp1)
    phi1, phi2, near, half = _pencil(g.F, lines, kp2, g.band_px)
    order1 = np.argsort(phi1, kind="stable")
    far = np.nonzero(~near)[0]
    far = far[np.argsort(phi2[far], kind="stable")]
    t1, t2, always = phi1[order1], phi2[far], np.nonzero(near)[0]
    L, X2 = torch.from_numpy(lines[order1]), torch.from_numpy(np.c_[kp2, np.ones(n2)])
    D1 = torch.from_numpy(desc1[order1].astype(np.float32))
    D2 = torch.from_numpy(desc2.astype(np.float32))
    none = torch.tensor(-2.0)  # below any cosine: "no candidate"
    best1, arg1, second1 = torch.full((n1,), -2.0), torch.zeros(n1, dtype=torch.long), torch.full((n1,), -2.0)
    best2, arg2, second2 = torch.full((n2,), -2.0), torch.zeros(n2, dtype=torch.long), torch.full((n2,), -2.0)
    for lo in range(0, n1, BLOCK):
        hi = min(lo + BLOCK, n1)
        cand = torch.from_numpy(np.r_[far[_arc(t2, t1[lo] - half, t1[hi - 1] + half)], always])
        if len(cand) == 0:
            continue
        near_line = (L[lo:hi] @ X2[cand].T).abs() < g.band_px
        sim = torch.where(near_line, (D1[lo:hi] @ D2[cand].T) / DESCRIPTOR_NORM, none)
        top, idx = sim.topk(min(2, len(cand)), dim=1)
        best1[lo:hi], arg1[lo:hi] = top[:, 0], cand[idx[:, 0]]
        if top.shape[1] > 1:
            second1[lo:hi] = top[:, 1]
        # the second image's view: this block's best two per keypoint merged with the running ones
        top, idx = sim.topk(min(2, hi - lo), dim=0)
        both = torch.cat([best2[cand, None], second2[cand, None], top.T], dim=1)
        both_arg = torch.cat([arg2[cand, None], arg2[cand, None], idx.T + lo], dim=1)  # a second's own is not needed
        merged, pick = both.topk(2, dim=1)
        best2[cand], second2[cand] = merged[:, 0], merged[:, 1]
        arg2[cand] = both_arg.gather(1, pick[:, :1])[:, 0]

    def passes(best: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        d_best = torch.arccos(best.clamp(-1.0, 1.0))
        d_second = torch.where(second > -1.5, torch.arccos(second.clamp(-1.0, 1.0)), torch.tensor(math.pi))
        return (best > -1.5) & (d_best <= max_distance) & (d_best < max_ratio * d_second)

    ok1, ok2 = passes(best1, second1), passes(best2, second2)
    i = torch.nonzero(ok1)[:, 0]
    j = arg1[i]
    mutual = ok2[j] & (arg2[j] == i)
    i, j = i[mutual].numpy(), j[mutual].numpy()
    return np.stack([order1[i], j], axis=1).astype(np.uint32)


def workspace_guides(ws: Workspace, band_px: float) -> dict[tuple[int, int], Guide]:
    """The guide of each of the workspace's pairs, fitted and held out, that has one (the user's
    verified geometries and inlier keypoints: nothing colporf fitted)."""
    out = {(p.image_id1, p.image_id2): guide(p.geometry, p.uv1, p.uv2, band_px)
           for p in ws.heldout if p.geometry is not None}
    db = pycolmap.Database.open(str(ws.database))
    try:
        keypoints = {i: db.read_keypoints(i)[:, :2].astype(np.float64) for i in ws.names if db.exists_keypoints(i)}
        for a, b in ws.pairs:
            geometry = db.read_two_view_geometry(a, b)
            inl = np.asarray(geometry.inlier_matches).reshape(-1, 2)
            out[(a, b)] = guide(geometry, keypoints[a][inl[:, 0]], keypoints[b][inl[:, 1]], band_px)
    finally:
        db.close()
    return {p: g for p, g in out.items() if g is not None}


class DescriptorCache:
    """The keypoints and descriptors of a database's images, the most recent ``size`` kept (pairs
    come sorted by image, so most reads are of an image just used)."""

    def __init__(self, db: pycolmap.Database, size: int = 64):
        self.db, self.size, self.items = db, size, OrderedDict()

    def __getitem__(self, image_id: int) -> tuple[np.ndarray, np.ndarray]:
        if image_id in self.items:
            self.items.move_to_end(image_id)
        else:
            kp = self.db.read_keypoints(image_id)[:, :2].astype(np.float64)
            self.items[image_id] = (kp, np.asarray(self.db.read_descriptors(image_id).data))
            if len(self.items) > self.size:
                self.items.popitem(last=False)
        return self.items[image_id]


@step("guided matching and verification")
def guided_match(database: Path, pairs: list[tuple[int, int]], guides: dict[tuple[int, int], Guide],
                 names: dict[int, str], conf: FeatureConfig, pairs_file: Path, log: Path, show_progress: bool,
                 desc: str = "guided matching") -> list[tuple[int, int]]:
    """Match the ``pairs`` that have a guide in ``database`` (its keypoints and descriptors) near
    their epipolar lines, then verify them with COLMAP (in chunks of ``conf.chunk_pairs``, each
    written whole); the pairs left for COLMAP's own matcher (those without a guide)."""
    left = [p for p in pairs if p not in guides]
    todo = [p for p in pairs if p in guides]
    _, verify = matching_options(conf)  # the verification COLMAP's matcher runs
    rules = pycolmap.FeatureMatchingOptions().sift  # COLMAP's defaults, as its matcher uses them
    found = 0
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, conf.threads))
    try:
        for k in tqdm(range(0, len(todo), conf.chunk_pairs), desc=desc, unit="chunk", disable=not show_progress,
                      dynamic_ncols=True):
            chunk = todo[k:k + conf.chunk_pairs]
            db = pycolmap.Database.open(str(database))
            try:
                cache = DescriptorCache(db)
                for a, b in chunk:
                    (kp1, d1), (kp2, d2) = cache[a], cache[b]
                    m = band_matches(kp1, kp2, d1, d2, guides[(a, b)], rules.max_ratio, rules.max_distance)
                    db.write_matches(a, b, m)
                    found += len(m)
            finally:
                db.close()
            pairs_file.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in chunk))
            with native_stderr_to(log):
                pycolmap.verify_matches(database, pairs_file, verify)
    except Exception as e:
        raise ColporfError(f"guided feature matching failed: {e} (see {log.name})") from None
    finally:
        torch.set_num_threads(torch_threads)
    logger.info("guided matching: %d of %d pairs, %d matches before verification; %d pairs left to COLMAP's"
                " matcher", len(todo), len(pairs), found, len(left))
    return left
