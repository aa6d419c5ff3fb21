"""Where the benchmarks' projects are: the bundled scene, ``../shared``'s DTU scan65 (both
resolutions) and real captures beside the repository, and the ray tracer that made the bundled
scene (the synthetic scenes and stand-ins are rendered with it)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "examples" / "scene"
SHARED = ROOT.parent / "shared" / "data"  # read only, never copied into the repository
DTU = SHARED / "dtu_scan65"  # 800x600
DTU_FULL = SHARED / "dtu_scan65_full"  # 1600x1200, the paper's resolution
REAL = SHARED / "real"


def make_scene() -> ModuleType:
    """A fresh copy of ``examples/make_scene.py`` (scripts change its globals: size, intrinsics,
    the objects), registered as ``make_scene`` so that a process pool can pickle its functions."""
    spec = importlib.util.spec_from_file_location("make_scene", ROOT / "examples" / "make_scene.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["make_scene"] = module
    spec.loader.exec_module(module)
    return module
