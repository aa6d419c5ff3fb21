#!/usr/bin/env bash
# Idempotent environment setup for colporf (Debian 12, CPU only).
#  - system packages: colmap (Debian's 3.8, CPU build, used headless by the tests)
#    and libusb-1.0-0 (open3d's Python module fails to import without it).
#    No X server/xvfb is needed: the tests run COLMAP with
#    QT_QPA_PLATFORM=offscreen and --SiftExtraction/--SiftMatching.use_gpu 0.
#  - .venv in the repo root with torch==2.13.0 (CPU wheel from the local disk;
#    installed first so no looser requirement pulls a multi-GB CUDA build),
#    then the project in editable mode with its test extras.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

APT_PACKAGES=(colmap libusb-1.0-0)
PYTHON="${PYTHON:-python3}"

if [ "$(id -u)" -eq 0 ]; then SUDO=(); else SUDO=(sudo); fi
export DEBIAN_FRONTEND=noninteractive

apt_updated=0
apt_install() {
    if [ "$apt_updated" -eq 0 ]; then
        "${SUDO[@]}" apt-get update -q
        apt_updated=1
    fi
    "${SUDO[@]}" apt-get install -y -q "$@"
}

missing=()
for pkg in "${APT_PACKAGES[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
        missing+=("$pkg")
    fi
done
if [ "${#missing[@]}" -gt 0 ]; then
    echo "setup: installing ${missing[*]}"
    apt_install "${missing[@]}"
fi
command -v colmap >/dev/null || { echo "setup: colmap not on PATH after install" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv with $PYTHON"
    rm -rf .venv
    if ! "$PYTHON" -m venv .venv; then
        # Debian's own python3 needs python3-venv for ensurepip.
        rm -rf .venv
        apt_install python3-venv
        "$PYTHON" -m venv .venv
    fi
fi

PIP=(.venv/bin/python -m pip --disable-pip-version-check)
# torch first, pinned exactly (CPU build on local disk).
"${PIP[@]}" install -q torch==2.13.0
"${PIP[@]}" install -q -e '.[test]'
.venv/bin/python -c 'import torch; assert torch.__version__.startswith("2.13.0"), torch.__version__; print("setup: torch", torch.__version__)'
