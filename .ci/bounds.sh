#!/usr/bin/env bash
# Check the lower bounds pyproject.toml claims, after .ci/setup.sh.
#  - Always: the lowest pycolmap, numpy and opencv-python-headless we accept, installed into a
#    separate folder (.bounds/lowest) that shadows .venv's copies (torch, open3d ... come from
#    .venv), then the tests of everything they touch: COLMAP IO, geometry, the exports (pycolmap's
#    camera models, OpenCV image IO and resampling).
#  - BOUNDS_TORCH=VERSION (e.g. 2.4.1): a fresh venv (.bounds/venv) with that torch from the
#    registry (a CUDA build there: ~2.5 GB), then `pip install -e .`, which must keep that torch,
#    then the unit and end-to-end tests on it. Not run by CI (the download); see README.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

LOWEST=(pycolmap==4.2.0 numpy==1.24.4 opencv-python-headless==4.8.0.76)
PIP=(.venv/bin/python -m pip --disable-pip-version-check)
export QT_QPA_PLATFORM=offscreen MPLBACKEND=Agg

rm -rf .bounds/lowest
"${PIP[@]}" install -q --no-deps --target .bounds/lowest "${LOWEST[@]}"
PYTHONPATH=.bounds/lowest .venv/bin/python -c '
import cv2, numpy, pycolmap
print("bounds: pycolmap", pycolmap.__version__, "numpy", numpy.__version__, "opencv", cv2.__version__)
assert pycolmap.__file__.startswith("'"$PWD"'/.bounds/lowest"), pycolmap.__file__'
PYTHONPATH=.bounds/lowest .venv/bin/python -m pytest -q -p no:cacheprovider \
    tests/test_colmap_io.py tests/test_geometry.py tests/test_export.py

if [ -n "${BOUNDS_TORCH:-}" ]; then
    rm -rf .bounds/venv
    python3 -m venv .bounds/venv
    VPIP=(.bounds/venv/bin/python -m pip --disable-pip-version-check)
    "${VPIP[@]}" install -q "torch==$BOUNDS_TORCH"
    "${VPIP[@]}" install -q -e '.[test]'
    .bounds/venv/bin/python -c "import torch; v = torch.__version__; print('bounds: torch', v); assert v.split('+')[0] == '$BOUNDS_TORCH', v"
    .bounds/venv/bin/python -m pytest -q -p no:cacheprovider tests/test_colmap_io.py tests/test_geometry.py \
        tests/test_fields.py tests/test_scene_and_fields.py tests/test_render.py tests/test_end_to_end.py \
        tests/test_reliability.py::test_resume_in_the_joint_stage_gives_the_uninterrupted_poses
fi
