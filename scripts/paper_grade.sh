#!/usr/bin/env bash
# The paper-grade report's store, every cell of it, then the report (written by the suite, last):
# the commands its section 11 lists, in one place (maintainers' step; about 2.5 h of two cores on
# the 2-core machine of the README's "Measured here").
#
#   scripts/paper_grade.sh [RESULTS] [OUT]
#
# RESULTS (default results/paper-grade, from the repository's root) is the results store; it is resumable, so running the script
# again goes on where it stopped and redoes nothing finished. OUT (default RESULTS-report, beside the store)
# receives the report (md, html, pdf, figures, recipes.json). No command here writes the shipped
# `reports/paper-grade/`: copy OUT there once it is complete and read. Every cell is seed 0 (the same
# log placements and start states in every cell) with two workers; 1,000 episodes per preset cell.
# Run it with the environment that has cranebench installed active (the README's install).
set -euo pipefail
cd "$(dirname "$0")/.."  # the repository's root: RESULTS and OUT are relative to it

results=${1:-results/paper-grade}
out=${2:-$results-report}
workers=2
space="--param slope.grade=0:0.2 --param mass.scale=1:1.1 --param position-noise.radius_m=0:0.16
       --param orientation-noise.yaw_deg=0:10 --param action-noise.std=0:0.2"

step() { echo "== $(date +%T) $*"; "$@"; }
# The paper's six presets, as `cranebench suite` runs them (after its nominal cell).
presets=$(python -c 'from cranebench.cli import PAPER_PRESETS; print(*PAPER_PRESETS[1:])')

# The from-scratch policies acting with sampled actions, as the paper's toolkit ran its policies.
for policy in policies/T-seed*/; do
    name=$(basename "$policy")+sampled
    step cranebench eval "$name" --episodes 1000 --workers $workers --results "$results"
    for preset in $presets; do
        step cranebench eval "$name" -p $preset --episodes 1000 --workers $workers --results "$results"
    done
done
# Robustness curves, per-step noise, global sensitivity and worst cases for recipe A's first seed
# and the scripted controller (per-step noise: A and AR).
for policy in A-seed1 scripted; do
    step cranebench eval $policy --sweep slope-sweep --episodes 20 --workers $workers --results "$results"
    step cranebench eval $policy --sweep position-noise-sweep --episodes 20 --workers $workers --results "$results"
done
for policy in A-seed1 AR-seed1; do
    step cranebench eval $policy --perturb position-noise:radius_m=0.16,per_step=true --episodes 200 \
        --workers $workers --results "$results"
done
for policy in A-seed1 scripted; do
    # shellcheck disable=SC2086  # $space is a list of options
    step cranebench sensitivity $policy $space --n 256 --workers $workers --results "$results"
    # shellcheck disable=SC2086
    step cranebench worst-case $policy $space --budget 64 --episodes 20 --confirm 200 --workers $workers \
        --results "$results"
done
# Last, every shipped policy and the scripted controller, nominal and under the six presets; the
# suite then writes the report of the whole store (md, pdf, html) into OUT.
step cranebench suite --episodes 1000 --sweep-episodes 0 --workers $workers --results "$results" --out "$out"
echo "== $(date +%T) done: $out"
