#!/usr/bin/env bash
# The paper's protocol beside the general policy, at the same budget: the paper's game and
# protocol (the observation of eq. 12, the nearest foothold, the weights as trained, one try a
# step), trained as the paper does on one field (E3/150 field seed 1) for 30 minutes through the
# service like the main command, then evaluated on the same held-out fields as
# scripts/experiments/general-e3-150.sh (the reporting set: seeds 30001-30020, 100 pairs each
# from pair seed 21) beside A*-Free and A*-Tripod, and on the first 10 of them in each of Table 1's
# nine environments. Copies what the docs cite into docs/results/paper-e3-150/, exports the policy
# into policies/paper-e3-150/ and regenerates the figure blocks.
#
# How long: about 39 minutes on the 2-vCPU machine (measured 2026-12-20: 30 of training, then
# about 3 of evaluations, and about 4 for Table 1's nine environments). Run it alone: a build beside it takes the training's cores. OUT defaults to
# out/paper-e3-150; rerunning reuses a finished run.
set -euo pipefail
cd "$(dirname "$0")/../.."
out="${1:-out/paper-e3-150}"
./scripts/run.sh --fields 1 --obs paper --foothold nearest --weights current --candidates 1 --out "$out"
run="$out/hybrid-masac-e3-150-s1"
dest=docs/results/paper-e3-150
mkdir -p "$dest"
cp "$run/eval-fields.json" "$dest/eval-fields.json"
cp "$out/metrics.json" "$dest/metrics.json"
cp "$out/report.md" "$dest/report.md"
rm -rf "$dest/table1" && cp -r "$run/table1" "$dest/table1"
# Its policy, so that later evaluations (Table 1 again, other fields) need no retraining.
./target/release/hexgait export --checkpoint "$run" --weights current --out policies/paper-e3-150
./target/release/hexgait report --docs README.md docs/results/*.md
echo "paper-e3-150.sh: artifacts in $dest"
