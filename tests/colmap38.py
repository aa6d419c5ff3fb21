"""Helpers for tests that drive Debian's COLMAP 3.8 command-line tool (``colmap``).

COLMAP 3.8 from Debian 12 is built without CUDA.  Its SIFT extractor and
matcher default to ``use_gpu=1``, which needs an OpenGL context and aborts on a
headless machine, so every call here passes ``use_gpu 0`` and runs with
``QT_QPA_PLATFORM=offscreen``.  No X server (xvfb) is needed for these commands.

Import from a test module (pytest puts ``tests/`` on ``sys.path`` when it has no
``__init__.py``)::

    from colmap38 import have_colmap, make_project, model_analyzer, needs_colmap

Nothing here modifies the repository; all outputs go under the paths given.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import pytest

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "Colmap38Error",
    "have_colmap",
    "needs_colmap",
    "run_colmap",
    "make_project",
    "model_analyzer",
    "parse_model_analyzer",
    "image_undistorter",
    "synthetic_images",
    "synthetic_cam_from_world",
]

COLMAP = "colmap"
"""Name (or path) of the COLMAP executable."""


class Colmap38Error(RuntimeError):
    """A ``colmap`` command failed, timed out, or did not produce its outputs."""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["QT_QPA_PLATFORM"] = "offscreen"
    return env


def _tail(text: str | bytes | None, n: int = 4000) -> str:
    if text is None:
        return ""
    if isinstance(text, bytes):
        text = text.decode(errors="replace")
    return text[-n:]


def run_colmap(args: Sequence[str | os.PathLike[str]], timeout: float = 300.0) -> str:
    """Run ``colmap *args`` headless and return its stdout.

    Raises:
        Colmap38Error: on a non-zero exit (COLMAP 3.8 aborts with SIGABRT, i.e.
            return code -6, on a failed check), a timeout, or a missing binary.
            The message holds the command and the tail of its stderr/stdout.
    """
    cmd = [COLMAP, *(str(a) for a in args)]
    try:
        proc = subprocess.run(
            cmd,
            env=_env(),
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except FileNotFoundError as exc:
        raise Colmap38Error(f"{COLMAP!r} not found on PATH (apt-get install colmap)") from exc
    except subprocess.TimeoutExpired as exc:
        raise Colmap38Error(
            f"timed out after {timeout:g}s: {' '.join(cmd)}\n"
            f"--- stderr ---\n{_tail(exc.stderr)}\n--- stdout ---\n{_tail(exc.stdout)}"
        ) from exc
    if proc.returncode != 0:
        raise Colmap38Error(
            f"exit code {proc.returncode}: {' '.join(cmd)}\n"
            f"--- stderr ---\n{_tail(proc.stderr)}\n--- stdout ---\n{_tail(proc.stdout, 1500)}"
        )
    return proc.stdout


def have_colmap() -> bool:
    """Return True when a runnable COLMAP 3.x ``colmap`` is on PATH."""
    if shutil.which(COLMAP) is None:
        return False
    try:
        out = run_colmap(["help"], timeout=30)
    except Colmap38Error:
        return False
    return "COLMAP 3." in out


needs_colmap = pytest.mark.skipif(
    not have_colmap() and not os.environ.get("CI"),
    reason="COLMAP 3.8 CLI not installed (run .ci/setup.sh or apt-get install colmap)",
)
"""Mark for tests that need the CLI.  Skips only outside CI: with ``CI`` set
(as in ``.ci/run``) a missing ``colmap`` makes the test fail instead."""


def make_project(images_dir: Path, work: Path, timeout: float = 600.0) -> Path:
    """Run COLMAP 3.8 SfM on ``images_dir`` and return ``work/sparse/0``.

    Runs ``feature_extractor`` (CPU SIFT, one shared SIMPLE_RADIAL camera),
    ``exhaustive_matcher`` (CPU) and ``mapper``, writing ``work/database.db``
    and the binary model ``work/sparse/0`` (cameras.bin, images.bin,
    points3D.bin; no rigs.bin/frames.bin).  An existing ``work/database.db``
    and ``work/sparse`` are deleted first.  ``timeout`` applies to each step.

    Raises:
        Colmap38Error: if a step fails or the mapper registers no model.
    """
    images_dir = Path(images_dir)
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    sparse = work / "sparse"
    for p in (db, work / "database.db-wal", work / "database.db-shm"):
        p.unlink(missing_ok=True)
    shutil.rmtree(sparse, ignore_errors=True)
    sparse.mkdir()

    run_colmap(
        [
            "feature_extractor",
            "--database_path", db,
            "--image_path", images_dir,
            "--ImageReader.single_camera", "1",
            "--ImageReader.camera_model", "SIMPLE_RADIAL",
            "--SiftExtraction.use_gpu", "0",
        ],
        timeout=timeout,
    )
    run_colmap(
        ["exhaustive_matcher", "--database_path", db, "--SiftMatching.use_gpu", "0"],
        timeout=timeout,
    )
    run_colmap(
        ["mapper", "--database_path", db, "--image_path", images_dir, "--output_path", sparse],
        timeout=timeout,
    )
    model = sparse / "0"
    if not (model / "images.bin").is_file():
        raise Colmap38Error(f"mapper produced no model in {sparse} (images too few/weak?)")
    return model


def model_analyzer(model: Path, timeout: float = 120.0) -> str:
    """Return the stdout of ``colmap model_analyzer --path model``.

    Works on binary or text models, including ones written by pycolmap 4
    (COLMAP 3.8 ignores rigs.*/frames.*).  Note that its "Mean reprojection
    error" is the mean of the *stored* per-point errors, not recomputed from
    the poses.  Raises Colmap38Error on failure (e.g. no model at ``model``).
    """
    return run_colmap(["model_analyzer", "--path", Path(model)], timeout=timeout)


_STAT_RE = re.compile(r"^\s*([A-Za-z][A-Za-z ]*?):\s*([-+0-9.eE]+)(?:px)?\s*$")


def parse_model_analyzer(text: str) -> dict[str, float]:
    """Parse ``model_analyzer`` output into ``{"Registered images": 12.0, ...}``.

    Keys as printed by 3.8: Cameras, Images, Registered images, Points,
    Observations, Mean track length, Mean observations per image,
    Mean reprojection error (pixels).
    """
    stats: dict[str, float] = {}
    for line in text.splitlines():
        m = _STAT_RE.match(line)
        if m:
            stats[m.group(1)] = float(m.group(2))
    return stats


def image_undistorter(images: Path, model: Path, out: Path, timeout: float = 300.0) -> None:
    """Run ``colmap image_undistorter`` (output_type COLMAP) into ``out``.

    Produces ``out/images/*`` (undistorted, PINHOLE) and ``out/sparse/``
    (cameras.bin, images.bin, points3D.bin) plus COLMAP's stereo/ scaffolding.

    Raises:
        Colmap38Error: if the command fails or its outputs are missing.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_colmap(
        [
            "image_undistorter",
            "--image_path", Path(images),
            "--input_path", Path(model),
            "--output_path", out,
            "--output_type", "COLMAP",
        ],
        timeout=timeout,
    )
    if not (out / "sparse" / "images.bin").is_file() or not (out / "images").is_dir():
        raise Colmap38Error(f"image_undistorter wrote no sparse/ or images/ under {out}")


def synthetic_cam_from_world(n: int = 12) -> list[tuple["np.ndarray", "np.ndarray"]]:
    """Ground-truth poses of :func:`synthetic_images`: ``[(R, t), ...]``.

    ``x_cam = R @ x_world + t`` in COLMAP's convention (x right, y down,
    z forward), one per image ``img_000.png`` ... in order.  World frame: z up,
    scene centred at the origin.  COLMAP's reconstruction matches these only up
    to a similarity transform (scale/rotation/translation).
    """
    import numpy as np

    poses = []
    for k in range(n):
        a = np.deg2rad(-60 + 120 * k / max(n - 1, 1))
        C = np.array([4.5 * np.cos(a), 4.5 * np.sin(a), 1.2])
        fwd = -C / np.linalg.norm(C)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])
        poses.append((R, -R @ C))
    return poses


def synthetic_images(out: Path, n: int = 12, width: int = 320, height: int = 240,
                     focal: float = 280.0, supersample: int = 2) -> list[Path]:
    """Render ``n`` PNGs of a textured scene that COLMAP 3.8 reconstructs.

    The scene is a unit sphere at the origin, a box beside it and a ground
    plane z=-1 (|x|,|y|<4), all with a 3-D colour value-noise texture, seen by
    pinhole cameras (principal point at the centre, no distortion) on a 120°
    arc of radius 4.5 at height 1.2, looking at the origin.  Deterministic.
    With the defaults COLMAP registers all 12 images (~1.5k points, ~0.2 px).
    Returns the written paths, ``out/img_000.png`` ...
    """
    import cv2
    import numpy as np

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ss = max(int(supersample), 1)
    W, H, F = width * ss, height * ss, focal * ss
    rng = np.random.default_rng(0)
    G = 64
    grid = rng.random((G, G, G, 3)).astype(np.float32)

    def noise(p: np.ndarray, scale: float) -> np.ndarray:
        q = p * scale
        i = np.floor(q).astype(np.int64)
        f = q - i
        f = f * f * (3 - 2 * f)
        acc = np.zeros((p.shape[0], 3), np.float64)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                         * (f[:, 2] if dz else 1 - f[:, 2]))
                    acc += w[:, None] * grid[(i[:, 0] + dx) % G, (i[:, 1] + dy) % G,
                                             (i[:, 2] + dz) % G]
        return acc

    def texture(p: np.ndarray) -> np.ndarray:
        c = 0.5 * noise(p, 4.0) + 0.3 * noise(p + 17.3, 9.0) + 0.2 * noise(p + 5.1, 20.0)
        return np.clip((c - 0.5) * 2.5 + 0.5, 0, 1)

    def intersect(o: np.ndarray, d: np.ndarray) -> np.ndarray:
        t = np.full(d.shape[0], np.inf)
        b = d @ o
        disc = b * b - (o @ o - 1.0)
        ok = disc > 0
        ts = -b - np.sqrt(np.where(ok, disc, 0))
        ok &= ts > 0
        t = np.where(ok & (ts < t), ts, t)
        with np.errstate(divide="ignore", invalid="ignore"):
            tp = (-1.0 - o[2]) / d[:, 2]
        okp = (tp > 0) & np.isfinite(tp)
        pp = o + d * np.where(okp, tp, 0)[:, None]
        okp &= (np.abs(pp[:, 0]) < 4) & (np.abs(pp[:, 1]) < 4)
        t = np.where(okp & (tp < t), tp, t)
        lo, hi = np.array([1.2, -0.4, -1.0]), np.array([2.0, 0.4, 0.2])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        okb = (tmax >= tmin) & (tmin > 0)
        return np.where(okb & (tmin < t), tmin, t)

    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x = ((u - W / 2) / F).reshape(-1, 1)
    y = ((v - H / 2) / F).reshape(-1, 1)
    paths: list[Path] = []
    for k, (R, tvec) in enumerate(synthetic_cam_from_world(n)):
        C = -R.T @ tvec
        right, down, fwd = R
        d = x * right + y * down + fwd
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        t = intersect(C, d)
        hit = np.isfinite(t)
        img = np.full((H * W, 3), 0.8)
        img[hit] = texture(C + d[hit] * t[hit, None])
        img8 = (img.reshape(H, W, 3) * 255).astype(np.uint8)
        if ss > 1:
            img8 = cv2.resize(img8, (width, height), interpolation=cv2.INTER_AREA)
        p = out / f"img_{k:03d}.png"
        cv2.imwrite(str(p), img8)
        paths.append(p)
    return paths
