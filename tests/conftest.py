"""Shared fixtures: a perturbed copy of the bundled scene, and one default refine of it."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import pycolmap
import pytest
import torch
from click.testing import CliRunner, Result

from colporf.cli import main
from colporf.colmap.cameras import WITH_K2
from colporf.evaluate import perturb

BUNDLED = Path(__file__).resolve().parents[1] / "examples" / "scene"
PERTURB_DEG, PERTURB_FRAC, PERTURB_SEED = 1.0, 0.01, 0
# The joint stage at its cheapest (a 2-level grid to 16^3, 64 rays, 16 pairs): for the tests whose point
# is mechanics (stops, resumes, concurrent runs, formats), not accuracy. On 1 core 45 ms an iteration
# against 200 ms with the defaults, and a checkpoint of kilobytes instead of 114 MB.
TINY_JOINT = {"field.resolutions": "8,16", "render.rays": "64", "render.eikonal_points": "64", "loss.pairs": "16"}
TINY_JOINT_ARGS = [a for k, v in TINY_JOINT.items() for a in ("--set", f"{k}={v}")]


SHARED_REFINES = ("default_refine", "rig_refine")  # session fixtures worth computing once: a refine each


def pytest_configure(config: pytest.Config) -> None:
    """One torch thread per xdist worker and per process it starts (OMP_NUM_THREADS: the refines,
    benchmarks' quick modes and fuzz cases run as subprocesses): two workers on 2 cores with torch's
    default 2 threads each oversubscribe them, and torch's threads then wait on each other (the
    ablation: 83 s alone, 312 s beside the fuzz sample)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        torch.set_num_threads(1)
        os.environ["OMP_NUM_THREADS"] = "1"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Groups for ``pytest -n 2 --dist loadgroup`` (the README's test command): each module's tests on
    one worker, so its module fixtures are built once, except that every test of a shared refine
    (``SHARED_REFINES``) joins that refine's worker, so the refine runs once."""
    for item in items:
        shared = [f for f in SHARED_REFINES if f in item.fixturenames]
        item.add_marker(pytest.mark.xdist_group(shared[0] if shared else item.module.__name__))


def run_cli(*args: str) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def camera_layout(rec: pycolmap.Reconstruction) -> dict[int, tuple[str, int, int]]:
    """Camera id -> (model, width, height), a SIMPLE_RADIAL camera as the RADIAL it may become where
    the bundle adjustment frees its distortion (features.radial_k2: the same camera plus k2)."""
    return {i: (WITH_K2.get(c.model_name, c.model_name), c.width, c.height) for i, c in rec.cameras.items()}


def copy_project(dst: Path) -> Path:
    """The bundled COLMAP project (database.db, images/, sparse/0) copied to ``dst``."""
    dst.mkdir(parents=True)
    shutil.copyfile(BUNDLED / "database.db", dst / "database.db")
    shutil.copytree(BUNDLED / "images", dst / "images")
    shutil.copytree(BUNDLED / "sparse", dst / "sparse")
    return dst


@pytest.fixture(scope="session")
def perturbed_project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bundled project with its SfM poses disturbed by 1 deg / 1% of the camera spread (seeded)."""
    root = copy_project(tmp_path_factory.mktemp("perturbed") / "project")
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    perturb(rec, PERTURB_DEG, PERTURB_FRAC, PERTURB_SEED).write_binary(str(root / "sparse" / "0"))
    return root


@pytest.fixture(scope="session")
def default_refine(perturbed_project: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One `colporf refine` of the perturbed project with the CPU defaults, via the CLI."""
    before = tree_hashes(perturbed_project)
    out = tmp_path_factory.mktemp("refined") / "out"
    result = run_cli("refine", perturbed_project / "sparse" / "0", perturbed_project / "images", "-o", out,
                     "--device", "cpu", "-q")
    return {"result": result, "out": out, "project": perturbed_project, "hashes_before": before}


@pytest.fixture(scope="session")
def rig_project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bundled scene seen by a 3-camera rig, frames perturbed by 1 deg (tests/variants.py ``rig``)."""
    from variants import rig
    return rig(tmp_path_factory.mktemp("rig") / "project")


@pytest.fixture(scope="session")
def rig_refine(rig_project: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One `colporf refine` of the rig project with the CPU defaults (the feature stage does the work;
    the pose field's frames: tests/test_rigs.py, benchmarks/rig.py)."""
    before = tree_hashes(rig_project)
    out = tmp_path_factory.mktemp("rig_refined") / "out"
    result = run_cli("refine", rig_project / "sparse" / "0", rig_project / "images", "-o", out, "--device", "cpu",
                     "-q")
    return {"result": result, "out": out, "project": rig_project, "hashes_before": before}
