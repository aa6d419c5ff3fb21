#!/usr/bin/env bash
# Set up (as .ci/setup.sh does) and refine the bundled scene's COLMAP model, then score it
# against the exact poses in examples/scene/gt, and export the refined cameras for NeuS and
# nerfstudio. Output: runs/bundled/ (COLMAP model + report.json), runs/bundled-neus/,
# runs/bundled-nerfstudio/.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash .ci/setup.sh
out=${1:-runs/bundled}
scene=examples/scene
.venv/bin/colporf refine "$scene/sparse/0" "$scene/images" -o "$out" --overwrite
echo "== COLMAP SfM model vs ground truth"
.venv/bin/colporf evaluate "$scene/sparse/0" "$scene/gt" | tail -n 1
echo "== colporf refined model vs ground truth"
.venv/bin/colporf evaluate "$out" "$scene/gt" | tail -n 1
echo "== the refined cameras for neural reconstruction"
for fmt in neus nerfstudio; do
    .venv/bin/colporf export "$out" "$scene/images" -o "$out-$fmt" --format "$fmt" --overwrite -q
done
