"""Keypoint adjustment: sub-pixel tracks before the bundle adjustment.

A bundle adjustment is only as good as its measurements, and SIFT keypoints carry 0.3-1 px of
noise. Pixel-Perfect SfM (Lindenberger et al., ICCV 2021) moves all keypoints of a track jointly
so that a dense feature agrees across it, before the BA. This is that idea, written for our CPU
budget on torch:

- **tracks** are the connected components of the verified-match graph, split greedily (strongest
  pairs first) where one image would appear twice;
- each track's best-connected keypoint is its **reference** and stays fixed (the gauge: a track
  that slides as a whole agrees with itself just as well); every other keypoint moves, at most
  ``max_offset`` px, to where its window matches the reference's. The window is sampled in the
  reference's frame, mapped by the two SIFT frames (rotation and scale between the views) and an
  affine correction fitted with the offset (the rest of the warp; exact ground truth: 0.12 ->
  0.055 px). With the reference fixed, each keypoint is its own 6-parameter problem, so all
  keypoints of a sub-problem are solved at once by a batched Levenberg-Marquardt on a Cauchy loss,
  with analytic Jacobians and bicubic sampling (a smooth cost below a pixel);
- descriptors are weight-free: ``ncc``, a ``patch`` x ``patch`` window of intensities normalised
  to zero mean and unit norm (gain and offset between photos do not matter), or ``orientations``,
  soft-binned gradient orientations pooled on a 3x3 grid (dense-SIFT-like; measured worse and
  slower on every benchmark scene, see the README);
- a keypoint whose window has no texture (intensity spread below ``min_contrast``), that does not
  converge, or that ends on the bound stays where it was: nothing moves without evidence.

Memory: a grey copy of the images colporf already holds (<= 1600 px), and a uint8 window (29 x 29 px
by default) around each keypoint of the sub-problem being solved; no dense feature map is kept.
"""

from __future__ import annotations

import copy
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch
import torch.nn.functional as F
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .. import logger
from ..cluster import HERE, Pool
from ..colmap.colmap_io import ImageStore, Matches
from ..config import KeypointConfig
from ..profiling import step

ORIENTATIONS = 8  # gradient orientation bins of the ``orientations`` descriptor
GRID_STEP = 2.0  # px between the 3x3 sampling points of the ``orientations`` descriptor
POOL_SIGMA = 1.0  # px: Gaussian pooling of the orientation maps
MAX_WARP = 1.5  # bound on the scale ratio between a keypoint's SIFT frame and its reference's
MAX_AFFINE = 0.3  # bound on each entry of a window's affine correction
STEP_TOL = 1e-3  # a node whose accepted step moves no parameter more than this (px, affine entry) is done


@dataclass
class Tracks:
    """Keypoints in tracks (nodes sorted by track), each track's fixed reference."""

    image: np.ndarray  # [K] index of the node's image in ``Matches``' image order
    keypoint: np.ndarray  # [K] keypoint index in its image
    track: np.ndarray  # [K] track id, non-decreasing
    reference: np.ndarray  # [K] node index of the track's reference

    @property
    def num_tracks(self) -> int:
        return int(self.track.max()) + 1 if len(self.track) else 0


def _flat(per_image: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-image arrays concatenated, and where each image's rows start (node ``(k, j)`` is row
    ``base[k] + j``)."""
    base = np.concatenate([[0], np.cumsum([len(a) for a in per_image])[:-1]]).astype(np.int64)
    return np.concatenate(per_image), base


def _greedy_split(nodes: np.ndarray, image: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Track labels of ``nodes`` (a component where an image appears twice) from its ``edges``,
    taken in order: two partial tracks are joined only if they share no image (union-find)."""
    local = {n: k for k, n in enumerate(nodes.tolist())}
    parent = list(range(len(nodes)))
    members = [{int(image[n])} for n in nodes]

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for a, b in edges.tolist():
        ra, rb = root(local[a]), root(local[b])
        if ra == rb or not members[ra].isdisjoint(members[rb]):
            continue
        if len(members[ra]) < len(members[rb]):
            ra, rb = rb, ra
        parent[rb] = ra
        members[ra] |= members[rb]
        members[rb] = set()
    return np.array([root(k) for k in range(len(nodes))])


