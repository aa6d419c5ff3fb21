"""The paper's ablation on the bundled scene, joint optimisation only (no feature stage), true
intrinsics: PoRF with the epipolar term must beat per-frame poses without it (paper, Table 3)."""

from __future__ import annotations

import json
from pathlib import Path

import pycolmap
import pytest

from conftest import BUNDLED, run_cli

ITERS = "300"
RAYS = "128"  # a quarter of the default: the comparison, not the budget. 2026-12-22, one run each (start
# 0.9753 deg; per-frame without epipolar is refused by its gate at both, 0.9753): PoRF + epipolar 0.3933 at
# 128 rays in 102 s, 0.4232 at 256 in 158 s


@pytest.fixture(scope="module")
def gtk_project(perturbed_project: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The perturbed poses with the true PINHOLE camera (the paper's protocol P)."""
    sparse = tmp_path_factory.mktemp("gtk") / "sparse"
    sparse.mkdir()
    rec = pycolmap.Reconstruction(str(perturbed_project / "sparse" / "0"))
    true_cam = next(iter(pycolmap.Reconstruction(str(BUNDLED / "gt")).cameras.values()))
    for cam in rec.cameras.values():
        cam.model, cam.params = true_cam.model, true_cam.params
    rec.write_binary(str(sparse))
    return sparse


def rotation_error(gtk_project: Path, perturbed_project: Path, out: Path, *flags: str) -> float:
    result = run_cli("refine", gtk_project, perturbed_project / "images", "-o", out, "--database",
                     perturbed_project / "database.db", "--iters", ITERS, "--refine-intrinsics", "none",
                     "--no-feature-stage", "--set", f"render.rays={RAYS}", "-q", *flags)
    assert result.exit_code == 0, result.stderr
    ev = run_cli("evaluate", out, BUNDLED / "gt", "--json")
    return json.loads(ev.stdout)["rotation_deg"]["mean"]


def test_porf_with_epipolar_beats_per_frame_without(gtk_project: Path, perturbed_project: Path, tmp_path: Path):
    start = json.loads(run_cli("evaluate", gtk_project, BUNDLED / "gt", "--json").stdout)["rotation_deg"]["mean"]
    p1 = rotation_error(gtk_project, perturbed_project, tmp_path / "p1", "--pose-model", "per-frame", "--no-epipolar")
    p4 = rotation_error(gtk_project, perturbed_project, tmp_path / "p4", "--pose-model", "porf")
    print(f"start {start:.4f} deg, (1) per-frame no epipolar {p1:.4f}, (4) PoRF + epipolar {p4:.4f}")
    assert p4 < 0.5 * start
    assert p4 < 0.7 * p1
