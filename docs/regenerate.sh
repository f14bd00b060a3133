#!/usr/bin/env bash
# Regenerate the figures and tables the README shows from training runs (about 13 minutes on 2 quiet cores).
# Usage: bash docs/regenerate.sh   (from the repository root, with the package installed)
# The benchmark figures (docs/time_to_quality.png) come from their benchmark: python benchmarks/time_to_quality.py
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
out=runs/docs
rm -rf "$out" && mkdir -p "$out"
$PY train.py --seed 0 --out "$out/train" --no-compare
$PY -m elbow_jax.cli.compare --run "$out/train" --out "$out/compare"
$PY train.py --agent sac --seed 0 --out "$out/sac" --no-compare
$PY -m elbow_jax.cli.compare --run "$out/sac" --out "$out/compare_sac" --patients 200
$PY train.py --agent apg --task mixed --patients 0.3 --obs rates --integral 0.02:0.05 --alpha 10 --alpha-abs 10 \
    --episodes 3000 --seed 0 --out "$out/rehab_apg" --no-compare
$PY -m elbow_jax.cli.compare --run "$out/rehab_apg" --suite rehab --patients 1000 --which final --out "$out/rehab"
cp "$out/train/learning_curve.png" docs/train_learning_curve.png
cp "$out/train/angle_tracking.png" docs/train_tracking.png
cp "$out/train/torque_signal.png" docs/train_torque.png
cp "$out/sac/torque_signal.png" docs/sac_torque.png
cp "$out/compare/tracking.png" docs/comparison_tracking.png
cp "$out/compare/robustness.png" docs/comparison_robustness.png
cp "$out/compare/comparison.md" docs/comparison.md
cp "$out/compare/robustness.md" docs/robustness.md
cp "$out/compare_sac/comparison.md" docs/comparison_sac.md
cp "$out/compare_sac/tracking.png" docs/comparison_sac_tracking.png
cp "$out/rehab/rehab_box.png" docs/rehab_box.png
cp "$out/rehab/rehab_tracking_reaches.png" docs/rehab_tracking_reaches.png
cp "$out/rehab/rehab.md" docs/rehab.md
echo "figures and tables copied to docs/"
