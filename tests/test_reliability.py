"""Stops, crashes, concurrent runs and full disks: nothing lost, nothing half-written, one clear line.

In-process tests stop a run at an exact point (a patched seam) and check that ``--resume`` gives the
uninterrupted result; subprocess tests send real signals (SIGINT, SIGTERM, SIGKILL) once a run's
log shows it reached a given stage. Nothing here asserts a time.
"""

from __future__ import annotations

import errno
import gc
import json
import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch

from colporf import ColporfError
from colporf.colmap.writer import check_finite
from colporf.config import RefineConfig, apply_overrides
from colporf.refine import main as refine_main
from colporf.rundir import Interrupted, StopSignals
from conftest import TINY_JOINT, TINY_JOINT_ARGS, copy_project, run_cli, tree_hashes

COLPORF = Path(sys.executable).with_name("colporf")
# stops and resumes, not accuracy: the workspace's own matches, no keypoint adjustment (its own stop
# is tested below, with it on). FULL_FIELD keeps the default field, for the full-disk tests, whose
# disk sizes are set by its checkpoint (114 MB); the others add the cheapest joint stage (conftest).
NO_FEATURES = ["--device", "cpu", "--set", "features.densify=false", "--set", "keypoints.adjust=false"]
FULL_FIELD = [*NO_FEATURES, "--set", "render.rays=256"]
FAST = [*NO_FEATURES, *TINY_JOINT_ARGS]


def fast_conf(iters: int = 40) -> RefineConfig:
    """A short, deterministic run: one thread for COLMAP, the workspace's own matches, no keypoint
    adjustment, the cheapest joint stage, CPU."""
    conf = apply_overrides(RefineConfig(), [f"{k}={v}" for k, v in TINY_JOINT.items()])
    conf.iters, conf.device = iters, "cpu"
    conf.features.densify, conf.features.threads = False, 1
    conf.keypoints.adjust = False
    conf.checkpoint_every = 1e9  # saves only at a stop and after the last iteration
    return conf


