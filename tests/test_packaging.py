"""Installing into a user's environment: pip keeps the user's own torch, and ``python -m colporf`` runs.

The environment is a fresh venv holding only metadata stubs of colporf's requirements (at the
versions this suite runs with) and of a user's torch; pip resolves colporf's wheel against it
with ``--dry-run --no-index``, so nothing is downloaded or installed and the answer is exactly
what pip would do.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from importlib.metadata import requires, version
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    for name in ("pyproject.toml", "README.md"):  # a copy: setuptools writes build/ beside the sources
        shutil.copyfile(ROOT / name, src / name)
    shutil.copytree(ROOT / "colporf", src / "colporf", ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out),
                    str(src)], check=True, capture_output=True)
    return next(out.glob("colporf-*.whl"))


def user_env(root: Path, torch_version: str) -> Path:
    """A venv with colporf's requirements 'installed' (metadata only), torch at ``torch_version``."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    site = next((root / "lib").glob("python3*/site-packages"))
    for req in map(Requirement, requires("colporf")):
        if req.marker is not None:  # extras (the test tools)
            continue
        name = req.name
        ver = torch_version if name == "torch" else version(name)
        info = site / f"{name.replace('-', '_')}-{ver}.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {ver}\n")
        (info / "INSTALLER").write_text("pip\n")
    return root / "bin" / "python"


def dry_run(python: Path, wheel: Path, report: Path) -> subprocess.CompletedProcess:
    # --isolated: this machine's pip configuration (find-links, constraints) plays no part
    return subprocess.run([sys.executable, "-m", "pip", "--isolated", "--python", str(python), "install", "--dry-run",
                           "--no-index",
                           "--find-links", str(wheel.parent), "--report", str(report), "colporf"],
                          capture_output=True, text=True)


def test_pip_keeps_the_users_torch(wheel: Path, tmp_path: Path):
    """A CUDA build of another torch version stays; only colporf itself would be installed. A torch
    below the supported range is refused (so the check can fail)."""
    res = dry_run(user_env(tmp_path / "cuda", "2.5.1+cu121"), wheel, tmp_path / "report.json")
    assert res.returncode == 0, res.stderr
    installs = [item["metadata"]["name"] for item in json.loads((tmp_path / "report.json").read_text())["install"]]
    assert installs == ["colporf"], installs

    res = dry_run(user_env(tmp_path / "old", "2.3.1"), wheel, tmp_path / "old.json")
    out = res.stdout + res.stderr
    assert res.returncode != 0 and "torch>=2.4" in out.replace(" ", ""), out


def test_python_m_colporf_runs():
    res = subprocess.run([sys.executable, "-m", "colporf", "--version"], capture_output=True, text=True)
    assert res.returncode == 0 and version("colporf") in res.stdout, res.stdout + res.stderr