def build_tracks(matches: Matches, image_ids: list[int]) -> tuple[Tracks, np.ndarray]:
    """Tracks of the verified matches, and their edges ([E x 2] node indices, both in one track)."""
    pos = {i: k for k, i in enumerate(image_ids)}
    _, base = _flat([matches.keypoints.get(i, np.zeros((0, 2))) for i in image_ids])
    keys, strength = [], []
    for (a, b), idx in zip(matches.pairs, matches.index):
        keys.append(np.stack([base[pos[a]] + idx[:, 0], base[pos[b]] + idx[:, 1]], 1))
        strength.append(np.full(len(idx), len(idx)))
    if not keys:
        empty = np.zeros(0, np.int64)
        return Tracks(empty, empty, empty, empty), np.zeros((0, 2), np.int64)
    order = np.argsort(-np.concatenate(strength), kind="stable")  # strongest pairs first
    unique, edges = np.unique(np.concatenate(keys)[order], return_inverse=True)
    edges = edges.reshape(-1, 2)
    image = np.searchsorted(base, unique, side="right") - 1
    keypoint = unique - base[image]
    n = len(unique)
    adjacency = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, label = connected_components(adjacency, directed=False)
    # components where an image appears twice: split them on their own edges
    per_image = label.astype(np.int64) * len(image_ids) + image
    _, first, seen = np.unique(per_image, return_index=True, return_counts=True)
    bad = np.zeros(label.max() + 1, bool)
    bad[label[first[seen > 1]]] = True
    if bad.any():
        label = label.astype(np.int64)
        nxt = label.max() + 1
        bad_edges = edges[bad[label[edges[:, 0]]]]
        comp_of_edge = label[bad_edges[:, 0]]
        edge_order = np.argsort(comp_of_edge, kind="stable")
        bad_edges, comp_of_edge = bad_edges[edge_order], comp_of_edge[edge_order]
        cuts = np.flatnonzero(np.diff(comp_of_edge)) + 1
        for part in np.split(bad_edges, cuts):
            comp_nodes = np.unique(part)
            sub = _greedy_split(comp_nodes, image, part)
            _, sub = np.unique(sub, return_inverse=True)
            label[comp_nodes] = nxt + sub
            nxt += sub.max() + 1
    edges = edges[label[edges[:, 0]] == label[edges[:, 1]]]
    degree = np.bincount(edges.ravel(), minlength=n)
    keep = degree > 0  # a node cut off by the split is in no track
    node_order = np.lexsort((-degree, label))
    node_order = node_order[keep[node_order]]
    new_index = np.full(n, -1)
    new_index[node_order] = np.arange(len(node_order))
    _, track = np.unique(label[node_order], return_inverse=True)
    first_of_track = np.concatenate([[0], np.flatnonzero(np.diff(track)) + 1])
    reference = first_of_track[track]  # sorted by degree within a track: the first is the best connected
    tracks = Tracks(image[node_order], keypoint[node_order], track, reference)
    return tracks, new_index[edges]


def read_shapes(database: Path, image_ids: list[int]) -> dict[int, np.ndarray]:
    """Each keypoint's local frame [K x 2 x 2] (COLMAP's affine shape: columns scale the x and y axes
    of the feature), from a workspace database; identity where the database stores positions only."""
    db = pycolmap.Database.open(str(database))
    try:
        raw = {i: db.read_keypoints(i).astype(np.float64) for i in image_ids if db.exists_keypoints(i)}
    finally:
        db.close()
    shapes = {}
    for i, kp in raw.items():
        if kp.shape[1] >= 6:
            shapes[i] = kp[:, 2:6].reshape(-1, 2, 2)
        elif kp.shape[1] == 4:  # scale, orientation
            c, s = np.cos(kp[:, 3]) * kp[:, 2], np.sin(kp[:, 3]) * kp[:, 2]
            shapes[i] = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
        else:
            shapes[i] = np.broadcast_to(np.eye(2), (len(kp), 2, 2)).copy()
    return shapes


