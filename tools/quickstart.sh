#!/usr/bin/env bash
# The main job of the README: a small but real end-to-end experiment.
# Installs what is missing, builds, and runs experiments/throw.yaml (5 rounds
# of 500 simulations of an external-program simulator, about a minute on 2
# cores), then samples its certificate.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/build.sh
run_dir=$(build/bin/ivpost run experiments/throw.yaml "$@")
build/bin/ivpost sample "$run_dir/certificate.pt" -n 1000 --out "$run_dir/certificate_samples.csv"
echo
echo "run directory: $run_dir"
echo "  summary:      $run_dir/summary.md"
echo "  certificate:  $run_dir/certificate.pt"
echo "  metrics:      $run_dir/metrics.csv"
echo "  samples:      $run_dir/certificate_samples.csv (1000 draws of q(angle, speed | r*))"
echo "  plots:        $run_dir/plots/ (marginals per round, pair plot, training curves, rewards)"
echo "  TensorBoard:  tensorboard --logdir $run_dir   (if you have it installed)"