def poses(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {im.name: im.cam_from_world().matrix() for im in rec.images.values() if im.has_pose}


def run_folder(out: Path) -> Path:
    return out.parent / f".{out.name}.colporf"


def assert_valid_output(out: Path, n_images: int = 24) -> None:
    rec = pycolmap.Reconstruction(str(out))
    assert rec.num_reg_images() == n_images and rec.num_points3D() > 0
    check_finite(rec, "the output")
    report = json.loads((out / "report.json").read_text())
    assert (out / "field.pt").is_file() == (report["settings"]["iters"] > 0)  # a field where the joint stage ran
    assert not run_folder(out).exists()


class Watched:
    """A ``colporf refine`` subprocess whose stderr is read line by line in a thread."""

    def __init__(self, *args: object):
        self.proc = subprocess.Popen([str(COLPORF), "refine", *map(str, args)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True, errors="replace")
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self._queue.put(line)
        self._queue.put(None)

    def wait_for(self, needle: str, timeout: float = 600) -> None:
        """Block until a stderr line contains ``needle`` (fail if the process ends first)."""
        while True:
            line = self._queue.get(timeout=timeout)
            if line is None:
                raise AssertionError(f"process ended before {needle!r}:\n" + "".join(self.lines[-20:]))
            self.lines.append(line)
            if needle in line:
                return

    def finish(self, timeout: float = 600) -> tuple[int, str]:
        code = self.proc.wait(timeout=timeout)
        while (line := self._queue.get(timeout=timeout)) is not None:
            self.lines.append(line)
        return code, "".join(self.lines)


def colporf_lines(stderr: str) -> list[str]:
    """The lines colporf itself printed (with -v, COLMAP's own log lines are there too)."""
    return [ln for ln in stderr.splitlines() if ln.startswith("colporf:")]


# ---- resume gives the uninterrupted result ---------------------------------------------------

def stop_at(monkeypatch: pytest.MonkeyPatch, calls: int, signum: int = signal.SIGTERM) -> None:
    """A SIGTERM seen by the training loop's ``calls``-th check, as if it had just arrived."""
    seen = {"n": 0}

    def requested(self: StopSignals) -> int | None:
        seen["n"] += 1
        return signum if seen["n"] >= calls else None

    monkeypatch.setattr(StopSignals, "requested", requested)


@pytest.fixture
def one_thread():
    """torch on one thread: with two, its CPU reductions differ run to run by ~4e-7 (float32
    rounding), so two uninterrupted runs differ as much as a resumed one does."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_resume_in_the_joint_stage_gives_the_uninterrupted_poses(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 one_thread: None):
    project = copy_project(tmp_path / "project")
    args = (project / "sparse" / "0", project / "images")
    before = tree_hashes(project)
    whole = refine_main(fast_conf(), *args, tmp_path / "whole", show_progress=False)

    out = tmp_path / "resumed"
    with monkeypatch.context() as m:
        stop_at(m, 25)
        with pytest.raises(Interrupted) as stopped:
            refine_main(fast_conf(), *args, out, show_progress=False)
    assert stopped.value.exit_code == 143 and "joint optimisation's last checkpoint" in stopped.value.kept
    assert not out.exists()
    assert torch.load(run_folder(out) / "joint.pt", weights_only=True)["iteration"] == 25
    resumed = refine_main(fast_conf(), *args, out, show_progress=False, resume=True)

    a, b = poses(whole), poses(resumed)
    assert a.keys() == b.keys()
    assert max(np.abs(a[k] - b[k]).max() for k in a) < 1e-9
    for cam_id, cam in whole.cameras.items():
        np.testing.assert_allclose(resumed.cameras[cam_id].params, cam.params, rtol=1e-12)
    assert_valid_output(out)
    assert tree_hashes(project) == before


def test_resume_in_the_denser_matching_continues_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    caplog: pytest.LogCaptureFixture):
    project = copy_project(tmp_path / "project")
    args = (project / "sparse" / "0", project / "images")
    conf = fast_conf(10)
    conf.features.densify, conf.features.chunk_pairs = True, 40
    real = pycolmap.match_image_pairs
    calls = {"n": 0}

    def match_then_stop(*a, **kw):
        real(*a, **kw)
        calls["n"] += 1
        if calls["n"] == 2:  # two chunks of 40 pairs are in the database
            raise Interrupted(signal.SIGINT)

    out = tmp_path / "out"
    with monkeypatch.context() as m:
        m.setattr(pycolmap, "match_image_pairs", match_then_stop)
        with pytest.raises(Interrupted) as stopped:
            refine_main(conf, *args, out, show_progress=False)
    assert stopped.value.exit_code == 130 and "the denser features matched so far" in stopped.value.kept
    caplog.set_level("INFO", logger="colporf")
    refine_main(conf, *args, out, show_progress=False, resume=True)
    assert "denser SIFT: resuming with 0 of 24 images and 63 of 143 pairs left" in caplog.text
    assert_valid_output(out)
    report = (out / "report.json").read_text()
    assert '"resumed": true' in report


def test_stop_after_keypoint_adjustment_resumes_with_its_keypoints(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                   caplog: pytest.LogCaptureFixture):
    """A stop in the bundle adjustment on the adjusted keypoints keeps them; --resume reuses them
    and gives the poses of an uninterrupted run."""
    import colporf.refine as cref

    project = copy_project(tmp_path / "project")
    args = (project / "sparse" / "0", project / "images")
    conf = fast_conf(10)
    conf.keypoints.adjust = True
    real = cref.adjust

    def stop_on_adjusted(ws, database, *a, **kw):
        if database.name == "database_ka.db":
            raise Interrupted(signal.SIGTERM)
        return real(ws, database, *a, **kw)

    out = tmp_path / "out"
    with monkeypatch.context() as m:
        m.setattr(cref, "adjust", stop_on_adjusted)
        with pytest.raises(Interrupted) as stopped:
            refine_main(conf, *args, out, show_progress=False)
    assert "the adjusted keypoints" in stopped.value.kept
    caplog.set_level("INFO", logger="colporf")
    resumed = refine_main(conf, *args, out, show_progress=False, resume=True)
    assert "keypoint adjustment: the saved result of the interrupted run" in caplog.text
    assert_valid_output(out)
    whole = refine_main(conf, *args, tmp_path / "whole", show_progress=False)
    assert poses(resumed).keys() == poses(whole).keys()
    assert max(np.abs(poses(resumed)[k] - poses(whole)[k]).max() for k in poses(whole)) < 1e-5


def test_resume_refuses_other_settings_and_keeps_the_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    project = copy_project(tmp_path / "project")
    args = (project / "sparse" / "0", project / "images")
    out = tmp_path / "out"
    with monkeypatch.context() as m:
        stop_at(m, 3)
        with pytest.raises(Interrupted):
            refine_main(fast_conf(), *args, out, show_progress=False)
    other = fast_conf(41)
    with pytest.raises(ColporfError, match=r"other inputs or settings \(iters 40 -> 41\)"):
        refine_main(other, *args, out, show_progress=False, resume=True)
    assert (run_folder(out) / "joint.pt").is_file()  # the refusal left it as it was
    result = run_cli("refine", *args, "-o", out, "--iters", "40", *FAST, "--set", "features.threads=1", "-q")
    assert result.exit_code == 0  # without --resume: the stale checkpoint is dropped, a fresh run is written
    assert "removed what an earlier run" in result.stderr
    assert_valid_output(out)


# ---- real signals ----------------------------------------------------------------------------

@pytest.mark.parametrize("signum,marker,kept", [
    (signal.SIGINT, "denser SIFT: up to", "the denser features matched so far"),
    (signal.SIGTERM, "checkpoint: iteration", "the joint optimisation's last checkpoint"),
    (signal.SIGINT, "checkpoint: iteration", "the joint optimisation's last checkpoint"),
    (signal.SIGTERM, "re-triangulating the points", "the joint optimisation's last checkpoint"),
], ids=["SIGINT-feature-stage", "SIGTERM-joint-stage", "SIGINT-joint-stage", "SIGTERM-writing"])
def test_signal_stops_cleanly_and_says_what_was_kept(tmp_path: Path, signum: int, marker: str, kept: str):
    project = copy_project(tmp_path / "project")
    before = tree_hashes(project)
    out = tmp_path / "out"
    densify = "true" if "SIFT" in marker else "false"
    # 200 of the cheapest iterations (~9 s): the first checkpoint, a second in, is far from the last
    args = ("--iters", "200", "--device", "cpu", "--set", f"features.densify={densify}",
            "--set", "keypoints.adjust=false", "--set", "checkpoint_every=1", *TINY_JOINT_ARGS)
    run = Watched(project / "sparse" / "0", project / "images", "-o", out, *args, "-v")
    run.wait_for(marker)
    run.proc.send_signal(signum)
    code, stderr = run.finish()
    assert code == 128 + signum, stderr[-2000:]
    last = colporf_lines(stderr)
    assert len(last) == 1 and last[0].startswith(f"colporf: interrupted by {signal.Signals(signum).name}"), last
    assert f"{out} was not written" in last[0] and kept in last[0], last[0]
    assert "Traceback" not in stderr
    assert not out.exists() and not (run_folder(out) / "staging").exists()
    assert tree_hashes(project) == before
    if signum == signal.SIGTERM and "joint" in kept and "re-tri" not in marker:
        result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, *args, "--resume", "-q")
        assert result.exit_code == 0, result.stderr
        assert_valid_output(out)


def test_a_stop_inside_a_constructor_prints_no_traceback():
    # CI once caught SIGINT inside tqdm.__init__: its __del__ then failed on the half-built bar, and
    # Python printed that traceback after the one line. Replayed in a child (pytest hooks unraisables).
    script = """
import signal, sys
from colporf.cli import run_guarded
from colporf.rundir import Interrupted
class Bar:
    def __init__(self):
        raise Interrupted(signal.SIGINT, "nothing was kept")
    def __del__(self):
        self.pos
def build():
    Bar()
run_guarded(build, verbose=True)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip().splitlines() == ["colporf: interrupted by SIGINT; nothing was kept"], proc.stderr


def test_kill_9_leaves_a_stale_folder_that_the_next_run_resumes_or_cleans(tmp_path: Path):
    project = copy_project(tmp_path / "project")
    args = (project / "sparse" / "0", project / "images")
    before = tree_hashes(project)
    out = tmp_path / "out"
    for resume in (True, False):
        run = Watched(*args, "-o", out, "--iters", "40", *FAST, "-v")
        run.wait_for("checkpoint: feature stage saved")
        run.proc.kill()
        code, _ = run.finish()
        assert code == -signal.SIGKILL
        folder = run_folder(out)
        assert (folder / "lock").read_text().split()[0] == str(run.proc.pid) and not out.exists()
        result = run_cli("refine", *args, "-o", out, "--iters", "40", *FAST, "-v", *(["--resume"] if resume else []))
        assert result.exit_code == 0, result.stderr[-2000:]
        if resume:
            assert f"resuming the run of {out} that stopped (pid {run.proc.pid})" in result.stderr
            assert "feature stage: the saved result of the interrupted run" in result.stderr
        else:
            assert f"removed what an earlier run of {out} (pid {run.proc.pid}" in result.stderr
        assert_valid_output(out)
        out.rename(tmp_path / f"done-{resume}")
    assert tree_hashes(project) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["done-False", "done-True", "project"]


# ---- concurrency -----------------------------------------------------------------------------

def test_a_second_run_on_the_same_output_stops_at_once(tmp_path: Path):
    project = copy_project(tmp_path / "project")
    args = (project / "sparse" / "0", project / "images")
    out = tmp_path / "out"
    first = Watched(*args, "-o", out, "--iters", "100", *FAST)  # ~10 s: still running when the others try
    first.wait_for("workspace:")
    for extra in ([], ["--overwrite"], ["--resume"]):
        second = run_cli("refine", *args, "-o", out, "--iters", "5", *FAST, *extra, "-q")
        assert second.exit_code == 1
        assert second.stderr.strip() == (f"colporf: error: output {out} is being written by another colporf run"
                                         f" (pid {first.proc.pid} on {os.uname().nodename}); wait for it to finish"
                                         " or choose another output folder")
    code, stderr = first.finish()
    assert code == 0, stderr[-2000:]
    assert_valid_output(out)


def test_two_runs_reading_the_same_inputs_both_work(tmp_path: Path):
    project = copy_project(tmp_path / "project")
    args = (project / "sparse" / "0", project / "images")
    before = tree_hashes(project)
    runs = [Watched(*args, "-o", tmp_path / f"out{k}", "--iters", "5", *FAST) for k in range(2)]
    for k, run in enumerate(runs):
        code, stderr = run.finish()
        assert code == 0, stderr[-2000:]
        assert_valid_output(tmp_path / f"out{k}")
    assert tree_hashes(project) == before


# ---- full disk, unwritable output ------------------------------------------------------------

@pytest.fixture
def small_disk(tmp_path: Path):
    """A size-limited tmpfs mount (root only), unmounted afterwards; skips where mounting is not allowed."""
    mounts = []

    def make(name: str, size_mb: float, read_only: bool = False) -> Path:
        path = tmp_path / name
        path.mkdir()
        opts = f"size={int(size_mb * 1024)}k" + (",ro" if read_only else "")
        if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)],
                                               capture_output=True).returncode != 0:
            pytest.skip("cannot mount a size-limited tmpfs here (needs root); the simulated test covers it")
        mounts.append(path)
        return path

    yield make
    gc.collect()  # a write that failed half-way may hold its file until collected
    for path in mounts:
        if subprocess.run(["umount", str(path)]).returncode != 0:
            subprocess.run(["umount", "-l", str(path)], check=True)


