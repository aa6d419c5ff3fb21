"""``--scheduler``: the independent steps on a Dask cluster give the same output as in this process."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colporf import ColporfError, cluster
from colporf.cluster import Pool
from conftest import run_cli, tree_hashes

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def local_cluster():
    """Two worker processes of one thread on this machine: tasks and their inputs cross process
    borders as they would cross machines."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


def models_equal(a: pycolmap.Reconstruction, b: pycolmap.Reconstruction) -> None:
    assert sorted(a.images) == sorted(b.images) and sorted(a.cameras) == sorted(b.cameras)
    for i in a.images:
        pa, pb = a.images[i].cam_from_world(), b.images[i].cam_from_world()
        assert np.array_equal(pa.rotation.quat, pb.rotation.quat) and np.array_equal(pa.translation, pb.translation), i
    for c in a.cameras:
        assert np.array_equal(a.cameras[c].params, b.cameras[c].params), c
    assert a.num_points3D() == b.num_points3D()


def test_refine_on_a_local_cluster_writes_the_same_model(default_refine: dict, local_cluster, tmp_path: Path):
    """The default refine of the perturbed bundled scene with SIFT, matching and keypoint adjustment
    on two worker processes: the same poses, cameras and points, bit for bit, and the input untouched."""
    project = default_refine["project"]
    assert default_refine["result"].exit_code == 0, default_refine["result"].output
    out = tmp_path / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, "--device", "cpu", "-q",
                     "--scheduler", local_cluster.scheduler_address)
    assert result.exit_code == 0, result.output
    assert tree_hashes(project) == default_refine["hashes_before"]
    here = json.loads((default_refine["out"] / "report.json").read_text())
    there = json.loads((out / "report.json").read_text())
    steps = {s["step"] for s in there["profile"]}
    assert any(s.endswith("SIFT extraction") for s in steps) and any(s.endswith("adjusting keypoints") for s in steps)
    assert there["summary"]["line"] == here["summary"]["line"]
    models_equal(pycolmap.Reconstruction(str(default_refine["out"])), pycolmap.Reconstruction(str(out)))


def test_pool_runs_tasks_in_any_order_and_reports_their_errors(local_cluster):
    with Pool(local_cluster.scheduler_address) as pool:
        assert pool.threads == 2
        shared = pool.share(np.arange(5))
        got = dict(pool.map(np.add, list(range(7)), shared, load=lambda i: 10 * i))
        assert sorted(got) == list(range(7)) and all(np.array_equal(got[i], 10 * i + np.arange(5)) for i in range(7))
        with pytest.raises(ZeroDivisionError):
            list(pool.map(divmod, [1, 2], 0))
    here = dict(Pool().map(np.add, list(range(3)), np.arange(2)))
    assert all(np.array_equal(here[i], i + np.arange(2)) for i in range(3))


def test_an_unreachable_scheduler_is_one_line(perturbed_project: Path, tmp_path: Path, monkeypatch):
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 2)
    with pytest.raises(ColporfError, match="cannot use the Dask scheduler at tcp://127.0.0.1:9"):
        Pool("tcp://127.0.0.1:9")
    before = tree_hashes(perturbed_project)
    result = run_cli("refine", perturbed_project / "sparse" / "0", perturbed_project / "images", "-o",
                     tmp_path / "out", "--device", "cpu", "--scheduler", "tcp://127.0.0.1:9")
    assert result.exit_code != 0
    lines = [ln for ln in result.output.splitlines() if ln.startswith("colporf: error")]
    assert len(lines) == 1 and "Dask scheduler" in lines[0], result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "out").exists() and tree_hashes(perturbed_project) == before