def relative_warps(tracks: Tracks, shapes: list[np.ndarray], scale: np.ndarray) -> np.ndarray:
    """[K x 2 x 2]: maps the reference's window offsets (stored px) onto each node's, from the SIFT
    frames (rotation and scale between the views); singular values clamped to ``MAX_WARP``, a frame
    that is degenerate gives the identity."""
    A, base = _flat(shapes)
    A = A[base[tracks.image] + tracks.keypoint]
    A = A / scale[tracks.image].mean(1)[:, None, None]  # full-resolution px -> stored px
    ok = np.abs(np.linalg.det(A)) > 1e-9
    A[~ok] = np.eye(2)
    M = A @ np.linalg.inv(A[tracks.reference])
    u, sv, vt = np.linalg.svd(M)
    M = u @ (np.clip(sv, 1 / MAX_WARP, MAX_WARP)[..., None] * vt)
    M[~(ok & ok[tracks.reference])] = np.eye(2)
    return M


def write_adjusted(source: Path, dst: Path, keypoints: dict[int, np.ndarray]) -> None:
    """``dst``: a copy of the workspace database ``source`` with the keypoint positions replaced
    (their SIFT frames kept), written under a temporary name and renamed, so it exists only whole."""
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.copyfile(source, tmp)
    db = pycolmap.Database.open(str(tmp))
    try:
        for i, uv in keypoints.items():
            kp = db.read_keypoints(i)
            kp[:, :2] = uv
            db.update_keypoints(i, np.ascontiguousarray(kp, dtype=np.float32))
    finally:
        db.close()
    os.replace(tmp, dst)


@dataclass
class GreyImages:
    """The stored images in grey, one flat uint8 block in :class:`ImageStore`'s layout: what keypoint
    windows are cut from, a third of the colour images' memory."""

    pixels: np.ndarray  # [sum w*h] uint8
    offsets: np.ndarray  # [N] start of each image
    sizes: np.ndarray  # [N x 2] stored (w, h)


def grey_images(images: ImageStore) -> GreyImages:
    pixels = np.empty(len(images.pixels), np.uint8)
    for k, ((w, h), o) in enumerate(zip(images.sizes.tolist(), images.offsets.tolist())):
        pixels[o:o + w * h] = cv2.cvtColor(images.pixels[o:o + w * h].reshape(h, w, 3), cv2.COLOR_RGB2GRAY).ravel()
    return GreyImages(pixels, images.offsets, images.sizes)


def crop_radius(conf: KeypointConfig) -> int:
    """Half the side of the stored window: the bound, the descriptor's reach, the finite-difference
    step, the bicubic support and (orientations) the gradient and pooling support."""
    stretch = MAX_WARP * (1 + 2 * MAX_AFFINE if conf.affine else 1)
    reach = stretch * (conf.patch // 2 if conf.descriptor == "ncc" else GRID_STEP) + (
        0 if conf.descriptor == "ncc" else 3 * POOL_SIGMA + 1)
    return int(np.ceil(conf.max_offset + reach + 0.5 + 2))


def window_origins(images: ImageStore, image: np.ndarray, uv: np.ndarray, radius: int) -> np.ndarray:
    """[K x 2] origin, in its stored image, of the window around each keypoint ``uv`` (COLMAP
    coordinates of image ``image``; array coordinates: pixel (col, row) has its centre at (col, row))."""
    return np.floor(uv / images.scale[image] - 0.5).astype(np.int64) - radius


def cut_windows(grey: GreyImages, image: np.ndarray, origin: np.ndarray, radius: int) -> np.ndarray:
    """uint8 windows [K x W x W] at ``origin`` (:func:`window_origins`) of the images ``image``; outside
    the image is edge-replicated, which the contrast check and the bound keep harmless. Cut where a
    sub-problem needs them, so the windows of every tracked keypoint (2.2 GB at 1000 images) are never
    held at once."""
    ar = np.arange(2 * radius + 1)
    w, h = grey.sizes[image, 0, None], grey.sizes[image, 1, None]
    rows = np.clip(origin[:, 1, None] + ar, 0, h - 1) * w + grey.offsets[image, None]
    cols = np.clip(origin[:, 0, None] + ar, 0, w - 1)
    return grey.pixels[rows[:, :, None] + cols[:, None, :]]


