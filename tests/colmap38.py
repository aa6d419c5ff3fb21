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
from typing import Sequence

import pytest

__all__ = [
    "Colmap38Error",
    "have_colmap",
    "needs_colmap",
    "run_colmap",
    "make_project",
    "model_analyzer",
    "parse_model_analyzer",
    "image_undistorter",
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