@pytest.mark.parametrize("size_mb", [0.5, 60, 140], ids=["workspace", "checkpoint", "output"])
def test_full_disk_is_one_line_and_leaves_nothing(tmp_path: Path, small_disk, size_mb: float):
    project = copy_project(tmp_path / "project")
    before = tree_hashes(project)
    disk = small_disk("disk", size_mb)
    out = disk / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, "--iters", "10", *FULL_FIELD,
                     "-q")
    assert result.exit_code == 1
    errors = colporf_lines(result.stderr)  # warnings of the stages before may come first
    assert len(errors) == 1 and errors[0].startswith("colporf: error:") and "Traceback" not in result.stderr
    assert "space" in errors[0] and "nothing was written" in errors[0], errors[0]
    assert list(disk.iterdir()) == []  # neither the output nor the run folder
    assert tree_hashes(project) == before


def test_read_only_output_is_one_line(tmp_path: Path, small_disk):
    project = copy_project(tmp_path / "project")
    out = small_disk("ro", 10, read_only=True) / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, *FAST, "-q")
    assert result.exit_code == 1
    assert result.stderr.strip() == f"colporf: error: cannot create the run folder {run_folder(out)}: Read-only file system"


def test_simulated_write_failure_is_one_line_and_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    project = copy_project(tmp_path / "project")
    out = tmp_path / "out"

    def no_space(obj, path, *a, **kw):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), getattr(path, "name", str(path)))

    monkeypatch.setattr(torch, "save", no_space)
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, "--iters", "5", *FAST, "-q")
    assert result.exit_code == 1
    assert result.stderr.strip().startswith("colporf: error: No space left on device: ")
    assert result.stderr.strip().endswith("joint.pt.tmp; nothing was written")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["project"]