def extract_windows(images: ImageStore, tracks: Tracks, uv: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Windows (:func:`cut_windows`) around every node, all at once, and their origins."""
    origin = window_origins(images, tracks.image, uv, radius)
    return cut_windows(grey_images(images), tracks.image, origin, radius), origin


def _gaussian(maps: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of [n x C x W x W] maps (edges replicated)."""
    r = int(np.ceil(3 * sigma))
    x = torch.arange(-r, r + 1, dtype=maps.dtype)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    g = g / g.sum()
    c = maps.shape[1]
    maps = F.conv2d(F.pad(maps, (r, r, 0, 0), mode="replicate"), g.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    return F.conv2d(F.pad(maps, (0, 0, r, r), mode="replicate"), g.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)


def _orientation_maps(windows: torch.Tensor) -> torch.Tensor:
    """[K x 8 x W x W]: gradient magnitude soft-binned by orientation, Gaussian-pooled."""
    sobel = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8
    kernels = torch.stack([sobel, sobel.T])[:, None]
    g = F.conv2d(F.pad(windows, (1, 1, 1, 1), mode="replicate"), kernels)
    mag, ang = g.norm(dim=1, keepdim=True), torch.atan2(g[:, 1:2], g[:, 0:1])
    bins = torch.arange(ORIENTATIONS, dtype=windows.dtype) * (2 * np.pi / ORIENTATIONS)
    diff = torch.remainder(ang - bins[None, :, None, None] + np.pi, 2 * np.pi) - np.pi
    return _gaussian(mag * (1 - diff.abs() * (ORIENTATIONS / (2 * np.pi))).clamp_min(0), POOL_SIGMA)


class Describer:
    """Descriptors of sub-problem nodes inside their windows. A node's window is its reference's
    grid mapped by ``warp`` (SIFT frames) and, optionally, corrected by an affine ``A``: sample points
    x + warp (I + A) g, in array coordinates of the window."""

    def __init__(self, windows: np.ndarray, conf: KeypointConfig, warps: np.ndarray | None = None):
        w = torch.from_numpy(windows).float()[:, None] / 255.0
        self.side = windows.shape[-1]
        self.ncc = conf.descriptor == "ncc"
        self.maps = w if self.ncc else _orientation_maps(w)
        if self.ncc:
            r = torch.arange(conf.patch, dtype=torch.float32) - (conf.patch - 1) / 2
        else:
            r = torch.tensor([-GRID_STEP, 0.0, GRID_STEP])
        gy, gx = torch.meshgrid(r, r, indexing="ij")
        self.grid = torch.stack([gx.ravel(), gy.ravel()], -1)  # [G x 2], the reference's window
        eye = np.broadcast_to(np.eye(2), (len(windows), 2, 2))
        self.warp = torch.from_numpy(np.asarray(eye if warps is None else warps, np.float32))

    def _points(self, theta: torch.Tensor, warp: torch.Tensor) -> torch.Tensor:
        if theta.shape[1] > 2:
            warp = warp @ (torch.eye(2) + theta[:, 2:].view(-1, 2, 2))
        return theta[:, None, :2] + self.grid @ warp.transpose(1, 2)  # [n x G x 2]

    def _sample(self, maps: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
        """[n x C x G] bicubic samples of ``maps`` at ``pts`` (window array coordinates)."""
        g = pts * (2.0 / (self.side - 1)) - 1.0
        return F.grid_sample(maps, g[:, :, None, :], mode="bicubic", align_corners=True)[..., 0]

    def raw(self, theta: torch.Tensor) -> torch.Tensor:
        """[n x D] samples of the maps for parameters ``theta`` [n x 2] (x) or [n x 6] (x, A) of
        every node (:meth:`subset` for some)."""
        return self._sample(self.maps, self._points(theta, self.warp)).flatten(1)

    def _normalise(self, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = v - v.mean(1, keepdim=True) if self.ncc else v
        norm = c.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return c / norm, norm

    def __call__(self, theta: torch.Tensor) -> torch.Tensor:
        """[n x D] unit descriptors (see :meth:`raw`)."""
        return self._normalise(self.raw(theta))[0]

    def subset(self, nodes: torch.Tensor) -> Describer:
        """The same descriptor of ``nodes`` only (their maps and warps copied once)."""
        sub = copy.copy(self)
        sub.maps, sub.warp = self.maps[nodes], self.warp[nodes]
        return sub

    def with_jacobian(self, theta: torch.Tensor, h: float = 0.25) -> tuple[torch.Tensor, torch.Tensor]:
        """Descriptors [n x D] of all nodes and their Jacobian [n x D x p] in ``theta``: the maps'
        spatial gradient at every sample point (central differences, ``h`` px) through the window's
        geometry (d point / d A_ij = warp[:, i] g_j) and the normalisation."""
        pts = self._points(theta, self.warp)
        v = self._sample(self.maps, pts)
        ex, ey = torch.tensor([h, 0.0]), torch.tensor([0.0, h])
        gx = (self._sample(self.maps, pts + ex) - self._sample(self.maps, pts - ex)) / (2 * h)
        gy = (self._sample(self.maps, pts + ey) - self._sample(self.maps, pts - ey)) / (2 * h)
        cols = [gx, gy]
        if theta.shape[1] > 2:
            for i in range(2):
                along = gx * self.warp[:, None, None, 0, i] + gy * self.warp[:, None, None, 1, i]  # grad . warp[:, i]
                cols += [along * self.grid[None, None, :, j] for j in range(2)]
        Jv = torch.stack(cols, -1).flatten(1, 2)  # [n x D x p], A flattened row-major like theta[:, 2:]
        d, norm = self._normalise(v.flatten(1))
        if self.ncc:
            Jv = Jv - Jv.mean(1, keepdim=True)
        J = (Jv - d[..., None] * (d[:, None, :] @ Jv)) / norm[..., None]
        return d, J


def contrast(windows: np.ndarray, xy: torch.Tensor, patch: int) -> torch.Tensor:
    """Intensity spread (std, 0-1 units) of a ``patch`` x ``patch`` window around each ``xy``."""
    return Describer(windows, KeypointConfig(descriptor="ncc", patch=patch)).raw(xy).std(1)


def _cauchy(s2: torch.Tensor, c2: float) -> torch.Tensor:
    return c2 * torch.log1p(s2 / c2)


def solve(desc: Describer, start: torch.Tensor, reference: torch.Tensor, movable: torch.Tensor,
          conf: KeypointConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Offsets [n x 2] (stored px) of the nodes of one sub-problem and which converged.

    Each movable node minimises rho(|d(x + delta, A) - d_ref|^2) (Cauchy, scale ``conf.cauchy``) over
    its offset delta, |delta| <= ``max_offset``, and (``conf.affine``) an affine correction A of its
    window, the rest of the warp between the views that the SIFT frames miss; batched Levenberg-
    Marquardt with a per-node damping. The nodes are independent problems: each iteration works
    only on those still moving (damping below 1e5, last accepted step above :data:`STEP_TOL`),
    which after a few iterations are a minority; a node whose last step was refused is where it
    was, so it keeps its normal equations and only tries again with more damping (the same result,
    bit for bit, on a third fewer Jacobians on the bundled scene)."""
    c2, h = conf.cauchy ** 2, 0.25
    n, p = len(start), 6 if conf.affine else 2
    theta = torch.cat([start, torch.zeros(n, p - 2)], 1)
    target = desc.subset(reference)(theta[reference][:, :2])  # the reference's own window, for every node
    lam = torch.full((n,), 1e-2)

    def cost_at(d: Describer, t: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
        r = d(t) - tgt
        return _cauchy((r * r).sum(1), c2)

    cost = cost_at(desc, theta, target)
    active = torch.nonzero(movable)[:, 0]
    # each node's normal equations at its theta; a node whose last step was refused keeps them
    normal, grad = torch.zeros(n, p, p), torch.zeros(n, p)
    stale = torch.ones(n, dtype=torch.bool)
    for _ in range(conf.iters):
        if not len(active):
            break
        sub, th, tgt, la = desc.subset(active), theta[active], target[active], lam[active]
        renew = stale[active]
        if renew.any():
            fresh = active[renew]
            d, J = (sub if renew.all() else sub.subset(torch.nonzero(renew)[:, 0])).with_jacobian(th[renew], h)
            r = d - tgt[renew]
            w = 1.0 / (1.0 + (r * r).sum(1) / c2)  # Cauchy IRLS weight
            normal[fresh] = (J.transpose(1, 2) @ J) * w[:, None, None]
            grad[fresh] = (J.transpose(1, 2) @ r[..., None])[..., 0] * w[:, None]
            stale[fresh] = False
        H, g = normal[active], grad[active]
        # isotropic damping: along an edge (one flat direction of H) the step stays small
        damp = (la * torch.diagonal(H, dim1=1, dim2=2).mean(1).clamp_min(1e-12))[:, None, None] * torch.eye(p)
        trial = th - torch.linalg.solve(H + damp, g[..., None])[..., 0]
        st = start[active]
        delta = trial[:, :2] - st
        shrink = (conf.max_offset / delta.norm(dim=1, keepdim=True).clamp_min(1e-12)).clamp(max=1)
        trial[:, :2] = st + delta * shrink
        trial[:, 2:] = trial[:, 2:].clamp(-MAX_AFFINE, MAX_AFFINE)
        trial_cost = cost_at(sub, trial, tgt)
        better = trial_cost < cost[active]
        step = (trial - th).abs().amax(1)
        theta[active[better]] = trial[better]
        cost[active[better]] = trial_cost[better]
        stale[active[better]] = True
        lam[active] = torch.where(better, la * 0.3, la * 10).clamp(1e-6, 1e6)
        active = active[(lam[active] < 1e5) & ~(better & (step < STEP_TOL))]
    delta = theta[:, :2] - start
    converged = movable & (delta.norm(dim=1) < conf.max_offset - 1e-3) & (cost < c2)
    return torch.where(converged[:, None], delta, torch.zeros_like(delta)), converged


def adjust_chunk(job: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None],
                 conf: KeypointConfig) -> tuple[np.ndarray, np.ndarray]:
    """One sub-problem (whole tracks): its nodes' windows, positions inside them, references (rows
    of the sub-problem) and relative warps (or None) -> each node's offset (window pixels) and whether
    it moved. Self-contained, so it can run on a cluster's worker."""
    windows, xy, reference, warps = job
    start = torch.from_numpy(xy).float()
    textured = contrast(windows, start, conf.patch) >= conf.min_contrast
    desc = Describer(windows, conf, warps)
    ref = torch.from_numpy(reference)
    movable = textured & textured[ref] & (ref != torch.arange(len(xy)))
    with torch.no_grad():
        delta, ok = solve(desc, start, ref, movable, conf)
    return delta.double().numpy(), ok.numpy()


NODE_PAIR = np.dtype([("node", "<i8"), ("reference", "<i8")])  # (image id << 32 | keypoint) of a node and its reference


@dataclass
class Solved:
    """What keypoint adjustment found for each node, by the node and its track's reference (sorted
    :data:`NODE_PAIR` keys). A node's offset depends on nothing else: its window and SIFT frame,
    its reference's, and the images (:func:`solve` treats the nodes as independent problems). So a
    later adjustment whose tracks kept a node's reference takes its offset from here: the refit on
    all pairs, whose held-out matches leave 77 % of DTU scan65's nodes (800x600) with their reference."""

    keys: np.ndarray  # [n] NODE_PAIR, sorted
    offsets: np.ndarray  # [n x 2] full-resolution px
    moved: np.ndarray  # [n] bool

    def find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which of ``keys`` are here, and where (valid where found)."""
        at = np.minimum(np.searchsorted(self.keys, keys), max(len(self.keys) - 1, 0))
        found = self.keys[at] == keys if len(self.keys) else np.zeros(len(keys), bool)
        return found, at


def _node_pairs(tracks: Tracks, image_ids: list[int]) -> np.ndarray:
    ids = np.asarray(image_ids, np.int64)[tracks.image]
    node = (ids << 32) | tracks.keypoint.astype(np.int64)
    keys = np.empty(len(node), NODE_PAIR)
    keys["node"], keys["reference"] = node, node[tracks.reference]
    return keys


def _subset(tracks: Tracks, nodes: np.ndarray) -> Tracks:
    """The ``nodes`` (sorted, each with its reference) as tracks of their own."""
    index = np.full(len(tracks.image), -1)
    index[nodes] = np.arange(len(nodes))
    return Tracks(tracks.image[nodes], tracks.keypoint[nodes], tracks.track[nodes], index[tracks.reference[nodes]])


@step("adjusting keypoints")
def adjust_keypoints(matches: Matches, shapes: dict[int, np.ndarray] | None, images: ImageStore, image_ids: list[int],
                     conf: KeypointConfig, show_progress: bool, pool: Pool = HERE, known: Solved | None = None
                     ) -> tuple[dict[int, np.ndarray], dict, Solved]:
    """Adjusted keypoints (image id -> [K x 2] COLMAP coordinates, full resolution; every keypoint,
    moved or not) of the images in ``images`` (``image_ids`` order), KA's figures, and its result per
    node. ``shapes`` (:func:`read_shapes`) turn each window into its reference's frame; None: windows
    as they are. The nodes ``known`` holds (an adjustment of the same keypoints with the same
    settings) are taken from it, the others solved, here or on ``pool``'s cluster."""
    t0 = time.perf_counter()
    tracks, _ = build_tracks(matches, image_ids)
    all_kp, base = _flat([matches.keypoints.get(i, np.zeros((0, 2))) for i in image_ids])
    rows = base[tracks.image] + tracks.keypoint  # each node's row in ``all_kp``
    keys = _node_pairs(tracks, image_ids)
    offsets = np.zeros((len(rows), 2))
    moved = np.zeros(len(rows), bool)
    found = np.zeros(len(rows), bool)
    if known is not None:
        found, at = known.find(keys)
        offsets[found], moved[found] = known.offsets[at[found]], known.moved[at[found]]
    need = ~found
    need[tracks.reference[~found]] = True  # a node is solved against its reference's window
    todo = np.flatnonzero(need)
    sub = _subset(tracks, todo)
    uv = all_kp[rows[todo]]
    radius = crop_radius(conf)
    grey = grey_images(images)
    origin = window_origins(images, sub.image, uv, radius)
    xy = uv / images.scale[sub.image] - 0.5 - origin  # node position inside its window
    warps = None if shapes is None else relative_warps(
        sub, [shapes.get(i, np.zeros((len(matches.keypoints.get(i, ())), 2, 2))) for i in image_ids], images.scale)
    # sub-problems are whole tracks; orientations hold 8 maps of a larger window per keypoint
    per_chunk = conf.chunk if conf.descriptor == "ncc" else max(1, conf.chunk // (4 * ORIENTATIONS))
    chunks, begin = [], 0
    lasts = np.flatnonzero(np.diff(sub.track)).tolist() + ([len(uv) - 1] if len(uv) else [])  # of each track
    for last in lasts:
        if last + 1 - begin >= per_chunk or last + 1 == len(uv):
            chunks.append((begin, last + 1))
            begin = last + 1
    load = (lambda c: (cut_windows(grey, sub.image[c[0]:c[1]], origin[c[0]:c[1]], radius), xy[c[0]:c[1]],
                       sub.reference[c[0]:c[1]] - c[0],
                       None if warps is None else warps[c[0]:c[1]]))
    for k, (delta, ok) in pool.map(adjust_chunk, chunks, conf, load=load, desc="keypoint adjustment",
                                   show_progress=show_progress):
        sl = slice(*chunks[k])
        offsets[todo[sl]] = delta * images.scale[sub.image[sl]]
        moved[todo[sl]] = ok
    adjusted = all_kp.copy()
    adjusted[rows[moved]] += offsets[moved]
    out = {i: adjusted[b:b + len(matches.keypoints[i])] for i, b in zip(image_ids, base) if i in matches.keypoints}
    disp = np.linalg.norm(offsets[moved], axis=1)
    stats = {"descriptor": conf.descriptor, "tracks": tracks.num_tracks, "keypoints_in_tracks": int(len(rows)),
             "keypoints_moved": int(moved.sum()), "keypoints_reused": int(found.sum()),
             "displacement_px_median": float(np.median(disp)) if len(disp) else 0.0,
             "displacement_px_p95": float(np.percentile(disp, 95)) if len(disp) else 0.0,
             "seconds": time.perf_counter() - t0}
    logger.info("keypoint adjustment (%s): %d of %d keypoints in %d tracks moved (%d as an earlier adjustment found),"
                " median %.3f px, 95th percentile %.3f px (%.1f s)", conf.descriptor, stats["keypoints_moved"],
                len(rows), tracks.num_tracks, stats["keypoints_reused"], stats["displacement_px_median"],
                stats["displacement_px_p95"], stats["seconds"])
    order = np.argsort(keys, kind="stable")
    return out, stats, Solved(keys[order], offsets[order], moved[order])
