#!/usr/bin/env bash
# Regenerate every figure and table the README shows (about 3 minutes on 2 cores).
# Usage: bash docs/regenerate.sh   (from the repository root, with the package installed)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
out=runs/docs
rm -rf "$out" && mkdir -p "$out"
$PY train.py --seed 0 --out "$out/train" --no-compare
$PY -m elbow_jax.compare --run "$out/train" --out "$out/compare"
cp "$out/train/learning_curve.png" docs/train_learning_curve.png
cp "$out/train/angle_tracking.png" docs/train_tracking.png
cp "$out/train/torque_signal.png" docs/train_torque.png
cp "$out/compare/tracking.png" docs/comparison_tracking.png
cp "$out/compare/robustness.png" docs/comparison_robustness.png
cp "$out/compare/comparison.md" docs/comparison.md
cp "$out/compare/robustness.md" docs/robustness.md
echo "figures and tables copied to docs/"