def test_output_under_a_file_is_one_line(tmp_path: Path):
    project = copy_project(tmp_path / "project")
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, *FAST, "-q")
    assert result.exit_code == 1
    assert result.stderr.strip() == (f"colporf: error: cannot create the run folder {run_folder(out)}:"
                                     f" {tmp_path / 'file'} is not a folder")


# ---- non-finite values -----------------------------------------------------------------------

def test_non_finite_model_values_are_refused_before_writing():
    rec = pycolmap.Reconstruction(str(Path(__file__).resolve().parents[1] / "examples" / "scene" / "sparse" / "0"))
    check_finite(rec, "x")
    point_id = next(iter(rec.point3D_ids()))
    rec.points3D[point_id].xyz = np.array([np.nan, 0.0, 0.0])
    with pytest.raises(ColporfError, match=r"x produced non-finite values \(1 3D points\)"):
        check_finite(rec, "x")
    cam = rec.cameras[1]
    params = np.array(cam.params)
    params[0] = np.inf
    cam.params = params
    with pytest.raises(ColporfError, match=r"\(camera 1, 1 3D points\)"):
        check_finite(rec, "x")


def test_a_failed_run_removes_the_folders_it_made(tmp_path: Path):
    project = copy_project(tmp_path / "project")
    (project / "database.db").write_text("not a database")
    out = tmp_path / "new" / "deeper" / "out"
    result = run_cli("refine", project / "sparse" / "0", project / "images", "-o", out, *FAST, "-q")
    assert result.exit_code == 1 and "is not an SQLite file" in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["project"]
